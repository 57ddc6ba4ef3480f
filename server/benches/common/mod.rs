//! What the benchmark binaries share: `--name value` arguments after cargo bench's `--`.

/// The value after `--name`, parsed, else `default`. (Benches take few flags, and
/// `cargo bench` passes its own, such as `--bench`, which a strict parser would refuse.)
pub fn arg<T: std::str::FromStr>(name: &str, default: T) -> T {
    let args: Vec<String> = std::env::args().collect();
    args.iter()
        .position(|a| a == name)
        .and_then(|i| args.get(i + 1))
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

//! What the benchmark binaries share: `--name value` arguments after cargo bench's `--`,
//! and the median of timings. (Each bench compiles this module; not every one uses all.)
#![allow(dead_code)]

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

/// The median of `v` (the upper one of an even count).
pub fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

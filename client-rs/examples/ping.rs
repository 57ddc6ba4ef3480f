//! Round-trip latency of the smallest gats query (`info`), in the style of Zenoh's
//! `z_ping`: N sequential queries, percentiles printed.
//!
//! ```text
//! cargo run --release -p gats-client --example ping -- [ENDPOINT] [N]
//! ```

use gats_client::{blocking, ConnectOptions};
use std::time::Instant;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut args = std::env::args().skip(1);
    let mut opts = ConnectOptions::default();
    if let Some(e) = args.next() {
        opts.endpoint = e;
    }
    let n: usize = args.next().map(|s| s.parse()).transpose()?.unwrap_or(2000);
    let client = blocking::Client::connect(opts)?;
    for _ in 0..100 {
        client.info()?;
    }
    let mut lat: Vec<f64> = (0..n)
        .map(|_| {
            let t = Instant::now();
            client.info().map(|_| t.elapsed().as_secs_f64() * 1e6)
        })
        .collect::<Result<_, _>>()?;
    lat.sort_by(f64::total_cmp);
    let p = |q: f64| lat[((lat.len() as f64 * q) as usize).min(lat.len() - 1)];
    println!(
        "ROW ping_info_us p50 {:.1} p99 {:.1} max {:.1} (n={n})",
        p(0.5),
        p(0.99),
        p(1.0)
    );
    Ok(())
}

//! Step throughput over Zenoh, in the style of Zenoh's `z_pub_thr`/`z_sub_thr`: K real
//! envs stepped with one batched query per step for a few seconds, agent steps/s printed,
//! and the same with one env stepped by single queries.
//!
//! ```text
//! cargo run --release -p gats-client --example throughput -- [ENDPOINT] [K] [SECONDS]
//! ```

use gats_client::gats_schemas::{BatchOp, EnvKind};
use gats_client::{blocking, ConnectOptions};
use std::time::{Duration, Instant};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut args = std::env::args().skip(1);
    let mut opts = ConnectOptions::default();
    if let Some(e) = args.next() {
        opts.endpoint = e;
    }
    let k: usize = args.next().map(|s| s.parse()).transpose()?.unwrap_or(16);
    let secs: f64 = args.next().map(|s| s.parse()).transpose()?.unwrap_or(3.0);
    let client = blocking::Client::connect(opts)?;
    let ids: Vec<u64> = (0..k)
        .map(|_| client.create(EnvKind::Real, None).map(|c| c.env_id))
        .collect::<Result<_, _>>()?;
    let mut ops: Vec<BatchOp> = ids.iter().map(|&id| BatchOp::reset(id, Some(id))).collect();
    client.batch(ops.clone())?;
    let (mut steps, mut bytes, mut t) = (0usize, 0usize, 0u64);
    let start = Instant::now();
    while start.elapsed() < Duration::from_secs_f64(secs) {
        for (i, op) in ops.iter_mut().enumerate() {
            // Step, or reset a sub-env whose episode ended on the previous batch.
            op.action = Some(((t as usize + i) % 6) as i64);
        }
        let reply = client.batch(ops.clone())?;
        for (op, r) in ops.iter_mut().zip(&reply.results) {
            let r = r.ok.as_ref().ok_or("batch op failed")?;
            bytes += r.obs.data.len();
            op.reset = r.terminated || r.truncated;
            op.seed = None;
        }
        steps += k;
        t += 1;
    }
    let el = start.elapsed().as_secs_f64();
    println!(
        "ROW throughput_batch{k}_steps_per_s {:.0} ({:.1} MB/s of observations)",
        steps as f64 / el,
        bytes as f64 / el / 1e6
    );
    let id = ids[0];
    client.reset(id, Some(0))?;
    let (mut n, start) = (0usize, Instant::now());
    while start.elapsed() < Duration::from_secs_f64(secs) {
        let s = client.step(id, (n % 6) as i64)?;
        if s.terminated || s.truncated {
            client.reset(id, None)?;
        }
        n += 1;
    }
    println!(
        "ROW throughput_single_steps_per_s {:.0}",
        n as f64 / start.elapsed().as_secs_f64()
    );
    for id in ids {
        client.close(id)?;
    }
    Ok(())
}

//! Plays one full episode of real Pong on a running `gats-serve` with a random agent.
//!
//! ```text
//! cargo run --release -p gats-server --bin gats-serve &
//! cargo run --release -p gats-client --example play_episode -- [ENDPOINT] [SEED]
//! ```

use gats_client::{blocking, ConnectOptions, Env};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut args = std::env::args().skip(1);
    let mut opts = ConnectOptions::default();
    if let Some(endpoint) = args.next() {
        opts.endpoint = endpoint;
    }
    let seed: u64 = args.next().map(|s| s.parse()).transpose()?.unwrap_or(0);
    let client = blocking::Client::connect(opts)?;
    let info = client.server_info();
    println!(
        "connected to {} {} (protocol {})",
        info.server, info.server_version, info.protocol_version
    );
    let mut env = client.make_real(None)?;
    println!("actions: {:?}", env.spec().action_meanings);
    let (obs, _) = env.reset(Some(seed))?;
    println!("observation shape {:?}", obs.shape);
    // A tiny xorshift keeps the example free of extra dependencies.
    let mut x = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    let start = std::time::Instant::now();
    let (mut steps, mut ret) = (0u64, 0.0);
    loop {
        x ^= x << 13;
        x ^= x >> 7;
        x ^= x << 17;
        let step = env.step((x % env.num_actions() as u64) as i64)?;
        steps += 1;
        ret += step.reward;
        if step.terminated || step.truncated {
            break;
        }
    }
    let secs = start.elapsed().as_secs_f64();
    println!(
        "episode over: {steps} steps, return {ret}, {:.0} steps/s",
        steps as f64 / secs
    );
    Ok(())
}

//! In-process agent steps/s of the real Pong env (defaults: sticky 0.25, noop_max 30,
//! frameskip 4, 84×84×4), random actions, resetting at episode ends.
//!
//! ```text
//! cargo bench -p gats-server --bench env_steps -- [--rounds 5] [--steps 3000]
//! ```
//! Prints one `ROUND rust_env <steps/s>` line per round and `MEDIAN rust_env <steps/s>`.
//! `bench/env.py` interleaves single rounds of this with ale-py + Gymnasium.

mod common;
use common::arg;
use gats_schemas::EnvOptions;
use gats_server::env::{AtariEnv, Rom};
use std::time::Instant;

fn main() {
    let rounds = arg("--rounds", 5);
    let steps = arg("--steps", 3000);
    let rom = Rom::locate(None).expect("ROM: run scripts/setup");
    let mut env = AtariEnv::new(&rom, EnvOptions::default()).expect("env");
    env.reset(Some(0));
    let mut obs = Vec::new();
    let mut x: u64 = 0x2545_F491_4F6C_DD1D;
    let mut rates = Vec::new();
    for _ in 0..rounds {
        let start = Instant::now();
        for _ in 0..steps {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            let s = env.step((x % 6) as i64).expect("step");
            // Like a Gymnasium user, take the observation out every step.
            env.write_observation(&mut obs);
            if s.terminated || s.truncated {
                env.reset(None);
            }
        }
        let rate = steps as f64 / start.elapsed().as_secs_f64();
        println!("ROUND rust_env {rate:.1}");
        rates.push(rate);
    }
    rates.sort_by(f64::total_cmp);
    println!("MEDIAN rust_env {:.1}", rates[rates.len() / 2]);
}

//! In-process agent steps/s of the real Pong env (defaults: sticky 0.25, noop_max 30,
//! frameskip 4, 84×84×4), random actions, resetting at episode ends.
//!
//! ```text
//! cargo bench -p gats-server --bench env_steps -- [--rounds 5] [--steps 3000]
//! ```
//! Prints one `ROUND rust_env <steps/s>` line per round and `MEDIAN rust_env <steps/s>`.
//! `bench/env.py` interleaves single rounds of this with ale-py + Gymnasium.
//! Then the observation's preprocessing alone, on 2,000 steps of random play: ALE's
//! grayscale conversion against the row-by-row one the env uses (`MEDIAN gray_ale_us`,
//! `MEDIAN gray_rows_us`: per screen, both on every screen), and over those steps'
//! max-pooled frames the full area resize against the row-cached one (`MEDIAN
//! resize_full_us`, `MEDIAN resize_cached_us`, rounds alternating); each with its ratio.
//! `--preprocessing 0` leaves that part out (`bench/env.py` wants the env's rounds only).

mod common;
use common::{arg, median};
use gats_schemas::EnvOptions;
use gats_server::env::ale::{Ale, GrayScreens};
use gats_server::env::resize::{AreaResize, RowCachedResize};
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
            let s = env.step((xorshift(&mut x) % 6) as i64).expect("step");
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
    if arg("--preprocessing", 1) != 0 {
        resize_rounds(&rom, rounds);
    }
}

/// Per-screen µs of the two grayscale conversions, then per-frame µs of the full and the
/// row-cached resize, over 2,000 agent steps (random actions, frameskip 4, the last two
/// frames max-pooled, as the env does).
fn resize_rounds(rom: &Rom, rounds: usize) {
    let mut ale = Ale::new(rom, 0);
    let actions = ale.minimal_actions();
    let (mut a, mut b) = (vec![0u8; 210 * 160], vec![0u8; 210 * 160]);
    let mut rows = vec![0u8; 210 * 160];
    let mut gray = GrayScreens::default();
    let (mut ale_us, mut rows_us) = (Vec::new(), Vec::new());
    let mut frames = Vec::new();
    let mut x: u64 = 0x9E37_79B9_7F4A_7C15;
    for i in 0..2000 {
        let act = actions[(xorshift(&mut x) % actions.len() as u64) as usize];
        for t in 0..4 {
            ale.act(act);
            if t < 2 {
                continue;
            }
            let out = if t == 2 { &mut b } else { &mut a };
            for k in 0..2 {
                let start = Instant::now();
                if (i + k) % 2 == 0 {
                    ale.screen_grayscale(out);
                    ale_us.push(start.elapsed().as_secs_f64() * 1e6);
                } else {
                    gray.fetch(&mut ale, &mut rows);
                    rows_us.push(start.elapsed().as_secs_f64() * 1e6);
                }
            }
            assert!(rows == *out, "the two conversions differ");
        }
        frames.push(
            a.iter()
                .zip(&b)
                .map(|(p, q)| *p.max(q))
                .collect::<Vec<u8>>(),
        );
        if ale.game_over() {
            ale.reset_game();
        }
    }
    let full = AreaResize::new(210, 160, 84, 84);
    let mut out = vec![0u8; 84 * 84];
    let (mut full_us, mut cached_us) = (Vec::new(), Vec::new());
    for _ in 0..rounds {
        let start = Instant::now();
        for f in &frames {
            full.apply(f, &mut out);
        }
        full_us.push(start.elapsed().as_secs_f64() * 1e6 / frames.len() as f64);
        let mut cached = RowCachedResize::new(full.clone());
        let start = Instant::now();
        for f in &frames {
            cached.apply(f, &mut out);
        }
        cached_us.push(start.elapsed().as_secs_f64() * 1e6 / frames.len() as f64);
    }
    let (g, r) = (median(ale_us), median(rows_us));
    println!("MEDIAN gray_ale_us {g:.2}");
    println!("MEDIAN gray_rows_us {r:.2}");
    println!("RATIO gray_ale_over_rows {:.2}", g / r);
    let (f, c) = (median(full_us), median(cached_us));
    println!("MEDIAN resize_full_us {f:.2}");
    println!("MEDIAN resize_cached_us {c:.2}");
    println!("RATIO resize_full_over_cached {:.2}", f / c);
}

/// The next number of a xorshift64 stream (the actions of both parts).
fn xorshift(x: &mut u64) -> u64 {
    *x ^= *x << 13;
    *x ^= *x >> 7;
    *x ^= *x << 17;
    *x
}

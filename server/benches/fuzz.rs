//! The request fuzzer for a wall-clock budget: `bench/fuzz SECONDS` (default 60).
//! Prints executions (decoders alone, and decoders + router), replies, crashes; a
//! crashing input is saved under server/tests/fuzz/crashes/, which the test replays.

#[path = "../tests/fuzz/mod.rs"]
mod fuzz;

use fuzz::{Counts, Fuzzer};
use std::time::{Duration, Instant};

fn main() {
    let seconds: f64 = std::env::args()
        .skip(1)
        .find_map(|a| a.parse().ok())
        .unwrap_or(60.0);
    let budget = Duration::from_secs_f64(seconds);
    let seed = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as u64)
        ^ u64::from(std::process::id());
    let mut f = Fuzzer::new(seed);
    let (mut routed, mut decoded) = (Counts::default(), Counts::default());
    let start = Instant::now();
    let bar = indicatif::ProgressBar::new(budget.as_secs());
    while start.elapsed() < budget {
        // Nine decoder-only inputs per routed one: the router does real work (emulators).
        for _ in 0..9 {
            if let Err(p) = f.decode_one(&mut decoded) {
                let path = Fuzzer::save_crash("", &p).expect("save crash");
                eprintln!("crash (decoders): {}", path.display());
            }
        }
        if let Err((k, p)) = f.one(&mut routed) {
            let path = Fuzzer::save_crash(&k, &p).expect("save crash");
            eprintln!("crash (router, key {k}): {}", path.display());
        }
        bar.set_position(start.elapsed().as_secs());
    }
    bar.finish_and_clear();
    let s = start.elapsed().as_secs_f64();
    println!("fuzz: seed {seed}, {s:.0} s");
    println!(
        "ROW decoders_only executions {} ({:.0}/s) crashes {}",
        decoded.decoded,
        decoded.decoded as f64 / s,
        decoded.crashes
    );
    println!(
        "ROW decoders_and_router executions {} ({:.0}/s) replies {} crashes {}",
        routed.handled,
        routed.handled as f64 / s,
        routed.ok_replies,
        routed.crashes
    );
    println!(
        "ROW total executions {} crashes {}",
        decoded.decoded + routed.handled,
        decoded.crashes + routed.crashes
    );
}

//! What a real env costs to make and to reset with a seed, in process:
//!
//! ```text
//! cargo bench -p gats-server --bench env_create -- [--rounds 20]
//! ```
//! Prints `MEDIAN create_ms` (an `AtariEnv`: one emulator, its ROM loaded),
//! `MEDIAN rom_load_ms` (a fresh emulator made and its ROM loaded: about what every seeded
//! reset paid when it loaded the ROM again) and `MEDIAN seeded_reset_ms` (a seeded reset
//! as it is: the loaded state restored, then the noop starts), and `MEDIAN
//! create_from_spare_ms` (an env made on a ROM with spares ready, as `gats-serve` does by
//! default), side by side in one run.
//! Creating and loading emulators is serialised by ALE's global lock, so the first two
//! are also what each create costs a whole server.

mod common;
use common::{arg, median};
use gats_schemas::EnvOptions;
use gats_server::env::ale::Ale;
use gats_server::env::{AtariEnv, Rom};
use std::time::Instant;

fn ms(f: &mut dyn FnMut()) -> f64 {
    let t = Instant::now();
    f();
    t.elapsed().as_secs_f64() * 1e3
}

fn main() {
    let rounds: usize = arg("--rounds", 20);
    let rom = Rom::locate(None).expect("ROM: run scripts/setup");
    let mut env = AtariEnv::new(&rom, EnvOptions::default()).expect("env");
    let (mut create, mut load, mut reset) = (Vec::new(), Vec::new(), Vec::new());
    for i in 0..rounds.max(1) {
        create.push(ms(&mut || {
            drop(AtariEnv::new(&rom, EnvOptions::default()).expect("env"))
        }));
        load.push(ms(&mut || drop(Ale::new(&rom, i as i32))));
        reset.push(ms(&mut || env.reset(Some(i as u64))));
    }
    let pooled = rom.clone().with_spares(1);
    let spares = pooled.spares().expect("spares").clone();
    let (mut from_spare, mut held) = (Vec::new(), Vec::new());
    for _ in 0..rounds.max(1) {
        // Each from a spare the filling thread loaded (the envs are held, not given back).
        while spares.is_empty() {
            std::thread::sleep(std::time::Duration::from_millis(5));
        }
        from_spare.push(ms(&mut || {
            held.push(AtariEnv::new(&pooled, EnvOptions::default()).expect("env"))
        }));
    }
    drop(held);
    println!("MEDIAN create_ms {:.3}", median(create));
    println!("MEDIAN create_from_spare_ms {:.3}", median(from_spare));
    println!("MEDIAN rom_load_ms {:.3}", median(load));
    println!("MEDIAN seeded_reset_ms {:.3}", median(reset));
}

//! Where a GDM's ball presence goes wrong: 8-step self-fed rollouts (knowing how long the
//! ball has been gone, as eval's do) from 512 held-out starts of eval's play, counted by
//! whether the start frame shows the ball, what the real ball did in the 8 steps (`-` it
//! left, `+` it came), and whether the real and the generated frame at k = 8 show it.
//! (`gats-train eval` reports the same kinds of miss at every k, pooled over its plays:
//! `ball_lost`, `ball_kept`, `serve_early`, `serve_late` in `eval.csv`; this probe is the
//! one to dump the rollouts.)
//!
//! `cargo run --release -p gats-server --example presence_probe -- MODEL_DIR`
//! (`GATS_ROM` or `scripts/setup`'s ROM). With `DUMP=DIR` it writes each rollout where the real
//! ball left and the generated one stayed as raw bytes (9 real frames from the start, then
//! the 8 generated ones) into DIR.

use gats_server::env::{Objects, Rom};
use gats_server::learn::eval;
use gats_server::nets::latent::Absence;
use gats_server::nets::{Nets, FRAMES, PIX};
use rand::SeedableRng;
use std::path::Path;
fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let (nets, _) = Nets::load(Path::new(&args[1]))?;
    let rom = Rom::locate(None)?;
    let opts = gats_schemas::EnvOptions {
        repeat_action_probability: 0.0,
        ..Default::default()
    };
    let (r, _) = eval::collect(&nets, &rom, opts, 2, 4000, 1_000_003)?;
    let mut rng = rand_pcg::Pcg64::seed_from_u64(1_000_003);
    let h = 8;
    let starts = r.sample(&mut rng, 512, 16, 0.0).unwrap();
    // categories: (start stack hidden, real@k present, model@k present)
    let mut tab = std::collections::BTreeMap::<String, u32>::new();
    for chunk in starts.chunks(16) {
        let mut states = Vec::new();
        for &t in chunk {
            r.write_stack(t, &mut states);
        }
        let mut abs: Vec<Option<Absence>> = chunk.iter().map(|&t| r.absence(t)).collect();
        let mut gens: Vec<Vec<u8>> = vec![Vec::new(); chunk.len()];
        for k in 0..h {
            let acts: Vec<usize> = chunk
                .iter()
                .map(|&t| r.taken(t + k as u64).map_or(0, |x| x.action as usize))
                .collect();
            states = nets.generate_stacks_timed(&states, &abs, &acts, &mut rng)?;
            for (i, a) in abs.iter_mut().enumerate() {
                let st = &states[(i + 1) * FRAMES * PIX - PIX..(i + 1) * FRAMES * PIX];
                *a = a.map(|a| a.then(st));
                gens[i].extend_from_slice(st);
            }
        }
        for (i, &t) in chunk.iter().enumerate() {
            let gen = &states[(i + 1) * FRAMES * PIX - PIX..(i + 1) * FRAMES * PIX];
            let real = r.frame(t + h as u64);
            let rb = Objects::detect(real).ball;
            let gb = Objects::detect(gen).ball;
            let start_ball = Objects::detect(r.frame(t)).ball.is_some();
            // did real ball vanish or appear during window
            let mut events = String::new();
            let mut prev = start_ball;
            for k in 1..=h {
                let b = Objects::detect(r.frame(t + k as u64)).ball.is_some();
                if b != prev {
                    events.push(if b { '+' } else { '-' });
                }
                prev = b;
            }
            let key = format!(
                "start_ball={} real_events={:4} real={} model={}",
                start_ball as u8,
                events,
                rb.is_some() as u8,
                gb.is_some() as u8
            );
            *tab.entry(key).or_default() += 1;
            if let Ok(dir) = std::env::var("DUMP") {
                if events == "-" && gb.is_some() {
                    let mut bytes = Vec::new();
                    for k in 0..=h {
                        bytes.extend_from_slice(r.frame(t + k as u64));
                    }
                    bytes.extend_from_slice(&gens[i]);
                    std::fs::write(format!("{dir}/exit_{t}.bin"), bytes)?;
                }
            }
        }
    }
    for (k, v) in tab {
        println!("{k}: {v}");
    }
    Ok(())
}

//! What a GDM makes of the serve latent's bit (`server/src/nets/latent.rs`): on a
//! dataset's stacks with a hidden ball, the share of generated next frames that show the
//! ball with the bit forced to +1 ("it comes") and to −1 ("not yet"), at the serves (the
//! true next frame shows the ball) and in the waits before them, and how far the
//! generated ball lies from the true one at the serves.
//!
//! `cargo run --release -p gats-server --example serve_probe -- MODEL_DIR DATASET_DIR [N]`

use gats_server::env::objects::Objects;
use gats_server::learn::stages::load_dataset;
use gats_server::nets::{draw_noise, latent, Nets, SIDE};
use rand::SeedableRng;
use std::path::Path;

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let (Some(model), Some(data)) = (args.get(1), args.get(2)) else {
        anyhow::bail!("usage: serve_probe MODEL_DIR DATASET_DIR [N]");
    };
    let n: usize = args.get(3).map_or(Ok(64), |s| s.parse())?;
    let (nets, meta) = Nets::load(Path::new(model))?;
    let (replay, _) = load_dataset(Path::new(data))?;
    let (mut serves, mut waits) = (Vec::new(), Vec::new());
    for (_, stack, next) in replay.transitions() {
        if serves.len() >= n && waits.len() >= n {
            break;
        }
        if !latent::ball_hidden(&stack) {
            continue;
        }
        match Objects::detect(next).ball {
            Some(at) if serves.len() < n => serves.push((stack, Some(at))),
            None if waits.len() < n => waits.push((stack, None)),
            _ => {}
        }
    }
    let std = meta.config.nets.gdm_noise_std;
    let mut rng = rand_pcg::Pcg64::seed_from_u64(1);
    println!(
        "{model}: serve hazard {}",
        meta.config.nets.gdm_serve_hazard
    );
    for (events, name) in [(&serves, "serves"), (&waits, "waits")] {
        for bit in [1.0f32, -1.0] {
            let (mut shown, mut err) = (0, Vec::new());
            for (stack, at) in events.iter() {
                let planes = draw_noise(&mut rng, 1, SIDE)
                    .iter()
                    .map(|x| x + bit / std)
                    .collect();
                let frame = nets.generate_planes(stack, &[0], planes)?;
                if let Some(b) = Objects::detect(&frame).ball {
                    shown += 1;
                    if let Some(a) = at {
                        err.push(((b.0 - a.0).powi(2) + (b.1 - a.1).powi(2)).sqrt());
                    }
                }
            }
            err.sort_by(f32::total_cmp);
            let median = err.get(err.len() / 2).copied().unwrap_or(f32::NAN);
            println!(
                "{name} ({}): bit {bit:+}: ball shown in {shown}, median error {median:.2} px",
                events.len()
            );
        }
    }
    Ok(())
}

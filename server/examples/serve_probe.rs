//! Probe: on a dataset's serve events, the GDM's next frame with the latent's bit forced.
use gats_server::env::objects::Objects;
use gats_server::learn::stages::load_dataset;
use gats_server::nets::{draw_noise, latent, Nets, FRAMES, PIX, SIDE};
use rand::SeedableRng;
use std::path::Path;

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let (nets, _) = Nets::load(Path::new(&args[1])).unwrap();
    let (replay, _) = load_dataset(Path::new(&args[2])).unwrap();
    let mut rng = rand_pcg::Pcg64::seed_from_u64(1);
    let (mut serves, mut waits) = (Vec::new(), Vec::new());
    for (t, (s, next)) in replay.transitions().enumerate() {
        if latent::ball_hidden(&s) {
            let comes = Objects::detect(next).ball;
            if comes.is_some() && serves.len() < 64 {
                serves.push((s, comes.unwrap()));
            } else if comes.is_none() && waits.len() < 64 && t % 7 == 0 {
                waits.push(s);
            }
        }
    }
    let std = 0.1f32;
    for (name, bit) in [("+1", 1.0f32), ("-1", -1.0)] {
        let (mut shown, mut err) = (0, Vec::new());
        for (s, at) in &serves {
            let noise: Vec<f32> = draw_noise(&mut rng, 1, SIDE)
                .iter()
                .map(|x| x + bit / std)
                .collect();
            // Through the plain path: a hazard-0 view is not available, so feed the offset
            // noise to a stack whose prior is off by passing it as-is.
            let f = nets.generate_planes(s, &[0], noise).unwrap();
            if let Some(b) = Objects::detect(&f).ball {
                shown += 1;
                err.push(((b.0 - at.0).powi(2) + (b.1 - at.1).powi(2)).sqrt());
            }
        }
        err.sort_by(|a, b| a.partial_cmp(b).unwrap());
        let med = err.get(err.len() / 2).copied().unwrap_or(f32::NAN);
        println!(
            "serve events {}: bit {name}: ball shown in {shown}, median error {med:.2}",
            serves.len()
        );
        let mut shown_w = 0;
        for s in &waits {
            let noise: Vec<f32> = draw_noise(&mut rng, 1, SIDE)
                .iter()
                .map(|x| x + bit / std)
                .collect();
            let f = nets.generate_planes(s, &[0], noise).unwrap();
            shown_w += Objects::detect(&f).ball.is_some() as usize;
        }
        println!(
            "wait events {}: bit {name}: ball shown in {shown_w}",
            waits.len()
        );
    }
    let _ = (FRAMES, PIX);
}

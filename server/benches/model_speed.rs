//! The shipped model's own speed in process, the work `bench/dream.py` times through the
//! server: a dream step at batch 1, dream frames/s at batch 8, 16 and 32 (GDM + RP on
//! real Pong states, noise drawn as the server draws it), and the full-tree plan over
//! Pong's distinct actions at depth 1, 2 and 3 with Q′ leaves (as fast as Q's: one Q
//! net per leaf either way);
//! then the GDM's decoder for a tree level of 1, 3 and 9 states with 3 children each,
//! the plain decoder on the repeated encodings against the children's decoder
//! (`Gdm::decode_children`: skip and action shares once per state and per action),
//! alternating call by call, with the ratio, and the rest of such a level (the encoder
//! of its states, the RP and Q′ of their children).
//!
//! ```text
//! cargo bench -p gats-server --bench model_speed -- [--reps 9] [--precision f32|bf16|int8] [--model DIR]
//! ```
//! Prints `ROW <name> <value>` with the same names as `bench/dream.py`'s rows, so that
//! `bench/run` can print each served figure beside this one as a ratio.

mod common;
use clap::ValueEnum;
use common::{arg, median};
use gats_schemas::EnvOptions;
use gats_server::env::{AtariEnv, Rom};
use gats_server::nets::{
    draw_noise, noise, one_hot, signed_frames, Leaf, Nets, Precision, FRAMES, PIX, SIDE,
};
use gats_server::plan::{ActionClasses, FullTree, Planner, Restricted, World};
use rand::SeedableRng;
use rand_pcg::Pcg64;
use std::time::Instant;

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

/// Median milliseconds of `f` over `reps` calls after one warm-up call.
fn time_ms(reps: usize, mut f: impl FnMut()) -> f64 {
    f();
    median(
        (0..reps)
            .map(|_| {
                let t = Instant::now();
                f();
                t.elapsed().as_secs_f64() * 1e3
            })
            .collect(),
    )
}

fn main() -> anyhow::Result<()> {
    gats_server::keep_freed_memory();
    let reps = arg("--reps", 9usize).max(1);
    let precision: String = arg("--precision", "f32".to_string());
    let precision =
        Precision::from_str(&precision, true).map_err(|e| anyhow::anyhow!("--precision: {e}"))?;
    precision.apply()?;
    let default_model = concat!(env!("CARGO_MANIFEST_DIR"), "/../models/pong").to_string();
    let model: String = arg("--model", default_model);
    let (nets, _) = Nets::load(std::path::Path::new(&model))?;

    // 32 states of real play, as a vector env's would be.
    let rom = Rom::locate(None)?;
    let mut env = AtariEnv::new(&rom, EnvOptions::default())?;
    env.reset(Some(5));
    let mut states = Vec::new();
    for t in 0..60 + 32 * 3 {
        env.step([0, 2, 3][(t / 7) % 3])?;
        if t >= 60 && t % 3 == 0 {
            states.extend_from_slice(&env.observation());
        }
    }
    let root = states[..FRAMES * PIX].to_vec();
    println!(
        "# in-process model speed ({precision:?}), {} threads, median of {reps}",
        rayon::current_num_threads()
    );

    let mut rng = Pcg64::seed_from_u64(0);
    let mut dream = |n: usize| {
        let actions: Vec<usize> = (0..n).map(|i| i % nets.num_actions).collect();
        let noise = draw_noise(&mut rng, n, SIDE);
        let out = nets.dream(&states[..n * FRAMES * PIX], &actions, noise);
        drop(out.expect("dream"));
    };
    // The noise planes of a 32-env step (part of every dream row below).
    let mut noise_rng = Pcg64::seed_from_u64(1);
    println!(
        "ROW noise_planes32_ms {:.2}",
        time_ms(reps * 3, || drop(draw_noise(&mut noise_rng, 32, SIDE)))
    );
    println!(
        "ROW dream_step_p50_ms {:.2}",
        time_ms(reps * 3, || dream(1))
    );
    for n in [8, 16, 32] {
        let ms = time_ms(reps, || dream(n));
        println!(
            "ROW dream_vector{n}_frames_per_s {:.0}",
            n as f64 / ms * 1e3
        );
    }

    let classes = ActionClasses::by_effect(&env.action_meanings());
    let model = Restricted {
        model: &nets,
        actions: classes.actions(),
    };
    let values = nets.leaves(Leaf::QPrime);
    let world = World {
        model: &model,
        value: &values,
        gamma: 0.99,
    };
    for depth in 1..=3 {
        let ms = time_ms(reps, || {
            let plan = FullTree { depth }.plan(&root, &world, &mut rng);
            drop(plan.expect("plan"));
        });
        println!("ROW plan_depth{depth}_ms {ms:.1}");
    }

    let acts = classes.actions();
    for p in [1, 3, 9] {
        let x = signed_frames(&states[..p * FRAMES * PIX], p, FRAMES, SIDE, &nets.dev)?;
        let z = noise(&mut rng, p, SIDE, &nets.dev)?;
        let enc = nets.gdm.encode(&x, &z)?;
        let every: Vec<usize> = (0..p).flat_map(|_| acts.iter().copied()).collect();
        let onehot = one_hot(&every, nets.num_actions, &nets.dev)?;
        let (mut plain, mut children) = (Vec::new(), Vec::new());
        for _ in 0..reps * 3 + 1 {
            let t = Instant::now();
            drop(nets.gdm.decode(&enc.repeat_each(acts.len())?, &onehot)?);
            plain.push(t.elapsed().as_secs_f64() * 1e3);
            let t = Instant::now();
            drop(nets.gdm.decode_children(&enc, acts)?);
            children.push(t.elapsed().as_secs_f64() * 1e3);
        }
        let (a, b) = (median(plain[1..].to_vec()), median(children[1..].to_vec()));
        let n = format!("{p}x{}", acts.len());
        println!("ROW decoder_{n}_plain_ms {a:.2}");
        println!("ROW decoder_{n}_children_ms {b:.2}");
        println!("ROW decoder_{n}_speedup {:.2}", a / b);
        // The rest of the level: the encoder, the RP on every child, Q′ on every child
        // (at the last level the children are the leaves).
        let enc_ms = time_ms(reps, || drop(nets.gdm.encode(&x, &z).expect("encode")));
        let kids = states[..p * acts.len() * FRAMES * PIX].to_vec();
        let next = vec![0u8; p * acts.len() * PIX];
        let rp_ms = time_ms(reps, || {
            drop(nets.predict_rewards(&kids, &every, &next).expect("rp"));
        });
        let q_ms = time_ms(reps, || {
            drop(nets.q_values(Leaf::QPrime, &kids).expect("q"));
        });
        println!("ROW encoder_{p}_ms {enc_ms:.2}\nROW rp_{n}_ms {rp_ms:.2}\nROW q_prime_{n}_ms {q_ms:.2}");
    }
    Ok(())
}

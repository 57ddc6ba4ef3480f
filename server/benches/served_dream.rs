//! The serving overhead of the vector dream, measured without the machine's drift: a
//! release `gats-serve` on loopback and the same model loaded in this process, stepped in
//! turns, step by step (which side goes first alternates too). Each round times `--steps`
//! batched dream steps of N sessions through the Rust client (one `env/batch` query per
//! step, answered with the newest frames: the Python vector env's path) and as many
//! in-process `Nets::dream` calls at batch N on the sessions' own states, with the
//! server's noise, each served step beside an in-process one; the ratio is taken within
//! each round, and its median printed.
//!
//! ```text
//! cargo bench -p gats-server --bench served_dream -- [--rounds 9] [--steps 8] [--model DIR]
//! ```
//! Prints `ROW served_vector<N>_frames_per_s <served> <in-process> <speed ratio>` (medians
//! over rounds; the ratio is the median of the rounds' ratios, goal ≥ 0.9) for N = 8, 16,
//! 32, and each round's ratio as a comment. The Python client's own decoding comes on top
//! (`bench/dream.py` against model_speed in `bench/run`).

mod common;
#[path = "../tests/support/mod.rs"]
mod support;

use common::{arg, median};
use gats_client::gats_schemas::{BatchOp, BatchRequest, EnvKind};
use gats_client::{blocking, ConnectOptions};
use gats_server::nets::{draw_noise, Nets, Precision, SIDE};
use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64;
use std::time::{Duration, Instant};

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

fn main() -> anyhow::Result<()> {
    gats_server::keep_freed_memory();
    let rounds = arg("--rounds", 9usize).max(1);
    let steps = arg("--steps", 8usize).max(1);
    let default_model = concat!(env!("CARGO_MANIFEST_DIR"), "/../models/pong").to_string();
    let model: String = arg("--model", default_model);
    // The server's default arithmetic.
    Precision::Auto.apply()?;
    let (nets, _) = Nets::load(std::path::Path::new(&model))?;
    let server = support::Server::start(env!("CARGO_BIN_EXE_gats-serve"), &model, 128);
    let client = blocking::Client::connect(ConnectOptions {
        endpoint: server.endpoint.clone(),
        namespace: "load".into(),
        timeout: Duration::from_secs(60),
        zenoh_config: None,
    })?;
    println!("# served (Rust client, env/batch) against in-process Nets::dream, {rounds} rounds of {steps} steps");
    let mut rng = Pcg64::seed_from_u64(0);
    for n in [8usize, 16, 32] {
        let ids: Vec<u64> = (0..n)
            .map(|_| client.create(EnvKind::Dream, None).map(|c| c.env_id))
            .collect::<Result<_, _>>()?;
        let mut ops: Vec<BatchOp> = ids.iter().map(|&id| BatchOp::reset(id, Some(id))).collect();
        // The in-process states: the sessions' own first observations.
        let mut states = Vec::new();
        for r in client.batch(ops.clone())?.results {
            let ok =
                r.ok.ok_or_else(|| anyhow::anyhow!("reset failed: {:?}", r.error))?;
            states.extend_from_slice(&ok.obs.data);
        }
        // Later resets go on with each session's stream, as a vector env's do (a seed
        // kept in the op would start every episode from the same state).
        for op in ops.iter_mut() {
            op.seed = None;
            op.reset = false;
        }
        let mut served_step = |rng: &mut Pcg64| -> anyhow::Result<()> {
            for op in ops.iter_mut() {
                op.action = Some(rng.gen_range(0..6));
            }
            let reply = client.batch_request(BatchRequest {
                ops: ops.clone(),
                newest_frame: true,
            })?;
            for (op, r) in ops.iter_mut().zip(reply.results) {
                let ok =
                    r.ok.ok_or_else(|| anyhow::anyhow!("step failed: {:?}", r.error))?;
                // Reset a session whose episode ended, as a vector env does.
                op.reset = ok.terminated || ok.truncated;
            }
            Ok(())
        };
        let inproc_step = |rng: &mut Pcg64| -> anyhow::Result<()> {
            let actions: Vec<usize> = (0..n).map(|_| rng.gen_range(0..6)).collect();
            drop(nets.dream(&states, &actions, draw_noise(rng, n, SIDE))?);
            Ok(())
        };
        // Untimed: the first steps after the resets, on both sides.
        for _ in 0..2 {
            served_step(&mut rng)?;
            inproc_step(&mut rng)?;
        }
        let (mut served, mut inproc, mut ratios) = (Vec::new(), Vec::new(), Vec::new());
        for _ in 0..rounds {
            // Step by step, the two sides in turn (which goes first alternating), so that
            // a burst of the machine's other load falls on both.
            let mut secs = [0.0f64; 2];
            for s in 0..steps {
                for side in [s % 2, 1 - s % 2] {
                    let t = Instant::now();
                    if side == 0 {
                        served_step(&mut rng)?;
                    } else {
                        inproc_step(&mut rng)?;
                    }
                    secs[side] += t.elapsed().as_secs_f64();
                }
            }
            let fps = secs.map(|s| (n * steps) as f64 / s);
            served.push(fps[0]);
            inproc.push(fps[1]);
            ratios.push(fps[0] / fps[1]);
        }
        let each: Vec<String> = ratios.iter().map(|r| format!("{r:.2}")).collect();
        println!(
            "ROW served_vector{n}_frames_per_s {:.0} {:.0} {:.2}",
            median(served),
            median(inproc),
            median(ratios)
        );
        println!("# vector {n}: per-round speed ratios {}", each.join(" "));
        for id in ids {
            client.close(id)?;
        }
    }
    Ok(())
}

//! Training throughput (agent steps/s, learning on) of GATS(H) for H = 0, 1, 2 with the
//! authors' hyperparameters except the warm-up and replay size (so that learning starts
//! at once), on real Pong.
//!
//! ```text
//! cargo bench -p gats-server --bench train_throughput -- [--steps 64] [--gan-batch 128] [--ngf 24]
//! ```
//! Prints `ROW train_h<H>_steps_per_s <value>`.

mod common;
use clap::Parser;
use common::arg;
use gats_server::env::Rom;
use gats_server::learn::train::Trainer;
use gats_server::learn::Config;
use std::time::Instant;

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

#[derive(Parser)]
struct Cli {
    #[command(flatten)]
    config: Config,
}

fn main() -> anyhow::Result<()> {
    gats_server::keep_freed_memory();
    let steps: u64 = arg("--steps", 64);
    let (gan, ngf): (String, String) =
        (arg("--gan-batch", "128".into()), arg("--ngf", "24".into()));
    let rom = Rom::locate(None)?;
    let warm = 64u64;
    for depth in [0, 1, 2] {
        let d = depth.to_string();
        let total = (warm + steps).to_string();
        let cfg = Cli::parse_from([
            "gats-train",
            "--depth",
            &d,
            "--steps",
            &total,
            "--learning-starts",
            &warm.to_string(),
            "--replay-capacity",
            "5000",
            "--gan-batch",
            &gan,
            "--ngf",
            &ngf,
            "--eps-start",
            "0.05",
            "--eps-end",
            "0.05",
            "--log-every",
            "16",
            "--ckpt-every",
            "1000000",
        ])
        .config;
        let dir = std::env::temp_dir().join(format!("gats-bench-h{depth}-{}", std::process::id()));
        let mut t = Trainer::new(cfg, &rom, &dir)?;
        while t.step < warm {
            t.train_step()?;
        }
        let start = Instant::now();
        while t.step < warm + steps {
            t.train_step()?;
        }
        println!(
            "ROW train_h{depth}_steps_per_s {:.2}",
            steps as f64 / start.elapsed().as_secs_f64()
        );
        let _ = std::fs::remove_dir_all(dir);
    }
    Ok(())
}

//! `gats-train`: trains GATS(H) on real Pong and evaluates learned models.
//!
//! ```text
//! cargo run --release -p gats-server --bin gats-train -- train --depth 1 --steps 200000 --out runs/h1
//! cargo run --release -p gats-server --bin gats-train -- train --resume runs/h1 --steps 400000
//! cargo run --release -p gats-server --bin gats-train -- eval --model runs/h1
//! ```

use anyhow::Context;
use clap::{Parser, Subcommand};
use gats_server::ckpt::Checkpoint;
use gats_server::env::Rom;
use gats_server::learn::nets::Agent;
use gats_server::learn::train::{device, env_options, Trainer};
use gats_server::learn::{eval, plot, Config};
use rand::SeedableRng;
use std::path::{Path, PathBuf};

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

/// Train and evaluate GATS(H) on Atari Pong.
#[derive(Debug, Parser)]
#[command(version, about)]
struct Args {
    /// The Pong ROM [default: $GATS_ROM, else roms/pong.bin].
    #[arg(long, global = true)]
    rom: Option<PathBuf>,
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Debug, Subcommand)]
enum Cmd {
    /// Train (or continue training) a run.
    Train {
        /// Run directory: checkpoint, CSVs, PNGs.
        #[arg(long, default_value = "runs/gats")]
        out: PathBuf,
        /// Continue the run in this directory (its config is kept; --steps may raise the total).
        #[arg(long)]
        resume: Option<PathBuf>,
        /// No progress bar.
        #[arg(long)]
        quiet: bool,
        #[command(flatten)]
        config: Box<Config>,
    },
    /// Fidelity of a trained model on held-out real episodes; writes eval.csv, eval.png
    /// and the figures into the checkpoint's metadata.
    Eval {
        /// A run, checkpoint or export directory.
        #[arg(long)]
        model: PathBuf,
        /// Held-out episodes to play.
        #[arg(long, default_value_t = 2)]
        episodes: u64,
        /// Cap on held-out agent steps.
        #[arg(long, default_value_t = 4000)]
        max_steps: u64,
        /// Rollout horizon.
        #[arg(long, default_value_t = 8)]
        horizon: usize,
        /// Rollout start points.
        #[arg(long, default_value_t = 128)]
        samples: usize,
        /// Seed of the held-out episodes (kept apart from training seeds).
        #[arg(long, default_value_t = 1_000_003)]
        seed: u64,
    },
    /// Writes the nets gats-serve needs (Q, Q′, GDM, RP) as f16 safetensors with the
    /// metadata and the run's curves, CSVs and frame strips: a servable model directory.
    Export {
        /// A run or checkpoint directory.
        #[arg(long)]
        model: PathBuf,
        /// The model directory to write.
        #[arg(long, default_value = "models/pong")]
        out: PathBuf,
        /// Keep f32 weights (twice the size).
        #[arg(long)]
        f32: bool,
    },
}

/// For `--model` (a run, checkpoint or export directory): the directory holding
/// `meta.json`, and the one holding the run's other files (curves, CSVs, strips) — a
/// checkpoint's run directory, or an export directory itself.
fn model_dirs(model: &Path) -> (PathBuf, PathBuf) {
    let dir = if model.join("meta.json").exists() {
        model.to_path_buf()
    } else {
        gats_server::ckpt::dir_of(model)
    };
    let is_ckpt = dir
        .file_name()
        .is_some_and(|n| n == "ckpt" || n == "ckpt.old");
    let run = match dir.parent() {
        Some(parent) if is_ckpt => parent.to_path_buf(),
        _ => dir.clone(),
    };
    (dir, run)
}

fn main() -> anyhow::Result<()> {
    gats_server::keep_freed_memory();
    tracing_subscriber::fmt()
        .with_writer(std::io::stderr)
        .init();
    let args = Args::parse();
    let rom = Rom::locate(args.rom.as_deref())?;
    match args.cmd {
        Cmd::Train {
            out,
            resume,
            quiet,
            config,
        } => {
            let mut t = match resume {
                Some(dir) => {
                    let steps = std::env::args()
                        .any(|a| a == "--steps")
                        .then_some(config.steps);
                    Trainer::resume(&dir, &rom, steps)
                        .with_context(|| format!("resuming {}", dir.display()))?
                }
                None => {
                    eprintln!(
                        "replay: {} frames, {:.1} GiB at capacity",
                        config.replay_capacity,
                        (config.replay_capacity * 84 * 84) as f64 / (1u64 << 30) as f64
                    );
                    Trainer::new(*config, &rom, &out)?
                }
            };
            let start = std::time::Instant::now();
            t.run(quiet)?;
            let last: Vec<String> = t
                .returns
                .iter()
                .rev()
                .take(5)
                .map(|r| format!("{:+.0}", r.1))
                .collect();
            eprintln!(
                "done: {} steps in {:.0} s; last returns {}",
                t.step,
                start.elapsed().as_secs_f64(),
                last.join(" ")
            );
        }
        Cmd::Eval {
            model,
            episodes,
            max_steps,
            horizon,
            samples,
            seed,
        } => {
            // Only the nets eval uses, so an export directory (no target net, no critic)
            // evaluates as well as a run.
            use gats_server::serve::model::SERVED_NETS;
            let ck = Checkpoint::load(&model, &SERVED_NETS, &[])?;
            let cfg = ck.meta.config.clone();
            let dev = device(cfg.device)?;
            let mut rng = rand_pcg::Pcg64::seed_from_u64(0);
            let agent = Agent::new(&cfg, ck.meta.num_actions, &dev, &mut rng)?;
            gats_server::serve::model::load_served_nets(&agent, &ck, &model)?;
            let (held_out, eps) =
                eval::collect(&agent, &rom, env_options(&cfg), episodes, max_steps, seed)?;
            let f = eval::fidelity(&agent, &held_out, eps, horizon, samples, seed)?;
            let (dir, run) = model_dirs(&model);
            let mut csv = String::from("k,psnr_db,l1,copy_last_psnr_db\n");
            for k in 0..horizon {
                csv.push_str(&format!(
                    "{},{:.3},{:.4},{:.3}\n",
                    k + 1,
                    f.psnr[k],
                    f.l1[k],
                    f.copy_psnr[k]
                ));
            }
            std::fs::write(run.join("eval.csv"), csv)?;
            if let Some(rows) = eval::rollout_strip(&agent, &held_out, horizon, &mut rng)? {
                plot::frame_strip(&run.join("eval.png"), &rows, 84)?;
            }
            let json = serde_json::to_value(&f)?;
            // Record the figures in the checkpoint's metadata (served by gats-serve's info).
            let meta_path = dir.join("meta.json");
            let mut meta: serde_json::Value = serde_json::from_slice(&std::fs::read(&meta_path)?)?;
            meta["fidelity"] = json.clone();
            std::fs::write(&meta_path, serde_json::to_vec_pretty(&meta)?)?;
            println!("{}", serde_json::to_string_pretty(&json)?);
        }
        Cmd::Export { model, out, f32 } => {
            use gats_server::serve::model::SERVED_NETS;
            let ck = Checkpoint::load(&model, &SERVED_NETS, &[])?;
            std::fs::create_dir_all(&out)?;
            let dtype = if f32 {
                candle_core::DType::F32
            } else {
                candle_core::DType::F16
            };
            let mut total = 0u64;
            for name in SERVED_NETS {
                let tensors = ck.tensors[name]
                    .iter()
                    .map(|(k, t)| Ok((k.clone(), t.to_dtype(dtype)?)))
                    .collect::<candle_core::Result<std::collections::HashMap<_, _>>>()?;
                let p = out.join(format!("{name}.safetensors"));
                candle_core::safetensors::save(&tensors, &p)?;
                total += std::fs::metadata(&p)?.len();
            }
            let (dir, run) = model_dirs(&model);
            std::fs::copy(dir.join("meta.json"), out.join("meta.json"))?;
            for f in [
                "curves.png",
                "frames.png",
                "eval.png",
                "eval.csv",
                "metrics.csv",
                "episodes.csv",
            ] {
                if run.join(f).exists() {
                    std::fs::copy(run.join(f), out.join(f))?;
                }
            }
            println!(
                "exported {} (step {}, {:.1} MB of weights) to {}",
                model.display(),
                ck.meta.step,
                total as f64 / 1e6,
                out.display()
            );
        }
    }
    Ok(())
}

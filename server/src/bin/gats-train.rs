//! `gats-train`: trains GATS(H) on real Pong and evaluates learned models.
//!
//! ```text
//! cargo run --release -p gats-server --bin gats-train -- train --depth 1 --steps 200000 --out runs/h1
//! cargo run --release -p gats-server --bin gats-train -- train --resume runs/h1 --steps 400000
//! cargo run --release -p gats-server --bin gats-train -- eval --model runs/h1
//! cargo run --release -p gats-server --bin gats-train -- collect --agent models/pong --out runs/data
//! cargo run --release -p gats-server --bin gats-train -- model --data runs/data --init-from models/pong --out runs/model
//! ```

use anyhow::Context;
use clap::{Parser, Subcommand};
use gats_server::env::Rom;
use gats_server::learn::metrics::EvalRow;
use gats_server::learn::train::{env_options, Trainer};
use gats_server::learn::RunCheckpoint;
use gats_server::learn::{eval, plot, stages, Config};
use gats_server::nets::{Leaf, Nets, Precision};
use gats_server::sim::NetSim;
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
    /// The nets' arithmetic in eval, play and plan-check (bf16: AMX tiles, f32
    /// accumulation; int8: AVX-512 VNNI, i32 sums; eval plays its held-out games in f32
    /// and rolls out under it); training is always f32.
    #[arg(long, global = true, value_enum, default_value_t = Precision::F32)]
    precision: Precision,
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
        #[arg(long, conflicts_with = "init_from")]
        resume: Option<PathBuf>,
        /// Start the nets from an exported model or a run (every net it holds; the target
        /// net from its Q): a warm start for value learning in stages.
        #[arg(long)]
        init_from: Option<PathBuf>,
        /// No progress bar.
        #[arg(long)]
        quiet: bool,
        #[command(flatten)]
        config: Box<Config>,
    },
    /// Plays real Pong with the mixed policy (an agent's greedy Q, the ball tracker and
    /// random actions, in stretches of 32 steps) and writes the transitions as a dataset
    /// (dataset.bin, dataset.json) for `gats-train model`.
    Collect {
        /// The dataset directory.
        #[arg(long, default_value = "runs/data")]
        out: PathBuf,
        /// An exported model or run whose Q plays the agent's stretches (without one: the
        /// tracker plays them).
        #[arg(long)]
        agent: Option<PathBuf>,
        /// Transitions to collect.
        #[arg(long, default_value_t = 100_000)]
        steps: u64,
        /// Seed of the resets and of the policy's draws.
        #[arg(long, default_value_t = 5)]
        seed: u64,
        /// Sticky-action probability (0 = the paper's deterministic Pong; v5: 0.25).
        #[arg(long, default_value_t = 0.0)]
        repeat_action_probability: f64,
        /// No progress bar.
        #[arg(long)]
        quiet: bool,
    },
    /// Trains the model (GDM + critic + RP + Q′) on a collected dataset with Q frozen: the
    /// recipe's model stage.
    Model {
        /// Run directory: checkpoint, metrics.csv, curves.png, frames.png.
        #[arg(long, default_value = "runs/model")]
        out: PathBuf,
        /// The dataset directory (`gats-train collect`).
        #[arg(long, required_unless_present = "resume")]
        data: Option<PathBuf>,
        /// Start the nets from an exported model or a run (its Q is the frozen Q).
        #[arg(long)]
        init_from: Option<PathBuf>,
        /// Then take Q from this export or run instead (a value stage's), copied into the
        /// target net and into Q′, which the stage fine-tunes on generated frames.
        #[arg(long)]
        q_from: Option<PathBuf>,
        /// Continue the stage in this directory (--updates may raise the total).
        #[arg(long, conflicts_with_all = ["data", "init_from", "q_from"])]
        resume: Option<PathBuf>,
        /// Model updates in total.
        #[arg(long, default_value_t = 1500)]
        updates: u64,
        /// Model updates between metric rows.
        #[arg(long, default_value_t = 10)]
        row_every: u64,
        /// Model updates between checkpoints (with curves and a frame strip); a multiple
        /// of --row-every.
        #[arg(long, default_value_t = 100)]
        save_every: u64,
        /// No progress bar.
        #[arg(long)]
        quiet: bool,
        #[command(flatten)]
        config: Box<Config>,
    },
    /// Fidelity of a trained model on held-out real play (agent, ball tracker and random
    /// actions mixed): object-level and pixel errors per rollout step beside copying,
    /// RP mistakes, the Q gap, and long-horizon play in the dream beside the real env.
    /// Writes eval.csv (per step k), eval_play.csv (dream vs real), eval.png (the errors
    /// against k), eval_frames.png (a rollout) and the figures into meta.json.
    Eval(EvalArgs),
    /// Plays real Pong episodes greedily on the learned model's planner (depth 0: on the
    /// value net alone) and reports their returns; writes play_depth<H>.csv (with Q′
    /// leaves: play_depth<H>_qprime.csv) beside the model.
    Play {
        /// A run, checkpoint or export directory.
        #[arg(long)]
        model: PathBuf,
        /// Planning depth H (0: greedy on the value net).
        #[arg(long, default_value_t = 0)]
        depth: usize,
        /// Value the leaves with Q′ (as `gats-serve --leaves q-prime` does) instead of Q.
        #[arg(long)]
        q_prime: bool,
        /// Plan in the learned model or in the true game (the emulator: the bound on
        /// what any model can reach with these leaf values).
        #[arg(long, value_enum, default_value_t = eval::PlayWorld::Model)]
        world: eval::PlayWorld,
        /// Expand every action, not one per distinct effect (FIRE variants apart).
        #[arg(long)]
        all_actions: bool,
        /// Episodes, reset seeds --seed, --seed + 1, ….
        #[arg(long, default_value_t = 10)]
        episodes: u64,
        /// First reset seed (kept apart from training seeds).
        #[arg(long, default_value_t = 9001)]
        seed: u64,
        /// Sticky-action probability (v5: 0.25).
        #[arg(long, default_value_t = 0.25)]
        repeat_action_probability: f64,
        /// Truncate each episode after this many agent steps.
        #[arg(long)]
        max_episode_steps: Option<u64>,
    },
    /// Splits depth-1 plan values into reward and leaf terms against the true game (the
    /// emulator) on states of Q-greedy real play: `plan_check.csv` (one row per state and
    /// action) and a summary of each term's error beside the signal a plan must resolve.
    PlanCheck {
        /// A run, checkpoint or export directory.
        #[arg(long)]
        model: PathBuf,
        /// Value the leaves with Q′ instead of Q.
        #[arg(long)]
        q_prime: bool,
        /// Episodes, reset seeds --seed, --seed + 1, ….
        #[arg(long, default_value_t = 1)]
        episodes: u64,
        /// First reset seed (kept apart from training seeds).
        #[arg(long, default_value_t = 9001)]
        seed: u64,
        /// Sticky-action probability of the play the states come from.
        #[arg(long, default_value_t = 0.0)]
        repeat_action_probability: f64,
        /// Truncate each episode after this many agent steps.
        #[arg(long)]
        max_episode_steps: Option<u64>,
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
    /// Cuts a model directory's GDM to a narrower width (the channels the net leans on
    /// most, group by group: `nets::prune`) and writes a model directory of it beside the
    /// same Q, Q′ and RP, the start of a model stage (`model --init-from OUT --ngf NGF`)
    /// that fine-tunes a faster generator. The cut GDM itself is not yet a good one.
    Prune {
        /// An export directory.
        #[arg(long)]
        model: PathBuf,
        /// The narrower width.
        #[arg(long)]
        ngf: usize,
        /// The model directory to write.
        #[arg(long)]
        out: PathBuf,
    },
    /// Measures the serve latent's clock (the chance that the ball comes back, by how
    /// long it has been gone) on a dataset and writes it into a model directory's
    /// `meta.json`: a model trained with the serve latent before the clock existed then
    /// serves on time. The GDM is untouched; model stages measure it themselves.
    ServeClock {
        /// An export directory whose GDM has the serve latent.
        #[arg(long)]
        model: PathBuf,
        /// The dataset the model was trained on (`gats-train collect`).
        #[arg(long)]
        data: PathBuf,
    },
}

/// The nets of `model` and the real env's options for playing them.
fn play_setup(
    model: &Path,
    repeat_action_probability: f64,
    max_episode_steps: Option<u64>,
) -> anyhow::Result<(Nets, gats_schemas::EnvOptions)> {
    let (nets, _) = Nets::load(model)?;
    let opts = gats_schemas::EnvOptions {
        repeat_action_probability,
        max_episode_steps,
        ..gats_schemas::EnvOptions::default()
    };
    Ok((nets, opts))
}

/// A spinner counting steps, with `msg` beside it.
fn spinner(msg: String) -> indicatif::ProgressBar {
    let bar = indicatif::ProgressBar::new_spinner();
    bar.set_style(
        indicatif::ProgressStyle::with_template("{spinner} {pos} steps {per_sec} {msg}")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_spinner()),
    );
    bar.set_message(msg);
    bar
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

/// What `gats-train eval` measures.
#[derive(Debug, clap::Args)]
struct EvalArgs {
    /// A run, checkpoint or export directory.
    #[arg(long)]
    model: PathBuf,
    /// Held-out episodes to play.
    #[arg(long, default_value_t = 2)]
    episodes: u64,
    /// Cap on held-out agent steps.
    #[arg(long, default_value_t = 4000)]
    max_steps: u64,
    /// Rollout horizon (steps after a sync).
    #[arg(long, default_value_t = 16)]
    horizon: usize,
    /// Rollout start points.
    #[arg(long, default_value_t = 256)]
    samples: usize,
    /// Agent steps of long-horizon play in the dream and in the real env (0: none).
    #[arg(long, default_value_t = 5000)]
    play_steps: u64,
    /// Sticky-action probability of the held-out play [default: the model's own].
    #[arg(long)]
    repeat_action_probability: Option<f64>,
    /// Seed of the held-out episodes (kept apart from training seeds).
    #[arg(long, default_value_t = 1_000_003)]
    seed: u64,
    /// Held-out plays pooled, play i from seed + i·1,000,000: `--samples` rollouts from
    /// each, medians over all of them (one play's figures move by a third between seeds).
    #[arg(long, default_value_t = 3, value_parser = clap::value_parser!(u64).range(1..=16))]
    plays: u64,
}

/// The seed of held-out play `i` of `gats-train eval`.
fn play_seed(seed: u64, i: u64) -> u64 {
    seed + i * 1_000_000
}

/// `gats-train eval`: see [`Cmd::Eval`].
fn evaluate(rom: &Rom, a: EvalArgs) -> anyhow::Result<()> {
    let model = a.model.as_path();
    // The nets gats-serve loads, loaded as it loads them: an export directory (no target
    // net, no critic) evaluates as well as a run.
    let (nets, _) = Nets::load(model)?;
    let cfg = RunCheckpoint::load(model, &[], &[])?.meta.config;
    let mut opts = env_options(&cfg);
    if let Some(p) = a.repeat_action_probability {
        opts.repeat_action_probability = p;
    }
    let agent = &nets;
    // The held-out plays are the data every precision is judged on: played in f32 (the
    // agent's arithmetic would otherwise change the states), the rollouts in `--precision`.
    let precision = Precision::current();
    Precision::F32.apply()?;
    let plays = (0..a.plays)
        .map(|i| {
            let seed = play_seed(a.seed, i);
            eval::collect(agent, rom, opts.clone(), a.episodes, a.max_steps, seed)
        })
        .collect::<anyhow::Result<Vec<_>>>()?;
    precision.apply()?;
    let f = eval::fidelity(agent, &plays, a.horizon, a.samples, a.seed)?;
    let held_out = &plays[0].0;
    let (dir, run) = model_dirs(model);
    let mut csv = format!("{}\n", EvalRow::header());
    for k in 0..a.horizon {
        let row = EvalRow {
            k: (k + 1) as f64,
            ball_px: f.ball_px[k],
            copy_ball_px: f.copy_ball_px[k],
            ball_presence: f.ball_presence[k],
            copy_ball_presence: f.copy_ball_presence[k],
            player_px: f.player_px[k],
            copy_player_px: f.copy_player_px[k],
            opponent_px: f.opponent_px[k],
            copy_opponent_px: f.copy_opponent_px[k],
            changed_l1: f.changed_l1[k],
            copy_changed_l1: f.copy_changed_l1[k],
            psnr_db: f.psnr[k],
            copy_psnr_db: f.copy_psnr[k],
            l1: f.l1[k],
            ball_lost: f.ball_lost[k],
            ball_kept: f.ball_kept[k],
            copy_ball_kept: f.copy_ball_kept[k],
            serve_early: f.serve_early[k],
            serve_late: f.serve_late[k],
            copy_serve_late: f.copy_serve_late[k],
        };
        csv.push_str(&format!("{}\n", row.csv()));
    }
    std::fs::write(run.join("eval.csv"), csv)?;
    let by_k = |v: &[f64]| -> Vec<(f64, f64)> {
        v.iter()
            .enumerate()
            .map(|(k, &y)| ((k + 1) as f64, y))
            .collect()
    };
    let vs_copy = |title, y_label, m: &[f64], c: &[f64]| plot::Panel {
        title,
        x_label: "rollout step k after a sync",
        y_label,
        series: vec![("model", by_k(m)), ("copy the synced frame", by_k(c))],
    };
    plot::charts(
        &run.join("eval.png"),
        &[
            vs_copy(
                "Ball centroid error (median)",
                "px",
                &f.ball_px,
                &f.copy_ball_px,
            ),
            vs_copy(
                "Ball presence agreement",
                "share",
                &f.ball_presence,
                &f.copy_ball_presence,
            ),
            vs_copy(
                "Ball kept past its exit (presence misses)",
                "share of rollouts",
                &f.ball_kept,
                &f.copy_ball_kept,
            ),
            vs_copy(
                "Serve drawn late or not at all (presence misses)",
                "share of rollouts",
                &f.serve_late,
                &f.copy_serve_late,
            ),
            plot::Panel {
                title: "Ball lost in flight, serve drawn early (presence misses)",
                x_label: "rollout step k after a sync",
                y_label: "share of rollouts",
                series: vec![
                    ("ball lost", by_k(&f.ball_lost)),
                    ("serve early", by_k(&f.serve_early)),
                ],
            },
            vs_copy(
                "Player paddle error (median)",
                "px",
                &f.player_px,
                &f.copy_player_px,
            ),
            vs_copy(
                "L1 on the pixels that changed since the sync",
                "0..255",
                &f.changed_l1,
                &f.copy_changed_l1,
            ),
        ],
    )?;
    let mut rng = rand_pcg::Pcg64::seed_from_u64(a.seed);
    if let Some(strip) = eval::rollout_strip(agent, held_out, a.horizon, &mut rng)? {
        plot::frame_strip(&run.join("eval_frames.png"), &strip, 84)?;
    }
    let mut json = serde_json::to_value(&f)?;
    if a.play_steps > 0 {
        let sim = NetSim::load(model)?;
        let q = |o: &[u8]| -> anyhow::Result<Vec<f32>> {
            let mut v = sim
                .values(o.to_vec(), Leaf::Q)
                .map_err(anyhow::Error::msg)?;
            Ok(v.remove(0))
        };
        let played = eval::long_horizon(&sim, q, rom, opts.clone(), a.play_steps, a.seed)?;
        let mut csv = String::from(
            "env,steps,player_points_per_1k,opponent_points_per_1k,mean_rally_steps,ball_share,off_background_px,episodes\n",
        );
        for (name, p) in [
            ("dream", played.dream),
            ("dream_argmax_reward", played.dream_argmax),
            ("real", played.real),
        ] {
            csv.push_str(&format!(
                "{name},{},{:.3},{:.3},{:.2},{:.4},{:.2},{}\n",
                p.steps,
                p.player_points_per_1k,
                p.opponent_points_per_1k,
                p.mean_rally_steps,
                p.ball_share,
                p.off_background_px,
                p.episodes
            ));
            for (k, v) in serde_json::to_value(p)?.as_object().into_iter().flatten() {
                json[format!("{name}_{k}")] = v.clone();
            }
        }
        std::fs::write(run.join("eval_play.csv"), csv)?;
        let [dreamed, real] = played.snapshots;
        plot::frame_strip(
            &run.join("eval_long.png"),
            &plot::Strip {
                title: "Long-horizon play, one policy: the self-fed dream and the real game",
                columns: eval::SNAPSHOT_STEPS
                    .iter()
                    .map(|t| format!("step {t}"))
                    .collect(),
                rows: vec![("dream", dreamed), ("real", real)],
            },
            84,
        )?;
    }
    json["eval_repeat_action_probability"] = opts.repeat_action_probability.into();
    // Record the figures in the checkpoint's metadata (served by gats-serve's info).
    let meta_path = dir.join("meta.json");
    let mut meta: serde_json::Value = serde_json::from_slice(&std::fs::read(&meta_path)?)?;
    meta["fidelity"] = json.clone();
    std::fs::write(&meta_path, serde_json::to_vec_pretty(&meta)?)?;
    println!("{}", serde_json::to_string_pretty(&json)?);
    Ok(())
}

/// Whether the train/model subcommand's flag `id` was given on the command line (not
/// its default): `--steps N` and `--steps=N` alike.
fn given(id: &str) -> bool {
    use clap::CommandFactory;
    let m = Args::command().get_matches();
    m.subcommand()
        .and_then(|(_, sub)| sub.value_source(id))
        .is_some_and(|s| s == clap::parser::ValueSource::CommandLine)
}

fn main() -> anyhow::Result<()> {
    gats_server::keep_freed_memory();
    gats_server::init_logging("info");
    let args = Args::parse();
    let infers = matches!(
        args.cmd,
        Cmd::Eval(_) | Cmd::Play { .. } | Cmd::PlanCheck { .. }
    );
    anyhow::ensure!(
        infers || args.precision == Precision::F32,
        "--precision applies to eval, play and plan-check; training is f32"
    );
    args.precision.apply()?;
    let rom = Rom::locate(args.rom.as_deref())?;
    match args.cmd {
        Cmd::Train {
            out,
            resume,
            init_from,
            quiet,
            config,
        } => {
            let mut t = match resume {
                Some(dir) => {
                    let steps = given("steps").then_some(config.steps);
                    Trainer::resume(&dir, &rom, steps)
                        .with_context(|| format!("resuming {}", dir.display()))?
                }
                None => {
                    eprintln!(
                        "replay: {} frames, {:.1} GiB at capacity",
                        config.replay_capacity,
                        (config.replay_capacity * 84 * 84) as f64 / (1u64 << 30) as f64
                    );
                    let t = Trainer::new(*config, &rom, &out)?;
                    if let Some(dir) = init_from {
                        let nets = stages::warm_start(&t.agent, &dir)?;
                        eprintln!("warm start from {}: {}", dir.display(), nets.join(", "));
                    }
                    t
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
        Cmd::Collect {
            out,
            agent,
            steps,
            seed,
            repeat_action_probability,
            quiet,
        } => {
            let served = agent.as_ref().map(|dir| Nets::load(dir)).transpose()?;
            let opts = gats_schemas::EnvOptions {
                repeat_action_probability,
                ..gats_schemas::EnvOptions::default()
            };
            let player = served
                .as_ref()
                .zip(agent.as_deref())
                .map(|((nets, _), p)| (nets, p));
            let info = stages::collect(&rom, player, opts, steps, seed, &out, quiet)?;
            println!("{}", serde_json::to_string_pretty(&info)?);
        }
        Cmd::Model {
            out,
            data,
            init_from,
            q_from,
            resume,
            updates,
            row_every,
            save_every,
            quiet,
            config,
        } => {
            let mut stage = match (resume, data) {
                (Some(dir), _) => {
                    stages::ModelStage::resume(&dir, given("updates").then_some(updates))
                        .with_context(|| format!("resuming {}", dir.display()))?
                }
                (None, Some(data)) => {
                    let inputs = stages::StageInputs {
                        data: &data,
                        init_from: init_from.as_deref(),
                        q_from: q_from.as_deref(),
                        updates,
                    };
                    stages::ModelStage::new(*config, inputs, &out)?
                }
                (None, None) => anyhow::bail!("--data or --resume is needed"),
            };
            let start = std::time::Instant::now();
            stage.run(row_every, save_every, quiet)?;
            eprintln!(
                "done: {} model updates in {:.0} s",
                stage.updates,
                start.elapsed().as_secs_f64()
            );
        }
        Cmd::Eval(args) => evaluate(&rom, args)?,
        Cmd::Play {
            model,
            depth,
            q_prime,
            world,
            all_actions,
            episodes,
            seed,
            repeat_action_probability,
            max_episode_steps,
        } => {
            let (nets, opts) = play_setup(&model, repeat_action_probability, max_episode_steps)?;
            let bar = spinner(format!(
                "{episodes} episodes at depth {depth} in the {}",
                world.name()
            ));
            let spec = eval::PlaySpec {
                depth,
                leaf: if q_prime { Leaf::QPrime } else { Leaf::Q },
                episodes,
                seed,
                world,
                all_actions,
            };
            let played = eval::play(&nets, &rom, opts, spec, || bar.inc(1))?;
            bar.finish_and_clear();
            let (_, run) = model_dirs(&model);
            let mut csv = String::from("seed,depth,leaves,world,sticky,return,steps\n");
            for e in &played {
                csv.push_str(&format!(
                    "{},{depth},{},{},{repeat_action_probability},{},{}\n",
                    e.seed,
                    if q_prime { "q_prime" } else { "q" },
                    world.name(),
                    e.ret,
                    e.steps
                ));
            }
            let leaves = if q_prime { "_qprime" } else { "" };
            let in_game = match world {
                eval::PlayWorld::Model => String::new(),
                other => format!("_{}", other.name()),
            };
            std::fs::write(
                run.join(format!("play_depth{depth}{leaves}{in_game}.csv")),
                csv,
            )?;
            let mean = played.iter().map(|e| e.ret).sum::<f64>() / played.len().max(1) as f64;
            println!(
                "depth {depth}: mean return {mean:+.2} over {} episodes ({})",
                played.len(),
                played
                    .iter()
                    .map(|e| format!("{:+}", e.ret))
                    .collect::<Vec<_>>()
                    .join(" ")
            );
        }
        Cmd::PlanCheck {
            model,
            q_prime,
            episodes,
            seed,
            repeat_action_probability,
            max_episode_steps,
        } => {
            use gats_server::learn::plancheck;
            let (nets, opts) = play_setup(&model, repeat_action_probability, max_episode_steps)?;
            let bar = spinner(format!(
                "{episodes} episodes, depth 1 in the model and the game"
            ));
            let leaf = if q_prime { Leaf::QPrime } else { Leaf::Q };
            let rows =
                plancheck::plan_check(&nets, &rom, opts, leaf, episodes, seed, || bar.inc(1))?;
            bar.finish_and_clear();
            let mut csv = String::from(
                "episode,step,action,q,p_minus,p_zero,p_plus,p_terminal,leaf,true_reward,true_terminal,true_leaf\n",
            );
            for r in &rows {
                for i in 0..r.actions.len() {
                    let p = r.predicted[i];
                    csv.push_str(&format!(
                        "{},{},{},{},{},{},{},{},{},{},{},{}\n",
                        r.episode,
                        r.step,
                        r.actions[i],
                        r.q[r.actions[i]],
                        p.probs[0],
                        p.probs[1],
                        p.probs[2],
                        p.p_terminal,
                        r.leaf[i],
                        r.true_reward[i],
                        r.true_terminal[i] as u8,
                        r.true_leaf[i]
                    ));
                }
            }
            let (_, run) = model_dirs(&model);
            let name = if q_prime {
                "plan_check_qprime"
            } else {
                "plan_check"
            };
            std::fs::write(run.join(format!("{name}.csv")), csv)?;
            let summary = plancheck::summarise(&rows, 0.99);
            let json = serde_json::to_string_pretty(&summary)?;
            std::fs::write(run.join(format!("{name}.json")), &json)?;
            println!("{json}");
        }
        Cmd::ServeClock { model, data } => {
            let clock = stages::write_serve_clock(&model, &data)?;
            eprintln!(
                "{}: serve clock after a point {:?}, after a reset {:?}",
                model.display(),
                stages::clock_row(&clock.after_point),
                stages::clock_row(&clock.after_reset)
            );
        }
        Cmd::Prune { model, ngf, out } => {
            let mb = stages::write_pruned(&model, ngf, &out)?;
            println!(
                "{}: GDM cut to ngf {ngf}, {mb:.1} MB of weights in {}",
                model.display(),
                out.display()
            );
        }
        Cmd::Export { model, out, f32 } => {
            use gats_server::nets::bundle::{served_checkpoint, SERVED_NETS};
            // A run's GDM is exported as it is served: its moving average where it has one.
            let ck: RunCheckpoint = served_checkpoint(&model)?;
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
                "eval_frames.png",
                "eval_play.csv",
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

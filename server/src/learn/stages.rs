//! The training recipe's stages besides Algorithm 1 (`train.rs`), each short enough for a
//! 2-core machine and continued from small artifacts:
//!
//! - [`warm_start`]: nets of an exported model (or a run) copied into a fresh agent
//!   (`gats-train train --init-from DIR`, `gats-train model --init-from DIR`);
//! - [`collect`]: a dataset of real transitions played by [`MixedPolicy`] (the agent, the
//!   ball tracker and random actions), reproducible from its seed and policy
//!   (`gats-train collect`);
//! - [`ModelStage`]: GDM + critic + RP + Q′ trained on such a dataset with Q frozen
//!   (`gats-train model`), the same updates as Algorithm 1's model step, with progress,
//!   CSV, PNG curves and exact resume.

use super::eval::{record, MixedPolicy, Shares};
use super::meta::{Meta, RunCheckpoint};
use super::metrics::{ModelRow, Table};
use super::nets::{
    Agent, Chains, Leaf, ModelData, ModelStats, Optimisers, FRAMES, NET_NAMES, SIDE,
};
use super::plot;
use super::replay::Replay;
use super::train::{
    device, learning_state, load_chains, load_learning_checkpoint, load_learning_state,
    model_means, stats_mean, TrainResult, CHAINS_BLOB,
};
use super::Config;
use crate::ckpt::{self, Checkpoint};
use crate::env::{AtariEnv, Rom};
use crate::nets::bundle::{average_as_gdm, GDM_EMA};
use crate::nets::latent::{Absence, Clock, Survey};
use crate::nets::Nets;
use rand::SeedableRng;
use rand_pcg::Pcg64;
use serde::{Deserialize, Serialize};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// Copies every net of [`NET_NAMES`] that `dir` (an export, a run or a checkpoint
/// directory) holds into `agent`; the target net takes Q's weights where `dir` has no
/// target net of its own, and the GDM is the one served (a run's moving average of it,
/// where it keeps one); a critic of other shapes than the agent's is left out (it starts
/// afresh). Returns the names loaded; an error if `dir` has no Q.
pub fn warm_start(agent: &Agent, dir: &Path) -> TrainResult<Vec<&'static str>> {
    let ck_dir = checkpoint_dir(dir);
    let mut present: Vec<&'static str> = NET_NAMES
        .iter()
        .copied()
        .filter(|n| ck_dir.join(format!("{n}.safetensors")).exists())
        .collect();
    if !present.contains(&"q") {
        anyhow::bail!("{}: no q.safetensors to start from", ck_dir.display());
    }
    let mut ck = RunCheckpoint::load_with(&ck_dir, &present, &[GDM_EMA], &[])?;
    average_as_gdm(&mut ck);
    // A run's critic is shaped by its `--critic-step` and `--rollout-len` (its action
    // input): one that does not fit this stage's starts afresh, as from an export.
    if present.contains(&"critic") {
        let vars = agent.var_map("critic").expect("the agent has a critic");
        if !ckpt::fits(vars, &ck.tensors["critic"]) {
            tracing::warn!(
                "{}: its critic has other shapes than this stage's (--critic-step, --rollout-len): the critic starts afresh",
                ck_dir.display()
            );
            present.retain(|n| *n != "critic");
        }
    }
    for name in &present {
        let vars = agent
            .var_map(name)
            .ok_or_else(|| anyhow::anyhow!("no net {name}"))?;
        ckpt::load_into(vars, &ck.tensors[*name], name)
            .map_err(|e| anyhow::anyhow!("warm start from {}: {e}", ck_dir.display()))?;
    }
    if !present.contains(&"q_target") {
        agent.sync_target()?;
    }
    Ok(present)
}

/// The directory holding the nets: `dir` itself (an export or a checkpoint) or a run's
/// `ckpt/`.
fn checkpoint_dir(dir: &Path) -> PathBuf {
    if dir.join("meta.json").exists() {
        dir.to_path_buf()
    } else {
        ckpt::dir_of(dir)
    }
}

/// How a dataset was made (`dataset.json` beside `dataset.bin`).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct DatasetInfo {
    /// Transitions stored.
    pub steps: u64,
    /// Actions of the env (the nets' output size).
    pub num_actions: usize,
    /// Seed of the env resets and the policy's draws.
    pub seed: u64,
    /// Sticky-action probability of the env.
    pub repeat_action_probability: f64,
    /// The agent whose Q the policy used (none: tracker and random only).
    pub agent: Option<PathBuf>,
    /// The policy's shares of agent, tracker and random stretches.
    pub shares: Shares,
    /// Episodes begun.
    pub episodes: u64,
    /// Points won by the player and by the opponent.
    pub points: (u64, u64),
    /// md5 of `dataset.bin`, checked by the stages that read it.
    pub md5: String,
}

/// Plays `steps` real steps with [`MixedPolicy`] (`agent`'s Q in its agent stretches;
/// without an agent those stretches go to the tracker) and writes `out/dataset.bin` (the
/// transitions) and `out/dataset.json` ([`DatasetInfo`]).
pub fn collect(
    rom: &Rom,
    agent: Option<(&Nets, &Path)>,
    opts: gats_schemas::EnvOptions,
    steps: u64,
    seed: u64,
    out: &Path,
    quiet: bool,
) -> TrainResult<DatasetInfo> {
    let mut env = AtariEnv::new(rom, opts.clone())?;
    let num_actions = env.num_actions();
    let shares = if agent.is_some() {
        Shares::default()
    } else {
        Shares {
            agent: 0.0,
            ..Shares::default()
        }
    };
    let mut policy = MixedPolicy::with_shares(num_actions, seed, shares);
    let mut replay = Replay::new(steps as usize + 1024, SIDE, FRAMES);
    let q = |o: &[u8]| match agent {
        Some((agent, _)) => Ok(agent.q_values(Leaf::Q, o)?.remove(0)),
        None => anyhow::bail!("no agent"),
    };
    let bar = progress(steps, quiet, "steps");
    let played = record(
        &mut env,
        &mut policy,
        q,
        &mut replay,
        seed,
        |t| t.steps >= steps,
        || bar.inc(1),
    )?;
    bar.finish();
    std::fs::create_dir_all(out)?;
    let bytes = replay.to_bytes();
    std::fs::write(out.join("dataset.bin"), &bytes)?;
    let info = DatasetInfo {
        steps,
        num_actions,
        seed,
        repeat_action_probability: opts.repeat_action_probability,
        agent: agent.map(|(_, p)| p.to_path_buf()),
        shares,
        episodes: played.ended + 1,
        points: (played.won, played.lost),
        md5: format!("{:x}", md5::compute(&bytes)),
    };
    std::fs::write(out.join("dataset.json"), serde_json::to_vec_pretty(&info)?)?;
    Ok(info)
}

/// Reads a dataset written by [`collect`], checking it against its md5.
pub fn load_dataset(dir: &Path) -> TrainResult<(Replay, DatasetInfo)> {
    let info: DatasetInfo = serde_json::from_slice(&std::fs::read(dir.join("dataset.json"))?)
        .map_err(|e| anyhow::anyhow!("{}: {e}", dir.join("dataset.json").display()))?;
    let bytes = std::fs::read(dir.join("dataset.bin"))?;
    let md5 = format!("{:x}", md5::compute(&bytes));
    if md5 != info.md5 {
        anyhow::bail!(
            "{}: md5 {md5}, dataset.json says {}",
            dir.join("dataset.bin").display(),
            info.md5
        );
    }
    let replay = Replay::from_bytes(&bytes).map_err(anyhow::Error::msg)?;
    Ok((replay, info))
}

/// Times of a dataset's ball events, around which model stages draw rollouts.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct BallEvents {
    /// Serves: the stack hides the ball, the next frame shows it.
    pub serves: Vec<u64>,
    /// Exits: the newest frame shows the ball and the next five do not (it left the
    /// playfield for a point; a ball lost for a frame or two behind a paddle is none).
    pub exits: Vec<u64>,
}

/// One pass over a dataset for the serve latent ([`crate::nets::latent::Survey`]): each
/// transition with how long the ball had been gone, counted from the episode's start
/// (the replay keeps whole episodes), and the times of the serves and exits.
pub fn survey(replay: &Replay) -> (Survey, BallEvents) {
    let mut survey = Survey::default();
    let mut events = BallEvents::default();
    let mut last: Option<(u64, Absence)> = None;
    for (t, stack, next) in replay.transitions() {
        let absence = if replay.is_start(t) {
            Some(Absence::at_reset(replay.frame(t)))
        } else {
            match last {
                Some((p, a)) if p + 1 == t => Some(a.then(replay.frame(t))),
                _ => Absence::of_stack(&stack),
            }
        };
        if survey.add(&stack, next, absence) {
            events.serves.push(t);
        }
        if absence.is_some_and(|a| a.frames == FRAMES as u16 + 1 && !a.since_reset) {
            // Counted on from the frame at t − 5, the last to show the ball.
            events.exits.push(t - FRAMES as u64 - 1);
        }
        last = absence.map(|a| (t, a));
    }
    (survey, events)
}

/// The serve latent's prior from a dataset's [`survey`] into `cfg` (hazard, clock, and
/// the ways with `--gdm-serve-ways`), printed beside what it rests on; an error where the
/// data never hides the ball, never serves, or (for the ways) has no serve.
fn serve_prior(cfg: &mut Config, survey: &Survey, dir: &Path) -> TrainResult<()> {
    let Some((h, hidden)) = survey.hazard().filter(|(h, _)| *h > 0.0 && *h < 1.0) else {
        anyhow::bail!(
            "{}: --gdm-serve-latent needs data where a hidden ball sometimes comes back (hidden-ball stacks and hazard: {:?})",
            dir.display(),
            survey.hazard()
        );
    };
    eprintln!(
        "serve latent: the ball comes back after {hidden} hidden-ball stacks of {} at a hazard of {h:.4}",
        dir.display()
    );
    cfg.gdm_serve_hazard = h;
    cfg.gdm_serve_clock = survey.clock();
    eprintln!(
        "serve latent: by frames gone, after a point {:?}, after a reset {:?}",
        clock_row(&cfg.gdm_serve_clock.after_point),
        clock_row(&cfg.gdm_serve_clock.after_reset)
    );
    if cfg.gdm_serve_ways {
        let Some((ways, n)) = survey.directions() else {
            anyhow::bail!("{}: --gdm-serve-ways needs data with serves", dir.display());
        };
        eprintln!(
            "serve latent: after {n} serves of {} the ball went right-down, right-up, left-down, left-up {ways:?}",
            dir.display()
        );
        cfg.gdm_serve_directions = ways;
    }
    Ok(())
}

/// `gats-train serve-clock`: the clock measured on the dataset in `data` written into
/// the `meta.json` of the model directory `model`, whose GDM has the serve latent; the
/// rest of the file is kept as it was. The clock, or why not.
pub fn write_serve_clock(model: &Path, data: &Path) -> TrainResult<Clock> {
    let path = model.join("meta.json");
    let mut meta: serde_json::Value = serde_json::from_slice(&std::fs::read(&path)?)?;
    let hazard = meta["config"]["gdm_serve_hazard"].as_f64().unwrap_or(0.0);
    anyhow::ensure!(
        hazard > 0.0,
        "{}: the GDM has no serve latent (gdm_serve_hazard {hazard})",
        path.display()
    );
    let (replay, _) = load_dataset(data)?;
    let clock = survey(&replay).0.clock();
    anyhow::ensure!(
        clock.is_on(),
        "{}: no hidden ball of known absence to time",
        data.display()
    );
    meta["config"]["gdm_serve_clock"] = serde_json::to_value(clock)?;
    // Checked as the server will load it, before anything is written.
    let parsed: crate::nets::ServedMeta = serde_json::from_value(meta.clone())?;
    parsed.config.nets.validate().map_err(anyhow::Error::msg)?;
    std::fs::write(&path, serde_json::to_string_pretty(&meta)? + "\n")?;
    Ok(clock)
}

/// `gats-train prune`: the model directory `out` with `model`'s GDM cut to width `ngf`
/// ([`crate::nets::prune`]) beside its Q, Q′ and RP as they are, and its `meta.json` with
/// the new width and no eval figures: what a model stage with `--init-from out --ngf ngf`
/// fine-tunes into a faster generator (its critic starts afresh, at the new width).
/// Returns the megabytes of weights written.
pub fn write_pruned(model: &Path, ngf: usize, out: &Path) -> TrainResult<f64> {
    use crate::nets::bundle::{served_checkpoint, SERVED_NETS};
    let ck: RunCheckpoint = served_checkpoint(model)?;
    let mut json: serde_json::Value =
        serde_json::from_slice(&std::fs::read(model.join("meta.json"))?)?;
    let wide: crate::nets::ServedMeta = serde_json::from_value(json.clone())?;
    let from = wide.config.nets.gdm(wide.num_actions);
    json["config"]["ngf"] = ngf.into();
    // The wide GDM's eval is not the cut one's (gats-serve's info would serve it).
    if let Some(m) = json.as_object_mut() {
        m.remove("fidelity");
    }
    let parsed: crate::nets::ServedMeta = serde_json::from_value(json.clone())?;
    parsed.config.nets.validate().map_err(anyhow::Error::msg)?;
    std::fs::create_dir_all(out)?;
    let mut bytes = 0;
    for name in SERVED_NETS {
        let tensors = if name == "gdm" {
            crate::nets::prune::prune_gdm(&ck.tensors[name], from, ngf)?
        } else {
            ck.tensors[name].clone()
        };
        let path = out.join(format!("{name}.safetensors"));
        candle_core::safetensors::save(&tensors, &path)?;
        bytes += std::fs::metadata(&path)?.len();
    }
    std::fs::write(
        out.join("meta.json"),
        serde_json::to_string_pretty(&json)? + "\n",
    )?;
    Ok(bytes as f64 / 1e6)
}

/// A clock's chances from the first nonzero one to the first certain one, as
/// `frames: chance`, for the log.
pub fn clock_row(table: &[f32]) -> Vec<String> {
    let first = table.iter().position(|&p| p > 0.0).unwrap_or(table.len());
    let last = table
        .iter()
        .position(|&p| p >= 1.0)
        .unwrap_or(table.len() - 1);
    (first..=last.max(first).min(table.len() - 1))
        .map(|n| format!("{n}: {:.3}", table[n]))
        .collect()
}

/// The GDM of `--gdm-teacher` (a served model directory), checked against the stage's
/// actions.
fn teacher(cfg: &Config, num_actions: usize) -> TrainResult<Option<crate::nets::gdm::Gdm>> {
    let Some(dir) = &cfg.gdm_teacher else {
        return Ok(None);
    };
    let (nets, meta) =
        Nets::load(dir).map_err(|e| anyhow::anyhow!("--gdm-teacher {}: {e}", dir.display()))?;
    anyhow::ensure!(
        meta.num_actions == num_actions,
        "--gdm-teacher {}: {} actions, the stage's data {num_actions}",
        dir.display(),
        meta.num_actions
    );
    Ok(Some(nets.gdm))
}

/// What a model stage of `cfg` needs of the [`survey`]: its latent's measures, and the
/// events it draws rollouts around (none where it draws none). A stage that needs
/// neither does not walk the dataset for them.
fn stage_survey(replay: &Replay, cfg: &Config) -> (Survey, BallEvents) {
    let (serve, exit) = (cfg.gdm_serve_fraction, cfg.gdm_exit_fraction);
    if !(cfg.gdm_serve_latent || serve > 0.0 || exit > 0.0) {
        return Default::default();
    }
    let (measured, events) = survey(replay);
    let keep = |times: Vec<u64>, fraction: f64| if fraction > 0.0 { times } else { Vec::new() };
    let events = BallEvents {
        serves: keep(events.serves, serve),
        exits: keep(events.exits, exit),
    };
    (measured, events)
}

fn progress(len: u64, quiet: bool, unit: &str) -> indicatif::ProgressBar {
    let bar = if quiet {
        indicatif::ProgressBar::hidden()
    } else {
        indicatif::ProgressBar::new(len)
    };
    bar.set_style(
        indicatif::ProgressStyle::with_template(&format!(
            "{{bar:30}} {{pos}}/{{len}} {unit} {{per_sec}} eta {{eta}} {{msg}}"
        ))
        .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    bar
}

/// What a new model stage starts from.
#[derive(Debug, Clone, Copy)]
pub struct StageInputs<'a> {
    /// A dataset directory ([`collect`]).
    pub data: &'a Path,
    /// Every net from this export or run ([`warm_start`]).
    pub init_from: Option<&'a Path>,
    /// Then Q from this export or run, copied into its target net and into Q′ (which the
    /// stage fine-tunes on generated frames): a model stage after a value stage.
    pub q_from: Option<&'a Path>,
    /// Model updates to reach.
    pub updates: u64,
}

/// What a model stage trains on and how far (`stage.json` in its checkpoints).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct StageInfo {
    /// The dataset directory.
    pub data: PathBuf,
    /// Its md5, checked on resume.
    pub data_md5: String,
    /// Where the nets started from.
    pub init_from: Option<PathBuf>,
    /// Where the frozen Q came from (Q′ and the target net start from it too), if not
    /// from `init_from`.
    #[serde(default)]
    pub q_from: Option<PathBuf>,
    /// Model updates to reach.
    pub updates: u64,
}

/// GDM, critic, RP and Q′ trained on a fixed dataset with Q (and its target) frozen:
/// [`Agent::model_update`] at `cfg.gan_batch` with the self-fed multi-step loss, on the
/// scheduled-sampling ramp of `cfg.self_feed_ramp` updates.
pub struct ModelStage {
    /// Hyperparameters (the model ones are used).
    pub cfg: Config,
    /// The nets.
    pub agent: Agent,
    opts: Optimisers,
    chains: Chains,
    data: Replay,
    /// Times of the dataset's serves and exits, where `--gdm-serve-fraction` and
    /// `--gdm-exit-fraction` draw rollouts.
    events: BallEvents,
    /// What it trains on.
    pub info: StageInfo,
    rng: Pcg64,
    /// Updates done.
    pub updates: u64,
    /// Agent steps behind the nets it started from (recorded as the checkpoint's `step`).
    pub agent_steps: u64,
    wall_s: f64,
    out: PathBuf,
}

/// The agent steps its Q was trained for: the `step` of the `q_from` checkpoint, else of
/// `init_from`'s (0 where neither can be read).
fn agent_steps(info: &StageInfo) -> u64 {
    [&info.q_from, &info.init_from]
        .into_iter()
        .flatten()
        .find_map(|dir| RunCheckpoint::load(&checkpoint_dir(dir), &[], &[]).ok())
        .map_or(0, |ck| ck.meta.step)
}

impl ModelStage {
    /// A fresh stage writing into `out`.
    pub fn new(cfg: Config, inputs: StageInputs, out: &Path) -> TrainResult<ModelStage> {
        let StageInputs {
            data,
            init_from,
            q_from,
            updates,
        } = inputs;
        cfg.validate().map_err(anyhow::Error::msg)?;
        let (replay, dinfo) = load_dataset(data)?;
        // The model models the Pong its data was played in.
        let mut cfg = Config {
            repeat_action_probability: dinfo.repeat_action_probability,
            ..cfg
        };
        let (measured, events) = stage_survey(&replay, &cfg);
        if cfg.gdm_serve_latent {
            serve_prior(&mut cfg, &measured, data)?;
        }
        let dev = device(cfg.device)?;
        let mut rng = Pcg64::seed_from_u64(cfg.seed);
        let mut agent = Agent::new(&cfg, dinfo.num_actions, &dev, &mut rng)?;
        agent.teacher = teacher(&cfg, dinfo.num_actions)?;
        if let Some(dir) = init_from {
            warm_start(&agent, dir)?;
        }
        if let Some(dir) = q_from {
            let ck = RunCheckpoint::load(&checkpoint_dir(dir), &["q"], &[])?;
            ckpt::load_into(&agent.nets.vars().q, &ck.tensors["q"], "q")?;
            agent.sync_target()?;
            agent.copy_net("q", "q_prime")?;
        }
        let opts = agent.optimisers(&cfg)?;
        std::fs::create_dir_all(out)?;
        std::fs::write(out.join("metrics.csv"), format!("{}\n", ModelRow::header()))?;
        let info = StageInfo {
            data: data.to_path_buf(),
            data_md5: dinfo.md5,
            init_from: init_from.map(Path::to_path_buf),
            q_from: q_from.map(Path::to_path_buf),
            updates,
        };
        Ok(ModelStage {
            events,
            cfg,
            agent,
            opts,
            chains: Chains::default(),
            data: replay,
            agent_steps: agent_steps(&info),
            info,
            rng,
            updates: 0,
            wall_s: 0.0,
            out: out.to_path_buf(),
        })
    }

    /// Continues the stage saved in `out`, to `updates` in total if given.
    pub fn resume(out: &Path, updates: Option<u64>) -> TrainResult<ModelStage> {
        let ck = load_learning_checkpoint(out, &["stage.json"])?;
        let mut info: StageInfo = serde_json::from_slice(&ck.blobs["stage.json"])?;
        if let Some(u) = updates {
            info.updates = u;
        }
        let (replay, dinfo) = load_dataset(&info.data)?;
        if dinfo.md5 != info.data_md5 {
            anyhow::bail!(
                "{}: the dataset changed since this stage began",
                info.data.display()
            );
        }
        let mut cfg = ck.meta.config.clone();
        let (measured, events) = stage_survey(&replay, &cfg);
        if cfg.gdm_serve_latent && !cfg.gdm_serve_clock.is_on() {
            // A stage begun before the clock: generation alone reads it, so the stage
            // trains on exactly as it would have, and its exports carry it.
            cfg.gdm_serve_clock = measured.clock();
        }
        let dev = device(cfg.device)?;
        let mut agent = Agent::new(
            &cfg,
            ck.meta.num_actions,
            &dev,
            &mut Pcg64::seed_from_u64(0),
        )?;
        agent.teacher = teacher(&cfg, ck.meta.num_actions)?;
        let opts = load_learning_state(&agent, &cfg, &ck)?;
        let chains = load_chains(out, &cfg)?;
        let m = &ck.meta;
        truncate_rows(&out.join("metrics.csv"), m.model_updates)?;
        Ok(ModelStage {
            events,
            cfg,
            agent,
            opts,
            chains,
            data: replay,
            agent_steps: agent_steps(&info).max(m.step),
            info,
            rng: m.rng.clone(),
            updates: m.model_updates,
            wall_s: m.wall_s,
            out: out.to_path_buf(),
        })
    }

    /// One model update; `None` if the dataset has no sequence long enough.
    pub fn update(&mut self) -> TrainResult<Option<ModelStats>> {
        let s = self.agent.model_update(
            &mut self.opts,
            &mut self.chains,
            ModelData {
                replay: &self.data,
                serves: &self.events.serves,
                exits: &self.events.exits,
            },
            &self.cfg,
            self.updates,
            &mut self.rng,
        )?;
        if s.is_some() {
            self.updates += 1;
        }
        Ok(s)
    }

    /// Runs to `info.updates`, a metrics row every `log_every` updates and a checkpoint
    /// (with curves) every `ckpt_every` (a multiple of `log_every`) and at the end.
    pub fn run(&mut self, log_every: u64, ckpt_every: u64, quiet: bool) -> TrainResult<()> {
        if log_every == 0 || ckpt_every == 0 || !ckpt_every.is_multiple_of(log_every) {
            anyhow::bail!("--save-every must be a positive multiple of --row-every");
        }
        if self.updates == 0 {
            self.warm_critic(quiet)?;
        }
        let bar = progress(self.info.updates, quiet, "updates");
        bar.set_position(self.updates);
        let (sitting, wall0) = (Instant::now(), self.wall_s);
        let mut window: Vec<ModelStats> = Vec::new();
        let mut window_start = Instant::now();
        while self.updates < self.info.updates {
            let Some(s) = self.update()? else {
                anyhow::bail!("the dataset has no {}-step sequence", self.cfg.rollout_len);
            };
            window.push(s);
            bar.set_position(self.updates);
            if self.updates.is_multiple_of(log_every) {
                let rate = window.len() as f64 / window_start.elapsed().as_secs_f64();
                let m = model_means(&window);
                let row = ModelRow {
                    update: self.updates as f64,
                    gdm_l1: m.l1,
                    gdm_l2: m.l2,
                    gdm_w: m.w,
                    rp_acc: m.rp_acc,
                    qp_loss: m.qp_loss,
                    chain_l1: m.chain_l1,
                    self_fed: self.cfg.self_feed(self.updates),
                    updates_per_s: rate,
                    best_of: m.best_of,
                };
                let mut f = std::fs::OpenOptions::new()
                    .append(true)
                    .open(self.out.join("metrics.csv"))?;
                writeln!(f, "{}", row.csv())?;
                bar.set_message(format!("gdm l1 {:.4}", stats_mean(&window, |x| x.l1)));
                window.clear();
                window_start = Instant::now();
            }
            if self.updates.is_multiple_of(ckpt_every) || self.updates == self.info.updates {
                self.wall_s = wall0 + sitting.elapsed().as_secs_f64();
                self.checkpoint()?;
                self.pictures()?;
            }
        }
        bar.finish();
        Ok(())
    }

    /// `--critic-warmup` critic-only updates (a fresh stage's, before its first generator
    /// update; a stage killed during them has no checkpoint and starts over the same way).
    fn warm_critic(&mut self, quiet: bool) -> TrainResult<()> {
        let n = self.cfg.critic_warmup;
        if n == 0 {
            return Ok(());
        }
        let bar = progress(n, quiet, "critic warm-up updates");
        let mut w = Vec::with_capacity(n as usize);
        for _ in 0..n {
            let Some(x) = self.agent.critic_update(
                &mut self.opts.critic,
                &self.data,
                &self.cfg,
                &mut self.rng,
            )?
            else {
                anyhow::bail!("the dataset has no transition for the critic");
            };
            w.push(x);
            bar.inc(1);
            bar.set_message(format!("W {x:.5}"));
        }
        bar.finish();
        let mean = |v: &[f32]| v.iter().sum::<f32>() / v.len().max(1) as f32;
        let tenth = w.len().div_ceil(10);
        if !quiet {
            eprintln!(
                "critic warm-up: Wasserstein estimate {:.5} over its first {tenth} updates, {:.5} over its last",
                mean(&w[..tenth]),
                mean(&w[w.len() - tenth..])
            );
        }
        Ok(())
    }

    /// Writes the checkpoint: every net, the optimisers, the RNG, the stage's inputs.
    pub fn checkpoint(&mut self) -> TrainResult<()> {
        let (tensors, optim_steps) = learning_state(&self.agent, &self.opts);
        let meta = Meta {
            format: ckpt::FORMAT,
            gats_version: env!("CARGO_PKG_VERSION").into(),
            config: self.cfg.clone(),
            num_actions: self.agent.num_actions,
            step: self.agent_steps,
            episodes: 0,
            model_updates: self.updates,
            episode_return: 0.0,
            episode_len: 0,
            rng: self.rng.clone(),
            optim_steps,
            wall_s: self.wall_s,
            fidelity: None,
        };
        let blobs = [
            (
                "stage.json".to_string(),
                serde_json::to_vec_pretty(&self.info)?,
            ),
            (CHAINS_BLOB.to_string(), self.chains.to_bytes()),
        ]
        .into_iter()
        .collect();
        Checkpoint {
            meta,
            tensors,
            blobs,
        }
        .save(&self.out)?;
        Ok(())
    }

    /// `curves.png` from `metrics.csv`, and `frames.png`, a strip of 8-step rollouts.
    pub fn pictures(&mut self) -> TrainResult<()> {
        let t = Table::read(&self.out.join("metrics.csv"))?;
        plot::line_chart(
            &self.out.join("curves.png"),
            "model update",
            &[
                ("GDM L1 (self-fed rollout mean)", t.series("gdm_l1")),
                ("GDM L1 (long chains' step)", t.series("chain_l1")),
                ("critic Wasserstein estimate", t.series("gdm_w")),
                ("RP accuracy (oversampled batches)", t.series("rp_acc")),
                ("Q' loss", t.series("qp_loss")),
                (
                    "best-of-K noise: chosen / first draw's loss",
                    t.series("best_of"),
                ),
            ],
        )?;
        let mut rng = Pcg64::seed_from_u64(self.cfg.seed ^ self.updates);
        if let Some(strip) = super::eval::rollout_strip(&self.agent, &self.data, 8, &mut rng)? {
            plot::frame_strip(&self.out.join("frames.png"), &strip, SIDE)?;
        }
        Ok(())
    }
}

/// Drops rows of a CSV whose first column is past `last` (written after the checkpoint).
fn truncate_rows(path: &Path, last: u64) -> TrainResult<()> {
    let text = std::fs::read_to_string(path).unwrap_or_default();
    let kept: String = text
        .lines()
        .enumerate()
        .filter(|(i, l)| {
            *i == 0
                || l.split(',')
                    .next()
                    .and_then(|x| x.parse::<u64>().ok())
                    .is_some_and(|u| u <= last)
        })
        .map(|(_, l)| format!("{l}\n"))
        .collect();
    std::fs::write(path, kept)?;
    Ok(())
}

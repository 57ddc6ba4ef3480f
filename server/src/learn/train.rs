//! GATS(H), Algorithm 1 of the paper, top to bottom in one place:
//!
//! 1. act ε-greedily on the planner's values (H = 0: on Q itself, plain DQN);
//! 2. store the transition (frames once) in the replay buffer;
//! 3. every `train_freq` steps a Double-DQN update of Q; every `target_update` steps a
//!    target sync;
//! 4. for H ≥ 1, every `model_freq` steps one update each of the GDM (multi-step,
//!    scheduled sampling, adversarial + L1 + L2), the critic, the RP and Q′;
//! 5. every `log_every` steps a metrics row, every `ckpt_every` a checkpoint, curves and
//!    a frame strip.
//!
//! Logged metrics (`metrics.csv`): step, q_loss, gdm_l1, gdm_l2, gdm_w, rp_acc, qp_loss,
//! planner_ms, steps_per_s, epsilon, replay_frames. Episodes (`episodes.csv`): step,
//! episode, return, length.

use super::config::{Config, DeviceKind};
use super::meta::{Meta, RunCheckpoint};
use super::metrics::{Table, TrainRow};
use super::nets::{Agent, Chains, Leaf, ModelStats, Optimisers, FRAMES, NET_NAMES, SIDE};
use super::plot;
use super::replay::{Replay, Taken};
use crate::ckpt::{self, Checkpoint};
use crate::env::{AtariEnv, Rom};
use crate::nets::bundle::GDM_EMA;
use crate::plan::{AnyPlanner, Planner, World};
use candle_core::Device;
use gats_schemas::EnvOptions;
use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// Errors of a training run.
pub type TrainResult<T> = anyhow::Result<T>;

/// The device for a config.
pub fn device(kind: DeviceKind) -> TrainResult<Device> {
    match kind {
        DeviceKind::Cpu => Ok(Device::Cpu),
        DeviceKind::Cuda => Device::new_cuda(0).map_err(|e| {
            anyhow::anyhow!(
                "--device cuda: {e} (build with `--features cuda` on a machine with CUDA)"
            )
        }),
    }
}

/// The env options of a training run.
pub fn env_options(cfg: &Config) -> EnvOptions {
    EnvOptions {
        repeat_action_probability: cfg.repeat_action_probability,
        ..EnvOptions::default()
    }
}

#[derive(Default)]
struct Window {
    q_loss: (f64, u32),
    model: Vec<ModelStats>,
    planner_us: (f64, u32),
    start: Option<Instant>,
    steps: u64,
}

fn mean(x: (f64, u32)) -> f64 {
    if x.1 == 0 {
        f64::NAN
    } else {
        x.0 / x.1 as f64
    }
}

/// A training run in progress.
pub struct Trainer {
    /// Hyperparameters.
    pub cfg: Config,
    /// The nets.
    pub agent: Agent,
    opts: Optimisers,
    /// Experience.
    pub replay: Replay,
    chains: Chains,
    env: AtariEnv,
    rng: Pcg64,
    /// Agent steps done.
    pub step: u64,
    episodes: u64,
    model_updates: u64,
    episode_return: f64,
    episode_len: u64,
    wall_s: f64,
    out: PathBuf,
    window: Window,
    /// Returns of finished episodes, with the step they ended at.
    pub returns: Vec<(u64, f64)>,
    obs: Vec<u8>,
}

const BLOBS: [&str; 2] = ["env.bin", "replay.bin"];

impl Trainer {
    /// A fresh run writing into `out`.
    pub fn new(cfg: Config, rom: &Rom, out: &Path) -> TrainResult<Trainer> {
        cfg.validate().map_err(anyhow::Error::msg)?;
        if cfg.gdm_teacher.is_some() {
            anyhow::bail!("--gdm-teacher is a model-stage flag (`gats-train model`)");
        }
        if cfg.gdm_serve_latent || cfg.gdm_serve_ways {
            anyhow::bail!(
                "--gdm-serve-latent is a model-stage flag (`gats-train model`): its prior is measured on the stage's dataset"
            );
        }
        let dev = device(cfg.device)?;
        let mut rng = Pcg64::seed_from_u64(cfg.seed);
        let mut env = AtariEnv::new(rom, env_options(&cfg))?;
        let agent = Agent::new(&cfg, env.num_actions(), &dev, &mut rng)?;
        let opts = agent.optimisers(&cfg)?;
        let mut replay = Replay::new(cfg.replay_capacity, SIDE, FRAMES);
        env.reset(Some(cfg.seed));
        replay.push_start(env.newest_frame());
        let obs = env.observation();
        std::fs::create_dir_all(out)?;
        for (name, header) in [
            ("metrics.csv", TrainRow::header()),
            ("episodes.csv", "step,episode,return,length".to_string()),
        ] {
            std::fs::write(out.join(name), format!("{header}\n"))?;
        }
        Ok(Trainer {
            cfg,
            agent,
            opts,
            replay,
            chains: Chains::default(),
            env,
            rng,
            step: 0,
            episodes: 0,
            model_updates: 0,
            episode_return: 0.0,
            episode_len: 0,
            wall_s: 0.0,
            out: out.to_path_buf(),
            window: Window::default(),
            returns: Vec::new(),
            obs,
        })
    }

    /// Continues the run saved in `dir`, with its config except `steps` (which may be
    /// raised to train longer). CSV rows written after the checkpoint are dropped.
    pub fn resume(dir: &Path, rom: &Rom, steps: Option<u64>) -> TrainResult<Trainer> {
        let ck = load_learning_checkpoint(dir, &BLOBS)?;
        let mut cfg = ck.meta.config.clone();
        if let Some(s) = steps {
            cfg.steps = s;
        }
        let dev = device(cfg.device)?;
        let mut throwaway = Pcg64::seed_from_u64(0);
        let mut env = AtariEnv::new(rom, env_options(&cfg))?;
        let agent = Agent::new(&cfg, ck.meta.num_actions, &dev, &mut throwaway)?;
        let opts = load_learning_state(&agent, &cfg, &ck)?;
        env.load_state(&ck.blobs["env.bin"])
            .map_err(anyhow::Error::msg)?;
        let replay = Replay::from_bytes(&ck.blobs["replay.bin"]).map_err(anyhow::Error::msg)?;
        let chains = load_chains(dir, &cfg)?;
        let out = if dir.join("meta.json").exists() {
            dir.parent().unwrap_or(dir).to_path_buf()
        } else {
            dir.to_path_buf()
        };
        let m = &ck.meta;
        let returns = truncate_csvs(&out, m.step)?;
        Ok(Trainer {
            obs: env.observation(),
            cfg,
            agent,
            opts,
            replay,
            chains,
            env,
            rng: m.rng.clone(),
            step: m.step,
            episodes: m.episodes,
            model_updates: m.model_updates,
            episode_return: m.episode_return,
            episode_len: m.episode_len,
            wall_s: m.wall_s,
            out,
            window: Window::default(),
            returns,
        })
    }

    /// Runs until `cfg.steps`, with a progress bar unless `quiet`.
    pub fn run(&mut self, quiet: bool) -> TrainResult<()> {
        let bar = if quiet {
            indicatif::ProgressBar::hidden()
        } else {
            indicatif::ProgressBar::new(self.cfg.steps)
        };
        bar.set_style(
            indicatif::ProgressStyle::with_template(
                "{bar:30} {pos}/{len} steps {per_sec} eta {eta} {msg}",
            )
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
        );
        bar.set_position(self.step);
        let sitting = Instant::now();
        let wall0 = self.wall_s;
        while self.step < self.cfg.steps {
            self.train_step()?;
            bar.set_position(self.step);
            if self.step.is_multiple_of(self.cfg.log_every) {
                self.wall_s = wall0 + sitting.elapsed().as_secs_f64();
                self.log_row()?;
                let last = self
                    .returns
                    .last()
                    .map_or(String::from("-"), |r| format!("{:+.0}", r.1));
                bar.set_message(format!(
                    "ε {:.2} last return {last} episodes {}",
                    self.cfg.epsilon(self.step),
                    self.episodes
                ));
            }
            if self.step.is_multiple_of(self.cfg.ckpt_every) || self.step == self.cfg.steps {
                self.wall_s = wall0 + sitting.elapsed().as_secs_f64();
                self.checkpoint()?;
                self.pictures()?;
            }
        }
        bar.finish();
        Ok(())
    }

    /// The action for the current observation: random before learning starts or with
    /// probability ε, else the planner's (H = 0: argmax Q).
    fn act(&mut self) -> TrainResult<usize> {
        let a = self.agent.num_actions;
        if self.step < self.cfg.learning_starts || self.rng.gen_bool(self.cfg.epsilon(self.step)) {
            return Ok(self.rng.gen_range(0..a));
        }
        let t = Instant::now();
        let action = if self.cfg.depth == 0 {
            crate::plan::argmax(&self.agent.q_values(Leaf::Q, &self.obs)?[0])
        } else {
            let planner =
                AnyPlanner::new(self.cfg.planner, self.cfg.depth, self.cfg.uct_simulations)?;
            let values = self.agent.leaves(Leaf::QPrime);
            let world = World {
                model: &self.agent.nets,
                value: &values,
                gamma: self.cfg.gamma,
            };
            planner.plan(&self.obs, &world, &mut self.rng)?.action
        };
        self.window.planner_us.0 += t.elapsed().as_secs_f64() * 1e6;
        self.window.planner_us.1 += 1;
        Ok(action)
    }

    /// One agent step and the updates due at it.
    pub fn train_step(&mut self) -> TrainResult<()> {
        self.window.start.get_or_insert_with(Instant::now);
        let action = self.act()?;
        let s = self.env.step(action as i64)?;
        self.replay.push_step(
            Taken {
                action: action as u8,
                reward: s.reward as f32,
                terminal: s.terminated,
            },
            self.env.newest_frame(),
        );
        self.episode_return += s.reward;
        self.episode_len += 1;
        self.step += 1;
        self.window.steps += 1;
        if s.terminated || s.truncated {
            self.episodes += 1;
            self.returns.push((self.step, self.episode_return));
            let mut f = std::fs::OpenOptions::new()
                .append(true)
                .open(self.out.join("episodes.csv"))?;
            writeln!(
                f,
                "{},{},{},{}",
                self.step, self.episodes, self.episode_return, self.episode_len
            )?;
            self.episode_return = 0.0;
            self.episode_len = 0;
            self.env.reset(None);
            self.replay.push_start(self.env.newest_frame());
        }
        self.env.write_observation(&mut self.obs);
        if self.step >= self.cfg.learning_starts {
            if self.step.is_multiple_of(self.cfg.train_freq) {
                if let Some(l) =
                    self.agent
                        .q_update(&mut self.opts.q, &self.replay, &self.cfg, &mut self.rng)?
                {
                    self.window.q_loss.0 += l as f64;
                    self.window.q_loss.1 += 1;
                }
            }
            if self.step.is_multiple_of(self.cfg.target_update) {
                self.agent.sync_target()?;
            }
            if self.cfg.depth > 0 && self.step.is_multiple_of(self.cfg.model_freq) {
                let u = self.model_updates;
                if let Some(m) = self.agent.model_update(
                    &mut self.opts,
                    &mut self.chains,
                    (&self.replay).into(),
                    &self.cfg,
                    u,
                    &mut self.rng,
                )? {
                    self.model_updates += 1;
                    self.window.model.push(m);
                }
            }
        }
        Ok(())
    }

    fn log_row(&mut self) -> TrainResult<()> {
        let w = std::mem::take(&mut self.window);
        let sps = w
            .start
            .map_or(f64::NAN, |s| w.steps as f64 / s.elapsed().as_secs_f64());
        let m = model_means(&w.model);
        let row = TrainRow {
            step: self.step as f64,
            q_loss: mean(w.q_loss),
            gdm_l1: m.l1,
            gdm_l2: m.l2,
            gdm_w: m.w,
            rp_acc: m.rp_acc,
            qp_loss: m.qp_loss,
            planner_ms: mean(w.planner_us) / 1e3,
            steps_per_s: sps,
            epsilon: self.cfg.epsilon(self.step),
            replay_frames: self.replay.len() as f64,
        };
        let mut f = std::fs::OpenOptions::new()
            .append(true)
            .open(self.out.join("metrics.csv"))?;
        writeln!(f, "{}", row.csv())?;
        Ok(())
    }

    /// Writes the checkpoint (weights, optimiser state, env state, replay, metadata).
    pub fn checkpoint(&mut self) -> TrainResult<()> {
        let (tensors, optim_steps) = learning_state(&self.agent, &self.opts);
        let blobs = [
            ("env.bin".to_string(), self.env.save_state()),
            ("replay.bin".to_string(), self.replay.to_bytes()),
            (CHAINS_BLOB.to_string(), self.chains.to_bytes()),
        ]
        .into_iter()
        .collect();
        let meta = Meta {
            format: ckpt::FORMAT,
            gats_version: env!("CARGO_PKG_VERSION").into(),
            config: self.cfg.clone(),
            num_actions: self.agent.num_actions,
            step: self.step,
            episodes: self.episodes,
            model_updates: self.model_updates,
            episode_return: self.episode_return,
            episode_len: self.episode_len,
            rng: self.rng.clone(),
            optim_steps,
            wall_s: self.wall_s,
            fidelity: None,
        };
        Checkpoint {
            meta,
            tensors,
            blobs,
        }
        .save(&self.out)?;
        Ok(())
    }

    /// Digests of every part of the run's state (nets, optimisers, env, replay, RNG,
    /// counters), to check that a resumed run is the same run.
    pub fn state_digest(&mut self) -> Vec<(String, u64)> {
        use std::hash::{Hash, Hasher};
        let h = |bytes: &[u8]| {
            let mut s = std::collections::hash_map::DefaultHasher::new();
            bytes.hash(&mut s);
            s.finish()
        };
        let tensors = |m: &std::collections::HashMap<String, candle_core::Tensor>| {
            let mut keys: Vec<_> = m.keys().collect();
            keys.sort();
            let mut all = Vec::new();
            for k in keys {
                all.extend_from_slice(k.as_bytes());
                let v: Vec<f32> = m[k]
                    .flatten_all()
                    .and_then(|t| t.to_vec1())
                    .unwrap_or_default();
                all.extend(v.iter().flat_map(|x| x.to_le_bytes()));
            }
            h(&all)
        };
        let mut out = Vec::new();
        for (i, name) in NET_NAMES.iter().enumerate() {
            out.push((
                name.to_string(),
                tensors(&ckpt::tensors_of(&self.agent.vars[i])),
            ));
        }
        for (i, o) in self.opts.in_order().into_iter().enumerate() {
            let (t, s) = o.state("o");
            out.push((format!("optim{i}"), tensors(&t) ^ s));
        }
        out.push(("env".into(), h(&self.env.save_state())));
        out.push(("replay".into(), h(&self.replay.to_bytes())));
        out.push(("rng".into(), self.rng.clone().gen::<u64>()));
        out.push(("obs".into(), h(&self.obs)));
        out.push((
            "counters".into(),
            self.step ^ (self.episodes << 20) ^ (self.model_updates << 40) ^ self.episode_len,
        ));
        out
    }

    /// Learning curves (`curves.png`) and, for H ≥ 1, a strip of real vs generated
    /// 8-step rollouts (`frames.png`).
    pub fn pictures(&mut self) -> TrainResult<()> {
        let metrics = Table::read(&self.out.join("metrics.csv"))?;
        let returns: Vec<(f64, f64)> = self.returns.iter().map(|&(s, r)| (s as f64, r)).collect();
        let mut panels = vec![
            ("episode return", returns),
            ("Q loss (Huber TD)", metrics.series("q_loss")),
        ];
        if self.cfg.depth > 0 {
            // No model is trained at H = 0: its panels would stay empty.
            panels.extend([
                ("GDM L1", metrics.series("gdm_l1")),
                ("RP accuracy", metrics.series("rp_acc")),
            ]);
        }
        plot::line_chart(&self.out.join("curves.png"), "agent step", &panels)?;
        if self.cfg.depth > 0 {
            // Its own RNG: drawing pictures must not change the training run.
            let mut rng = Pcg64::seed_from_u64(self.cfg.seed ^ self.step);
            if let Some(strip) = super::eval::rollout_strip(&self.agent, &self.replay, 8, &mut rng)?
            {
                plot::frame_strip(&self.out.join("frames.png"), &strip, SIDE)?;
            }
        }
        Ok(())
    }
}

/// The mean of one figure over a window of model updates, its non-finite values left out
/// (NaN when none is left).
pub(crate) fn stats_mean(window: &[ModelStats], f: fn(&ModelStats) -> f32) -> f64 {
    let v: Vec<f64> = window
        .iter()
        .map(|x| f(x) as f64)
        .filter(|x| x.is_finite())
        .collect();
    mean((v.iter().sum(), v.len() as u32))
}

/// The model figures of a metrics row: their means over a window of model updates.
#[derive(Debug, Clone, Copy)]
pub(crate) struct ModelMeans {
    pub l1: f64,
    pub l2: f64,
    pub w: f64,
    pub rp_acc: f64,
    pub qp_loss: f64,
    pub chain_l1: f64,
    pub best_of: f64,
}

pub(crate) fn model_means(window: &[ModelStats]) -> ModelMeans {
    let m = |f: fn(&ModelStats) -> f32| stats_mean(window, f);
    ModelMeans {
        l1: m(|x| x.l1),
        l2: m(|x| x.l2),
        w: m(|x| x.w),
        rp_acc: m(|x| x.rp_acc),
        qp_loss: m(|x| x.qp_loss),
        chain_l1: m(|x| x.chain_l1),
        best_of: m(|x| x.best_of),
    }
}

/// The nets' weights by [`NET_NAMES`] and the optimisers' state (`optim`), with their
/// step counts: what a checkpoint keeps of the learning.
pub(crate) fn learning_state(
    agent: &Agent,
    opts: &Optimisers,
) -> (
    std::collections::HashMap<String, std::collections::HashMap<String, candle_core::Tensor>>,
    Vec<u64>,
) {
    let mut tensors = std::collections::HashMap::new();
    for (i, name) in NET_NAMES.iter().enumerate() {
        tensors.insert(name.to_string(), ckpt::tensors_of(&agent.vars[i]));
    }
    let mut optim = std::collections::HashMap::new();
    let mut optim_steps = Vec::new();
    for (i, o) in opts.in_order().into_iter().enumerate() {
        let (t, s) = o.state(&format!("o{i}"));
        optim.extend(t);
        optim_steps.push(s);
    }
    tensors.insert("optim".into(), optim);
    let ema = ckpt::tensors_of(&agent.gdm_ema);
    if !ema.is_empty() {
        tensors.insert(GDM_EMA.into(), ema);
    }
    (tensors, optim_steps)
}

/// The checkpoint at `dir` with its [`learning_state`] (and the blobs named).
pub(crate) fn load_learning_checkpoint(dir: &Path, blobs: &[&str]) -> TrainResult<RunCheckpoint> {
    let stems: Vec<&str> = NET_NAMES.iter().copied().chain(["optim"]).collect();
    Ok(RunCheckpoint::load_with(dir, &stems, &[GDM_EMA], blobs)?)
}

/// Puts [`learning_state`] from `ck` back: the nets into `agent`, and its optimisers,
/// made for `cfg`, with their state and step counts.
pub(crate) fn load_learning_state(
    agent: &Agent,
    cfg: &Config,
    ck: &RunCheckpoint,
) -> TrainResult<Optimisers> {
    for (i, name) in NET_NAMES.iter().enumerate() {
        ckpt::load_into(&agent.vars[i], &ck.tensors[*name], name)?;
    }
    if let Some(ema) = ck.tensors.get(GDM_EMA) {
        // The average's variables made (as copies of the GDM's), then its weights read.
        agent.average_gdm(None)?;
        ckpt::load_into(&agent.gdm_ema, ema, GDM_EMA)?;
    }
    let mut opts = agent.optimisers(cfg)?;
    let optim = &ck.tensors["optim"];
    for (i, (o, &s)) in opts
        .in_order_mut()
        .into_iter()
        .zip(&ck.meta.optim_steps)
        .enumerate()
    {
        o.load_state(&format!("o{i}"), optim, s)?;
    }
    Ok(opts)
}

/// The checkpoint blob of the long self-fed chains ([`Chains`]).
pub(crate) const CHAINS_BLOB: &str = "chains.bin";

/// The chains saved in the checkpoint at `dir`; an empty pool where `cfg` trains without
/// them (so runs saved before chains existed resume).
pub(crate) fn load_chains(dir: &Path, cfg: &Config) -> TrainResult<Chains> {
    if cfg.chain_batch == 0 {
        return Ok(Chains::default());
    }
    let ck = RunCheckpoint::load(dir, &[], &[CHAINS_BLOB])?;
    Chains::from_bytes(&ck.blobs[CHAINS_BLOB]).map_err(anyhow::Error::msg)
}

/// Drops CSV rows past `step` (written after the checkpoint by a run that then died);
/// returns the episode returns kept.
fn truncate_csvs(out: &Path, step: u64) -> TrainResult<Vec<(u64, f64)>> {
    let mut returns = Vec::new();
    for name in ["metrics.csv", "episodes.csv"] {
        let p = out.join(name);
        let text = std::fs::read_to_string(&p).unwrap_or_default();
        let mut kept = String::new();
        for (i, line) in text.lines().enumerate() {
            let s: Option<u64> = line.split(',').next().and_then(|x| x.parse().ok());
            if i == 0 || s.is_some_and(|s| s <= step) {
                kept.push_str(line);
                kept.push('\n');
                if i > 0 && name == "episodes.csv" {
                    let cols: Vec<&str> = line.split(',').collect();
                    if let (Some(s), Some(r)) = (s, cols.get(2).and_then(|r| r.parse().ok())) {
                        returns.push((s, r));
                    }
                }
            }
        }
        std::fs::write(&p, kept)?;
    }
    Ok(returns)
}

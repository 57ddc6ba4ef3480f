//! `gats-train`'s one `Config`: every hyperparameter a named flag whose default is the
//! authors' value (GATS paper and its public code; DQN from Mnih et al. 2015), with a
//! one-line doc each. Deviations are listed in `server/README.md`.

use super::optim::OptimKind;
use serde::{Deserialize, Serialize};

pub use gats_schemas::PlannerKind;

/// `--planner`: the wire names of [`PlannerKind`] (tree: the paper's full tree of depth
/// H; uct: UCT with `--uct-simulations` expansions, depth-limited to H).
fn planner_parser() -> impl clap::builder::TypedValueParser<Value = PlannerKind> {
    use clap::builder::TypedValueParser;
    clap::builder::PossibleValuesParser::new(PlannerKind::ALL.map(PlannerKind::as_str))
        .map(|s| s.parse::<PlannerKind>().expect("a possible value"))
}

/// Where the nets run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
pub enum DeviceKind {
    /// The CPU.
    Cpu,
    /// CUDA GPU 0 (needs the `cuda` cargo feature).
    Cuda,
}

/// What Q′ is trained toward (`--q-prime-target`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum QPrimeTarget {
    /// The Double-DQN target of the real transition taken from s′ (paper, Appendix C).
    #[default]
    Td,
    /// Q(s′, ·) itself, every action (regression, Q frozen).
    Distill,
}

/// Which frame of a GDM rollout the critic judges (`--critic-step`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum CriticStep {
    /// The first generated frame, from the real stack and its action (the paper).
    #[default]
    First,
    /// The self-fed rollout's last frame (`--rollout-len` steps on), from the real stack
    /// the rollout started from and every action taken in it: what the GDM draws once its
    /// own frames feed it, where a hedged ball shows.
    Last,
}

fn one() -> f32 {
    1.0
}

fn half() -> f32 {
    0.5
}

fn one_usize() -> usize {
    1
}

fn thirty_two() -> usize {
    32
}

fn dqn_adam_eps() -> f64 {
    1.5e-4
}

/// Hyperparameters of a GATS(H) run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, clap::Args)]
pub struct Config {
    /// Planning depth H; 0 is plain DQN (no model is used to act, none is trained).
    #[arg(long, default_value_t = 1)]
    pub depth: usize,
    /// Agent steps (env steps of 4 frames) to train for, in total.
    #[arg(long, default_value_t = 1_000_000)]
    pub steps: u64,
    /// Seed of everything: env, exploration, network init, GAN noise, sampling.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Planner kind.
    #[arg(long, value_parser = planner_parser(), default_value_t = PlannerKind::Tree)]
    pub planner: PlannerKind,
    /// UCT expansions per decision.
    #[arg(long, default_value_t = 64)]
    pub uct_simulations: usize,
    /// Discount γ.
    #[arg(long, default_value_t = 0.99)]
    pub gamma: f32,
    /// Sticky-action probability of the env (v5: 0.25; 0.0 for v4 / Atari-100k style).
    #[arg(long, default_value_t = 0.25)]
    pub repeat_action_probability: f64,

    // DQN (Mnih et al. 2015, Double DQN of van Hasselt et al. 2016).
    /// Replay capacity in frames (each stored once).
    #[arg(long, default_value_t = 1_000_000)]
    pub replay_capacity: usize,
    /// Steps of uniform random play before any learning.
    #[arg(long, default_value_t = 50_000)]
    pub learning_starts: u64,
    /// Agent steps between Q updates.
    #[arg(long, default_value_t = 4)]
    pub train_freq: u64,
    /// Q minibatch size.
    #[arg(long, default_value_t = 32)]
    pub batch_size: usize,
    /// Agent steps between target-network syncs.
    #[arg(long, default_value_t = 10_000)]
    pub target_update: u64,
    /// Q optimiser.
    #[arg(long, value_enum, default_value_t = OptimKind::Rmsprop)]
    pub optimizer: OptimKind,
    /// Q learning rate.
    #[arg(long, default_value_t = 2.5e-4)]
    pub lr: f64,
    /// Transitions summed in the Q target (multi-step returns, Sutton 1988; Rainbow's
    /// n = 3). 1 is DQN's one-step target. Runs saved before this flag used 1.
    #[arg(long, default_value_t = 1)]
    #[serde(default = "one_usize")]
    pub n_step: usize,
    /// Huber threshold of the Bellman error (1 = DQN's error clipping).
    #[arg(long, default_value_t = 1.0)]
    pub huber_delta: f32,
    /// Initial ε of ε-greedy.
    #[arg(long, default_value_t = 1.0)]
    pub eps_start: f64,
    /// Final ε.
    #[arg(long, default_value_t = 0.1)]
    pub eps_end: f64,
    /// Agent steps over which ε decays linearly.
    #[arg(long, default_value_t = 1_000_000)]
    pub eps_decay_steps: u64,

    // GDM, critic, RP, Q′ (GATS).
    /// GDM base width ngf (authors: 24); the critic uses the same width.
    #[arg(long, default_value_t = 24)]
    pub ngf: usize,
    /// GDM predicts the change from the last frame (not in the paper; see server/README.md).
    #[arg(long, default_value_t = false, action = clap::ArgAction::Set)]
    pub gdm_residual: bool,
    /// Residual GDM: next = clamp(last + scale · tanh(output)). 2 lets one step turn any
    /// pixel into any other ([-1, 1] spans 2; Pong's ball on its background is a change of
    /// 1.17, out of reach at 1). Runs saved before this flag existed used 1.
    #[arg(long, default_value_t = 2.0)]
    #[serde(default = "one")]
    pub gdm_delta_scale: f32,
    /// Residual GDM: changes smaller than this many pixel levels (of 255) are dropped and
    /// larger ones shrunk by it, so the background does not gather faint leftovers over a
    /// long dream (see server/README.md). 0: every change kept (all runs before it).
    #[arg(long, default_value_t = 0.0)]
    #[serde(default)]
    pub gdm_delta_shrink: f32,
    /// Model stage: give the GDM the serve latent (`server/src/nets/latent.rs`): where no
    /// frame of a stack shows the ball, its noise plane says whether the next frame does
    /// (read from the data in training, drawn at the prior hazard in generation), so that
    /// the dream serves after a point. The hazard is measured on the stage's dataset.
    #[arg(long, default_value_t = false, action = clap::ArgAction::Set)]
    #[serde(default)]
    pub gdm_serve_latent: bool,
    /// Model stage with the serve latent: share of GDM rollouts drawn around a serve (a
    /// hidden ball's return, about 1 transition in 80 of the shipped agent's data), so
    /// that the GDM learns what the latent's "it comes" looks like. The prior is measured
    /// on the data as it is, so this does not bias the dream's serve rate. 0: uniform.
    #[arg(long, default_value_t = 0.0)]
    #[serde(default)]
    pub gdm_serve_fraction: f64,
    /// Model stage: share of GDM rollouts drawn around the ball's exits (it leaves the
    /// playfield for a point, about 1 transition in 80), so that the GDM learns to let a
    /// missed ball go rather than hold it on the playfield. 0: uniform.
    #[arg(long, default_value_t = 0.0)]
    #[serde(default)]
    pub gdm_exit_fraction: f64,
    /// Model stage: noise planes drawn per GDM step of the rollouts and the chains (not
    /// in the paper). The step is trained with the one of them whose frame comes closest
    /// to the real one (per sample, by the pixel losses' own weights), found by forward
    /// passes without a gradient: a best-of-K ("winner takes all", implicit maximum
    /// likelihood) loss. Pixel losses ask for the mean of the frames a state can lead to,
    /// a faint ball that both bounces and leaves; this asks each noise plane for one of
    /// them. 1 (the default): one plane, as before.
    #[arg(long, default_value_t = 1)]
    #[serde(default = "one_usize")]
    pub gdm_best_of: usize,
    /// Model stage: a served model directory whose GDM teaches this one (distillation):
    /// the GDM's pixel losses are taken against the teacher's frame, made from the same
    /// stack, action and noise plane (the serve latent's bit in it), as well as against the
    /// true frame, `--gdm-teacher-weight` between them. For a narrower GDM cut from the
    /// teacher (`gats-train prune`): the teacher's frames are a function its student can
    /// follow, which the true frames (the serve's and the way's chances in them) are not.
    #[arg(long)]
    #[serde(default)]
    pub gdm_teacher: Option<std::path::PathBuf>,
    /// Model stage with `--gdm-teacher`: share of the GDM's pixel losses taken against the
    /// teacher's frame (the rest against the true one).
    #[arg(long, default_value_t = 0.5)]
    #[serde(default = "half")]
    pub gdm_teacher_weight: f32,
    /// The serve latent's prior hazard, set by the model stage from its dataset (0: none).
    #[arg(skip)]
    #[serde(default)]
    pub gdm_serve_hazard: f32,
    /// Model stage with the serve latent: it also says which of four ways (right or
    /// left, down or up) a just-served ball goes, the one thing left open by a stack whose
    /// newest frame alone shows the ball; the chances are measured on the stage's dataset.
    #[arg(long, default_value_t = false, action = clap::ArgAction::Set)]
    #[serde(default)]
    pub gdm_serve_ways: bool,
    /// The chances of those four ways, set by the model stage from its dataset (all 0: none).
    #[arg(skip)]
    #[serde(default)]
    pub gdm_serve_directions: [f32; 4],
    /// The serve latent's clock, set by the model stage from its dataset (all 0: none).
    #[arg(skip)]
    #[serde(default)]
    pub gdm_serve_clock: crate::nets::latent::Clock,
    /// Polyak averaging of the GDM (not in the paper): an exponential moving average of
    /// its weights, this decay per model update, kept beside the trained weights
    /// (`gdm_ema.safetensors`) and served, evaluated and exported in their place. One
    /// stage's checkpoints 50 updates apart moved the ball error at k = 16 by a fifth
    /// (`models/pong/README.md`, step 26): the average smooths that walk. 0: none.
    #[arg(long, default_value_t = 0.0)]
    #[serde(default)]
    pub gdm_ema: f64,
    /// Standard deviation of the GDM's Gaussian noise plane. At 1 it drowns the ball (a
    /// one- or two-pixel object) in the first layer. Runs saved before this flag used 1.
    #[arg(long, default_value_t = 0.1)]
    #[serde(default = "one")]
    pub gdm_noise_std: f32,
    /// Minibatch of GDM, critic and RP updates (authors: 128).
    #[arg(long, default_value_t = 128)]
    pub gan_batch: usize,
    /// Agent steps between GDM/critic/RP/Q′ updates (authors: 16).
    #[arg(long, default_value_t = 16)]
    pub model_freq: u64,
    /// Learning rate of GDM, critic, RP and Q′ (Adam).
    #[arg(long, default_value_t = 2e-4)]
    pub model_lr: f64,
    /// Learning rate of the critic (Adam) [default: `--model-lr`]. A model stage from an
    /// export starts a fresh critic (exports carry none), which at a fine-tuning rate stays
    /// near chance (`gdm_w` about 1e-5 through model stage 13): its adversarial term is
    /// then noise, and the pixel losses alone hedge what they cannot tell apart.
    #[arg(long)]
    #[serde(default)]
    pub critic_lr: Option<f64>,
    /// Model stage: critic-only updates before the first generator update (against the
    /// GDM it starts from, one-step frames, `--gan-batch`), so that a fresh critic knows
    /// the generator's frames before its term moves the generator. 0: none.
    #[arg(long, default_value_t = 0)]
    #[serde(default)]
    pub critic_warmup: u64,
    /// Which frame of each GDM rollout the critic judges: `first` (the paper: one-step
    /// frames, which the shipped GDM draws within a pixel, so the critic finds nothing to
    /// tell) or `last` (the self-fed rollout's last frame, its actions all given; the
    /// adversarial gradient reaches every step of the rollout). The critic's action input
    /// follows (`--rollout-len` one-hots with `last`): a warm start from a run whose critic
    /// had another shape starts the critic afresh.
    #[arg(long, value_enum, default_value_t = CriticStep::First)]
    #[serde(default)]
    pub critic_step: CriticStep,
    /// Adam's ε for GDM, critic, RP and Q′ (authors' code: PyTorch's default 1e-8), apart
    /// from the Q network's DQN value 1.5e-4. Runs saved before this flag used 1.5e-4.
    #[arg(long, default_value_t = 1e-8)]
    #[serde(default = "dqn_adam_eps")]
    pub model_adam_eps: f64,
    /// Weight of the L1 loss (authors' code: 50).
    #[arg(long, default_value_t = 50.0)]
    pub lambda_l1: f32,
    /// Weight of the L2 loss (authors' code: 50).
    #[arg(long, default_value_t = 50.0)]
    pub lambda_l2: f32,
    /// Extra weight of the L1/L2 losses on pixels the true frame changes (the ball, the
    /// paddles, the score): per-pixel weight 1 + this where |x_{t+1} − x_t| > 1/255, the
    /// losses normalised by the mean weight. 0 is the paper's unweighted loss (see
    /// server/README.md).
    #[arg(long, default_value_t = 0.0)]
    #[serde(default)]
    pub motion_weight: f32,
    /// Count the motion weights' changes against the newest frame the GDM was given (its
    /// own, in self-fed steps and chains) instead of the real previous frame: its own
    /// mistakes then weigh like the ball. Model stage 5 trained so; on small runs it
    /// spreads the weight over every imperfect pixel and the GDM learns motion more slowly
    /// (`server/tests/learn_small.rs` fails with it), so it is off by default.
    #[arg(long, default_value_t = false, action = clap::ArgAction::Set)]
    #[serde(default)]
    pub motion_against_fed: bool,
    /// Weight of the adversarial loss.
    #[arg(long, default_value_t = 1.0)]
    pub lambda_adv: f32,
    /// Self-fed steps of the multi-step GDM loss (authors: 3).
    #[arg(long, default_value_t = 3)]
    pub rollout_len: usize,
    /// Long self-fed chains (not in the paper; see server/README.md): a pool of this many
    /// rollouts, each advanced one step per model update on the GDM's own (u8-rounded,
    /// as served) frames and trained toward the real frames of its sequence, so that the
    /// generator learns to correct what it feeds itself far past `--rollout-len`. 0: none.
    #[arg(long, default_value_t = 0)]
    #[serde(default)]
    pub chain_batch: usize,
    /// Steps a chain lives before it restarts from a real stack (ages in the pool spread
    /// evenly over 0..this).
    #[arg(long, default_value_t = 32)]
    #[serde(default = "thirty_two")]
    pub chain_len: usize,
    /// Weight of the chains' L1/L2 beside the rollout's, each a mean over its own samples:
    /// 1 (every run before this flag) weighs a chain batch like the whole rollout batch.
    #[arg(long, default_value_t = 1.0)]
    #[serde(default = "one")]
    pub chain_weight: f32,
    /// Model updates over which scheduled sampling moves from real to self-fed inputs.
    #[arg(long, default_value_t = 20_000)]
    pub self_feed_ramp: u64,
    /// Share of RP minibatches drawn among nonzero-reward transitions.
    #[arg(long, default_value_t = 0.5)]
    pub rp_nonzero_fraction: f64,
    /// Train the RP with the oversampling's prior shift added to its logits (logit
    /// adjustment), so that its outputs are the buffer's reward probabilities rather than
    /// the oversampled batches' (without it an RP trained at --rp-nonzero-fraction 0.5
    /// predicts a reward ~20× too often). Runs saved before this flag trained without.
    #[arg(long, default_value_t = true, action = clap::ArgAction::Set)]
    #[serde(default)]
    pub rp_prior_correction: bool,
    /// Split the RP's oversampled share evenly between the rewarding transitions and the
    /// ones right after them (hard negatives: the score has just changed inside their
    /// frame stack, and without them the RP calls a point twice). Runs saved before this
    /// flag sampled rewards only.
    #[arg(long, default_value_t = true, action = clap::ArgAction::Set)]
    #[serde(default)]
    pub rp_hard_negatives: bool,
    /// RP updates per model update. The RP is a small classifier (a tenth of a GDM
    /// update's time) with few nonzero rewards to learn from; more updates per model update
    /// cost little. Runs saved before this flag used 1.
    #[arg(long, default_value_t = 1)]
    #[serde(default = "one_usize")]
    pub rp_updates: usize,
    /// What Q′ learns on generated frames: `td` (the paper: the Double-DQN target of the
    /// real transition after s′, one action per sample) or `distill` (all of Q(s′)'s
    /// action values, Q frozen: what a leaf needs to value ŝ′ as Q values s′).
    #[arg(long, value_enum, default_value_t = QPrimeTarget::Td)]
    #[serde(default)]
    pub q_prime_target: QPrimeTarget,
    /// Model stage: train Q′ alone, the GDM, critic and RP left as they are (a Q′ refit to
    /// a new Q on this GDM's frames).
    #[arg(long, default_value_t = false, action = clap::ArgAction::Set)]
    #[serde(default)]
    pub q_prime_only: bool,

    // Bookkeeping.
    /// Agent steps between metric rows.
    #[arg(long, default_value_t = 1_000)]
    pub log_every: u64,
    /// Agent steps between checkpoints (and PNG curves and frame strips).
    #[arg(long, default_value_t = 25_000)]
    pub ckpt_every: u64,
    /// Where the nets run.
    #[arg(long, value_enum, default_value_t = DeviceKind::Cpu)]
    pub device: DeviceKind,
}

impl Config {
    /// ε at agent step `t`.
    pub fn epsilon(&self, t: u64) -> f64 {
        let f = (t as f64 / self.eps_decay_steps.max(1) as f64).min(1.0);
        self.eps_start + f * (self.eps_end - self.eps_start)
    }

    /// The part of the config that shapes the served nets.
    pub fn net_config(&self) -> crate::nets::NetConfig {
        crate::nets::NetConfig {
            ngf: self.ngf,
            gdm_residual: self.gdm_residual,
            gdm_delta_scale: self.gdm_delta_scale,
            gdm_noise_std: self.gdm_noise_std,
            gdm_delta_shrink: self.gdm_delta_shrink,
            gdm_serve_hazard: self.gdm_serve_hazard,
            gdm_serve_directions: self.gdm_serve_directions,
            gdm_serve_clock: self.gdm_serve_clock,
        }
    }

    /// Steps of the GDM rollout up to the frame the critic judges (`--critic-step`): its
    /// actions are the critic's action input, one-hot each.
    pub fn critic_steps(&self) -> usize {
        match self.critic_step {
            CriticStep::First => 1,
            CriticStep::Last => self.rollout_len.max(1),
        }
    }

    /// Share of self-fed GDM inputs after `updates` model updates.
    pub fn self_feed(&self, updates: u64) -> f64 {
        (updates as f64 / self.self_feed_ramp.max(1) as f64).min(1.0)
    }

    /// Checks ranges.
    pub fn validate(&self) -> Result<(), String> {
        if self.depth > crate::plan::tree::MAX_DEPTH {
            return Err(format!(
                "--depth must be at most {}",
                crate::plan::tree::MAX_DEPTH
            ));
        }
        if !(0.0..=1.0).contains(&self.gamma) {
            return Err("--gamma must be in [0, 1]".into());
        }
        if self.batch_size == 0
            || self.gan_batch == 0
            || self.ngf == 0
            || self.rollout_len == 0
            || self.chain_len == 0
            || self.rp_updates == 0
            || self.n_step == 0
            || self.gdm_best_of == 0
        {
            return Err(
                "batch sizes, --ngf, --rollout-len, --chain-len, --rp-updates, --n-step and --gdm-best-of must be positive"
                    .into(),
            );
        }
        if self.gdm_serve_ways && !self.gdm_serve_latent {
            return Err("--gdm-serve-ways needs --gdm-serve-latent true".into());
        }
        if !(0.0..=1.0).contains(&self.gdm_teacher_weight) {
            return Err("--gdm-teacher-weight must be in [0, 1]".into());
        }
        let (serve, exit) = (self.gdm_serve_fraction, self.gdm_exit_fraction);
        if !((0.0..=1.0).contains(&serve) && (0.0..=1.0).contains(&exit) && serve + exit <= 1.0) {
            return Err(
                "--gdm-serve-fraction and --gdm-exit-fraction must be in [0, 1], their sum too"
                    .into(),
            );
        }
        if self
            .critic_lr
            .is_some_and(|lr| !(lr > 0.0 && lr.is_finite()))
        {
            return Err("--critic-lr must be a positive number".into());
        }
        if !(0.0..1.0).contains(&self.gdm_ema) {
            return Err("--gdm-ema must be in [0, 1)".into());
        }
        if !(self.chain_weight >= 0.0 && self.chain_weight.is_finite()) {
            return Err("--chain-weight must be a finite number ≥ 0".into());
        }
        if self.replay_capacity < 1000 {
            return Err("--replay-capacity must be at least 1000 frames".into());
        }
        if self.train_freq == 0
            || self.model_freq == 0
            || self.log_every == 0
            || self.ckpt_every == 0
        {
            return Err("frequencies must be positive".into());
        }
        if !self.ckpt_every.is_multiple_of(self.log_every) {
            return Err(
                "--ckpt-every must be a multiple of --log-every (checkpoints fall on metric rows)"
                    .into(),
            );
        }
        Ok(())
    }
}

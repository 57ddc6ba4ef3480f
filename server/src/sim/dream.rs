//! A dream: any [`Simulator`] stepped as an environment, started from real resets, alone
//! (dream sessions, eval's long-horizon play) or beside the real emulator (paired
//! sessions, which compare every frame).

use super::Simulator;
use crate::env::objects::changed_pixel_l1;
use crate::env::{AtariEnv, EnvError, Objects};
use crate::nets::{FRAMES, PIX};
use crate::plan::blocks::{reward_class, BlockError};
use gats_schemas::{Dtype, ObjectFigures, Observation, PairedInfo, StepInfo};
use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64;

/// Why a dream step failed.
#[derive(Debug, thiserror::Error)]
pub enum DreamError {
    /// The env refused (invalid action, needs reset).
    #[error(transparent)]
    Env(#[from] EnvError),
    /// The model failed (or shed the work: `BlockError::Overloaded`).
    #[error(transparent)]
    Model(#[from] BlockError),
}

/// One dreamed step.
pub struct DreamStep {
    /// The reward drawn from the reward model's distribution: -1, 0 or +1.
    pub reward: f64,
    /// The model predicted the end of the episode (p_terminal > 0.5).
    pub terminated: bool,
    /// The horizon was reached.
    pub truncated: bool,
    /// The reward model's probabilities.
    pub probs: [f32; 3],
    /// Predicted termination probability.
    pub p_terminal: f32,
}

/// What stepping a dream whose episode ended does.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum AfterEnd {
    /// Refuse with `needs_reset` (dream sessions: Gymnasium's contract).
    Refuse,
    /// Keep dreaming (paired sessions follow the real episode, not the dream's).
    Continue,
}

/// Where a dream is in its episode.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Phase {
    /// Reset and stepping.
    Running,
    /// Terminated or truncated.
    Ended,
}

/// A dream: the model's state, its RNG (GAN noise and reward draws) and the real env it
/// starts from (and, paired, steps beside). Before the first reset it has no state, and
/// everything but reset is refused.
pub struct Dream<S: Simulator> {
    /// The real env: reset source; in paired sessions, stepped with the same actions.
    pub real: AtariEnv,
    /// The model's state and the episode's phase, once reset.
    state: Option<(S::State, Phase)>,
    /// The real frame the dream last started from (reset or resync): what copying predicts.
    synced: Vec<u8>,
    rng: Pcg64,
    horizon: Option<u64>,
    steps: u64,
    since_sync: u64,
    episode_return: f64,
}

const NEVER_RESET: EnvError = EnvError::NeedsReset("the env was never reset");

/// The dream's newest frame `dream` and copying `synced` held against the real frame.
fn object_figures(dream: &[u8], real: &[u8], synced: &[u8]) -> ObjectFigures {
    let truth = Objects::detect(real);
    let figures = |pred: &[u8]| {
        let e = Objects::detect(pred).errors(&truth);
        let (sum, n) = changed_pixel_l1(pred, real, synced);
        (e, (n > 0).then(|| sum / n as f64))
    };
    let px = |v: Option<f32>| v.map(f64::from);
    let ((m, m_l1), (c, c_l1)) = (figures(dream), figures(synced));
    ObjectFigures {
        ball_px: px(m.ball_px),
        ball_agree: m.ball_agree,
        player_px: px(m.player_px),
        opponent_px: px(m.opponent_px),
        changed_l1: m_l1,
        copy_ball_px: px(c.ball_px),
        copy_ball_agree: c.ball_agree,
        copy_player_px: px(c.player_px),
        copy_opponent_px: px(c.opponent_px),
        copy_changed_l1: c_l1,
    }
}

/// Drawn from `probs` over the classes -1, 0, +1.
fn draw_reward(rng: &mut Pcg64, probs: [f32; 3]) -> f64 {
    let u: f32 = rng.gen();
    if u < probs[0] {
        -1.0
    } else if u < probs[0] + probs[1] {
        0.0
    } else {
        1.0
    }
}

/// Mean absolute error (in [0, 1] units) and PSNR (dB, capped at 99) of `pred` against
/// `truth`, frames of bytes.
pub fn l1_psnr(pred: &[u8], truth: &[u8]) -> (f64, f64) {
    let (mut abs, mut sq) = (0.0f64, 0.0f64);
    for (&x, &y) in truth.iter().zip(pred) {
        let e = (x as f64 - y as f64) / 255.0;
        abs += e.abs();
        sq += e * e;
    }
    let n = truth.len().max(1) as f64;
    let mse = sq / n;
    let psnr = if mse > 0.0 {
        (10.0 * (1.0 / mse).log10()).min(99.0)
    } else {
        99.0
    };
    (abs / n, psnr)
}

/// A frame stack as an observation `[FRAMES, side, side]`.
pub fn stack_observation(data: Vec<u8>, side: u32) -> Observation {
    Observation {
        shape: vec![FRAMES as u32, side, side],
        dtype: Dtype::Uint8,
        data,
    }
}

impl<S: Simulator> Dream<S> {
    /// A dream over `real`'s starting states, truncated after `horizon` steps if given.
    pub fn new(real: AtariEnv, horizon: Option<u64>) -> Self {
        Dream {
            real,
            state: None,
            synced: Vec::new(),
            rng: Pcg64::seed_from_u64(0),
            horizon,
            steps: 0,
            since_sync: 0,
            episode_return: 0.0,
        }
    }

    /// Starts a dream from a real reset. `seed` seeds both the real reset and the dream's
    /// RNG; without one both continue their streams.
    pub fn reset(&mut self, seed: Option<u64>, sim: &S) {
        self.real.reset(seed);
        if let Some(s) = seed {
            // A stream distinct from the emulator's, fixed by the seed.
            self.rng = Pcg64::seed_from_u64(s ^ 0x6761_7473_6472_6561);
        }
        self.start(sim);
        self.steps = 0;
        self.episode_return = 0.0;
    }

    fn start(&mut self, sim: &S) {
        self.state = Some((sim.state_of(&mut self.real), Phase::Running));
        self.synced = self.real.newest_frame().to_vec();
        self.since_sync = 0;
    }

    /// The dream restarts from the real env's current state (paired sessions).
    pub fn resync(&mut self, sim: &S) -> Result<(), EnvError> {
        if self.state.is_none() {
            return Err(NEVER_RESET);
        }
        self.start(sim);
        Ok(())
    }

    /// The model's current state.
    pub fn state(&self) -> Result<&S::State, EnvError> {
        self.state.as_ref().map(|(s, _)| s).ok_or(NEVER_RESET)
    }

    /// The dream's frame stack (`FRAMES × 84 × 84`).
    pub fn observation(&self, sim: &S) -> Result<Vec<u8>, EnvError> {
        Ok(sim.frames(self.state()?))
    }

    /// The dream's newest frame.
    pub fn newest_frame(&self, sim: &S) -> Result<Vec<u8>, EnvError> {
        let mut stack = self.observation(sim)?;
        Ok(stack.split_off(stack.len() - PIX))
    }

    /// One dreamed step.
    pub fn step(
        &mut self,
        action: i64,
        sim: &S,
        after_end: AfterEnd,
    ) -> Result<DreamStep, DreamError> {
        let (state, phase) = self.state.as_ref().ok_or(NEVER_RESET)?;
        if *phase == Phase::Ended && after_end == AfterEnd::Refuse {
            return Err(EnvError::NeedsReset("the dreamed episode ended; call reset").into());
        }
        let n = sim.num_actions();
        let a = usize::try_from(action)
            .ok()
            .filter(|&a| a < n)
            .ok_or(EnvError::InvalidAction { action, n })?;
        // Draws go to a copy of the RNG, kept only if the step succeeds: a failed step
        // leaves the dream exactly as it was.
        let mut rng = self.rng.clone();
        let t = sim
            .expand(std::slice::from_ref(state), &[a], &mut rng)
            .map_err(DreamError::Model)?
            .pop()
            .ok_or_else(|| BlockError::Shape("the model returned no transition".into()))?;
        let pred = t.outcome;
        let reward = draw_reward(&mut rng, pred.probs);
        self.rng = rng;
        self.steps += 1;
        self.since_sync += 1;
        self.episode_return += reward;
        let terminated = pred.terminal();
        let truncated = !terminated && self.horizon.is_some_and(|h| self.steps >= h);
        let phase = if terminated || truncated {
            Phase::Ended
        } else {
            Phase::Running
        };
        self.state = Some((t.next, phase));
        Ok(DreamStep {
            reward,
            terminated,
            truncated,
            probs: pred.probs,
            p_terminal: pred.p_terminal,
        })
    }

    /// The info dict of a dream session: after a reset (`step` None) and after a step
    /// alike it has the reward model's keys, so that vector envs can stack infos.
    pub fn info(&self, step: Option<&DreamStep>) -> StepInfo {
        let certain_zero = crate::plan::blocks::RewardPrediction::certain(0.0, false);
        StepInfo {
            lives: 0,
            episode_frame_number: self.steps * u64::from(self.real.options().frameskip),
            frame_number: 0,
            elapsed_steps: self.steps,
            episode_return: self.episode_return,
            reward_probs: Some(step.map_or(certain_zero.probs, |s| s.probs)),
            p_terminal: Some(step.map_or(certain_zero.p_terminal, |s| s.p_terminal)),
            paired: None,
        }
    }

    /// The dream half of a paired step, compared with the real env's current frames.
    pub fn paired_info(
        &self,
        sim: &S,
        step: &DreamStep,
        real_reward: f64,
    ) -> Result<PairedInfo, EnvError> {
        let stack = self.observation(sim)?;
        let real = self.real.newest_frame();
        let dream = &stack[stack.len() - PIX..];
        let (l1, psnr) = l1_psnr(dream, real);
        let objects = object_figures(dream, real, &self.synced);
        Ok(PairedInfo {
            dream_obs: Observation {
                shape: self.real.observation_shape().to_vec(),
                dtype: Dtype::Uint8,
                data: stack,
            },
            dream_reward: step.reward,
            dream_terminated: step.terminated,
            reward_probs: step.probs,
            l1,
            psnr,
            reward_agree: reward_class(step.reward as f32) == reward_class(real_reward as f32),
            steps_since_sync: self.since_sync,
            objects: Some(objects),
        })
    }

    /// Gray newest dream frame as `84 × 84 × 3` RGB.
    pub fn render_rgb(&self, sim: &S) -> Result<Vec<u8>, EnvError> {
        Ok(self
            .newest_frame(sim)?
            .iter()
            .flat_map(|&g| [g, g, g])
            .collect())
    }
}

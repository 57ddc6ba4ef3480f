//! Dream and paired sessions: the learned model stepped as an environment, alone or
//! beside the real emulator.

use super::model::{draw_noise, DreamIn, ModelHandle};
use crate::env::objects::changed_pixel_l1;
use crate::env::{AtariEnv, EnvError, Objects};
use crate::learn::nets::{FRAMES, PIX};
use gats_schemas::{ObjectFigures, PairedInfo, StepInfo};
use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64;

/// Why a dream step failed.
#[derive(Debug, thiserror::Error)]
pub enum DreamError {
    /// The env refused (invalid action, needs reset).
    #[error(transparent)]
    Env(#[from] EnvError),
    /// The model failed.
    #[error("model: {0}")]
    Model(String),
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

/// A dream: the frame stack the model steps, its RNG (GAN noise and reward draws) and
/// the real env it starts from (and, paired, steps beside).
pub struct Dream {
    /// The real env: reset source; in paired sessions, stepped with the same actions.
    pub real: AtariEnv,
    stack: Vec<u8>,
    /// The real frame the dream last started from (reset or resync): what copying predicts.
    synced: Vec<u8>,
    rng: Pcg64,
    horizon: Option<u64>,
    steps: u64,
    since_sync: u64,
    episode_return: f64,
    /// 0: never reset, 1: running, 2: ended (terminated or truncated).
    phase: u8,
}

/// The reward's sign class: -1, 0 or +1.
fn clipped(r: f64) -> f64 {
    if r > 0.0 {
        1.0
    } else if r < 0.0 {
        -1.0
    } else {
        0.0
    }
}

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

impl Dream {
    /// A dream over `real`'s starting states, truncated after `horizon` steps if given.
    pub fn new(real: AtariEnv, horizon: Option<u64>) -> Self {
        Dream {
            real,
            stack: Vec::new(),
            synced: Vec::new(),
            rng: Pcg64::seed_from_u64(0),
            horizon,
            steps: 0,
            since_sync: 0,
            episode_return: 0.0,
            phase: 0,
        }
    }

    /// Starts a dream from a real reset. `seed` seeds both the real reset and the dream's
    /// RNG; without one both continue their streams.
    pub fn reset(&mut self, seed: Option<u64>) {
        self.real.reset(seed);
        if let Some(s) = seed {
            // A stream distinct from the emulator's, fixed by the seed.
            self.rng = Pcg64::seed_from_u64(s ^ 0x6761_7473_6472_6561);
        }
        self.stack = self.real.observation();
        self.synced = self.real.newest_frame().to_vec();
        self.steps = 0;
        self.since_sync = 0;
        self.episode_return = 0.0;
        self.phase = 1;
    }

    /// The dream restarts from the real env's current frames (paired sessions).
    pub fn resync(&mut self) -> Result<(), EnvError> {
        if self.phase == 0 {
            return Err(EnvError::NeedsReset("the env was never reset"));
        }
        self.stack = self.real.observation();
        self.synced = self.real.newest_frame().to_vec();
        self.since_sync = 0;
        self.phase = 1;
        Ok(())
    }

    /// The dream's frame stack (`FRAMES × 84 × 84`).
    pub fn observation(&self) -> &[u8] {
        &self.stack
    }

    /// One dreamed step. `strict`: refuse to step an ended dream (dream sessions); paired
    /// sessions keep dreaming while the real episode runs.
    pub fn step(
        &mut self,
        action: i64,
        model: &ModelHandle,
        strict: bool,
    ) -> Result<DreamStep, DreamError> {
        match self.phase {
            0 => return Err(EnvError::NeedsReset("the env was never reset").into()),
            2 if strict => {
                return Err(EnvError::NeedsReset("the dreamed episode ended; call reset").into())
            }
            _ => {}
        }
        let n = model.num_actions();
        let a = usize::try_from(action)
            .ok()
            .filter(|&a| a < n)
            .ok_or(EnvError::InvalidAction { action, n })?;
        let out = model
            .dream(DreamIn {
                states: self.stack.clone(),
                actions: vec![a],
                noise: draw_noise(&mut self.rng, 1),
            })
            .map_err(DreamError::Model)?;
        let pred = out.preds[0];
        let reward = draw_reward(&mut self.rng, pred.probs);
        self.stack.drain(..PIX);
        self.stack.extend_from_slice(&out.frames[..PIX]);
        debug_assert_eq!(self.stack.len(), FRAMES * PIX);
        self.steps += 1;
        self.since_sync += 1;
        self.episode_return += reward;
        let terminated = pred.p_terminal > 0.5;
        let truncated = !terminated && self.horizon.is_some_and(|h| self.steps >= h);
        if terminated || truncated {
            self.phase = 2;
        }
        Ok(DreamStep {
            reward,
            terminated,
            truncated,
            probs: pred.probs,
            p_terminal: pred.p_terminal,
        })
    }

    /// The info dict of a dream session.
    pub fn info(&self, step: Option<&DreamStep>) -> StepInfo {
        StepInfo {
            lives: 0,
            episode_frame_number: self.steps * u64::from(self.real.options().frameskip),
            frame_number: 0,
            elapsed_steps: self.steps,
            episode_return: self.episode_return,
            reward_probs: step.map(|s| s.probs),
            p_terminal: step.map(|s| s.p_terminal),
            paired: None,
        }
    }

    /// The dream half of a paired step, compared with the real env's current frames.
    pub fn paired_info(
        &self,
        step: &DreamStep,
        real_reward: f64,
        obs_shape: Vec<u32>,
    ) -> PairedInfo {
        let (r, d) = (
            self.real.newest_frame(),
            &self.stack[self.stack.len() - PIX..],
        );
        let (mut abs, mut sq) = (0.0f64, 0.0f64);
        for (&x, &y) in r.iter().zip(d) {
            let e = (x as f64 - y as f64) / 255.0;
            abs += e.abs();
            sq += e * e;
        }
        let mse = sq / PIX as f64;
        PairedInfo {
            dream_obs: gats_schemas::Observation {
                shape: obs_shape,
                dtype: "uint8".into(),
                data: self.stack.clone(),
            },
            dream_reward: step.reward,
            dream_terminated: step.terminated,
            reward_probs: step.probs,
            l1: abs / PIX as f64,
            psnr: if mse > 0.0 {
                (10.0 * (1.0 / mse).log10()).min(99.0)
            } else {
                99.0
            },
            reward_agree: step.reward == clipped(real_reward),
            steps_since_sync: self.since_sync,
            objects: Some(object_figures(d, r, &self.synced)),
        }
    }

    /// Gray newest dream frame as `84 × 84 × 3` RGB.
    pub fn render_rgb(&self) -> Vec<u8> {
        self.stack[self.stack.len() - PIX..]
            .iter()
            .flat_map(|&g| [g, g, g])
            .collect()
    }
}

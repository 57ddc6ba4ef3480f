//! Session kinds behind one trait: the router calls [`Session`] and never asks which
//! kind it holds. Real sessions run the emulator; dream sessions step the simulator;
//! paired sessions step both and compare them. A new kind is a new implementation.

use super::errors::{block_error, env_error, err};
use crate::env::{AtariEnv, EnvError};
use crate::nets::{FRAMES, SIDE};
use crate::sim::dream::{stack_observation, AfterEnd, Dream, DreamError, DreamStep};
use crate::sim::Simulator;
use gats_schemas::*;
use std::sync::Arc;

/// What a session answers; the router adds nothing but the lookup.
pub trait Session<S: Simulator>: Send {
    /// `reset`.
    fn reset(&mut self, seed: Option<u64>) -> Result<ResetReply, ErrorBody>;
    /// `step`.
    fn step(&mut self, action: i64) -> Result<StepReply, ErrorBody>;
    /// `render`: the frame a person would look at.
    fn render(&mut self) -> Result<RenderReply, ErrorBody>;
    /// `resync`: only paired sessions can.
    fn resync(&mut self) -> Result<ResetReply, ErrorBody> {
        Err(err(
            ErrorCode::InvalidArgument,
            "this is not a paired session; only those can resync",
        ))
    }
    /// The simulator's state a plan from this session starts at.
    fn plan_root(&mut self, sim: &S) -> Result<S::State, ErrorBody>;
    /// Its steps wait on the shared model worker (the batch scheduler gives those a
    /// thread each, so that they reach the worker together).
    fn steps_model(&self) -> bool;
}

/// The preprocessing the nets were trained on; dream and paired sessions need it.
pub fn fits_model(o: &EnvOptions) -> Result<(), ErrorBody> {
    if o.frameskip != 4
        || o.screen_size != SIDE as u32
        || o.stack_size != FRAMES as u32
        || o.full_action_space
    {
        return Err(err(
            ErrorCode::InvalidArgument,
            "the model was trained on frameskip 4, screen_size 84, stack_size 4 and the minimal action set",
        ));
    }
    Ok(())
}

fn obs_of(env: &AtariEnv) -> Observation {
    Observation {
        shape: env.observation_shape().to_vec(),
        dtype: Dtype::Uint8,
        data: env.observation(),
    }
}

fn dream_error(e: DreamError) -> ErrorBody {
    match e {
        DreamError::Env(e) => env_error(e),
        DreamError::Model(e) => block_error(e),
    }
}

fn rgb(shape: Vec<u32>, data: Vec<u8>) -> RenderReply {
    RenderReply {
        frame: Observation {
            shape,
            dtype: Dtype::Uint8,
            data,
        },
    }
}

/// The emulator.
pub struct RealSession(pub AtariEnv);

impl<S: Simulator> Session<S> for RealSession {
    fn reset(&mut self, seed: Option<u64>) -> Result<ResetReply, ErrorBody> {
        let env = &mut self.0;
        env.reset(seed);
        Ok(ResetReply {
            obs: obs_of(env),
            info: env.info(),
        })
    }

    fn step(&mut self, action: i64) -> Result<StepReply, ErrorBody> {
        let env = &mut self.0;
        let s = env.step(action).map_err(env_error)?;
        Ok(StepReply {
            obs: obs_of(env),
            reward: s.reward,
            terminated: s.terminated,
            truncated: s.truncated,
            info: env.info(),
        })
    }

    fn render(&mut self) -> Result<RenderReply, ErrorBody> {
        Ok(rgb(vec![210, 160, 3], self.0.render_rgb()))
    }

    fn plan_root(&mut self, sim: &S) -> Result<S::State, ErrorBody> {
        if !self.0.was_reset() {
            return Err(env_error(EnvError::NeedsReset("the env was never reset")));
        }
        fits_model(self.0.options()).map_err(|_| {
            err(
                ErrorCode::InvalidArgument,
                "that session's observations do not fit the model (stack 4 of 84×84, frameskip 4, minimal actions)",
            )
        })?;
        Ok(sim.state_of(&mut self.0))
    }

    fn steps_model(&self) -> bool {
        false
    }
}

/// The simulator, started from real resets.
pub struct DreamSession<S: Simulator> {
    dream: Dream<S>,
    sim: Arc<S>,
}

impl<S: Simulator> DreamSession<S> {
    /// A dream over `real`'s resets.
    pub fn new(real: AtariEnv, sim: Arc<S>) -> Self {
        let horizon = real.options().horizon;
        DreamSession {
            dream: Dream::new(real, horizon),
            sim,
        }
    }

    fn obs(&self) -> Result<Observation, ErrorBody> {
        let data = self.dream.observation(&self.sim).map_err(env_error)?;
        Ok(stack_observation(data, SIDE as u32))
    }
}

impl<S: Simulator> Session<S> for DreamSession<S> {
    fn reset(&mut self, seed: Option<u64>) -> Result<ResetReply, ErrorBody> {
        self.dream.reset(seed, &self.sim);
        Ok(ResetReply {
            obs: self.obs()?,
            info: self.dream.info(None),
        })
    }

    fn step(&mut self, action: i64) -> Result<StepReply, ErrorBody> {
        let s = self
            .dream
            .step(action, &self.sim, AfterEnd::Refuse)
            .map_err(dream_error)?;
        Ok(StepReply {
            obs: self.obs()?,
            reward: s.reward,
            terminated: s.terminated,
            truncated: s.truncated,
            info: self.dream.info(Some(&s)),
        })
    }

    fn render(&mut self) -> Result<RenderReply, ErrorBody> {
        let data = self.dream.render_rgb(&self.sim).map_err(env_error)?;
        Ok(rgb(vec![SIDE as u32, SIDE as u32, 3], data))
    }

    fn plan_root(&mut self, _sim: &S) -> Result<S::State, ErrorBody> {
        self.dream.state().cloned().map_err(env_error)
    }

    fn steps_model(&self) -> bool {
        true
    }
}

/// The emulator and the simulator stepped together with the same actions; the
/// observations are the real env's, the dream's ride in `info.paired`.
pub struct PairedSession<S: Simulator> {
    dream: Dream<S>,
    sim: Arc<S>,
}

impl<S: Simulator> PairedSession<S> {
    /// A pair over `real`.
    pub fn new(real: AtariEnv, sim: Arc<S>) -> Self {
        let horizon = real.options().horizon;
        PairedSession {
            dream: Dream::new(real, horizon),
            sim,
        }
    }

    fn real_reply(&mut self) -> ResetReply {
        ResetReply {
            obs: obs_of(&self.dream.real),
            info: self.dream.real.info(),
        }
    }

    fn paired_info(&self, s: &DreamStep, real_reward: f64) -> Result<PairedInfo, ErrorBody> {
        self.dream
            .paired_info(&self.sim, s, real_reward)
            .map_err(env_error)
    }
}

impl<S: Simulator> Session<S> for PairedSession<S> {
    fn reset(&mut self, seed: Option<u64>) -> Result<ResetReply, ErrorBody> {
        self.dream.reset(seed, &self.sim);
        Ok(self.real_reply())
    }

    fn step(&mut self, action: i64) -> Result<StepReply, ErrorBody> {
        // Atomic: everything that can refuse is checked, and the model (which can fail)
        // steps, before the real env moves; a failure leaves both halves as they were.
        let n = self.dream.real.num_actions();
        if usize::try_from(action).map_or(true, |a| a >= n) {
            return Err(env_error(EnvError::InvalidAction { action, n }));
        }
        self.dream.state().map_err(env_error)?;
        if self.dream.real.episode_ended() {
            return Err(env_error(EnvError::NeedsReset("the episode has ended")));
        }
        let s = self
            .dream
            .step(action, &self.sim, AfterEnd::Continue)
            .map_err(dream_error)?;
        let real = self.dream.real.step(action).map_err(env_error)?;
        let mut info = self.dream.real.info();
        info.reward_probs = Some(s.probs);
        info.p_terminal = Some(s.p_terminal);
        info.paired = Some(self.paired_info(&s, real.reward)?);
        Ok(StepReply {
            obs: obs_of(&self.dream.real),
            reward: real.reward,
            terminated: real.terminated,
            truncated: real.truncated,
            info,
        })
    }

    fn render(&mut self) -> Result<RenderReply, ErrorBody> {
        Ok(rgb(vec![210, 160, 3], self.dream.real.render_rgb()))
    }

    fn resync(&mut self) -> Result<ResetReply, ErrorBody> {
        self.dream.resync(&self.sim).map_err(env_error)?;
        Ok(self.real_reply())
    }

    fn plan_root(&mut self, sim: &S) -> Result<S::State, ErrorBody> {
        self.dream.state().map_err(env_error)?;
        Ok(sim.state_of(&mut self.dream.real))
    }

    fn steps_model(&self) -> bool {
        true
    }
}

/// A new session of `kind` over `env` (dream and paired need `sim`).
pub fn open<S: Simulator>(
    kind: EnvKind,
    env: AtariEnv,
    sim: Option<&Arc<S>>,
) -> Result<Box<dyn Session<S>>, ErrorBody> {
    let needs_model = || {
        err(
            ErrorCode::Unsupported,
            format!(
                "kind {:?} needs a model; this server runs without one (start gats-serve with --model)",
                kind.as_str()
            ),
        )
    };
    Ok(match kind {
        EnvKind::Real => Box::new(RealSession(env)),
        EnvKind::Dream => Box::new(DreamSession::new(env, sim.ok_or_else(needs_model)?.clone())),
        EnvKind::Paired => Box::new(PairedSession::new(
            env,
            sim.ok_or_else(needs_model)?.clone(),
        )),
    })
}

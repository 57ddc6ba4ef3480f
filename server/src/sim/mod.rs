//! The simulator a server hosts and eval measures: any [`WorldModel`] that can start
//! from the real game and show its frames. Three are built in, and a user's own model
//! is served by implementing [`Simulator`] (see `server/examples/own_model.rs`):
//!
//! - [`nets::NetSim`]: the learned GDM + RP (Q or Q′ at the leaves), run by one worker
//!   thread that micro-batches every request in flight;
//! - [`EmulatorSim`]: the real game (an exact dream; plans are the oracle's);
//! - [`CopySim`]: the last frame again (the baseline of every fidelity figure).
//!
//! [`dream::Dream`] steps any of them as an environment.

pub mod dream;
pub mod nets;

use crate::env::AtariEnv;
use crate::nets::{FRAMES, PIX};
use crate::plan::blocks::{BlockResult, Transition, ValueFn, WorldModel};
use crate::plan::copy::{copy_model, CopyModel};
use crate::plan::oracle::{Emulator, OracleState};
use gats_schemas::ModelInfo;
use rand_pcg::Pcg64;

pub use dream::{Dream, DreamError, DreamStep};
pub use nets::NetSim;

/// A world model that can be served: dreamed in, paired with the real game, planned in.
/// States are what the model steps; the frames are what clients see.
pub trait Simulator: WorldModel<State: Send + 'static> + Send + Sync + 'static {
    /// What `info` says of the model (the server fills in `max_plan_depth`).
    fn describe(&self) -> ModelInfo;
    /// The model's state at the real env's current point: where a dream starts (reset)
    /// and restarts (resync), and where a plan from a session begins.
    fn state_of(&self, env: &mut AtariEnv) -> Self::State;
    /// The state a client's frame stack (`FRAMES × PIX` bytes) stands for, for plans
    /// from an observation; a model that needs more than frames refuses, saying why.
    fn state_from_frames(&self, frames: &[u8]) -> Result<Self::State, String>;
    /// The frame stack of a state, oldest frame first (`FRAMES × PIX` bytes).
    fn frames(&self, state: &Self::State) -> Vec<u8>;
    /// The values of plan leaves, per action.
    fn leaf_values(&self, states: &[Self::State]) -> BlockResult<Vec<Vec<f32>>>;
    /// A batch request is about to step this many model sessions at once, each on its
    /// own thread: a simulator that batches model calls may wait for all of them before
    /// it runs one (default: nothing).
    fn expect(&self, _steps: usize) {}
}

/// A simulator's [`Simulator::leaf_values`] as the planner's [`ValueFn`].
pub struct LeafValues<'a, S>(pub &'a S);

impl<S: Simulator> ValueFn<S::State> for LeafValues<'_, S> {
    fn values(&self, states: &[S::State]) -> BlockResult<Vec<Vec<f32>>> {
        self.0.leaf_values(states)
    }
}

/// `info` of a model that was not trained.
fn untrained(kind: &str) -> ModelInfo {
    ModelInfo {
        kind: kind.into(),
        path: kind.into(),
        // Every untrained model of a kind plans alike.
        digest: kind.into(),
        gats_version: env!("CARGO_PKG_VERSION").into(),
        train_steps: 0,
        model_updates: 0,
        wall_s: 0.0,
        train_depth: 0,
        ngf: 0,
        max_plan_depth: 0,
        precision: String::new(),
        leaves: String::new(),
        fidelity: None,
    }
}

/// Zero for every action: plans by rewards alone.
fn zeros(n: usize, actions: usize) -> Vec<Vec<f32>> {
    vec![vec![0.0; actions]; n]
}

/// The real game as the dream: a paired session's error is exactly zero (with sticky
/// actions off), and plans are the oracle's, leaves valued 0 (rewards alone).
pub struct EmulatorSim(pub Emulator);

impl WorldModel for EmulatorSim {
    type State = OracleState;

    fn num_actions(&self) -> usize {
        self.0.num_actions()
    }

    fn expand(
        &self,
        states: &[OracleState],
        actions: &[usize],
        rng: &mut Pcg64,
    ) -> BlockResult<Vec<Transition<OracleState>>> {
        self.0.expand(states, actions, rng)
    }
}

impl Simulator for EmulatorSim {
    fn describe(&self) -> ModelInfo {
        untrained("emulator")
    }

    fn state_of(&self, env: &mut AtariEnv) -> OracleState {
        Emulator::state_of(env)
    }

    fn state_from_frames(&self, _frames: &[u8]) -> Result<OracleState, String> {
        Err("the emulator cannot start from frames alone: plan from a session (env_id)".into())
    }

    fn frames(&self, state: &OracleState) -> Vec<u8> {
        state.snapshot.observation()
    }

    fn leaf_values(&self, states: &[OracleState]) -> BlockResult<Vec<Vec<f32>>> {
        Ok(zeros(states.len(), self.num_actions()))
    }
}

/// Copying the last frame as the dream: no motion, no reward, no end; leaves valued 0.
pub struct CopySim(pub CopyModel);

impl CopySim {
    /// Copying over `FRAMES × PIX` stacks with `num_actions` actions.
    pub fn new(num_actions: usize) -> Self {
        CopySim(copy_model(PIX, num_actions))
    }
}

impl WorldModel for CopySim {
    type State = Vec<u8>;

    fn num_actions(&self) -> usize {
        self.0.num_actions()
    }

    fn expand(
        &self,
        states: &[Vec<u8>],
        actions: &[usize],
        rng: &mut Pcg64,
    ) -> BlockResult<Vec<Transition<Vec<u8>>>> {
        self.0.expand(states, actions, rng)
    }
}

/// A `FRAMES × PIX` stack, checked.
pub fn stack_of(frames: &[u8]) -> Result<Vec<u8>, String> {
    if frames.len() == FRAMES * PIX {
        Ok(frames.to_vec())
    } else {
        Err(format!(
            "a state is {FRAMES} frames of {PIX} bytes ({} bytes); got {}",
            FRAMES * PIX,
            frames.len()
        ))
    }
}

impl Simulator for CopySim {
    fn describe(&self) -> ModelInfo {
        untrained("copy")
    }

    fn state_of(&self, env: &mut AtariEnv) -> Vec<u8> {
        env.observation()
    }

    fn state_from_frames(&self, frames: &[u8]) -> Result<Vec<u8>, String> {
        stack_of(frames)
    }

    fn frames(&self, state: &Vec<u8>) -> Vec<u8> {
        state.clone()
    }

    fn leaf_values(&self, states: &[Vec<u8>]) -> BlockResult<Vec<Vec<f32>>> {
        Ok(zeros(states.len(), self.num_actions()))
    }
}

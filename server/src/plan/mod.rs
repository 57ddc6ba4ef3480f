//! Planners over the [`crate::blocks`] traits, and the emulator as an oracle model.
//!
//! - [`tree::FullTree`]: the paper's planner, the full tree of depth H, one batched
//!   model call per level, leaves valued by Q: value = Σ γ^i r̂_i + γ^H max_a Q(leaf, a).
//! - [`uct::Uct`]: UCT with the same max backup, for deeper horizons on a budget.
//! - [`oracle::Emulator`]: the real game via cloneState/restoreState, a `Dynamics` and
//!   `RewardModel` for comparison and tests.

pub mod oracle;
pub mod tree;
pub mod uct;

use crate::blocks::{BlockResult, ValueFn};

pub use tree::FullTree;
pub use uct::Uct;

/// A value function that gives every action the same value (planning on rewards alone).
#[derive(Debug, Clone, Copy)]
pub struct ConstValue {
    /// The value.
    pub value: f32,
    /// Number of actions.
    pub num_actions: usize,
}

impl<S> ValueFn<S> for ConstValue {
    fn values(&mut self, states: &[S]) -> BlockResult<Vec<Vec<f32>>> {
        Ok(vec![vec![self.value; self.num_actions]; states.len()])
    }
}

/// Index of the largest value (the first on ties).
pub fn argmax(v: &[f32]) -> usize {
    let mut best = 0;
    for (i, &x) in v.iter().enumerate() {
        if x > v[best] {
            best = i;
        }
    }
    best
}

/// Largest value (−∞ for none).
pub fn max(v: &[f32]) -> f32 {
    v.iter().copied().fold(f32::NEG_INFINITY, f32::max)
}

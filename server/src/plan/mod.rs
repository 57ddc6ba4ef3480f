//! The paper's blocks as traits, the planners over them, and the non-learned models.
//!
//! - [`blocks`]: `Dynamics`, `RewardModel`, `ValueFn`, `WorldModel`, `Planner`.
//! - [`tree::FullTree`]: the paper's planner, the full tree of depth H, one batched
//!   model call per level, leaves valued by Q: value = Σ γ^i r̂_i + γ^H max_a Q(leaf, a).
//! - [`uct::Uct`]: UCT with the same max backup, for deeper horizons on a budget.
//! - [`AnyPlanner`]: the one place a planner is built from its kind and settings (the
//!   trainer, eval and the server all use it).
//! - [`oracle::Emulator`]: the real game via cloneState/restoreState.
//! - [`copy`]: copying the last frame, the floor every fidelity figure is held against.

pub mod blocks;
pub mod copy;
pub mod oracle;
pub mod tree;
pub mod uct;

pub use blocks::{
    BlockError, BlockResult, Blocks, Dynamics, Plan, PlanStats, Planner, RewardModel,
    RewardPrediction, Transition, ValueFn, World, WorldModel,
};
pub use gats_schemas::PlannerKind;
pub use tree::FullTree;
pub use uct::Uct;

use rand_pcg::Pcg64;

/// Most UCT expansions one plan may ask for.
pub const MAX_SIMULATIONS: usize = 4096;

/// A value function that gives every action the same value (planning on rewards alone).
#[derive(Debug, Clone, Copy)]
pub struct ConstValue {
    /// The value.
    pub value: f32,
    /// Number of actions.
    pub num_actions: usize,
}

impl<S> ValueFn<S> for ConstValue {
    fn values(&self, states: &[S]) -> BlockResult<Vec<Vec<f32>>> {
        Ok(vec![vec![self.value; self.num_actions]; states.len()])
    }
}

/// A planner chosen by kind: what a config or a plan request names.
#[derive(Debug, Clone, Copy)]
pub enum AnyPlanner {
    /// The full tree.
    Tree(FullTree),
    /// UCT.
    Uct(Uct),
}

impl AnyPlanner {
    /// The planner of `kind` at `depth` (UCT with `simulations` expansions and
    /// exploration 1); refuses a depth past the full tree's [`tree::MAX_DEPTH`] or a
    /// budget past [`MAX_SIMULATIONS`].
    pub fn new(kind: PlannerKind, depth: usize, simulations: usize) -> BlockResult<Self> {
        if depth > tree::MAX_DEPTH {
            return Err(BlockError::Shape(format!(
                "depth {depth} exceeds the maximum {}",
                tree::MAX_DEPTH
            )));
        }
        Ok(match kind {
            PlannerKind::Tree => AnyPlanner::Tree(FullTree { depth }),
            PlannerKind::Uct => {
                if !(1..=MAX_SIMULATIONS).contains(&simulations) {
                    return Err(BlockError::Shape(format!(
                        "simulations {simulations} is not in 1..={MAX_SIMULATIONS}"
                    )));
                }
                AnyPlanner::Uct(Uct {
                    depth,
                    simulations,
                    exploration: 1.0,
                })
            }
        })
    }
}

impl AnyPlanner {
    /// The most states a plan expands over `num_actions` actions (what bounds its work
    /// and memory): Σ_{h=1..H} A^h for the full tree, simulations × A for UCT.
    pub fn max_states(&self, num_actions: usize) -> usize {
        match self {
            AnyPlanner::Tree(t) => (1..=t.depth as u32)
                .map(|h| num_actions.saturating_pow(h))
                .fold(0, usize::saturating_add),
            AnyPlanner::Uct(u) => u.simulations.saturating_mul(num_actions),
        }
    }
}

impl Planner for AnyPlanner {
    fn plan<M: WorldModel + ?Sized>(
        &self,
        root: &M::State,
        world: &World<'_, M>,
        rng: &mut Pcg64,
    ) -> BlockResult<Plan> {
        match self {
            AnyPlanner::Tree(p) => p.plan(root, world, rng),
            AnyPlanner::Uct(p) => p.plan(root, world, rng),
        }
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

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

/// The actions of a game grouped by effect: a plan expands one action per group (its
/// representative, the first) and reports each action the value of its group.
///
/// Pong's six actions have three effects (measured from 300 random states, emulator
/// clone/restore, 4 frames per action: NOOP and FIRE differed in 2, RIGHT and RIGHTFIRE
/// in 2, LEFT and LEFTFIRE in 1, all around the serve), so [`ActionClasses::by_effect`]
/// puts an action with its FIRE variant: a depth-2 tree expands 12 states, not 42.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ActionClasses {
    /// The action expanded for each group.
    pub representatives: Vec<usize>,
    /// The group of each action.
    pub class_of: Vec<usize>,
}

impl ActionClasses {
    /// Every action its own group.
    pub fn all(num_actions: usize) -> Self {
        ActionClasses {
            representatives: (0..num_actions).collect(),
            class_of: (0..num_actions).collect(),
        }
    }

    /// Groups by ALE action meaning with FIRE left out (`RIGHTFIRE` with `RIGHT`,
    /// `FIRE` with `NOOP`): Pong's distinct effects.
    pub fn by_effect(meanings: &[String]) -> Self {
        let effect = |m: &str| match m.replace("FIRE", "") {
            e if e.is_empty() => "NOOP".to_string(),
            e => e,
        };
        let mut names: Vec<String> = Vec::new();
        let mut representatives = Vec::new();
        let class_of = meanings
            .iter()
            .enumerate()
            .map(|(a, m)| {
                let e = effect(m);
                names.iter().position(|n| *n == e).unwrap_or_else(|| {
                    names.push(e);
                    representatives.push(a);
                    names.len() - 1
                })
            })
            .collect();
        ActionClasses {
            representatives,
            class_of,
        }
    }

    /// Values per group (a plan over the representatives) as values per action; values
    /// already per action pass unchanged.
    pub fn widen(&self, values: Vec<f32>) -> Vec<f32> {
        if values.len() == self.class_of.len() {
            return values;
        }
        // A value function of another width (a user's model) gives NaN, not a panic.
        self.class_of
            .iter()
            .map(|&c| values.get(c).copied().unwrap_or(f32::NAN))
            .collect()
    }

    /// An action per group as the planner's actions.
    pub fn actions(&self) -> &[usize] {
        &self.representatives
    }
}

/// A world model whose planner action `i` is the model's action `actions[i]`: planning
/// over a subset (one action per distinct effect).
pub struct Restricted<'a, M: ?Sized> {
    /// The model.
    pub model: &'a M,
    /// The model's action for each planner action.
    pub actions: &'a [usize],
}

impl<M: ?Sized> Restricted<'_, M> {
    /// The model's actions for planner actions.
    fn map(&self, actions: &[usize]) -> BlockResult<Vec<usize>> {
        actions
            .iter()
            .map(|&a| {
                self.actions.get(a).copied().ok_or_else(|| {
                    BlockError::Shape(format!("action {a} of {}", self.actions.len()))
                })
            })
            .collect()
    }
}

impl<M: WorldModel + ?Sized> WorldModel for Restricted<'_, M> {
    type State = M::State;

    fn num_actions(&self) -> usize {
        self.actions.len()
    }

    fn expand(
        &self,
        states: &[M::State],
        actions: &[usize],
        rng: &mut Pcg64,
    ) -> BlockResult<Vec<Transition<M::State>>> {
        self.model.expand(states, &self.map(actions)?, rng)
    }

    fn expand_children(
        &self,
        parents: &[M::State],
        actions: &[usize],
        rng: &mut Pcg64,
    ) -> BlockResult<Vec<Transition<M::State>>> {
        self.model
            .expand_children(parents, &self.map(actions)?, rng)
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pong_actions_group_by_effect_and_values_widen_back() {
        let meanings: Vec<String> = ["NOOP", "FIRE", "RIGHT", "LEFT", "RIGHTFIRE", "LEFTFIRE"]
            .map(String::from)
            .to_vec();
        let c = ActionClasses::by_effect(&meanings);
        assert_eq!(c.representatives, vec![0, 2, 3]);
        assert_eq!(c.class_of, vec![0, 0, 1, 2, 1, 2]);
        assert_eq!(
            c.widen(vec![0.5, -1.0, 2.0]),
            vec![0.5, 0.5, -1.0, 2.0, -1.0, 2.0]
        );
        // Values already per action (a depth-0 plan) pass unchanged.
        assert_eq!(c.widen(vec![1.0; 6]), vec![1.0; 6]);
        assert_eq!(ActionClasses::all(3).representatives, vec![0, 1, 2]);
    }

    #[test]
    fn a_plan_bounds_its_states() {
        let tree = AnyPlanner::new(PlannerKind::Tree, 3, 1).unwrap();
        assert_eq!(tree.max_states(6), 6 + 36 + 216);
        assert_eq!(tree.max_states(3), 3 + 9 + 27);
        let uct = AnyPlanner::new(PlannerKind::Uct, 3, 64).unwrap();
        assert_eq!(uct.max_states(6), 384);
        assert!(AnyPlanner::new(PlannerKind::Uct, 3, 0).is_err());
        assert!(AnyPlanner::new(PlannerKind::Tree, 7, 1).is_err());
    }
}

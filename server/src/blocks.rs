//! The paper's replaceable blocks as traits. The planner, the training loop and the
//! server depend on these, never on the concrete nets: any frame generator, reward model
//! or value learner that implements them can be planned in.
//!
//! Every call is batched: the planner asks for a whole tree level at once.

use rand_pcg::Pcg64;

/// Errors of a block (a failed model call, an emulator refusal).
pub type BlockResult<T> = Result<T, BlockError>;

/// Why a block call failed.
#[derive(Debug, thiserror::Error)]
pub enum BlockError {
    /// A tensor operation failed.
    #[error("model: {0}")]
    Model(#[from] candle_core::Error),
    /// The emulator refused (for the oracle).
    #[error("emulator: {0}")]
    Env(#[from] crate::env::EnvError),
    /// The inputs do not fit the block.
    #[error("{0}")]
    Shape(String),
}

/// Batch of states × actions → next states (the GDM; the emulator as oracle).
pub trait Dynamics {
    /// What a state is to this model (a frame stack, an emulator snapshot…).
    type State: Clone;
    /// Number of discrete actions.
    fn num_actions(&self) -> usize;
    /// The next state of each `(states[i], actions[i])`. Stochastic models draw their
    /// noise from `rng`, so that a seed fixes the rollout.
    fn next_states(
        &mut self,
        states: &[Self::State],
        actions: &[usize],
        rng: &mut Pcg64,
    ) -> BlockResult<Vec<Self::State>>;
}

/// Predicted outcome of one transition.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RewardPrediction {
    /// Probabilities of the clipped rewards -1, 0, +1.
    pub probs: [f32; 3],
    /// Probability that the transition ends the episode.
    pub p_terminal: f32,
}

impl RewardPrediction {
    /// A certain outcome.
    pub fn certain(reward: f32, terminal: bool) -> Self {
        let class = crate::nets::rp::reward_class(reward);
        let mut probs = [0.0; 3];
        probs[class] = 1.0;
        RewardPrediction {
            probs,
            p_terminal: if terminal { 1.0 } else { 0.0 },
        }
    }

    /// Expected clipped reward.
    pub fn expected(&self) -> f32 {
        self.probs[2] - self.probs[0]
    }
}

/// States × actions × next states → reward class probabilities and termination.
pub trait RewardModel<S> {
    /// One prediction per transition.
    fn predict(
        &mut self,
        states: &[S],
        actions: &[usize],
        next: &[S],
    ) -> BlockResult<Vec<RewardPrediction>>;
}

/// States → Q value per action (Q, Q′).
pub trait ValueFn<S> {
    /// `values[i][a]` = Q(states[i], a).
    fn values(&mut self, states: &[S]) -> BlockResult<Vec<Vec<f32>>>;
}

/// What a planner decided, and how.
#[derive(Debug, Clone, PartialEq)]
pub struct Plan {
    /// The chosen first action.
    pub action: usize,
    /// Planned value of each first action.
    pub values: Vec<f32>,
    /// How much work it took.
    pub stats: PlanStats,
}

/// Work done by one planning call.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct PlanStats {
    /// Leaves valued by the value function.
    pub leaves: usize,
    /// Batched calls to the dynamics model.
    pub model_calls: usize,
    /// Wall time, in microseconds.
    pub micros: u64,
}

/// A model to plan in: dynamics, reward model and leaf values over one state type.
pub struct World<'a, D: Dynamics> {
    /// The dynamics.
    pub dynamics: &'a mut D,
    /// The reward model.
    pub reward: &'a mut dyn RewardModel<D::State>,
    /// The leaf values.
    pub value: &'a mut dyn ValueFn<D::State>,
    /// Discount.
    pub gamma: f32,
}

/// State → action + per-action values + stats.
pub trait Planner {
    /// Plans from `root` in `world`.
    fn plan<D: Dynamics>(
        &self,
        root: &D::State,
        world: &mut World<'_, D>,
        rng: &mut Pcg64,
    ) -> BlockResult<Plan>;
}

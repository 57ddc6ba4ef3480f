//! The paper's replaceable blocks as traits. The planners, the training loop, eval and
//! the server depend on these, never on the concrete nets: any frame generator, reward
//! model or value learner that implements them can be planned in and served.
//!
//! - [`Dynamics`]: states × actions → next states (the GDM; the emulator; copying).
//! - [`RewardModel`]: states × actions × next states → reward classes and termination.
//! - [`ValueFn`]: states → Q per action (Q, Q′).
//! - [`WorldModel`]: dynamics and rewards as one batched `expand`, what planners call;
//!   [`Blocks`] makes one from a separate [`Dynamics`] and [`RewardModel`].
//! - [`Planner`]: state → action + per-action values + stats.
//!
//! Every call is batched (a planner asks for a whole tree level at once) and takes
//! `&self`, so that one model serves many threads.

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
    /// A worker that runs the block has stopped or failed.
    #[error("{0}")]
    Worker(String),
    /// The block is overloaded: the work was dropped unrun (retry later).
    #[error("{0}")]
    Overloaded(String),
}

/// Batch of states × actions → next states.
pub trait Dynamics {
    /// What a state is to this model (a frame stack, an emulator snapshot…).
    type State: Clone;
    /// Number of discrete actions.
    fn num_actions(&self) -> usize;
    /// The next state of each `(states[i], actions[i])`. Stochastic models draw their
    /// noise from `rng`, so that a seed fixes the rollout.
    fn next_states(
        &self,
        states: &[Self::State],
        actions: &[usize],
        rng: &mut Pcg64,
    ) -> BlockResult<Vec<Self::State>>;
}

/// The clipped reward's class: 0 for −1, 1 for 0, 2 for +1 (the sign of `r`).
pub fn reward_class(r: f32) -> usize {
    if r > 0.0 {
        2
    } else if r < 0.0 {
        0
    } else {
        1
    }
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
        let mut probs = [0.0; 3];
        probs[reward_class(reward)] = 1.0;
        RewardPrediction {
            probs,
            p_terminal: if terminal { 1.0 } else { 0.0 },
        }
    }

    /// Expected clipped reward.
    pub fn expected(&self) -> f32 {
        self.probs[2] - self.probs[0]
    }

    /// The predicted episode end (p_terminal > 0.5).
    pub fn terminal(&self) -> bool {
        self.p_terminal > 0.5
    }
}

/// States × actions × next states → reward class probabilities and termination.
pub trait RewardModel<S> {
    /// One prediction per transition.
    fn predict(
        &self,
        states: &[S],
        actions: &[usize],
        next: &[S],
    ) -> BlockResult<Vec<RewardPrediction>>;
}

/// States → Q value per action (Q, Q′).
pub trait ValueFn<S> {
    /// `values[i][a]` = Q(states[i], a).
    fn values(&self, states: &[S]) -> BlockResult<Vec<Vec<f32>>>;
}

/// One expanded edge: where an action leads and what the model predicts of it.
#[derive(Debug, Clone, PartialEq)]
pub struct Transition<S> {
    /// The next state.
    pub next: S,
    /// The reward model's prediction for the transition.
    pub outcome: RewardPrediction,
}

/// A model to plan and dream in: dynamics and rewards behind one batched call, so that
/// an implementation that computes both at once (the nets' GDM + RP, the emulator) does.
pub trait WorldModel {
    /// What a state is to this model.
    type State: Clone;
    /// Number of discrete actions.
    fn num_actions(&self) -> usize;
    /// One step of each `(states[i], actions[i])`, noise drawn from `rng`.
    fn expand(
        &self,
        states: &[Self::State],
        actions: &[usize],
        rng: &mut Pcg64,
    ) -> BlockResult<Vec<Transition<Self::State>>>;

    /// Every one of `actions` from each parent, parent by parent (what a tree level
    /// asks): `parents.len() × actions.len()` transitions. A model that can share work
    /// between a state's children (the GDM's encoder) does so here.
    fn expand_children(
        &self,
        parents: &[Self::State],
        actions: &[usize],
        rng: &mut Pcg64,
    ) -> BlockResult<Vec<Transition<Self::State>>> {
        let states: Vec<Self::State> = parents
            .iter()
            .flat_map(|p| std::iter::repeat_n(p.clone(), actions.len()))
            .collect();
        let acts: Vec<usize> = (0..parents.len())
            .flat_map(|_| actions.iter().copied())
            .collect();
        self.expand(&states, &acts, rng)
    }
}

/// A [`Dynamics`] and a [`RewardModel`] of its states as one [`WorldModel`]: the
/// reward model sees the dynamics' next states.
#[derive(Debug, Clone)]
pub struct Blocks<D, R> {
    /// The dynamics.
    pub dynamics: D,
    /// The reward model.
    pub reward: R,
}

impl<D: Dynamics, R: RewardModel<D::State>> WorldModel for Blocks<D, R> {
    type State = D::State;

    fn num_actions(&self) -> usize {
        self.dynamics.num_actions()
    }

    fn expand(
        &self,
        states: &[D::State],
        actions: &[usize],
        rng: &mut Pcg64,
    ) -> BlockResult<Vec<Transition<D::State>>> {
        let next = self.dynamics.next_states(states, actions, rng)?;
        let outcomes = self.reward.predict(states, actions, &next)?;
        if outcomes.len() != next.len() {
            return Err(BlockError::Shape(format!(
                "the reward model gave {} predictions for {} transitions",
                outcomes.len(),
                next.len()
            )));
        }
        Ok(next
            .into_iter()
            .zip(outcomes)
            .map(|(next, outcome)| Transition { next, outcome })
            .collect())
    }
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
    /// Batched calls to the model.
    pub model_calls: usize,
    /// Wall time, in microseconds.
    pub micros: u64,
}

/// A model to plan in and the value of its leaves.
pub struct World<'a, M: WorldModel + ?Sized> {
    /// Dynamics and rewards.
    pub model: &'a M,
    /// The leaf values.
    pub value: &'a dyn ValueFn<M::State>,
    /// Discount.
    pub gamma: f32,
}

/// State → action + per-action values + stats.
pub trait Planner {
    /// Plans from `root` in `world`.
    fn plan<M: WorldModel + ?Sized>(
        &self,
        root: &M::State,
        world: &World<'_, M>,
        rng: &mut Pcg64,
    ) -> BlockResult<Plan>;
}

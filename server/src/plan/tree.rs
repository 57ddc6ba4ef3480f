//! The full tree of depth H (GATS' planner).

use super::blocks::{BlockError, BlockResult, Plan, PlanStats, Planner, World, WorldModel};
use super::{argmax, max};
use rand_pcg::Pcg64;
use std::time::Instant;

/// Deepest tree allowed: 6^6 = 46656 leaves for Pong's minimal action set.
pub const MAX_DEPTH: usize = 6;

/// Expands every action sequence of length `depth`, one batched model call per
/// level (A^h states at level h), values the A^depth leaves with one value
/// call, and backs up with a max at every level:
/// `q(s, a) = r̂(s, a) + γ (1 − p_term) max_a' q(s', a')`, `q(leaf, ·) = Q(leaf, ·)`.
/// Depth 0 is plain DQN: the root's Q values.
#[derive(Debug, Clone, Copy)]
pub struct FullTree {
    /// Planning depth H.
    pub depth: usize,
}

impl Planner for FullTree {
    fn plan<M: WorldModel + ?Sized>(
        &self,
        root: &M::State,
        world: &World<'_, M>,
        rng: &mut Pcg64,
    ) -> BlockResult<Plan> {
        if self.depth > MAX_DEPTH {
            return Err(BlockError::Shape(format!(
                "depth {} exceeds the maximum {MAX_DEPTH}",
                self.depth
            )));
        }
        let start = Instant::now();
        let a = world.model.num_actions();
        let gamma = world.gamma;
        let mut frontier = vec![root.clone()];
        // Per level: expected reward and continuation factor γ(1 − p_term) per edge.
        let mut rewards: Vec<Vec<f32>> = Vec::with_capacity(self.depth);
        let mut conts: Vec<Vec<f32>> = Vec::with_capacity(self.depth);
        for _ in 0..self.depth {
            let actions: Vec<usize> = (0..a).collect();
            let edges = world.model.expand_children(&frontier, &actions, rng)?;
            rewards.push(edges.iter().map(|e| e.outcome.expected()).collect());
            conts.push(
                edges
                    .iter()
                    .map(|e| gamma * (1.0 - e.outcome.p_terminal))
                    .collect(),
            );
            frontier = edges.into_iter().map(|e| e.next).collect();
        }
        let leaf_q = world.value.values(&frontier)?;
        let leaves = frontier.len();
        if self.depth == 0 {
            let values = leaf_q.into_iter().next().unwrap_or_default();
            return Ok(Plan {
                action: argmax(&values),
                values,
                stats: stats(1, 0, start),
            });
        }
        let mut v: Vec<f32> = leaf_q.iter().map(|q| max(q)).collect();
        let mut root_q = Vec::new();
        for h in (0..self.depth).rev() {
            let q: Vec<f32> = (0..rewards[h].len())
                .map(|e| rewards[h][e] + conts[h][e] * v[e])
                .collect();
            v = q.chunks(a).map(max).collect();
            if h == 0 {
                root_q = q;
            }
        }
        Ok(Plan {
            action: argmax(&root_q),
            values: root_q,
            stats: stats(leaves, self.depth, start),
        })
    }
}

fn stats(leaves: usize, model_calls: usize, start: Instant) -> PlanStats {
    PlanStats {
        leaves,
        model_calls,
        micros: start.elapsed().as_micros() as u64,
    }
}

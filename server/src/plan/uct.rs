//! UCT (Kocsis & Szepesvári 2006) over the same blocks, with the full tree's max
//! backup, so that with a budget covering the whole tree it returns the same values.

use super::blocks::{BlockResult, Plan, PlanStats, Planner, World, WorldModel};
use super::{argmax, max};
use rand_pcg::Pcg64;
use std::time::Instant;

/// UCT with depth limit and simulation budget. Each simulation descends by UCB1 to a
/// node not yet expanded and expands all its actions in one batched model call.
#[derive(Debug, Clone, Copy)]
pub struct Uct {
    /// Depth limit H.
    pub depth: usize,
    /// Expansions per plan.
    pub simulations: usize,
    /// Exploration constant of UCB1.
    pub exploration: f32,
}

struct Node<S> {
    state: S,
    depth: usize,
    visits: u32,
    /// Max-backed-up value of the node.
    value: f32,
    /// Filled on expansion: per action, (child index, reward, continuation factor).
    edges: Vec<(usize, f32, f32)>,
}

impl Planner for Uct {
    fn plan<M: WorldModel + ?Sized>(
        &self,
        root: &M::State,
        world: &World<'_, M>,
        rng: &mut Pcg64,
    ) -> BlockResult<Plan> {
        let start = Instant::now();
        let a = world.model.num_actions();
        let root_q = world.value.values(std::slice::from_ref(root))?.remove(0);
        let mut nodes = vec![Node {
            state: root.clone(),
            depth: 0,
            visits: 0,
            value: max(&root_q),
            edges: vec![],
        }];
        let (mut leaves, mut calls) = (1, 0);
        for _ in 0..self.simulations.max(1) {
            // Select.
            let mut path = vec![0usize];
            let mut cur = 0;
            while !nodes[cur].edges.is_empty() {
                let n = &nodes[cur];
                let ln = ((n.visits + 1) as f32).ln();
                // Unvisited children first (standard UCT), then UCB1.
                let score = |&(c, r, k): &(usize, f32, f32)| {
                    let child = &nodes[c];
                    if child.visits == 0 {
                        return f32::INFINITY;
                    }
                    r + k * child.value + self.exploration * (ln / child.visits as f32).sqrt()
                };
                let scores: Vec<f32> = n.edges.iter().map(score).collect();
                cur = n.edges[argmax(&scores)].0;
                path.push(cur);
            }
            // Expand (unless at the depth limit, where the node keeps its Q value).
            if nodes[cur].depth < self.depth {
                let actions: Vec<usize> = (0..a).collect();
                let (next, preds): (Vec<_>, Vec<_>) = world
                    .model
                    .expand_children(std::slice::from_ref(&nodes[cur].state), &actions, rng)?
                    .into_iter()
                    .map(|e| (e.next, e.outcome))
                    .unzip();
                let qs = world.value.values(&next)?;
                calls += 1;
                leaves += a;
                let depth = nodes[cur].depth + 1;
                let mut edges = Vec::with_capacity(a);
                for ((s, p), q) in next.into_iter().zip(preds).zip(qs) {
                    nodes.push(Node {
                        state: s,
                        depth,
                        visits: 0,
                        value: max(&q),
                        edges: vec![],
                    });
                    edges.push((
                        nodes.len() - 1,
                        p.expected(),
                        world.gamma * (1.0 - p.p_terminal),
                    ));
                }
                nodes[cur].edges = edges;
            }
            // Back up along the path with max.
            for &i in path.iter().rev() {
                nodes[i].visits += 1;
                if !nodes[i].edges.is_empty() {
                    let v = max(&nodes[i]
                        .edges
                        .iter()
                        .map(|&(c, r, k)| r + k * nodes[c].value)
                        .collect::<Vec<_>>());
                    nodes[i].value = v;
                }
            }
        }
        let values: Vec<f32> = if nodes[0].edges.is_empty() {
            root_q
        } else {
            nodes[0]
                .edges
                .iter()
                .map(|&(c, r, k)| r + k * nodes[c].value)
                .collect()
        };
        let stats = PlanStats {
            leaves,
            model_calls: calls,
            micros: start.elapsed().as_micros() as u64,
        };
        Ok(Plan {
            action: argmax(&values),
            values,
            stats,
        })
    }
}

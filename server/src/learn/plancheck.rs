//! Why a depth-1 plan in the learned model chooses what it chooses: on states of real
//! play, each first action's planned value split into its reward term and its leaf term,
//! each beside the same term in the true game (the emulator restored to the state, the
//! leaf valued by Q on the true next frame: with Q′ leaves, how well GDM + Q′ stand in
//! for the true game valued by the agent's Q).
//!
//! A plan helps only where the model's error *between actions* is smaller than the
//! differences between the actions' true values; [`Summary`] gives both, term by term,
//! and how often the model's choice agrees with the true game's and with Q's own.

use crate::env::{AtariEnv, Rom};
use crate::nets::{Leaf, Nets};
use crate::plan::blocks::{RewardPrediction, WorldModel};
use crate::plan::oracle::Emulator;
use crate::plan::{argmax, max, ActionClasses};
use gats_schemas::EnvOptions;
use rand::SeedableRng;
use rand_pcg::Pcg64;
use serde::Serialize;

/// One state of real play, per planned action (one per distinct effect).
#[derive(Debug, Clone, PartialEq)]
pub struct Row {
    /// Episode (0-based) and agent step in it.
    pub episode: u64,
    /// Agent step within the episode.
    pub step: u64,
    /// The env action of each planned action.
    pub actions: Vec<usize>,
    /// Q(s, a) at the root, for every env action.
    pub q: Vec<f32>,
    /// The env action Q's greedy play took from this state.
    pub taken: usize,
    /// The RP's prediction on the generated next frame.
    pub predicted: Vec<RewardPrediction>,
    /// max_a' Q(ŝ', a') on the generated next state.
    pub leaf: Vec<f32>,
    /// The true clipped reward and episode end.
    pub true_reward: Vec<f32>,
    /// The true transition ends the episode.
    pub true_terminal: Vec<bool>,
    /// max_a' Q(s', a') on the true next state (Q, whatever the model's leaves).
    pub true_leaf: Vec<f32>,
}

/// How the RP's prediction enters a plan's value.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub enum RewardReading {
    /// The expected clipped reward, the leaf discounted by γ (1 − p_terminal).
    Expected,
    /// The most likely class, the leaf cut at p_terminal > 0.5 (the authors' code).
    MostLikely,
}

impl RewardReading {
    /// The reward and the leaf's factor a prediction gives, at discount `gamma`.
    pub fn read(self, p: &RewardPrediction, gamma: f32) -> (f32, f32) {
        match self {
            RewardReading::Expected => (p.expected(), gamma * (1.0 - p.p_terminal)),
            RewardReading::MostLikely => {
                let c = argmax(&p.probs);
                let cont = if p.terminal() { 0.0 } else { gamma };
                (c as f32 - 1.0, cont)
            }
        }
    }
}

impl Row {
    /// Q(s, a) of each planned action.
    pub fn planned_q(&self) -> Vec<f32> {
        self.actions.iter().map(|&a| self.q[a]).collect()
    }

    /// The depth-1 value of each action in the model, reading its rewards as `reading`.
    pub fn model_values(&self, reading: RewardReading, gamma: f32) -> Vec<f32> {
        self.predicted
            .iter()
            .zip(&self.leaf)
            .map(|(p, &v)| {
                let (r, c) = reading.read(p, gamma);
                r + c * v
            })
            .collect()
    }

    /// The depth-1 value of each action in the true game.
    pub fn true_values(&self, gamma: f32) -> Vec<f32> {
        (0..self.actions.len())
            .map(|i| {
                let c = if self.true_terminal[i] { 0.0 } else { gamma };
                self.true_reward[i] + c * self.true_leaf[i]
            })
            .collect()
    }
}

/// Spread across actions (standard deviation over one state's actions), averaged
/// over states, and the agreement of the choices.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Summary {
    /// States checked.
    pub states: usize,
    /// The true depth-1 values' spread: the signal a plan has to resolve.
    pub true_spread: f64,
    /// Q's own spread at the root.
    pub q_spread: f64,
    /// Spread of the model's error in the reward term (expected reading).
    pub reward_error_spread: f64,
    /// Spread of the model's error in the leaf term, γ (max Q(ŝ′) − max Q(s′)).
    pub leaf_error_spread: f64,
    /// Spread of the model's error in the whole value, expected reading.
    pub value_error_spread: f64,
    /// The same with the most likely reading.
    pub value_error_spread_most_likely: f64,
    /// Share of states where the model's choice (expected reading) is the true game's.
    pub agree_model_true: f64,
    /// The same with the most likely reading.
    pub agree_model_true_most_likely: f64,
    /// Share of states where Q's greedy choice is the true game's depth-1 choice.
    pub agree_q_true: f64,
    /// Share of states where the model's choice (expected reading) is Q's greedy choice.
    pub agree_model_q: f64,
}

fn spread(v: &[f32]) -> f64 {
    let n = v.len().max(1) as f64;
    let mean = v.iter().map(|&x| x as f64).sum::<f64>() / n;
    (v.iter().map(|&x| (x as f64 - mean).powi(2)).sum::<f64>() / n).sqrt()
}

fn diff(a: &[f32], b: &[f32]) -> Vec<f32> {
    a.iter().zip(b).map(|(x, y)| x - y).collect()
}

/// Summarises `rows` at discount `gamma`.
pub fn summarise(rows: &[Row], gamma: f32) -> Summary {
    /// A row's values, each computed once.
    struct Values {
        truth: Vec<f32>,
        expected: Vec<f32>,
        likely: Vec<f32>,
        q: Vec<f32>,
    }
    let values: Vec<Values> = rows
        .iter()
        .map(|r| Values {
            truth: r.true_values(gamma),
            expected: r.model_values(RewardReading::Expected, gamma),
            likely: r.model_values(RewardReading::MostLikely, gamma),
            q: r.planned_q(),
        })
        .collect();
    let n = rows.len().max(1) as f64;
    let mean = |f: &dyn Fn(&Row, &Values) -> f64| {
        rows.iter().zip(&values).map(|(r, v)| f(r, v)).sum::<f64>() / n
    };
    let share = |f: &dyn Fn(&Values) -> bool| values.iter().filter(|v| f(v)).count() as f64 / n;
    Summary {
        states: rows.len(),
        true_spread: mean(&|_, v| spread(&v.truth)),
        q_spread: mean(&|_, v| spread(&v.q)),
        reward_error_spread: mean(&|r, _| {
            let rewards: Vec<f32> = r.predicted.iter().map(|p| p.expected()).collect();
            spread(&diff(&rewards, &r.true_reward))
        }),
        leaf_error_spread: mean(&|r, _| {
            let e: Vec<f32> = diff(&r.leaf, &r.true_leaf)
                .into_iter()
                .map(|x| x * gamma)
                .collect();
            spread(&e)
        }),
        value_error_spread: mean(&|_, v| spread(&diff(&v.expected, &v.truth))),
        value_error_spread_most_likely: mean(&|_, v| spread(&diff(&v.likely, &v.truth))),
        agree_model_true: share(&|v| argmax(&v.expected) == argmax(&v.truth)),
        agree_model_true_most_likely: share(&|v| argmax(&v.likely) == argmax(&v.truth)),
        agree_q_true: share(&|v| argmax(&v.q) == argmax(&v.truth)),
        agree_model_q: share(&|v| argmax(&v.expected) == argmax(&v.q)),
    }
}

/// Plays `episodes` real episodes (seeds `seed, seed + 1, …`) greedily on Q and, at every
/// state, expands each of the game's distinct actions once in the model (valued by
/// `leaf`) and once in the emulator (valued by Q). `on_step` is called after
/// every state (for progress).
pub fn plan_check(
    nets: &Nets,
    rom: &Rom,
    opts: EnvOptions,
    leaf: Leaf,
    episodes: u64,
    seed: u64,
    mut on_step: impl FnMut(),
) -> anyhow::Result<Vec<Row>> {
    let mut env = AtariEnv::new(rom, opts.clone())?;
    let classes = ActionClasses::by_effect(&env.action_meanings());
    let actions = classes.actions().to_vec();
    let oracle = Emulator::new(rom, opts)?.with_actions(actions.clone());
    let planned: Vec<usize> = (0..actions.len()).collect();
    let mut rng = Pcg64::seed_from_u64(seed ^ 0x0070_636b);
    let mut rows = Vec::new();
    for e in 0..episodes {
        env.reset(Some(seed + e));
        for step in 0.. {
            let obs = env.observation();
            let q_all = nets.q_values(Leaf::Q, &obs)?.remove(0);
            let root = Emulator::state_of(&mut env);
            let truth = oracle.expand(&vec![root; actions.len()], &planned, &mut rng)?;
            let next: Vec<u8> = truth
                .iter()
                .flat_map(|t| t.next.snapshot.observation())
                .collect();
            let true_leaf = nets.q_values(Leaf::Q, &next)?;
            let dreamt = nets.expand_children(std::slice::from_ref(&obs), &actions, &mut rng)?;
            let gen: Vec<u8> = dreamt.iter().flat_map(|t| t.next.iter().copied()).collect();
            let gen_leaf = nets.q_values(leaf, &gen)?;
            let taken = argmax(&q_all);
            rows.push(Row {
                episode: e,
                step,
                actions: actions.clone(),
                q: q_all,
                taken,
                predicted: dreamt.iter().map(|t| t.outcome).collect(),
                leaf: gen_leaf.iter().map(|v| max(v)).collect(),
                true_reward: truth.iter().map(|t| t.next.reward).collect(),
                true_terminal: truth.iter().map(|t| t.next.terminal).collect(),
                true_leaf: true_leaf.iter().map(|v| max(v)).collect(),
            });
            on_step();
            let s = env.step(taken as i64)?;
            if s.terminated || s.truncated {
                break;
            }
        }
    }
    Ok(rows)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The true terms are the game's: where Q's greedy action is a planned one, the true
    /// leaf of that action is Q's best value at the state play reached next (sticky
    /// actions off: the emulator restored to a state of the real env steps as it does).
    #[test]
    fn the_true_terms_are_the_states_play_reaches() {
        let rom = Rom::locate(None).expect("ROM: run scripts/setup");
        let nets = Nets::seeded_small(5);
        let opts = EnvOptions {
            repeat_action_probability: 0.0,
            max_episode_steps: Some(60),
            ..EnvOptions::default()
        };
        let rows = plan_check(&nets, &rom, opts, Leaf::Q, 1, 7, || ()).unwrap();
        assert_eq!(rows.len(), 60);
        let mut checked = 0;
        for w in rows.windows(2) {
            let Some(j) = w[0].actions.iter().position(|&a| a == w[0].taken) else {
                continue;
            };
            assert!(
                (w[0].true_leaf[j] - max(&w[1].q)).abs() < 1e-5,
                "step {}: true leaf {} against {}",
                w[0].step,
                w[0].true_leaf[j],
                max(&w[1].q)
            );
            checked += 1;
        }
        assert!(checked > 0, "Q never took a planned action");
        for r in &rows {
            assert_eq!(r.actions, vec![0, 2, 3]);
            assert!(r
                .predicted
                .iter()
                .all(|p| (p.probs.iter().sum::<f32>() - 1.0).abs() < 1e-4));
        }
    }

    fn row(predicted: Vec<RewardPrediction>, leaf: Vec<f32>, true_leaf: Vec<f32>) -> Row {
        Row {
            episode: 0,
            step: 0,
            actions: vec![0, 2, 3],
            q: vec![0.1, 0.1, 0.3, 0.2, 0.3, 0.2],
            taken: 2,
            predicted,
            leaf,
            true_reward: vec![0.0, 0.0, -1.0],
            true_terminal: vec![false; 3],
            true_leaf,
        }
    }

    #[test]
    fn readings_of_an_unsure_prediction() {
        let p = RewardPrediction {
            probs: [0.3, 0.6, 0.1],
            p_terminal: 0.2,
        };
        let (r, c) = RewardReading::Expected.read(&p, 0.9);
        assert!((r + 0.2).abs() < 1e-6 && (c - 0.72).abs() < 1e-6);
        assert_eq!(RewardReading::MostLikely.read(&p, 0.9), (0.0, 0.9));
        let end = RewardPrediction {
            probs: [0.7, 0.2, 0.1],
            p_terminal: 0.8,
        };
        assert_eq!(RewardReading::MostLikely.read(&end, 0.9), (-1.0, 0.0));
    }

    #[test]
    fn a_perfect_model_agrees_with_the_truth_and_its_errors_are_zero() {
        let sure = |r: f32| RewardPrediction::certain(r, false);
        let leaves = vec![0.5, 0.8, 0.9];
        let rows = vec![row(
            vec![sure(0.0), sure(0.0), sure(-1.0)],
            leaves.clone(),
            leaves,
        )];
        let s = summarise(&rows, 0.99);
        assert_eq!(s.states, 1);
        assert_eq!(s.value_error_spread, 0.0);
        assert_eq!(s.leaf_error_spread, 0.0);
        assert_eq!(s.agree_model_true, 1.0);
        // True values 0.495, 0.792, -0.109: action 1, which Q picks too.
        assert_eq!(s.agree_q_true, 1.0);
        assert!(s.true_spread > 0.3);
    }

    #[test]
    fn an_unsure_reward_model_misleads_the_expected_reading_not_the_likely_one() {
        // Leaves right; the RP gives action 1 a 20 % chance of −1 that the truth lacks.
        let unsure = RewardPrediction {
            probs: [0.4, 0.6, 0.0],
            p_terminal: 0.0,
        };
        let sure = |r: f32| RewardPrediction::certain(r, false);
        let leaves = vec![0.70, 0.72, 0.9];
        let rows = vec![row(
            vec![sure(0.0), unsure, sure(-1.0)],
            leaves.clone(),
            leaves,
        )];
        let s = summarise(&rows, 0.99);
        assert_eq!(s.agree_model_true, 0.0);
        assert_eq!(s.agree_model_true_most_likely, 1.0);
        assert!(s.reward_error_spread > 0.1);
        assert_eq!(s.leaf_error_spread, 0.0);
    }
}

//! The emulator as a model: a [`WorldModel`] from cloneState/restoreState. With sticky
//! actions off it is the true, deterministic game: the oracle the learned model is
//! compared against, the ground truth the planners are tested on, and a dream that is
//! exact (`gats-serve --model emulator`).

use super::blocks::{BlockResult, RewardPrediction, Transition, ValueFn, WorldModel};
use crate::env::atari::EnvSnapshot;
use crate::env::{AtariEnv, EnvError, Rom};
use gats_schemas::EnvOptions;
use rand_pcg::Pcg64;
use std::sync::Mutex;

/// A state of the oracle: the emulator snapshot and the outcome of the transition
/// that led to it.
#[derive(Clone)]
pub struct OracleState {
    /// The env at this state.
    pub snapshot: EnvSnapshot,
    /// Reward of the transition into this state.
    pub reward: f32,
    /// The transition into this state ended the episode.
    pub terminal: bool,
}

/// The real game as a planning model. One emulator, restored for every expansion
/// (≈ 3 µs per restore): calls from several threads take turns.
pub struct Emulator {
    env: Mutex<AtariEnv>,
    /// Planner action i is env action `actions[i]`.
    actions: Vec<usize>,
}

impl Emulator {
    /// An emulator with `options`, sticky actions, noop starts and episode limits forced
    /// off (the oracle is deterministic).
    pub fn new(rom: &Rom, options: EnvOptions) -> Result<Emulator, EnvError> {
        let env = AtariEnv::new(rom, Self::oracle_options(options))?;
        let actions = (0..env.num_actions()).collect();
        Ok(Emulator {
            env: Mutex::new(env),
            actions,
        })
    }

    /// `options` as the oracle runs them.
    pub fn oracle_options(options: EnvOptions) -> EnvOptions {
        EnvOptions {
            repeat_action_probability: 0.0,
            noop_max: 0,
            max_episode_steps: None,
            max_num_frames_per_episode: None,
            ..options
        }
    }

    /// Plans over a subset of the env's actions (e.g. Pong's distinct NOOP, up, down),
    /// planner action i being env action `actions[i]`.
    pub fn with_actions(mut self, actions: Vec<usize>) -> Self {
        self.actions = actions;
        self
    }

    /// The state of `env` (which must have the same frameskip, screen and stack) as an
    /// oracle state; an ended episode is a terminal (absorbing) state.
    pub fn state_of(env: &mut AtariEnv) -> OracleState {
        OracleState {
            snapshot: env.snapshot(),
            reward: 0.0,
            terminal: env.episode_ended(),
        }
    }

    /// The env underneath, for resetting and driving it to interesting states.
    pub fn env_mut(&mut self) -> &mut AtariEnv {
        self.env.get_mut().unwrap_or_else(|p| p.into_inner())
    }

    fn step(&self, env: &mut AtariEnv, s: &OracleState, a: usize) -> Result<OracleState, EnvError> {
        if s.terminal {
            // The episode is over: an absorbing state with no reward.
            return Ok(OracleState {
                reward: 0.0,
                ..s.clone()
            });
        }
        let env_action = self
            .actions
            .get(a)
            .copied()
            .ok_or(EnvError::InvalidAction {
                action: a as i64,
                n: self.actions.len(),
            })?;
        env.restore(&s.snapshot);
        let step = env.step(env_action as i64)?;
        Ok(OracleState {
            snapshot: env.snapshot(),
            reward: step.reward as f32,
            terminal: step.terminated || step.truncated,
        })
    }
}

impl WorldModel for Emulator {
    type State = OracleState;

    fn num_actions(&self) -> usize {
        self.actions.len()
    }

    fn expand(
        &self,
        states: &[OracleState],
        actions: &[usize],
        _rng: &mut Pcg64,
    ) -> BlockResult<Vec<Transition<OracleState>>> {
        let mut env = self.env.lock().unwrap_or_else(|p| p.into_inner());
        states
            .iter()
            .zip(actions)
            .map(|(s, &a)| {
                let next = self.step(&mut env, s, a)?;
                let outcome = RewardPrediction::certain(next.reward, next.terminal);
                Ok(Transition { next, outcome })
            })
            .collect()
    }
}

/// A value function of frame stacks as one of oracle states (valued on their
/// observations): the same Q at the leaves of a plan in the true game.
pub struct OnObservations<'a>(pub &'a dyn ValueFn<Vec<u8>>);

impl ValueFn<OracleState> for OnObservations<'_> {
    fn values(&self, states: &[OracleState]) -> BlockResult<Vec<Vec<f32>>> {
        let obs: Vec<Vec<u8>> = states.iter().map(|s| s.snapshot.observation()).collect();
        self.0.values(&obs)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::plan::blocks::{Planner, World};
    use crate::plan::{ConstValue, FullTree, Uct};
    use rand::SeedableRng;

    /// Reference values of each first action: its reward plus the best discounted return
    /// over all continuations of length `depth - 1`, by plain recursion on the emulator
    /// (no batching, no tree arrays).
    fn first_action_values(emu: &Emulator, s: &OracleState, depth: usize, gamma: f32) -> Vec<f32> {
        let mut rng = Pcg64::seed_from_u64(0);
        (0..emu.num_actions())
            .map(|a| {
                let n = emu
                    .expand(std::slice::from_ref(s), &[a], &mut rng)
                    .unwrap()
                    .remove(0)
                    .next;
                let rest = if n.terminal || depth == 1 {
                    0.0
                } else {
                    first_action_values(emu, &n, depth - 1, gamma)
                        .into_iter()
                        .fold(f32::NEG_INFINITY, f32::max)
                };
                n.reward + gamma * rest
            })
            .collect()
    }

    /// Plays Pong with random actions until the agent loses a point, and returns the 39
    /// states before it: among them are states where some actions lose the point within
    /// the horizon and others save it.
    fn states_before_a_lost_point(emu: &mut Emulator) -> Vec<OracleState> {
        let env = emu.env_mut();
        env.reset(Some(0));
        let mut history = vec![Emulator::state_of(env)];
        let mut x: u64 = 0x9E37_79B9_7F4A_7C15;
        for _ in 0..2000 {
            // Runs of random actions: the paddle wanders and misses the ball now and then.
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            let a = [0, 2, 3][(x >> 32) as usize % 3];
            let s = env.step(a).unwrap();
            history.push(Emulator::state_of(env));
            if s.reward < 0.0 {
                let n = history.len();
                return history[n.saturating_sub(40)..n - 1].to_vec();
            }
        }
        panic!("no point was lost in 2000 steps");
    }

    #[test]
    fn full_tree_matches_brute_force_and_avoids_the_losing_actions() {
        let rom = Rom::locate(None).expect("ROM: run scripts/setup");
        // In Pong a point is decided well before its -1 arrives, so the planner must see
        // far: decisions of 12 frames, depth 5 (one second of play), over Pong's three
        // distinct actions (NOOP, up, down): 3^5 leaves.
        let opts = EnvOptions {
            frameskip: 12,
            ..EnvOptions::default()
        };
        let pong = vec![0, 2, 3];
        let mut emu = Emulator::new(&rom, opts.clone())
            .unwrap()
            .with_actions(pong.clone());
        let (depth, gamma) = (5, 0.99);
        let mut candidates = states_before_a_lost_point(&mut emu);
        candidates.reverse(); // nearest the lost point first
        let mut decisive = 0;
        for s in candidates.iter().take(12) {
            let zero = ConstValue {
                value: 0.0,
                num_actions: 3,
            };
            let world = World {
                model: &emu,
                value: &zero,
                gamma,
            };
            let mut rng = Pcg64::seed_from_u64(1);
            let plan = FullTree { depth }.plan(s, &world, &mut rng).unwrap();
            assert_eq!(plan.stats.leaves, 243);
            assert_eq!(plan.stats.model_calls, depth);
            let truth = first_action_values(&emu, s, depth, gamma);
            for (p, t) in plan.values.iter().zip(&truth) {
                assert!(
                    (p - t).abs() < 1e-5,
                    "planned {:?} vs brute force {truth:?}",
                    plan.values
                );
            }
            let worst = truth.iter().copied().fold(f32::INFINITY, f32::min);
            let best = truth.iter().copied().fold(f32::NEG_INFINITY, f32::max);
            if worst < 0.0 && best > worst {
                // Some first action loses the point within H steps whatever follows; the
                // planner's choice must be one that does not.
                decisive += 1;
                assert_eq!(
                    truth[plan.action], best,
                    "chose action {} with values {truth:?}",
                    plan.action
                );
                if decisive == 2 {
                    break;
                }
            }
        }
        assert!(
            decisive > 0,
            "no state where an action decides the point: the test proves nothing"
        );
    }

    #[test]
    fn uct_with_a_full_budget_equals_the_full_tree() {
        let rom = Rom::locate(None).expect("ROM: run scripts/setup");
        let mut emu = Emulator::new(&rom, EnvOptions::default()).unwrap();
        let candidates = states_before_a_lost_point(&mut emu);
        let s = &candidates[candidates.len() - 4];
        let zero = ConstValue {
            value: 0.5,
            num_actions: 6,
        };
        let mut rng = Pcg64::seed_from_u64(1);
        let world = World {
            model: &emu,
            value: &zero,
            gamma: 0.9,
        };
        let tree = FullTree { depth: 2 }.plan(s, &world, &mut rng).unwrap();
        // 1 + 6 internal nodes to expand at depth 2.
        let uct = Uct {
            depth: 2,
            simulations: 50,
            exploration: 1.0,
        }
        .plan(s, &world, &mut rng)
        .unwrap();
        for (u, t) in uct.values.iter().zip(&tree.values) {
            assert!(
                (u - t).abs() < 1e-5,
                "uct {:?} vs tree {:?}",
                uct.values,
                tree.values
            );
        }
        let small = Uct {
            depth: 2,
            simulations: 3,
            exploration: 1.0,
        }
        .plan(s, &world, &mut rng)
        .unwrap();
        assert_eq!(small.stats.model_calls, 3);
        let h0 = FullTree { depth: 0 }.plan(s, &world, &mut rng).unwrap();
        assert_eq!(
            h0.values,
            vec![0.5; 6],
            "depth 0 is the value function itself (DQN)"
        );
    }
}

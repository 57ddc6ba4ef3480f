//! Serving a model of your own: implement `WorldModel` (one batched step with its
//! reward prediction) and `Simulator` (how it starts from the real game and what its
//! frames are), and `gats-serve`'s whole protocol — dream, paired, plan, vector envs,
//! both clients — works on it.
//!
//! This one extrapolates every pixel at constant velocity (next = 2·last − previous,
//! clamped): a toy, but a real baseline between copying and a learned model.
//!
//! ```text
//! cargo run --release -p gats-server --example own_model -- tcp/127.0.0.1:7448
//! # then, e.g.: gymnasium.make("gats/PairedPong-v0", endpoint="tcp/127.0.0.1:7448")
//! ```

use gats_schemas::ModelInfo;
use gats_server::env::{AtariEnv, Rom};
use gats_server::nets::{FRAMES, PIX};
use gats_server::plan::{BlockError, BlockResult, RewardPrediction, Transition, WorldModel};
use gats_server::serve::{self, Limits, Service, ZenohOptions};
use gats_server::sim::Simulator;
use rand_pcg::Pcg64;

/// Constant-velocity extrapolation of the last two frames.
struct Extrapolate {
    num_actions: usize,
}

impl WorldModel for Extrapolate {
    /// A frame stack, oldest frame first.
    type State = Vec<u8>;

    fn num_actions(&self) -> usize {
        self.num_actions
    }

    fn expand(
        &self,
        states: &[Vec<u8>],
        actions: &[usize],
        _rng: &mut Pcg64,
    ) -> BlockResult<Vec<Transition<Vec<u8>>>> {
        states
            .iter()
            .zip(actions)
            .map(|(s, &a)| {
                if s.len() != FRAMES * PIX || a >= self.num_actions {
                    return Err(BlockError::Shape("not a state of this model".into()));
                }
                let (prev, last) = (&s[(FRAMES - 2) * PIX..], &s[(FRAMES - 1) * PIX..]);
                let mut next = s[PIX..].to_vec();
                next.extend(
                    last.iter()
                        .zip(prev)
                        .map(|(&l, &p)| (2 * i16::from(l) - i16::from(p)).clamp(0, 255) as u8),
                );
                Ok(Transition {
                    next,
                    // No reward model: nothing is ever scored.
                    outcome: RewardPrediction::certain(0.0, false),
                })
            })
            .collect()
    }
}

impl Simulator for Extrapolate {
    fn describe(&self) -> ModelInfo {
        ModelInfo {
            kind: "extrapolate".into(),
            path: "examples/own_model.rs".into(),
            // No weights: the rule is the model.
            digest: "extrapolate-v1".into(),
            gats_version: env!("CARGO_PKG_VERSION").into(),
            train_steps: 0,
            model_updates: 0,
            wall_s: 0.0,
            train_depth: 0,
            ngf: 0,
            max_plan_depth: 0,
            // No nets, no arithmetic to name.
            precision: String::new(),
            // Its leaves are valued 0 (no value net).
            leaves: String::new(),
            fidelity: None,
        }
    }

    fn state_of(&self, env: &mut AtariEnv) -> Vec<u8> {
        env.observation()
    }

    fn state_from_frames(&self, frames: &[u8]) -> Result<Vec<u8>, String> {
        gats_server::sim::stack_of(frames)
    }

    fn frames(&self, state: &Vec<u8>) -> Vec<u8> {
        state.clone()
    }

    fn leaf_values(&self, states: &[Vec<u8>]) -> BlockResult<Vec<Vec<f32>>> {
        Ok(vec![vec![0.0; self.num_actions]; states.len()])
    }
}

#[tokio::main(flavor = "multi_thread")]
async fn main() -> anyhow::Result<()> {
    let endpoint = std::env::args()
        .nth(1)
        .unwrap_or_else(|| "tcp/127.0.0.1:7448".into());
    let rom = Rom::locate(None)?;
    let service = Service::new(gats_schemas::DEFAULT_NAMESPACE, rom, Limits::default())
        .with_model(Extrapolate { num_actions: 6 }, 2)?;
    let config = serve::zenoh_config(&ZenohOptions {
        config_file: None,
        listen: Some(vec![endpoint]),
        connect: vec![],
        max_message_bytes: Some(serve::zenoh::max_message_bytes(1 << 20)),
    })?;
    serve::serve(service, config, None, serve::shutdown_signal()).await
}

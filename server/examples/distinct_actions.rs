//! How often planning over one action per distinct effect (Pong: NOOP, RIGHT, LEFT)
//! chooses differently from planning over all six, on the emulator oracle (the true
//! dynamics) with the shipped Q at the leaves, over held-out states of play.
//!
//! ```text
//! cargo run --release -p gats-server --example distinct_actions -- [STATES] [DEPTH]
//! ```
//!
//! A "different choice" is one the full tree values below its own best (choosing FIRE
//! where NOOP is as good is not one). Also printed: the largest gap between an action's
//! value in the full tree and its effect's in the reduced one.

use gats_schemas::EnvOptions;
use gats_server::env::{AtariEnv, Rom};
use gats_server::nets::{Leaf, Nets};
use gats_server::plan::oracle::{Emulator, OracleState};
use gats_server::plan::{
    ActionClasses, BlockResult, FullTree, Planner, Restricted, ValueFn, World, WorldModel,
};
use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64;

/// Q of the frames of oracle states.
struct QOfFrames<'a>(&'a Nets);

impl ValueFn<OracleState> for QOfFrames<'_> {
    fn values(&self, states: &[OracleState]) -> BlockResult<Vec<Vec<f32>>> {
        let frames: Vec<u8> = states
            .iter()
            .flat_map(|s| s.snapshot.observation())
            .collect();
        Ok(self.0.q_values(Leaf::Q, &frames)?)
    }
}

fn main() -> anyhow::Result<()> {
    let mut args = std::env::args().skip(1);
    let n: usize = args.next().map_or(Ok(200), |a| a.parse())?;
    let depth: usize = args.next().map_or(Ok(2), |a| a.parse())?;
    let rom = Rom::locate(None)?;
    let model = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/pong");
    let (nets, _) = Nets::load(&model)?;
    let opts = EnvOptions {
        repeat_action_probability: 0.0,
        ..EnvOptions::default()
    };
    let emu = Emulator::new(&rom, opts.clone())?;
    let mut env = AtariEnv::new(&rom, opts)?;
    let classes = ActionClasses::by_effect(&env.action_meanings());
    let q = QOfFrames(&nets);
    let mut rng = Pcg64::seed_from_u64(31337);
    env.reset(Some(31337));
    let (mut differ, mut gap, mut sum_full, mut sum_reduced) = (0usize, 0f32, 0u128, 0u128);
    let mut decisive = 0usize;
    for i in 0..n {
        // Held-out play: runs of random actions, a state every 7 steps.
        for _ in 0..7 {
            let s = env.step(rng.gen_range(0..6))?;
            if s.terminated || s.truncated {
                env.reset(None);
            }
        }
        let root = Emulator::state_of(&mut env);
        let mut plan_rng = Pcg64::seed_from_u64(i as u64);
        let t = std::time::Instant::now();
        let world = World {
            model: &emu,
            value: &q,
            gamma: 0.99,
        };
        let full = FullTree { depth }.plan(&root, &world, &mut plan_rng)?;
        sum_full += t.elapsed().as_micros();
        let t = std::time::Instant::now();
        let restricted = Restricted {
            model: &emu,
            actions: classes.actions(),
        };
        let world = World {
            model: &restricted,
            value: &q,
            gamma: 0.99,
        };
        let reduced = classes.widen(
            FullTree { depth }
                .plan(&root, &world, &mut plan_rng)?
                .values,
        );
        sum_reduced += t.elapsed().as_micros();
        let best = full
            .values
            .iter()
            .copied()
            .fold(f32::NEG_INFINITY, f32::max);
        let worst = full.values.iter().copied().fold(f32::INFINITY, f32::min);
        decisive += usize::from(best - worst > 1e-4);
        let chosen = gats_server::plan::argmax(&reduced);
        if best - full.values[chosen] > 1e-6 {
            differ += 1;
        }
        for (a, b) in full.values.iter().zip(&reduced) {
            gap = gap.max((a - b).abs());
        }
        assert_eq!(emu.num_actions(), 6);
    }
    println!(
        "distinct actions {:?} of 6, depth {depth}, {n} held-out states",
        classes.actions()
    );
    println!("ROW states {n} decisive {decisive} (the actions' values differ)");
    println!(
        "ROW choice_worse_than_full {differ} ({:.2} %)",
        100.0 * differ as f64 / n as f64
    );
    println!("ROW max_value_gap {gap:.6}");
    println!(
        "ROW plan_ms full {:.2} distinct {:.2} ratio {:.2}",
        sum_full as f64 / n as f64 / 1e3,
        sum_reduced as f64 / n as f64 / 1e3,
        sum_full as f64 / sum_reduced.max(1) as f64
    );
    Ok(())
}

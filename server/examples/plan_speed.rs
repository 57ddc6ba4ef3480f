//! In-process plan latency over the shipped nets, side by side in one run: the full
//! tree at depth 1..=3 over all six actions or one per distinct effect, with the GDM's
//! encoder run once per parent (`Nets::expand_children`) or once per child.
//!
//! ```text
//! cargo run --release -p gats-server --example plan_speed -- [REPS]
//! ```

use gats_schemas::EnvOptions;
use gats_server::env::{AtariEnv, Rom};
use gats_server::nets::{Leaf, Nets};
use gats_server::plan::{
    ActionClasses, BlockResult, FullTree, Planner, Restricted, Transition, World, WorldModel,
};
use rand::SeedableRng;
use rand_pcg::Pcg64;
use std::time::Instant;

/// The nets without the shared encoder: every child through the whole GDM.
struct PerChild<'a>(&'a Nets);

impl WorldModel for PerChild<'_> {
    type State = Vec<u8>;

    fn num_actions(&self) -> usize {
        self.0.num_actions
    }

    fn expand(
        &self,
        states: &[Vec<u8>],
        actions: &[usize],
        rng: &mut Pcg64,
    ) -> BlockResult<Vec<Transition<Vec<u8>>>> {
        self.0.expand(states, actions, rng)
    }
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn main() -> anyhow::Result<()> {
    let reps: usize = std::env::args().nth(1).map_or(Ok(7), |a| a.parse())?;
    let rom = Rom::locate(None)?;
    let model = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/pong");
    let (nets, _) = Nets::load(&model)?;
    let mut env = AtariEnv::new(&rom, EnvOptions::default())?;
    env.reset(Some(5));
    for _ in 0..60 {
        env.step(2)?;
    }
    let root = env.observation();
    let classes = ActionClasses::by_effect(&env.action_meanings());
    let all = ActionClasses::all(6);
    let plan_once = |model: &dyn WorldModel<State = Vec<u8>>,
                     set: &ActionClasses,
                     depth: usize,
                     rng: &mut Pcg64|
     -> anyhow::Result<()> {
        let m = Restricted {
            model,
            actions: set.actions(),
        };
        let values = nets.leaves(Leaf::QPrime);
        let w = World {
            model: &m,
            value: &values,
            gamma: 0.99,
        };
        FullTree { depth }.plan(&root, &w, rng)?;
        Ok(())
    };
    println!("ROW depth actions encoder median_ms (of {reps})");
    let time = |depth: usize, set: &ActionClasses, shared: bool| -> anyhow::Result<f64> {
        let mut ms = Vec::new();
        for r in 0..reps {
            let mut rng = Pcg64::seed_from_u64(r as u64);
            let t = Instant::now();
            if shared {
                plan_once(&nets, set, depth, &mut rng)?;
            } else {
                plan_once(&PerChild(&nets), set, depth, &mut rng)?;
            }
            ms.push(t.elapsed().as_secs_f64() * 1e3);
        }
        Ok(median(ms))
    };
    for depth in 1..=3 {
        for (name, set) in [("all", &all), ("distinct", &classes)] {
            let per_child = time(depth, set, false)?;
            let shared = time(depth, set, true)?;
            println!(
                "ROW {depth} {name} per_child {per_child:.1} shared {shared:.1} ratio {:.2}",
                per_child / shared
            );
        }
    }
    Ok(())
}

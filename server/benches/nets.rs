//! Forward and train-step times of every net at the batch sizes the learning stack uses
//! (and batch 1, A = 6, A² = 36 for the planner), in candle on this machine.
//!
//! ```text
//! cargo bench -p gats-server --bench nets -- [--ngf 24] [--reps 5]
//! ```
//! Prints `ROW <name> <median_ms>` lines; `bench/nets` (issue 4) adds the PyTorch column.

mod common;
use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use common::arg;
use gats_server::learn::optim::{Optim, OptimKind};
use gats_server::nets::critic::Critic;
use gats_server::nets::gdm::{Gdm, GdmConfig};
use gats_server::nets::q::QNet;
use gats_server::nets::rp::RewardPredictor;
use gats_server::nets::{one_hot, sn::SN_SUFFIX};
use std::time::Instant;

fn median_ms(reps: usize, mut f: impl FnMut()) -> f64 {
    f(); // warm-up
    let mut t: Vec<f64> = (0..reps)
        .map(|_| {
            let s = Instant::now();
            f();
            s.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    t.sort_by(f64::total_cmp);
    t[t.len() / 2]
}

fn optim(vars: &VarMap) -> Optim {
    let data = vars.data().lock().unwrap();
    Optim::new(OptimKind::Adam, 1e-4, &data, |k| k.ends_with(SN_SUFFIX)).unwrap()
}

fn main() {
    let ngf = arg("--ngf", 24);
    let reps = arg("--reps", 5);
    let dev = Device::Cpu;
    let a = 6;
    let x = |b: usize, c: usize| Tensor::rand(-1f32, 1.0, (b, c, 84, 84), &dev).unwrap();
    println!(
        "# candle CPU, {} threads, ngf {ngf}, median of {reps}",
        rayon_threads()
    );

    let qv = VarMap::new();
    let q = QNet::new(4, a, VarBuilder::from_varmap(&qv, DType::F32, &dev)).unwrap();
    for b in [1, 6, 36] {
        let inp = x(b, 4);
        println!(
            "ROW dqn_fwd_b{b} {:.2}",
            median_ms(reps, || drop(q.forward(&inp).unwrap()))
        );
    }
    let mut o = optim(&qv);
    let inp = x(32, 4);
    println!(
        "ROW dqn_train_b32 {:.2}",
        median_ms(reps, || o
            .backward_step(&q.forward(&inp).unwrap().sqr().unwrap().mean_all().unwrap())
            .unwrap())
    );

    let gv = VarMap::new();
    let g = Gdm::new(
        GdmConfig {
            ngf,
            frames: 4,
            num_actions: a,
            residual: false,
        },
        VarBuilder::from_varmap(&gv, DType::F32, &dev),
    )
    .unwrap();
    for b in [1, 6, 36] {
        let (f, z, act) = (x(b, 4), x(b, 1), one_hot(&vec![1; b], a, &dev).unwrap());
        println!(
            "ROW unet_fwd_b{b} {:.2}",
            median_ms(reps, || drop(g.forward(&f, &act, &z).unwrap()))
        );
    }
    let mut o = optim(&gv);
    for b in [16, 32] {
        let (f, z, act) = (x(b, 4), x(b, 1), one_hot(&vec![1; b], a, &dev).unwrap());
        println!(
            "ROW unet_train_b{b} {:.2}",
            median_ms(reps, || o
                .backward_step(
                    &g.forward(&f, &act, &z)
                        .unwrap()
                        .abs()
                        .unwrap()
                        .mean_all()
                        .unwrap()
                )
                .unwrap())
        );
    }

    let cv = VarMap::new();
    let c = Critic::new(ngf, 4, a, VarBuilder::from_varmap(&cv, DType::F32, &dev)).unwrap();
    let mut o = optim(&cv);
    let (f, n, act) = (x(16, 4), x(16, 1), one_hot(&[2; 16], a, &dev).unwrap());
    println!(
        "ROW critic_train_b16 {:.2}",
        median_ms(reps, || o
            .backward_step(&c.forward_t(&f, &n, &act, true).unwrap().mean_all().unwrap())
            .unwrap())
    );

    let rv = VarMap::new();
    let rp = RewardPredictor::new(4, a, VarBuilder::from_varmap(&rv, DType::F32, &dev)).unwrap();
    let mut o = optim(&rv);
    let (f, n, act) = (x(32, 4), x(32, 1), one_hot(&[0; 32], a, &dev).unwrap());
    println!(
        "ROW rp_train_b32 {:.2}",
        median_ms(reps, || {
            let (r, d) = rp.forward(&f, &n, &act).unwrap();
            o.backward_step(
                &(r.sqr().unwrap().mean_all().unwrap() + d.sqr().unwrap().mean_all().unwrap())
                    .unwrap(),
            )
            .unwrap()
        })
    );
}

fn rayon_threads() -> usize {
    std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(1)
}

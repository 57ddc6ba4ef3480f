//! Forward and train-step times of every net at the batch sizes the learning stack uses
//! (and batch 1, A = 6, A² = 36 for the planner), in candle on this machine.
//!
//! ```text
//! cargo bench -p gats-server --bench nets -- [--widths 24,64] [--reps 5] [--only unet]
//! ```
//! Prints `SAMPLE <row> <ms>` per timed repetition and `ROW <row> <median_ms>` per row.
//! `GATS_KERNELS=candle` times candle's stock conv ops instead of gats-kernels.
//! `bench/nets` runs this beside the PyTorch reference (`bench/nets_torch.py`),
//! interleaved, and prints the ratios.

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

// As in gats-train and gats-serve: the allocator is part of what is measured.
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

fn optim(vars: &VarMap) -> Optim {
    let data = vars.data().lock().unwrap();
    Optim::new(OptimKind::Adam, 1e-4, &data, |k| k.ends_with(SN_SUFFIX)).unwrap()
}

type Job = Box<dyn FnMut()>;

fn main() {
    gats_server::keep_freed_memory();
    let widths: String = arg("--widths", "24,64".to_string());
    let widths: Vec<usize> = widths.split(',').filter_map(|w| w.parse().ok()).collect();
    let reps = arg("--reps", 5usize);
    let only: String = arg("--only", String::new());
    let dev = Device::Cpu;
    let a = 6;
    let x = |b: usize, c: usize| Tensor::rand(-1f32, 1.0, (b, c, 84, 84), &dev).unwrap();
    let kernels = if gats_kernels::enabled() {
        "gats-kernels"
    } else {
        "stock candle"
    };
    println!(
        "# candle CPU ({kernels} convs), {} threads, widths {widths:?}, median of {reps}",
        rayon::current_num_threads()
    );

    let mut rows: Vec<(String, Job)> = Vec::new();
    let qv = VarMap::new();
    let q = QNet::new(4, a, VarBuilder::from_varmap(&qv, DType::F32, &dev)).unwrap();
    for b in [1, 36] {
        let (q, inp) = (q.clone(), x(b, 4));
        rows.push((
            format!("dqn_fwd_b{b}"),
            Box::new(move || drop(q.forward(&inp).unwrap())),
        ));
    }
    let mut o = optim(&qv);
    let inp = x(32, 4);
    rows.push((
        "dqn_train_b32".into(),
        Box::new(move || {
            let loss = q.forward(&inp).unwrap().sqr().unwrap().mean_all().unwrap();
            o.backward_step(&loss).unwrap()
        }),
    ));

    for &ngf in &widths {
        let gv = VarMap::new();
        let cfg = GdmConfig {
            ngf,
            frames: 4,
            num_actions: a,
            residual: false,
            delta_scale: 2.0,
            noise_std: 0.1,
            delta_shrink: 0.0,
        };
        let g = Gdm::new(cfg, VarBuilder::from_varmap(&gv, DType::F32, &dev)).unwrap();
        for b in [1, 6, 36] {
            let (f, z, act) = (x(b, 4), x(b, 1), one_hot(&vec![1; b], a, &dev).unwrap());
            let g = g.clone();
            rows.push((
                format!("unet_fwd_b{b}_w{ngf}"),
                Box::new(move || drop(g.forward(&f, &act, &z).unwrap())),
            ));
        }
        for b in [16, 32] {
            let (f, z, act) = (x(b, 4), x(b, 1), one_hot(&vec![1; b], a, &dev).unwrap());
            let (g, mut o) = (g.clone(), optim(&gv));
            rows.push((
                format!("unet_train_b{b}_w{ngf}"),
                Box::new(move || {
                    let y = g.forward(&f, &act, &z).unwrap();
                    o.backward_step(&y.abs().unwrap().mean_all().unwrap())
                        .unwrap()
                }),
            ));
        }
        let cv = VarMap::new();
        let c = Critic::new(ngf, 4, a, VarBuilder::from_varmap(&cv, DType::F32, &dev)).unwrap();
        let mut o = optim(&cv);
        let (f, n, act) = (x(16, 4), x(16, 1), one_hot(&[2; 16], a, &dev).unwrap());
        rows.push((
            format!("critic_train_b16_w{ngf}"),
            Box::new(move || {
                let y = c.forward_t(&f, &n, &act, true).unwrap();
                o.backward_step(&y.mean_all().unwrap()).unwrap()
            }),
        ));
    }

    let rv = VarMap::new();
    let rp = RewardPredictor::new(4, a, VarBuilder::from_varmap(&rv, DType::F32, &dev)).unwrap();
    let mut o = optim(&rv);
    let (f, n, act) = (x(32, 4), x(32, 1), one_hot(&[0; 32], a, &dev).unwrap());
    rows.push((
        "rp_train_b32".into(),
        Box::new(move || {
            let (r, d) = rp.forward(&f, &n, &act).unwrap();
            let loss = (r.sqr().unwrap().mean_all().unwrap()
                + d.sqr().unwrap().mean_all().unwrap())
            .unwrap();
            o.backward_step(&loss).unwrap()
        }),
    ));

    for (name, mut job) in rows {
        if !name.contains(&only) {
            continue;
        }
        // Warm-up: at least 3 calls and 0.2 s, as in bench/nets_torch.py, so that neither
        // side times waking its thread pool or first-touching its buffers.
        let start = Instant::now();
        let mut calls = 0;
        while calls < 3 || start.elapsed().as_secs_f64() < 0.2 {
            job();
            calls += 1;
        }
        let mut t: Vec<f64> = (0..reps.max(1))
            .map(|_| {
                let s = Instant::now();
                job();
                let ms = s.elapsed().as_secs_f64() * 1e3;
                println!("SAMPLE {name} {ms:.3}");
                ms
            })
            .collect();
        t.sort_by(f64::total_cmp);
        println!("ROW {name} {:.2}", t[t.len() / 2]);
    }
}

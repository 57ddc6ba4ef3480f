//! How fast the WGAN critic learns to tell a crisp ball from a smudge: the shipped
//! critic (spectral norm on every layer) beside a twin of the same layers without it, on
//! made-up frames: four frames of a 2×2 ball moving right, the real next frame with the
//! ball two pixels on, the fake one with a 3×3 smudge of 45 % intensity where the two
//! meet (what a GDM that hedges draws). Prints the Wasserstein estimate D(real) −
//! D(fake) every 30 Adam steps, and the share of the batch whose real frame scores above
//! its fake one (scale-free: the plain critic's scores grow without bound).
//!
//! `cargo run --release -p gats-server --example critic_probe -- [--steps 300] [--lr 1e-4]`

use candle_core::{DType, Device, Result, Tensor};
use candle_nn::{Conv2dConfig, Module, VarBuilder, VarMap};
use gats_server::learn::optim::{Optim, OptimKind};
use gats_server::nets::critic::Critic;
use gats_server::nets::sn::SN_SUFFIX;
use gats_server::nets::{one_hot, seeded_init};
use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64;

const SIDE: usize = 84;
const NDF: usize = 24;
const ACTIONS: usize = 6;

/// The WGAN critic beside a twin without spectral norm, on a crisp ball against a smudge.
#[derive(clap::Parser)]
struct Args {
    /// Adam steps of each critic.
    #[arg(long, default_value_t = 300)]
    steps: usize,
    /// Adam's learning rate for both.
    #[arg(long, default_value_t = 1e-4)]
    lr: f64,
}

/// The critic's layers (`nets::critic`) without spectral norm.
struct Plain {
    convs: Vec<candle_nn::Conv2d>,
    fc: candle_nn::Linear,
    out: candle_nn::Linear,
}

impl Plain {
    fn new(vb: VarBuilder) -> Result<Plain> {
        let mut convs = Vec::new();
        let mut inp = 5;
        for (i, (m, padding)) in [(1, 1), (2, 0), (4, 1), (8, 1)].into_iter().enumerate() {
            let cfg = Conv2dConfig {
                stride: 2,
                padding,
                ..Default::default()
            };
            convs.push(candle_nn::conv2d(
                inp,
                NDF * m,
                4,
                cfg,
                vb.pp(format!("c{i}")),
            )?);
            inp = NDF * m;
        }
        Ok(Plain {
            convs,
            fc: candle_nn::linear(inp * 25 + ACTIONS, 256, vb.pp("fc"))?,
            out: candle_nn::linear(256, 1, vb.pp("out"))?,
        })
    }

    fn forward(&self, frames: &Tensor, next: &Tensor, onehot: &Tensor) -> Result<Tensor> {
        let mut x = Tensor::cat(&[frames, next], 1)?;
        for c in &self.convs {
            x = candle_nn::ops::leaky_relu(&c.forward(&x)?, 0.2)?;
        }
        let x = Tensor::cat(&[&x.flatten_from(1)?, onehot], 1)?;
        let x = candle_nn::ops::leaky_relu(&self.fc.forward(&x)?, 0.2)?;
        self.out.forward(&x)?.squeeze(1)
    }
}

/// A batch: (four frames, real next, fake next), in [-1, 1].
fn batch(rng: &mut Pcg64, b: usize, dev: &Device) -> Result<[Tensor; 3]> {
    let level = |v: f32| v / 127.5 - 1.0;
    let (bg, ball) = (level(87.0), level(236.0));
    let smudge = bg + (ball - bg) * 0.45;
    let plane = SIDE * SIDE;
    let (mut f, mut real, mut fake) = (
        vec![bg; b * 4 * plane],
        vec![bg; b * plane],
        vec![bg; b * plane],
    );
    for i in 0..b {
        let (y, x) = (rng.gen_range(20..60usize), rng.gen_range(20..60usize));
        for (dy, dx) in [(0, 0), (0, 1), (1, 0), (1, 1)] {
            for k in 0..4 {
                f[(i * 4 + k) * plane + (y + dy) * SIDE + x + 2 * k + dx] = ball;
            }
            real[i * plane + (y + dy) * SIDE + x + 8 + dx] = ball;
        }
        for dy in 0..3 {
            for dx in 0..3 {
                fake[i * plane + (y + dy) * SIDE + x + 7 + dx] = smudge;
            }
        }
    }
    Ok([
        Tensor::from_vec(f, (b, 4, SIDE, SIDE), dev)?,
        Tensor::from_vec(real, (b, 1, SIDE, SIDE), dev)?,
        Tensor::from_vec(fake, (b, 1, SIDE, SIDE), dev)?,
    ])
}

fn main() -> Result<()> {
    let Args { steps, lr } = clap::Parser::parse();
    let b = 16;
    let dev = Device::Cpu;
    let (sn_vars, plain_vars) = (VarMap::new(), VarMap::new());
    let sn = Critic::new(
        NDF,
        4,
        ACTIONS,
        VarBuilder::from_varmap(&sn_vars, DType::F32, &dev),
    )?;
    let plain = Plain::new(VarBuilder::from_varmap(&plain_vars, DType::F32, &dev))?;
    let optimiser = |vars: &VarMap| -> Result<Optim> {
        seeded_init(vars, &mut Pcg64::seed_from_u64(1))?;
        let all = vars.data().lock().expect("not poisoned").clone();
        let skip = |k: &str| k.ends_with(SN_SUFFIX);
        Ok(Optim::new(OptimKind::Adam, lr, &all, skip)?.with_eps(1e-8))
    };
    let (mut sn_opt, mut plain_opt) = (optimiser(&sn_vars)?, optimiser(&plain_vars)?);
    let act = one_hot(&vec![0; b], ACTIONS, &dev)?;
    let mut rng = Pcg64::seed_from_u64(2);
    println!("# critic probe: Adam at {lr}, batch {b}; W = D(real) − D(fake)");
    println!("step,w_spectral_norm,w_plain,ranked_spectral_norm,ranked_plain");
    // Share of the batch whose real frame scores above its fake one.
    let ranked = |real: &Tensor, fake: &Tensor| -> Result<f32> {
        let (r, f) = (real.to_vec1::<f32>()?, fake.to_vec1::<f32>()?);
        Ok(r.iter().zip(&f).filter(|(a, b)| a > b).count() as f32 / r.len() as f32)
    };
    for step in 0..=steps {
        let [f, real, fake] = batch(&mut rng, b, &dev)?;
        let (sn_real, sn_fake) = (
            sn.forward_t(&f, &real, &act, true)?,
            sn.forward_t(&f, &fake, &act, true)?,
        );
        let (plain_real, plain_fake) = (
            plain.forward(&f, &real, &act)?,
            plain.forward(&f, &fake, &act)?,
        );
        let w_sn = (sn_real.mean_all()? - sn_fake.mean_all()?)?;
        let w_plain = (plain_real.mean_all()? - plain_fake.mean_all()?)?;
        if step % 30 == 0 {
            println!(
                "{step},{:.5},{:.5},{:.2},{:.2}",
                w_sn.to_scalar::<f32>()?,
                w_plain.to_scalar::<f32>()?,
                ranked(&sn_real, &sn_fake)?,
                ranked(&plain_real, &plain_fake)?
            );
        }
        sn_opt.backward_step(&w_sn.neg()?)?;
        plain_opt.backward_step(&w_plain.neg()?)?;
    }
    Ok(())
}

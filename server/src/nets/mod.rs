//! The paper's networks in candle, each file one module: its struct, `new(vb)`, `forward`.
//!
//! - [`q::QNet`]: Nature-DQN torso (Q and Q′).
//! - [`gdm::Gdm`]: pix2pix-style U-Net generator of the next frame.
//! - [`critic::Critic`]: WGAN critic with spectral normalisation.
//! - [`rp::RewardPredictor`]: reward class {-1, 0, +1} and termination.
//! - [`latent`]: the GDM's serve latent (whether a hidden ball comes back next frame).
//! - [`prune`]: a trained GDM cut to a narrower width, to fine-tune into a faster one.
//!
//! - [`bundle::Nets`]: the nets a served model holds (Q, Q′, GDM, RP), their loading,
//!   and the nets as the planner's blocks.
//!
//! Frames enter the nets as f32: Q and RP take `x / 255`, the GDM and the critic
//! `x / 127.5 - 1` (the range of the generator's tanh).

pub mod bundle;
pub mod critic;
pub mod gdm;
pub mod latent;
pub mod prune;
pub mod q;
pub mod rp;
pub mod sn;

use candle_core::{DType, Device, Result, Tensor};
use candle_nn::VarMap;
use rand::Rng;

pub use bundle::{Leaf, NetConfig, NetVars, Nets, ServedConfig, ServedMeta};

/// The arithmetic of the nets' matrix products when they only infer (`--precision` of
/// `gats-serve` and of `gats-train eval`, `play`, `plan-check`); training is always f32.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum)]
pub enum Precision {
    /// f32 throughout.
    #[default]
    F32,
    /// Operands rounded to bf16, products accumulated in f32, on the CPU's AMX tiles
    /// (Intel Sapphire Rapids and later; `gats_kernels::amx`).
    Bf16,
    /// bf16 where the CPU has AMX tiles, else int8 where it has AVX-512 VNNI, else f32.
    Auto,
    /// Operands quantised to int8 (weights per output channel, activations per output
    /// position), products summed in i32, on AVX-512 VNNI (Intel Cascade Lake and later,
    /// AMD Zen 4 and later; `gats_kernels::vnni`). Its fidelity on the shipped model:
    /// `server/README.md` "Reduced precision".
    Int8,
}

impl Precision {
    /// Sets it for every net of the process; bf16 without AMX is an error.
    pub fn apply(self) -> anyhow::Result<()> {
        let p = match self {
            Precision::F32 => gats_kernels::Precision::F32,
            Precision::Bf16 => gats_kernels::Precision::Bf16,
            Precision::Auto if gats_kernels::amx::available() => gats_kernels::Precision::Bf16,
            Precision::Auto if gats_kernels::vnni::available() => gats_kernels::Precision::Int8,
            Precision::Auto => gats_kernels::Precision::F32,
            Precision::Int8 => gats_kernels::Precision::Int8,
        };
        anyhow::ensure!(
            gats_kernels::set_precision(p),
            "{}",
            if p == gats_kernels::Precision::Int8 {
                "--precision int8 needs AVX-512 VNNI (Intel Cascade Lake or later, AMD Zen 4 \
                 or later), which this CPU does not offer"
            } else {
                "--precision bf16 needs AMX-BF16 tiles (Intel Sapphire Rapids or later, Linux), \
                 which this CPU or OS does not offer"
            }
        );
        Ok(())
    }

    /// The precision in effect in this process (never `Auto`).
    pub fn current() -> Precision {
        match gats_kernels::precision() {
            gats_kernels::Precision::F32 => Precision::F32,
            gats_kernels::Precision::Bf16 => Precision::Bf16,
            gats_kernels::Precision::Int8 => Precision::Int8,
        }
    }

    /// `"f32"`, `"bf16"` or `"auto"`, as `--precision` spells it.
    pub fn name(self) -> &'static str {
        match self {
            Precision::F32 => "f32",
            Precision::Bf16 => "bf16",
            Precision::Auto => "auto",
            Precision::Int8 => "int8",
        }
    }
}

/// Frames per state, fixed by the nets' shapes.
pub const FRAMES: usize = 4;
/// Frame side.
pub const SIDE: usize = 84;
/// Pixels of one frame.
pub const PIX: usize = SIDE * SIDE;

/// Frames `(B, C, H, W)` of u8 as f32 in [0, 1].
pub fn unit_frames(bytes: &[u8], b: usize, c: usize, side: usize, dev: &Device) -> Result<Tensor> {
    Tensor::from_slice(bytes, (b, c, side, side), dev)?.to_dtype(DType::F32)? / 255.0
}

/// Frames `(B, C, H, W)` of u8 as f32 in [-1, 1].
pub fn signed_frames(
    bytes: &[u8],
    b: usize,
    c: usize,
    side: usize,
    dev: &Device,
) -> Result<Tensor> {
    (Tensor::from_slice(bytes, (b, c, side, side), dev)?.to_dtype(DType::F32)? / 127.5)? - 1.0
}

/// Generator output in [-1, 1] back to u8 frames, rounded.
pub fn to_u8_frames(x: &Tensor) -> Result<Vec<u8>> {
    let x = ((x.clamp(-1.0, 1.0)? + 1.0)? * 127.5)?.round()?;
    x.flatten_all()?.to_dtype(DType::U8)?.to_vec1::<u8>()
}

/// One-hot rows `(B, A)`; an action outside `0..num_actions` is an error.
pub fn one_hot(actions: &[usize], num_actions: usize, dev: &Device) -> Result<Tensor> {
    let mut v = vec![0f32; actions.len() * num_actions];
    for (i, &a) in actions.iter().enumerate() {
        if a >= num_actions {
            return Err(candle_core::Error::Msg(format!(
                "action {a} is outside the nets' {num_actions} actions"
            )));
        }
        v[i * num_actions + a] = 1.0;
    }
    Tensor::from_vec(v, (actions.len(), num_actions), dev)
}

/// One-hot actions tiled over an `h×w` plane: `(B, A, h, w)`.
pub fn tiled_actions(onehot: &Tensor, h: usize, w: usize) -> Result<Tensor> {
    let (b, a) = onehot.dims2()?;
    onehot
        .reshape((b, a, 1, 1))?
        .broadcast_as((b, a, h, w))?
        .contiguous()
}

/// The GDM's noise planes for `b` frames of `side²`, drawn from the caller's RNG, so
/// that generation is reproducible from a seed: Box–Muller in f32 keeping both draws of
/// each pair, one `u64` per pair (a served 32-env dream step draws 226k of them). The
/// words are drawn first, then turned into pairs by [`normal_pairs`] in straight-line
/// f32 arithmetic that the compiler vectorises (libm's `ln` and `sin_cos` made it 5 % of a
/// 32-env step).
pub fn draw_noise<R: Rng>(rng: &mut R, b: usize, side: usize) -> Vec<f32> {
    let n = b * side * side;
    let words: Vec<u64> = (0..n.div_ceil(2)).map(|_| rng.next_u64()).collect();
    let mut out = vec![0.0f32; 2 * words.len()];
    normal_pairs(&words, &mut out);
    out.truncate(n);
    out
}

/// Two independent N(0, 1) draws per word of `bits` into `out` (`2 · bits.len()`: the
/// first draws of the pairs, then the second ones): two 24-bit uniforms from the word's
/// 48 high bits, the first in (0, 1] (so the tails end at 5.8σ), `r = √(−2 ln u₁)` at
/// the angle `2π(u₂ − ½)`. Where the CPU has AVX2 and FMA (checked at run time) the same
/// loop runs compiled for them.
fn normal_pairs(bits: &[u64], out: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
        // SAFETY: the CPU has the features the function is compiled for.
        unsafe { normal_pairs_avx2(bits, out) };
        return;
    }
    normal_pairs_any(bits, out);
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn normal_pairs_avx2(bits: &[u64], out: &mut [f32]) {
    normal_pairs_any(bits, out);
}

#[inline(always)]
fn normal_pairs_any(bits: &[u64], out: &mut [f32]) {
    const UNIT: f32 = 1.0 / (1u32 << 24) as f32;
    let (xs, ys) = out.split_at_mut(bits.len());
    for ((&w, x), y) in bits.iter().zip(xs).zip(ys) {
        // Both below 2²⁴: exact as i32 and as f32.
        let u1 = (((w >> 40) as i32) as f32 + 1.0) * UNIT;
        let u2 = (((w >> 16) & 0xff_ffff) as i32) as f32 * UNIT;
        let r = (-2.0 * ln_unit(u1)).sqrt();
        let (s, c) = sin_cos_turn(u2 - 0.5);
        *x = r * c;
        *y = r * s;
    }
}

/// `ln x` for `x` in (0, 1] to within 1.1e-7 of ln's value, relative to `max(1, |ln x|)`
/// (the test's measure): `x = m · 2^e`
/// with `m` in [√½, √2), `ln m = 2 atanh t`, `t = (m − 1)/(m + 1)`, |t| ≤ 0.172, to t⁹.
#[inline(always)]
fn ln_unit(x: f32) -> f32 {
    let bits = x.to_bits();
    // Exponent and mantissa, the mantissa moved into [√½, √2).
    let (mut e, mut m) = (
        ((bits >> 23) & 0xff) as i32 - 127,
        f32::from_bits((bits & 0x007f_ffff) | 0x3f80_0000),
    );
    let high = m > std::f32::consts::SQRT_2;
    m = if high { m * 0.5 } else { m };
    e += i32::from(high);
    let t = (m - 1.0) / (m + 1.0);
    let t2 = t * t;
    let series = 1.0 + t2 * (1.0 / 3.0 + t2 * (1.0 / 5.0 + t2 * (1.0 / 7.0 + t2 * (1.0 / 9.0))));
    e as f32 * std::f32::consts::LN_2 + 2.0 * t * series
}

/// `(sin 2πx, cos 2πx)` for `x` in [−½, ½) to within 1e-7: the angle less its nearest
/// quarter turn (|y| ≤ π/4), Taylor polynomials to y⁹ and y⁸, then the quarter's rotation.
/// No libm call, so that [`normal_pairs`]'s loop vectorises.
#[inline(always)]
fn sin_cos_turn(x: f32) -> (f32, f32) {
    // The nearest quarter turn q in −2..=2, kept a float (a saturating float-to-int cast
    // is a branch per lane).
    let q = (x * 4.0 + 0.5).floor();
    let y = (x - q * 0.25) * std::f32::consts::TAU;
    let y2 = y * y;
    // Coefficients as constants: a division by a literal is a division at run time.
    const S: [f32; 4] = [-1.0 / 6.0, 1.0 / 120.0, -1.0 / 5040.0, 1.0 / 362_880.0];
    const C: [f32; 4] = [-0.5, 1.0 / 24.0, -1.0 / 720.0, 1.0 / 40_320.0];
    let s = y * (1.0 + y2 * (S[0] + y2 * (S[1] + y2 * (S[2] + y2 * S[3]))));
    let c = 1.0 + y2 * (C[0] + y2 * (C[1] + y2 * (C[2] + y2 * C[3])));
    // Turned by q quarters: (s, c), (c, −s), (−s, −c), (−c, s) for q mod 4 = 0, 1, 2, 3
    // (q = −1 is 3, q = −2 is 2), as selects rather than branches.
    let (a, b) = if q.abs() == 1.0 { (c, s) } else { (s, c) };
    let sa = if q <= -1.0 || q >= 2.0 { -1.0 } else { 1.0 };
    let sb = if q >= 1.0 || q <= -2.0 { -1.0 } else { 1.0 };
    (a * sa, b * sb)
}

/// Two independent N(0, 1) draws from two uniforms (Box–Muller).
fn normal_pair<R: Rng>(rng: &mut R) -> (f32, f32) {
    let u1: f64 = rng.gen::<f64>().max(1e-12);
    let u2: f64 = rng.gen();
    let r = (-2.0 * u1.ln()).sqrt();
    let (s, c) = (2.0 * std::f64::consts::PI * u2).sin_cos();
    ((r * c) as f32, (r * s) as f32)
}

/// [`draw_noise`] as a tensor `(B, 1, side, side)`.
pub fn noise<R: Rng>(rng: &mut R, b: usize, side: usize, dev: &Device) -> Result<Tensor> {
    Tensor::from_vec(draw_noise(rng, b, side), (b, 1, side, side), dev)
}

/// Re-initialises every variable of `vars` from a seeded RNG (candle's CPU RNG cannot be
/// seeded): weights of rank ≥ 2 He-normal over their fan-in, rank-1 `weight`s (norm
/// scales) 1, `sn_u` vectors unit Gaussian, everything else (biases) 0. Variables are
/// visited in name order, so the result depends on the seed alone.
pub fn seeded_init<R: Rng>(vars: &VarMap, rng: &mut R) -> Result<()> {
    let data = vars
        .data()
        .lock()
        .map_err(|_| candle_core::Error::Msg("var map poisoned".into()))?;
    let mut names: Vec<&String> = data.keys().collect();
    names.sort();
    for name in names {
        let var = &data[name];
        let dims = var.dims().to_vec();
        let n: usize = dims.iter().product();
        let values: Vec<f32> = if name.ends_with("sn_u") {
            (0..n).map(|_| standard_normal(rng)).collect()
        } else if dims.len() >= 2 {
            let fan_in: usize = dims[1..].iter().product();
            let std = (2.0 / fan_in as f32).sqrt();
            (0..n).map(|_| standard_normal(rng) * std).collect()
        } else if name.ends_with("weight") {
            vec![1.0; n]
        } else {
            vec![0.0; n]
        };
        var.set(&Tensor::from_vec(values, dims, var.device())?)?;
    }
    Ok(())
}

/// One draw of N(0, 1) (Box–Muller, the pair's second draw dropped), so that the nets
/// need no extra crate; what seeded initialisation draws.
pub fn standard_normal<R: Rng>(rng: &mut R) -> f32 {
    normal_pair(rng).0
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The noise's `ln` and `sin`/`cos` against f64's over every input the sampler draws.
    #[test]
    fn the_noise_polynomials_match_libm() {
        let (mut ln_err, mut trig_err) = (0f64, 0f64);
        for i in 1..=(1u32 << 24) {
            let x = i as f32 / (1u32 << 24) as f32;
            // Relative to |ln x| where that is above 1: f32's own rounding near 2⁻²⁴
            // (ln x ≈ −16.6) is 1e-6 absolute.
            let want = (x as f64).ln();
            ln_err = ln_err.max((ln_unit(x) as f64 - want).abs() / want.abs().max(1.0));
            // The angles the sampler draws: u₂ − ½ for u₂ = 0, 2⁻²⁴, …, 1 − 2⁻²⁴.
            let t = (i - 1) as f32 / (1u32 << 24) as f32 - 0.5;
            let (s, c) = sin_cos_turn(t);
            let a = std::f64::consts::TAU * t as f64;
            trig_err = trig_err.max((s as f64 - a.sin()).abs().max((c as f64 - a.cos()).abs()));
        }
        eprintln!("ln off by at most {ln_err:.1e}, sin/cos by {trig_err:.1e}");
        assert!(ln_err < 3e-7, "ln off by {ln_err}");
        assert!(trig_err < 3e-7, "sin/cos off by {trig_err}");
    }

    #[test]
    fn noise_planes_are_standard_normal_and_independent() {
        use rand::SeedableRng;
        use rand_pcg::Pcg64;
        // 2 · 84² + 1 draws: an odd count ends halfway through a pair.
        let v = draw_noise(&mut Pcg64::seed_from_u64(11), 2, 84);
        let v = [v, draw_noise(&mut Pcg64::seed_from_u64(12), 1, 1)].concat();
        assert_eq!(v.len(), 2 * 84 * 84 + 1);
        let n = v.len() as f64;
        let mean = v.iter().map(|&x| x as f64).sum::<f64>() / n;
        let var = v.iter().map(|&x| (x as f64 - mean).powi(2)).sum::<f64>() / n;
        // Standard errors: 1/√n ≈ 0.008 for the mean, √(2/n) ≈ 0.012 for the variance.
        assert!(
            mean.abs() < 0.04 && (var - 1.0).abs() < 0.06,
            "{mean} {var}"
        );
        let share = |f: fn(f32) -> bool| v.iter().filter(|&&x| f(x)).count() as f64 / n;
        assert!((share(|x| x.abs() < 1.0) - 0.6827).abs() < 0.02);
        assert!((share(|x| x.abs() > 2.0) - 0.0455).abs() < 0.01);
        // The two draws of a pair (neighbours) are uncorrelated, as are the pairs.
        let corr = |lag: usize| {
            let m = v.len() - lag;
            (0..m).map(|i| (v[i] * v[i + lag]) as f64).sum::<f64>() / m as f64
        };
        assert!(
            corr(1).abs() < 0.04 && corr(2).abs() < 0.04,
            "{} {}",
            corr(1),
            corr(2)
        );
    }

    #[test]
    fn one_hot_refuses_an_action_outside_the_space() {
        let dev = Device::Cpu;
        let t = one_hot(&[0, 5], 6, &dev).unwrap();
        assert_eq!(
            t.to_vec2::<f32>().unwrap()[1],
            vec![0.0, 0.0, 0.0, 0.0, 0.0, 1.0]
        );
        // It used to clamp 6 to 5: a silently wrong action.
        let e = one_hot(&[6], 6, &dev).unwrap_err().to_string();
        assert!(e.contains("action 6"), "{e}");
    }
}

#[cfg(test)]
pub(crate) mod testing {
    use super::gdm::GdmConfig;
    use candle_core::{Result, Tensor, Var};

    /// The sizes of the tests' residual GDMs (Pong's 4 frames and 6 actions, the shipped
    /// model's range and noise, no shrink) at width `ngf`.
    pub fn residual_gdm_config(ngf: usize) -> GdmConfig {
        GdmConfig {
            ngf,
            frames: 4,
            num_actions: 6,
            residual: true,
            delta_scale: 2.0,
            delta_shrink: 0.0,
            noise_std: 0.1,
        }
    }

    /// The gradient of `loss` reaches every variable, with a finite, non-zero norm.
    pub fn assert_grads_reach(loss: &Tensor, vars: &[Var]) -> Result<()> {
        let grads = loss.backward()?;
        for v in vars {
            let g = grads
                .get(v)
                .unwrap_or_else(|| panic!("no gradient for a var of shape {:?}", v.dims()));
            let norm = g.sqr()?.sum_all()?.to_scalar::<f32>()?;
            assert!(
                norm.is_finite() && norm > 0.0,
                "gradient norm {norm} for a var of shape {:?}",
                v.dims()
            );
        }
        Ok(())
    }
}

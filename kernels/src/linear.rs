//! `y = x · Wᵀ + b` as one custom op, forward and backward.
//!
//! candle's CPU matmul hands `x · Wᵀ` (W stored `out × in`, as candle-nn keeps it) to
//! `gemm` with a transposed right-hand side and gemm's own thread split; at the DQN's
//! `36 × 3136 · 3136 × 512` that runs at a third of what the same GEMM reaches with each
//! thread owning a band of output features (W's rows, contiguous) and no thread split
//! inside gemm. Every product here is split into one band per thread: over rows of the
//! result where they are contiguous (the forward from 8 rows up, as `yᵀ`, and the weight
//! gradient), over its columns otherwise (the forward below 8 rows, the input gradient).

use crate::conv::{bias_or_zeros, contiguous};
use crate::mat::{matmul, MatRef};
use candle_core::{CpuStorage, CustomOp2, CustomOp3, Layout, Module, Result, Shape, Tensor};
use gemm::Parallelism;
use rayon::prelude::*;

/// Below this many multiply-adds a product runs on one thread.
const MIN_PARALLEL: usize = 1 << 16;

fn parts(work: usize, len: usize) -> usize {
    if work < MIN_PARALLEL {
        1
    } else {
        rayon::current_num_threads().clamp(1, len.max(1))
    }
}

/// `dst (m × n, row-major) = a (m × k) · B` where `band(j0, j1)` is the `k × (j1 − j0)`
/// view of B's columns `j0..j1`: each thread computes one band of columns.
fn by_columns<'a>(
    dst: &mut [f32],
    a: MatRef<'_>,
    (m, k, n): (usize, usize, usize),
    band: impl Fn(usize, usize) -> MatRef<'a> + Sync,
) {
    let t = parts(m * k * n, n);
    if t == 1 {
        matmul(dst, a, band(0, n), false, Parallelism::None);
        return;
    }
    let bands: Vec<(usize, Vec<f32>)> = (0..t)
        .into_par_iter()
        .map(|i| {
            let (j0, j1) = (i * n / t, (i + 1) * n / t);
            let mut out = vec![0.0f32; m * (j1 - j0)];
            matmul(&mut out, a, band(j0, j1), false, Parallelism::None);
            (j0, out)
        })
        .collect();
    for (j0, out) in bands {
        let w = out.len() / m.max(1);
        for (r, row) in out.chunks(w.max(1)).enumerate().take(m) {
            dst[r * n + j0..r * n + j0 + w].copy_from_slice(row);
        }
    }
}

/// `dst (m × n, row-major)` from `k`-long products in bands of rows, one per thread:
/// `band(r0, rows)` fills `rows`, the rows `r0..` of `dst`.
fn by_rows(
    dst: &mut [f32],
    (m, k, n): (usize, usize, usize),
    band: impl Fn(usize, &mut [f32]) + Sync,
) {
    let t = parts(m * k * n, m);
    let rows = m.div_ceil(t).max(1);
    dst.par_chunks_mut(rows * n.max(1))
        .enumerate()
        .for_each(|(i, out)| band(i * rows, out));
}

/// `y (b × out) = x (b × in) · Wᵀ [+ bias]`, W `out × in`.
///
/// From 2 rows up it is computed as `yᵀ = W · xᵀ`, `xᵀ` a transposed view of x (small;
/// gemm packs it): W is then the row-major left-hand side gemm packs fast, whereas as the
/// transposed right-hand side of `x · Wᵀ` its packing costs as much as the product. At
/// one row (a dream step, a plan's root) `x · Wᵀ` in bands of output columns is faster:
/// the product is a matrix-vector one, bound by reading W either way. (With that path up
/// to 7 rows, the RP's 6,278 × 512 layer made the RP at a tree level's 3 children 2× as
/// slow: 4.6–6.0 against 2.2–3.0 ms, `model_speed`.)
///
/// Under int8 with W's packing kept (a served model's layers), `yᵀ = W · xᵀ` is one int8
/// product at any batch, `xᵀ` copied contiguous: it reads W as bytes, a quarter of the
/// f32 weights that bound this product at a tree level's few rows (the RP's 6,278 × 512
/// layer is 12.8 MB of f32).
fn forward(x: &[f32], w: &[f32], bias: &[f32], (b, i, o): (usize, usize, usize)) -> Vec<f32> {
    let wm = MatRef::new(w, o, i);
    if crate::precision() == crate::Precision::Int8 && crate::vnni::is_kept(wm) {
        let mut xt = vec![0.0f32; i * b];
        for (n, row) in x.chunks(i.max(1)).enumerate() {
            for (l, &v) in row.iter().enumerate() {
                xt[l * b + n] = v;
            }
        }
        let mut yt = vec![0.0f32; o * b];
        let par = crate::conv::gemm_par(crate::conv::threads());
        matmul(&mut yt, wm, MatRef::new(&xt, i, b), false, par);
        return untransposed(&yt, bias, b, o);
    }
    if b < 2 {
        let mut y = vec![0.0f32; b * o];
        // Columns j0..j1 of Wᵀ are rows j0..j1 of W, read transposed.
        by_columns(&mut y, MatRef::new(x, b, i), (b, i, o), |j0, j1| {
            MatRef::new(&w[j0 * i..j1 * i], j1 - j0, i).t()
        });
        for row in y.chunks_mut(o.max(1)) {
            for (v, c) in row.iter_mut().zip(bias) {
                *v += c;
            }
        }
        return y;
    }
    // xᵀ as a view: gemm packs it into its own panels (it would repack a contiguous copy
    // just the same, `b` not being a multiple of its tile), so a transposed copy first
    // only cost time, 0.18 ms of 1.2 at the DQN's b = 36.
    let xt = MatRef::new(x, b, i).t();
    let mut yt = vec![0.0f32; o * b];
    by_rows(&mut yt, (o, i, b), |j0, out| {
        let r = out.len() / b;
        let wb = MatRef::new(&w[j0 * i..(j0 + r) * i], r, i);
        matmul(out, wb, xt, false, Parallelism::None);
    });
    untransposed(&yt, bias, b, o)
}

/// `y (b × o) = ytᵀ + bias`.
fn untransposed(yt: &[f32], bias: &[f32], b: usize, o: usize) -> Vec<f32> {
    let mut y = vec![0.0f32; b * o];
    for (j, (col, &c)) in yt.chunks(b.max(1)).zip(bias).enumerate() {
        for (n, &v) in col.iter().enumerate() {
            y[n * o + j] = v + c;
        }
    }
    y
}

/// `dx (b × in) = g (b × out) · W (out × in)`.
fn input_grad(g: &[f32], w: &[f32], (b, i, o): (usize, usize, usize)) -> Vec<f32> {
    let mut dx = vec![0.0f32; b * i];
    by_columns(&mut dx, MatRef::new(g, b, o), (b, o, i), |j0, j1| {
        MatRef::strided(&w[j0..], o, j1 - j0, i, 1)
    });
    dx
}

/// `dW (out × in) = gᵀ (out × b) · x (b × in)`, split over W's rows.
fn weight_grad(g: &[f32], x: &[f32], (b, i, o): (usize, usize, usize)) -> Vec<f32> {
    let mut dw = vec![0.0f32; o * i];
    let xm = MatRef::new(x, b, i);
    by_rows(&mut dw, (o, b, i), |r0, out| {
        let r = out.len() / i.max(1);
        // Rows r0.. of gᵀ: element (row, n) is g[n · out + r0 + row].
        let band = MatRef::strided(&g[r0..], r, b, 1, o);
        matmul(out, band, xm, false, Parallelism::None);
    });
    dw
}

struct LinearOp {
    b: usize,
    i: usize,
    o: usize,
}

impl LinearOp {
    fn dims(&self) -> (usize, usize, usize) {
        (self.b, self.i, self.o)
    }
}

impl CustomOp3 for LinearOp {
    fn name(&self) -> &'static str {
        "gats-linear"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (b, i, o) = self.dims();
        let x = contiguous(s1, l1, b * i, "input")?;
        let w = contiguous(s2, l2, o * i, "weight")?;
        let bias = contiguous(s3, l3, o, "bias")?;
        let y = forward(x, w, bias, self.dims());
        Ok((CpuStorage::F32(y), Shape::from((b, o))))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        bias: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let grad = grad.contiguous()?;
        let gx = x
            .track_op()
            .then(|| grad.apply_op2_no_bwd(w, &Grad::Input(self.dims())))
            .transpose()?;
        let gw = w
            .track_op()
            .then(|| grad.apply_op2_no_bwd(x, &Grad::Weight(self.dims())))
            .transpose()?;
        let gb = bias.track_op().then(|| grad.sum(0)).transpose()?;
        Ok((gx, gw, gb))
    }
}

/// The two gradient products, with the output gradient as the first operand.
enum Grad {
    Input((usize, usize, usize)),
    Weight((usize, usize, usize)),
}

impl CustomOp2 for Grad {
    fn name(&self) -> &'static str {
        match self {
            Grad::Input(_) => "gats-linear-input-grad",
            Grad::Weight(_) => "gats-linear-weight-grad",
        }
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (data, shape) = match *self {
            Grad::Input((b, i, o)) => {
                let g = contiguous(s1, l1, b * o, "gradient")?;
                let w = contiguous(s2, l2, o * i, "weight")?;
                (input_grad(g, w, (b, i, o)), Shape::from((b, i)))
            }
            Grad::Weight((b, i, o)) => {
                let g = contiguous(s1, l1, b * o, "gradient")?;
                let x = contiguous(s2, l2, b * i, "input")?;
                (weight_grad(g, x, (b, i, o)), Shape::from((o, i)))
            }
        };
        Ok((CpuStorage::F32(data), shape))
    }
}

/// `x (b, in) · wᵀ (w: out × in) [+ bias (out)]`, like [`candle_nn::Linear`]; other
/// ranks, devices and dtypes go to candle's ops.
pub fn linear(x: &Tensor, w: &Tensor, bias: Option<&Tensor>) -> Result<Tensor> {
    if !crate::conv::handled(x) || x.rank() != 2 || w.rank() != 2 {
        return candle_nn::Linear::new(w.clone(), bias.cloned()).forward(x);
    }
    let (b, i) = x.dims2()?;
    let (o, i_w) = w.dims2()?;
    if i != i_w {
        candle_core::bail!("linear: input has {i} features, the weight expects {i_w}");
    }
    let bias = bias_or_zeros(bias, o, x)?;
    // A layer the int8 kernel can run (the heads of a few outputs stay f32).
    if crate::vnni::fits(o, i) {
        crate::vnni::keep_weights(w)?;
    }
    x.contiguous()?
        .apply_op3(&w.contiguous()?, &bias, LinearOp { b, i, o })
}

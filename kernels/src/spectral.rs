//! `W / σ` with `σ = uᵀ W v` (spectral normalisation's division, Miyato et al. 2018) as
//! one custom op.
//!
//! Built from candle ops, the division and its gradient — through `W` directly and
//! through `σ` — walk the whole weight about ten times per step, each into a fresh
//! allocation; the critic's dense layer alone has 1.2M weights. Here the forward is one
//! pass and the backward three: `σ`, `⟨G, W/σ⟩`, and
//! `dW = G/σ − (⟨G, W⟩/σ²) · u vᵀ` (u and v are constants, as in the paper).

use crate::conv::{contiguous, with_slice};
use candle_core::{CpuStorage, CustomOp3, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

/// `σ = Σᵢ uᵢ Σⱼ Wᵢⱼ vⱼ` for `W` (rows × cols) row-major.
fn sigma(w: &[f32], u: &[f32], v: &[f32]) -> f32 {
    let cols = v.len().max(1);
    w.par_chunks(cols)
        .zip(u.par_iter())
        .map(|(row, &ui)| ui as f64 * row.iter().zip(v).map(|(a, b)| (a * b) as f64).sum::<f64>())
        .sum::<f64>() as f32
}

struct Scale;

impl Scale {
    /// The three operands as slices, checked against one another.
    fn operands<'a>(
        (s1, l1): (&'a CpuStorage, &Layout),
        (s2, l2): (&'a CpuStorage, &Layout),
        (s3, l3): (&'a CpuStorage, &Layout),
    ) -> Result<(&'a [f32], &'a [f32], &'a [f32])> {
        let (rows, cols) = (l2.shape().elem_count(), l3.shape().elem_count());
        let w = contiguous(s1, l1, rows * cols, "weight")?;
        Ok((
            w,
            contiguous(s2, l2, rows, "u")?,
            contiguous(s3, l3, cols, "v")?,
        ))
    }
}

impl CustomOp3 for Scale {
    fn name(&self) -> &'static str {
        "gats-spectral-divide"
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
        let (w, u, v) = Self::operands((s1, l1), (s2, l2), (s3, l3))?;
        let inv = 1.0 / sigma(w, u, v);
        let out: Vec<f32> = w.par_iter().map(|x| x * inv).collect();
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }

    fn bwd(
        &self,
        w: &Tensor,
        u: &Tensor,
        v: &Tensor,
        res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let op = ScaleGrad {
            u: u.contiguous()?,
            v: v.contiguous()?,
        };
        let gw = grad.contiguous()?.apply_op3_no_bwd(res, w, &op)?;
        Ok((Some(gw), None, None))
    }
}

/// `dW` from `G`, `W/σ` and `W`, with the constants `u`, `v` held here.
struct ScaleGrad {
    u: Tensor,
    v: Tensor,
}

impl CustomOp3 for ScaleGrad {
    fn name(&self) -> &'static str {
        "gats-spectral-divide-grad"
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
        let n = l3.shape().elem_count();
        let g = contiguous(s1, l1, n, "gradient")?;
        let y = contiguous(s2, l2, n, "output")?;
        let w = contiguous(s3, l3, n, "weight")?;
        let dw = with_slice(&self.u, "u", |u| {
            with_slice(&self.v, "v", |v| {
                if u.len() * v.len() != n {
                    candle_core::bail!("gats-kernels: u, v do not match the weight");
                }
                Ok(scale_grad(g, y, w, u, v))
            })
        })?;
        Ok((CpuStorage::F32(dw), l3.shape().clone()))
    }
}

/// `dW = G/σ − (⟨G, W/σ⟩/σ) · u vᵀ`.
fn scale_grad(g: &[f32], y: &[f32], w: &[f32], u: &[f32], v: &[f32]) -> Vec<f32> {
    let s = sigma(w, u, v);
    let c = (g
        .par_iter()
        .zip(y)
        .map(|(a, b)| (a * b) as f64)
        .sum::<f64>()
        / s as f64) as f32;
    let inv = 1.0 / s;
    let cols = v.len().max(1);
    let mut dw = vec![0.0f32; w.len()];
    dw.par_chunks_mut(cols)
        .zip(g.par_chunks(cols))
        .zip(u.par_iter())
        .for_each(|((d, gr), &ui)| {
            let cu = c * ui;
            for ((o, &gi), &vj) in d.iter_mut().zip(gr).zip(v) {
                *o = gi * inv - cu * vj;
            }
        });
    dw
}

/// `w / σ` with `σ = uᵀ · mat(w) · v`, `mat(w)` being `w` as a `(w.dim(0), rest)` matrix,
/// `u` and `v` constants; the gradient reaches `w` both directly and through `σ`.
pub fn spectral_divide(w: &Tensor, u: &Tensor, v: &Tensor) -> Result<Tensor> {
    let rows = w.dim(0)?;
    let cols = w.elem_count() / rows.max(1);
    if u.dims() != [rows] || v.dims() != [cols] {
        candle_core::bail!(
            "spectral_divide: weight {:?} needs u of {rows} and v of {cols}, got {:?} and {:?}",
            w.dims(),
            u.dims(),
            v.dims()
        );
    }
    let (u, v) = (u.detach(), v.detach());
    if !crate::conv::handled(w) {
        let mat = w.reshape((rows, cols))?;
        let sigma = u
            .unsqueeze(0)?
            .matmul(&mat.matmul(&v.unsqueeze(1)?)?)?
            .reshape(())?;
        return w.broadcast_div(&sigma);
    }
    w.contiguous()?
        .apply_op3(&u.contiguous()?, &v.contiguous()?, Scale)
}

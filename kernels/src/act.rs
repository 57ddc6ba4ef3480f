//! LeakyReLU as one custom op: candle-nn builds it from a comparison, a select and casts,
//! whose backward allocates and walks every activation several times.

use crate::conv::contiguous;
use candle_core::{CpuStorage, CustomOp1, CustomOp2, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

const CHUNK: usize = 1 << 14;

struct Leaky(f32);

/// `out = v · (x > 0 ? 1 : slope)`, elementwise over equal lengths: a select, not a
/// branch, with the slope in a register, so that it vectorises.
#[inline]
fn scale_where(out: &mut [f32], v: &[f32], x: &[f32], slope: f32) {
    let n = out.len().min(v.len()).min(x.len());
    let (out, v, x) = (&mut out[..n], &v[..n], &x[..n]);
    for i in 0..n {
        out[i] = v[i] * if x[i] > 0.0 { 1.0 } else { slope };
    }
}

impl CustomOp1 for Leaky {
    fn name(&self) -> &'static str {
        "gats-leaky-relu"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = contiguous(s, l, l.shape().elem_count(), "input")?;
        let slope = self.0;
        let mut y = vec![0.0f32; x.len()];
        y.par_chunks_mut(CHUNK)
            .zip(x.par_chunks(CHUNK))
            .for_each(move |(y, x)| scale_where(y, x, x, slope));
        Ok((CpuStorage::F32(y), l.shape().clone()))
    }

    fn bwd(&self, x: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        Ok(Some(
            grad.contiguous()?.apply_op2_no_bwd(x, &LeakyGrad(self.0))?,
        ))
    }
}

/// `dx = dy · (x > 0 ? 1 : slope)`.
pub(crate) struct LeakyGrad(pub f32);

impl CustomOp2 for LeakyGrad {
    fn name(&self) -> &'static str {
        "gats-leaky-relu-grad"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let n = l1.shape().elem_count();
        let dy = contiguous(s1, l1, n, "gradient")?;
        let x = contiguous(s2, l2, n, "input")?;
        let slope = self.0;
        let mut dx = vec![0.0f32; n];
        dx.par_chunks_mut(CHUNK)
            .zip(dy.par_chunks(CHUNK).zip(x.par_chunks(CHUNK)))
            .for_each(move |(dx, (dy, x))| scale_where(dx, dy, x, slope));
        Ok((CpuStorage::F32(dx), l1.shape().clone()))
    }
}

/// `x` where positive, `slope · x` elsewhere; candle-nn's `leaky_relu` off the CPU or
/// for other dtypes.
pub fn leaky_relu(x: &Tensor, slope: f64) -> Result<Tensor> {
    if !crate::conv::handled(x) {
        return candle_nn::ops::leaky_relu(x, slope);
    }
    x.contiguous()?.apply_op1(Leaky(slope as f32))
}

/// `max(x, 0)`, fused forward and backward on the CPU (a leaky ReLU of slope 0).
pub fn relu(x: &Tensor) -> Result<Tensor> {
    if !crate::conv::handled(x) {
        return x.relu();
    }
    x.contiguous()?.apply_op1(Leaky(0.0))
}

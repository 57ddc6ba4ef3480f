//! GroupNorm as one custom op, forward and backward: candle-nn builds it from reductions
//! and broadcasts whose backward passes are single-threaded strided sums.

use crate::conv::contiguous;
use candle_core::{CpuStorage, CustomOp3, Layout, Module, Result, Shape, Tensor};
use candle_nn::{Init, VarBuilder};
use rayon::prelude::*;

struct GroupNormOp {
    b: usize,
    c: usize,
    plane: usize,
    groups: usize,
    eps: f32,
}

/// Independent partial sums per reduction: one running sum is a chain of dependent
/// scalar adds (the compiler may not reassociate floats), eight of them vectorise.
const LANES: usize = 8;

/// `Σ f(v)` over `x` in f64, in [`LANES`] partial sums.
fn sum_f64(x: &[f32], f: impl Fn(f64) -> f64) -> f64 {
    let mut acc = [0.0f64; LANES];
    let mut chunks = x.chunks_exact(LANES);
    for c in &mut chunks {
        for (a, &v) in acc.iter_mut().zip(c) {
            *a += f(v as f64);
        }
    }
    let tail: f64 = chunks.remainder().iter().map(|&v| f(v as f64)).sum();
    acc.iter().sum::<f64>() + tail
}

/// `(Σ d, Σ d · x̂)` over one channel, `x̂ = (x − mean) · rstd`, in [`LANES`] partial sums.
fn grad_sums(x: &[f32], dy: &[f32], mean: f32, rstd: f32) -> (f32, f32) {
    let (mut sd, mut sdx) = ([0.0f32; LANES], [0.0f32; LANES]);
    let (xc, dc) = (x.chunks_exact(LANES), dy.chunks_exact(LANES));
    let (xr, dr) = (xc.remainder(), dc.remainder());
    for (xs, ds) in xc.zip(dc) {
        for k in 0..LANES {
            sd[k] += ds[k];
            sdx[k] += ds[k] * ((xs[k] - mean) * rstd);
        }
    }
    let (mut a, mut b) = (sd.iter().sum::<f32>(), sdx.iter().sum::<f32>());
    for (&v, &d) in xr.iter().zip(dr) {
        a += d;
        b += d * ((v - mean) * rstd);
    }
    (a, b)
}

/// Mean and reciprocal standard deviation of one group's values (f64 accumulation).
fn stats(x: &[f32], eps: f32) -> (f32, f32) {
    let n = x.len() as f64;
    let mean = sum_f64(x, |v| v) / n;
    let var = sum_f64(x, |v| (v - mean) * (v - mean)) / n;
    (mean as f32, (1.0 / (var + eps as f64).sqrt()) as f32)
}

impl GroupNormOp {
    fn group_len(&self) -> usize {
        self.c / self.groups * self.plane
    }
}

impl CustomOp3 for GroupNormOp {
    fn name(&self) -> &'static str {
        "gats-group-norm"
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
        let x = contiguous(s1, l1, self.b * self.c * self.plane, "input")?;
        let gamma = contiguous(s2, l2, self.c, "weight")?;
        let beta = contiguous(s3, l3, self.c, "bias")?;
        let (gl, cpg, plane) = (self.group_len(), self.c / self.groups, self.plane);
        let mut y = vec![0.0f32; x.len()];
        y.par_chunks_mut(gl)
            .zip(x.par_chunks(gl))
            .enumerate()
            .for_each(|(i, (yg, xg))| {
                let (mean, rstd) = stats(xg, self.eps);
                let c0 = (i % self.groups) * cpg;
                for (j, (yc, xc)) in yg.chunks_mut(plane).zip(xg.chunks(plane)).enumerate() {
                    let (a, b) = (
                        rstd * gamma[c0 + j],
                        beta[c0 + j] - mean * rstd * gamma[c0 + j],
                    );
                    for (o, &v) in yc.iter_mut().zip(xc) {
                        *o = v * a + b;
                    }
                }
            });
        Ok((
            CpuStorage::F32(y),
            Shape::from((self.b, self.c, self.plane)),
        ))
    }

    fn bwd(
        &self,
        x: &Tensor,
        gamma: &Tensor,
        _beta: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let grad = grad.contiguous()?;
        let (xs, xl) = x.storage_and_layout();
        let (gs, gl_) = gamma.storage_and_layout();
        let (ds, dl) = grad.storage_and_layout();
        let (
            candle_core::Storage::Cpu(xs),
            candle_core::Storage::Cpu(gs),
            candle_core::Storage::Cpu(ds),
        ) = (&*xs, &*gs, &*ds)
        else {
            candle_core::bail!("gats-kernels group norm: tensors must be on the CPU");
        };
        let n = self.b * self.c * self.plane;
        let x = contiguous(xs, xl, n, "input")?;
        let gamma = contiguous(gs, gl_, self.c, "weight")?;
        let dy = contiguous(ds, dl, n, "gradient")?;
        let (gl, cpg, plane) = (self.group_len(), self.c / self.groups, self.plane);
        let mut dx = vec![0.0f32; n];
        // Per (image, channel): Σ dy and Σ dy·x̂, for the affine gradients.
        let mut sums = vec![(0.0f32, 0.0f32); self.b * self.c];
        dx.par_chunks_mut(gl)
            .zip(sums.par_chunks_mut(cpg))
            .enumerate()
            .for_each(|(i, (dxg, sg))| {
                let xg = &x[i * gl..(i + 1) * gl];
                let dyg = &dy[i * gl..(i + 1) * gl];
                let (mean, rstd) = stats(xg, self.eps);
                let c0 = (i % self.groups) * cpg;
                // m1 = mean(dx̂), m2 = mean(dx̂ · x̂) with dx̂ = dy · γ.
                let (mut m1, mut m2) = (0.0f64, 0.0f64);
                for (j, s) in sg.iter_mut().enumerate() {
                    let (xc, dc) = (
                        &xg[j * plane..(j + 1) * plane],
                        &dyg[j * plane..(j + 1) * plane],
                    );
                    let (sd, sdx) = grad_sums(xc, dc, mean, rstd);
                    *s = (sd, sdx);
                    m1 += (sd * gamma[c0 + j]) as f64;
                    m2 += (sdx * gamma[c0 + j]) as f64;
                }
                let (m1, m2) = ((m1 / gl as f64) as f32, (m2 / gl as f64) as f32);
                for j in 0..cpg {
                    let g = gamma[c0 + j];
                    let r = j * plane..(j + 1) * plane;
                    for ((o, &v), &d) in dxg[r.clone()].iter_mut().zip(&xg[r.clone()]).zip(&dyg[r])
                    {
                        let xh = (v - mean) * rstd;
                        *o = rstd * (d * g - m1 - xh * m2);
                    }
                }
            });
        let mut dgamma = vec![0.0f32; self.c];
        let mut dbeta = vec![0.0f32; self.c];
        for img in sums.chunks(self.c) {
            for (c, &(sd, sdx)) in img.iter().enumerate() {
                dbeta[c] += sd;
                dgamma[c] += sdx;
            }
        }
        let dev = grad.device();
        let dx = Tensor::from_vec(dx, (self.b, self.c, self.plane), dev)?;
        Ok((
            Some(dx),
            Some(Tensor::from_vec(dgamma, self.c, dev)?),
            Some(Tensor::from_vec(dbeta, self.c, dev)?),
        ))
    }
}

/// Group normalisation over `(B, C, …)`; same parameters (`weight` = 1, `bias` = 0) as
/// [`candle_nn::group_norm`].
#[derive(Clone, Debug)]
pub struct GroupNorm {
    inner: candle_nn::GroupNorm,
    weight: Tensor,
    bias: Tensor,
    groups: usize,
    eps: f64,
}

impl GroupNorm {
    /// Like [`candle_nn::group_norm`].
    pub fn new(groups: usize, channels: usize, eps: f64, vb: VarBuilder) -> Result<Self> {
        let weight = vb.get_with_hints(channels, "weight", Init::Const(1.))?;
        let bias = vb.get_with_hints(channels, "bias", Init::Const(0.))?;
        let inner = candle_nn::GroupNorm::new(weight.clone(), bias.clone(), channels, groups, eps)?;
        Ok(GroupNorm {
            inner,
            weight,
            bias,
            groups,
            eps,
        })
    }
}

impl Module for GroupNorm {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        if !crate::conv::handled(x) || x.rank() < 3 {
            return self.inner.forward(x);
        }
        let dims = x.dims().to_vec();
        let (b, c) = (dims[0], dims[1]);
        if c != self.weight.dim(0)? {
            candle_core::bail!("group norm over {} channels got {c}", self.weight.dim(0)?);
        }
        let op = GroupNormOp {
            b,
            c,
            plane: dims[2..].iter().product(),
            groups: self.groups,
            eps: self.eps as f32,
        };
        let x3 = x.contiguous()?.reshape((b, c, op.plane))?;
        x3.apply_op3(&self.weight.contiguous()?, &self.bias.contiguous()?, op)?
            .reshape(dims)
    }
}

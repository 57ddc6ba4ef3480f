//! Spectral normalisation (Miyato et al. 2018): a layer's weight divided by an estimate
//! of its largest singular value, kept by one power iteration per training forward.
//! The estimate's left vector `sn_u` is a variable of the var map (saved with the
//! checkpoint, so the estimate persists) but never given to an optimiser.

use candle_core::{Result, Tensor, Var};
use candle_nn::{Conv2dConfig, Init, VarBuilder};

/// Names of spectral-norm state variables end with this; optimisers skip them.
pub const SN_SUFFIX: &str = "sn_u";

fn l2_normalise(x: &Tensor) -> Result<Tensor> {
    x.broadcast_div(&(x.sqr()?.sum_all()?.sqrt()? + 1e-12)?)
}

/// The power-iteration state of one weight.
#[derive(Debug, Clone)]
pub struct SpectralNorm {
    u: Var,
}

impl SpectralNorm {
    fn new(rows: usize, vb: &VarBuilder) -> Result<Self> {
        let u = vb.get_with_hints(
            rows,
            SN_SUFFIX,
            Init::Randn {
                mean: 0.0,
                stdev: 1.0,
            },
        )?;
        // The var map hands out a Var-backed tensor; keep the Var to update it in place.
        Ok(SpectralNorm {
            u: Var::from_tensor(&u)?,
        })
    }

    /// `w / σ(w)`. With `update`, one power-iteration step refines `u` first. The
    /// gradient flows through `w`, directly and through σ = uᵀwv (u and v are constants),
    /// as in the paper. (`uᵀW` rather than `Wᵀu`: the same vector without a transposed
    /// product over the whole weight.)
    pub fn normalise(&self, w: &Tensor, update: bool) -> Result<Tensor> {
        let rows = w.dim(0)?;
        let mat = w.reshape((rows, ()))?;
        let wd = mat.detach();
        let mut u = self.u.as_tensor().detach();
        if update {
            let v = l2_normalise(&u.unsqueeze(0)?.matmul(&wd)?.squeeze(0)?)?;
            u = l2_normalise(&wd.matmul(&v.unsqueeze(1)?)?.squeeze(1)?)?;
            self.u.set(&u)?;
        }
        let v = l2_normalise(&u.unsqueeze(0)?.matmul(&wd)?.squeeze(0)?)?;
        // σ = uᵀ W v, the gradient reaching W directly and through σ.
        gats_kernels::spectral_divide(w, &u, &v)
    }

    /// The current estimate of σ(w).
    pub fn sigma(&self, w: &Tensor) -> Result<f32> {
        let rows = w.dim(0)?;
        let mat = w.reshape((rows, ()))?.detach();
        let u = self.u.as_tensor().detach();
        let v = l2_normalise(&mat.t()?.matmul(&u.unsqueeze(1)?)?.squeeze(1)?)?;
        u.unsqueeze(0)?
            .matmul(&mat.matmul(&v.unsqueeze(1)?)?)?
            .reshape(())?
            .to_scalar::<f32>()
    }
}

/// A conv2d whose weight is spectrally normalised.
#[derive(Debug, Clone)]
pub struct SnConv2d {
    weight: Tensor,
    bias: Tensor,
    cfg: Conv2dConfig,
    sn: SpectralNorm,
}

impl SnConv2d {
    /// `in → out` channels, `k×k` kernel.
    pub fn new(
        inp: usize,
        out: usize,
        k: usize,
        cfg: Conv2dConfig,
        vb: VarBuilder,
    ) -> Result<Self> {
        let weight = vb.get_with_hints(
            (out, inp, k, k),
            "weight",
            candle_nn::init::DEFAULT_KAIMING_NORMAL,
        )?;
        let bias = vb.get_with_hints(out, "bias", Init::Const(0.0))?;
        let sn = SpectralNorm::new(out, &vb)?;
        Ok(SnConv2d {
            weight,
            bias,
            cfg,
            sn,
        })
    }

    /// Forward; `train` runs the power iteration.
    pub fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let w = self.sn.normalise(&self.weight, train)?;
        if self.cfg.dilation == 1 && self.cfg.groups == 1 {
            return gats_kernels::conv2d(
                x,
                &w,
                Some(&self.bias),
                self.cfg.padding,
                self.cfg.stride,
            );
        }
        let y = x.conv2d(
            &w,
            self.cfg.padding,
            self.cfg.stride,
            self.cfg.dilation,
            self.cfg.groups,
        )?;
        y.broadcast_add(&self.bias.reshape((1, (), 1, 1))?)
    }

    /// The layer's spectral-norm state and raw weight, for inspection.
    pub fn spectral(&self) -> (&SpectralNorm, &Tensor) {
        (&self.sn, &self.weight)
    }
}

/// A linear layer whose weight is spectrally normalised.
#[derive(Debug, Clone)]
pub struct SnLinear {
    weight: Tensor,
    bias: Tensor,
    sn: SpectralNorm,
}

impl SnLinear {
    /// `in → out` features.
    pub fn new(inp: usize, out: usize, vb: VarBuilder) -> Result<Self> {
        let weight = vb.get_with_hints(
            (out, inp),
            "weight",
            candle_nn::init::DEFAULT_KAIMING_NORMAL,
        )?;
        let bias = vb.get_with_hints(out, "bias", Init::Const(0.0))?;
        let sn = SpectralNorm::new(out, &vb)?;
        Ok(SnLinear { weight, bias, sn })
    }

    /// Forward; `train` runs the power iteration.
    pub fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let w = self.sn.normalise(&self.weight, train)?;
        gats_kernels::linear(x, &w, Some(&self.bias))
    }
}

/// Largest singular value of a matrix by many power iterations (for tests and checks).
pub fn top_singular_value(w: &Tensor, iters: usize) -> Result<f32> {
    let rows = w.dim(0)?;
    let mat = w.reshape((rows, ()))?;
    let mut v = Tensor::ones(mat.dim(1)?, mat.dtype(), mat.device())?;
    for _ in 0..iters {
        let u = l2_normalise(&mat.matmul(&v.unsqueeze(1)?)?.squeeze(1)?)?;
        v = l2_normalise(&mat.t()?.matmul(&u.unsqueeze(1)?)?.squeeze(1)?)?;
    }
    mat.matmul(&v.unsqueeze(1)?)?
        .sqr()?
        .sum_all()?
        .sqrt()?
        .to_scalar::<f32>()
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device};
    use candle_nn::VarMap;

    #[test]
    fn spectral_norm_bounds_the_top_singular_value() -> Result<()> {
        let dev = Device::Cpu;
        let vars = VarMap::new();
        let vb = VarBuilder::from_varmap(&vars, DType::F32, &dev);
        let layer = SnConv2d::new(
            5,
            16,
            4,
            Conv2dConfig {
                stride: 2,
                ..Default::default()
            },
            vb.pp("c"),
        )?;
        let (sn, w) = layer.spectral();
        let raw = top_singular_value(w, 200)?;
        assert!(
            raw > 1.5,
            "a random 16×80 weight has σ well above 1 (got {raw})"
        );
        let x = Tensor::rand(-1f32, 1.0, (2, 5, 12, 12), &dev)?;
        // Power iteration converges as (σ₂/σ₁)^(2k): the weights are drawn afresh on every
        // run (candle's CPU RNG cannot be seeded), and 30 steps left the estimate 7 % off on
        // a draw with close top singular values; 300 leave it within 2 % unless σ₂/σ₁ > 0.993.
        for _ in 0..300 {
            layer.forward_t(&x, true)?;
        }
        // The persisted estimate converges to the true σ, so the normalised weight has σ ≈ 1.
        let est = sn.sigma(w)?;
        assert!(
            (est - raw).abs() / raw < 0.02,
            "estimate {est} vs true {raw}"
        );
        let normalised = sn.normalise(w, false)?;
        let s = top_singular_value(&normalised, 200)?;
        assert!((s - 1.0).abs() < 0.03, "normalised σ = {s}");
        Ok(())
    }
}

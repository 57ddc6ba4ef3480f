//! The WGAN critic: spectrally normalised convs over the conditioning frames and the
//! (real or generated) next frame, the one-hot action concatenated before the dense
//! layers. No sigmoid: the output is a Wasserstein score.

use super::sn::{SnConv2d, SnLinear};
use candle_core::{Result, Tensor};
use candle_nn::{Conv2dConfig, VarBuilder};

/// The critic.
#[derive(Debug, Clone)]
pub struct Critic {
    convs: Vec<SnConv2d>,
    fc: SnLinear,
    out: SnLinear,
}

impl Critic {
    /// A critic of base width `ndf` over `frames` conditioning frames + 1 next frame.
    pub fn new(ndf: usize, frames: usize, num_actions: usize, vb: VarBuilder) -> Result<Self> {
        // Planes 84 → 42 → 20 → 10 → 5, as the generator's encoder.
        let spec = [(1, 1), (2, 0), (4, 1), (8, 1)];
        let mut convs = Vec::new();
        let mut inp = frames + 1;
        for (i, &(m, pad)) in spec.iter().enumerate() {
            let cfg = Conv2dConfig {
                stride: 2,
                padding: pad,
                ..Default::default()
            };
            convs.push(SnConv2d::new(inp, ndf * m, 4, cfg, vb.pp(format!("c{i}")))?);
            inp = ndf * m;
        }
        Ok(Critic {
            convs,
            fc: SnLinear::new(inp * 25 + num_actions, 256, vb.pp("fc"))?,
            out: SnLinear::new(256, 1, vb.pp("out"))?,
        })
    }

    /// `frames (B, F, 84, 84)`, `next (B, 1, 84, 84)` in [-1, 1], `onehot (B, A)` →
    /// scores `(B,)`. `train` advances the spectral-norm power iterations.
    pub fn forward_t(
        &self,
        frames: &Tensor,
        next: &Tensor,
        onehot: &Tensor,
        train: bool,
    ) -> Result<Tensor> {
        let mut x = Tensor::cat(&[frames, next], 1)?;
        for c in &self.convs {
            x = gats_kernels::leaky_relu(&c.forward_t(&x, train)?, 0.2)?;
        }
        let x = Tensor::cat(&[&x.flatten_from(1)?, onehot], 1)?;
        let x = gats_kernels::leaky_relu(&self.fc.forward_t(&x, train)?, 0.2)?;
        self.out.forward_t(&x, train)?.squeeze(1)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nets::sn::SN_SUFFIX;
    use crate::nets::testing::assert_grads_reach;
    use candle_core::{DType, Device};
    use candle_nn::VarMap;

    #[test]
    fn shapes_and_gradient_flow() -> Result<()> {
        let dev = Device::Cpu;
        let vars = VarMap::new();
        let c = Critic::new(8, 4, 6, VarBuilder::from_varmap(&vars, DType::F32, &dev))?;
        let f = Tensor::rand(-1f32, 1.0, (3, 4, 84, 84), &dev)?;
        let n = Tensor::rand(-1f32, 1.0, (3, 1, 84, 84), &dev)?;
        let a = crate::nets::one_hot(&[0, 1, 2], 6, &dev)?;
        let y = c.forward_t(&f, &n, &a, true)?;
        assert_eq!(y.dims(), [3]);
        let trainable: Vec<_> = {
            let data = vars.data().lock().unwrap();
            data.iter()
                .filter(|(k, _)| !k.ends_with(SN_SUFFIX))
                .map(|(_, v)| v.clone())
                .collect()
        };
        assert_grads_reach(&y.mean_all()?, &trainable)
    }
}

//! Q network: the Nature-DQN torso (Mnih et al. 2015), used for Q, its target, and Q′.

use candle_core::{Module, Result, Tensor};
use candle_nn::{Conv2dConfig, VarBuilder};
use gats_kernels::{Conv2d, Linear};

/// Conv 32 8×8/4, 64 4×4/2, 64 3×3/1, fc 512, fc A; ReLU between.
#[derive(Debug, Clone)]
pub struct QNet {
    c1: Conv2d,
    c2: Conv2d,
    c3: Conv2d,
    fc: Linear,
    out: Linear,
}

impl QNet {
    /// A Q network over `frames` stacked 84×84 frames and `num_actions` actions.
    pub fn new(frames: usize, num_actions: usize, vb: VarBuilder) -> Result<Self> {
        let s = |stride| Conv2dConfig {
            stride,
            ..Default::default()
        };
        Ok(QNet {
            c1: Conv2d::new(frames, 32, 8, s(4), vb.pp("c1"))?,
            c2: Conv2d::new(32, 64, 4, s(2), vb.pp("c2"))?,
            c3: Conv2d::new(64, 64, 3, s(1), vb.pp("c3"))?,
            fc: Linear::new(64 * 7 * 7, 512, vb.pp("fc"))?,
            out: Linear::new(512, num_actions, vb.pp("out"))?,
        })
    }

    /// `(B, frames, 84, 84)` in [0, 1] → Q values `(B, A)`.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let x = self.c1.forward_relu(x)?;
        let x = self.c2.forward_relu(&x)?;
        let x = self.c3.forward_relu(&x)?.flatten_from(1)?;
        self.out
            .forward(&gats_kernels::relu(&self.fc.forward(&x)?)?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nets::testing::assert_grads_reach;
    use candle_core::{DType, Device};
    use candle_nn::VarMap;

    #[test]
    fn shapes_and_gradient_flow() -> Result<()> {
        let dev = Device::Cpu;
        let vars = VarMap::new();
        let q = QNet::new(4, 6, VarBuilder::from_varmap(&vars, DType::F32, &dev))?;
        let x = Tensor::rand(0f32, 1.0, (3, 4, 84, 84), &dev)?;
        let y = q.forward(&x)?;
        assert_eq!(y.dims(), [3, 6]);
        assert_grads_reach(&y.sqr()?.mean_all()?, &vars.all_vars())
    }
}

//! RP: the reward predictor. From the conditioning frames and the next frame (real or
//! generated) and the action, logits over the clipped reward classes {-1, 0, +1} and a
//! termination logit.

use candle_core::{Module, Result, Tensor};
use candle_nn::{Conv2dConfig, VarBuilder};
use gats_kernels::{Conv2d, Linear};

/// Reward classes, in logit order.
pub const REWARD_CLASSES: [f32; 3] = [-1.0, 0.0, 1.0];

pub use crate::plan::blocks::reward_class;

/// Conv 32 8/4, 64 4/2, 128 3/1, dense 512 (with the action), heads 3 + 1.
#[derive(Debug, Clone)]
pub struct RewardPredictor {
    c1: Conv2d,
    c2: Conv2d,
    c3: Conv2d,
    fc: Linear,
    reward: Linear,
    done: Linear,
}

impl RewardPredictor {
    /// Over `frames` conditioning frames + 1 next frame and `num_actions` actions.
    pub fn new(frames: usize, num_actions: usize, vb: VarBuilder) -> Result<Self> {
        let s = |stride| Conv2dConfig {
            stride,
            ..Default::default()
        };
        Ok(RewardPredictor {
            c1: Conv2d::new(frames + 1, 32, 8, s(4), vb.pp("c1"))?,
            c2: Conv2d::new(32, 64, 4, s(2), vb.pp("c2"))?,
            c3: Conv2d::new(64, 128, 3, s(1), vb.pp("c3"))?,
            fc: Linear::new(128 * 7 * 7 + num_actions, 512, vb.pp("fc"))?,
            reward: Linear::new(512, 3, vb.pp("reward"))?,
            done: Linear::new(512, 1, vb.pp("done"))?,
        })
    }

    /// `frames (B, F, 84, 84)`, `next (B, 1, 84, 84)` in [-1, 1], `onehot (B, A)` →
    /// (reward logits `(B, 3)`, termination logits `(B,)`).
    pub fn forward(
        &self,
        frames: &Tensor,
        next: &Tensor,
        onehot: &Tensor,
    ) -> Result<(Tensor, Tensor)> {
        let x = Tensor::cat(&[frames, next], 1)?;
        let x = self.c1.forward_relu(&x)?;
        let x = self.c2.forward_relu(&x)?;
        let x = self.c3.forward_relu(&x)?.flatten_from(1)?;
        let h = gats_kernels::relu(&self.fc.forward(&Tensor::cat(&[&x, onehot], 1)?)?)?;
        Ok((self.reward.forward(&h)?, self.done.forward(&h)?.squeeze(1)?))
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
        let rp = RewardPredictor::new(4, 6, VarBuilder::from_varmap(&vars, DType::F32, &dev))?;
        let f = Tensor::rand(-1f32, 1.0, (2, 4, 84, 84), &dev)?;
        let n = Tensor::rand(-1f32, 1.0, (2, 1, 84, 84), &dev)?;
        let (r, d) = rp.forward(&f, &n, &crate::nets::one_hot(&[0, 4], 6, &dev)?)?;
        assert_eq!(r.dims(), [2, 3]);
        assert_eq!(d.dims(), [2]);
        assert_grads_reach(
            &(r.sqr()?.mean_all()? + d.sqr()?.mean_all()?)?,
            &vars.all_vars(),
        )
    }

    #[test]
    fn rewards_map_to_their_sign_class() {
        assert_eq!(
            [-3.0, -1.0, 0.0, 1.0, 2.0].map(reward_class),
            [0, 0, 1, 2, 2]
        );
    }
}

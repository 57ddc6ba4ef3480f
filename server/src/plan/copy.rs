//! Copying the last frame: the model that predicts "nothing moves". Every fidelity
//! figure is held against it (a Pong frame changes in ~0.6 % of its pixels, so copying
//! scores well on PSNR alone). Built from the blocks: a [`Dynamics`] and a
//! [`RewardModel`], joined by [`Blocks`] into the world model `gats-serve --model copy`
//! serves.

use super::blocks::{BlockError, BlockResult, Blocks, Dynamics, RewardModel, RewardPrediction};
use rand_pcg::Pcg64;

/// Next stack = the last `frames − 1` frames and the newest one again.
#[derive(Debug, Clone, Copy)]
pub struct CopyLast {
    /// Bytes of one frame.
    pub frame_bytes: usize,
    /// Actions (all alike to it).
    pub num_actions: usize,
}

impl Dynamics for CopyLast {
    type State = Vec<u8>;

    fn num_actions(&self) -> usize {
        self.num_actions
    }

    fn next_states(
        &self,
        states: &[Vec<u8>],
        actions: &[usize],
        _rng: &mut Pcg64,
    ) -> BlockResult<Vec<Vec<u8>>> {
        let f = self.frame_bytes;
        states
            .iter()
            .zip(actions)
            .map(|(s, &a)| {
                if a >= self.num_actions || s.len() < f || s.len() % f != 0 {
                    return Err(BlockError::Shape(format!(
                        "copy: action {a} of {} on a state of {} bytes (frames of {f})",
                        self.num_actions,
                        s.len()
                    )));
                }
                let mut next = s[f..].to_vec();
                next.extend_from_slice(&s[s.len() - f..]);
                Ok(next)
            })
            .collect()
    }
}

/// No reward and no episode end, ever.
#[derive(Debug, Clone, Copy, Default)]
pub struct NoReward;

impl<S> RewardModel<S> for NoReward {
    fn predict(
        &self,
        _states: &[S],
        _actions: &[usize],
        next: &[S],
    ) -> BlockResult<Vec<RewardPrediction>> {
        Ok(vec![RewardPrediction::certain(0.0, false); next.len()])
    }
}

/// Copying as a world model.
pub type CopyModel = Blocks<CopyLast, NoReward>;

/// The copy model of frame stacks of `frame_bytes`-byte frames.
pub fn copy_model(frame_bytes: usize, num_actions: usize) -> CopyModel {
    Blocks {
        dynamics: CopyLast {
            frame_bytes,
            num_actions,
        },
        reward: NoReward,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::plan::blocks::WorldModel;
    use rand::SeedableRng;

    #[test]
    fn copying_shifts_the_stack_and_repeats_the_newest_frame() {
        let m = copy_model(2, 3);
        let mut rng = Pcg64::seed_from_u64(0);
        let out = m.expand(&[vec![1, 2, 3, 4, 5, 6]], &[2], &mut rng).unwrap();
        assert_eq!(out[0].next, vec![3, 4, 5, 6, 5, 6]);
        assert_eq!(out[0].outcome.expected(), 0.0);
        assert!(!out[0].outcome.terminal());
        assert!(m.expand(&[vec![1, 2, 3]], &[0], &mut rng).is_err());
        assert!(m.expand(&[vec![1, 2]], &[3], &mut rng).is_err());
    }
}

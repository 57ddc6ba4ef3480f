//! GDM: the generative dynamics model, a pix2pix-style U-Net that maps the last
//! `frames` frames, an action and a noise plane to the next frame.
//!
//! Encoder 4×4/2 convs 84 → 42 → 20 → 10 → 5, then two 3×3/1 convs, channels
//! ngf·(1, 2, 4, 8, 8, 8); decoder of transposed convs mirroring it, each level fed the
//! one-hot action tiled over its plane and the encoder's skip connection. GroupNorm
//! (not BatchNorm: no train/eval drift, batch-1 planning behaves like training),
//! LeakyReLU 0.2 in the encoder, ReLU in the decoder, tanh output.

use super::tiled_actions;
use candle_core::{Module, Result, Tensor};
use candle_nn::{Conv2dConfig, ConvTranspose2dConfig, VarBuilder};
use gats_kernels::{Conv2d, ConvTranspose2d, GroupNorm};

/// Sizes of a GDM.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct GdmConfig {
    /// Base width (authors: 24).
    pub ngf: usize,
    /// Conditioning frames.
    pub frames: usize,
    /// Discrete actions.
    pub num_actions: usize,
    /// Predict the change from the last frame (next = clamp(last + scale · tanh output)) instead
    /// of the frame itself. Not in the paper: it learns the static background at once,
    /// which matters on a CPU budget.
    #[serde(default)]
    pub residual: bool,
    /// The residual's range: next = clamp(last + delta_scale · tanh output). 2 reaches
    /// every pixel value from every other; 1 (the first models) cannot erase a bright
    /// object from a dark background in one step. (Runs store this in their
    /// [`crate::learn::Config`], which supplies the old value for old runs.)
    pub delta_scale: f32,
    /// Standard deviation the noise plane is scaled to. At 1 (the first models) the noise
    /// drowns one- and two-pixel objects (Pong's ball) in the first layer and the net
    /// learns nothing about them.
    pub noise_std: f32,
    /// Residual GDM: changes smaller than this many pixel levels (of 255) are dropped and
    /// larger ones shrunk by it (soft thresholding, a sparsity prior on what moves): the
    /// background stays exactly as it was instead of taking on every step's faint
    /// leftovers. 0 (the default, and every model before it) keeps every change. The
    /// gradient passes straight through it (as if no change were dropped).
    #[serde(default)]
    pub delta_shrink: f32,
}

/// GroupNorm groups of a level of `channels`: the most of 8, 4, 2 and 1 that divide it.
pub(crate) fn groups(channels: usize) -> usize {
    [8, 4, 2, 1]
        .into_iter()
        .find(|g| channels.is_multiple_of(*g))
        .unwrap_or(1)
}

#[derive(Debug, Clone)]
struct Down {
    conv: Conv2d,
    norm: Option<GroupNorm>,
}

#[derive(Debug, Clone)]
struct Up {
    conv: ConvTranspose2d,
    norm: Option<GroupNorm>,
}

/// The U-Net generator.
#[derive(Debug, Clone)]
pub struct Gdm {
    cfg: GdmConfig,
    down: Vec<Down>,
    up: Vec<Up>,
}

// (out multiplier, kernel, stride, padding) of the six encoder levels; planes 42, 20, 10, 5, 5, 5.
pub(crate) const ENC: [(usize, usize, usize, usize); 6] = [
    (1, 4, 2, 1),
    (2, 4, 2, 0),
    (4, 4, 2, 1),
    (8, 4, 2, 1),
    (8, 3, 1, 1),
    (8, 3, 1, 1),
];

impl Gdm {
    /// A generator of the given sizes.
    pub fn new(cfg: GdmConfig, vb: VarBuilder) -> Result<Self> {
        let (ngf, a) = (cfg.ngf, cfg.num_actions);
        let mut down = Vec::new();
        let mut inp = cfg.frames + 1; // frames + one noise plane
        for (i, &(m, k, s, p)) in ENC.iter().enumerate() {
            let out = ngf * m;
            let conv = Conv2d::new(
                inp,
                out,
                k,
                Conv2dConfig {
                    stride: s,
                    padding: p,
                    ..Default::default()
                },
                vb.pp(format!("e{i}")),
            )?;
            let norm = (i > 0)
                .then(|| GroupNorm::new(groups(out), out, 1e-5, vb.pp(format!("e{i}n"))))
                .transpose()?;
            down.push(Down { conv, norm });
            inp = out;
        }
        // Decoder level j undoes encoder level 5 - j; its input is the previous level's
        // output, the skip of the matching encoder level (none at the bottleneck), and the action.
        let mut up = Vec::new();
        let mut prev = ngf * ENC[5].0;
        for j in 0..6 {
            let level = 5 - j;
            let (_, k, s, p) = ENC[level];
            let skip = if j == 0 { 0 } else { ngf * ENC[level].0 };
            let out = if level == 0 {
                1
            } else {
                ngf * ENC[level - 1].0
            };
            let cfg_t = ConvTranspose2dConfig {
                stride: s,
                padding: p,
                ..Default::default()
            };
            let conv =
                ConvTranspose2d::new(prev + skip + a, out, k, cfg_t, vb.pp(format!("d{level}")))?;
            let norm = (level > 0)
                .then(|| GroupNorm::new(groups(out), out, 1e-5, vb.pp(format!("d{level}n"))))
                .transpose()?;
            up.push(Up { conv, norm });
            prev = out;
        }
        Ok(Gdm { cfg, down, up })
    }

    /// The sizes.
    pub fn config(&self) -> GdmConfig {
        self.cfg
    }

    /// `frames (B, F, 84, 84)` in [-1, 1], `onehot (B, A)`, `noise (B, 1, 84, 84)` →
    /// next frame `(B, 1, 84, 84)` in [-1, 1].
    pub fn forward(&self, frames: &Tensor, onehot: &Tensor, noise: &Tensor) -> Result<Tensor> {
        self.decode(&self.encode(frames, noise)?, onehot)
    }

    /// The encoder half: it never sees the action, so one pass serves every action of a
    /// state (`Encoded::repeat_each`, then [`Gdm::decode`] per action).
    pub fn encode(&self, frames: &Tensor, noise: &Tensor) -> Result<Encoded> {
        let noise = (noise * self.cfg.noise_std as f64)?;
        let mut x = Tensor::cat(&[frames, &noise], 1)?;
        let mut skips = Vec::with_capacity(6);
        for d in &self.down {
            x = d.conv.forward(&x)?;
            if let Some(n) = &d.norm {
                x = n.forward(&x)?;
            }
            x = gats_kernels::leaky_relu(&x, 0.2)?;
            skips.push(x.clone());
        }
        let last = frames.narrow(1, self.cfg.frames - 1, 1)?.contiguous()?;
        Ok(Encoded { skips, last })
    }

    /// The action-conditioned decoder half.
    pub fn decode(&self, enc: &Encoded, onehot: &Tensor) -> Result<Tensor> {
        let skips = &enc.skips;
        let mut x = skips[5].clone();
        for (j, u) in self.up.iter().enumerate() {
            let (_, _, h, w) = x.dims4()?;
            let act = tiled_actions(onehot, h, w)?;
            let inp = if j == 0 {
                Tensor::cat(&[&x, &act], 1)?
            } else {
                Tensor::cat(&[&x, &skips[5 - j], &act], 1)?
            };
            x = u.activate(u.conv.forward(&inp)?)?;
        }
        self.finish(x, &enc.last)
    }

    /// [`Gdm::decode`] of each of the `k` `actions` from each of `enc`'s `p` states, state
    /// by state: `(p·k, 1, 84, 84)`, what `decode(&enc.repeat_each(k), actions repeated p
    /// times)` gives up to the rounding of split sums (within 1e-5).
    ///
    /// Each decoder level's transposed convolution is linear in its input's channel
    /// blocks (previous level, skip, action), so the skip block's share is computed once
    /// per state and the action block's once per action, then added to each child's own
    /// share of the previous level (the bottleneck's, at the first level, once per state
    /// too). That is about half of the decoder's products that a tree's children no
    /// longer repeat. For inference (no gradient): training keeps [`Gdm::decode`].
    pub fn decode_children(&self, enc: &Encoded, actions: &[usize]) -> Result<Tensor> {
        let skips = &enc.skips;
        let (p, k) = (enc.last.dim(0)?, actions.len());
        let dev = enc.last.device();
        let onehot = super::one_hot(actions, self.cfg.num_actions, dev)?;
        // The previous level's output, (p, 1, …) while it is still one per state.
        let mut x = skips[5].unsqueeze(1)?;
        for (j, u) in self.up.iter().enumerate() {
            let (b, n, c, h, w) = x.dims5()?;
            let wt = u.conv.weight();
            let cfg = u.conv.config();
            let part = |inp: &Tensor, from: usize, len: usize| {
                gats_kernels::conv_transpose2d(
                    inp,
                    &wt.narrow(0, from, len)?,
                    None,
                    cfg.padding,
                    cfg.output_padding,
                    cfg.stride,
                )
            };
            let own = part(&x.reshape((b * n, c, h, w))?, 0, c)?;
            let mut from = c;
            let skip = if j > 0 {
                let skip = &skips[5 - j];
                let sc = skip.dim(1)?;
                from += sc;
                Some(part(skip, c, sc)?)
            } else {
                None
            };
            let act = part(&tiled_actions(&onehot, h, w)?, from, self.cfg.num_actions)?;
            let y = gats_kernels::children_sum(p, &own, skip.as_ref(), &act, u.conv.bias())?;
            let (_, co, oh, ow) = y.dims4()?;
            x = u.activate(y)?.reshape((p, k, co, oh, ow))?;
        }
        let (_, _, co, oh, ow) = x.dims5()?;
        self.finish(x.reshape((p * k, co, oh, ow))?, &repeat_rows(&enc.last, k)?)
    }

    /// The decoder's last step: for a residual GDM, the change `x` (bounded by tanh)
    /// scaled, shrunk and added to each state's last frame.
    fn finish(&self, x: Tensor, last: &Tensor) -> Result<Tensor> {
        if self.cfg.residual {
            let mut delta = (x * self.cfg.delta_scale as f64)?;
            if self.cfg.delta_shrink > 0.0 {
                // One pixel level is 2/255 in [-1, 1].
                let t = self.cfg.delta_shrink as f64 * 2.0 / 255.0;
                let kept = gats_kernels::relu(&(delta.abs()? - t)?)?;
                let shrunk = (delta.sign()? * kept)?;
                // Straight through: the shrunk change forward, the gradient of the change
                // itself backward. The threshold's flat middle would otherwise pass no
                // gradient to a change still below it, and a GDM that draws nothing at a
                // pixel could never learn to draw something there (a serve).
                // (x − x is exactly 0: the forward value is the shrunk change, bit for bit.)
                delta = (shrunk + (&delta - delta.detach())?)?;
            }
            return (last + delta)?.clamp(-1f32, 1f32);
        }
        Ok(x)
    }
}

impl Up {
    /// GroupNorm and ReLU, or tanh at the output level.
    fn activate(&self, x: Tensor) -> Result<Tensor> {
        match &self.norm {
            Some(n) => gats_kernels::relu(&n.forward(&x)?),
            None => x.tanh(),
        }
    }
}

/// The encoder's output for a batch of states: its six levels (the decoder's skips) and
/// each state's last frame (the residual's base).
#[derive(Debug, Clone)]
pub struct Encoded {
    skips: Vec<Tensor>,
    last: Tensor,
}

impl Encoded {
    /// Each state's encoding `k` times in a row (state 0 k times, then state 1, …): the
    /// encodings of a batch of parents for their `k` children each.
    pub fn repeat_each(&self, k: usize) -> Result<Encoded> {
        Ok(Encoded {
            skips: self
                .skips
                .iter()
                .map(|t| repeat_rows(t, k))
                .collect::<Result<_>>()?,
            last: repeat_rows(&self.last, k)?,
        })
    }
}

/// Each row of `t` (along dim 0) `k` times in a row.
fn repeat_rows(t: &Tensor, k: usize) -> Result<Tensor> {
    let b = t.dim(0)?;
    let idx: Vec<u32> = (0..b as u32)
        .flat_map(|i| std::iter::repeat_n(i, k))
        .collect();
    t.index_select(&Tensor::from_vec(idx, b * k, t.device())?, 0)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nets::testing::assert_grads_reach;
    use candle_core::{DType, Device};
    use candle_nn::VarMap;

    /// The largest element-wise difference of two tensors of one shape.
    fn max_gap(a: &Tensor, b: &Tensor) -> Result<f32> {
        (a - b)?.abs()?.max_all()?.to_scalar::<f32>()
    }

    /// A small residual GDM (ngf 8) at candle's initialisation.
    fn small_residual_gdm(dev: &Device) -> Result<Gdm> {
        Gdm::new(
            crate::nets::testing::residual_gdm_config(8),
            VarBuilder::from_varmap(&VarMap::new(), DType::F32, dev),
        )
    }

    #[test]
    fn shapes_and_gradient_flow() -> Result<()> {
        let dev = Device::Cpu;
        let vars = VarMap::new();
        let cfg = GdmConfig {
            ngf: 8,
            frames: 4,
            num_actions: 6,
            residual: false,
            delta_scale: 2.0,
            delta_shrink: 0.0,
            noise_std: 0.1,
        };
        let g = Gdm::new(cfg, VarBuilder::from_varmap(&vars, DType::F32, &dev))?;
        let x = Tensor::rand(-1f32, 1.0, (2, 4, 84, 84), &dev)?;
        let a = crate::nets::one_hot(&[1, 5], 6, &dev)?;
        let z = Tensor::randn(0f32, 1.0, (2, 1, 84, 84), &dev)?;
        let y = g.forward(&x, &a, &z)?;
        assert_eq!(y.dims(), [2, 1, 84, 84]);
        let range = y.abs()?.max_all()?.to_scalar::<f32>()?;
        assert!(range <= 1.0, "tanh output out of range: {range}");
        assert_grads_reach(&y.sqr()?.mean_all()?, &vars.all_vars())
    }

    /// Encode + decode is the whole net, bit for bit; one encoder pass shared by a
    /// state's children gives what the whole net gives each child (with the same noise
    /// plane) up to the rounding of batched GEMMs, which the whole net shows too between
    /// batch sizes.
    #[test]
    fn a_shared_encoding_decodes_to_the_unsplit_outputs() -> Result<()> {
        let dev = Device::Cpu;
        let g = small_residual_gdm(&dev)?;
        let bits = |t: &Tensor| -> Result<Vec<u32>> {
            Ok(t.flatten_all()?
                .to_vec1::<f32>()?
                .iter()
                .map(|x| x.to_bits())
                .collect())
        };
        let k = 3;
        let x = Tensor::rand(-1f32, 1.0, (2, 4, 84, 84), &dev)?;
        let z = Tensor::randn(0f32, 1.0, (2, 1, 84, 84), &dev)?;
        let a2 = crate::nets::one_hot(&[2, 3], 6, &dev)?;
        assert_eq!(
            bits(&g.forward(&x, &a2, &z)?)?,
            bits(&g.decode(&g.encode(&x, &z)?, &a2)?)?
        );
        let idx = Tensor::from_vec(vec![0u32, 0, 0, 1, 1, 1], 6, &dev)?;
        let acts = crate::nets::one_hot(&[0, 2, 3, 0, 2, 3], 6, &dev)?;
        let (xs, zs) = (x.index_select(&idx, 0)?, z.index_select(&idx, 0)?);
        let whole = g.forward(&xs, &acts, &zs)?;
        let shared = g.decode(&g.encode(&x, &z)?.repeat_each(k)?, &acts)?;
        let tol = 1e-5;
        assert!(
            max_gap(&whole, &shared)? < tol,
            "{}",
            max_gap(&whole, &shared)?
        );
        Ok(())
    }

    /// The children's decoder (skip and action shares computed once per state and once
    /// per action) gives each child what the plain decoder gives it, within the split
    /// sums' rounding; with its biases nonzero, so that a bias added once per block
    /// instead of once per output would show; with the shrink on, as shipped.
    #[test]
    fn children_decode_to_the_plain_decoders_outputs() -> Result<()> {
        let dev = Device::Cpu;
        let vars = VarMap::new();
        let cfg = GdmConfig {
            delta_shrink: 0.5,
            ..crate::nets::testing::residual_gdm_config(8)
        };
        let g = Gdm::new(cfg, VarBuilder::from_varmap(&vars, DType::F32, &dev))?;
        for (name, v) in vars.data().lock().expect("vars").iter() {
            if name.ends_with("bias") && name.starts_with('d') {
                v.set(&Tensor::rand(-0.5f32, 0.5, v.shape(), &dev)?)?;
            }
        }
        let x = Tensor::rand(-1f32, 1.0, (2, 4, 84, 84), &dev)?;
        let z = Tensor::randn(0f32, 1.0, (2, 1, 84, 84), &dev)?;
        let enc = g.encode(&x, &z)?;
        let actions = [0, 2, 3];
        let onehot = crate::nets::one_hot(&[0, 2, 3, 0, 2, 3], 6, &dev)?;
        let plain = g.decode(&enc.repeat_each(actions.len())?, &onehot)?;
        let children = g.decode_children(&enc, &actions)?;
        assert_eq!(children.dims(), [6, 1, 84, 84]);
        let gap = max_gap(&plain, &children)?;
        assert!(gap < 1e-5, "children's decoder off by {gap}");
        // The children differ by action (the test would pass on a net that ignored it).
        let spread = max_gap(&plain.get(0)?, &plain.get(1)?)?;
        assert!(spread > 1e-3, "actions change nothing: {spread}");
        Ok(())
    }

    #[test]
    fn the_action_changes_the_prediction() -> Result<()> {
        let dev = Device::Cpu;
        let g = small_residual_gdm(&dev)?;
        let x = Tensor::rand(-1f32, 1.0, (1, 4, 84, 84), &dev)?;
        let z = Tensor::zeros((1, 1, 84, 84), DType::F32, &dev)?;
        let y0 = g.forward(&x, &crate::nets::one_hot(&[0], 6, &dev)?, &z)?;
        let y1 = g.forward(&x, &crate::nets::one_hot(&[3], 6, &dev)?, &z)?;
        let diff = (y0 - y1)?.abs()?.sum_all()?.to_scalar::<f32>()?;
        assert!(diff > 0.0);
        Ok(())
    }

    /// Soft thresholding: changes under the threshold leave the last frame exactly as it
    /// was, larger ones are shrunk by it, and gradients still reach the net.
    #[test]
    fn delta_shrink_drops_small_changes_and_shrinks_large_ones() -> Result<()> {
        let dev = Device::Cpu;
        let vars = VarMap::new();
        let plain = small_residual_gdm(&dev)?.config();
        let vb = || VarBuilder::from_varmap(&vars, DType::F32, &dev);
        let keep = Gdm::new(plain, vb())?;
        let shrink = Gdm::new(
            GdmConfig {
                delta_shrink: 4.0,
                ..plain
            },
            vb(),
        )?;
        let x = Tensor::rand(-0.5f32, 0.5, (2, 4, 84, 84), &dev)?;
        let z = Tensor::randn(0f32, 1.0, (2, 1, 84, 84), &dev)?;
        let a = crate::nets::one_hot(&[1, 4], 6, &dev)?;
        let flat = |t: &Tensor| t.flatten_all()?.to_vec1::<f32>();
        let last = flat(&x.narrow(1, 3, 1)?)?;
        let y_keep = flat(&keep.forward(&x, &a, &z)?)?;
        let y = shrink.forward(&x, &a, &z)?;
        let y_shrink = flat(&y)?;
        let t = 4.0 * 2.0 / 255.0;
        let (mut dropped, mut shrunk) = (0, 0);
        for ((l, yk), ys) in last.iter().zip(&y_keep).zip(&y_shrink) {
            if yk.abs() >= 1.0 || ys.abs() >= 1.0 {
                continue; // clamped to the pixel range
            }
            let (k, s) = (yk - l, ys - l);
            if k.abs() <= t {
                assert_eq!(s, 0.0, "a change of {k} is dropped");
                dropped += 1;
            } else {
                assert!((s - (k - t * k.signum())).abs() < 1e-5, "{k} → {s}");
                shrunk += 1;
            }
        }
        assert!(
            dropped > 0 && shrunk > 0,
            "{dropped} dropped, {shrunk} shrunk"
        );
        assert_grads_reach(&y.sqr()?.mean_all()?, &vars.all_vars())
    }

    /// The shrink passes the gradient straight through: with every change dropped the
    /// frame is the last one, bit for bit, and the loss still reaches every weight (a
    /// pixel the GDM leaves alone can learn to change).
    #[test]
    fn the_shrink_passes_gradients_to_the_changes_it_drops() -> Result<()> {
        let dev = Device::Cpu;
        let vars = VarMap::new();
        let cfg = GdmConfig {
            delta_shrink: 600.0, // beyond any change the residual's range of 2 can make
            ..small_residual_gdm(&dev)?.config()
        };
        let g = Gdm::new(cfg, VarBuilder::from_varmap(&vars, DType::F32, &dev))?;
        let x = Tensor::rand(-0.5f32, 0.5, (2, 4, 84, 84), &dev)?;
        let z = Tensor::randn(0f32, 1.0, (2, 1, 84, 84), &dev)?;
        let y = g.forward(&x, &crate::nets::one_hot(&[1, 4], 6, &dev)?, &z)?;
        let flat = |t: &Tensor| t.flatten_all()?.to_vec1::<f32>();
        assert_eq!(flat(&y)?, flat(&x.narrow(1, 3, 1)?)?);
        let target = Tensor::rand(-0.5f32, 0.5, (2, 1, 84, 84), &dev)?;
        assert_grads_reach(&(y - target)?.sqr()?.mean_all()?, &vars.all_vars())
    }
}

//! The sum that splits a layer's work between a tree's states and their children.

use crate::conv::with_slice;
use candle_core::{DType, Result, Tensor};

/// Child `(i, j)` of `p` states' `k` children each (state `i`'s child by action `j`,
/// state by state) of a linear layer whose input is split into blocks:
/// `own[i·k + j] (p·k, c, h, w)` (or `own[i] (p, c, h, w)` where that block is the state's,
/// shared by its children) `+ per_state[i] (p, c, h, w) + per_action[j] (k, c, h, w) +
/// bias (c)`, as `(p·k, c, h, w)`, in one pass (candle's broadcast adds of
/// five-dimensional views take one pass each, and a slow one; they are what other devices
/// and dtypes get). No gradient: for inference.
pub fn children_sum(
    p: usize,
    own: &Tensor,
    per_state: Option<&Tensor>,
    per_action: &Tensor,
    bias: Option<&Tensor>,
) -> Result<Tensor> {
    let (k, c, h, w) = per_action.dims4()?;
    let rows = own.dim(0)?;
    if own.dims() != [rows, c, h, w] || (rows != p * k && rows != p) {
        candle_core::bail!(
            "children_sum: own block {:?} is neither {p}·{k} children's nor {p} states' of {:?}",
            own.dims(),
            &per_action.dims()[1..]
        );
    }
    if !crate::conv::handled(own) {
        return broadcast_sum(p, own, per_state, per_action, bias);
    }
    let states = match per_state {
        Some(s) if s.dims() == [p, c, h, w] => s.contiguous()?,
        Some(s) => candle_core::bail!(
            "children_sum: per-state block {:?}, expected {:?}",
            s.dims(),
            [p, c, h, w]
        ),
        None => Tensor::zeros(0, DType::F32, own.device())?,
    };
    let bias = match bias {
        Some(b) => b.flatten_all()?.to_vec1::<f32>()?,
        None => vec![0.0; c],
    };
    if bias.len() != c {
        candle_core::bail!("children_sum: {} biases for {c} channels", bias.len());
    }
    let plane = h * w;
    let row = c * plane;
    let mut out = vec![0.0f32; p * k * row];
    with_slice(&own.contiguous()?, "own block", |o| {
        with_slice(&per_action.contiguous()?, "per-action block", |a| {
            with_slice(&states, "per-state block", |s| {
                for (n, dst) in out.chunks_exact_mut(row).enumerate() {
                    let (i, j) = (n / k, n % k);
                    let mine = &o[if rows == p { i } else { n } * row..][..row];
                    let act = &a[j * row..][..row];
                    let state = (!s.is_empty()).then(|| &s[i * row..][..row]);
                    for (ch, &b) in bias.iter().enumerate() {
                        let r = ch * plane..(ch + 1) * plane;
                        let (d, m, x) = (&mut dst[r.clone()], &mine[r.clone()], &act[r.clone()]);
                        match state {
                            Some(st) => {
                                for (((d, m), s), x) in d.iter_mut().zip(m).zip(&st[r]).zip(x) {
                                    *d = m + s + x + b;
                                }
                            }
                            None => {
                                for ((d, m), x) in d.iter_mut().zip(m).zip(x) {
                                    *d = m + x + b;
                                }
                            }
                        }
                    }
                }
                Ok(())
            })
        })
    })?;
    Tensor::from_vec(out, (p * k, c, h, w), own.device())
}

/// [`children_sum`] by candle's broadcast adds.
fn broadcast_sum(
    p: usize,
    own: &Tensor,
    per_state: Option<&Tensor>,
    per_action: &Tensor,
    bias: Option<&Tensor>,
) -> Result<Tensor> {
    let (k, c, h, w) = per_action.dims4()?;
    let n = own.dim(0)? / p;
    let mut y = own
        .reshape((p, n, c, h, w))?
        .broadcast_add(&per_action.unsqueeze(0)?)?;
    if let Some(s) = per_state {
        y = y.broadcast_add(&s.unsqueeze(1)?)?;
    }
    if let Some(b) = bias {
        y = y.broadcast_add(&b.reshape((1, 1, c, 1, 1))?)?;
    }
    y.reshape((p * k, c, h, w))
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    /// Every child's sum against candle's broadcast adds (and one child by hand), with the
    /// own block per child and per state; a block of neither size is refused.
    #[test]
    fn children_sum_is_the_broadcast_sum() -> Result<()> {
        let dev = Device::Cpu;
        let (p, k, c, h, w) = (3, 2, 4, 5, 6);
        let st = Tensor::randn(0f32, 1.0, (p, c, h, w), &dev)?;
        let act = Tensor::randn(0f32, 1.0, (k, c, h, w), &dev)?;
        let bias = Tensor::randn(0f32, 1.0, c, &dev)?;
        let per_child = Tensor::randn(0f32, 1.0, (p * k, c, h, w), &dev)?;
        let want = broadcast_sum(p, &per_child, Some(&st), &act, Some(&bias))?;
        let got = children_sum(p, &per_child, Some(&st), &act, Some(&bias))?;
        let gap = |a: &Tensor, b: &Tensor| -> Result<f32> {
            (a - b)?.abs()?.max_all()?.to_scalar::<f32>()
        };
        assert!(gap(&want, &got)? < 1e-5);
        let want = broadcast_sum(p, &st, None, &act, None)?;
        assert!(gap(&want, &children_sum(p, &st, None, &act, None)?)? < 1e-6);
        // Child (2, 1) by hand.
        let one = |t: &Tensor, i: usize| t.get(i)?.flatten_all()?.to_vec1::<f32>();
        let (c21, s2, a1) = (one(&got, 5)?, one(&st, 2)?, one(&act, 1)?);
        let (own21, b) = (one(&per_child, 5)?, bias.to_vec1::<f32>()?);
        let plane = h * w;
        for (e, v) in c21.iter().enumerate() {
            let hand = own21[e] + s2[e] + a1[e] + b[e / plane];
            assert!((v - hand).abs() < 1e-5, "element {e}: {v} against {hand}");
        }
        assert!(children_sum(p, &per_child.narrow(0, 0, 4)?, None, &act, None).is_err());
        Ok(())
    }
}

//! candle's backward pass as patched in `third_party/candle-core` (the first gradient of a
//! node is stored, not added to a fresh zero tensor): gradients through the paths the patch
//! changes are the analytic ones, and every stored gradient is contiguous.

use candle_core::{Device, Result, Tensor, Var};

fn var(v: &[f32], shape: &[usize]) -> Result<Var> {
    Var::from_tensor(&Tensor::from_slice(v, shape, &Device::Cpu)?)
}

fn values(t: &Tensor) -> Result<Vec<f32>> {
    t.flatten_all()?.to_vec1()
}

#[test]
fn a_node_used_twice_gets_the_sum_of_its_gradients() -> Result<()> {
    // loss = Σ x² + Σ 3x: x feeds two branches, its gradient is 2x + 3.
    let x = var(&[1.0, -2.0, 0.5, 4.0], &[2, 2])?;
    let loss = (x.sqr()?.sum_all()? + (x.as_tensor() * 3.0)?.sum_all()?)?;
    let g = loss.backward()?;
    let gx = g.get(&x).expect("x has a gradient");
    assert!(gx.is_contiguous());
    assert_eq!(values(gx)?, vec![5.0, -1.0, 4.0, 11.0]);
    Ok(())
}

#[test]
fn cat_and_broadcast_gradients_are_contiguous_slices_and_sums() -> Result<()> {
    // y = cat([x, 2x], 1) · w: dx = w[:, :2] + 2 w[:, 2:], each a strided narrow of dy.
    let x = var(&[1.0, 2.0, 3.0, 4.0], &[2, 2])?;
    let w = Tensor::from_slice(&[1f32, 2., 3., 4., 5., 6., 7., 8.], (2, 4), &Device::Cpu)?;
    let y = Tensor::cat(&[x.as_tensor(), &(x.as_tensor() * 2.0)?], 1)?;
    let g = (y * &w)?.sum_all()?.backward()?;
    let gx = g.get(&x).expect("x has a gradient");
    assert!(gx.is_contiguous());
    assert_eq!(values(gx)?, vec![7.0, 10.0, 19.0, 22.0]);

    // A bias broadcast over 3 rows gets 3 per element; the rows get 1 each.
    let b = var(&[0.5, -0.5], &[1, 2])?;
    let rows = var(&[0.0; 6], &[3, 2])?;
    let g = rows.broadcast_add(&b)?.sum_all()?.backward()?;
    let (gb, gr) = (g.get(&b).expect("b"), g.get(&rows).expect("rows"));
    assert!(gb.is_contiguous() && gr.is_contiguous());
    assert_eq!(values(gb)?, vec![3.0, 3.0]);
    assert_eq!(values(gr)?, vec![1.0; 6]);
    Ok(())
}

#[test]
fn index_select_accumulates_into_a_contiguous_gradient() -> Result<()> {
    // Rows 0, 2, 0 of a 3 × 2 table, each output weighted by its position: row 0 gets
    // 1 + 3 (and 2 + 4 in the second column), row 1 nothing, row 2 the middle weights.
    // The gradient reaching index_select is a strided transpose: the case that needs the
    // stored gradients contiguous.
    let t = var(&[0.0; 6], &[3, 2])?;
    let ids = Tensor::from_slice(&[0u32, 2, 0], 3, &Device::Cpu)?;
    let picked = t.index_select(&ids, 0)?; // 3 × 2
    let w = Tensor::from_slice(&[1f32, 3., 5., 2., 4., 6.], (2, 3), &Device::Cpu)?;
    let g = (picked.t()? * w)?.sum_all()?.backward()?;
    let gt = g.get(&t).expect("t has a gradient");
    assert!(gt.is_contiguous());
    assert_eq!(values(gt)?, vec![1.0 + 5.0, 2.0 + 6.0, 0.0, 0.0, 3.0, 4.0]);
    Ok(())
}

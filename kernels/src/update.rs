//! In-place element-wise updates of candle tensors, for optimisers: one parallel pass over
//! parameter, moments and gradient instead of a dozen temporaries per step (each a fresh
//! multi-megabyte allocation the kernel must zero).

use candle_core::{CpuStorage, InplaceOp1, Layout, Result, Tensor};
use rayon::prelude::*;
use std::cell::RefCell;

/// Runs `f` on the contiguous f32 storage of `t`, in place.
fn with_mut(t: &Tensor, f: impl FnMut(&mut [f32]) -> Result<()>) -> Result<()> {
    struct Op<F>(RefCell<F>);
    impl<F: FnMut(&mut [f32]) -> Result<()>> InplaceOp1 for Op<F> {
        fn name(&self) -> &'static str {
            "gats-update"
        }
        fn cpu_fwd(&self, s: &mut CpuStorage, l: &Layout) -> Result<()> {
            let Some((a, b)) = l.contiguous_offsets() else {
                candle_core::bail!("gats-kernels update: tensor is not contiguous");
            };
            let CpuStorage::F32(data) = s else {
                candle_core::bail!("gats-kernels update: tensor is not f32");
            };
            (self.0.borrow_mut())(&mut data[a..b])
        }
    }
    t.inplace_op1(&Op(RefCell::new(f)))
}

/// Runs `body` compiled for AVX-512 (else AVX2 + FMA) where this CPU has it, so that a loop
/// inlined into it is vectorised 16 (8) lanes wide instead of SSE's 4: an optimiser's
/// square roots and divisions are compute-bound at 4 lanes. The portable build is unchanged.
#[inline(always)]
fn wide<R>(body: impl FnOnce() -> R) -> R {
    #[cfg(target_arch = "x86_64")]
    {
        #[target_feature(enable = "avx512f")]
        unsafe fn avx512<R>(body: impl FnOnce() -> R) -> R {
            body()
        }
        #[target_feature(enable = "avx2,fma")]
        unsafe fn avx2<R>(body: impl FnOnce() -> R) -> R {
            body()
        }
        if std::arch::is_x86_feature_detected!("avx512f") {
            // SAFETY: the CPU was just checked to have the features the function is compiled for.
            return unsafe { avx512(body) };
        }
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
        {
            // SAFETY: as above.
            return unsafe { avx2(body) };
        }
    }
    body()
}

/// `f(param, m, v, grad)` for every element, in place, in parallel. Returns `Ok(false)`
/// (and does nothing) where the fast path does not apply — not f32 on the CPU, or the
/// kernels are switched off — so the caller can fall back to tensor ops.
pub fn update_in_place(
    param: &Tensor,
    m: &Tensor,
    v: &Tensor,
    grad: &Tensor,
    f: impl Fn(&mut f32, &mut f32, &mut f32, f32) + Sync,
) -> Result<bool> {
    let ok = |t: &Tensor| t.device().is_cpu() && t.dtype() == candle_core::DType::F32;
    if !crate::enabled() || ![param, m, v, grad].into_iter().all(ok) {
        return Ok(false);
    }
    let n = param.elem_count();
    if m.elem_count() != n || v.elem_count() != n || grad.elem_count() != n {
        candle_core::bail!("gats-kernels update: parameter, moments and gradient differ in size");
    }
    let grad = grad.contiguous()?;
    let (gs, gl) = grad.storage_and_layout();
    let candle_core::Storage::Cpu(gs) = &*gs else {
        candle_core::bail!("gats-kernels update: gradient is not on the CPU");
    };
    let Some((a, b)) = gl.contiguous_offsets() else {
        candle_core::bail!("gats-kernels update: gradient is not contiguous");
    };
    let g = &gs.as_slice::<f32>()?[a..b];
    const CHUNK: usize = 1 << 14;
    with_mut(param, |p| {
        with_mut(m, |m| {
            with_mut(v, |v| {
                p.par_chunks_mut(CHUNK)
                    .zip(m.par_chunks_mut(CHUNK))
                    .zip(v.par_chunks_mut(CHUNK))
                    .zip(g.par_chunks(CHUNK))
                    .for_each(|(((p, m), v), g)| {
                        wide(
                            #[inline(always)]
                            || {
                                for (((p, m), v), &g) in p.iter_mut().zip(m).zip(v).zip(g) {
                                    f(p, m, v, g);
                                }
                            },
                        )
                    });
                Ok(())
            })
        })
    })?;
    Ok(true)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    #[test]
    fn updates_every_element_in_place() -> Result<()> {
        let dev = Device::Cpu;
        let p = Var::from_tensor(&Tensor::arange(0f32, 40000., &dev)?)?;
        let m = Tensor::zeros(40000, candle_core::DType::F32, &dev)?;
        let v = Tensor::ones(40000, candle_core::DType::F32, &dev)?;
        // A transposed (non-contiguous) gradient is accepted.
        let g = Tensor::ones((200, 200), candle_core::DType::F32, &dev)?
            .t()?
            .flatten_all()?;
        let before = p.as_tensor().clone();
        assert!(update_in_place(&p, &m, &v, &g, |p, m, v, g| {
            *m += g;
            *v *= 3.0;
            *p -= 2.0 * g;
        })?);
        let p1: Vec<f32> = p.as_tensor().to_vec1()?;
        assert_eq!(p1[0], -2.0);
        assert_eq!(p1[39999], 39997.0);
        assert_eq!(m.to_vec1::<f32>()?.iter().sum::<f32>(), 40000.0);
        assert!(v.to_vec1::<f32>()?.iter().all(|&x| x == 3.0));
        // The update is in place: tensors sharing the storage see it.
        assert_eq!(before.to_vec1::<f32>()?[5], 3.0);
        Ok(())
    }
}

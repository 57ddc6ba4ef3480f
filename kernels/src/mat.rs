//! A bounds-checked view over `gemm`'s strided f32 matrix product.

use gemm::Parallelism;

/// A read-only `rows × cols` matrix inside `data`: element (i, j) at `i·rs + j·cs`.
#[derive(Clone, Copy)]
pub struct MatRef<'a> {
    data: &'a [f32],
    rows: usize,
    cols: usize,
    rs: usize,
    cs: usize,
}

impl<'a> MatRef<'a> {
    /// Row-major `rows × cols`.
    pub fn new(data: &'a [f32], rows: usize, cols: usize) -> Self {
        Self::strided(data, rows, cols, cols, 1)
    }

    /// Any strides; panics when an element would fall outside `data` (a bug, never input).
    pub fn strided(data: &'a [f32], rows: usize, cols: usize, rs: usize, cs: usize) -> Self {
        if rows > 0 && cols > 0 {
            assert!(
                (rows - 1) * rs + (cols - 1) * cs < data.len(),
                "matrix out of bounds"
            );
        }
        MatRef {
            data,
            rows,
            cols,
            rs,
            cs,
        }
    }

    /// Rows.
    pub fn rows(&self) -> usize {
        self.rows
    }

    /// Columns.
    pub fn cols(&self) -> usize {
        self.cols
    }

    /// Element (i, j); panics outside the matrix.
    #[inline]
    pub fn at(&self, i: usize, j: usize) -> f32 {
        debug_assert!(i < self.rows && j < self.cols);
        self.data[i * self.rs + j * self.cs]
    }

    /// The backing slice and the row and column strides.
    pub(crate) fn raw(&self) -> (&'a [f32], usize, usize) {
        (self.data, self.rs, self.cs)
    }

    /// The transpose, without moving data.
    pub fn t(self) -> Self {
        MatRef {
            data: self.data,
            rows: self.cols,
            cols: self.rows,
            rs: self.cs,
            cs: self.rs,
        }
    }
}

/// `dst (m × n, row-major) = [dst +] a (m × k) · b (k × n)`: in f32, or with bf16 operands
/// on AMX tiles when the process asked for [`crate::Precision::Bf16`], or int8 ones on
/// AVX-512 VNNI for [`crate::Precision::Int8`], where the product is wide enough
/// ([`crate::amx::worth`], [`crate::vnni::worth`]).
pub fn matmul(dst: &mut [f32], a: MatRef<'_>, b: MatRef<'_>, accumulate: bool, par: Parallelism) {
    let (m, k, n) = (a.rows, a.cols, b.cols);
    match crate::precision() {
        crate::Precision::Bf16 if crate::amx::worth(m, k, n) => {
            return crate::amx::matmul(dst, a, b, accumulate, par)
        }
        crate::Precision::Int8 if crate::vnni::worth(a, b) => {
            return crate::vnni::matmul(dst, a, b, accumulate, par)
        }
        _ => {}
    }
    assert_eq!(b.rows, k, "inner dimensions differ");
    assert_eq!(dst.len(), m * n, "destination has the wrong size");
    if m == 0 || n == 0 {
        return;
    }
    if k == 0 {
        if !accumulate {
            dst.fill(0.0);
        }
        return;
    }
    // SAFETY: every index gemm touches is (i, j) with i < rows, j < cols of a matrix whose
    // extent was checked against its slice above; dst is an exclusive m × n row-major slice.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            1,
            n as isize,
            accumulate,
            a.data.as_ptr(),
            a.cs as isize,
            a.rs as isize,
            b.data.as_ptr(),
            b.cs as isize,
            b.rs as isize,
            1.0,
            1.0,
            false,
            false,
            false,
            par,
        );
    }
}

/// A destination shared by the tasks of one product, each of which writes only its own
/// block of it (the reduced-precision kernels' column and row blocks).
pub(crate) struct SyncPtr(pub(crate) *mut f32);
// SAFETY: the kernels' tasks write disjoint blocks of the destination (see `amx::matmul`,
// `vnni::matmul`).
unsafe impl Sync for SyncPtr {}

/// Lanes `0..n` of a 16-lane mask.
#[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
pub(crate) fn lanes(n: usize) -> u16 {
    if n >= 16 {
        u16::MAX
    } else {
        (1u16 << n) - 1
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn matmul_and_transposed_views() {
        let a = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0]; // 2 × 3
        let b = [1.0, 0.0, 0.0, 1.0, 1.0, 1.0]; // 3 × 2
        let mut d = [0.0; 4];
        matmul(
            &mut d,
            MatRef::new(&a, 2, 3),
            MatRef::new(&b, 3, 2),
            false,
            Parallelism::None,
        );
        assert_eq!(d, [4.0, 5.0, 10.0, 11.0]);
        // aᵀ·aᵀᵀ = aᵀa (3 × 3), then accumulate once more.
        let mut e = [0.0; 9];
        let at = MatRef::new(&a, 2, 3).t();
        matmul(&mut e, at, MatRef::new(&a, 2, 3), false, Parallelism::None);
        assert_eq!(e, [17.0, 22.0, 27.0, 22.0, 29.0, 36.0, 27.0, 36.0, 45.0]);
        matmul(&mut e, at, MatRef::new(&a, 2, 3), true, Parallelism::None);
        assert_eq!(e[0], 34.0);
    }
}

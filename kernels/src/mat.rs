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

/// `dst (m × n, row-major) = [dst +] a (m × k) · b (k × n)`.
pub fn matmul(dst: &mut [f32], a: MatRef<'_>, b: MatRef<'_>, accumulate: bool, par: Parallelism) {
    assert_eq!(dst.len(), a.rows * b.cols, "destination has the wrong size");
    matmul_strided(dst, b.cols, 1, a, b, accumulate, par)
}

/// [`matmul`] into a destination with any strides: element (i, j) at `i·rs + j·cs`.
pub fn matmul_strided(
    dst: &mut [f32],
    rs: usize,
    cs: usize,
    a: MatRef<'_>,
    b: MatRef<'_>,
    accumulate: bool,
    par: Parallelism,
) {
    let (m, k, n) = (a.rows, a.cols, b.cols);
    assert_eq!(b.rows, k, "inner dimensions differ");
    if m > 0 && n > 0 {
        assert!(
            (m - 1) * rs + (n - 1) * cs < dst.len(),
            "destination out of bounds"
        );
    }
    if m == 0 || n == 0 {
        return;
    }
    if k == 0 {
        if !accumulate {
            for i in 0..m {
                for j in 0..n {
                    dst[i * rs + j * cs] = 0.0;
                }
            }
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
            cs as isize,
            rs as isize,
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
#[cfg(test)]
mod tmp_timing {
    use super::*;
    fn med(f: &mut dyn FnMut()) -> f64 {
        let mut ts = vec![];
        for _ in 0..40 {
            let s = std::time::Instant::now();
            f();
            ts.push(s.elapsed().as_secs_f64() * 1e3);
        }
        ts.sort_by(|a, b| a.total_cmp(b));
        ts[20]
    }
    #[test]
    fn tmp_sink_timing() {
        for (kr, m, p) in [(64usize, 24usize, 1764usize), (512, 32, 400), (512, 64, 81)] {
            let w: Vec<f32> = (0..m * kr).map(|i| (i % 7) as f32).collect(); // m x kr
            let g: Vec<f32> = (0..m * p).map(|i| (i % 5) as f32).collect(); // m x p
            let mut wt = vec![0.0; kr * m];
            for i in 0..m {
                for j in 0..kr {
                    wt[j * m + i] = w[i * kr + j];
                }
            }
            let mut c = vec![0.0f32; kr * p];
            let t1 = med(&mut || {
                matmul(
                    &mut c,
                    MatRef::new(&w, m, kr).t(),
                    MatRef::new(&g, m, p),
                    false,
                    Parallelism::None,
                )
            });
            let t2 = med(&mut || {
                matmul_strided(
                    &mut c,
                    1,
                    p,
                    MatRef::new(&g, m, p).t(),
                    MatRef::new(&w, m, kr),
                    false,
                    Parallelism::None,
                )
            });
            let t3 = med(&mut || {
                matmul(
                    &mut c,
                    MatRef::new(&wt, kr, m),
                    MatRef::new(&g, m, p),
                    false,
                    Parallelism::None,
                )
            });
            // weight grad: acc (m x kr) += g (m x p) . cols^T (p x kr)
            let cols: Vec<f32> = (0..kr * p).map(|i| (i % 3) as f32).collect();
            let mut acc = vec![0.0f32; m * kr];
            let t4 = med(&mut || {
                matmul(
                    &mut acc,
                    MatRef::new(&g, m, p),
                    MatRef::new(&cols, kr, p).t(),
                    true,
                    Parallelism::None,
                )
            });
            let t5 = med(&mut || {
                matmul_strided(
                    &mut acc,
                    1,
                    kr,
                    MatRef::new(&cols, kr, p),
                    MatRef::new(&g, m, p).t(),
                    true,
                    Parallelism::None,
                )
            });
            let gf = 2.0 * (kr * m * p) as f64 / 1e6;
            println!("TMP k{kr} m{m} p{p}: sink cur {:.0} tr {:.0} wt {:.0} | wgrad cur {:.0} tr {:.0} GFLOP/s", gf / t1, gf / t2, gf / t3, gf / t4, gf / t5);
        }
    }
}

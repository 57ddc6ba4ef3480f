//! Convolution geometry and the two data movements every conv is built from: `im2col`
//! (image → one row per (channel, ky, kx), one column per output position) and its
//! adjoint `col2im` (scatter-add back).
//!
//! "Image" is always the large side: the input of a conv2d, the output of a
//! conv_transpose2d. "Positions" are the small side's `oh × ow` grid.

thread_local! {
    /// [`Geom::im2col_at`]'s phase buffer, kept between calls.
    static PHASES: std::cell::RefCell<Vec<f32>> = const { std::cell::RefCell::new(Vec::new()) };
}

/// One image row into its `S` phases of `len` (`out`: `S × len`, pre-zeroed past each
/// phase's end): a transpose of `len × S` blocks, which a constant `S` lets the compiler
/// turn into shuffles.
fn split_row<const S: usize>(row: &[f32], out: &mut [f32], len: usize) {
    split_row_to::<S>(row, out, len);
}

/// [`split_row`] with phase `r` written at `out[r · stride..]`.
fn split_row_to<const S: usize>(row: &[f32], out: &mut [f32], stride: usize) {
    let full = row.len() / S;
    for (j, ch) in row.chunks_exact(S).enumerate() {
        for r in 0..S {
            out[r * stride + j] = ch[r];
        }
    }
    for (r, &v) in row[full * S..].iter().enumerate() {
        out[r * stride + full] = v;
    }
}

/// A conv whose kernel is a multiple of its stride `s`, seen as a stride-1 conv over the
/// space-to-depth image: the padded `c × hp × wp` image becomes `k2 = c·s²` channels of
/// `h2 × w2` (`h2 = ⌈hp/s⌉`), channel `(ci·s + ry)·s + rx` holding the pixels
/// `(y2·s + ry, x2·s + rx)`, and the `kh × kw` kernel becomes `th × tw` taps of `k2` inputs
/// each (tap `(ty, tx)`, input `kk` ↔ kernel element `(ty·s + ry, tx·s + rx)`). Output
/// `(oy, ox)` is then `Σ_taps W_tap · s2d[:, oy + ty, ox + tx]`: for every tap one GEMM
/// against the s2d image read at an offset, with no column matrix.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) struct Taps {
    pub k2: usize,
    pub h2: usize,
    pub w2: usize,
    pub th: usize,
    pub tw: usize,
}

impl Taps {
    pub fn plane(&self) -> usize {
        self.h2 * self.w2
    }

    /// Elements of a space-to-depth buffer: the image and `tw` zeros of slack, which the
    /// last tap's wide read runs into.
    pub fn len(&self) -> usize {
        self.k2 * self.plane() + self.tw
    }
}

/// One image of `c × h × w` seen through a `kh × kw` window with stride and zero padding,
/// giving `oh × ow` window positions.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Geom {
    pub c: usize,
    pub h: usize,
    pub w: usize,
    pub kh: usize,
    pub kw: usize,
    pub stride: usize,
    pub pad: usize,
    pub oh: usize,
    pub ow: usize,
}

impl Geom {
    /// Rows of the column matrix: `c · kh · kw`.
    pub fn rows(&self) -> usize {
        self.c * self.kh * self.kw
    }

    /// Columns of the column matrix: `oh · ow`.
    pub fn positions(&self) -> usize {
        self.oh * self.ow
    }

    /// Elements of one image.
    pub fn image(&self) -> usize {
        self.c * self.h * self.w
    }

    /// The space-to-depth form of this conv ([`Taps`]), where the kernel is a multiple of
    /// the stride.
    pub(crate) fn taps(&self) -> Option<Taps> {
        let s = self.stride;
        if s == 0 || (self.kh / s) * s != self.kh || (self.kw / s) * s != self.kw {
            return None;
        }
        Some(Taps {
            k2: self.c * s * s,
            h2: (self.h + 2 * self.pad).div_ceil(s),
            w2: (self.w + 2 * self.pad).div_ceil(s),
            th: self.kh / s,
            tw: self.kw / s,
        })
    }

    /// Writes the space-to-depth image of `img` (see [`Taps`]) into `out` (`t.len()`
    /// elements, padding and slack zeroed).
    pub(crate) fn space_to_depth(&self, t: &Taps, img: &[f32], out: &mut [f32]) {
        debug_assert_eq!(img.len(), self.image());
        let out = &mut out[..t.len()];
        // Every row of every plane is written below unless zero rows pad the image (above,
        // below, or up to a multiple of the stride); columns always are (each row is split
        // from a zero-padded copy). So only then does the whole buffer need zeroing first,
        // else just the slack: at the DQN's first conv and batch 36 that is 4 MB of
        // memset saved per forward.
        if self.pad == 0 && self.h.is_multiple_of(self.stride.max(1)) {
            out[t.k2 * t.plane()..].fill(0.0);
        } else {
            out.fill(0.0);
        }
        match self.stride {
            1 => self.s2d_rows(t, img, out, |row, dst, _| dst.copy_from_slice(row)),
            2 => self.s2d_rows(t, img, out, split_row_to::<2>),
            4 => self.s2d_rows(t, img, out, split_row_to::<4>),
            s => self.s2d_rows(t, img, out, |row, dst, plane| {
                for (x, &v) in row.iter().enumerate() {
                    dst[(x % s) * plane + x / s] = v;
                }
            }),
        }
    }

    /// Each zero-padded image row (`w2 · s` long) split into its `s` phases by
    /// `split(row, dst, plane)`, phase `r` to `dst[r · plane..]`.
    fn s2d_rows(
        &self,
        t: &Taps,
        img: &[f32],
        out: &mut [f32],
        split: impl Fn(&[f32], &mut [f32], usize),
    ) {
        let (s, plane, pad) = (self.stride, t.plane(), self.pad);
        let mut padded = vec![0.0f32; t.w2 * s];
        for (ci, chan) in img.chunks_exact(self.h * self.w).enumerate() {
            for (y, row) in chan.chunks_exact(self.w).enumerate() {
                let yp = y + pad;
                let base = (ci * s + yp % s) * s * plane + (yp / s) * t.w2;
                padded[pad..pad + self.w].copy_from_slice(row);
                let end = base + (s - 1) * plane + t.w2;
                split(&padded[..], &mut out[base..end], plane);
            }
        }
    }

    /// The positions `o` in `0..n_out` whose tap `k` lands inside `0..n_in`
    /// (`0 ≤ o·stride + k − pad < n_in`), as a half-open range.
    fn span(&self, k: usize, n_out: usize, n_in: usize) -> (usize, usize) {
        let s = self.stride;
        let lo = if self.pad > k {
            (self.pad - k).div_ceil(s)
        } else {
            0
        };
        let hi = if n_in + self.pad > k {
            (n_in + self.pad - k).div_ceil(s)
        } else {
            0
        };
        let lo = lo.min(n_out);
        (lo, hi.clamp(lo, n_out))
    }

    /// Writes the column matrix (`rows × positions`, row-major) of `img`.
    ///
    /// For strided convs each image row is first split into its `stride` phases (elements
    /// `r, r + s, r + 2s, …`), so that every tap is a contiguous copy instead of a strided
    /// gather; at stride 1 that split is the image itself.
    pub fn im2col(&self, img: &[f32], cols: &mut [f32]) {
        self.im2col_at(img, cols, self.positions(), 0);
    }

    /// [`Geom::im2col`] into columns `off..off + positions` of a wider row-major matrix
    /// with rows of `ld` elements (several images side by side, one GEMM for all).
    pub fn im2col_at(&self, img: &[f32], cols: &mut [f32], ld: usize, off: usize) {
        debug_assert!(off + self.positions() <= ld);
        PHASES.with(|buf| {
            let mut buf = buf.borrow_mut();
            let ph = self.phases(img, &mut buf);
            self.im2col_phased(ph, cols, ld, off);
        });
    }

    /// `img` with each row split into its `stride` phases (elements `r, r + s, r + 2s, …`,
    /// each phase `w.div_ceil(s)` long, zero-padded), so that every tap of a strided conv
    /// is a contiguous copy instead of a strided gather: written into `buf`, or at
    /// stride 1 the image itself.
    fn phases<'a>(&self, img: &'a [f32], buf: &'a mut Vec<f32>) -> &'a [f32] {
        debug_assert_eq!(img.len(), self.image());
        let (s, w) = (self.stride, self.w);
        if s == 1 || w == 0 {
            return img;
        }
        let len = w.div_ceil(s);
        buf.clear();
        buf.resize(self.c * self.h * s * len, 0.0);
        // phased[((c · h + iy) · s + r) · len + j] = img[c, iy, j · s + r]
        for (row, out) in img.chunks_exact(w).zip(buf.chunks_exact_mut(s * len)) {
            match s {
                2 => split_row::<2>(row, out, len),
                4 => split_row::<4>(row, out, len),
                _ => {
                    for (x, &v) in row.iter().enumerate() {
                        out[(x % s) * len + x / s] = v;
                    }
                }
            }
        }
        buf
    }

    /// [`Geom::im2col_at`] from the image's [`Geom::phases`].
    fn im2col_phased(&self, phased: &[f32], cols: &mut [f32], ld: usize, off: usize) {
        let (s, p) = (self.stride, self.positions());
        let len = self.w.div_ceil(s);
        debug_assert!(self.rows() == 0 || cols.len() >= (self.rows() - 1) * ld + off + p);
        for c in 0..self.c {
            for ky in 0..self.kh {
                let (oy0, oy1) = self.span(ky, self.oh, self.h);
                for kx in 0..self.kw {
                    let (ox0, ox1) = self.span(kx, self.ow, self.w);
                    let row = ((c * self.kh + ky) * self.kw + kx) * ld + off;
                    let dst = &mut cols[row..row + p];
                    for oy in 0..self.oh {
                        let d = &mut dst[oy * self.ow..(oy + 1) * self.ow];
                        if oy < oy0 || oy >= oy1 || ox0 >= ox1 {
                            d.fill(0.0);
                            continue;
                        }
                        let iy = oy * s + ky - self.pad;
                        let ix0 = ox0 * s + kx - self.pad;
                        let base = ((c * self.h + iy) * s + ix0 % s) * len + ix0 / s;
                        d[..ox0].fill(0.0);
                        d[ox1..].fill(0.0);
                        d[ox0..ox1].copy_from_slice(&phased[base..base + (ox1 - ox0)]);
                    }
                }
            }
        }
    }

    /// Adds the column matrix `cols` back onto `img` (the adjoint of [`Geom::im2col`]);
    /// `img` is overwritten, not accumulated into.
    pub fn col2im(&self, cols: &[f32], img: &mut [f32]) {
        self.col2im_at(cols, self.positions(), 0, img);
    }

    /// [`Geom::col2im`] from columns `off..off + positions` of a matrix with rows of `ld`.
    pub fn col2im_at(&self, cols: &[f32], ld: usize, off: usize, img: &mut [f32]) {
        let p = self.positions();
        debug_assert_eq!(img.len(), self.image());
        debug_assert!(off + p <= ld && cols.len() >= (self.rows() - 1) * ld + off + p);
        img.fill(0.0);
        for c in 0..self.c {
            let plane = &mut img[c * self.h * self.w..(c + 1) * self.h * self.w];
            for ky in 0..self.kh {
                let (oy0, oy1) = self.span(ky, self.oh, self.h);
                for kx in 0..self.kw {
                    let (ox0, ox1) = self.span(kx, self.ow, self.w);
                    if ox0 >= ox1 {
                        continue;
                    }
                    let row = ((c * self.kh + ky) * self.kw + kx) * ld + off;
                    let src = &cols[row..row + p];
                    for oy in oy0..oy1 {
                        let s = &src[oy * self.ow + ox0..oy * self.ow + ox1];
                        let iy = oy * self.stride + ky - self.pad;
                        let ix0 = ox0 * self.stride + kx - self.pad;
                        let d = &mut plane[iy * self.w..(iy + 1) * self.w];
                        if self.stride == 1 {
                            for (v, x) in d[ix0..ix0 + s.len()].iter_mut().zip(s) {
                                *v += x;
                            }
                        } else {
                            for (j, x) in s.iter().enumerate() {
                                d[ix0 + j * self.stride] += x;
                            }
                        }
                    }
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn naive_im2col(g: &Geom, img: &[f32]) -> Vec<f32> {
        let mut out = vec![0.0; g.rows() * g.positions()];
        for c in 0..g.c {
            for ky in 0..g.kh {
                for kx in 0..g.kw {
                    for oy in 0..g.oh {
                        for ox in 0..g.ow {
                            let iy = (oy * g.stride + ky) as isize - g.pad as isize;
                            let ix = (ox * g.stride + kx) as isize - g.pad as isize;
                            let row = (c * g.kh + ky) * g.kw + kx;
                            if iy >= 0 && ix >= 0 && (iy as usize) < g.h && (ix as usize) < g.w {
                                out[row * g.positions() + oy * g.ow + ox] =
                                    img[(c * g.h + iy as usize) * g.w + ix as usize];
                            }
                        }
                    }
                }
            }
        }
        out
    }

    fn geoms() -> Vec<Geom> {
        let mut v = Vec::new();
        for (h, w) in [(7, 5), (8, 8), (1, 3)] {
            for k in [1, 2, 3, 4] {
                for stride in [1, 2, 3] {
                    for pad in [0, 1, 2] {
                        if h + 2 * pad < k || w + 2 * pad < k {
                            continue;
                        }
                        let oh = (h + 2 * pad - k) / stride + 1;
                        let ow = (w + 2 * pad - k) / stride + 1;
                        v.push(Geom {
                            c: 2,
                            h,
                            w,
                            kh: k,
                            kw: k,
                            stride,
                            pad,
                            oh,
                            ow,
                        });
                    }
                }
            }
        }
        v
    }

    #[test]
    fn im2col_matches_the_definition() {
        for g in geoms() {
            let img: Vec<f32> = (0..g.image()).map(|i| i as f32 + 1.0).collect();
            let mut cols = vec![f32::NAN; g.rows() * g.positions()];
            g.im2col(&img, &mut cols);
            assert_eq!(cols, naive_im2col(&g, &img), "{g:?}");
        }
    }

    #[test]
    fn images_side_by_side_fill_and_read_their_own_columns() {
        // Two images in one matrix with rows of 2·P: each lands in its own half, and
        // col2im_at reads back exactly what col2im reads from that image's own matrix.
        for g in geoms() {
            let p = g.positions();
            let a: Vec<f32> = (0..g.image()).map(|i| i as f32 + 1.0).collect();
            let b: Vec<f32> = (0..g.image()).map(|i| -(i as f32) - 1.0).collect();
            let mut wide = vec![f32::NAN; g.rows() * 2 * p];
            g.im2col_at(&a, &mut wide, 2 * p, 0);
            g.im2col_at(&b, &mut wide, 2 * p, p);
            let (mut ca, mut cb) = (vec![0.0; g.rows() * p], vec![0.0; g.rows() * p]);
            g.im2col(&a, &mut ca);
            g.im2col(&b, &mut cb);
            for r in 0..g.rows() {
                assert_eq!(
                    wide[r * 2 * p..r * 2 * p + p],
                    ca[r * p..(r + 1) * p],
                    "{g:?}"
                );
                assert_eq!(wide[r * 2 * p + p..(r + 1) * 2 * p], cb[r * p..(r + 1) * p]);
            }
            let (mut back, mut want) = (vec![0.0; g.image()], vec![0.0; g.image()]);
            g.col2im_at(&wide, 2 * p, p, &mut back);
            g.col2im(&cb, &mut want);
            assert_eq!(back, want, "{g:?}");
        }
    }

    #[test]
    fn col2im_is_the_adjoint_of_im2col() {
        // <im2col(x), y> == <x, col2im(y)> for all x, y.
        for g in geoms() {
            let x: Vec<f32> = (0..g.image()).map(|i| ((i * 7) % 11) as f32).collect();
            let y: Vec<f32> = (0..g.rows() * g.positions())
                .map(|i| ((i * 5) % 13) as f32)
                .collect();
            let mut cx = vec![0.0; y.len()];
            g.im2col(&x, &mut cx);
            let mut iy = vec![f32::NAN; x.len()];
            g.col2im(&y, &mut iy);
            let lhs: f32 = cx.iter().zip(&y).map(|(a, b)| a * b).sum();
            let rhs: f32 = x.iter().zip(&iy).map(|(a, b)| a * b).sum();
            assert_eq!(lhs, rhs, "{g:?}");
        }
    }
}

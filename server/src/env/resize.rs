//! Area-interpolated downscaling, bit-identical to OpenCV's `cv2.resize(...,
//! interpolation=cv2.INTER_AREA)` for uint8 single-channel images at non-integer
//! scales, which is what Gymnasium's `AtariPreprocessing` calls (210×160 → 84×84).
//! Same weight tables, same f32 accumulation order, same round-half-to-even.

/// One weight: destination index `di` takes `alpha` of source index `si`.
#[derive(Debug, Clone, Copy)]
struct Tap {
    di: usize,
    si: usize,
    alpha: f32,
}

/// OpenCV's `computeResizeAreaTab` for one axis.
fn area_taps(ssize: usize, dsize: usize) -> Vec<Tap> {
    let scale = ssize as f64 / dsize as f64;
    let mut taps = Vec::with_capacity(ssize * 2);
    for dx in 0..dsize {
        let fsx1 = dx as f64 * scale;
        let fsx2 = fsx1 + scale;
        let cell_width = scale.min(ssize as f64 - fsx1);
        let mut sx1 = fsx1.ceil() as usize;
        let sx2 = (fsx2.floor() as usize).min(ssize - 1);
        sx1 = sx1.min(sx2);
        if sx1 as f64 - fsx1 > 1e-3 {
            taps.push(Tap {
                di: dx,
                si: sx1 - 1,
                alpha: ((sx1 as f64 - fsx1) / cell_width) as f32,
            });
        }
        for sx in sx1..sx2 {
            taps.push(Tap {
                di: dx,
                si: sx,
                alpha: (1.0 / cell_width) as f32,
            });
        }
        if fsx2 - sx2 as f64 > 1e-3 {
            let w = (fsx2 - sx2 as f64).min(1.0).min(cell_width);
            taps.push(Tap {
                di: dx,
                si: sx2,
                alpha: (w / cell_width) as f32,
            });
        }
    }
    taps
}

/// A precomputed area resize from `src_h×src_w` to `dst_h×dst_w`.
///
/// OpenCV accumulates, per destination pixel, the horizontal taps of each source row in
/// tap order, then the rows in tap order. We keep exactly that order of f32 operations
/// but lay the horizontal taps out as a fixed number per column (padding with weight 0,
/// which adds an exact 0.0 to a non-negative sum) and compute each source row's
/// horizontal pass once, even where two destination rows share it.
#[derive(Debug, Clone)]
pub struct AreaResize {
    src_h: usize,
    src_w: usize,
    dst_h: usize,
    dst_w: usize,
    /// Horizontal taps per destination column.
    xk: usize,
    /// Source column and weight of tap `t` of column `d` at `d * xk + t`.
    xs: Vec<usize>,
    xa: Vec<f32>,
    /// Per destination row, its (source row, weight) taps in order.
    rows: Vec<Vec<(usize, f32)>>,
}

impl AreaResize {
    /// Builds the tables. Downscaling only (as the Atari pipeline needs).
    pub fn new(src_h: usize, src_w: usize, dst_h: usize, dst_w: usize) -> Self {
        assert!(
            dst_h > 0 && dst_w > 0 && dst_h <= src_h && dst_w <= src_w,
            "area resize downscales only"
        );
        let xtaps = area_taps(src_w, dst_w);
        let mut per_col = vec![Vec::new(); dst_w];
        for t in &xtaps {
            per_col[t.di].push((t.si, t.alpha));
        }
        let xk = per_col.iter().map(Vec::len).max().unwrap_or(1);
        let (mut xs, mut xa) = (
            Vec::with_capacity(dst_w * xk),
            Vec::with_capacity(dst_w * xk),
        );
        for col in &per_col {
            for t in 0..xk {
                let (si, a) = col.get(t).copied().unwrap_or((col[0].0, 0.0));
                assert!(si < src_w);
                xs.push(si);
                xa.push(a);
            }
        }
        let mut rows = vec![Vec::new(); dst_h];
        for t in area_taps(src_h, dst_h) {
            rows[t.di].push((t.si, t.alpha));
        }
        AreaResize {
            src_h,
            src_w,
            dst_h,
            dst_w,
            xk,
            xs,
            xa,
            rows,
        }
    }

    /// Resizes `src` (row-major `src_h×src_w`) into `dst` (`dst_h×dst_w`).
    pub fn apply(&self, src: &[u8], dst: &mut [u8]) {
        self.apply_reusing(src, dst, None);
    }

    /// [`AreaResize::apply`], but where `prev` is `(an earlier source, its result)`, each
    /// destination row whose source rows are all unchanged is copied from that result.
    fn apply_reusing(&self, src: &[u8], dst: &mut [u8], prev: Option<(&[u8], &[u8])>) {
        assert_eq!(src.len(), self.src_h * self.src_w, "source size");
        assert_eq!(dst.len(), self.dst_h * self.dst_w, "destination size");
        let (w, sw) = (self.dst_w, self.src_w);
        fn row(img: &[u8], si: usize, sw: usize) -> &[u8] {
            &img[si * sw..(si + 1) * sw]
        }
        let mut xbuf = vec![0f32; w];
        let mut sum = vec![0f32; w];
        let mut cached = usize::MAX;
        for (y, (taps, out)) in self.rows.iter().zip(dst.chunks_exact_mut(w)).enumerate() {
            if let Some((ps, pd)) = prev {
                if taps
                    .iter()
                    .all(|&(si, _)| row(src, si, sw) == row(ps, si, sw))
                {
                    out.copy_from_slice(&pd[y * w..(y + 1) * w]);
                    continue;
                }
            }
            for (k, &(si, beta)) in taps.iter().enumerate() {
                if si != cached {
                    self.horizontal(row(src, si, sw), &mut xbuf);
                    cached = si;
                }
                if k == 0 {
                    for (s, &b) in sum.iter_mut().zip(&xbuf) {
                        *s = beta * b;
                    }
                } else {
                    for (s, &b) in sum.iter_mut().zip(&xbuf) {
                        *s += beta * b;
                    }
                }
            }
            for (o, &s) in out.iter_mut().zip(&sum) {
                *o = saturate_u8(s);
            }
        }
    }

    fn horizontal(&self, row: &[u8], out: &mut [f32]) {
        assert_eq!(row.len(), self.src_w);
        // A compile-time tap count lets the compiler unroll the inner loop; 2 or 3 taps
        // cover every downscale by less than 2× (160 → 84 is 1.9×).
        match self.xk {
            1 => horizontal_k::<1>(&self.xs, &self.xa, row, out),
            2 => horizontal_k::<2>(&self.xs, &self.xa, row, out),
            3 => horizontal_k::<3>(&self.xs, &self.xa, row, out),
            4 => horizontal_k::<4>(&self.xs, &self.xa, row, out),
            k => {
                for ((o, xs), xa) in out
                    .iter_mut()
                    .zip(self.xs.chunks_exact(k))
                    .zip(self.xa.chunks_exact(k))
                {
                    *o = xs
                        .iter()
                        .zip(xa)
                        .fold(0f32, |acc, (&s, &a)| acc + row[s] as f32 * a);
                }
            }
        }
    }
}

/// An [`AreaResize`] that keeps its last source and result and recomputes only the
/// destination rows whose source rows changed: between two Atari frames most rows do not
/// (in Pong, the ball's and the paddles' rows), so a step's resize is mostly row compares
/// and copies. Checked by content, not by who called: any source gives exactly
/// [`AreaResize::apply`]'s result, whatever came before it.
#[derive(Debug, Clone)]
pub struct RowCachedResize {
    resize: AreaResize,
    /// The last source and its result; empty before the first.
    src: Vec<u8>,
    dst: Vec<u8>,
}

impl RowCachedResize {
    pub fn new(resize: AreaResize) -> Self {
        RowCachedResize {
            resize,
            src: Vec::new(),
            dst: Vec::new(),
        }
    }

    /// [`AreaResize::apply`], reusing the rows the last call's source shares with `src`.
    pub fn apply(&mut self, src: &[u8], dst: &mut [u8]) {
        let prev = (!self.src.is_empty()).then_some((&self.src[..], &self.dst[..]));
        self.resize.apply_reusing(src, dst, prev);
        self.src.clear();
        self.src.extend_from_slice(src);
        self.dst.clear();
        self.dst.extend_from_slice(dst);
    }
}

fn horizontal_k<const K: usize>(xs: &[usize], xa: &[f32], row: &[u8], out: &mut [f32]) {
    for ((o, s), a) in out
        .iter_mut()
        .zip(xs.chunks_exact(K))
        .zip(xa.chunks_exact(K))
    {
        let mut acc = 0f32;
        for t in 0..K {
            acc += row[s[t]] as f32 * a[t];
        }
        *o = acc;
    }
}

/// OpenCV's `saturate_cast<uchar>(float)`: round half to even, then clamp (the same as
/// clamping first). Adding and taking away 2^23 rounds a float in [0, 2^22) to an integer
/// half to even in the default rounding mode: `round_ties_even` is a call to `rintf` on
/// x86-64's baseline (no SSE4.1 `roundss`), 1.5 % of a served real vector env's CPU.
fn saturate_u8(v: f32) -> u8 {
    const TWO_POW_23: f32 = 8_388_608.0;
    ((v.clamp(0.0, 255.0) + TWO_POW_23) - TWO_POW_23) as u8
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn constant_image_stays_constant() {
        let r = AreaResize::new(210, 160, 84, 84);
        for v in [0u8, 1, 87, 255] {
            let src = vec![v; 210 * 160];
            let mut dst = vec![0; 84 * 84];
            r.apply(&src, &mut dst);
            assert!(dst.iter().all(|&d| d == v), "constant {v} changed");
        }
    }

    #[test]
    fn output_pixel_is_the_area_mean_of_its_cell() {
        // 160 columns → 84 is s = 1.905 source columns per output column. A bright
        // band over source columns [0, 20) fills output columns 0..=9 entirely,
        // half of column 10 (it spans [19.05, 20.95)), and nothing beyond.
        let mut src = vec![0u8; 210 * 160];
        for y in 0..210 {
            for x in 0..20 {
                src[y * 160 + x] = 255;
            }
        }
        let r = AreaResize::new(210, 160, 84, 84);
        let mut dst = vec![0; 84 * 84];
        r.apply(&src, &mut dst);
        for y in 0..84 {
            assert_eq!(dst[y * 84], 255);
            assert_eq!(dst[y * 84 + 40], 0);
            let s = 160.0f64 / 84.0;
            let expect = 255.0 * (20.0 - 10.0 * s) / s;
            assert!(
                (dst[y * 84 + 10] as f64 - expect).abs() <= 1.0,
                "{} vs {expect}",
                dst[y * 84 + 10]
            );
        }
    }

    #[test]
    fn the_row_cache_gives_the_full_resize_of_every_frame() {
        // Frames that change a few rows at a time (a moving block), then wholly (a new
        // frame unrelated to the last), then not at all: each must come out exactly as a
        // fresh resize of it, the rows copied from the last result included.
        let full = AreaResize::new(210, 160, 84, 84);
        let mut cached = RowCachedResize::new(full.clone());
        let mut frames = Vec::new();
        for t in 0..40usize {
            let mut f = vec![87u8; 210 * 160];
            for y in (3 * t)..(3 * t + 7) {
                for x in (t * 2)..(t * 2 + 5) {
                    f[y * 160 + x] = 236;
                }
            }
            frames.push(f);
        }
        let mut x: u32 = 12345;
        frames.push(
            (0..210 * 160)
                .map(|_| {
                    x = x.wrapping_mul(1_103_515_245).wrapping_add(12345);
                    (x >> 24) as u8
                })
                .collect(),
        );
        frames.push(frames[frames.len() - 1].clone());
        frames.push(frames[5].clone());
        for (i, f) in frames.iter().enumerate() {
            let (mut a, mut b) = (vec![0; 84 * 84], vec![1; 84 * 84]);
            full.apply(f, &mut a);
            cached.apply(f, &mut b);
            assert_eq!(a, b, "frame {i}");
        }
    }

    #[test]
    fn rounding_is_half_to_even_like_opencv() {
        assert_eq!(saturate_u8(2.5), 2);
        assert_eq!(saturate_u8(3.5), 4);
        assert_eq!(saturate_u8(-3.0), 0);
        assert_eq!(saturate_u8(300.0), 255);
        assert_eq!(saturate_u8(255.4), 255);
        assert_eq!(saturate_u8(-0.4), 0);
        // Every half and its neighbours in range, against the library's rounding.
        for i in 0..=510 {
            for v in [i as f32 / 2.0, i as f32 / 2.0 - 1e-3, i as f32 / 2.0 + 1e-3] {
                let expect = v.round_ties_even().clamp(0.0, 255.0) as u8;
                assert_eq!(saturate_u8(v), expect, "{v}");
            }
        }
    }
}

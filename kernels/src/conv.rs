//! conv2d and conv_transpose2d as candle custom ops, forward and backward.
//!
//! Both are built from three primitives over a [`Geom`] and a weight matrix `W (m × rows)`:
//! - `lift`: `out[n] = W · im2col(img[n])` (conv forward, conv-transpose input-gradient);
//! - `sink`: `img[n] = col2im(Wᵀ · g[n])` (conv input-gradient, conv-transpose forward);
//! - `weight_grad`: `Σₙ g[n] · im2col(img[n])ᵀ` (the weight gradient of both).
//!
//! Work is split over the batch when it has at least one image per thread (each thread
//! with its own column buffer and single-threaded GEMM), otherwise the GEMM itself runs
//! on every thread.

use crate::geom::{Geom, Taps};
use crate::mat::{matmul, MatRef};
use candle_core::{CpuStorage, CustomOp2, CustomOp3, Layout, Result, Shape, Tensor};
use gemm::Parallelism;
use rayon::prelude::*;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Prim {
    Lift,
    Sink,
    WeightGrad,
}

pub(crate) fn threads() -> usize {
    rayon::current_num_threads().max(1)
}

pub(crate) fn gemm_par(t: usize) -> Parallelism {
    if t > 1 {
        Parallelism::Rayon(t)
    } else {
        Parallelism::None
    }
}

/// Small images are put side by side until one GEMM has at least this many columns:
/// below that, gemm's packing and dispatch cost more than the product (the DQN's 9×9 and
/// 7×7 layers, the U-Net's bottleneck).
const MIN_COLS: usize = 1024;

/// Images per GEMM for `p` positions each: enough for [`MIN_COLS`] columns, and when the
/// batch is split over the threads, a number of groups that the threads share evenly
/// (36 images of 81 positions: 4 groups of 9, not 13 + 13 + 10 on two threads).
fn group(p: usize, b: usize, t: usize) -> usize {
    let want = MIN_COLS.div_ceil(p.max(1)).clamp(1, b.max(1));
    let mut groups = b.div_ceil(want);
    if split(b, t) {
        groups = groups.div_ceil(t) * t;
    }
    b.div_ceil(groups.max(1)).max(1)
}

/// Whether the batch is split over the threads (else each GEMM uses all of them).
fn split(b: usize, t: usize) -> bool {
    b >= t && t > 1
}

/// Per-thread buffers: the (grouped) column matrix and a gathered `m × group·P` matrix.
/// Both are at least as long as asked and hold stale values: every use writes the part it
/// reads first (im2col writes every element of its slab, GEMMs into them do not
/// accumulate).
#[derive(Default)]
struct Scratch {
    cols: Vec<f32>,
    tmp: Vec<f32>,
}

thread_local! {
    /// Buffers kept between calls, so that a conv does not allocate and zero megabytes of
    /// scratch per group. Taken out while in use (a thread that steals another conv's job
    /// inside a GEMM simply finds none and makes its own).
    static POOL: std::cell::RefCell<Vec<Scratch>> = const { std::cell::RefCell::new(Vec::new()) };
}

/// A [`Scratch`] from this thread's pool, returned to it when dropped.
struct Pooled(Option<Scratch>);

impl Pooled {
    /// Buffers for groups of `gs` images of `p` positions, `k` rows and `m` channels:
    /// the column matrix, and (when images are grouped) the gathered `m × gs·p` one.
    fn for_groups(k: usize, m: usize, p: usize, gs: usize) -> Pooled {
        Pooled::take(k * gs * p, if gs > 1 { m * gs * p } else { 0 })
    }

    fn take(cols: usize, tmp: usize) -> Pooled {
        let mut s = POOL.with(|p| p.borrow_mut().pop()).unwrap_or_default();
        if s.cols.len() < cols {
            s.cols.resize(cols, 0.0);
        }
        if s.tmp.len() < tmp {
            s.tmp.resize(tmp, 0.0);
        }
        Pooled(Some(s))
    }
}

impl std::ops::Deref for Pooled {
    type Target = Scratch;
    fn deref(&self) -> &Scratch {
        self.0.as_ref().expect("present until dropped")
    }
}

impl std::ops::DerefMut for Pooled {
    fn deref_mut(&mut self) -> &mut Scratch {
        self.0.as_mut().expect("present until dropped")
    }
}

impl Drop for Pooled {
    fn drop(&mut self) {
        if let Some(s) = self.0.take() {
            POOL.with(|p| {
                let mut p = p.borrow_mut();
                if p.len() < 2 {
                    p.push(s);
                }
            });
        }
    }
}

/// Runs `f(scratch, first image, out chunk, parallelism)` for each group of `gs` images,
/// whose outputs are consecutive `per`-element chunks of `out`: in parallel over groups
/// with single-threaded GEMMs when the batch covers the threads, else one group at a time
/// with the GEMM on every thread.
fn each_group(
    out: &mut [f32],
    per: usize,
    gs: usize,
    scratch: impl Fn() -> Pooled + Sync,
    f: impl Fn(&mut Scratch, usize, &mut [f32], Parallelism) + Sync,
) {
    let t = threads();
    let b = out.len() / per;
    if split(b, t) {
        out.par_chunks_mut(gs * per)
            .enumerate()
            .for_each_init(&scratch, |s, (i, o)| f(s, i * gs, o, Parallelism::None));
    } else {
        let mut s = scratch();
        let s = &mut *s;
        for (i, o) in out.chunks_mut(gs * per).enumerate() {
            f(s, i * gs, o, gemm_par(t));
        }
    }
}

/// Copies images `n0..n0 + gn` of `x (b × m × P)` side by side into `dst (m × gn·P)`.
fn gather(x: &[f32], m: usize, p: usize, n0: usize, gn: usize, dst: &mut [f32]) {
    let ld = gn * p;
    for i in 0..gn {
        let img = &x[(n0 + i) * m * p..(n0 + i + 1) * m * p];
        for (mi, src) in img.chunks(p).enumerate() {
            dst[mi * ld + i * p..mi * ld + (i + 1) * p].copy_from_slice(src);
        }
    }
}

/// Below this many space-to-depth channels a tap's GEMM is too thin and im2col's single
/// GEMM wins.
const MIN_TAP_CHANNELS: usize = 64;

/// Whether [`lift_taps`] moves less memory than im2col: per output element each tap
/// re-reads and re-writes the output (`2·m·taps` per position) where im2col writes and reads
/// its column matrix (`2·taps·k2` per position), so it pays where `m < k2` — the strided
/// convs; stride-1 convs (`k2 = c ≤ m`) also compute on `w2 − ow` discarded columns.
/// And only while one image's output (`m × oh·w2`) stays about L1-sized, where those
/// re-reads are cheap, and without padding. Measured at batch 36, interleaved with the
/// im2col path: the DQN's 8×8/4 conv 15–20 % and its 4×4/2 one 10–15 % faster (medians);
/// its 3×3/1 one (`m = k2`, so excluded) level with im2col. Through taps the U-Net's 3×3 stride-1
/// bottleneck made its forward b6 60 % slower, and its padded 4×4/2 levels still 10–20 %
/// even when small — not understood yet, so they stay on im2col.
fn use_taps(g: &Geom, t: &Taps, m: usize) -> bool {
    let nw = g.oh * t.w2;
    g.pad == 0 && t.k2 >= MIN_TAP_CHANNELS && m < t.k2 && m * nw <= MAX_TAP_OUTPUT
}

/// Output elements per image for [`use_taps`]: 64 KB of f32.
const MAX_TAP_OUTPUT: usize = 16 * 1024;

/// `out (b × m × P) = W (m × K) · im2col(img[n]) [+ bias (m)]`, through a ReLU if `relu`
/// (applied to each image's output while it is still in cache).
fn lift(
    g: &Geom,
    m: usize,
    img: &[f32],
    w: &[f32],
    bias: Option<&[f32]>,
    b: usize,
    relu: bool,
) -> Vec<f32> {
    if split(b, threads()) {
        if let Some(t) = g.taps().filter(|t| use_taps(g, t, m)) {
            return lift_taps(g, &t, m, img, w, bias, b, relu);
        }
    }
    lift_im2col(g, m, img, w, bias, b, relu)
}

/// `max(x, 0)` in place.
fn relu_in_place(x: &mut [f32]) {
    for v in x {
        *v = v.max(0.0);
    }
}

/// [`lift`] through the space-to-depth image ([`Taps`]): per image one copy of the input
/// and one accumulating GEMM per tap, instead of a column matrix `kh·kw / s²` times the
/// image's size written and read again (where [`use_taps`] says it pays). Outputs
/// are computed on the `oh × w2` grid, the `w2 − ow` columns past each row's end
/// discarded. Images are split over the threads.
#[allow(clippy::too_many_arguments)]
fn lift_taps(
    g: &Geom,
    t: &Taps,
    m: usize,
    img: &[f32],
    w: &[f32],
    bias: Option<&[f32]>,
    b: usize,
    relu: bool,
) -> Vec<f32> {
    let (s, p, im) = (g.stride, g.positions(), g.image());
    let (k2, plane, taps) = (t.k2, t.plane(), t.th * t.tw);
    // W per tap, `m × k2` each: wt[tap][o][(ci·s + ry)·s + rx] = w[o][ci][ty·s + ry][tx·s + rx].
    let mut wt = vec![0.0f32; taps * m * k2];
    let mut src = w.iter();
    for o in 0..m {
        for ci in 0..g.c {
            for ky in 0..g.kh {
                for kx in 0..g.kw {
                    let tap = (ky / s) * t.tw + kx / s;
                    let kk = (ci * s + ky % s) * s + kx % s;
                    wt[(tap * m + o) * k2 + kk] = *src.next().expect("w has m · rows elements");
                }
            }
        }
    }
    let nw = g.oh * t.w2;
    let mut out = vec![0.0f32; b * m * p];
    if out.is_empty() {
        return out;
    }
    out.par_chunks_mut(m * p).enumerate().for_each_init(
        || Pooled::take(t.len(), m * nw),
        |sc, (n, o)| {
            let Scratch {
                cols: sd,
                tmp: wide,
            } = &mut **sc;
            g.space_to_depth(t, &img[n * im..(n + 1) * im], sd);
            let wide = &mut wide[..m * nw];
            if let Some(bias) = bias {
                for (row, &v) in wide.chunks_mut(nw).zip(bias) {
                    row.fill(v);
                }
            }
            for tap in 0..taps {
                let off = (tap / t.tw) * t.w2 + tap % t.tw;
                let wm = MatRef::new(&wt[tap * m * k2..(tap + 1) * m * k2], m, k2);
                let src = MatRef::strided(&sd[off..t.len()], k2, nw, plane, 1);
                matmul(wide, wm, src, bias.is_some() || tap > 0, Parallelism::None);
            }
            for (oc, wc) in o.chunks_mut(p).zip(wide.chunks(nw)) {
                for (orow, wrow) in oc.chunks_mut(g.ow).zip(wc.chunks(t.w2)) {
                    if relu {
                        for (v, &x) in orow.iter_mut().zip(&wrow[..g.ow]) {
                            *v = x.max(0.0);
                        }
                    } else {
                        orow.copy_from_slice(&wrow[..g.ow]);
                    }
                }
            }
        },
    );
    out
}

/// [`lift`] through a column matrix: im2col, then one GEMM.
fn lift_im2col(
    g: &Geom,
    m: usize,
    img: &[f32],
    w: &[f32],
    bias: Option<&[f32]>,
    b: usize,
    relu: bool,
) -> Vec<f32> {
    let (k, p, im) = (g.rows(), g.positions(), g.image());
    let wm = MatRef::new(w, m, k);
    let mut out = vec![0.0f32; b * m * p];
    if out.is_empty() {
        return out;
    }
    let gs = group(p, b, threads());
    let scratch = || Pooled::for_groups(k, m, p, gs);
    each_group(&mut out, m * p, gs, scratch, |s, n0, o, par| {
        let gn = o.len() / (m * p);
        let ld = gn * p;
        for i in 0..gn {
            g.im2col_at(
                &img[(n0 + i) * im..(n0 + i + 1) * im],
                &mut s.cols,
                ld,
                i * p,
            );
        }
        let cols = MatRef::new(&s.cols[..k * ld], k, ld);
        // One image writes straight into its output; a group goes through `tmp`.
        let dst = if gn == 1 {
            &mut *o
        } else {
            &mut s.tmp[..m * ld]
        };
        if let Some(bias) = bias {
            for (row, &v) in dst.chunks_mut(ld).zip(bias) {
                row.fill(v);
            }
        }
        matmul(dst, wm, cols, bias.is_some(), par);
        if gn > 1 {
            for (i, oi) in o.chunks_mut(m * p).enumerate() {
                for (mi, row) in oi.chunks_mut(p).enumerate() {
                    row.copy_from_slice(&s.tmp[mi * ld + i * p..mi * ld + (i + 1) * p]);
                }
            }
        }
        if relu {
            relu_in_place(o);
        }
    });
    out
}

/// `img[n] (b × image) = col2im(Wᵀ · gin[n]) [+ bias (c)]`, `gin (b × m × P)`.
fn sink(g: &Geom, m: usize, gin: &[f32], w: &[f32], bias: Option<&[f32]>, b: usize) -> Vec<f32> {
    let (k, p, im) = (g.rows(), g.positions(), g.image());
    let wt = MatRef::new(w, m, k).t();
    let mut out = vec![0.0f32; b * im];
    if out.is_empty() {
        return out;
    }
    let gs = group(p, b, threads());
    let scratch = || Pooled::for_groups(k, m, p, gs);
    each_group(&mut out, im, gs, scratch, |s, n0, o, par| {
        let gn = o.len() / im;
        let ld = gn * p;
        let src = if gn == 1 {
            &gin[n0 * m * p..(n0 + 1) * m * p]
        } else {
            gather(gin, m, p, n0, gn, &mut s.tmp);
            &s.tmp[..m * ld]
        };
        let cols = &mut s.cols[..k * ld];
        matmul(cols, wt, MatRef::new(src, m, ld), false, par);
        for (i, oi) in o.chunks_mut(im).enumerate() {
            g.col2im_at(cols, ld, i * p, oi);
            if let Some(bias) = bias {
                for (plane, &v) in oi.chunks_mut(g.h * g.w).zip(bias) {
                    plane.iter_mut().for_each(|x| *x += v);
                }
            }
        }
    });
    out
}

/// `Σₙ gin[n] (m × P) · im2col(img[n])ᵀ (P × K)`, an `m × K` matrix.
fn weight_grad(g: &Geom, m: usize, img: &[f32], gin: &[f32], b: usize) -> Vec<f32> {
    let (k, p, im) = (g.rows(), g.positions(), g.image());
    let t = threads();
    let gs = group(p, b, t);
    let range = |n0: usize, n1: usize, par| {
        let mut acc = vec![0.0f32; m * k];
        let mut scratch = Pooled::for_groups(k, m, p, gs);
        let Scratch { cols, tmp } = &mut *scratch;
        for first in (n0..n1).step_by(gs) {
            let gn = gs.min(n1 - first);
            let ld = gn * p;
            for i in 0..gn {
                let n = first + i;
                g.im2col_at(&img[n * im..(n + 1) * im], cols, ld, i * p);
            }
            let src = if gn == 1 {
                &gin[first * m * p..(first + 1) * m * p]
            } else {
                gather(gin, m, p, first, gn, tmp);
                &tmp[..m * ld]
            };
            let cm = MatRef::new(&cols[..k * ld], k, ld).t();
            matmul(&mut acc, MatRef::new(src, m, ld), cm, first > n0, par);
        }
        acc
    };
    if split(b, t) {
        let parts: Vec<Vec<f32>> = (0..t)
            .into_par_iter()
            .map(|i| range(i * b / t, (i + 1) * b / t, Parallelism::None))
            .collect();
        let mut it = parts.into_iter();
        let mut acc = it.next().unwrap_or_else(|| vec![0.0; m * k]);
        for part in it {
            for (a, x) in acc.iter_mut().zip(&part) {
                *a += x;
            }
        }
        acc
    } else {
        range(0, b, gemm_par(t))
    }
}

/// `Σ_{n, p} grad[n, c, p]` for each of the `c` channels of `grad (b × c × plane)`.
fn channel_sums(grad: &[f32], c: usize, plane: usize) -> Vec<f32> {
    let mut out = vec![0.0f32; c];
    for img in grad.chunks(c * plane) {
        for (o, row) in out.iter_mut().zip(img.chunks(plane)) {
            *o += row.iter().sum::<f32>();
        }
    }
    out
}

/// The f32 elements of a contiguous storage, checked to be `len` of them.
pub(crate) fn contiguous<'a>(
    s: &'a CpuStorage,
    l: &Layout,
    len: usize,
    what: &str,
) -> Result<&'a [f32]> {
    let data = s.as_slice::<f32>()?;
    match l.contiguous_offsets() {
        Some((start, end)) if end - start == len => Ok(&data[start..end]),
        Some((start, end)) => candle_core::bail!(
            "gats-kernels: {what} has {} elements, expected {len}",
            end - start
        ),
        None => candle_core::bail!("gats-kernels: {what} is not contiguous"),
    }
}

/// `f` on the f32 elements of a contiguous CPU tensor.
pub(crate) fn with_slice<R>(
    t: &Tensor,
    what: &str,
    f: impl FnOnce(&[f32]) -> Result<R>,
) -> Result<R> {
    let (s, l) = t.storage_and_layout();
    let candle_core::Storage::Cpu(s) = &*s else {
        candle_core::bail!("gats-kernels: {what} is not on the CPU");
    };
    f(contiguous(s, l, t.elem_count(), what)?)
}

/// One primitive with fixed geometry; no backward of its own (it only runs inside one).
struct PrimOp {
    prim: Prim,
    g: Geom,
    m: usize,
    b: usize,
}

impl PrimOp {
    fn run(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (g, m, b) = (&self.g, self.m, self.b);
        let (k, p) = (g.rows(), g.positions());
        let (data, shape) = match self.prim {
            Prim::Lift => {
                let img = contiguous(s1, l1, b * g.image(), "input")?;
                let w = contiguous(s2, l2, m * k, "weight")?;
                (
                    lift(g, m, img, w, None, b, false),
                    Shape::from((b, m, g.oh, g.ow)),
                )
            }
            Prim::Sink => {
                let gin = contiguous(s1, l1, b * m * p, "input")?;
                let w = contiguous(s2, l2, m * k, "weight")?;
                (sink(g, m, gin, w, None, b), Shape::from((b, g.c, g.h, g.w)))
            }
            Prim::WeightGrad => {
                let img = contiguous(s1, l1, b * g.image(), "input")?;
                let gin = contiguous(s2, l2, b * m * p, "gradient")?;
                (
                    weight_grad(g, m, img, gin, b),
                    Shape::from((m, g.c, g.kh, g.kw)),
                )
            }
        };
        Ok((CpuStorage::F32(data), shape))
    }
}

impl CustomOp2 for PrimOp {
    fn name(&self) -> &'static str {
        match self.prim {
            Prim::Lift => "gats-conv-lift",
            Prim::Sink => "gats-conv-sink",
            Prim::WeightGrad => "gats-conv-weight-grad",
        }
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        self.run(s1, l1, s2, l2)
    }
}

/// conv2d (`transposed == false`) or conv_transpose2d with a fused bias (and for conv2d
/// optionally a fused ReLU), and a backward pass.
struct ConvOp {
    transposed: bool,
    relu: bool,
    g: Geom,
    m: usize,
    b: usize,
}

impl ConvOp {
    fn prim(&self, prim: Prim) -> PrimOp {
        PrimOp {
            prim,
            g: self.g,
            m: self.m,
            b: self.b,
        }
    }

    /// Output channels and their plane size.
    fn out_channels(&self) -> (usize, usize) {
        if self.transposed {
            (self.g.c, self.g.h * self.g.w)
        } else {
            (self.m, self.g.positions())
        }
    }
}

impl CustomOp3 for ConvOp {
    fn name(&self) -> &'static str {
        if self.transposed {
            "gats-conv-transpose2d"
        } else {
            "gats-conv2d"
        }
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (g, m, b) = (&self.g, self.m, self.b);
        let (k, p) = (g.rows(), g.positions());
        let w = contiguous(s2, l2, m * k, "weight")?;
        let (data, shape) = if self.transposed {
            let x = contiguous(s1, l1, b * m * p, "input")?;
            let bias = contiguous(s3, l3, g.c, "bias")?;
            (
                sink(g, m, x, w, Some(bias), b),
                Shape::from((b, g.c, g.h, g.w)),
            )
        } else {
            let x = contiguous(s1, l1, b * g.image(), "input")?;
            let bias = contiguous(s3, l3, m, "bias")?;
            (
                lift(g, m, x, w, Some(bias), b, self.relu),
                Shape::from((b, m, g.oh, g.ow)),
            )
        };
        Ok((CpuStorage::F32(data), shape))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        bias: &Tensor,
        res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let grad = grad.contiguous()?;
        // Through the fused ReLU: the output is positive exactly where its input was.
        let grad = if self.relu {
            grad.apply_op2_no_bwd(res, &crate::act::LeakyGrad(0.0))?
        } else {
            grad
        };
        // Constants (the frames fed to a first layer, a zero bias) need no gradient.
        let (need_x, need_w, need_b) = (x.track_op(), w.track_op(), bias.track_op());
        let (gx, gw) = if self.transposed {
            // out = sink(x, W): dx = lift(dout, W), dW = Σ x[n] · im2col(dout[n])ᵀ.
            let gx = need_x.then(|| grad.apply_op2_no_bwd(w, &self.prim(Prim::Lift)));
            let gw = need_w.then(|| grad.apply_op2_no_bwd(x, &self.prim(Prim::WeightGrad)));
            (gx, gw)
        } else {
            // out = lift(x, W): dx = sink(dout, W), dW = Σ dout[n] · im2col(x[n])ᵀ.
            let gx = need_x.then(|| grad.apply_op2_no_bwd(w, &self.prim(Prim::Sink)));
            let gw = need_w.then(|| x.apply_op2_no_bwd(&grad, &self.prim(Prim::WeightGrad)));
            (gx, gw)
        };
        let gb = need_b
            .then(|| {
                let (c, plane) = self.out_channels();
                let sums = with_slice(&grad, "gradient", |g| Ok(channel_sums(g, c, plane)))?;
                Tensor::from_vec(sums, c, grad.device())
            })
            .transpose()?;
        Ok((gx.transpose()?, gw.transpose()?, gb))
    }
}

fn add_bias(y: Tensor, bias: Option<&Tensor>) -> Result<Tensor> {
    match bias {
        Some(b) => y.broadcast_add(&b.reshape((1, b.dim(0)?, 1, 1))?),
        None => Ok(y),
    }
}

/// The bias as a contiguous `(c,)` tensor; a constant zero one (no gradient) when absent.
pub(crate) fn bias_or_zeros(bias: Option<&Tensor>, c: usize, x: &Tensor) -> Result<Tensor> {
    match bias {
        Some(b) if b.dims() == [c] => b.contiguous(),
        Some(b) => candle_core::bail!("bias of shape {:?} for {c} outputs", b.dims()),
        None => Tensor::zeros(c, x.dtype(), x.device()),
    }
}

/// Whether the fast kernels handle this tensor (f32 on the CPU); everything else goes to
/// candle's own ops.
pub(crate) fn handled(x: &Tensor) -> bool {
    crate::enabled() && x.device().is_cpu() && x.dtype() == candle_core::DType::F32
}

/// `x (b, c_in, h, w)` ⋆ `w (c_out, c_in, kh, kw)` `[+ bias (c_out)]`, like
/// [`Tensor::conv2d`] with dilation 1 and one group.
pub fn conv2d(
    x: &Tensor,
    w: &Tensor,
    bias: Option<&Tensor>,
    padding: usize,
    stride: usize,
) -> Result<Tensor> {
    conv2d_act(x, w, bias, padding, stride, false)
}

/// `max(conv2d(x, w, bias), 0)` as one op: the ReLU is applied to each image's output
/// while it is in cache, and its backward is folded into the conv's, saving a pass over
/// the activation and its allocation each way. The same as [`conv2d`] then
/// [`crate::relu`], which it falls back to off the CPU.
pub fn conv2d_relu(
    x: &Tensor,
    w: &Tensor,
    bias: Option<&Tensor>,
    padding: usize,
    stride: usize,
) -> Result<Tensor> {
    conv2d_act(x, w, bias, padding, stride, true)
}

fn conv2d_act(
    x: &Tensor,
    w: &Tensor,
    bias: Option<&Tensor>,
    padding: usize,
    stride: usize,
    relu: bool,
) -> Result<Tensor> {
    if !handled(x) {
        let y = add_bias(x.conv2d(w, padding, stride, 1, 1)?, bias)?;
        return if relu { y.relu() } else { Ok(y) };
    }
    let (b, ci, h, wd) = x.dims4()?;
    let (co, ci_w, kh, kw) = w.dims4()?;
    if ci != ci_w {
        candle_core::bail!("conv2d: input has {ci} channels, the kernel expects {ci_w}");
    }
    if stride == 0 || h + 2 * padding < kh || wd + 2 * padding < kw {
        candle_core::bail!("conv2d: a {kh}×{kw} kernel does not fit a {h}×{wd} input with padding {padding} (stride {stride})");
    }
    let g = Geom {
        c: ci,
        h,
        w: wd,
        kh,
        kw,
        stride,
        pad: padding,
        oh: (h + 2 * padding - kh) / stride + 1,
        ow: (wd + 2 * padding - kw) / stride + 1,
    };
    let bias = bias_or_zeros(bias, co, x)?;
    crate::vnni::keep_weights(w)?;
    let op = ConvOp {
        transposed: false,
        relu,
        g,
        m: co,
        b,
    };
    x.contiguous()?.apply_op3(&w.contiguous()?, &bias, op)
}

/// `x (b, c_in, h, w)` transposed-convolved with `w (c_in, c_out, kh, kw)` `[+ bias (c_out)]`, like
/// [`Tensor::conv_transpose2d`] with dilation 1.
pub fn conv_transpose2d(
    x: &Tensor,
    w: &Tensor,
    bias: Option<&Tensor>,
    padding: usize,
    output_padding: usize,
    stride: usize,
) -> Result<Tensor> {
    if !handled(x) {
        let y = x.conv_transpose2d(w, padding, output_padding, stride, 1)?;
        return add_bias(y, bias);
    }
    let (b, ci, h, wd) = x.dims4()?;
    let (ci_w, co, kh, kw) = w.dims4()?;
    if ci != ci_w {
        candle_core::bail!("conv_transpose2d: input has {ci} channels, the kernel expects {ci_w}");
    }
    if stride == 0 || output_padding >= stride {
        candle_core::bail!(
            "conv_transpose2d: output padding {output_padding} must be below the stride {stride}"
        );
    }
    let out = |n: usize, k: usize| ((n - 1) * stride + k + output_padding).checked_sub(2 * padding);
    let (Some(oh), Some(ow)) = (out(h, kh), out(wd, kw)) else {
        candle_core::bail!(
            "conv_transpose2d: padding {padding} leaves no output for a {h}×{wd} input"
        );
    };
    if h == 0 || wd == 0 || oh + 2 * padding < kh || ow + 2 * padding < kw {
        candle_core::bail!("conv_transpose2d: a {kh}×{kw} kernel does not fit a {h}×{wd} input");
    }
    let g = Geom {
        c: co,
        h: oh,
        w: ow,
        kh,
        kw,
        stride,
        pad: padding,
        oh: h,
        ow: wd,
    };
    let bias = bias_or_zeros(bias, co, x)?;
    crate::vnni::keep_weights(w)?;
    let op = ConvOp {
        transposed: true,
        relu: false,
        g,
        m: ci,
        b,
    };
    x.contiguous()?.apply_op3(&w.contiguous()?, &bias, op)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn values(n: usize, seed: usize) -> Vec<f32> {
        (0..n)
            .map(|i| ((i * 7919 + seed * 104_729) % 2001) as f32 / 1000.0 - 1.0)
            .collect()
    }

    /// The space-to-depth path against the im2col one (itself checked against candle's
    /// conv2d in tests/reference.rs), for every stride that divides the kernel, with and
    /// without padding, bias, square or not, including channel counts under the threshold
    /// that `lift` would not send there.
    #[test]
    fn lift_over_taps_matches_im2col() {
        let mut checked = 0;
        for (c, h, w) in [(1, 9, 9), (3, 8, 11), (4, 21, 20), (16, 10, 10)] {
            for (k, s) in [(1, 1), (3, 1), (2, 2), (4, 2), (6, 3), (8, 4), (4, 4)] {
                for pad in [0, 1, 2] {
                    if h + 2 * pad < k || w + 2 * pad < k {
                        continue;
                    }
                    let g = Geom {
                        c,
                        h,
                        w,
                        kh: k,
                        kw: k,
                        stride: s,
                        pad,
                        oh: (h + 2 * pad - k) / s + 1,
                        ow: (w + 2 * pad - k) / s + 1,
                    };
                    let t = g.taps().expect("the kernel is a multiple of the stride");
                    let (b, m) = (3, 5);
                    let img = values(b * g.image(), 1);
                    let wt = values(m * g.rows(), 2);
                    let bias = values(m, 3);
                    for bias in [None, Some(&bias[..])] {
                        let want = lift_im2col(&g, m, &img, &wt, bias, b, false);
                        let got = lift_taps(&g, &t, m, &img, &wt, bias, b, false);
                        let scale = want.iter().fold(1f32, |a, v| a.max(v.abs()));
                        for (i, (x, y)) in got.iter().zip(&want).enumerate() {
                            assert!(
                                (x - y).abs() <= 1e-5 * scale,
                                "{g:?} bias {}: element {i}: {x} vs {y}",
                                bias.is_some()
                            );
                        }
                        assert_eq!(got.len(), want.len());
                        checked += 1;
                    }
                }
            }
        }
        assert!(checked > 100, "only {checked} cases");
    }

    #[test]
    fn taps_only_where_the_stride_divides_the_kernel() {
        let g = |k: usize, s: usize| Geom {
            c: 4,
            h: 84,
            w: 84,
            kh: k,
            kw: k,
            stride: s,
            pad: 0,
            oh: (84 - k) / s + 1,
            ow: (84 - k) / s + 1,
        };
        let t = g(8, 4).taps().expect("8 = 2 · 4");
        assert_eq!((t.k2, t.h2, t.w2, t.th, t.tw), (64, 21, 21, 2, 2));
        assert!(g(3, 2).taps().is_none());
        assert!(g(5, 4).taps().is_none());
    }
}

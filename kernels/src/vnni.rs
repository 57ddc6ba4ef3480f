//! int8 matrix products on AVX-512 VNNI (`VPDPBUSD`), for inference.
//!
//! `dst (m × n) = [dst +] a (m × k) · b (k × n)` with `a` quantised per row and `b` per
//! column to eight bits, the products of the quantised values summed exactly in i32 and
//! scaled back: `dst[i][j] = sa[i] · sb[j] · Σ_l qa[i][l] · qb[l][j]`. A scale per row of
//! `a` and per column of `b` folds into the output, so the product need not know which
//! operand is the weights: in the nets' convolutions `a` is the weights (a scale per
//! output channel) and `b` the column matrix (a scale per output position, over its
//! receptive field).
//!
//! `VPDPBUSD` multiplies unsigned by signed bytes, four pairs summed into each 32-bit
//! lane. `a` is stored as i8, symmetric (`qa = round(a · 127 / max|a[i]|)`). `b` is stored
//! as u8: a column without a negative value (after a ReLU, most of them) uses all 256
//! levels (`qb = round(b · 255 / max)`); any other column 255 symmetric levels offset by
//! 128, and `128 · Σ_l qa[i][l]` is taken back from it. `a` is packed once per product
//! into words of four consecutive depths, laid out `[l / 4][i]`; `b` per panel of 48
//! columns (three 16-lane registers), laid out `[l / 4][j]`, by the task that uses it (so
//! packing runs on every thread and a panel stays in cache for all of its rows). Each
//! task computes its panel's rows eight at a time, from up to 24 accumulator registers;
//! a panel's rows are split into bands where there are too few panels for the threads.
//!
//! Quantising both operands costs `m·k + k·n` conversions against `m·k·n / 4` byte
//! products per instruction lane, which is why [`worth`] leaves narrow products to the
//! f32 GEMM.
//!
//! A layer's weights are the same matrix at every call, so their packing is **kept**: the
//! conv and dense layers hand their weight tensor to [`keep`] (under
//! [`crate::Precision::Int8`]),
//! and a product whose `a` is a kept tensor's slice, in the same layout, reuses the words,
//! scales and offsets packed at its first call instead of quantising `a` again (in a
//! depth-2 plan at batch 1–9 that packing was 12 % of the time, on the calling thread
//! alone). The kept tensor is held alive beside its packing, so no other matrix can be at
//! its address; a weight changed in place (a `Var` set, an optimiser step) would keep its
//! stale packing, so int8 is for inference: [`crate::set_precision`] forgets every
//! packing, and the trainer runs f32.

use crate::mat::{MatRef, SyncPtr};
use gemm::Parallelism;
use rayon::prelude::*;
use std::collections::HashMap;
use std::sync::{Arc, PoisonError, RwLock};

/// Rows of `a` per block of the micro-kernel.
const MR: usize = 8;
/// Columns of `b` per panel: three registers of 16 lanes.
const NC: usize = 48;

/// Whether this CPU has AVX-512 VNNI (with the F and BW subsets the packing uses).
pub fn available() -> bool {
    static OK: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *OK.get_or_init(imp::detect)
}

/// Whether a product goes to the int8 kernel: wide and deep enough that quantising both
/// operands is small beside the product (any width where `a`'s packing is kept,
/// [`is_kept`]), and laid out as the packers read (`b`'s rows contiguous, `a`'s rows or
/// columns contiguous).
pub fn worth(a: MatRef<'_>, b: MatRef<'_>) -> bool {
    takes(a, b) && (b.cols() >= 16 || is_kept(a))
}

/// Whether the kernel can run the product at all: `a` at least a block of rows and 32
/// deep, with its rows or columns contiguous, and `b` some columns with contiguous rows.
/// (What [`matmul`] asserts: [`worth`]'s cache lookup may change under it, as another
/// thread forgets the packings.)
fn takes(a: MatRef<'_>, b: MatRef<'_>) -> bool {
    let (_, _, bcs) = b.raw();
    packs(a) && b.cols() >= 1 && bcs == 1
}

/// Whether the packer takes `a`: one the kernel runs ([`fits`]), its rows or columns
/// contiguous.
fn packs(a: MatRef<'_>) -> bool {
    let (_, ars, acs) = a.raw();
    fits(a.rows(), a.cols()) && (acs == 1 || ars == 1)
}

/// Whether an `a` of `rows × depth` is one the kernel runs (a block of rows, 32 deep).
pub(crate) fn fits(rows: usize, depth: usize) -> bool {
    rows >= MR && depth >= 32
}

thread_local! {
    /// `a`'s packed words, row scales and row sums of this thread's last product, and the
    /// `b` panel of its last task, kept for the next (no allocation per product).
    static PACKED: std::cell::RefCell<PackedA> = const { std::cell::RefCell::new(PackedA::new()) };
    static PANEL: std::cell::RefCell<Vec<u32>> = const { std::cell::RefCell::new(Vec::new()) };
}

/// The layout a matrix is read in: `(rows, cols, rs, cs)`.
type Form = (usize, usize, usize, usize);

/// A weight tensor whose packings are kept: the tensor (held, so that its address stays
/// its own) and one packing per layout it was used in.
struct Kept {
    _tensor: candle_core::Tensor,
    packs: Vec<(Form, Arc<PackedA>)>,
}

/// Kept weights by their slice's address and length.
type KeptMap = HashMap<(usize, usize), Kept>;

/// Most bytes kept, the held tensors' and their packings' together: past it nothing more
/// is kept (a process that loads model after model, or a layer that makes its weights
/// afresh at every call, as spectral norm does), and those products pack per call. The
/// shipped model keeps well under 100 MB.
const MAX_KEPT_BYTES: usize = 512 << 20;

/// The kept map and the bytes it holds.
static KEPT: RwLock<Option<(KeptMap, usize)>> = RwLock::new(None);

/// [`KEPT`] to read (a panic while it was held leaves it as it was: every change to it
/// is whole).
fn kept_read() -> std::sync::RwLockReadGuard<'static, Option<(KeptMap, usize)>> {
    KEPT.read().unwrap_or_else(PoisonError::into_inner)
}

/// [`KEPT`] to change.
fn kept_write() -> std::sync::RwLockWriteGuard<'static, Option<(KeptMap, usize)>> {
    KEPT.write().unwrap_or_else(PoisonError::into_inner)
}

/// Keeps the packing of products whose `a` is `data`, the f32 elements of `tensor`
/// (contiguous, as the conv layers read them): from the next such product on, `a` is
/// quantised once per layout and reused. The weights must not change while kept (see
/// the module).
pub fn keep(tensor: &candle_core::Tensor, data: &[f32]) {
    let key = key_of(data);
    if holds(key) {
        return;
    }
    let mut kept = kept_write();
    let (map, bytes) = kept.get_or_insert_with(Default::default);
    let held = 4 * data.len();
    if *bytes + held > MAX_KEPT_BYTES || map.contains_key(&key) {
        return;
    }
    *bytes += held;
    map.insert(
        key,
        Kept {
            _tensor: tensor.clone(),
            packs: Vec::new(),
        },
    );
}

/// Under int8, keeps the packing of a layer's weights for the products that take them
/// ([`keep`]): a layer's weights (or a contiguous part of them) are the same at every
/// call. Only a tensor that is already contiguous: a copy made per call would be kept per
/// call.
pub(crate) fn keep_weights(w: &candle_core::Tensor) -> candle_core::Result<()> {
    if crate::precision() == crate::Precision::Int8 && w.is_contiguous() && available() {
        crate::conv::with_slice(w, "weight", |data| {
            keep(w, data);
            Ok(())
        })?;
    }
    Ok(())
}

/// Whether `a` is a kept tensor's slice (its packing made once, so that even a product
/// of a few columns pays: the dense layers' at a tree level's batch).
pub fn is_kept(a: MatRef<'_>) -> bool {
    holds(key_of(a.raw().0))
}

/// A slice's key in the kept map: its address and length.
fn key_of(data: &[f32]) -> (usize, usize) {
    (data.as_ptr() as usize, data.len())
}

/// Whether the slice of `key` is kept.
fn holds(key: (usize, usize)) -> bool {
    kept_read()
        .as_ref()
        .is_some_and(|(map, _)| map.contains_key(&key))
}

/// Forgets every kept packing (and releases the tensors held for them).
pub fn forget() {
    *kept_write() = None;
}

/// How many tensors are kept (for tests).
pub fn kept() -> usize {
    kept_read().as_ref().map_or(0, |(map, _)| map.len())
}

/// `a`'s kept packing, packing and keeping it at the first call, if `a` is a kept
/// tensor's slice; `None` for any other `a`.
fn kept_packing(a: MatRef<'_>, mp: usize) -> Option<Arc<PackedA>> {
    let (data, rs, cs) = a.raw();
    let key = key_of(data);
    let form = (a.rows(), a.cols(), rs, cs);
    {
        let kept = kept_read();
        let entry = kept.as_ref()?.0.get(&key)?;
        if let Some((_, p)) = entry.packs.iter().find(|(f, _)| *f == form) {
            return Some(p.clone());
        }
    }
    let mut pa = PackedA::new();
    pack_into(a, mp, &mut pa);
    let pa = Arc::new(pa);
    let mut kept = kept_write();
    let Some((map, bytes)) = kept.as_mut() else {
        return Some(pa);
    };
    let size = 4 * (pa.words.len() + pa.scale.len() + pa.offset.len());
    let Some(entry) = map.get_mut(&key) else {
        // Forgotten meanwhile: used for the product at hand only.
        return Some(pa);
    };
    if let Some((_, p)) = entry.packs.iter().find(|(f, _)| *f == form) {
        // Another thread packed it meanwhile.
        return Some(p.clone());
    }
    if *bytes + size <= MAX_KEPT_BYTES {
        *bytes += size;
        entry.packs.push((form, pa.clone()));
    }
    Some(pa)
}

/// `a` quantised and packed.
#[derive(Default)]
struct PackedA {
    /// Words of four depths, `[l / 4][i]`, `i < mp` (rows past `m` stale: their sums are
    /// never written out).
    words: Vec<u32>,
    /// `max|a[i]| / 127` per row.
    scale: Vec<f32>,
    /// `128 · Σ_l qa[i][l]` per row, the offset of `b`'s bytes to take back.
    offset: Vec<i32>,
}

impl PackedA {
    const fn new() -> PackedA {
        PackedA {
            words: Vec::new(),
            scale: Vec::new(),
            offset: Vec::new(),
        }
    }
}

/// `dst (m × n, row-major) = [dst +] a · b` with int8 operands and i32 sums (see the
/// module). Call only where [`available`] and [`worth`] are true.
pub fn matmul(dst: &mut [f32], a: MatRef<'_>, b: MatRef<'_>, accumulate: bool, par: Parallelism) {
    let (m, k, n) = (a.rows(), a.cols(), b.cols());
    assert!(available(), "AVX-512 VNNI is not available");
    assert!(
        takes(a, b),
        "a {m} × {k} by {n} product the int8 kernel does not take"
    );
    assert_eq!(b.rows(), k, "inner dimensions differ");
    assert_eq!(dst.len(), m * n, "destination has the wrong size");
    let (kq, mp) = (k.div_ceil(4), m.div_ceil(MR) * MR);
    let kept = kept_packing(a, mp);
    // Else this thread's buffers, taken out while in use: a product that rayon runs on
    // this thread while this one waits finds none and makes its own.
    let mut own = PackedA::new();
    if kept.is_none() {
        own = PACKED.with_borrow_mut(std::mem::take);
        pack_into(a, mp, &mut own);
    }
    let pa: &PackedA = kept.as_deref().unwrap_or(&own);
    let out = SyncPtr(dst.as_mut_ptr());
    let panels = n.div_ceil(NC);
    // Tasks: each panel, its rows split into bands where there are fewer panels than
    // twice the threads (a plane of 5 × 5 positions is one panel: its 1,728 rows would
    // otherwise run on one thread). A band packs its panel itself.
    let threads = match par {
        Parallelism::Rayon(t) if t > 1 => t,
        _ => 1,
    };
    let bands = (2 * threads).div_ceil(panels).min(mp / (8 * MR)).max(1);
    let band_rows = (mp / MR).div_ceil(bands) * MR;
    let task = |t: usize| {
        let out = &out;
        let (p, band) = (t / bands, t % bands);
        let (j0, r0) = (p * NC, band * band_rows);
        let (w, r1) = (NC.min(n - j0), m.min(r0 + band_rows));
        let mut panel = PANEL.with_borrow_mut(std::mem::take);
        // pack_b writes every word of the panel.
        if panel.len() < kq * NC {
            panel.resize(kq * NC, 0);
        }
        let mut ps = PanelScales {
            scale: [0.0; NC],
            signed: [0; 3],
        };
        // SAFETY: as above; `panel` holds `kq · NC` words, columns `j0..j0 + w` are in
        // `b`, and this task alone writes rows `r0..r1`, columns `j0..j0 + w` of `dst`
        // (m × n).
        unsafe {
            imp::pack_b(b, j0, w, &mut panel[..kq * NC], &mut ps);
            for i0 in (r0..r1).step_by(MR) {
                let rows = (i0, MR.min(m - i0));
                let args = (
                    pa,
                    mp,
                    &panel[..kq * NC],
                    &ps,
                    rows,
                    (j0, w),
                    (out.0, n),
                    accumulate,
                );
                match w.div_ceil(16) {
                    1 => imp::block::<1>(args),
                    2 => imp::block::<2>(args),
                    _ => imp::block::<3>(args),
                }
            }
        }
        PANEL.with_borrow_mut(|kept| *kept = panel);
    };
    let tasks = panels * bands;
    match par {
        Parallelism::Rayon(t) if t > 1 && tasks > 1 => (0..tasks).into_par_iter().for_each(task),
        _ => (0..tasks).for_each(task),
    }
    if kept.is_none() {
        PACKED.with_borrow_mut(|buffers| *buffers = own);
    }
}

/// `a` (`m` rows padded to `mp`) quantised and packed into `pa`'s buffers, sized first.
/// The packer writes every word of the rows < m; the padding rows' words may be stale, as
/// their sums are never written out. So the words only grow, with no fill per product.
fn pack_into(a: MatRef<'_>, mp: usize, pa: &mut PackedA) {
    let words = a.cols().div_ceil(4) * mp;
    if pa.words.len() < words {
        pa.words.resize(words, 0);
    }
    pa.scale.clear();
    pa.scale.resize(mp, 0.0);
    pa.offset.clear();
    pa.offset.resize(mp, 0);
    assert!(
        available() && packs(a),
        "an a the int8 packer does not take"
    );
    // SAFETY: the features and `a`'s layout are checked just above; the buffers have the
    // sizes the packer writes (`kq · mp` words, `mp` scales and offsets).
    unsafe { imp::pack_a(a, mp, pa) };
}

/// `imp::block`'s arguments: a's packing and its padded rows, the panel and its column
/// scales, rows `(i0, h)`, columns `(j0, w)`, the output and its row stride, whether to
/// add into it.
type Block<'a> = (
    &'a PackedA,
    usize,
    &'a [u32],
    &'a PanelScales,
    (usize, usize),
    (usize, usize),
    (*mut f32, usize),
    bool,
);

/// A `b` panel's column scales, and which columns are stored offset by 128 (those with a
/// negative value; the others use the 256 levels from 0).
struct PanelScales {
    /// `max|b[·][j]| / 127` (offset columns) or `/ 255`.
    scale: [f32; NC],
    /// Per register of 16 columns, the lanes stored offset.
    signed: [u16; 3],
}

#[cfg(target_arch = "x86_64")]
mod imp {
    use super::{Block, MatRef, PackedA, PanelScales, MR, NC};
    use crate::mat::lanes;
    use std::arch::x86_64::*;

    pub fn detect() -> bool {
        is_x86_feature_detected!("avx512f")
            && is_x86_feature_detected!("avx512bw")
            && is_x86_feature_detected!("avx512vnni")
    }

    /// `levels / max` where `max > 0`, else 0 (an all-zero row or column quantises to
    /// zeros).
    #[target_feature(enable = "avx512f")]
    fn inverse(max: __m512, levels: __m512) -> __m512 {
        let nonzero = _mm512_cmp_ps_mask::<_CMP_GT_OQ>(max, _mm512_setzero_ps());
        _mm512_maskz_div_ps(nonzero, levels, max)
    }

    /// Four vectors of quantised values (each lane in -127..=127, or 1..=255 offset)
    /// as one word per lane, the first vector in the low byte.
    #[target_feature(enable = "avx512f")]
    fn words(q: [__m512i; 4]) -> __m512i {
        let byte = _mm512_set1_epi32(0xff);
        let b = |v: __m512i| _mm512_and_si512(v, byte);
        _mm512_or_si512(
            _mm512_or_si512(b(q[0]), _mm512_slli_epi32::<8>(b(q[1]))),
            _mm512_or_si512(
                _mm512_slli_epi32::<16>(b(q[2])),
                _mm512_slli_epi32::<24>(q[3]),
            ),
        )
    }

    /// Depths `l..l + 4` quantised (`round(x · inv)` of `load(depth)`), zero past `k`.
    #[target_feature(enable = "avx512f")]
    fn quantised(l: usize, k: usize, inv: __m512, load: impl Fn(usize) -> __m512) -> [__m512i; 4] {
        std::array::from_fn(|t| {
            if l + t < k {
                _mm512_cvtps_epi32(_mm512_mul_ps(load(l + t), inv))
            } else {
                _mm512_setzero_si512()
            }
        })
    }

    /// Packs `a` into `pa` (sized by the caller: at least `kq · mp` words, `mp` scales and
    /// offsets; it writes the words, scales and offsets of rows `< m`), row-contiguous or
    /// column-contiguous.
    ///
    /// # Safety
    /// AVX-512 F/BW available; `a.raw()`'s strides address `a`'s elements in its slice.
    #[target_feature(enable = "avx512f,avx512bw")]
    pub unsafe fn pack_a(a: MatRef<'_>, mp: usize, pa: &mut PackedA) {
        let (data, rs, cs) = a.raw();
        let (m, k) = (a.rows(), a.cols());
        let ptr = data.as_ptr();
        if cs == 1 {
            for i in 0..m {
                // SAFETY: row i's k values start at i · rs.
                let row = unsafe { ptr.add(i * rs) };
                let mut max = _mm512_setzero_ps();
                for l in (0..k).step_by(16) {
                    // SAFETY: lanes past k are masked off.
                    let v = unsafe { _mm512_maskz_loadu_ps(lanes(k - l), row.add(l)) };
                    max = _mm512_max_ps(max, _mm512_abs_ps(v));
                }
                let max = _mm512_reduce_max_ps(max);
                let inv = if max > 0.0 { 127.0 / max } else { 0.0 };
                pa.scale[i] = max / 127.0;
                let (inv, mut sum) = (_mm512_set1_ps(inv), _mm512_setzero_si512());
                for l in (0..k).step_by(16) {
                    // SAFETY: as above.
                    let v = unsafe { _mm512_maskz_loadu_ps(lanes(k - l), row.add(l)) };
                    let q = _mm512_cvtps_epi32(_mm512_mul_ps(v, inv));
                    sum = _mm512_add_epi32(sum, q);
                    let mut bytes = [0u32; 4];
                    // SAFETY: 16 bytes into a 16-byte array.
                    unsafe { _mm_storeu_si128(bytes.as_mut_ptr().cast(), _mm512_cvtepi32_epi8(q)) };
                    for (t, &w) in bytes.iter().enumerate().take((k - l).div_ceil(4)) {
                        pa.words[(l / 4 + t) * mp + i] = w;
                    }
                }
                pa.offset[i] = 128 * _mm512_reduce_add_epi32(sum);
            }
            return;
        }
        debug_assert_eq!(rs, 1, "a's rows or columns must be contiguous");
        for i0 in (0..m).step_by(16) {
            let mask = lanes(m - i0);
            // SAFETY (every load below): column l's rows i0.. start at l · cs + i0, the
            // lanes past m are masked off.
            let col = |l: usize| unsafe { _mm512_maskz_loadu_ps(mask, ptr.add(l * cs + i0)) };
            let mut max = _mm512_setzero_ps();
            for l in 0..k {
                max = _mm512_max_ps(max, _mm512_abs_ps(col(l)));
            }
            let inv = inverse(max, _mm512_set1_ps(127.0));
            let scale = _mm512_div_ps(max, _mm512_set1_ps(127.0));
            let mut sum = _mm512_setzero_si512();
            for l in (0..k).step_by(4) {
                let q = quantised(l, k, inv, col);
                sum = _mm512_add_epi32(
                    sum,
                    _mm512_add_epi32(_mm512_add_epi32(q[0], q[1]), _mm512_add_epi32(q[2], q[3])),
                );
                // SAFETY: rows i0.. of word row l / 4, masked to the m ≤ mp rows.
                unsafe {
                    _mm512_mask_storeu_epi32(
                        pa.words.as_mut_ptr().add(l / 4 * mp + i0).cast(),
                        mask,
                        words(q),
                    )
                };
            }
            let offset = _mm512_mullo_epi32(sum, _mm512_set1_epi32(128));
            // SAFETY: rows i0.. of the mp ≥ m scales and offsets, masked to m.
            unsafe {
                _mm512_mask_storeu_ps(pa.scale.as_mut_ptr().add(i0), mask, scale);
                _mm512_mask_storeu_epi32(pa.offset.as_mut_ptr().add(i0).cast(), mask, offset);
            }
        }
    }

    /// Packs columns `j0..j0 + w` (`w ≤ NC`) of the row-contiguous `b` into `panel`
    /// (`kq · NC` words of u8) and their scales and offsets into `ps`: the first
    /// `⌈w / 16⌉` registers of each word row (the rest stale, as `block` never reads them).
    ///
    /// # Safety
    /// AVX-512 F/BW available; `b`'s rows contiguous, `j0 + w ≤ b.cols()`, `panel` sized.
    #[target_feature(enable = "avx512f,avx512bw")]
    pub unsafe fn pack_b(
        b: MatRef<'_>,
        j0: usize,
        w: usize,
        panel: &mut [u32],
        ps: &mut PanelScales,
    ) {
        let (data, rs, _) = b.raw();
        let k = b.rows();
        let ptr = data.as_ptr();
        let masks: [u16; 3] = std::array::from_fn(|c| lanes(w.saturating_sub(16 * c)));
        // SAFETY (every load below): row l's columns j0 + 16c.. are in b, lanes past w
        // masked off.
        let at = |l: usize, c: usize| unsafe {
            _mm512_maskz_loadu_ps(masks[c], ptr.add(l * rs + j0 + 16 * c))
        };
        // The registers the panel's columns fill: `block::<R>` reads no other.
        let regs = w.div_ceil(16);
        let (mut max, mut min) = ([_mm512_setzero_ps(); 3], [_mm512_setzero_ps(); 3]);
        for l in 0..k {
            for c in 0..regs {
                let v = at(l, c);
                max[c] = _mm512_max_ps(max[c], _mm512_abs_ps(v));
                min[c] = _mm512_min_ps(min[c], v);
            }
        }
        // Columns without a negative value (after a ReLU: most of them) use all 256 levels,
        // `q = round(x · 255 / max)` with no offset; the others 255 symmetric ones, offset
        // by 128.
        let mut inv = [_mm512_setzero_ps(); 3];
        let mut offset = [_mm512_setzero_si512(); 3];
        for c in 0..regs {
            let signed = _mm512_cmp_ps_mask::<_CMP_LT_OQ>(min[c], _mm512_setzero_ps());
            ps.signed[c] = signed;
            let levels = _mm512_mask_blend_ps(signed, _mm512_set1_ps(255.0), _mm512_set1_ps(127.0));
            inv[c] = inverse(max[c], levels);
            offset[c] = _mm512_maskz_set1_epi32(signed, 128);
            // SAFETY: 16 lanes of the 48 scales.
            unsafe {
                _mm512_storeu_ps(
                    ps.scale.as_mut_ptr().add(16 * c),
                    _mm512_div_ps(max[c], levels),
                )
            };
        }
        for l in (0..k).step_by(4) {
            for c in 0..regs {
                let q =
                    quantised(l, k, inv[c], |d| at(d, c)).map(|v| _mm512_add_epi32(v, offset[c]));
                // SAFETY: word row l / 4's 16 words of register c inside the panel.
                unsafe {
                    _mm512_storeu_si512(
                        panel.as_mut_ptr().add(l / 4 * NC + 16 * c).cast(),
                        words(q),
                    )
                };
            }
        }
    }

    /// Rows `i0..i0 + h` (`h ≤ MR`) by the panel's columns `j0..j0 + w` of `dst`, from
    /// `R` registers of 16 columns (`w ≤ 16·R`: the panel's columns past them are not
    /// computed).
    ///
    /// # Safety
    /// AVX-512 F/BW/VNNI available; `pa` and `panel` packed for the same depth, `mp` the
    /// packed rows, `out` an `m × ld` row-major buffer holding rows `i0..i0 + h` and
    /// columns `j0..j0 + w`.
    #[target_feature(enable = "avx512f,avx512bw,avx512vnni")]
    pub unsafe fn block<const R: usize>(
        (pa, mp, panel, ps, (i0, h), (j0, w), (out, ld), accumulate): Block<'_>,
    ) {
        let kq = panel.len() / NC;
        let mut acc = [[_mm512_setzero_si512(); R]; MR];
        // SAFETY: row i0 < mp of the packed words.
        let (pw, pp) = (unsafe { pa.words.as_ptr().add(i0) }, panel.as_ptr());
        for q in 0..kq {
            // SAFETY: word row q of the panel (NC ≥ 16·R words) and rows i0..i0 + MR ≤ mp
            // of a's word row q.
            let v: [__m512i; R] = std::array::from_fn(|c| unsafe {
                _mm512_loadu_si512(pp.add(q * NC + 16 * c).cast())
            });
            for (r, row) in acc.iter_mut().enumerate() {
                // SAFETY: as above.
                let wa = _mm512_set1_epi32(unsafe { *pw.add(q * mp + r) } as i32);
                for c in 0..R {
                    row[c] = _mm512_dpbusd_epi32(row[c], v[c], wa);
                }
            }
        }
        // The epilogue reads a copy: indexing the accumulators themselves by row and
        // register kept them in memory, zeroed by a memset per block (2.6 % of a dream
        // step).
        let sums = std::hint::black_box(acc);
        for (r, row) in sums.iter().enumerate().take(h) {
            let i = i0 + r;
            let (off, sa) = (_mm512_set1_epi32(pa.offset[i]), _mm512_set1_ps(pa.scale[i]));
            for (c, &sum) in row.iter().enumerate() {
                if 16 * c >= w {
                    break;
                }
                let mask = lanes(w - 16 * c);
                // SAFETY: row i, columns j0 + 16c.. (masked to w) of the m × ld output;
                // 16 of the panel's 48 scales.
                unsafe {
                    let dst = out.add(i * ld + j0 + 16 * c);
                    let scale = _mm512_mul_ps(sa, _mm512_loadu_ps(ps.scale.as_ptr().add(16 * c)));
                    // The offset taken back from the columns stored offset.
                    let sum = _mm512_mask_sub_epi32(sum, ps.signed[c], sum, off);
                    let mut y = _mm512_mul_ps(_mm512_cvtepi32_ps(sum), scale);
                    if accumulate {
                        y = _mm512_add_ps(y, _mm512_maskz_loadu_ps(mask, dst));
                    }
                    _mm512_mask_storeu_ps(dst, mask, y);
                }
            }
        }
    }
}

#[cfg(not(target_arch = "x86_64"))]
mod imp {
    use super::{Block, MatRef, PackedA, PanelScales};

    pub fn detect() -> bool {
        false
    }

    pub unsafe fn pack_a(_: MatRef<'_>, _: usize, _: &mut PackedA) {
        unreachable!("no VNNI on this architecture")
    }

    pub unsafe fn pack_b(_: MatRef<'_>, _: usize, _: usize, _: &mut [u32], _: &mut PanelScales) {
        unreachable!("no VNNI on this architecture")
    }

    pub unsafe fn block<const R: usize>(_: Block<'_>) {
        unreachable!("no VNNI on this architecture")
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    /// `a · b` in f64, element by element.
    fn reference(a: MatRef<'_>, b: MatRef<'_>) -> Vec<f64> {
        let mut out = vec![0.0; a.rows() * b.cols()];
        for i in 0..a.rows() {
            for j in 0..b.cols() {
                out[i * b.cols() + j] = (0..a.cols())
                    .map(|l| a.at(i, l) as f64 * b.at(l, j) as f64)
                    .sum();
            }
        }
        out
    }

    /// Integers in -127..=127 with 127 or -127 in every row (`rows_hold`) or column, so
    /// that quantising them is exact; with `unsigned`, in 0..=255 with 255 in each.
    fn integers(rows: usize, cols: usize, rows_hold: bool, unsigned: bool, seed: u64) -> Vec<f32> {
        let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
        let (lo, hi) = if unsigned { (0, 255) } else { (-127, 127) };
        let mut v: Vec<f32> = (0..rows * cols)
            .map(|_| rng.gen_range(lo..=hi) as f32)
            .collect();
        let held = |i: usize| {
            if i.is_multiple_of(2) || unsigned {
                hi as f32
            } else {
                -hi as f32
            }
        };
        if rows_hold {
            for r in 0..rows {
                v[r * cols + r % cols] = held(r);
            }
        } else {
            for c in 0..cols {
                v[(c % rows) * cols + c] = held(c);
            }
        }
        v
    }

    /// Shapes with every kind of edge: rows past a block of 8, depths past a word of 4,
    /// columns past a register and past a panel, one, two and three registers of columns,
    /// and one panel's rows split into bands (the last two).
    const SHAPES: [(usize, usize, usize); 6] = [
        (8, 32, 48),
        (13, 37, 101),
        (24, 96, 441),
        (9, 33, 50),
        (136, 40, 16),
        (200, 41, 25),
    ];

    #[test]
    fn exactly_quantised_operands_give_the_exact_product() {
        if !available() {
            eprintln!("this CPU has no AVX-512 VNNI: skipped");
            return;
        }
        for (s, &(m, k, n)) in SHAPES.iter().enumerate() {
            let a = integers(m, k, true, false, s as u64);
            // b's columns of both kinds: 0..=255 (no negative value) and -127..=127, side
            // by side in every register (columns alternate between the two).
            let (pos, neg) = (
                integers(k, n, false, true, 100 + s as u64),
                integers(k, n, false, false, 200 + s as u64),
            );
            let b: Vec<f32> = (0..k * n)
                .map(|x| if (x % n) % 3 == 0 { neg[x] } else { pos[x] })
                .collect();
            // a row-major and, as a transposed view of its transpose, column-major.
            let at: Vec<f32> = (0..k * m).map(|x| a[(x % m) * k + x / m]).collect();
            let views = [MatRef::new(&a, m, k), MatRef::new(&at, k, m).t()];
            let want = reference(views[0], MatRef::new(&b, k, n));
            for (v, &av) in views.iter().enumerate() {
                for accumulate in [false, true] {
                    let mut d = vec![if accumulate { 0.5 } else { f32::NAN }; m * n];
                    matmul(
                        &mut d,
                        av,
                        MatRef::new(&b, k, n),
                        accumulate,
                        Parallelism::Rayon(2),
                    );
                    for (x, (&got, &w)) in d.iter().zip(&want).enumerate() {
                        let w = w as f32 + if accumulate { 0.5 } else { 0.0 };
                        assert_eq!(got, w, "{m}×{k}×{n}, view {v}, element {x}");
                    }
                }
            }
        }
    }

    /// Whether `data`'s packing in `form` is kept.
    fn packed(data: &[f32], form: Form) -> bool {
        KEPT.read().unwrap().as_ref().is_some_and(|(map, _)| {
            map.get(&key_of(data))
                .is_some_and(|e| e.packs.iter().any(|(f, _)| *f == form))
        })
    }

    #[test]
    fn kept_weights_are_packed_once_and_give_the_same_products() {
        if !available() {
            eprintln!("this CPU has no AVX-512 VNNI: skipped");
            return;
        }
        let (m, k, n) = (24, 96, 441);
        let mut rng = rand::rngs::StdRng::seed_from_u64(9);
        let a: Vec<f32> = (0..m * k).map(|_| rng.gen_range(-0.2f32..0.2)).collect();
        let b: Vec<f32> = (0..k * n).map(|_| rng.gen_range(-1f32..2.0)).collect();
        let t = candle_core::Tensor::from_vec(a.clone(), (m, k), &candle_core::Device::Cpu)
            .expect("tensor");
        crate::conv::with_slice(&t, "a", |data| {
            // Row-major, and the same elements read as the transpose of a k × m matrix.
            fn forms(x: &[f32], m: usize, k: usize) -> [MatRef<'_>; 2] {
                [MatRef::new(x, m, k), MatRef::new(x, k, m).t()]
            }
            let product = |av: MatRef<'_>| {
                let mut d = vec![0.0; av.rows() * n];
                matmul(
                    &mut d,
                    av,
                    MatRef::new(&b, av.cols(), n),
                    false,
                    Parallelism::Rayon(2),
                );
                d
            };
            // The same values at another address, never kept.
            let want = forms(&a, m, k).map(product);
            assert!(!packed(data, (m, k, k, 1)), "nothing is kept before `keep`");
            keep(&t, data);
            for round in 0..2 {
                for (v, av) in forms(data, m, k).into_iter().enumerate() {
                    assert_eq!(product(av), want[v], "form {v}, round {round}");
                    let (_, rs, cs) = av.raw();
                    assert!(
                        packed(data, (av.rows(), av.cols(), rs, cs)),
                        "form {v} kept"
                    );
                }
            }
            assert!(
                !packed(&a, (m, k, k, 1)),
                "a copy at another address is not kept"
            );
            forget();
            assert!(!packed(data, (m, k, k, 1)), "forget drops every packing");
            assert_eq!(
                product(forms(data, m, k)[0]),
                want[0],
                "and products pack afresh"
            );
            Ok(())
        })
        .expect("slice");
    }

    #[test]
    fn real_operands_stay_within_the_quantisation_error() {
        if !available() {
            eprintln!("this CPU has no AVX-512 VNNI: skipped");
            return;
        }
        let mut rng = rand::rngs::StdRng::seed_from_u64(5);
        for &(m, k, n) in &SHAPES {
            // Activations after a ReLU (non-negative, a zero column among them), weights
            // of both signs.
            let a: Vec<f32> = (0..m * k).map(|_| rng.gen_range(-0.2f32..0.2)).collect();
            let mut b: Vec<f32> = (0..k * n)
                .map(|_| rng.gen_range(-1f32..2.0).max(0.0))
                .collect();
            for l in 0..k {
                b[l * n + n / 2] = 0.0;
            }
            let (am, bm) = (MatRef::new(&a, m, k), MatRef::new(&b, k, n));
            let want = reference(am, bm);
            let mut d = vec![0.0; m * n];
            matmul(&mut d, am, bm, false, Parallelism::None);
            for i in 0..m {
                let amax = (0..k).map(|l| am.at(i, l).abs()).fold(0.0, f32::max) as f64;
                for j in 0..n {
                    let bmax = (0..k).map(|l| bm.at(l, j).abs()).fold(0.0, f32::max) as f64;
                    // Each operand is off by at most half a step (max / 254); the bound
                    // sums that over the depth.
                    let bound: f64 = (0..k)
                        .map(|l| {
                            (am.at(i, l).abs() as f64) * bmax / 254.0
                                + (bm.at(l, j).abs() as f64) * amax / 254.0
                                + amax * bmax / 254.0 / 254.0
                        })
                        .sum::<f64>()
                        + 1e-6;
                    let err = (d[i * n + j] as f64 - want[i * n + j]).abs();
                    assert!(
                        err <= bound,
                        "{m}×{k}×{n} ({i}, {j}): off by {err}, bound {bound}"
                    );
                }
                assert_eq!(d[i * n + n / 2], 0.0, "a zero column gives zeros");
            }
            // The quantisation is not a no-op: some products differ from f32's.
            let off = d
                .iter()
                .zip(&want)
                .filter(|(g, w)| (**g as f64 - **w).abs() > 1e-5)
                .count();
            assert!(
                off > 0,
                "{m}×{k}×{n}: no element differs from the f32 product"
            );
        }
    }
}

//! bf16 matrix products on Intel AMX tiles (Sapphire Rapids and later), for inference.
//!
//! `dst (m × n) = [dst +] a (m × k) · b (k × n)` with `a` and `b` rounded to bf16 (round to
//! nearest even) and every product accumulated in f32 by `TDPBF16PS`. Both operands are
//! packed per call into whole tiles, zero-padded: `a` into 16-row × 32-deep blocks, `b` into
//! 16-column blocks in the "VNNI" layout the instruction wants (pairs of consecutive `k`
//! side by side). The output is computed in 32 × 32 blocks (four accumulator tiles, two `a`
//! and two `b` tiles per 32-deep step) and added into `dst` from a small buffer, so any edge
//! is handled the same way. Packing costs `m·k + k·n` conversions against `m·k·n`
//! multiply-adds, which is why [`worth`] sends products with few columns to the f32 GEMM.
//!
//! The tile registers are configured at the start of every product and released at its
//! end, on whichever thread runs it: nothing of the tile state outlives a call, and rayon
//! may run the column blocks on any of its threads. Linux hands out AMX only to a process
//! that asks (`arch_prctl(ARCH_REQ_XCOMP_PERM, XFEATURE_XTILEDATA)`); [`available`] asks
//! once and says whether it was granted and the CPU has AMX-BF16.

use crate::mat::{MatRef, SyncPtr};
use gemm::Parallelism;
use rayon::prelude::*;

/// Rows and depth of one `a` tile, columns of one `b` tile.
const TR: usize = 16;
const TK: usize = 32;
/// Elements (u16) of one packed tile: 16 rows of 64 bytes.
const TILE: usize = TR * TK;

/// Whether this CPU has AMX-BF16 and the OS let this process use its tiles.
pub fn available() -> bool {
    static OK: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *OK.get_or_init(imp::request)
}

/// Whether a product of this shape goes to the tiles: wide enough that packing both
/// operands is small beside the product itself.
pub fn worth(m: usize, k: usize, n: usize) -> bool {
    m >= 8 && k >= 16 && n >= 64
}

/// f32 → bf16, round to nearest even (NaN stays NaN).
#[inline]
fn bf16(x: f32) -> u16 {
    let b = x.to_bits();
    if x.is_nan() {
        return ((b >> 16) | 0x40) as u16;
    }
    ((b + 0x7fff + ((b >> 16) & 1)) >> 16) as u16
}

/// The value a bf16 product sees for `x`.
pub fn round_bf16(x: f32) -> f32 {
    f32::from_bits((bf16(x) as u32) << 16)
}

/// Runs `f(block index, block)` over `blocks` chunks of `p`, on every thread or on this one.
fn each_block(p: &mut [u16], len: usize, par: Parallelism, f: impl Fn(usize, &mut [u16]) + Sync) {
    match par {
        Parallelism::Rayon(t) if t > 1 => {
            p.par_chunks_mut(len).enumerate().for_each(|(i, c)| f(i, c))
        }
        _ => p.chunks_mut(len).enumerate().for_each(|(i, c)| f(i, c)),
    }
}

thread_local! {
    /// The packed operands of this thread's last product, kept for the next one (so that
    /// each product neither allocates nor zeroes megabytes: every packer writes or zeroes
    /// all of its blocks itself).
    static PACKED: std::cell::RefCell<(Vec<u16>, Vec<u16>)> =
        const { std::cell::RefCell::new((Vec::new(), Vec::new())) };
}

/// `buf` at least `len` long, its contents stale.
fn reuse(buf: &mut Vec<u16>, len: usize) -> &mut [u16] {
    if buf.len() < len {
        buf.resize(len, 0);
    }
    &mut buf[..len]
}

/// `a` packed into `p`: for each 16-row block, its `kb` tiles of 16 × 32 (row-major,
/// zero-padded).
fn pack_a(a: MatRef<'_>, kb: usize, par: Parallelism, p: &mut [u16]) {
    let (_, rs, cs) = a.raw();
    each_block(p, kb * TILE, par, |ib, blk| {
        // The block's rows inside the matrix.
        let h = TR.min(a.rows().saturating_sub(ib * TR));
        if h < TR || cs != 1 {
            // Rows past the matrix, and (column-wise packing) the depth past it.
            blk.fill(0);
        }
        if h == 0 {
            return;
        }
        if cs == 1 {
            // SAFETY: `available` checked AVX-512 BF16; `blk` holds `kb` tiles.
            unsafe { imp::pack_a_rows(a, ib * TR, h, kb, blk) }
        } else if rs == 1 {
            // SAFETY: as above.
            unsafe { imp::pack_a_columns(a, ib * TR, h, kb, blk) }
        } else {
            for r in 0..h {
                for k in 0..a.cols() {
                    blk[(k / TK) * TILE + r * TK + k % TK] = bf16(a.at(ib * TR + r, k));
                }
            }
        }
    });
}

/// `b` packed into `p`: for each 16-column block, its `kb` tiles of 16 rows of pairs
/// (element (k, j) at row `(k % 32) / 2`, position `2·j + k % 2`), zero-padded.
fn pack_b(b: MatRef<'_>, kb: usize, par: Parallelism, p: &mut [u16]) {
    let (_, _, cs) = b.raw();
    let k = b.rows();
    each_block(p, kb * TILE, par, |jb, blk| {
        let j0 = jb * TR;
        if j0 >= b.cols() || cs != 1 {
            blk.fill(0);
        } else {
            // The pairs of rows past the depth, in the last tile.
            blk[(kb - 1) * TILE + (k - (kb - 1) * TK).div_ceil(2) * TK..].fill(0);
        }
        if j0 >= b.cols() {
            return;
        }
        if cs == 1 {
            // SAFETY: `available` checked AVX-512 BF16; `blk` holds `kb` tiles.
            unsafe { imp::pack_b_rows(b, j0, blk) }
        } else {
            for k in 0..b.rows() {
                let base = (k / TK) * TILE + ((k % TK) / 2) * TK + k % 2;
                for c in 0..TR.min(b.cols() - j0) {
                    blk[base + 2 * c] = bf16(b.at(k, j0 + c));
                }
            }
        }
    });
}

/// `dst (m × n, row-major) = [dst +] a · b` in bf16 × bf16 → f32 on AMX tiles.
/// Call only where [`available`] is true.
pub fn matmul(dst: &mut [f32], a: MatRef<'_>, b: MatRef<'_>, accumulate: bool, par: Parallelism) {
    let (m, k, n) = (a.rows(), a.cols(), b.cols());
    assert!(available(), "AMX tiles are not available");
    assert_eq!(b.rows(), k, "inner dimensions differ");
    assert_eq!(dst.len(), m * n, "destination has the wrong size");
    if m == 0 || n == 0 {
        return;
    }
    let (mb, kb, nb) = (
        m.div_ceil(2 * TR) * 2,
        k.div_ceil(TK),
        n.div_ceil(2 * TR) * 2,
    );
    // Taken out while in use: a product that rayon runs on this thread while this one
    // waits finds none and makes its own.
    let (mut pa, mut pb) = PACKED.with_borrow_mut(std::mem::take);
    let a_tiles = reuse(&mut pa, mb * kb * TILE);
    pack_a(a, kb, par, a_tiles);
    let b_tiles = reuse(&mut pb, nb * kb * TILE);
    pack_b(b, kb, par, b_tiles);
    products(dst, (&pa, &pb), (m, n, mb, kb, nb), accumulate, par);
    PACKED.with_borrow_mut(|kept| *kept = (pa, pb));
}

/// `dst = [dst +] a · b` from the packed operands, one task per 32-column block.
fn products(
    dst: &mut [f32],
    (pa, pb): (&[u16], &[u16]),
    (m, n, mb, kb, nb): (usize, usize, usize, usize, usize),
    accumulate: bool,
    par: Parallelism,
) {
    // One task per 32-column block (its rows of `dst` are strided, so each task writes
    // through a raw pointer into its own columns only).
    let out = SyncPtr(dst.as_mut_ptr());
    let block = |jb: usize| {
        let mut acc = [0f32; 4 * TILE / 2]; // 32 × 32 f32
        let out = &out;
        imp::with_tiles(|| {
            for ib in 0..mb / 2 {
                // SAFETY: the tile pointers address whole packed tiles inside `pa` / `pb`
                // (blocks `ib·2 + {0,1}`, `jb·2 + {0,1}`, each `kb` tiles), and `acc` holds
                // 32 rows of 32 f32.
                unsafe {
                    imp::block(
                        pa.as_ptr().add(2 * ib * kb * TILE),
                        pa.as_ptr().add((2 * ib + 1) * kb * TILE),
                        pb.as_ptr().add(2 * jb * kb * TILE),
                        pb.as_ptr().add((2 * jb + 1) * kb * TILE),
                        kb,
                        acc.as_mut_ptr(),
                    );
                }
                let (i0, j0) = (ib * 2 * TR, jb * 2 * TR);
                for r in 0..(2 * TR).min(m - i0.min(m)) {
                    let w = (2 * TR).min(n - j0);
                    // SAFETY: row i0 + r < m, columns j0..j0 + w < n of an m × n buffer;
                    // no other task writes these columns.
                    let row =
                        unsafe { std::slice::from_raw_parts_mut(out.0.add((i0 + r) * n + j0), w) };
                    let src = &acc[r * 2 * TR..r * 2 * TR + w];
                    if accumulate {
                        row.iter_mut().zip(src).for_each(|(d, s)| *d += s);
                    } else {
                        row.copy_from_slice(src);
                    }
                }
            }
        });
    };
    match par {
        Parallelism::Rayon(t) if t > 1 && nb > 2 => (0..nb / 2).into_par_iter().for_each(block),
        _ => (0..nb / 2).for_each(block),
    }
}

#[cfg(all(target_arch = "x86_64", target_os = "linux"))]
mod imp {
    use std::arch::asm;

    /// The tile configuration: palette 1; tmm0–3 accumulators (16 × 16 f32), tmm4–5 `a`
    /// tiles and tmm6–7 `b` tiles (16 rows of 64 bytes each).
    #[repr(C, align(64))]
    struct Config {
        palette: u8,
        start_row: u8,
        reserved: [u8; 14],
        colsb: [u16; 16],
        rows: [u8; 16],
    }

    const CONFIG: Config = Config {
        palette: 1,
        start_row: 0,
        reserved: [0; 14],
        colsb: [64, 64, 64, 64, 64, 64, 64, 64, 0, 0, 0, 0, 0, 0, 0, 0],
        rows: [16, 16, 16, 16, 16, 16, 16, 16, 0, 0, 0, 0, 0, 0, 0, 0],
    };

    /// CPUID leaf 7: AMX-BF16 (EDX bit 22) and AMX-TILE (bit 24), AVX-512 BF16 for the
    /// packing; then the permission.
    pub fn request() -> bool {
        let leaf = std::arch::x86_64::__cpuid_count(7, 0);
        if leaf.edx & (1 << 22) == 0
            || leaf.edx & (1 << 24) == 0
            || !std::arch::is_x86_feature_detected!("avx512bf16")
            || !std::arch::is_x86_feature_detected!("avx512bw")
        {
            return false;
        }
        const SYS_ARCH_PRCTL: i64 = 158;
        const ARCH_REQ_XCOMP_PERM: i64 = 0x1023;
        const XFEATURE_XTILEDATA: i64 = 18;
        let ret: i64;
        // SAFETY: arch_prctl takes two integers and touches no memory of ours.
        unsafe {
            asm!(
                "syscall",
                inlateout("rax") SYS_ARCH_PRCTL => ret,
                in("rdi") ARCH_REQ_XCOMP_PERM,
                in("rsi") XFEATURE_XTILEDATA,
                lateout("rcx") _,
                lateout("r11") _,
                options(nostack),
            );
        }
        ret == 0
    }

    use super::{MatRef, TILE, TK, TR};
    use crate::mat::lanes;
    use std::arch::x86_64::*;

    /// 32 bf16, `lo`'s 16 values then `hi`'s.
    #[target_feature(enable = "avx512f,avx512bw,avx512bf16")]
    fn bf16x32(lo: __m512, hi: __m512) -> __m512i {
        // SAFETY: __m512bh and __m512i are both 64 plain bytes.
        unsafe { std::mem::transmute(_mm512_cvtne2ps_pbh(hi, lo)) }
    }

    /// The same, interleaved: `[x0 y0 x1 y1 …]` for `lo = x`, `hi = y`.
    #[target_feature(enable = "avx512f,avx512bw,avx512bf16")]
    fn pairs(lo: __m512, hi: __m512) -> __m512i {
        let idx = _mm512_set_epi16(
            31, 15, 30, 14, 29, 13, 28, 12, 27, 11, 26, 10, 25, 9, 24, 8, 23, 7, 22, 6, 21, 5, 20,
            4, 19, 3, 18, 2, 17, 1, 16, 0,
        );
        _mm512_permutexvar_epi16(idx, bf16x32(lo, hi))
    }

    /// Up to 16 f32 from `p`, the lanes past `n` zero (and never read).
    ///
    /// # Safety
    /// `p..p + min(n, 16)` readable.
    #[target_feature(enable = "avx512f")]
    unsafe fn load(p: *const f32, n: usize) -> __m512 {
        unsafe { _mm512_maskz_loadu_ps(lanes(n), p) }
    }

    /// [`load`] of a slice's first (up to) 16 values, or zeros where there is none.
    #[target_feature(enable = "avx512f")]
    fn load_or_zero(v: Option<&[f32]>) -> __m512 {
        match v {
            // SAFETY: the slice's `len()` values are readable.
            Some(v) => unsafe { load(v.as_ptr(), v.len()) },
            None => _mm512_setzero_ps(),
        }
    }

    /// The `h` rows from row `i0` of a row-contiguous `a`: 32 values of a row per tile row.
    ///
    /// # Safety
    /// AVX-512 BF16 available; `blk` holds `kb` tiles.
    #[target_feature(enable = "avx512f,avx512bw,avx512bf16")]
    pub unsafe fn pack_a_rows(a: MatRef<'_>, i0: usize, h: usize, kb: usize, blk: &mut [u16]) {
        let (data, rs, _) = a.raw();
        let k = a.cols();
        assert!(blk.len() >= kb * TILE && k <= kb * TK && h <= TR);
        for r in 0..h {
            let row = &data[(i0 + r) * rs..(i0 + r) * rs + k];
            for (t, part) in row.chunks(TK).enumerate() {
                let (lo, hi) = part.split_at(part.len().min(16));
                let v = bf16x32(
                    load_or_zero(Some(lo)),
                    load_or_zero((!hi.is_empty()).then_some(hi)),
                );
                // SAFETY: tile `t`, row `r` of `blk` is 64 writable bytes.
                unsafe { _mm512_storeu_si512(blk.as_mut_ptr().add(t * TILE + r * TK).cast(), v) };
            }
        }
    }

    /// The `h` rows from row `i0` of a column-contiguous `a` (a transposed row-major
    /// matrix): two columns' values at a time, interleaved, scattered down the rows.
    ///
    /// # Safety
    /// AVX-512 BF16 available; `blk` holds `kb` tiles.
    #[target_feature(enable = "avx512f,avx512bw,avx512bf16")]
    pub unsafe fn pack_a_columns(a: MatRef<'_>, i0: usize, h: usize, kb: usize, blk: &mut [u16]) {
        let (data, _, cs) = a.raw();
        let k = a.cols();
        assert!(blk.len() >= kb * TILE && k <= kb * TK && h <= TR);
        // Row r of a tile is 16 u32 (pairs) further on.
        let rows = _mm512_set_epi32(
            240, 224, 208, 192, 176, 160, 144, 128, 112, 96, 80, 64, 48, 32, 16, 0,
        );
        // (Written out rather than through `load_or_zero`: this loop is hot, and the
        // helper's form measured twice as slow here.)
        for l in (0..k).step_by(2) {
            let c0 = &data[i0 + l * cs..i0 + l * cs + h];
            unsafe {
                let lo = load(c0.as_ptr(), h);
                let hi = if l + 1 < k {
                    let c1 = &data[i0 + (l + 1) * cs..i0 + (l + 1) * cs + h];
                    load(c1.as_ptr(), h)
                } else {
                    _mm512_setzero_ps()
                };
                let base = blk.as_mut_ptr().add((l / TK) * TILE + l % TK).cast::<i32>();
                _mm512_mask_i32scatter_epi32::<4>(base, lanes(h), rows, pairs(lo, hi));
            }
        }
    }

    /// The 16-column block from column `j0` of a row-contiguous `b`, in pairs of rows.
    ///
    /// # Safety
    /// AVX-512 BF16 available; `blk` holds the tiles of `b.rows()` rows.
    #[target_feature(enable = "avx512f,avx512bw,avx512bf16")]
    pub unsafe fn pack_b_rows(b: MatRef<'_>, j0: usize, blk: &mut [u16]) {
        let (data, rs, _) = b.raw();
        let (k, w) = (b.rows(), TR.min(b.cols() - j0));
        assert!(blk.len() >= k.div_ceil(TK) * TILE);
        // (Written out like `pack_a_columns`' loop, for the same reason.)
        for k0 in (0..k).step_by(2) {
            let r0 = &data[k0 * rs + j0..k0 * rs + j0 + w];
            unsafe {
                let lo = load(r0.as_ptr(), w);
                let hi = if k0 + 1 < k {
                    let r1 = &data[(k0 + 1) * rs + j0..(k0 + 1) * rs + j0 + w];
                    load(r1.as_ptr(), w)
                } else {
                    _mm512_setzero_ps()
                };
                let dst = blk
                    .as_mut_ptr()
                    .add((k0 / TK) * TILE + ((k0 % TK) / 2) * TK);
                _mm512_storeu_si512(dst.cast(), pairs(lo, hi));
            }
        }
    }

    /// Runs `f` with the tiles configured, releasing them after.
    pub fn with_tiles(f: impl FnOnce()) {
        // SAFETY: only called once `request` succeeded; the configuration is valid for
        // palette 1 and aligned; `tilerelease` returns the tile state to its initial one.
        unsafe { asm!("ldtilecfg [{0}]", in(reg) &CONFIG, options(nostack, readonly)) };
        f();
        unsafe { asm!("tilerelease", options(nostack, nomem)) };
    }

    /// One 32 × 32 output block: `acc = [a0; a1] · [b0 b1]` over `kb` packed 32-deep steps.
    ///
    /// # Safety
    /// Tiles configured ([`with_tiles`]); each of `a0, a1, b0, b1` points to `kb`
    /// consecutive packed tiles (1 KiB each); `acc` to 1,024 writable f32.
    pub unsafe fn block(
        a0: *const u16,
        a1: *const u16,
        b0: *const u16,
        b1: *const u16,
        kb: usize,
        acc: *mut f32,
    ) {
        const STEP: usize = super::TILE;
        unsafe {
            asm!(
                "tilezero tmm0",
                "tilezero tmm1",
                "tilezero tmm2",
                "tilezero tmm3",
                options(nostack, nomem)
            );
            for s in 0..kb {
                asm!(
                    "tileloadd tmm4, [{a0} + {ld}*1]",
                    "tileloadd tmm5, [{a1} + {ld}*1]",
                    "tileloadd tmm6, [{b0} + {ld}*1]",
                    "tileloadd tmm7, [{b1} + {ld}*1]",
                    "tdpbf16ps tmm0, tmm4, tmm6",
                    "tdpbf16ps tmm1, tmm4, tmm7",
                    "tdpbf16ps tmm2, tmm5, tmm6",
                    "tdpbf16ps tmm3, tmm5, tmm7",
                    a0 = in(reg) a0.add(s * STEP),
                    a1 = in(reg) a1.add(s * STEP),
                    b0 = in(reg) b0.add(s * STEP),
                    b1 = in(reg) b1.add(s * STEP),
                    ld = in(reg) 64usize,
                    options(nostack, readonly),
                );
            }
            asm!(
                "tilestored [{c} + {ld}*1], tmm0",
                "tilestored [{c1} + {ld}*1], tmm1",
                "tilestored [{c2} + {ld}*1], tmm2",
                "tilestored [{c3} + {ld}*1], tmm3",
                c = in(reg) acc,
                c1 = in(reg) acc.add(16),
                c2 = in(reg) acc.add(16 * 32),
                c3 = in(reg) acc.add(16 * 32 + 16),
                ld = in(reg) 128usize,
                options(nostack),
            );
        }
    }
}

#[cfg(not(all(target_arch = "x86_64", target_os = "linux")))]
mod imp {
    use super::MatRef;

    pub fn request() -> bool {
        false
    }
    pub unsafe fn pack_a_rows(_: MatRef<'_>, _: usize, _: usize, _: usize, _: &mut [u16]) {
        unreachable!("AMX is never available here")
    }
    pub unsafe fn pack_a_columns(_: MatRef<'_>, _: usize, _: usize, _: usize, _: &mut [u16]) {
        unreachable!("AMX is never available here")
    }
    pub unsafe fn pack_b_rows(_: MatRef<'_>, _: usize, _: &mut [u16]) {
        unreachable!("AMX is never available here")
    }
    pub fn with_tiles(_: impl FnOnce()) {
        unreachable!("AMX is never available here")
    }
    pub unsafe fn block(
        _: *const u16,
        _: *const u16,
        _: *const u16,
        _: *const u16,
        _: usize,
        _: *mut f32,
    ) {
        unreachable!("AMX is never available here")
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mat::MatRef;

    fn values(n: usize, seed: u64) -> Vec<f32> {
        let mut s = seed
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (0..n)
            .map(|_| {
                s = s
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                ((s >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
            })
            .collect()
    }

    /// The exact product of the bf16-rounded operands, in f64.
    fn reference(a: MatRef<'_>, b: MatRef<'_>) -> Vec<f64> {
        let (m, k, n) = (a.rows(), a.cols(), b.cols());
        let mut d = vec![0f64; m * n];
        for i in 0..m {
            for j in 0..n {
                d[i * n + j] = (0..k)
                    .map(|l| round_bf16(a.at(i, l)) as f64 * round_bf16(b.at(l, j)) as f64)
                    .sum();
            }
        }
        d
    }

    #[test]
    fn rounding_is_to_nearest_even() {
        assert_eq!(round_bf16(1.0), 1.0);
        // 1 + 2^-8 is halfway between 1 and 1 + 2^-7: ties go to the even mantissa (1).
        assert_eq!(round_bf16(1.0 + 1.0 / 256.0), 1.0);
        assert_eq!(round_bf16(1.0 + 3.0 / 256.0), 1.0 + 4.0 / 256.0);
        assert_eq!(round_bf16(-2.5), -2.5);
        assert!(round_bf16(f32::NAN).is_nan());
        assert_eq!(round_bf16(f32::INFINITY), f32::INFINITY);
    }

    #[test]
    fn tiles_compute_the_product_of_the_rounded_operands() {
        if !available() {
            eprintln!("no AMX here: skipped");
            return;
        }
        // Shapes with every kind of edge: rows, depth and columns below, at and past a
        // tile; transposed and strided views; accumulation; one and several threads.
        for &(m, k, n) in &[
            (1, 1, 1),
            (8, 16, 64),
            (16, 32, 32),
            (24, 80, 1764),
            (33, 47, 65),
            (96, 768, 100),
            (192, 1728, 75),
        ] {
            let av = values(m * k, (m * 31 + k) as u64);
            let bv = values(k * n, (k * 17 + n) as u64);
            // Each operand row-major, or a transposed view (column-contiguous).
            for (ta, tb) in [(false, false), (true, false), (false, true), (true, true)] {
                let a = if ta {
                    MatRef::new(&av, k, m).t()
                } else {
                    MatRef::new(&av, m, k)
                };
                let b = if tb {
                    MatRef::new(&bv, n, k).t()
                } else {
                    MatRef::new(&bv, k, n)
                };
                let want = reference(a, b);
                for par in [Parallelism::None, Parallelism::Rayon(2)] {
                    let mut d = vec![0.5f32; m * n];
                    matmul(&mut d, a, b, true, par);
                    for (x, w) in d.iter().zip(&want) {
                        // f32 accumulation of k exact bf16 products.
                        let tol = 1e-5 * (k as f64).sqrt() * (1.0 + w.abs());
                        assert!(
                            ((*x as f64) - 0.5 - w).abs() <= tol,
                            "{m}×{k}×{n} ({ta}, {tb}): {x} vs {}",
                            w + 0.5
                        );
                    }
                }
            }
        }
    }
}

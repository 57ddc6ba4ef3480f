//! Fast CPU convolutions for candle.
//!
//! candle 0.11's CPU `conv_transpose2d` is a direct loop and its conv2d backward is built
//! from it, which makes the GATS nets several times slower than PyTorch on the same
//! threads. This crate provides `conv2d` and `conv_transpose2d` as candle custom ops —
//! im2col / col2im around the `gemm` crate's f32 GEMM, parallel over the batch — with
//! their backward passes, and drop-in [`Conv2d`] / [`ConvTranspose2d`] modules that keep
//! candle-nn's parameter names and initialisation (checkpoints are interchangeable).
//!
//! Anything the kernels do not cover (other devices, other dtypes, dilation, groups)
//! goes to candle's own ops, so the same model code runs on CUDA. Set
//! `GATS_KERNELS=candle` (or call [`set_enabled`]) to force candle's ops everywhere, e.g.
//! to compare the two.

mod act;
pub mod amx;
mod conv;
pub mod geom;
mod linear;
mod mat;
mod modules;
mod norm;
mod spectral;
mod tree;
mod update;
pub mod vnni;

pub use act::{leaky_relu, relu};
pub use conv::{conv2d, conv2d_relu, conv_transpose2d};
pub use linear::linear;
pub use modules::{Conv2d, ConvTranspose2d, Linear};
pub use norm::GroupNorm;
pub use spectral::spectral_divide;
pub use tree::children_sum;
pub use update::update_in_place;

use std::sync::atomic::{AtomicU8, Ordering};

/// 0: not yet read from the environment, 1: on, 2: off.
static ENABLED: AtomicU8 = AtomicU8::new(0);

/// Whether the fast kernels are used (default: yes, unless `GATS_KERNELS=candle`).
pub fn enabled() -> bool {
    match ENABLED.load(Ordering::Relaxed) {
        1 => true,
        2 => false,
        _ => {
            let on = std::env::var("GATS_KERNELS").map_or(true, |v| v != "candle");
            ENABLED.store(if on { 1 } else { 2 }, Ordering::Relaxed);
            on
        }
    }
}

/// Turns the fast kernels on or off for the whole process.
pub fn set_enabled(on: bool) {
    ENABLED.store(if on { 1 } else { 2 }, Ordering::Relaxed);
}

/// The arithmetic of the kernels' matrix products.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Precision {
    /// f32 operands and accumulation (the default; what training uses).
    F32,
    /// Operands rounded to bf16, products accumulated in f32, on AMX tiles
    /// ([`amx`]): for inference. Products too narrow to pay for packing stay f32.
    Bf16,
    /// Operands quantised to int8 (a scale per row of the left operand, per column of
    /// the right), products summed in i32, on AVX-512 VNNI ([`vnni`]): for inference.
    /// Products too narrow to pay for quantising stay f32.
    Int8,
}

/// 0: not yet read from the environment, 1: f32, 2: bf16, 3: int8.
static PRECISION: AtomicU8 = AtomicU8::new(0);

/// The precision of every matrix product of the process from now on. `Bf16` needs AMX
/// ([`amx::available`]), `Int8` AVX-512 VNNI ([`vnni::available`]); without them this
/// returns `false` and the products stay f32. Gradients computed under either are theirs
/// too: set it for inference only.
pub fn set_precision(p: Precision) -> bool {
    let ok = match p {
        Precision::F32 => true,
        Precision::Bf16 => amx::available(),
        Precision::Int8 => vnni::available(),
    };
    let code = match (ok, p) {
        (true, Precision::Bf16) => 2,
        (true, Precision::Int8) => 3,
        _ => 1,
    };
    PRECISION.store(code, Ordering::Relaxed);
    // Weights may change under another precision (training): packings kept under int8
    // are made again.
    vnni::forget();
    ok
}

/// The precision in effect: [`set_precision`]'s, else `GATS_PRECISION` (`bf16`, `int8`
/// or `f32`, the default).
pub fn precision() -> Precision {
    match PRECISION.load(Ordering::Relaxed) {
        1 => Precision::F32,
        2 => Precision::Bf16,
        3 => Precision::Int8,
        _ => {
            let want = match std::env::var("GATS_PRECISION").as_deref() {
                Ok("bf16") => Precision::Bf16,
                Ok("int8") => Precision::Int8,
                _ => Precision::F32,
            };
            set_precision(want);
            precision()
        }
    }
}

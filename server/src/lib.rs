//! gats-server: GATS as a learned simulator, in layers (each uses only those above it):
//!
//! - [`env`]: the real ALE Pong env with Gymnasium's Atari semantics, the object
//!   detector. No nets.
//! - [`plan`]: the paper's blocks as traits (`Dynamics`, `RewardModel`, `ValueFn`,
//!   `WorldModel`, `Planner`), the planners, the emulator oracle, copying.
//! - [`nets`] and [`ckpt`]: the candle nets, their shapes, the served bundle and its
//!   loading, the GDM's serve latent (which reads the env's object detector).
//! - [`sim`]: what a server hosts: the `Simulator` trait, its three built-in models
//!   (nets, emulator, copy) and the dream env over any of them.
//! - [`serve`]: session kinds behind a trait, a thin router, Zenoh. Never uses [`learn`].
//! - [`learn`]: the trainer (replay, optimisers, Algorithm 1, eval, recipe stages, plots).

pub mod ckpt;
pub mod env;
pub mod learn;
pub mod nets;
pub mod plan;
pub mod serve;
pub mod sim;

/// Logs to stderr at the levels `RUST_LOG` names, else at `default` (an `EnvFilter`
/// directive such as `info`). Call once, early in `main` of a binary.
pub fn init_logging(default: &str) {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| default.into()),
        )
        .with_writer(std::io::stderr)
        .init();
}

/// Keeps freed memory mapped instead of returning it to the OS within milliseconds
/// (mimalloc's default purge delay): a training or serving step frees and reallocates the
/// same multi-megabyte tensors every time, and re-faulting those pages (the kernel zeroes
/// each one) cost up to half of a train step. Call first thing in `main` of a binary that
/// uses mimalloc as its global allocator.
pub fn keep_freed_memory() {
    // `mi_option_purge_delay` (mimalloc.h): the same index in v2 and in v3, which
    // libmimalloc-sys 0.1.49 builds by default; it names the options before and after it
    // but not this one.
    const MI_OPTION_PURGE_DELAY: libmimalloc_sys::mi_option_t = 15;
    // SAFETY: setting a mimalloc option is a plain store; -1 means "never purge".
    unsafe { libmimalloc_sys::mi_option_set(MI_OPTION_PURGE_DELAY, -1) };
    debug_assert_eq!(
        unsafe { libmimalloc_sys::mi_option_get(MI_OPTION_PURGE_DELAY) },
        -1
    );
}

//! gats-server: the environments gats serves and the Zenoh service that serves them.
//!
//! - [`env`]: the real ALE Pong env with Gymnasium's Atari semantics.
//! - [`serve`]: sessions, request handling and the Zenoh queryable.

pub mod blocks;
pub mod ckpt;
pub mod env;
pub mod learn;
pub mod nets;
pub mod plan;
pub mod serve;

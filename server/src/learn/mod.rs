//! Learning: the replay buffer, optimisers, the agent's nets and updates, the GATS(H)
//! training loop (Algorithm 1), evaluation, and pictures.

pub mod config;
pub mod meta;
pub mod metrics;
pub mod nets;
pub mod optim;
pub mod plancheck;
pub mod plot;
pub mod replay;
pub mod stages;

pub use config::Config;
pub use meta::{Meta, RunCheckpoint};
pub mod eval;
pub mod train;

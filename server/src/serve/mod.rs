//! The service: session kinds behind one trait, the session table, a transport-free
//! router, and the Zenoh queryable.

pub mod admission;
pub mod errors;
pub mod events;
pub mod handler;
pub mod session;
pub mod sessions;
pub mod viewer;
pub mod zenoh;

pub use handler::{Limits, Service, CREATE_LANE, MAX_BATCH_THREADS};
pub use zenoh::{
    serve, shutdown_signal, zenoh_config, ZenohOptions, DEFAULT_ENDPOINT, SERVER_LEASE_MS,
};

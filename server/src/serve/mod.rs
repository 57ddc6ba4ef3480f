//! The service: sessions, transport-free request handling, and the Zenoh queryable.

pub mod dream;
pub mod handler;
pub mod model;
pub mod sessions;
pub mod zenoh;

pub use handler::{Limits, Service};
pub use zenoh::{serve, shutdown_signal, zenoh_config, ZenohOptions, DEFAULT_ENDPOINT};

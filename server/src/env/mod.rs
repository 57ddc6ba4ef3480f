//! The real Atari environment: ALE wrapper, ROM checks, Gymnasium-exact preprocessing.

pub mod ale;
pub mod atari;
pub mod objects;
pub mod resize;
pub mod rom;

pub use atari::{AtariEnv, EnvError, Step};
pub use objects::Objects;
pub use rom::{Rom, RomError};

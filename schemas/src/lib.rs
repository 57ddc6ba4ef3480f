//! The gats wire protocol: every request, reply and error body exchanged between a
//! `gats-serve` server and its clients, the key expressions they travel on, and the
//! protocol version. `PROTOCOL.md` beside this crate is the human spec; the golden
//! MessagePack files under `vectors/` pin the exact bytes for both Rust and Python.
//!
//! Encoding: MessagePack with structs as maps keyed by field name
//! ([`encode`] / [`decode`]). Optional request fields are omitted when absent.
//! Requests reject unknown fields (a misspelt option is an error, never ignored);
//! clients ignore unknown reply fields, so servers may add reply fields within a
//! protocol version.

use serde::{de::DeserializeOwned, Serialize};

mod keys;
mod messages;

pub use keys::*;
pub use messages::*;

/// Version of the wire protocol. Bumped on any change that an old peer would misread.
pub const PROTOCOL_VERSION: u32 = 2;

/// `BatchRequest::newest_frame`: step results carry each session's newest frame alone.
pub const NEWEST_FRAME: &str = "newest_frame";

/// The optional request fields this version of the protocol has added since
/// [`PROTOCOL_VERSION`] was last bumped, as a server of this crate lists them in
/// `InfoReply::features`.
pub const FEATURES: &[&str] = &[NEWEST_FRAME];

/// [`FEATURES`] as `InfoReply::features` carries them.
pub fn features() -> Vec<String> {
    FEATURES.iter().map(|f| f.to_string()).collect()
}

/// Why a payload could not be turned into a message.
#[derive(Debug, thiserror::Error)]
pub enum CodecError {
    /// The bytes are not valid MessagePack, or do not have the message's shape.
    #[error("cannot decode {what}: {source}")]
    Decode {
        /// The message type that was expected.
        what: &'static str,
        /// The decoder's own explanation.
        source: rmp_serde::decode::Error,
    },
    /// The value could not be encoded (never happens for the types of this crate).
    #[error("cannot encode: {0}")]
    Encode(#[from] rmp_serde::encode::Error),
}

/// Encodes a message as MessagePack, structs as maps keyed by field name.
pub fn encode<T: Serialize>(value: &T) -> Result<Vec<u8>, CodecError> {
    Ok(rmp_serde::to_vec_named(value)?)
}

/// Decodes a message from MessagePack.
pub fn decode<T: DeserializeOwned>(bytes: &[u8]) -> Result<T, CodecError> {
    rmp_serde::from_slice(bytes).map_err(|source| CodecError::Decode {
        what: short_type_name::<T>(),
        source,
    })
}

fn short_type_name<T>() -> &'static str {
    let full = std::any::type_name::<T>();
    full.rsplit("::").next().unwrap_or(full)
}

/// Checks that `bytes` decode to `T` and re-encode to exactly the same bytes.
/// Used by the golden-vector tests; public so that other crates can reuse it.
pub fn roundtrips_exactly<T: Serialize + DeserializeOwned>(
    bytes: &[u8],
) -> Result<bool, CodecError> {
    let value: T = decode(bytes)?;
    Ok(encode(&value)? == bytes)
}

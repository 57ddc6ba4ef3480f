//! Typed error replies and the request codec: nothing here panics on client data.

use crate::env::EnvError;
use gats_schemas::*;
use serde::de::DeserializeOwned;

/// A reply body or a typed error.
pub type Reply = Result<Vec<u8>, ErrorBody>;

/// An error body.
pub fn err(code: ErrorCode, message: impl Into<String>) -> ErrorBody {
    ErrorBody::new(code, message)
}

/// Decodes a request body. Bodies must be MessagePack maps: rmp-serde would also take
/// a struct as an array of its fields, which would make field order part of the protocol.
pub fn parse<T: DeserializeOwned>(payload: &[u8]) -> Result<T, ErrorBody> {
    match payload.first() {
        Some(0x80..=0x8f | 0xde | 0xdf) => {}
        Some(_) => {
            return Err(err(
                ErrorCode::BadRequest,
                "a request body must be a MessagePack map",
            ))
        }
        None => {
            return Err(err(
                ErrorCode::BadRequest,
                "empty payload: a request body must be a MessagePack map",
            ))
        }
    }
    decode(payload).map_err(|e| err(ErrorCode::BadRequest, e.to_string()))
}

/// Encodes a reply.
pub fn reply<T: serde::Serialize>(value: &T) -> Reply {
    encode(value).map_err(|e| err(ErrorCode::Internal, e.to_string()))
}

/// An env refusal as its typed error.
pub fn env_error(e: EnvError) -> ErrorBody {
    let code = match e {
        EnvError::InvalidOption(_) => ErrorCode::InvalidArgument,
        EnvError::InvalidAction { .. } => ErrorCode::InvalidAction,
        EnvError::NeedsReset(_) => ErrorCode::NeedsReset,
    };
    err(code, e.to_string())
}

/// A model's failure as its typed error: shed work is `overloaded` (retry), the rest
/// `internal`.
pub fn block_error(e: crate::plan::BlockError) -> ErrorBody {
    match e {
        crate::plan::BlockError::Overloaded(m) => err(ErrorCode::Overloaded, m),
        e => err(ErrorCode::Internal, e.to_string()),
    }
}

/// The lane is full.
pub fn overloaded(lane: &str, max: usize) -> ErrorBody {
    err(
        ErrorCode::Overloaded,
        format!("the server is running its maximum of {max} {lane} requests; retry shortly"),
    )
}

/// No session with that id.
pub fn unknown_env(id: u64) -> ErrorBody {
    err(
        ErrorCode::UnknownEnv,
        format!("no env {id} (never created, closed, or closed after idling)"),
    )
}

/// The session table, or the client's share of it, is full.
pub fn too_many(full: super::sessions::Full) -> ErrorBody {
    use super::sessions::Full;
    let message = match full {
        Full::Table(max) => {
            format!("the server holds its maximum of {max} sessions; close one first")
        }
        Full::Client(max) => format!(
            "this client holds its maximum of {max} sessions (--max-sessions-per-client); \
             close one first"
        ),
    };
    err(ErrorCode::TooManySessions, message)
}

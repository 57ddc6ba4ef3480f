//! Request handling, independent of the transport: a key and a payload in, the reply
//! bytes or a typed error out. Nothing here panics on client data.

use super::sessions::{Full, Sessions};
use crate::env::{AtariEnv, EnvError, Rom};
use gats_schemas::*;
use serde::de::DeserializeOwned;
use std::time::Duration;

/// Limits and identity of a server.
#[derive(Debug, Clone)]
pub struct Limits {
    /// Most sessions held at once.
    pub max_sessions: usize,
    /// Sessions idle longer than this are closed.
    pub idle_timeout: Duration,
    /// Largest request payload accepted.
    pub max_payload_bytes: usize,
}

impl Default for Limits {
    fn default() -> Self {
        Limits {
            max_sessions: 64,
            idle_timeout: Duration::from_secs(300),
            max_payload_bytes: 1 << 20,
        }
    }
}

/// Serves the protocol of one namespace.
pub struct Service {
    keys: Keys,
    namespace: String,
    rom: Rom,
    limits: Limits,
    sessions: Sessions,
    threads: usize,
}

type Reply = Result<Vec<u8>, ErrorBody>;

fn err(code: ErrorCode, message: impl Into<String>) -> ErrorBody {
    ErrorBody::new(code, message)
}

/// Decodes a request body. Bodies must be MessagePack maps: rmp-serde would also take
/// a struct as an array of its fields, which would make field order part of the protocol.
fn parse<T: DeserializeOwned>(payload: &[u8]) -> Result<T, ErrorBody> {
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

fn reply<T: serde::Serialize>(value: &T) -> Reply {
    encode(value).map_err(|e| err(ErrorCode::Internal, e.to_string()))
}

fn env_error(e: EnvError) -> ErrorBody {
    let code = match e {
        EnvError::InvalidOption(_) => ErrorCode::InvalidArgument,
        EnvError::InvalidAction { .. } => ErrorCode::InvalidAction,
        EnvError::NeedsReset(_) => ErrorCode::NeedsReset,
    };
    err(code, e.to_string())
}

fn unknown_env(id: u64) -> ErrorBody {
    err(
        ErrorCode::UnknownEnv,
        format!("no env {id} (never created, closed, or closed after idling)"),
    )
}

fn obs_of(env: &AtariEnv) -> Observation {
    Observation {
        shape: env.observation_shape().to_vec(),
        dtype: "uint8".into(),
        data: env.observation(),
    }
}

impl Service {
    /// A service for `namespace` running real envs on `rom`.
    pub fn new(namespace: &str, rom: Rom, limits: Limits) -> Self {
        let threads = std::thread::available_parallelism()
            .map(|n| n.get())
            .unwrap_or(1);
        Service {
            keys: Keys::new(namespace),
            namespace: namespace.to_string(),
            rom,
            sessions: Sessions::new(limits.max_sessions),
            limits,
            threads,
        }
    }

    /// The keys served.
    pub fn keys(&self) -> &Keys {
        &self.keys
    }

    /// The session table.
    pub fn sessions(&self) -> &Sessions {
        &self.sessions
    }

    /// The limits in force.
    pub fn limits(&self) -> &Limits {
        &self.limits
    }

    /// Answers one query.
    pub fn handle(&self, key: &str, payload: &[u8]) -> Reply {
        if payload.len() > self.limits.max_payload_bytes {
            return Err(err(
                ErrorCode::PayloadTooLarge,
                format!(
                    "payload of {} bytes exceeds the limit of {}",
                    payload.len(),
                    self.limits.max_payload_bytes
                ),
            ));
        }
        let route = self
            .keys
            .route(key)
            .ok_or_else(|| err(ErrorCode::Unsupported, format!("no such key: {key}")))?;
        match route {
            Route::Info => reply(&self.info()),
            Route::Create => self.create(parse(payload)?),
            Route::Reset(id) => {
                let req: ResetRequest = parse(payload)?;
                reply(&self.reset(id, req.seed)?)
            }
            Route::Step(id) => {
                let req: StepRequest = parse(payload)?;
                reply(&self.step(id, req.action)?)
            }
            Route::Render(id) => {
                let _: RenderRequest = parse(payload)?;
                let session = self.sessions.get(id).ok_or_else(|| unknown_env(id))?;
                let data = session.lock().render_rgb();
                reply(&RenderReply {
                    frame: Observation {
                        shape: vec![210, 160, 3],
                        dtype: "uint8".into(),
                        data,
                    },
                })
            }
            Route::Close(id) => {
                let _: CloseRequest = parse(payload)?;
                if self.sessions.remove(id) {
                    reply(&CloseReply { env_id: id })
                } else {
                    Err(unknown_env(id))
                }
            }
            Route::Batch => reply(&self.batch(parse(payload)?)?),
        }
    }

    /// The `info` reply.
    pub fn info(&self) -> InfoReply {
        InfoReply {
            server: "gats-serve".into(),
            server_version: env!("CARGO_PKG_VERSION").into(),
            protocol_version: PROTOCOL_VERSION,
            namespace: self.namespace.clone(),
            env_kinds: vec![EnvKind::Real],
            sessions: self.sessions.len() as u64,
            max_sessions: self.sessions.max() as u64,
            idle_timeout_s: self.limits.idle_timeout.as_secs_f64(),
            max_payload_bytes: self.limits.max_payload_bytes as u64,
        }
    }

    fn create(&self, req: CreateRequest) -> Reply {
        if req.kind != EnvKind::Real {
            return Err(err(
                ErrorCode::Unsupported,
                format!(
                    "kind {:?} needs a learned model; this server serves only \"real\"",
                    req.kind.as_str()
                ),
            ));
        }
        // Check the limit before paying for an emulator.
        if self.sessions.len() >= self.sessions.max() {
            return Err(too_many(self.sessions.max()));
        }
        let env = AtariEnv::new(&self.rom, req.options.unwrap_or_default()).map_err(env_error)?;
        let shape = env.observation_shape().to_vec();
        let action_meanings = env.action_meanings();
        let options = env.options().clone();
        let n = env.num_actions() as u32;
        let env_id = self
            .sessions
            .insert(env)
            .map_err(|Full(max)| too_many(max))?;
        reply(&CreateReply {
            env_id,
            observation_space: BoxSpace {
                low: 0.0,
                high: 255.0,
                shape,
                dtype: "uint8".into(),
            },
            action_space: DiscreteSpace { n },
            action_meanings,
            options,
        })
    }

    fn reset(&self, id: u64, seed: Option<u64>) -> Result<ResetReply, ErrorBody> {
        let session = self.sessions.get(id).ok_or_else(|| unknown_env(id))?;
        let mut env = session.lock();
        env.reset(seed);
        Ok(ResetReply {
            obs: obs_of(&env),
            info: env.info(),
        })
    }

    fn step(&self, id: u64, action: i64) -> Result<StepReply, ErrorBody> {
        let session = self.sessions.get(id).ok_or_else(|| unknown_env(id))?;
        let mut env = session.lock();
        let s = env.step(action).map_err(env_error)?;
        Ok(StepReply {
            obs: obs_of(&env),
            reward: s.reward,
            terminated: s.terminated,
            truncated: s.truncated,
            info: env.info(),
        })
    }

    fn batch_op(&self, op: &BatchOp) -> BatchResult {
        let result = if op.reset {
            self.reset(op.env_id, op.seed).map(|r| StepReply {
                obs: r.obs,
                reward: 0.0,
                terminated: false,
                truncated: false,
                info: r.info,
            })
        } else {
            match op.action {
                Some(a) => self.step(op.env_id, a),
                None => Err(err(
                    ErrorCode::BadRequest,
                    format!("op for env {} has neither action nor reset", op.env_id),
                )),
            }
        };
        match result {
            Ok(r) => BatchResult {
                ok: Some(r),
                error: None,
            },
            Err(e) => BatchResult {
                ok: None,
                error: Some(e),
            },
        }
    }

    /// Runs the ops of a batch in parallel over the machine's cores.
    fn batch(&self, req: BatchRequest) -> Result<BatchReply, ErrorBody> {
        let mut seen = std::collections::HashSet::new();
        if let Some(dup) = req.ops.iter().find(|op| !seen.insert(op.env_id)) {
            return Err(err(
                ErrorCode::InvalidArgument,
                format!("env {} appears twice in one batch", dup.env_id),
            ));
        }
        let chunk = req.ops.len().div_ceil(self.threads).max(1);
        let results = std::thread::scope(|s| {
            let handles: Vec<_> = req
                .ops
                .chunks(chunk)
                .map(|ops| {
                    (
                        ops.len(),
                        s.spawn(move || ops.iter().map(|op| self.batch_op(op)).collect::<Vec<_>>()),
                    )
                })
                .collect();
            handles
                .into_iter()
                .flat_map(|(n, h)| {
                    h.join().unwrap_or_else(|_| {
                        vec![
                            BatchResult {
                                ok: None,
                                error: Some(err(ErrorCode::Internal, "worker panicked"))
                            };
                            n
                        ]
                    })
                })
                .collect()
        });
        Ok(BatchReply { results })
    }
}

fn too_many(max: usize) -> ErrorBody {
    err(
        ErrorCode::TooManySessions,
        format!("the server holds its maximum of {max} sessions; close one first"),
    )
}

//! Request handling, independent of the transport: a key and a payload in, the reply
//! bytes or a typed error out. Nothing here panics on client data.

use super::dream::{Dream, DreamError};
use super::model::{ModelHandle, Remote, ServedModel};
use super::sessions::{Full, SessionEnv, Sessions};
use crate::blocks::{Planner, World};
use crate::env::{AtariEnv, EnvError, Rom};
use crate::learn::nets::{FRAMES, PIX, SIDE};
use crate::plan::{FullTree, Uct};
use gats_schemas::*;
use rand::SeedableRng;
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
    model: Option<ModelHandle>,
    model_info: Option<ModelInfo>,
}

/// Deepest plan served by default: 6^3 = 216 leaves, about a second on 2 CPU cores
/// (depth 4 is six times that, past a client's default 10 s timeout once queued).
pub const DEFAULT_MAX_PLAN_DEPTH: u32 = 3;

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

fn dream_error(e: DreamError) -> ErrorBody {
    match e {
        DreamError::Env(e) => env_error(e),
        DreamError::Model(m) => err(ErrorCode::Internal, m),
    }
}

fn dream_obs(d: &Dream) -> Observation {
    Observation {
        shape: vec![FRAMES as u32, SIDE as u32, SIDE as u32],
        dtype: "uint8".into(),
        data: d.observation().to_vec(),
    }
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
            model: None,
            model_info: None,
        }
    }

    /// Serves `model` too: dream and paired sessions, and plan queries up to
    /// `max_plan_depth` (at most the tree planner's own maximum).
    pub fn with_model(mut self, model: ServedModel, max_plan_depth: u32) -> std::io::Result<Self> {
        let m = &model.meta;
        // Numbers as they are, lists as key_1, key_2, … (per rollout step).
        let fidelity = m.fidelity.as_ref().and_then(|f| f.as_object()).map(|o| {
            let mut out = std::collections::BTreeMap::new();
            for (k, v) in o {
                if let Some(x) = v.as_f64() {
                    out.insert(k.clone(), x);
                } else if let Some(list) = v.as_array() {
                    for (i, x) in list.iter().enumerate() {
                        if let Some(x) = x.as_f64() {
                            out.insert(format!("{k}_{}", i + 1), x);
                        }
                    }
                }
            }
            out
        });
        self.model_info = Some(ModelInfo {
            path: model.path.display().to_string(),
            gats_version: m.gats_version.clone(),
            train_steps: m.step,
            model_updates: m.model_updates,
            wall_s: m.wall_s,
            train_depth: m.config.depth as u32,
            ngf: m.config.ngf as u32,
            max_plan_depth: max_plan_depth.min(crate::plan::tree::MAX_DEPTH as u32),
            fidelity,
        });
        self.model = Some(ModelHandle::spawn(model)?);
        Ok(self)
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
                let (shape, data) = match &mut *session.lock() {
                    SessionEnv::Real(env) => (vec![210, 160, 3], env.render_rgb()),
                    SessionEnv::Paired(d) => (vec![210, 160, 3], d.real.render_rgb()),
                    SessionEnv::Dream(d) => (vec![SIDE as u32, SIDE as u32, 3], d.render_rgb()),
                };
                reply(&RenderReply {
                    frame: Observation {
                        shape,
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
            Route::Resync(id) => {
                let _: ResyncRequest = parse(payload)?;
                reply(&self.resync(id)?)
            }
            Route::Plan => reply(&self.plan(parse(payload)?)?),
        }
    }

    /// The `info` reply.
    pub fn info(&self) -> InfoReply {
        InfoReply {
            server: "gats-serve".into(),
            server_version: env!("CARGO_PKG_VERSION").into(),
            protocol_version: PROTOCOL_VERSION,
            namespace: self.namespace.clone(),
            env_kinds: if self.model.is_some() {
                vec![EnvKind::Real, EnvKind::Dream, EnvKind::Paired]
            } else {
                vec![EnvKind::Real]
            },
            sessions: self.sessions.len() as u64,
            max_sessions: self.sessions.max() as u64,
            idle_timeout_s: self.limits.idle_timeout.as_secs_f64(),
            max_payload_bytes: self.limits.max_payload_bytes as u64,
            model: self.model_info.clone(),
        }
    }

    fn create(&self, req: CreateRequest) -> Reply {
        let options = req.options.unwrap_or_default();
        if req.kind != EnvKind::Real {
            if self.model.is_none() {
                return Err(err(
                    ErrorCode::Unsupported,
                    format!(
                        "kind {:?} needs a learned model; this server runs without one (start gats-serve with --model)",
                        req.kind.as_str()
                    ),
                ));
            }
            // The nets were trained on this preprocessing; anything else would be garbage in.
            if options.frameskip != 4
                || options.screen_size != SIDE as u32
                || options.stack_size != FRAMES as u32
                || options.full_action_space
            {
                return Err(err(
                    ErrorCode::InvalidArgument,
                    "the model was trained on frameskip 4, screen_size 84, stack_size 4 and the minimal action set",
                ));
            }
        } else if options.horizon.is_some() {
            return Err(err(
                ErrorCode::InvalidArgument,
                "horizon applies to dream and paired sessions; real envs use max_episode_steps",
            ));
        }
        // Check the limit before paying for an emulator.
        if self.sessions.len() >= self.sessions.max() {
            return Err(too_many(self.sessions.max()));
        }
        let env = AtariEnv::new(&self.rom, options.clone()).map_err(env_error)?;
        let shape = env.observation_shape().to_vec();
        let action_meanings = env.action_meanings();
        let options = env.options().clone();
        let n = env.num_actions() as u32;
        let session = match req.kind {
            EnvKind::Real => SessionEnv::Real(env),
            EnvKind::Dream => SessionEnv::Dream(Dream::new(env, options.horizon)),
            EnvKind::Paired => SessionEnv::Paired(Dream::new(env, options.horizon)),
        };
        let env_id = self
            .sessions
            .insert(session)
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

    fn handle_model(&self) -> Result<&ModelHandle, ErrorBody> {
        self.model.as_ref().ok_or_else(|| {
            err(
                ErrorCode::Unsupported,
                "this server runs without a learned model",
            )
        })
    }

    fn reset(&self, id: u64, seed: Option<u64>) -> Result<ResetReply, ErrorBody> {
        let session = self.sessions.get(id).ok_or_else(|| unknown_env(id))?;
        let mut env = session.lock();
        match &mut *env {
            SessionEnv::Real(env) => {
                env.reset(seed);
                Ok(ResetReply {
                    obs: obs_of(env),
                    info: env.info(),
                })
            }
            SessionEnv::Dream(d) => {
                d.reset(seed);
                Ok(ResetReply {
                    obs: dream_obs(d),
                    info: d.info(None),
                })
            }
            SessionEnv::Paired(d) => {
                d.reset(seed);
                Ok(ResetReply {
                    obs: obs_of(&d.real),
                    info: d.real.info(),
                })
            }
        }
    }

    fn step(&self, id: u64, action: i64) -> Result<StepReply, ErrorBody> {
        let session = self.sessions.get(id).ok_or_else(|| unknown_env(id))?;
        let mut env = session.lock();
        match &mut *env {
            SessionEnv::Real(env) => {
                let s = env.step(action).map_err(env_error)?;
                Ok(StepReply {
                    obs: obs_of(env),
                    reward: s.reward,
                    terminated: s.terminated,
                    truncated: s.truncated,
                    info: env.info(),
                })
            }
            SessionEnv::Dream(d) => {
                let s = d
                    .step(action, self.handle_model()?, true)
                    .map_err(dream_error)?;
                Ok(StepReply {
                    obs: dream_obs(d),
                    reward: s.reward,
                    terminated: s.terminated,
                    truncated: s.truncated,
                    info: d.info(Some(&s)),
                })
            }
            SessionEnv::Paired(d) => {
                let model = self.handle_model()?;
                // Validate before moving either side, so a bad action changes nothing.
                let n = d.real.num_actions() as i64;
                if !(0..n).contains(&action) {
                    return Err(env_error(EnvError::InvalidAction {
                        action,
                        n: n as usize,
                    }));
                }
                let real = d.real.step(action).map_err(env_error)?;
                let s = d.step(action, model, false).map_err(dream_error)?;
                let mut info = d.real.info();
                info.reward_probs = Some(s.probs);
                info.p_terminal = Some(s.p_terminal);
                info.paired =
                    Some(d.paired_info(&s, real.reward, d.real.observation_shape().to_vec()));
                Ok(StepReply {
                    obs: obs_of(&d.real),
                    reward: real.reward,
                    terminated: real.terminated,
                    truncated: real.truncated,
                    info,
                })
            }
        }
    }

    fn resync(&self, id: u64) -> Result<ResetReply, ErrorBody> {
        let session = self.sessions.get(id).ok_or_else(|| unknown_env(id))?;
        let mut env = session.lock();
        match &mut *env {
            SessionEnv::Paired(d) => {
                d.resync().map_err(env_error)?;
                Ok(ResetReply {
                    obs: obs_of(&d.real),
                    info: d.real.info(),
                })
            }
            _ => Err(err(
                ErrorCode::InvalidArgument,
                format!("env {id} is not a paired session; only those can resync"),
            )),
        }
    }

    /// The planner's choice for one state (a frame stack, or a session's current one).
    fn plan(&self, req: PlanRequest) -> Result<PlanReply, ErrorBody> {
        let model = self.handle_model()?;
        let max = self.model_info.as_ref().map_or(0, |m| m.max_plan_depth);
        if req.depth > max {
            return Err(err(
                ErrorCode::InvalidArgument,
                format!("depth {} exceeds this server's maximum of {max}", req.depth),
            ));
        }
        if !(0.0..=1.0).contains(&req.gamma) {
            return Err(err(
                ErrorCode::InvalidArgument,
                format!("gamma {} is not in [0, 1]", req.gamma),
            ));
        }
        let root = match (&req.obs, req.env_id) {
            (Some(obs), None) => {
                let want = [FRAMES as u32, SIDE as u32, SIDE as u32];
                if obs.shape != want || obs.dtype != "uint8" || obs.data.len() != FRAMES * PIX {
                    return Err(err(
                        ErrorCode::InvalidArgument,
                        format!(
                            "obs must be uint8 of shape {want:?} ({} bytes); got {} of shape {:?} ({} bytes)",
                            FRAMES * PIX,
                            obs.dtype,
                            obs.shape,
                            obs.data.len()
                        ),
                    ));
                }
                obs.data.clone()
            }
            (None, Some(id)) => {
                let session = self.sessions.get(id).ok_or_else(|| unknown_env(id))?;
                let env = session.lock();
                match &*env {
                    SessionEnv::Real(e) => e.observation(),
                    SessionEnv::Paired(d) => d.real.observation(),
                    SessionEnv::Dream(d) => d.observation().to_vec(),
                }
            }
            _ => {
                return Err(err(
                    ErrorCode::InvalidArgument,
                    "give exactly one of obs and env_id",
                ))
            }
        };
        if root.len() != FRAMES * PIX {
            return Err(err(
                ErrorCode::InvalidArgument,
                "that session's observations do not fit the model (stack 4 of 84×84)",
            ));
        }
        let remote = Remote::new(model, true);
        let mut dynamics = &remote;
        let mut rewards = remote.rewards();
        let mut value = &remote;
        let mut world = World {
            dynamics: &mut dynamics,
            reward: &mut rewards,
            value: &mut value,
            gamma: req.gamma as f32,
        };
        let mut rng = rand_pcg::Pcg64::seed_from_u64(req.seed.unwrap_or(0));
        let depth = req.depth as usize;
        let plan = match req.planner.as_str() {
            "tree" => FullTree { depth }.plan(&root, &mut world, &mut rng),
            "uct" => Uct {
                depth,
                simulations: req.simulations.clamp(1, 4096) as usize,
                exploration: 1.0,
            }
            .plan(&root, &mut world, &mut rng),
            other => {
                return Err(err(
                    ErrorCode::InvalidArgument,
                    format!("unknown planner {other:?}; use \"tree\" or \"uct\""),
                ))
            }
        }
        .map_err(|e| err(ErrorCode::Internal, e.to_string()))?;
        Ok(PlanReply {
            action: plan.action as u32,
            values: plan.values,
            leaves: plan.stats.leaves as u64,
            model_calls: plan.stats.model_calls as u64,
            time_ms: plan.stats.micros as f64 / 1e3,
            depth: req.depth,
            planner: req.planner,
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
        // Model steps wait on the shared worker, which batches whatever is in flight: give
        // each its own thread so they all arrive together. Emulator steps share the cores.
        let dreams = req.ops.iter().any(|op| {
            self.sessions
                .get(op.env_id)
                .is_some_and(|s| !matches!(*s.lock(), SessionEnv::Real(_)))
        });
        let chunk = if dreams {
            1
        } else {
            req.ops.len().div_ceil(self.threads).max(1)
        };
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

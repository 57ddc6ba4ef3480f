//! Request handling, independent of the transport: a key and a payload in, the reply
//! bytes or a typed error out. A thin router: it finds the session and calls the
//! [`Session`] trait; plans go to the shared planner factory. Nothing here panics on
//! client data.

use super::admission::Gate;
use super::errors::{block_error, err, overloaded, parse, reply, too_many, unknown_env, Reply};
use super::events::EventSink;
use super::session::{fits_model, open, Session};
use super::sessions::{Entry, Sessions};
use crate::env::{AtariEnv, Rom};
use crate::plan::{ActionClasses, AnyPlanner, Planner, Restricted, World};
use crate::sim::{LeafValues, Simulator};
use gats_schemas::*;
use rand::SeedableRng;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

/// Limits and identity of a server.
#[derive(Debug, Clone)]
pub struct Limits {
    /// Most sessions held at once.
    pub max_sessions: usize,
    /// Most sessions one client id holds at once.
    pub max_sessions_per_client: usize,
    /// Sessions idle longer than this are closed.
    pub idle_timeout: Duration,
    /// Largest request payload accepted.
    pub max_payload_bytes: usize,
    /// Most states one plan may expand ([`AnyPlanner::max_states`]).
    pub max_plan_states: usize,
    /// Most model requests (dream and paired steps, plans, batches touching them) run at
    /// once.
    pub max_model_requests: usize,
    /// Most real-env requests run at once.
    pub max_real_requests: usize,
    /// How long a request waits for a place in its lane before it is `overloaded`.
    pub admission_wait: Duration,
    /// How long a client's liveliness token may be gone before the sessions its creates
    /// named are closed (`None`: only the idle timeout closes them).
    pub client_grace: Option<Duration>,
}

impl Default for Limits {
    fn default() -> Self {
        Limits {
            max_sessions: 64,
            max_sessions_per_client: 32,
            idle_timeout: Duration::from_secs(300),
            max_payload_bytes: 1 << 20,
            max_plan_states: DEFAULT_MAX_PLAN_STATES,
            max_model_requests: 32,
            max_real_requests: 256,
            admission_wait: Duration::from_secs(2),
            client_grace: Some(DEFAULT_CLIENT_GRACE),
        }
    }
}

/// How long a client's token may be gone before its sessions close, by default: past a
/// client's Zenoh lease (10 s), so that a client cut off for less (its link re-made, its
/// token declared again) keeps its sessions.
pub const DEFAULT_CLIENT_GRACE: Duration = Duration::from_secs(15);

/// Serves the protocol of one namespace, dream and paired sessions and plans in the
/// simulator `S` when it has one.
pub struct Service<S: Simulator> {
    /// The namespace's unscoped keys.
    ns_keys: Keys,
    /// This server's scope (the unscoped keys until [`Service::with_server_id`]).
    keys: Keys,
    server_id: String,
    plans_served: std::sync::atomic::AtomicU64,
    namespace: String,
    rom: Rom,
    limits: Limits,
    sessions: Sessions<S>,
    threads: usize,
    sim: Option<Arc<S>>,
    model_info: Option<ModelInfo>,
    model_lane: Gate,
    real_lane: Gate,
    create_lane: Gate,
    classes: ActionClasses,
    events: Vec<Arc<dyn EventSink>>,
    /// The threads batch ops run on, started at the first batch and kept (`None` where
    /// they could not be started: ops then run on the request's thread): model steps on
    /// `batch_pool` ([`MAX_BATCH_THREADS`]), emulator-only batches on `emulator_pool`
    /// (one thread per core, the request's own thread among them).
    batch_pool: std::sync::OnceLock<Option<rayon::ThreadPool>>,
    emulator_pool: std::sync::OnceLock<Option<rayon::ThreadPool>>,
}

/// Creates admitted at once. Past the ROM's spare emulators each loads the ROM into a new
/// one, about 0.1 s under ALE's global lock, so creates run one after the other however
/// many are admitted; past
/// these few a create waits its admission time and is then `overloaded` (retry), where it
/// used to queue until its client gave up and leave an orphaned session behind.
pub const CREATE_LANE: usize = 4;

/// Which bounded lane a request runs in.
#[derive(Debug, Clone, Copy)]
enum Lane {
    Model,
    Real,
    Create,
}

impl Lane {
    fn of(uses_model: bool) -> Lane {
        if uses_model {
            Lane::Model
        } else {
            Lane::Real
        }
    }
}

/// What an event is about, before it is built (and only built if someone takes it).
#[derive(Debug, Clone, Copy)]
struct Told {
    seq: u64,
    kind: EventKind,
    action: Option<i64>,
    /// The outcome of a streamed operation: the streaming sinks take it in any case.
    streamed: bool,
}

/// A reset's (or resync's) reply as a step's: reward 0, both flags false (batch results
/// and events carry resets so).
fn reset_as_step(r: ResetReply) -> StepReply {
    StepReply {
        obs: r.obs,
        reward: 0.0,
        terminated: false,
        truncated: false,
        info: r.info,
    }
}

/// `obs` cut to its newest frame (a batch's `newest_frame`): shape `[1, ...]`, the last
/// of its `shape[0]` frames.
fn keep_newest_frame(obs: &mut Observation) {
    let frames = obs.shape.first().copied().unwrap_or(1).max(1) as usize;
    let frame = obs.data.len() / frames;
    obs.data.drain(..obs.data.len() - frame);
    if let Some(n) = obs.shape.first_mut() {
        *n = 1;
    }
}

/// The first 12 hex digits of a digest, for messages.
fn short_digest(d: &str) -> &str {
    d.get(..12).unwrap_or(d)
}

/// Longest client id a create may name.
pub const MAX_CLIENT_ID_BYTES: usize = 64;

/// A client id is at most 64 printable ASCII bytes (it appears in messages and logs).
fn check_client_id(client: &str) -> Result<(), ErrorBody> {
    // An absent id is the empty string: the shared quota of anonymous creates.
    if client.len() > MAX_CLIENT_ID_BYTES || !client.bytes().all(|b| b.is_ascii_graphic()) {
        return Err(err(
            ErrorCode::InvalidArgument,
            format!("client must be at most {MAX_CLIENT_ID_BYTES} printable ASCII characters"),
        ));
    }
    Ok(())
}

/// Deepest plan served by default: 6^3 = 216 leaves, about a second on 2 CPU cores
/// (depth 4 is six times that, past a client's default 10 s timeout once queued).
pub const DEFAULT_MAX_PLAN_DEPTH: u32 = 3;

/// Most states a plan expands by default: a depth-3 full tree over 6 actions is 258,
/// UCT at 64 simulations 384; 2,000 is about 8 s of the nets on 2 CPU cores.
pub const DEFAULT_MAX_PLAN_STATES: usize = 2000;

/// Most threads one batch request runs on (model steps each want their own thread so
/// that they reach the model worker together; past this they share).
pub const MAX_BATCH_THREADS: usize = 64;

impl<S: Simulator> Service<S> {
    /// A service for `namespace` running real envs on `rom`.
    pub fn new(namespace: &str, rom: Rom, limits: Limits) -> Self {
        let threads = std::thread::available_parallelism()
            .map(|n| n.get())
            .unwrap_or(1);
        Service {
            ns_keys: Keys::new(namespace),
            keys: Keys::new(namespace),
            server_id: String::new(),
            plans_served: Default::default(),
            namespace: namespace.to_string(),
            rom,
            sessions: Sessions::new(limits.max_sessions, limits.max_sessions_per_client),
            model_lane: Gate::new(limits.max_model_requests),
            real_lane: Gate::new(limits.max_real_requests),
            create_lane: Gate::new(CREATE_LANE),
            classes: ActionClasses::all(0),
            limits,
            threads,
            sim: None,
            model_info: None,
            events: Vec::new(),
            batch_pool: std::sync::OnceLock::new(),
            emulator_pool: std::sync::OnceLock::new(),
        }
    }

    /// Tells `sink` of every session's resets, steps, resyncs and closing, as
    /// [`EnvEvent`]s, for the sessions it [wants](EventSink::wants).
    pub fn with_events(mut self, sink: Arc<dyn EventSink>) -> Self {
        self.events.push(sink);
        self
    }

    /// Serves `sim` too: dream and paired sessions, and plan queries up to
    /// `max_plan_depth` (at most the tree planner's own maximum). Refuses a model whose
    /// actions are not the game's.
    pub fn with_model(mut self, sim: S, max_plan_depth: u32) -> anyhow::Result<Self> {
        let env =
            AtariEnv::new(&self.rom, EnvOptions::default()).map_err(|e| anyhow::anyhow!("{e}"))?;
        let game = env.num_actions();
        self.classes = ActionClasses::by_effect(&env.action_meanings());
        if sim.num_actions() != game {
            anyhow::bail!(
                "the model has {} actions, the game's minimal set {game}",
                sim.num_actions()
            );
        }
        let mut info = sim.describe();
        info.max_plan_depth = max_plan_depth.min(crate::plan::tree::MAX_DEPTH as u32);
        self.model_info = Some(info);
        self.sim = Some(Arc::new(sim));
        Ok(self)
    }

    /// Serves as server `id` of the namespace: its sessions' keys under
    /// `gats/<ns>/srv/<id>/` (the unscoped keys still answered too).
    pub fn with_server_id(mut self, id: &str) -> Self {
        self.keys = self.ns_keys.server(id);
        self.server_id = id.to_string();
        self
    }

    /// This server's keys: its scope once it has a server id, else the namespace's.
    pub fn keys(&self) -> &Keys {
        &self.keys
    }

    /// The namespace's unscoped keys.
    pub fn namespace_keys(&self) -> &Keys {
        &self.ns_keys
    }

    /// This server's id ("" until [`Service::with_server_id`]).
    pub fn server_id(&self) -> &str {
        &self.server_id
    }

    /// The session table.
    pub fn sessions(&self) -> &Sessions<S> {
        &self.sessions
    }

    /// The limits in force.
    pub fn limits(&self) -> &Limits {
        &self.limits
    }

    /// The simulator served, if any.
    pub fn simulator(&self) -> Option<&S> {
        self.sim.as_deref()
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
            .or_else(|| self.ns_keys.route(key))
            .ok_or_else(|| err(ErrorCode::Unsupported, format!("no such key: {key}")))?;
        // A place in the request's lane (batches take theirs once they know their ops).
        let lane = match route {
            Route::Plan => Some(Lane::Model),
            Route::Create => Some(Lane::Create),
            Route::Reset(id) | Route::Step(id) | Route::Render(id) | Route::Resync(id) => {
                self.sessions.get(id).map(|e| Lane::of(e.uses_model()))
            }
            _ => None,
        };
        let _pass = lane.map(|lane| self.admit(lane)).transpose()?;
        match route {
            Route::Info => reply(&self.info()),
            Route::Create => reply(&self.create(parse(payload)?)?),
            Route::Reset(id) => {
                let req: ResetRequest = parse(payload)?;
                reply(&self.reset(id, req.seed, false)?)
            }
            Route::Step(id) => {
                let req: StepRequest = parse(payload)?;
                reply(&self.step(id, req.action, false)?)
            }
            Route::Render(id) => {
                let _: RenderRequest = parse(payload)?;
                reply(&self.with_session(id, |s| s.render())?)
            }
            Route::Close(id) => {
                let _: CloseRequest = parse(payload)?;
                let entry = self.sessions.remove(id).ok_or_else(|| unknown_env(id))?;
                self.closed(id, &entry);
                reply(&CloseReply { env_id: id })
            }
            Route::Batch => reply(&self.batch(parse(payload)?)?),
            Route::Resync(id) => {
                let _: ResyncRequest = parse(payload)?;
                let f = |s: &mut dyn Session<S>| s.resync();
                let r = self.operate(id, EventKind::Resync, None, false, f, |r| {
                    reset_as_step(r.clone())
                })?;
                reply(&r)
            }
            Route::Plan => {
                let r = self.plan(parse(payload)?)?;
                self.plans_served
                    .fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                reply(&r)
            }
            Route::Watched(id) => {
                let _: WatchedRequest = parse(payload)?;
                self.sessions.get(id).ok_or_else(|| unknown_env(id))?;
                let watched = self.events.iter().any(|s| s.streams() && s.wants(id));
                reply(&WatchedReply { watched })
            }
        }
    }

    /// A place in the request's lane (model, real-env or create), or `overloaded`.
    fn admit(&self, lane: Lane) -> Result<super::admission::Pass<'_>, ErrorBody> {
        let (gate, name) = match lane {
            Lane::Model => (&self.model_lane, "model"),
            Lane::Real => (&self.real_lane, "real-env"),
            Lane::Create => (&self.create_lane, "create"),
        };
        gate.enter(self.limits.admission_wait)
            .ok_or_else(|| overloaded(name, gate.max()))
    }

    /// Resets session `id` (`streamed`: a [`StreamOp`]'s, whose event always goes out).
    fn reset(&self, id: u64, seed: Option<u64>, streamed: bool) -> Result<ResetReply, ErrorBody> {
        let f = |s: &mut dyn Session<S>| s.reset(seed);
        self.operate(id, EventKind::Reset, None, streamed, f, |r| {
            reset_as_step(r.clone())
        })
    }

    /// Steps session `id` (`streamed` as for [`Service::reset`]).
    fn step(&self, id: u64, action: i64, streamed: bool) -> Result<StepReply, ErrorBody> {
        let f = |s: &mut dyn Session<S>| s.step(action);
        self.operate(
            id,
            EventKind::Step,
            Some(action),
            streamed,
            f,
            StepReply::clone,
        )
    }

    /// A step of `action`, or with `reset` a reset with `seed` as a step's reply: what a
    /// batch op and a stream op are.
    fn step_or_reset(
        &self,
        id: u64,
        action: Option<i64>,
        reset: bool,
        seed: Option<u64>,
        streamed: bool,
    ) -> Result<StepReply, ErrorBody> {
        match (reset, action) {
            (true, _) => self.reset(id, seed, streamed).map(reset_as_step),
            (false, Some(a)) => self.step(id, a, streamed),
            (false, None) => Err(err(
                ErrorCode::BadRequest,
                format!("op for env {id} has neither action nor reset"),
            )),
        }
    }

    /// Runs `f` on session `id` under its lock and, still holding it (so that events
    /// leave in the order the session ran them), counts the operation and gives the
    /// sinks watching the session an event of `kind` with the reply as `result` makes it
    /// (built only when one takes it).
    fn operate<T>(
        &self,
        id: u64,
        kind: EventKind,
        action: Option<i64>,
        streamed: bool,
        f: impl FnOnce(&mut dyn Session<S>) -> Result<T, ErrorBody>,
        result: impl FnOnce(&T) -> StepReply,
    ) -> Result<T, ErrorBody> {
        let entry = self.sessions.get(id).ok_or_else(|| unknown_env(id))?;
        let mut session = entry.lock();
        let out = f(session.as_mut())?;
        let told = Told {
            seq: entry.count_op(),
            kind,
            action,
            streamed,
        };
        self.emit(id, &entry, told, || (Some(result(&out)), None));
        Ok(out)
    }

    /// Gives the sinks watching session `id` (and, for a streamed operation, the sinks
    /// that carry streams) the event `told` describes, its result and error built by
    /// `body` only if one takes it.
    fn emit(
        &self,
        id: u64,
        entry: &Entry<S>,
        told: Told,
        body: impl FnOnce() -> (Option<StepReply>, Option<ErrorBody>),
    ) {
        let to = |s: &&Arc<dyn EventSink>| (told.streamed && s.streams()) || s.wants(id);
        if !self.events.iter().any(|s| to(&s)) {
            return;
        }
        let (result, error) = body();
        let event = EnvEvent {
            env_id: id,
            seq: told.seq,
            kind: told.kind,
            env_kind: entry.kind(),
            action: told.action,
            result,
            error,
        };
        for sink in self.events.iter().filter(to) {
            sink.publish(&event);
        }
    }

    /// Runs a streamed operation (a [`StreamOp`] published on `env/<id>/act`): its
    /// outcome is the session's next event, published to the streaming sinks even before
    /// they see the subscription (a streaming client subscribes before it publishes); a
    /// failure is an event with `error` that leaves the session as it was. An unknown
    /// session has no stream to answer on: the op is dropped and its client times out.
    pub fn stream_op(&self, id: u64, payload: &[u8]) {
        let Some(entry) = self.sessions.get(id) else {
            return;
        };
        let op: Result<StreamOp, ErrorBody> = if payload.len() > self.limits.max_payload_bytes {
            Err(err(
                ErrorCode::PayloadTooLarge,
                "a stream op past the payload limit",
            ))
        } else {
            parse(payload)
        };
        let (kind, action) = match &op {
            Ok(StreamOp { reset: true, .. }) => (EventKind::Reset, None),
            Ok(o) => (EventKind::Step, o.action),
            Err(_) => (EventKind::Step, None),
        };
        let outcome = op.and_then(|op| {
            let _pass = self.admit(Lane::of(entry.uses_model()))?;
            self.step_or_reset(id, op.action, op.reset, op.seed, true)
        });
        if let Err(e) = outcome {
            let seq = entry.ops();
            let told = Told {
                seq,
                kind,
                action,
                streamed: true,
            };
            self.emit(id, &entry, told, || (None, Some(e)));
        }
    }

    /// Session `id` (just removed) is gone: its last event, and the sinks let it go.
    fn closed(&self, id: u64, entry: &Entry<S>) {
        let told = Told {
            seq: entry.count_op(),
            kind: EventKind::Close,
            action: None,
            streamed: false,
        };
        self.emit(id, entry, told, || (None, None));
        for sink in &self.events {
            sink.closed(id);
        }
    }

    /// Closes every session idle for longer than `timeout` (their watchers get the
    /// close event); returns their ids.
    pub fn expire_idle(&self, timeout: Duration) -> Vec<u64> {
        self.all_closed(self.sessions.expire_idle(timeout))
    }

    /// Sessions just removed are gone: their close events; returns their ids.
    fn all_closed(&self, removed: Vec<(u64, Arc<Entry<S>>)>) -> Vec<u64> {
        removed
            .into_iter()
            .map(|(id, entry)| {
                self.closed(id, &entry);
                id
            })
            .collect()
    }

    /// Client `client` is gone (its token has been away for the grace): closes every
    /// session its creates named (their watchers get the close event); returns their ids.
    /// A client holding none costs a lookup.
    pub fn close_client(&self, client: &str) -> Vec<u64> {
        self.all_closed(self.sessions.remove_client(client))
    }

    /// Runs `f` on session `id` under its lock.
    fn with_session<T>(
        &self,
        id: u64,
        f: impl FnOnce(&mut dyn Session<S>) -> Result<T, ErrorBody>,
    ) -> Result<T, ErrorBody> {
        let entry = self.sessions.get(id).ok_or_else(|| unknown_env(id))?;
        let mut session = entry.lock();
        f(session.as_mut())
    }

    /// The `info` reply.
    pub fn info(&self) -> InfoReply {
        InfoReply {
            server: "gats-serve".into(),
            server_id: self.server_id.clone(),
            server_version: env!("CARGO_PKG_VERSION").into(),
            protocol_version: PROTOCOL_VERSION,
            namespace: self.namespace.clone(),
            env_kinds: if self.sim.is_some() {
                vec![EnvKind::Real, EnvKind::Dream, EnvKind::Paired]
            } else {
                vec![EnvKind::Real]
            },
            sessions: self.sessions.len() as u64,
            max_sessions: self.sessions.max() as u64,
            model_queue: self.model_lane.load() as u64,
            plans_served: self.plans_served.load(std::sync::atomic::Ordering::Relaxed),
            max_sessions_per_client: self.sessions.max_per_client() as u64,
            idle_timeout_s: self.limits.idle_timeout.as_secs_f64(),
            max_payload_bytes: self.limits.max_payload_bytes as u64,
            features: features(),
            model: self.model_info.clone(),
        }
    }

    fn create(&self, req: CreateRequest) -> Result<CreateReply, ErrorBody> {
        let options = req.options.unwrap_or_default();
        if req.kind == EnvKind::Real {
            if options.horizon.is_some() {
                return Err(err(
                    ErrorCode::InvalidArgument,
                    "horizon applies to dream and paired sessions; real envs use max_episode_steps",
                ));
            }
        } else if self.sim.is_some() {
            fits_model(&options)?;
        }
        let client = req.client.unwrap_or_default();
        check_client_id(&client)?;
        // Check the limits before paying for an emulator.
        self.sessions.check_room(&client).map_err(too_many)?;
        let env = AtariEnv::new(&self.rom, options).map_err(super::errors::env_error)?;
        let observation_space = BoxSpace {
            low: 0.0,
            high: 255.0,
            shape: env.observation_shape().to_vec(),
            dtype: Dtype::Uint8,
        };
        let action_space = DiscreteSpace {
            n: env.num_actions() as u32,
        };
        let action_meanings = env.action_meanings();
        let options = env.options().clone();
        let session = open(req.kind, env, self.sim.as_ref())?;
        let env_id = self
            .sessions
            .insert(session, req.kind, &client)
            .map_err(too_many)?;
        for sink in &self.events {
            sink.opened(env_id);
        }
        Ok(CreateReply {
            env_id,
            server_id: self.server_id.clone(),
            observation_space,
            action_space,
            action_meanings,
            options,
        })
    }

    fn simulator_or_err(&self) -> Result<&S, ErrorBody> {
        self.sim.as_deref().ok_or_else(|| {
            err(
                ErrorCode::Unsupported,
                "this server runs without a model (start gats-serve with --model)",
            )
        })
    }

    /// The planner's choice for one state (a frame stack, or a session's current one).
    fn plan(&self, req: PlanRequest) -> Result<PlanReply, ErrorBody> {
        let sim = self.simulator_or_err()?;
        if let (Some(want), Some(info)) = (&req.model_digest, &self.model_info) {
            if *want != info.digest {
                return Err(err(
                    ErrorCode::ModelMismatch,
                    format!(
                        "this server holds model {}, not {want}",
                        short_digest(&info.digest)
                    ),
                ));
            }
        }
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
        let all = ActionClasses::all(sim.num_actions());
        let classes = match req.actions {
            ActionSet::Distinct => &self.classes,
            ActionSet::All => &all,
        };
        let planner = AnyPlanner::new(req.planner, req.depth as usize, req.simulations as usize)
            .map_err(|e| err(ErrorCode::InvalidArgument, e.to_string()))?;
        let states = planner.max_states(classes.actions().len());
        if states > self.limits.max_plan_states {
            return Err(err(
                ErrorCode::InvalidArgument,
                format!(
                    "this plan expands up to {states} states, past this server's budget of {}",
                    self.limits.max_plan_states
                ),
            ));
        }
        let root = match (&req.obs, req.env_id) {
            (Some(obs), None) => {
                let want = [
                    crate::nets::FRAMES as u32,
                    crate::nets::SIDE as u32,
                    crate::nets::SIDE as u32,
                ];
                let bytes = crate::nets::FRAMES * crate::nets::PIX;
                if obs.shape != want || obs.data.len() != bytes {
                    return Err(err(
                        ErrorCode::InvalidArgument,
                        format!(
                            "obs must be uint8 of shape {want:?} ({bytes} bytes); got shape {:?} ({} bytes)",
                            obs.shape,
                            obs.data.len()
                        ),
                    ));
                }
                sim.state_from_frames(&obs.data)
                    .map_err(|m| err(ErrorCode::InvalidArgument, m))?
            }
            (None, Some(id)) => self.with_session(id, |s| s.plan_root(sim))?,
            _ => {
                return Err(err(
                    ErrorCode::InvalidArgument,
                    "give exactly one of obs and env_id",
                ))
            }
        };
        let values = LeafValues(sim);
        let model = Restricted {
            model: sim,
            actions: classes.actions(),
        };
        let world = World {
            model: &model,
            value: &values,
            gamma: req.gamma as f32,
        };
        let mut rng = rand_pcg::Pcg64::seed_from_u64(req.seed.unwrap_or(0));
        let plan = planner.plan(&root, &world, &mut rng).map_err(block_error)?;
        // Per action: each takes its effect's value; the choice is among all of them.
        let values = classes.widen(plan.values);
        Ok(PlanReply {
            action: crate::plan::argmax(&values) as u32,
            values,
            leaves: plan.stats.leaves as u64,
            model_calls: plan.stats.model_calls as u64,
            time_ms: plan.stats.micros as f64 / 1e3,
            depth: req.depth,
            planner: req.planner,
            expanded: classes.actions().iter().map(|&a| a as u32).collect(),
        })
    }

    /// The batch threads: [`MAX_BATCH_THREADS`] kept between requests for batches with
    /// model steps (a thread of its own per op, spawned per request, cost ~0.1 ms each on
    /// 2 cores: 4 ms of a 32-env vector step's wait for its model call), and one per core
    /// but one for emulator-only batches, whose request thread works beside them (on the
    /// big pool, idle threads woke and searched for work beside every emulator step). Pools
    /// of their own, not rayon's global one: ops block on the model worker, whose products
    /// run on the global pool.
    fn pool(&self, model_steps: bool) -> Option<&rayon::ThreadPool> {
        let (cell, threads, name) = if model_steps {
            (&self.batch_pool, MAX_BATCH_THREADS, "gats-batch")
        } else {
            (
                &self.emulator_pool,
                self.threads.saturating_sub(1).max(1),
                "gats-emulator",
            )
        };
        cell.get_or_init(|| {
            rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .thread_name(move |i| format!("{name}-{i}"))
                .build()
                .map_err(|e| tracing::warn!("no {name} threads ({e}): batch ops run in turn"))
                .ok()
        })
        .as_ref()
    }

    fn batch_op(&self, op: &BatchOp) -> BatchResult {
        let result = self.step_or_reset(op.env_id, op.action, op.reset, op.seed, false);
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

    /// Runs the ops of a batch in parallel: at most one op per open session (a batch
    /// naming more ids than the server holds is refused), on at most one thread per
    /// core for emulator steps and one per model step up to [`MAX_BATCH_THREADS`].
    fn batch(&self, req: BatchRequest) -> Result<BatchReply, ErrorBody> {
        if req.ops.len() > self.sessions.max() {
            return Err(err(
                ErrorCode::InvalidArgument,
                format!(
                    "a batch of {} ops exceeds the {} sessions this server can hold",
                    req.ops.len(),
                    self.sessions.max()
                ),
            ));
        }
        let mut seen = std::collections::HashSet::new();
        if let Some(dup) = req.ops.iter().find(|op| !seen.insert(op.env_id)) {
            return Err(err(
                ErrorCode::InvalidArgument,
                format!("env {} appears twice in one batch", dup.env_id),
            ));
        }
        // Model steps wait on the shared worker, which batches whatever is in flight: give
        // each its own thread so they all arrive together. Emulator steps share the cores.
        let model_ops = req
            .ops
            .iter()
            .filter(|op| self.sessions.get(op.env_id).is_some_and(|s| s.uses_model()))
            .count();
        let _pass = self.admit(Lane::of(model_ops > 0))?;
        if let (Some(sim), true) = (&self.sim, model_ops > 1) {
            sim.expect(model_ops);
        }
        let workers = model_ops
            .min(MAX_BATCH_THREADS)
            .max(self.threads)
            .min(req.ops.len())
            .max(1);
        let next = AtomicUsize::new(0);
        let results: Vec<Mutex<Option<BatchResult>>> =
            req.ops.iter().map(|_| Mutex::new(None)).collect();
        let work = || loop {
            let i = next.fetch_add(1, Ordering::Relaxed);
            let Some(op) = req.ops.get(i) else { break };
            let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| self.batch_op(op)))
                .unwrap_or_else(|_| BatchResult {
                    ok: None,
                    error: Some(err(ErrorCode::Internal, "the op panicked")),
                });
            *results[i].lock().unwrap_or_else(|p| p.into_inner()) = Some(r);
        };
        // Model steps all on the pool's threads; of emulator steps, one share on this one.
        let here = usize::from(model_ops == 0);
        match self.pool(model_ops > 0) {
            Some(pool) if workers > here => pool.in_place_scope(|s| {
                for _ in here..workers {
                    s.spawn(|_| work());
                }
                if here == 1 {
                    work();
                }
            }),
            _ => work(),
        }
        let results = results
            .into_iter()
            .zip(&req.ops)
            .map(|(r, op)| {
                let mut r = r
                    .into_inner()
                    .unwrap_or_else(|p| p.into_inner())
                    .unwrap_or_else(|| BatchResult {
                        ok: None,
                        error: Some(err(ErrorCode::Internal, "the op was not run")),
                    });
                if let (true, false, Some(ok)) = (req.newest_frame, op.reset, &mut r.ok) {
                    keep_newest_frame(&mut ok.obs);
                }
                r
            })
            .collect();
        Ok(BatchReply { results })
    }
}

//! gats-client: a typed Rust client for `gats-serve`.
//!
//! [`Client`] is async (tokio); [`blocking::Client`] wraps it for plain code. Both speak
//! the protocol of [`gats_schemas`] over Zenoh queries. [`blocking::RemoteEnv`] implements
//! the [`Env`] trait, the Gymnasium-shaped interface that agents program against.
//!
//! ```no_run
//! use gats_client::{blocking, ConnectOptions, Env};
//! let client = blocking::Client::connect(ConnectOptions::default())?;
//! let mut env = client.make_real(None)?;
//! let (obs, _info) = env.reset(Some(0))?;
//! let step = env.step(1)?;
//! println!("{:?} reward {}", obs.shape, step.reward);
//! # Ok::<(), gats_client::ClientError>(())
//! ```

use gats_schemas::*;
use serde::{de::DeserializeOwned, Serialize};
use std::sync::Arc;
use std::time::{Duration, Instant};

pub mod blocking;
mod fleet;

pub use gats_schemas;

pub use gats_schemas::DEFAULT_ENDPOINT;

/// How long a request to a server whose token is live is sent again while nobody answers
/// at its scope ([`Client::call_scoped`]; never past the client's timeout).
pub const SCOPE_GRACE: Duration = Duration::from_secs(2);

/// Everything that can go wrong in a request.
#[derive(Debug, thiserror::Error)]
pub enum ClientError {
    /// No server answered: not running, or not at that endpoint or namespace.
    #[error("no gats server reachable: {0}")]
    Unreachable(String),
    /// The server did not answer in time.
    #[error("no reply on {key} within {timeout:?}")]
    Timeout {
        /// The key asked.
        key: String,
        /// The timeout.
        timeout: Duration,
    },
    /// Something answered with an error that is not a gats error body (a peer that is
    /// not gats-serve, or a broken one), before the timeout.
    #[error("a non-gats error reply on {key}: {reply}")]
    NotGats {
        /// The key asked.
        key: String,
        /// The reply, as text (lossy).
        reply: String,
    },
    /// The server speaks another protocol version.
    #[error("server speaks protocol {server}, this client {client}")]
    VersionMismatch {
        /// The server's version.
        server: u32,
        /// Ours.
        client: u32,
    },
    /// The server answered with a typed error.
    #[error("server error {}: {}", .0.code.as_str(), .0.message)]
    Server(ErrorBody),
    /// A reply could not be decoded.
    #[error(transparent)]
    Codec(#[from] CodecError),
    /// Zenoh itself failed.
    #[error("zenoh: {0}")]
    Zenoh(String),
    /// The server that holds the session (or was asked) left: its liveliness token is
    /// gone (it stopped, crashed, or was cut off or frozen past its lease). A stopped
    /// server's sessions are lost; one whose token comes back is reachable again. Other
    /// servers' sessions are not affected; new sessions go to the servers still there.
    #[error("server {server} is gone (its liveliness token was dropped)")]
    ServerGone {
        /// The server's id.
        server: String,
    },
    /// An event stream skipped events (this subscriber fell behind or joined late, or
    /// they were lost): the gap is an error, never silent.
    #[error("{key}: event {seq} after {after}")]
    EventsMissed {
        /// The events key.
        key: String,
        /// The event received.
        seq: u64,
        /// The one before it.
        after: u64,
    },
}

impl ClientError {
    /// The server's error code, when the server sent one.
    pub fn code(&self) -> Option<ErrorCode> {
        match self {
            ClientError::Server(b) => Some(b.code),
            _ => None,
        }
    }
}

/// Result of client calls.
pub type Result<T> = std::result::Result<T, ClientError>;

/// Where and how to connect.
#[derive(Debug, Clone)]
pub struct ConnectOptions {
    /// Zenoh endpoint of the server (or of a router that reaches it).
    pub endpoint: String,
    /// The server's namespace.
    pub namespace: String,
    /// How long each request waits for its reply.
    pub timeout: Duration,
    /// A JSON5 Zenoh config file (TLS, authentication, routers…), used as it is in place
    /// of `endpoint` — as the Python client's `zenoh_config`.
    pub zenoh_config: Option<std::path::PathBuf>,
}

impl Default for ConnectOptions {
    /// `$GATS_ENDPOINT` or [`DEFAULT_ENDPOINT`], namespace `default`, 10 s, the Zenoh
    /// config file `$GATS_ZENOH_CONFIG` if set.
    fn default() -> Self {
        ConnectOptions {
            endpoint: std::env::var("GATS_ENDPOINT")
                .unwrap_or_else(|_| DEFAULT_ENDPOINT.to_string()),
            namespace: DEFAULT_NAMESPACE.to_string(),
            timeout: Duration::from_secs(10),
            zenoh_config: std::env::var_os("GATS_ZENOH_CONFIG").map(Into::into),
        }
    }
}

/// An async client of one server namespace: of every `gats-serve` in it (a fleet behind
/// Zenoh routers, or one server). Sessions are placed on the least loaded server and
/// reached at their owner's keys; plans go in turn to the servers holding the model.
#[derive(Clone)]
pub struct Client {
    session: zenoh::Session,
    keys: Keys,
    timeout: Duration,
    server: InfoReply,
    fleet: Arc<fleet::Fleet>,
    /// Who this client is to the servers: its Zenoh session's id, named in its creates
    /// (the per-client session quota) and in its liveliness token.
    id: String,
    /// `gats/<ns>/client/<zid>`, held while any clone of this client lives: a server
    /// closes the sessions it created once the token has been gone for its grace.
    _token: Arc<zenoh::liveliness::LivelinessToken>,
}

/// A non-gats error reply on `key` (its first 200 characters, lossy).
fn not_gats(key: &str, reply: &[u8]) -> ClientError {
    ClientError::NotGats {
        key: key.to_string(),
        reply: String::from_utf8_lossy(reply).chars().take(200).collect(),
    }
}

fn zerr(e: impl std::fmt::Display) -> ClientError {
    ClientError::Zenoh(e.to_string())
}

impl Client {
    /// Connects in Zenoh client mode and checks the protocol version.
    pub async fn connect(opts: ConnectOptions) -> Result<Client> {
        validate_namespace(&opts.namespace).map_err(ClientError::Unreachable)?;
        let config = match &opts.zenoh_config {
            Some(path) => zenoh::Config::from_file(path)
                .map_err(|e| ClientError::Zenoh(format!("zenoh config {}: {e}", path.display())))?,
            None => {
                let mut config = zenoh::Config::default();
                config.insert_json5("mode", "\"client\"").map_err(zerr)?;
                config
                    .insert_json5("connect/endpoints", &format!("[{:?}]", opts.endpoint))
                    .map_err(zerr)?;
                config
                    .insert_json5("scouting/multicast/enabled", "false")
                    .map_err(zerr)?;
                config
            }
        };
        let session = zenoh::open(config).await.map_err(|e| {
            ClientError::Unreachable(format!("{}: {e}; is gats-serve running?", opts.endpoint))
        })?;
        let keys = Keys::new(&opts.namespace);
        let fleet = Arc::new(fleet::Fleet::new(keys.clone()));
        let watching = fleet.clone();
        let ns = keys.clone();
        session
            .liveliness()
            .declare_subscriber(keys.all_alive())
            .history(true)
            .callback(move |sample| {
                if let Some(id) = ns.alive_server(sample.key_expr().as_str()) {
                    let alive = sample.kind() == zenoh::sample::SampleKind::Put;
                    watching.token(id, alive);
                }
            })
            .background()
            .await
            .map_err(zerr)?;
        // The tokens live now, before the first gathering (the subscriber's history
        // arrives in its own time).
        let tokens = session
            .liveliness()
            .get(keys.all_alive())
            .timeout(opts.timeout)
            .await
            .map_err(zerr)?;
        while let Ok(reply) = tokens.recv_async().await {
            if let Ok(sample) = reply.result() {
                if let Some(id) = keys.alive_server(sample.key_expr().as_str()) {
                    fleet.token(id, true);
                }
            }
        }
        let id = session.zid().to_string();
        let token = session
            .liveliness()
            .declare_token(keys.client_alive(&id))
            .await
            .map_err(zerr)?;
        let mut client = Client {
            session,
            keys,
            timeout: opts.timeout,
            server: placeholder_info(),
            fleet,
            id,
            _token: Arc::new(token),
        };
        let infos = client.gather().await?;
        client.server = infos[0].clone();
        Ok(client)
    }

    /// Every server's `info` (one query answered by all), checked and remembered; at
    /// least one, all speaking this client's protocol.
    async fn gather(&self) -> Result<Vec<InfoReply>> {
        let key = self.keys.fleet_info();
        let replies = self
            .session
            .get(&key)
            .consolidation(zenoh::query::ConsolidationMode::None)
            .target(zenoh::query::QueryTarget::All)
            .timeout(self.timeout)
            .await
            .map_err(zerr)?;
        let mut infos: Vec<InfoReply> = Vec::new();
        let mut answered = std::collections::HashSet::new();
        let mut refused = None;
        while let Ok(reply) = replies.recv_async().await {
            match reply.result() {
                Ok(sample) => {
                    let info: InfoReply = decode(&sample.payload().to_bytes())?;
                    answered.insert(info.server_id.clone());
                    infos.push(info);
                    if self.fleet.all_answered(&answered) {
                        break;
                    }
                }
                Err(e) => {
                    let bytes = e.payload().to_bytes();
                    refused = Some(match decode::<ErrorBody>(&bytes) {
                        Ok(body) => ClientError::Server(body),
                        Err(_) => not_gats(&key, &bytes),
                    });
                }
            }
        }
        if let Some(old) = infos
            .iter()
            .find(|i| i.protocol_version != PROTOCOL_VERSION)
        {
            return Err(ClientError::VersionMismatch {
                server: old.protocol_version,
                client: PROTOCOL_VERSION,
            });
        }
        if infos.is_empty() {
            return Err(refused.unwrap_or_else(|| {
                ClientError::Unreachable(format!(
                    "nobody answered on {key}; is gats-serve running with this namespace?"
                ))
            }));
        }
        self.fleet.set_servers(infos.clone());
        Ok(infos)
    }

    /// Every server of the namespace, as of now (one query).
    pub async fn servers(&self) -> Result<Vec<InfoReply>> {
        self.gather().await
    }

    /// Tells this client that session `env_id` (made by another client) lives on server
    /// `server_id`, so that its requests reach it when several servers serve the namespace.
    pub fn adopt(&self, env_id: u64, server_id: &str) {
        self.fleet.set_owner(env_id, server_id);
    }

    /// The server that holds session `env_id`, as far as this client knows ("" for an
    /// older server without an id, or an unknown session among several servers).
    pub fn owner(&self, env_id: u64) -> String {
        self.fleet.owner(env_id)
    }

    /// The keys of session `env_id`'s server.
    fn env_keys(&self, env_id: u64) -> (String, Keys) {
        let owner = self.fleet.owner(env_id);
        let keys = self.fleet.keys_of(&owner);
        (owner, keys)
    }

    /// `req` to session `env_id` at its server, on the key `key` picks from its keys.
    async fn env_call<Req: Serialize, Rep: DeserializeOwned>(
        &self,
        env_id: u64,
        key: impl FnOnce(&Keys) -> String,
        req: &Req,
    ) -> Result<Rep> {
        let (owner, keys) = self.env_keys(env_id);
        self.call_on(&owner, &key(&keys), Some(req)).await
    }

    /// [`Client::call`] to server `server` (""; the unscoped keys), failing with
    /// [`ClientError::ServerGone`] as soon as that server leaves.
    async fn call_on<Req: Serialize, Rep: DeserializeOwned>(
        &self,
        server: &str,
        key: &str,
        req: Option<&Req>,
    ) -> Result<Rep> {
        let gone = || ClientError::ServerGone {
            server: server.to_string(),
        };
        if self.fleet.is_gone(server) {
            return Err(gone());
        }
        tokio::select! {
            r = self.call_scoped(server, key, req) => r,
            _ = self.fleet.until_gone(server) => Err(gone()),
        }
    }

    /// [`Client::call`] at server `server`'s own scope. Nobody answering there means one of
    /// two things: the server has left and the news of its token has not arrived yet, or
    /// it has just come and its scoped queryables have not reached this client yet (they
    /// are declared after its liveliness token and the fleet's `info`, and travel on their
    /// own). While its token is live the request is sent again, backing off, for up to
    /// [`SCOPE_GRACE`] (or the timeout, if shorter); no server took it, so nothing runs
    /// twice.
    async fn call_scoped<Req: Serialize, Rep: DeserializeOwned>(
        &self,
        server: &str,
        key: &str,
        req: Option<&Req>,
    ) -> Result<Rep> {
        let start = Instant::now();
        let grace = SCOPE_GRACE.min(self.timeout);
        let mut wait = Duration::from_millis(10);
        loop {
            match self.call(key, req).await {
                Err(ClientError::Unreachable(_)) if !server.is_empty() => {
                    if !self.fleet.is_alive(server) || start.elapsed() + wait > grace {
                        return Err(ClientError::ServerGone {
                            server: server.to_string(),
                        });
                    }
                    tokio::time::sleep(wait).await;
                    wait = (wait * 2).min(Duration::from_millis(200));
                }
                r => return r,
            }
        }
    }

    /// The `info` of the first server (by id) as of connecting.
    pub fn server_info(&self) -> &InfoReply {
        &self.server
    }

    /// Sends one request and decodes its reply.
    pub async fn call<Req: Serialize, Rep: DeserializeOwned>(
        &self,
        key: &str,
        req: Option<&Req>,
    ) -> Result<Rep> {
        let payload = req.map(encode).transpose()?;
        let start = Instant::now();
        let mut get = self.session.get(key).timeout(self.timeout);
        if let Some(p) = payload {
            get = get.payload(p);
        }
        let replies = get.await.map_err(zerr)?;
        if let Ok(reply) = replies.recv_async().await {
            return match reply.result() {
                Ok(sample) => Ok(decode(&sample.payload().to_bytes())?),
                Err(err) => {
                    let bytes = err.payload().to_bytes();
                    match decode::<ErrorBody>(&bytes) {
                        Ok(body) => Err(ClientError::Server(body)),
                        // Not a gats body: Zenoh's own error reply when the timeout ran out,
                        // else someone else's answer.
                        Err(_) if start.elapsed() >= self.timeout.mul_f64(0.9) => {
                            Err(ClientError::Timeout {
                                key: key.to_string(),
                                timeout: self.timeout,
                            })
                        }
                        Err(_) => Err(not_gats(key, &bytes)),
                    }
                }
            };
        }
        if start.elapsed() >= self.timeout.mul_f64(0.9) {
            Err(ClientError::Timeout {
                key: key.to_string(),
                timeout: self.timeout,
            })
        } else {
            Err(ClientError::Unreachable(format!(
                "nobody answered on {key}; is gats-serve running with this namespace?"
            )))
        }
    }

    /// The current `info` of the first server (by id); [`Client::servers`] has them all.
    pub async fn info(&self) -> Result<InfoReply> {
        let id = self.server.server_id.clone();
        self.call_on(&id, &self.fleet.keys_of(&id).info(), None::<&()>)
            .await
    }

    /// Opens a session on the least loaded server that offers `kind`. It counts against
    /// this client's share of that server (`info.max_sessions_per_client`), the client
    /// being its Zenoh session's id.
    pub async fn create(&self, kind: EnvKind, options: Option<EnvOptions>) -> Result<CreateReply> {
        self.create_on(kind, options, None).await
    }

    /// Opens a session on server `server` (an id of [`Client::servers`]), or where
    /// [`Client::create`] would.
    pub async fn create_on(
        &self,
        kind: EnvKind,
        options: Option<EnvOptions>,
        server: Option<&str>,
    ) -> Result<CreateReply> {
        let id = match server {
            Some(id) => id.to_string(),
            None => {
                self.gather().await?;
                self.fleet.place(kind).ok_or_else(|| {
                    ClientError::Unreachable("every server of the namespace has left".into())
                })?
            }
        };
        let req = CreateRequest {
            kind,
            options,
            client: Some(self.id.clone()),
        };
        self.fleet.placing(&id, 1);
        let created: Result<CreateReply> = self
            .call_on(&id, &self.fleet.keys_of(&id).create(), Some(&req))
            .await;
        self.fleet.placing(&id, -1);
        let created = created?;
        self.fleet.set_owner(created.env_id, &created.server_id);
        Ok(created)
    }

    /// Resets a session.
    pub async fn reset(&self, env_id: u64, seed: Option<u64>) -> Result<ResetReply> {
        self.env_call(env_id, |k| k.reset(env_id), &ResetRequest { seed })
            .await
    }

    /// Steps a session.
    pub async fn step(&self, env_id: u64, action: i64) -> Result<StepReply> {
        self.env_call(env_id, |k| k.step(env_id), &StepRequest { action })
            .await
    }

    /// Steps or resets many sessions: one query per server holding some of them, the
    /// servers' at once; the results in the order of `ops`.
    pub async fn batch(&self, ops: Vec<BatchOp>) -> Result<BatchReply> {
        self.batch_request(BatchRequest {
            ops,
            newest_frame: false,
        })
        .await
    }

    /// [`Client::batch`] with the request's other fields: with `newest_frame`, each step
    /// result's `obs` is the session's newest frame alone (`[1, 84, 84]`), which the
    /// caller stacks onto the previous observation's last three. It is asked only of
    /// servers that list it in their `info` ([`NEWEST_FRAME`] in `features`); an older
    /// server's results carry whole stacks, which the caller tells by `obs.shape[0]`.
    pub async fn batch_request(&self, req: BatchRequest) -> Result<BatchReply> {
        let BatchRequest { ops, newest_frame } = req;
        let newest_on = |owner: &str| newest_frame && self.fleet.accepts(owner, NEWEST_FRAME);
        let mut groups: Vec<(String, Vec<usize>, Vec<BatchOp>)> = Vec::new();
        for (i, op) in ops.into_iter().enumerate() {
            let owner = self.fleet.owner(op.env_id);
            match groups.iter_mut().find(|g| g.0 == owner) {
                Some(g) => {
                    g.1.push(i);
                    g.2.push(op);
                }
                None => groups.push((owner, vec![i], vec![op])),
            }
        }
        if groups.len() <= 1 {
            let (owner, _, ops) = groups.pop().unwrap_or_default();
            let key = self.fleet.keys_of(&owner).batch();
            let newest_frame = newest_on(&owner);
            return self
                .call_on(&owner, &key, Some(&BatchRequest { ops, newest_frame }))
                .await;
        }
        let mut tasks = tokio::task::JoinSet::new();
        let n: usize = groups.iter().map(|g| g.1.len()).sum();
        for (owner, at, ops) in groups {
            let client = self.clone();
            let newest_frame = newest_on(&owner);
            tasks.spawn(async move {
                let key = client.fleet.keys_of(&owner).batch();
                let r: Result<BatchReply> = client
                    .call_on(&owner, &key, Some(&BatchRequest { ops, newest_frame }))
                    .await;
                (at, r)
            });
        }
        let mut results: Vec<Option<BatchResult>> = vec![None; n];
        while let Some(done) = tasks.join_next().await {
            let (at, reply) = done.map_err(|e| ClientError::Zenoh(format!("batch task: {e}")))?;
            let reply = reply?;
            if reply.results.len() != at.len() {
                return Err(ClientError::Zenoh(format!(
                    "a server answered {} results to {} ops",
                    reply.results.len(),
                    at.len()
                )));
            }
            for (i, r) in at.into_iter().zip(reply.results) {
                results[i] = Some(r);
            }
        }
        Ok(BatchReply {
            results: results.into_iter().flatten().collect(),
        })
    }

    /// The RGB screen of a session.
    pub async fn render(&self, env_id: u64) -> Result<RenderReply> {
        self.env_call(env_id, |k| k.render(env_id), &RenderRequest {})
            .await
    }

    /// Closes a session.
    pub async fn close(&self, env_id: u64) -> Result<CloseReply> {
        let closed = self
            .env_call(env_id, |k| k.close(env_id), &CloseRequest {})
            .await;
        self.fleet.forget(env_id);
        closed
    }

    /// Restarts a paired session's dream from the real env's current frames.
    pub async fn resync(&self, env_id: u64) -> Result<ResetReply> {
        self.env_call(env_id, |k| k.resync(env_id), &ResyncRequest {})
            .await
    }

    /// The planner on a frame stack or a session's current observation. A session's plan
    /// goes to its server; a frame stack's to the servers holding the model
    /// (`req.model_digest`, else the one most servers hold) in turn, and to the next of
    /// them if the one asked leaves meanwhile.
    pub async fn plan(&self, req: &PlanRequest) -> Result<PlanReply> {
        if let Some(env_id) = req.env_id {
            return self.env_call(env_id, Keys::plan, req).await;
        }
        if self.fleet.is_stale() {
            self.gather().await?;
        }
        let Some(digest) = req
            .model_digest
            .clone()
            .or_else(|| self.fleet.common_digest())
        else {
            // No server holds a model: let one say so.
            let id = self.server.server_id.clone();
            return self
                .call_on(&id, &self.fleet.keys_of(&id).plan(), Some(req))
                .await;
        };
        let servers = self.fleet.planners(&digest);
        let req = PlanRequest {
            model_digest: Some(digest.clone()),
            ..req.clone()
        };
        let mut last = ClientError::Unreachable(format!("no live server holds model {digest}"));
        for id in servers {
            match self
                .call_on(&id, &self.fleet.keys_of(&id).plan(), Some(&req))
                .await
            {
                Err(e @ ClientError::ServerGone { .. }) => last = e,
                r => return r,
            }
        }
        Err(last)
    }

    /// Subscribes to a session's event stream (PROTOCOL.md, "Event streams"): each of
    /// its resets, steps and resyncs, whoever makes them, and its closing, in order. The
    /// server publishes once it sees the subscription ([`Client::watched`]).
    pub async fn events(&self, env_id: u64) -> Result<EventStream> {
        let (owner, keys) = self.env_keys(env_id);
        let key = if owner.is_empty() {
            self.keys.any_server_events(env_id)
        } else {
            keys.events(env_id)
        };
        let subscriber = self.session.declare_subscriber(&key).await.map_err(zerr)?;
        Ok(EventStream {
            subscriber,
            key,
            last_seq: None,
        })
    }

    /// Whether the server sees a subscriber on a session's events.
    pub async fn watched(&self, env_id: u64) -> Result<bool> {
        let r: WatchedReply = self
            .env_call(env_id, |k| k.watched(env_id), &WatchedRequest {})
            .await?;
        Ok(r.watched)
    }
}

/// A session's events, in order; see [`Client::events`].
pub struct EventStream {
    subscriber:
        zenoh::pubsub::Subscriber<zenoh::handlers::FifoChannelHandler<zenoh::sample::Sample>>,
    key: String,
    last_seq: Option<u64>,
}

impl EventStream {
    /// The next event, waiting at most `timeout`. A skipped `seq` is
    /// [`ClientError::EventsMissed`] (an event with `error`, a streamed operation that
    /// failed, repeats the last count).
    pub async fn next(&mut self, timeout: Duration) -> Result<EnvEvent> {
        let sample = tokio::time::timeout(timeout, self.subscriber.recv_async())
            .await
            .map_err(|_| ClientError::Timeout {
                key: self.key.clone(),
                timeout,
            })?
            .map_err(zerr)?;
        let event: EnvEvent = decode(&sample.payload().to_bytes())?;
        let step = u64::from(event.error.is_none());
        if let Some(after) = self.last_seq {
            if event.seq != after + step {
                return Err(ClientError::EventsMissed {
                    key: self.key.clone(),
                    seq: event.seq,
                    after,
                });
            }
        }
        self.last_seq = Some(event.seq);
        Ok(event)
    }
}

/// A plan request with the defaults (full tree, γ 0.99, seed 0) for a frame stack
/// (`[4, 84, 84]` uint8) or a session.
pub fn plan_request(obs: Option<Observation>, env_id: Option<u64>, depth: u32) -> PlanRequest {
    PlanRequest {
        obs,
        env_id,
        depth,
        gamma: 0.99,
        planner: gats_schemas::PlannerKind::Tree,
        simulations: 64,
        actions: gats_schemas::ActionSet::Distinct,
        seed: None,
        model_digest: None,
    }
}

fn placeholder_info() -> InfoReply {
    InfoReply {
        server: String::new(),
        server_id: String::new(),
        server_version: String::new(),
        protocol_version: 0,
        namespace: String::new(),
        env_kinds: vec![],
        sessions: 0,
        max_sessions: 0,
        model_queue: 0,
        plans_served: 0,
        max_sessions_per_client: 0,
        idle_timeout_s: 0.0,
        max_payload_bytes: 0,
        features: vec![],
        model: None,
    }
}

/// A Gymnasium-shaped environment: what agents program against, local or remote.
pub trait Env {
    /// Starts an episode; `Some(seed)` reseeds.
    fn reset(&mut self, seed: Option<u64>) -> Result<(Observation, StepInfo)>;
    /// One step.
    fn step(&mut self, action: i64) -> Result<StepReply>;
    /// Number of discrete actions.
    fn num_actions(&self) -> u32;
    /// Observation shape.
    fn observation_shape(&self) -> &[u32];
}

//! The Zenoh side: open a peer, declare the queryables of this server's scope and of the
//! namespace's unscoped routes, announce the server with a liveliness token, answer every
//! query on the blocking pool, publish session events ([`ZenohEvents`]), run streamed
//! ops (`env/*/act`) in order per session, serve the live viewer when asked, expire idle
//! sessions and those of clients gone (their liveliness tokens dropped), stop cleanly on
//! SIGINT/SIGTERM.

use super::events::{EventSink, Watchers};
use super::handler::Service;
use crate::sim::Simulator;
use gats_schemas::{EnvEvent, Keys};
use std::collections::HashMap;
use std::net::SocketAddr;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;
use zenoh::Wait;

/// How the Zenoh peer is set up.
#[derive(Debug, Clone)]
pub struct ZenohOptions {
    /// A JSON5 Zenoh config file to start from.
    pub config_file: Option<std::path::PathBuf>,
    /// Endpoints to listen on; `None` keeps the file's, or `tcp/127.0.0.1:7447` (none when
    /// it connects somewhere).
    pub listen: Option<Vec<String>>,
    /// Endpoints to connect to (routers or other peers).
    pub connect: Vec<String>,
    /// Largest message Zenoh reassembles (its default is 1 GiB, held in memory before
    /// the handler could refuse it); `None` keeps the file's or Zenoh's.
    pub max_message_bytes: Option<usize>,
}

/// Zenoh's reassembly limit for a server whose payload limit is `max_payload_bytes`:
/// four times it, so that a payload somewhat over the limit still reaches the handler
/// and gets its typed `payload_too_large`, while a far larger one is dropped by Zenoh
/// before it takes memory (its client times out).
pub fn max_message_bytes(max_payload_bytes: usize) -> usize {
    max_payload_bytes.saturating_mul(4).max(64 << 10)
}

pub use gats_schemas::DEFAULT_ENDPOINT;

/// The Zenoh lease a server announces unless its config file sets one (ms): how long after
/// its last message a server that was cut off counts as gone.
pub const SERVER_LEASE_MS: u64 = 2000;

/// Builds the Zenoh config: the file (if any), then our flags; multicast scouting off
/// unless the file turns it on.
pub fn zenoh_config(opts: &ZenohOptions) -> anyhow::Result<zenoh::Config> {
    let mut config = match &opts.config_file {
        Some(p) => zenoh::Config::from_file(p)
            .map_err(|e| anyhow::anyhow!("zenoh config {}: {e}", p.display()))?,
        None => zenoh::Config::default(),
    };
    // Multicast scouting stays off unless the file speaks of it (Zenoh's default is on).
    let file_text = opts
        .config_file
        .as_ref()
        .and_then(|p| std::fs::read_to_string(p).ok())
        .unwrap_or_default();
    if !file_text.contains("multicast") {
        config
            .insert_json5("scouting/multicast/enabled", "false")
            .map_err(anyhow::Error::msg)?;
    }
    config
        .insert_json5("mode", "\"peer\"")
        .map_err(anyhow::Error::msg)?;
    // A file that names no listen endpoints would leave Zenoh's default, every interface:
    // loopback unless someone asks for more.
    let file_listens = |c: &zenoh::Config| {
        let unset = zenoh::Config::default().get_json("listen/endpoints").ok();
        c.get_json("listen/endpoints").ok() != unset
    };
    let listen = match (&opts.listen, &opts.config_file) {
        (Some(l), _) => Some(l.clone()),
        (None, Some(_)) if file_listens(&config) => None,
        // A server that joins a router is reached through it (and two on one host would
        // fight over the default port).
        (None, _) if !opts.connect.is_empty() => Some(vec![]),
        (None, _) => Some(vec![DEFAULT_ENDPOINT.to_string()]),
    };
    if let Some(l) = listen {
        config
            .insert_json5("listen/endpoints", &serde_json::to_string(&l)?)
            .map_err(anyhow::Error::msg)?;
    }
    // Zenoh's lease is 10 s: a server cut off (not stopped: its links stay open) would
    // hold its liveliness token, and its clients' requests, that long. Peers drop a node
    // whose lease passes without a message (keep-alives go every quarter of it).
    if !file_text.contains("lease") {
        config
            .insert_json5("transport/link/tx/lease", &SERVER_LEASE_MS.to_string())
            .map_err(anyhow::Error::msg)?;
    }
    if let Some(max) = opts.max_message_bytes {
        config
            .insert_json5("transport/link/rx/max_message_size", &max.to_string())
            .map_err(anyhow::Error::msg)?;
    }
    if !opts.connect.is_empty() {
        config
            .insert_json5("connect/endpoints", &serde_json::to_string(&opts.connect)?)
            .map_err(anyhow::Error::msg)?;
    }
    Ok(config)
}

/// Each session's events on `gats/<ns>/env/<id>/events`: a publisher per session,
/// declared when it is created, whose matching listener keeps a flag of whether any
/// subscriber matches it, so that an unwatched session's operation costs one map lookup.
/// Events are published reliably with congestion control `Block`.
pub struct ZenohEvents {
    session: zenoh::Session,
    keys: Keys,
    publishers: Mutex<HashMap<u64, Arc<SessionPublisher>>>,
}

struct SessionPublisher {
    publisher: zenoh::pubsub::Publisher<'static>,
    matching: Arc<AtomicBool>,
}

impl ZenohEvents {
    /// Events of `keys`' sessions, published on `session`.
    pub fn new(session: zenoh::Session, keys: Keys) -> Self {
        ZenohEvents {
            session,
            keys,
            publishers: Mutex::new(HashMap::new()),
        }
    }

    fn map(&self) -> std::sync::MutexGuard<'_, HashMap<u64, Arc<SessionPublisher>>> {
        self.publishers.lock().unwrap_or_else(|p| p.into_inner())
    }

    fn get(&self, env_id: u64) -> Option<Arc<SessionPublisher>> {
        self.map().get(&env_id).cloned()
    }

    fn declare(&self, env_id: u64) -> zenoh::Result<SessionPublisher> {
        // Block, not Zenoh's default Drop: under a full transmission queue an event waits
        // instead of vanishing (a streamed step's outcome must arrive), so a subscriber's
        // slow link slows the session it follows, as a slow query client would.
        let publisher = self
            .session
            .declare_publisher(self.keys.events(env_id))
            .congestion_control(zenoh::qos::CongestionControl::Block)
            .wait()?;
        let matching = Arc::new(AtomicBool::new(
            publisher.matching_status().wait()?.matching(),
        ));
        let flag = matching.clone();
        publisher
            .matching_listener()
            .callback(move |s| flag.store(s.matching(), Ordering::Relaxed))
            .background()
            .wait()?;
        Ok(SessionPublisher {
            publisher,
            matching,
        })
    }
}

impl EventSink for ZenohEvents {
    fn wants(&self, env_id: u64) -> bool {
        self.get(env_id)
            .is_some_and(|p| p.matching.load(Ordering::Relaxed))
    }

    fn publish(&self, event: &EnvEvent) {
        let Some(p) = self.get(event.env_id) else {
            return;
        };
        match gats_schemas::encode(event) {
            Ok(bytes) => {
                if let Err(e) = p.publisher.put(bytes).wait() {
                    tracing::warn!(env_id = event.env_id, "event not published: {e}");
                }
            }
            Err(e) => tracing::error!("cannot encode an event: {e}"),
        }
    }

    fn streams(&self) -> bool {
        true
    }

    fn opened(&self, env_id: u64) {
        match self.declare(env_id) {
            Ok(p) => {
                self.map().insert(env_id, Arc::new(p));
            }
            // The session works without its stream; say so once.
            Err(e) => tracing::warn!(env_id, "no event stream for this session: {e}"),
        }
    }

    fn closed(&self, env_id: u64) {
        self.map().remove(&env_id);
    }
}

/// Streamed operations in flight, per worker, before more are dropped (their clients
/// time out).
const STREAM_QUEUE: usize = 1024;

/// The streamed operations of `env/*/act`, handed to worker threads by session, so that
/// one session's operations run in the order they were published while different
/// sessions run in parallel.
struct Streams {
    workers: Vec<std::sync::mpsc::SyncSender<(u64, Vec<u8>)>>,
    keys: Keys,
}

impl Streams {
    fn start<S: Simulator>(service: &Arc<Service<S>>, workers: usize) -> std::io::Result<Self> {
        let mut txs = Vec::new();
        for i in 0..workers.max(1) {
            let (tx, rx) = std::sync::mpsc::sync_channel::<(u64, Vec<u8>)>(STREAM_QUEUE);
            let service = service.clone();
            std::thread::Builder::new()
                .name(format!("gats-stream-{i}"))
                .spawn(move || {
                    for (id, payload) in rx {
                        service.stream_op(id, &payload);
                    }
                })?;
            txs.push(tx);
        }
        Ok(Streams {
            workers: txs,
            keys: service.keys().clone(),
        })
    }

    fn push(&self, sample: zenoh::sample::Sample) {
        let Some(id) = self.keys.act_env(sample.key_expr().as_str()) else {
            return;
        };
        let payload = sample.payload().to_bytes().into_owned();
        let worker = &self.workers[(id % self.workers.len() as u64) as usize];
        if worker.try_send((id, payload)).is_err() {
            tracing::debug!(env_id = id, "stream queue full: a streamed op was dropped");
        }
    }
}

/// Serves until `shutdown` resolves; with `viewer`, also the live viewer's web page on
/// that address.
pub async fn serve<S: Simulator>(
    service: Service<S>,
    config: zenoh::Config,
    viewer: Option<SocketAddr>,
    shutdown: impl std::future::Future<Output = ()>,
) -> anyhow::Result<()> {
    let session = zenoh::open(config)
        .await
        .map_err(|e| anyhow::anyhow!("cannot open zenoh session: {e}"))?;
    // The Zenoh id is the server's id in the namespace: unique, and a key chunk.
    let zid = session.info().zid().await.to_string();
    let service = service.with_server_id(&zid);
    let events = ZenohEvents::new(session.clone(), service.keys().clone());
    let mut service = service.with_events(Arc::new(events));
    let watchers = Arc::new(Watchers::default());
    if viewer.is_some() {
        service = service.with_events(watchers.clone());
    }
    let service = Arc::new(service);
    let mut queryables = Vec::new();
    for key in service.keys().queryables() {
        let q = session
            .declare_queryable(&key)
            .await
            .map_err(|e| anyhow::anyhow!("cannot declare {key}: {e}"))?;
        queryables.push(q);
    }
    let streams = Streams::start(
        &service,
        std::thread::available_parallelism().map_or(2, |n| n.get()),
    )?;
    let acts = service.keys().all_acts();
    let stream_subscriber = session
        .declare_subscriber(&acts)
        .callback(move |sample| streams.push(sample))
        .await
        .map_err(|e| anyhow::anyhow!("cannot subscribe to {acts}: {e}"))?;
    let view = match viewer {
        Some(addr) => {
            let listener = tokio::net::TcpListener::bind(addr)
                .await
                .map_err(|e| anyhow::anyhow!("cannot listen for the viewer on {addr}: {e}"))?;
            println!("gats-serve viewer: http://{}/", listener.local_addr()?);
            Some(tokio::spawn(super::viewer::run(
                listener,
                service.clone(),
                watchers,
            )))
        }
        None => None,
    };
    // Clients' tokens: a client gone past the grace has its sessions closed.
    let clients = match service.limits().client_grace {
        Some(grace) => {
            let (tx, rx) = tokio::sync::mpsc::channel(CLIENT_EVENTS);
            let keys = service.namespace_keys().clone();
            let key = keys.all_clients_alive();
            let subscriber = session
                .liveliness()
                .declare_subscriber(&key)
                .history(true)
                .callback(move |sample| {
                    let Some(client) = keys.alive_client(sample.key_expr().as_str()) else {
                        return;
                    };
                    let alive = sample.kind() == zenoh::sample::SampleKind::Put;
                    if tx.try_send((client.to_string(), alive)).is_err() {
                        tracing::debug!(client, alive, "client token event dropped");
                    }
                })
                .await
                .map_err(|e| anyhow::anyhow!("cannot subscribe to {key}: {e}"))?;
            let task = tokio::spawn(follow_clients(service.clone(), rx, grace));
            Some((subscriber, task))
        }
        None => None,
    };
    // Announced once it answers: clients place sessions on the servers whose tokens live,
    // and a token gone (the server stopped, crashed or was cut off) fails its sessions'
    // requests at once.
    let alive = service.namespace_keys().alive(&zid);
    let token = session
        .liveliness()
        .declare_token(&alive)
        .await
        .map_err(|e| anyhow::anyhow!("cannot declare {alive}: {e}"))?;
    // Tests and scripts wait for this line on stdout.
    println!(
        "gats-serve ready: key {}, server id {zid}",
        service.keys().all()
    );

    let idle = service.limits().idle_timeout;
    let sweeper = {
        let service = service.clone();
        tokio::spawn(async move {
            let mut tick = tokio::time::interval(
                (idle / 4).clamp(Duration::from_millis(50), Duration::from_secs(5)),
            );
            loop {
                tick.tick().await;
                let service = service.clone();
                // Blocking: the close events are published with Zenoh's blocking calls.
                let expired = tokio::task::spawn_blocking(move || service.expire_idle(idle)).await;
                for id in expired.unwrap_or_default() {
                    tracing::info!(env_id = id, "closed idle session");
                }
            }
        })
    };

    let answering: Vec<_> = queryables
        .into_iter()
        .map(|queryable| {
            let service = service.clone();
            tokio::spawn(async move {
                while let Ok(query) = queryable.recv_async().await {
                    let service = service.clone();
                    tokio::spawn(async move { answer(service, query).await });
                }
            })
        })
        .collect();
    shutdown.await;
    tracing::info!("shutting down");
    token.undeclare().await.map_err(anyhow::Error::msg)?;
    sweeper.abort();
    if let Some(task) = view {
        task.abort();
    }
    for task in answering {
        task.abort();
    }
    if let Some((subscriber, task)) = clients {
        task.abort();
        subscriber.undeclare().await.map_err(anyhow::Error::msg)?;
    }
    stream_subscriber
        .undeclare()
        .await
        .map_err(anyhow::Error::msg)?;
    session.close().await.map_err(anyhow::Error::msg)?;
    Ok(())
}

/// Client token events queued for [`follow_clients`]; past this (a flood of tokens) they
/// are dropped, and a dropped one's sessions wait for the idle timeout instead.
const CLIENT_EVENTS: usize = 1024;

/// Follows the clients' tokens (`gats/<ns>/client/<id>`, declared by both gats clients
/// for as long as their process holds its Zenoh session): when a client's token goes and
/// does not come back within `grace`, the sessions its creates named are closed, so a
/// client that crashed or was killed gives its sessions back at once instead of after the
/// idle timeout. A client holding no session is not followed (what is kept is bounded by
/// the sessions), and one that never declared a token (older clients) only idles out.
async fn follow_clients<S: Simulator>(
    service: Arc<Service<S>>,
    mut events: tokio::sync::mpsc::Receiver<(String, bool)>,
    grace: Duration,
) {
    let mut gone: HashMap<String, tokio::time::Instant> = HashMap::new();
    loop {
        let first = gone.values().min().copied();
        let event = match first {
            Some(at) => tokio::select! {
                e = events.recv() => e,
                _ = tokio::time::sleep_until(at) => {
                    let now = tokio::time::Instant::now();
                    let due: Vec<String> = gone
                        .iter()
                        .filter(|(_, &at)| at <= now)
                        .map(|(c, _)| c.clone())
                        .collect();
                    for client in due {
                        gone.remove(&client);
                        let service = service.clone();
                        // Blocking: the close events are published with Zenoh's blocking calls.
                        let closed = tokio::task::spawn_blocking(move || {
                            let ids = service.close_client(&client);
                            (client, ids)
                        })
                        .await;
                        if let Ok((client, ids)) = closed {
                            if !ids.is_empty() {
                                tracing::info!(
                                    client,
                                    sessions = ids.len(),
                                    "client gone for {grace:?}: closed its sessions"
                                );
                            }
                        }
                    }
                    continue;
                }
            },
            None => events.recv().await,
        };
        let Some((client, alive)) = event else { break };
        if alive {
            gone.remove(&client);
        } else if service.sessions().holds(&client) {
            gone.entry(client)
                .or_insert_with(|| tokio::time::Instant::now() + grace);
        }
    }
}

async fn answer<S: Simulator>(service: Arc<Service<S>>, query: zenoh::query::Query) {
    let key = query.key_expr().as_str().to_string();
    let payload = query
        .payload()
        .map(|p| p.to_bytes().into_owned())
        .unwrap_or_default();
    let k = key.clone();
    let started = std::time::Instant::now();
    let result = tokio::task::spawn_blocking(move || service.handle(&k, &payload)).await;
    let handled = started.elapsed();
    let result = result.unwrap_or_else(|e| {
        // The panic's text stays in the server's log: it is not the client's business.
        tracing::error!(%key, "handler failed: {e}");
        Err(gats_schemas::ErrorBody::new(
            gats_schemas::ErrorCode::Internal,
            "internal error (logged by the server)",
        ))
    });
    let sent = match result {
        Ok(bytes) => query.reply(query.key_expr().clone(), bytes).await,
        Err(body) => {
            tracing::debug!(%key, code = body.code.as_str(), message = %body.message, "error reply");
            match gats_schemas::encode(&body) {
                Ok(bytes) => query.reply_err(bytes).await,
                Err(e) => {
                    tracing::error!("cannot encode error body: {e}");
                    return;
                }
            }
        }
    };
    if let Err(e) = sent {
        tracing::warn!(%key, "reply not sent: {e}");
    }
    tracing::debug!(
        %key,
        handled_us = handled.as_micros() as u64,
        replied_us = started.elapsed().saturating_sub(handled).as_micros() as u64,
        "answered"
    );
}

/// Resolves on SIGINT or SIGTERM.
pub async fn shutdown_signal() {
    let ctrl_c = tokio::signal::ctrl_c();
    #[cfg(unix)]
    {
        let mut term =
            match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
                Ok(t) => t,
                Err(e) => {
                    tracing::warn!("no SIGTERM handler: {e}");
                    let _ = ctrl_c.await;
                    return;
                }
            };
        tokio::select! {
            _ = ctrl_c => {},
            _ = term.recv() => {},
        }
    }
    #[cfg(not(unix))]
    {
        let _ = ctrl_c.await;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_config_file_without_listen_endpoints_listens_on_loopback_only() {
        let dir = std::env::temp_dir().join(format!("gats-zlisten-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let (bare, own) = (dir.join("bare.json5"), dir.join("own.json5"));
        std::fs::write(&bare, "{ mode: \"peer\" }").unwrap();
        std::fs::write(&own, "{ listen: { endpoints: [\"tcp/127.0.0.1:7999\"] } }").unwrap();
        let endpoints = |file: &std::path::Path| {
            let opts = ZenohOptions {
                config_file: Some(file.to_path_buf()),
                listen: None,
                connect: vec![],
                max_message_bytes: None,
            };
            zenoh_config(&opts)
                .unwrap()
                .get_json("listen/endpoints")
                .unwrap()
        };
        // It used to keep Zenoh's defaults: every interface, multicast scouting on.
        assert_eq!(endpoints(&bare), format!("[\"{DEFAULT_ENDPOINT}\"]"));
        let bare_opts = ZenohOptions {
            config_file: Some(bare.clone()),
            listen: None,
            connect: vec![],
            max_message_bytes: None,
        };
        let c = zenoh_config(&bare_opts).unwrap();
        assert_eq!(c.get_json("scouting/multicast/enabled").unwrap(), "false");
        assert_eq!(
            c.get_json("transport/link/tx/lease").unwrap(),
            SERVER_LEASE_MS.to_string()
        );
        assert_eq!(endpoints(&own), "[\"tcp/127.0.0.1:7999\"]");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn the_reassembly_limit_follows_the_payload_limit() {
        let opts = ZenohOptions {
            config_file: None,
            listen: None,
            connect: vec![],
            max_message_bytes: Some(max_message_bytes(1 << 20)),
        };
        let c = zenoh_config(&opts).unwrap();
        let got = c.get_json("transport/link/rx/max_message_size").unwrap();
        // Zenoh's default, 1 GiB, would be held in memory before the handler ever saw it.
        assert_eq!(got, (4u64 << 20).to_string());
    }
}

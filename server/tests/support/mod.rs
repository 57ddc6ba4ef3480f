//! Test support across the process boundary: [`spawn_ready`] starts the `gats-serve`
//! binary, and the load generator ([`run`]) puts load on it over loopback: many clients,
//! each with its own Zenoh session and several envs (real and dream, alternately) stepping
//! as fast as replies come, beside a flood of plans, for a fixed time. Every reply is checked; what comes back is
//! counted (answered, typed `overloaded`, other typed errors, timeouts = lost, wrong
//! replies) with step latencies and the server's resident memory. Shared by the short
//! test (`server/tests/load.rs`) and the bench (`bench/load`, `server/benches/load.rs`).

#![allow(dead_code)] // each user takes what it needs

use gats_client::gats_schemas::{
    EnvKind, ErrorCode, InfoReply, Observation, PlanRequest, PROTOCOL_VERSION,
};
use gats_client::{Client, ClientError, ConnectOptions};
use std::io::{BufRead, BufReader};
use std::process::{Child, Command, Stdio};
use std::sync::Arc;
use std::time::{Duration, Instant};
use tokio::sync::Barrier;

/// How hard to push.
#[derive(Debug, Clone)]
pub struct Load {
    /// Client processes' worth of connections (one Zenoh session each).
    pub clients: usize,
    /// Envs per client, real and dream alternately.
    pub envs_per_client: usize,
    /// How long every client steps.
    pub seconds: f64,
    /// Clients sending nothing but plans, back to back.
    pub planners: usize,
    /// Depth of those plans.
    pub plan_depth: u32,
    /// Each request's timeout: a request unanswered by then is lost.
    pub timeout: Duration,
}

/// What came back.
#[derive(Debug, Default, Clone)]
pub struct Report {
    /// Steps answered with the typed `overloaded`.
    pub overloaded_steps: u64,
    /// Plans answered with the typed `overloaded`.
    pub overloaded_plans: u64,
    /// Creates answered with the typed `overloaded` during setup (each retried).
    pub overloaded_creates: u64,
    /// Other typed errors (text of the first few).
    pub errors: Vec<String>,
    /// Requests without a reply within the timeout.
    pub lost: u64,
    /// Replies of the wrong shape or content.
    pub wrong: u64,
    /// Latencies (ms) of answered real steps, one per answer.
    pub real_ms: Vec<f64>,
    /// Of answered dream steps.
    pub dream_ms: Vec<f64>,
    /// Of answered plans.
    pub plan_ms: Vec<f64>,
    /// The server's resident memory before the load (MiB).
    pub rss_idle_mib: f64,
    /// Its peak during the load (MiB), sampled every 100 ms.
    pub rss_peak_mib: f64,
    /// Envs open at once.
    pub envs: usize,
    /// Per client, the time to connect, create and reset its envs (ms), before the load.
    pub setup_ms: Vec<f64>,
}

impl Report {
    /// Answered real-env steps.
    pub fn real_steps(&self) -> usize {
        self.real_ms.len()
    }

    /// Answered dream steps.
    pub fn dream_steps(&self) -> usize {
        self.dream_ms.len()
    }

    /// Answered plans.
    pub fn plans(&self) -> usize {
        self.plan_ms.len()
    }
}

/// The `q`-quantile of `v` (NaN when empty).
pub fn quantile(v: &[f64], q: f64) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    s[((s.len() - 1) as f64 * q).round() as usize]
}

/// The `info` of a made-up real-env server `id` in `namespace`, of this protocol version
/// and listing no `features` (as one from before them): what the tests' fake servers
/// answer.
pub fn made_up_info(namespace: &str, id: &str) -> InfoReply {
    InfoReply {
        server: "gats-serve".into(),
        server_id: id.into(),
        server_version: String::new(),
        protocol_version: PROTOCOL_VERSION,
        namespace: namespace.into(),
        env_kinds: vec![EnvKind::Real],
        sessions: 0,
        max_sessions: 4,
        model_queue: 0,
        plans_served: 0,
        max_sessions_per_client: 4,
        idle_timeout_s: 60.0,
        max_payload_bytes: 1 << 20,
        features: vec![],
        model: None,
    }
}

/// A loopback port that is free now, chosen below the kernel's ephemeral range (32768 and
/// up on Linux), so that no outgoing connection of this or another test is handed it
/// before the server binds it: a port from `bind(0)` was, once, in CI. Each call in a
/// process takes the next port of a range that the process id picks.
pub fn free_port() -> u16 {
    use std::sync::atomic::{AtomicU32, Ordering};
    static NEXT: AtomicU32 = AtomicU32::new(0);
    const LOW: u32 = 20_000;
    const SPAN: u32 = 12_000;
    let base = std::process::id().wrapping_mul(7_919) % SPAN;
    for _ in 0..SPAN {
        let port = (LOW + (base + NEXT.fetch_add(1, Ordering::Relaxed)) % SPAN) as u16;
        if std::net::TcpListener::bind(("127.0.0.1", port)).is_ok() {
            return port;
        }
    }
    panic!("no free loopback port in {LOW}..{}", LOW + SPAN)
}

/// Starts the `gats-serve` at `binary` with `args` in the repository root and waits for
/// its ready line (its stderr is dropped).
///
/// # Panics
/// If it cannot be started or says anything else first.
pub fn spawn_ready(binary: &str, args: &[&str]) -> Child {
    try_spawn_ready(binary, args).unwrap_or_else(|e| panic!("{e}"))
}

/// [`spawn_ready`], or what went wrong: it exited (or said something else) first.
pub fn try_spawn_ready(binary: &str, args: &[&str]) -> Result<Child, String> {
    let mut child = Command::new(binary)
        .args(args)
        .current_dir(concat!(env!("CARGO_MANIFEST_DIR"), "/.."))
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .map_err(|e| format!("cannot spawn gats-serve: {e}"))?;
    let mut lines = BufReader::new(child.stdout.take().expect("stdout")).lines();
    match lines.next() {
        Some(Ok(ready)) if ready.starts_with("gats-serve ready") => Ok(child),
        other => {
            let _ = child.kill();
            let _ = child.wait();
            Err(format!("gats-serve did not start: {other:?}"))
        }
    }
}

/// Starts `binary` listening on a free loopback port with `args` after `--listen`, and
/// returns it with its endpoint. Tried on three ports in turn: a port free when chosen may
/// be taken (by another test) before the server binds it.
pub fn spawn_listening(binary: &str, args: &[&str]) -> (Child, String) {
    let mut last = String::new();
    for _ in 0..3 {
        let endpoint = format!("tcp/127.0.0.1:{}", free_port());
        match try_spawn_ready(binary, &[&["--listen", &endpoint][..], args].concat()) {
            Ok(child) => return (child, endpoint),
            Err(e) => last = e,
        }
    }
    panic!("{last}")
}

/// A `gats-serve` on a free loopback port, killed on drop.
pub struct Server {
    child: Child,
    /// Its endpoint.
    pub endpoint: String,
}

impl Server {
    /// Starts `binary` with `--model model` and room for `max_sessions` envs.
    pub fn start(binary: &str, model: &str, max_sessions: usize) -> Server {
        let sessions = max_sessions.to_string();
        let (child, endpoint) = spawn_listening(
            binary,
            &[
                "--namespace",
                "load",
                "--model",
                model,
                "--max-sessions",
                &sessions,
            ],
        );
        Server { child, endpoint }
    }

    /// Resident memory now (MiB), from /proc.
    pub fn rss_mib(&self) -> f64 {
        let status = std::fs::read_to_string(format!("/proc/{}/status", self.child.id()))
            .unwrap_or_default();
        status
            .lines()
            .find_map(|l| l.strip_prefix("VmRSS:"))
            .and_then(|v| v.split_whitespace().next()?.parse::<f64>().ok())
            .map_or(f64::NAN, |kib| kib / 1024.0)
    }

    /// Still running.
    pub fn alive(&mut self) -> bool {
        matches!(self.child.try_wait(), Ok(None))
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn opts(endpoint: &str, timeout: Duration) -> ConnectOptions {
    ConnectOptions {
        endpoint: endpoint.into(),
        namespace: "load".into(),
        timeout,
        zenoh_config: None,
    }
}

/// One reply's outcome, into `r`.
fn count_err(r: &mut Report, e: ClientError, plan: bool) {
    match e {
        ClientError::Timeout { .. } => r.lost += 1,
        ClientError::Server(b) if b.code == ErrorCode::Overloaded => {
            if plan {
                r.overloaded_plans += 1;
            } else {
                r.overloaded_steps += 1;
            }
        }
        e => {
            if r.errors.len() < 8 {
                r.errors.push(e.to_string());
            }
        }
    }
}

fn merge(into: &mut Report, r: Report) {
    into.overloaded_steps += r.overloaded_steps;
    into.overloaded_plans += r.overloaded_plans;
    into.overloaded_creates += r.overloaded_creates;
    into.lost += r.lost;
    into.wrong += r.wrong;
    into.envs += r.envs;
    into.setup_ms.extend(r.setup_ms);
    into.errors.extend(r.errors);
    into.real_ms.extend(r.real_ms);
    into.dream_ms.extend(r.dream_ms);
    into.plan_ms.extend(r.plan_ms);
}

const OBS_BYTES: usize = gats_server::nets::FRAMES * gats_server::nets::PIX;

/// Every client's setup is done: the load starts for all at once, for `load.seconds`.
async fn start_together(barrier: &Barrier, load: &Load) -> Instant {
    barrier.wait().await;
    Instant::now() + Duration::from_secs_f64(load.seconds)
}

/// A client with its envs opened and reset (real and dream alternately; the ones that
/// failed counted in `r`), or `None` if it could not connect.
async fn open_envs(
    endpoint: &str,
    load: &Load,
    index: usize,
    r: &mut Report,
) -> Option<(Client, Vec<(u64, EnvKind)>)> {
    let client = Client::connect(opts(endpoint, load.timeout))
        .await
        .map_err(|e| count_err(r, e, false))
        .ok()?;
    let mut envs = Vec::new();
    for j in 0..load.envs_per_client {
        let kind = if j % 2 == 0 {
            EnvKind::Real
        } else {
            EnvKind::Dream
        };
        let created = create_retrying(&client, kind, r).await;
        let Ok(c) = created.map_err(|e| count_err(r, e, false)) else {
            continue;
        };
        let seed = (index * 1000 + j) as u64;
        match client.reset(c.env_id, Some(seed)).await {
            Ok(reset) if reset.obs.data.len() == OBS_BYTES => envs.push((c.env_id, kind)),
            Ok(_) => r.wrong += 1,
            Err(e) => count_err(r, e, false),
        }
    }
    Some((client, envs))
}

/// How long a client keeps retrying a create answered `overloaded`.
const CREATE_PATIENCE: Duration = Duration::from_secs(120);

/// A create, retried after a short pause while the server answers `overloaded` (as a
/// client should: nothing was done), for at most [`CREATE_PATIENCE`].
async fn create_retrying(
    client: &Client,
    kind: EnvKind,
    r: &mut Report,
) -> Result<gats_client::gats_schemas::CreateReply, ClientError> {
    let give_up = Instant::now() + CREATE_PATIENCE;
    loop {
        match client.create(kind, None).await {
            Err(ClientError::Server(b))
                if b.code == ErrorCode::Overloaded && Instant::now() < give_up =>
            {
                r.overloaded_creates += 1;
                tokio::time::sleep(Duration::from_millis(100)).await;
            }
            other => return other,
        }
    }
}

/// One client: connects, opens its envs, then steps them round-robin with varied actions
/// for the load's time.
async fn stepper(endpoint: String, load: Load, index: usize, barrier: Arc<Barrier>) -> Report {
    let mut r = Report::default();
    let setup = Instant::now();
    let opened = open_envs(&endpoint, &load, index, &mut r).await;
    r.setup_ms.push(setup.elapsed().as_secs_f64() * 1e3);
    let until = start_together(&barrier, &load).await;
    let Some((client, envs)) = opened else {
        return r;
    };
    r.envs = envs.len();
    let mut t = index;
    while Instant::now() < until && !envs.is_empty() {
        for &(id, kind) in &envs {
            t += 1;
            let start = Instant::now();
            match client.step(id, (t % 6) as i64).await {
                Ok(s) => {
                    let ms = start.elapsed().as_secs_f64() * 1e3;
                    if s.obs.data.len() != OBS_BYTES {
                        r.wrong += 1;
                    }
                    if kind == EnvKind::Real {
                        r.real_ms.push(ms);
                    } else {
                        r.dream_ms.push(ms);
                    }
                    if s.terminated || s.truncated {
                        if let Err(e) = client.reset(id, None).await {
                            count_err(&mut r, e, false);
                        }
                    }
                }
                Err(e) => count_err(&mut r, e, false),
            }
        }
    }
    for (id, _) in envs {
        let _ = client.close(id).await;
    }
    r
}

/// A real env's first observation, from a client of its own.
async fn first_obs(
    endpoint: &str,
    load: &Load,
    r: &mut Report,
) -> Result<(Client, Observation), ClientError> {
    let client = Client::connect(opts(endpoint, load.timeout)).await?;
    let c = create_retrying(&client, EnvKind::Real, r).await?;
    let obs = client.reset(c.env_id, Some(7)).await?.obs;
    Ok((client, obs))
}

/// One planner: plans from a real env's first observation, back to back, for the load's
/// time.
async fn planner(endpoint: String, load: Load, barrier: Arc<Barrier>) -> Report {
    let mut r = Report::default();
    let setup = first_obs(&endpoint, &load, &mut r).await;
    let until = start_together(&barrier, &load).await;
    let (client, obs) = match setup {
        Ok(x) => x,
        Err(e) => {
            count_err(&mut r, e, true);
            return r;
        }
    };
    let req = PlanRequest {
        obs: Some(obs),
        env_id: None,
        depth: load.plan_depth,
        gamma: 0.99,
        planner: Default::default(),
        simulations: 64,
        actions: Default::default(),
        seed: None,
        model_digest: None,
    };
    while Instant::now() < until {
        let start = Instant::now();
        match client.plan(&req).await {
            Ok(p) => {
                r.plan_ms.push(start.elapsed().as_secs_f64() * 1e3);
                if p.values.len() != 6 {
                    r.wrong += 1;
                }
            }
            Err(e) => count_err(&mut r, e, true),
        }
    }
    r
}

/// Runs `load` against `server`, sampling its memory every 100 ms.
///
/// # Panics
/// If no tokio runtime can be built.
pub fn run(server: &Server, load: &Load) -> Report {
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .expect("tokio runtime");
    let idle = server.rss_mib();
    let mut total = rt.block_on(async {
        let barrier = Arc::new(Barrier::new(load.clients + load.planners + 1));
        let mut tasks = Vec::new();
        for i in 0..load.clients {
            let (e, l, b) = (server.endpoint.clone(), load.clone(), barrier.clone());
            tasks.push(tokio::spawn(stepper(e, l, i, b)));
        }
        for _ in 0..load.planners {
            let (e, l, b) = (server.endpoint.clone(), load.clone(), barrier.clone());
            tasks.push(tokio::spawn(planner(e, l, b)));
        }
        let sampler = async {
            let until = start_together(&barrier, load).await + load.timeout;
            let mut peak = 0f64;
            while Instant::now() < until {
                peak = peak.max(server.rss_mib());
                tokio::time::sleep(Duration::from_millis(100)).await;
            }
            peak
        };
        let (results, peak) = tokio::join!(join_all(tasks), sampler);
        let mut total = Report {
            rss_peak_mib: peak,
            ..Report::default()
        };
        for r in results {
            merge(&mut total, r);
        }
        total
    });
    total.rss_idle_mib = idle;
    total
}

async fn join_all(tasks: Vec<tokio::task::JoinHandle<Report>>) -> Vec<Report> {
    let mut out = Vec::with_capacity(tasks.len());
    for t in tasks {
        out.push(t.await.unwrap_or_default());
    }
    out
}

//! `gats-serve`: serves gats environments over Zenoh.
//!
//! ```text
//! cargo run --release -p gats-server --bin gats-serve -- --listen tcp/127.0.0.1:7447
//! ```

use clap::Parser;
use gats_server::env::Rom;
use gats_server::nets::{Leaf, Precision};
use gats_server::plan::oracle::Emulator;
use gats_server::serve::{self, Limits, Service, ZenohOptions};
use gats_server::sim::{CopySim, EmulatorSim, NetSim, Simulator};
use std::path::PathBuf;
use std::time::Duration;

/// Serve gats environments (real ALE Pong) over Zenoh.
#[derive(Debug, Parser)]
#[command(version, about)]
struct Args {
    /// Zenoh endpoints to listen on (repeatable) [default: tcp/127.0.0.1:7447 unless
    /// --zenoh-config sets them, none with --connect].
    #[arg(long)]
    listen: Vec<String>,
    /// Zenoh endpoints to connect to (routers or peers; repeatable): a fleet of servers
    /// joins one router, and clients connect to the router.
    #[arg(long)]
    connect: Vec<String>,
    /// Serve the live viewer (a web page of the sessions, real | dream | difference and
    /// error curves) on this address, e.g. 127.0.0.1:8080 (port 0: any free port; the
    /// URL is printed). Session ids are capabilities: keep it on loopback.
    #[arg(long)]
    viewer: Option<std::net::SocketAddr>,
    /// A JSON5 Zenoh config file; --listen and --connect override its endpoints.
    #[arg(long)]
    zenoh_config: Option<PathBuf>,
    /// Key namespace: every key is gats/<namespace>/...
    #[arg(long, default_value = gats_schemas::DEFAULT_NAMESPACE)]
    namespace: String,
    /// The Pong ROM [default: $GATS_ROM, else roms/pong.bin].
    #[arg(long)]
    rom: Option<PathBuf>,
    /// Most env sessions held at once.
    #[arg(long, default_value_t = 64)]
    max_sessions: usize,
    /// Most sessions one client holds at once (the id its creates name; the gats clients
    /// send their Zenoh session's, one per process and endpoint) [default: half of
    /// --max-sessions]. A vector env's sub-envs are its client's.
    #[arg(long)]
    max_sessions_per_client: Option<usize>,
    /// Loaded emulators kept ready (and kept from closed envs) so that a create costs a
    /// state restore instead of a ROM load (~0.1 s, one at a time); 0 = none.
    #[arg(long, default_value_t = 8)]
    spare_emulators: usize,
    /// Seconds of inactivity after which a session is closed.
    #[arg(long, default_value_t = 300.0)]
    idle_timeout: f64,
    /// Seconds a client's liveliness token (both gats clients hold one while their
    /// process lives) may be gone before the sessions its creates named are closed: a
    /// client that crashed or was killed gives its sessions back then instead of after
    /// --idle-timeout; `off` keeps them to the idle timeout.
    #[arg(long, default_value_t = Grace(Some(serve::handler::DEFAULT_CLIENT_GRACE)), value_parser = parse_grace)]
    client_grace: Grace,
    /// Largest request payload accepted, in bytes.
    #[arg(long, default_value_t = 1 << 20)]
    max_payload_bytes: usize,
    /// The model for dream and paired sessions and plan queries: a `gats-train export`
    /// directory or a training run (the learned nets), `emulator` (the real game: an exact
    /// dream, plans by the oracle) or `copy` (the last frame again: the baseline)
    /// [default: $GATS_MODEL, else the shipped models/pong].
    #[arg(long, conflicts_with = "no_model")]
    model: Option<PathBuf>,
    /// Serve real envs only, without a learned model.
    #[arg(long)]
    no_model: bool,
    /// Most states one plan query may expand (Σ A^h of a full tree, simulations × A
    /// for UCT).
    #[arg(long, default_value_t = serve::handler::DEFAULT_MAX_PLAN_STATES)]
    max_plan_states: usize,
    /// Most model requests (dream and paired steps, plans, batches touching them) run
    /// at once; more wait up to 2 s for a place, then get `overloaded`.
    #[arg(long, default_value_t = 32)]
    max_model_requests: usize,
    /// Most real-env requests run at once (their own lane: model load never stalls them).
    #[arg(long, default_value_t = 256)]
    max_real_requests: usize,
    /// Deepest plan query accepted.
    #[arg(long, default_value_t = serve::handler::DEFAULT_MAX_PLAN_DEPTH)]
    max_plan_depth: u32,
    /// The nets' arithmetic: bf16 runs their matrix products on AMX tiles with f32
    /// accumulation, int8 on AVX-512 VNNI with i32 sums (server/README.md has their speed
    /// and fidelity beside f32's; `info` reports it as `model.precision`); auto is bf16
    /// where the CPU has AMX, else int8 where it has VNNI, else f32.
    #[arg(long, value_enum, default_value_t = Precision::Auto)]
    precision: Precision,
    /// What a plan's leaves are valued by: q (Q, trained on real frames) or q-prime (Q′,
    /// trained on the model's generated frames: the paper's choice). With the shipped
    /// model, Q's depth-1 choices agree with the true game's in 49 % of the states of a
    /// Q-greedy episode and Q′'s in 37 % (`gats-train plan-check`, server/README.md);
    /// `info` reports it as `model.leaves`. (`--model emulator` and `copy` value their
    /// leaves 0 whatever this says.)
    #[arg(long, value_enum, default_value_t = Leaf::Q)]
    leaves: Leaf,
}

/// The shipped model: `models/pong` under the working directory, else in the source tree.
fn default_model() -> Option<PathBuf> {
    if let Some(p) = std::env::var_os("GATS_MODEL") {
        return Some(PathBuf::from(p));
    }
    let local = PathBuf::from("models/pong");
    let source = PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../models/pong"));
    [local, source]
        .into_iter()
        .find(|p| p.join("meta.json").exists())
}

/// Longest `--idle-timeout` and `--client-grace` (a year; more would overflow the clock's
/// arithmetic).
const MAX_IDLE_TIMEOUT_S: u64 = 365 * 24 * 3600;

/// `--client-grace`: a positive number of seconds, or `off`.
#[derive(Debug, Clone, Copy)]
struct Grace(Option<Duration>);

impl std::fmt::Display for Grace {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self.0 {
            Some(d) => write!(f, "{}", d.as_secs_f64()),
            None => f.write_str("off"),
        }
    }
}

fn parse_grace(s: &str) -> Result<Grace, String> {
    if s == "off" {
        return Ok(Grace(None));
    }
    s.parse::<f64>()
        .ok()
        .and_then(positive_seconds)
        .map(|d| Grace(Some(d)))
        .ok_or_else(|| {
            format!("a positive number of seconds (at most {MAX_IDLE_TIMEOUT_S}) or `off`")
        })
}

/// `x` seconds where that is positive and at most [`MAX_IDLE_TIMEOUT_S`].
fn positive_seconds(x: f64) -> Option<Duration> {
    Duration::try_from_secs_f64(x)
        .ok()
        .filter(|d| !d.is_zero() && d.as_secs() <= MAX_IDLE_TIMEOUT_S)
}

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

#[tokio::main(flavor = "multi_thread")]
async fn main() -> anyhow::Result<()> {
    gats_server::keep_freed_memory();
    gats_server::init_logging("info,zenoh=warn");
    let args = Args::parse();
    args.precision.apply()?;
    gats_schemas::validate_namespace(&args.namespace).map_err(anyhow::Error::msg)?;
    let idle_timeout = positive_seconds(args.idle_timeout).ok_or_else(|| {
        anyhow::anyhow!(
            "--idle-timeout must be a positive number of seconds, at most {MAX_IDLE_TIMEOUT_S}"
        )
    })?;
    let mut rom = Rom::locate(args.rom.as_deref())?;
    if args.spare_emulators > 0 {
        rom = rom.with_spares(args.spare_emulators);
    }
    let limits = Limits {
        max_sessions: args.max_sessions,
        max_sessions_per_client: args
            .max_sessions_per_client
            .unwrap_or(args.max_sessions.div_ceil(2)),
        idle_timeout,
        max_payload_bytes: args.max_payload_bytes,
        max_plan_states: args.max_plan_states,
        max_model_requests: args.max_model_requests,
        max_real_requests: args.max_real_requests,
        client_grace: args.client_grace.0,
        ..Limits::default()
    };
    let config = serve::zenoh_config(&ZenohOptions {
        config_file: args.zenoh_config,
        listen: (!args.listen.is_empty()).then_some(args.listen),
        connect: args.connect,
        max_message_bytes: Some(serve::zenoh::max_message_bytes(args.max_payload_bytes)),
    })?;
    let model = match (&args.model, args.no_model) {
        (_, true) => None,
        (Some(p), false) => Some(p.clone()),
        (None, false) => {
            let found = default_model();
            if found.is_none() {
                tracing::warn!("no model found (models/pong, $GATS_MODEL): serving real envs only");
            }
            found
        }
    };
    let depth = args.max_plan_depth;
    match model.as_ref().and_then(|p| p.to_str()) {
        Some("emulator") => {
            let emu = Emulator::new(&rom, Default::default())?;
            let service = Service::new(&args.namespace, rom, limits);
            run(
                service.with_model(EmulatorSim(emu), depth)?,
                config,
                args.viewer,
            )
            .await
        }
        Some("copy") => {
            let sim = CopySim::new(
                gats_server::env::AtariEnv::new(&rom, Default::default())?.num_actions(),
            );
            let service = Service::new(&args.namespace, rom, limits);
            run(service.with_model(sim, depth)?, config, args.viewer).await
        }
        _ => {
            let service = Service::<NetSim>::new(&args.namespace, rom, limits);
            let Some(path) = model else {
                return run(service, config, args.viewer).await;
            };
            let t = std::time::Instant::now();
            let sim = NetSim::load(&path)
                .map_err(|e| anyhow::anyhow!("cannot load the model: {e}"))?
                .with_leaves(args.leaves);
            tracing::info!(
                "model {} loaded in {:.1} s: trained {} steps, ngf {}, {} arithmetic, {} at the leaves",
                path.display(),
                t.elapsed().as_secs_f64(),
                sim.meta().step,
                sim.meta().config.nets.ngf,
                Precision::current().name(),
                args.leaves.name()
            );
            run(service.with_model(sim, depth)?, config, args.viewer).await
        }
    }
}

async fn run<S: Simulator>(
    service: Service<S>,
    config: zenoh::Config,
    viewer: Option<std::net::SocketAddr>,
) -> anyhow::Result<()> {
    serve::serve(service, config, viewer, serve::shutdown_signal()).await
}

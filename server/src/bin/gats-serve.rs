//! `gats-serve`: serves gats environments over Zenoh.
//!
//! ```text
//! cargo run --release -p gats-server --bin gats-serve -- --listen tcp/127.0.0.1:7447
//! ```

use clap::Parser;
use gats_server::env::Rom;
use gats_server::serve::{self, Limits, Service, ZenohOptions};
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

/// Serve gats environments (real ALE Pong) over Zenoh.
#[derive(Debug, Parser)]
#[command(version, about)]
struct Args {
    /// Zenoh endpoints to listen on (repeatable) [default: tcp/127.0.0.1:7447 unless
    /// --zenoh-config sets them].
    #[arg(long)]
    listen: Vec<String>,
    /// Zenoh endpoints to connect to (routers or peers; repeatable).
    #[arg(long)]
    connect: Vec<String>,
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
    /// Seconds of inactivity after which a session is closed.
    #[arg(long, default_value_t = 300.0)]
    idle_timeout: f64,
    /// Largest request payload accepted, in bytes.
    #[arg(long, default_value_t = 1 << 20)]
    max_payload_bytes: usize,
}

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

#[tokio::main(flavor = "multi_thread")]
async fn main() -> anyhow::Result<()> {
    gats_server::keep_freed_memory();
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| "info,zenoh=warn".into()),
        )
        .with_writer(std::io::stderr)
        .init();
    let args = Args::parse();
    gats_schemas::validate_namespace(&args.namespace).map_err(anyhow::Error::msg)?;
    if !(args.idle_timeout.is_finite() && args.idle_timeout > 0.0) {
        anyhow::bail!("--idle-timeout must be a positive number of seconds");
    }
    let rom = Rom::locate(args.rom.as_deref())?;
    let limits = Limits {
        max_sessions: args.max_sessions,
        idle_timeout: Duration::from_secs_f64(args.idle_timeout),
        max_payload_bytes: args.max_payload_bytes,
    };
    let config = serve::zenoh_config(&ZenohOptions {
        config_file: args.zenoh_config,
        listen: (!args.listen.is_empty()).then_some(args.listen),
        connect: args.connect,
    })?;
    let service = Arc::new(Service::new(&args.namespace, rom, limits));
    serve::serve(service, config, serve::shutdown_signal()).await
}

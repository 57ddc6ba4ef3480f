//! Load on a real `gats-serve` over loopback: `bench/load [CLIENTS ENVS SECONDS PLANNERS
//! DEPTH MODEL]` (default 64 4 60 4 2 models/pong). Prints what came back — answered,
//! overloaded, other errors, lost, wrong — the real and dream step latencies (p50, p99),
//! plan latencies and the server's resident memory, as `ROW name value` lines.

#[path = "../tests/support/mod.rs"]
mod support;

use std::time::Duration;
use support::{quantile, Load, Server};

fn main() {
    let args: Vec<String> = std::env::args()
        .skip(1)
        .filter(|a| a != "--bench")
        .collect();
    let num = |i: usize, default: f64| args.get(i).and_then(|a| a.parse().ok()).unwrap_or(default);
    let cfg = Load {
        clients: num(0, 64.0) as usize,
        envs_per_client: num(1, 4.0) as usize,
        seconds: num(2, 60.0),
        planners: num(3, 4.0) as usize,
        plan_depth: num(4, 2.0) as u32,
        timeout: Duration::from_secs(10),
    };
    let model = args.get(5).cloned().unwrap_or_else(|| "models/pong".into());
    let sessions = cfg.clients * cfg.envs_per_client + cfg.planners;
    let mut server = Server::start(env!("CARGO_BIN_EXE_gats-serve"), &model, sessions);
    println!(
        "## {} clients x {} envs (real, dream alternately) for {} s beside {} planners at depth {}, model {model}, timeout {:?}",
        cfg.clients, cfg.envs_per_client, cfg.seconds, cfg.planners, cfg.plan_depth, cfg.timeout
    );
    let r = support::run(&server, &cfg);
    let most = r.setup_ms.iter().copied().fold(f64::NAN, f64::max);
    let rows: [(&str, f64); 19] = [
        ("envs_open", r.envs as f64),
        ("setup_p50_ms", quantile(&r.setup_ms, 0.5)),
        ("setup_max_ms", most),
        ("real_steps", r.real_steps() as f64),
        ("dream_steps", r.dream_steps() as f64),
        ("plans", r.plans() as f64),
        ("overloaded_steps", r.overloaded_steps as f64),
        ("overloaded_plans", r.overloaded_plans as f64),
        ("overloaded_creates", r.overloaded_creates as f64),
        ("other_errors", r.errors.len() as f64),
        ("lost", r.lost as f64),
        ("wrong", r.wrong as f64),
        ("real_step_p50_ms", quantile(&r.real_ms, 0.5)),
        ("real_step_p99_ms", quantile(&r.real_ms, 0.99)),
        ("dream_step_p50_ms", quantile(&r.dream_ms, 0.5)),
        ("dream_step_p99_ms", quantile(&r.dream_ms, 0.99)),
        ("plan_p50_ms", quantile(&r.plan_ms, 0.5)),
        ("rss_idle_mib", r.rss_idle_mib),
        ("rss_peak_mib", r.rss_peak_mib),
    ];
    for (name, v) in rows {
        println!("ROW {name} {v:.1}");
    }
    println!(
        "ROW steps_per_s {:.1}",
        (r.real_steps() + r.dream_steps()) as f64 / cfg.seconds
    );
    for e in &r.errors {
        println!("# error: {e}");
    }
    println!("# server alive after the load: {}", server.alive());
}

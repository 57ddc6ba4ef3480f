//! A short load run (the bench's `bench/load`, much smaller): 6 clients × 2 envs (real
//! and dream) for 4 s beside 2 clients planning back to back, on the copy model. Nothing
//! is lost or wrong, steps are never turned away, every error is typed, and the server is
//! still up with bounded memory. (Small because opening an env costs two ROM loads,
//! serialised: ~0.2 s each on this loaded 2-core machine.)

mod support;

use std::time::Duration;
use support::{quantile, Load, Server};

#[test]
fn many_clients_and_a_plan_flood_lose_nothing() {
    let mut server = Server::start(env!("CARGO_BIN_EXE_gats-serve"), "copy", 64);
    let cfg = Load {
        clients: 6,
        envs_per_client: 2,
        seconds: 4.0,
        planners: 2,
        plan_depth: 2,
        timeout: Duration::from_secs(20),
    };
    let r = support::run(&server, &cfg);
    assert_eq!(r.envs, 12, "every env was opened: {r:?}");
    assert_eq!((r.lost, r.wrong), (0, 0), "{r:?}");
    assert!(
        r.errors.is_empty(),
        "untyped or unexpected errors: {:?}",
        r.errors
    );
    assert_eq!(r.overloaded_steps, 0, "steps turned away at 6 clients");
    assert!(r.real_steps() > 100 && r.dream_steps() > 100, "{r:?}");
    assert!(r.plans() as u64 + r.overloaded_plans > 0, "{r:?}");
    assert!(quantile(&r.real_ms, 0.99) < 5_000.0);
    assert!(server.alive());
    assert!(r.rss_peak_mib < 2048.0, "server RSS {} MiB", r.rss_peak_mib);
}

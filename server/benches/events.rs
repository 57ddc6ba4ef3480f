//! What a session's event stream costs its steps, in process, side by side in one run:
//!
//! ```text
//! cargo bench -p gats-server --bench events -- [--rounds 9] [--steps 400]
//! ```
//! A real-env session stepped through the router (`Service::handle`, as a query would),
//! rounds interleaved over three setups: no event sinks at all (`none`), the Zenoh sink
//! with nobody subscribed (`unwatched`: what every served session pays), and the Zenoh
//! sink with a subscriber on the session's events key (`watched`: the event built,
//! encoded and published per step). Prints `MEDIAN step_us <setup>` (median over rounds
//! of the per-round median step) and `RATIO unwatched/none` and `watched/none`.

mod common;
use common::{arg, median};
use gats_schemas::*;
use gats_server::env::Rom;
use gats_server::serve::zenoh::ZenohEvents;
use gats_server::serve::{Limits, Service};
use gats_server::sim::CopySim;
use std::sync::Arc;
use std::time::Instant;
use zenoh::Wait;

fn session(svc: &Service<CopySim>) -> u64 {
    let req = CreateRequest {
        kind: EnvKind::Real,
        options: None,
        client: None,
    };
    let reply = svc
        .handle(&svc.keys().create(), &encode(&req).unwrap())
        .expect("create");
    let id = decode::<CreateReply>(&reply).unwrap().env_id;
    let reset = encode(&ResetRequest { seed: Some(1) }).unwrap();
    svc.handle(&svc.keys().reset(id), &reset).expect("reset");
    id
}

/// Per-step microseconds of `steps` steps (median).
fn steps_us(svc: &Service<CopySim>, id: u64, steps: usize) -> f64 {
    let key = svc.keys().step(id);
    let body = encode(&StepRequest { action: 2 }).unwrap();
    let mut t = Vec::with_capacity(steps);
    for _ in 0..steps {
        let start = Instant::now();
        let r = svc.handle(&key, &body);
        t.push(start.elapsed().as_secs_f64() * 1e6);
        if let Ok(bytes) = r {
            let s: StepReply = decode(&bytes).unwrap();
            if s.terminated || s.truncated {
                let reset = encode(&ResetRequest { seed: None }).unwrap();
                svc.handle(&svc.keys().reset(id), &reset).expect("reset");
            }
        }
    }
    median(t)
}

fn main() {
    let rounds: usize = arg("--rounds", 9);
    let steps: usize = arg("--steps", 400);
    let rom = Rom::locate(None).expect("ROM: run scripts/setup");
    let mut config = zenoh::Config::default();
    config
        .insert_json5("scouting/multicast/enabled", "false")
        .unwrap();
    config.insert_json5("listen/endpoints", "[]").unwrap();
    let zsession = zenoh::open(config).wait().expect("zenoh");
    let service = |events: bool| {
        let svc = Service::new("bench", rom.clone(), Limits::default())
            .with_model(CopySim::new(6), 1)
            .expect("service");
        if events {
            let sink = ZenohEvents::new(zsession.clone(), svc.keys().clone());
            svc.with_events(Arc::new(sink))
        } else {
            svc
        }
    };
    let none = service(false);
    let unwatched = service(true);
    let watched = service(true);
    let (a, b, c) = (session(&none), session(&unwatched), session(&watched));
    let received = Arc::new(std::sync::atomic::AtomicU64::new(0));
    let counter = received.clone();
    let _sub = zsession
        .declare_subscriber(watched.keys().events(c))
        .callback(move |_| {
            counter.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        })
        .wait()
        .expect("subscriber");
    std::thread::sleep(std::time::Duration::from_millis(300));
    let (mut tn, mut tu, mut tw) = (Vec::new(), Vec::new(), Vec::new());
    for _ in 0..rounds.max(1) {
        tn.push(steps_us(&none, a, steps));
        tu.push(steps_us(&unwatched, b, steps));
        tw.push(steps_us(&watched, c, steps));
    }
    let (n, u, w) = (median(tn), median(tu), median(tw));
    println!("MEDIAN step_us none {n:.1}");
    println!("MEDIAN step_us unwatched {u:.1}");
    println!("MEDIAN step_us watched {w:.1}");
    println!("RATIO unwatched/none {:.3}", u / n);
    println!("RATIO watched/none {:.3}", w / n);
    println!(
        "# events received by the subscriber: {} (of {} steps)",
        received.load(std::sync::atomic::Ordering::Relaxed),
        rounds * steps
    );
}

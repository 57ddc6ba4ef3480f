//! The served model from Rust: a dreamed episode, a paired run with its per-step error,
//! and plan answers.
//!
//! ```text
//! cargo run --release -p gats-server --bin gats-serve &
//! cargo run --release -p gats-client --example dream -- [ENDPOINT] [SEED]
//! ```

use gats_client::gats_schemas::{EnvKind, EnvOptions};
use gats_client::{blocking, plan_request, ConnectOptions, Env};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut args = std::env::args().skip(1);
    let mut opts = ConnectOptions::default();
    if let Some(endpoint) = args.next() {
        opts.endpoint = endpoint;
    }
    let seed: u64 = args.next().map(|s| s.parse()).transpose()?.unwrap_or(0);
    let client = blocking::Client::connect(opts)?;
    let Some(model) = client.server_info().model.clone() else {
        return Err(
            "this server runs without a model (start gats-serve without --no-model)".into(),
        );
    };
    println!(
        "model {}: {} training steps, ngf {}, plans up to depth {}",
        model.path, model.train_steps, model.ngf, model.max_plan_depth
    );

    // A dream: the model plays the environment; the agent follows the planner's Q values.
    let horizon = EnvOptions {
        horizon: Some(200),
        ..EnvOptions::default()
    };
    let mut dream = client.make(EnvKind::Dream, Some(horizon))?;
    dream.reset(Some(seed))?;
    let start = std::time::Instant::now();
    let (mut steps, mut ret) = (0u64, 0.0);
    loop {
        let plan = client.plan(&plan_request(None, Some(dream.env_id()), 0))?;
        let s = dream.step(i64::from(plan.action))?;
        steps += 1;
        ret += s.reward;
        if s.terminated || s.truncated {
            break;
        }
    }
    println!(
        "dream: {steps} steps, return {ret:+}, {:.1} ms per planned step",
        start.elapsed().as_secs_f64() * 1e3 / steps as f64
    );

    // Paired: real and dream side by side; resync every 8 steps.
    let mut paired = client.make(EnvKind::Paired, None)?;
    paired.reset(Some(seed))?;
    let mut psnr = vec![Vec::new(); 8];
    for t in 0..64u64 {
        if t % 8 == 0 && t > 0 {
            client.resync(paired.env_id())?;
        }
        let s = paired.step((t % 6) as i64)?;
        if let Some(p) = s.info.paired {
            psnr[(p.steps_since_sync as usize - 1).min(7)].push(p.psnr);
        }
    }
    let means: Vec<String> = psnr
        .iter()
        .map(|v| format!("{:.1}", v.iter().sum::<f64>() / v.len().max(1) as f64))
        .collect();
    println!(
        "paired: mean PSNR (dB) 1..8 steps after a sync: {}",
        means.join(" ")
    );

    for depth in 0..=2 {
        let p = client.plan(&plan_request(None, Some(paired.env_id()), depth))?;
        println!(
            "plan depth {depth}: action {} values {:?} ({} leaves, {:.1} ms)",
            p.action, p.values, p.leaves, p.time_ms
        );
    }
    Ok(())
}

//! The training loop end to end on real Pong with tiny nets: checkpoints load back to
//! identical nets, and a resumed run continues exactly as the uninterrupted one.

use clap::Parser;
use gats_server::ckpt;
use gats_server::env::Rom;
use gats_server::learn::nets::{Agent, NET_NAMES};
use gats_server::learn::train::Trainer;
use gats_server::learn::Config;
use gats_server::learn::RunCheckpoint;
use gats_server::nets::Leaf;
use rand::SeedableRng;
use rand_pcg::Pcg64;
use std::path::{Path, PathBuf};

#[derive(Parser)]
struct Cli {
    #[command(flatten)]
    config: Config,
}

fn tiny(steps: u64) -> Config {
    let s = steps.to_string();
    Cli::parse_from([
        "gats-train",
        "--depth",
        "1",
        "--steps",
        &s,
        "--seed",
        "3",
        "--learning-starts",
        "40",
        "--replay-capacity",
        "1000",
        "--batch-size",
        "4",
        "--gan-batch",
        "2",
        "--ngf",
        "4",
        "--model-freq",
        "8",
        "--target-update",
        "50",
        "--log-every",
        "20",
        "--ckpt-every",
        "60",
        "--eps-decay-steps",
        "100",
        "--eps-end",
        "0.5",
    ])
    .config
}

fn rom() -> Rom {
    Rom::locate(None).expect("ROM: run scripts/setup")
}

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("gats-train-test-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

fn weights(dir: &Path) -> Vec<Vec<f32>> {
    let ck = RunCheckpoint::load(dir, &NET_NAMES, &[]).unwrap();
    let mut out = Vec::new();
    for name in NET_NAMES {
        let mut t: Vec<_> = ck.tensors[name].iter().collect();
        t.sort_by(|a, b| a.0.cmp(b.0));
        for (_, v) in t {
            out.push(v.flatten_all().unwrap().to_vec1::<f32>().unwrap());
        }
    }
    out
}

/// CSV rows without the wall-clock columns (planner_ms, steps_per_s).
fn rows(path: &Path) -> Vec<String> {
    std::fs::read_to_string(path)
        .unwrap()
        .lines()
        .map(|l| {
            let c: Vec<&str> = l.split(',').collect();
            if c.len() == 11 {
                [&c[..7], &c[9..]].concat().join(",")
            } else {
                l.to_string()
            }
        })
        .collect()
}

#[test]
fn resume_continues_exactly_like_the_uninterrupted_run() {
    let rom = rom();
    let (a, b) = (tmp("a"), tmp("b"));
    let mut whole = Trainer::new(tiny(120), &rom, &a).unwrap();
    whole.run(true).unwrap();

    let mut first = Trainer::new(tiny(60), &rom, &b).unwrap();
    first.run(true).unwrap();
    drop(first);
    let mut second = Trainer::resume(&b, &rom, Some(120)).unwrap();
    assert_eq!(second.step, 60);
    let mut at60 = Trainer::new(tiny(60), &rom, &tmp("d")).unwrap();
    at60.run(true).unwrap();
    assert_eq!(
        at60.state_digest(),
        second.state_digest(),
        "the resumed state differs"
    );
    second.run(true).unwrap();

    assert_eq!(rows(&a.join("metrics.csv")), rows(&b.join("metrics.csv")));
    assert_eq!(rows(&a.join("episodes.csv")), rows(&b.join("episodes.csv")));
    let (wa, wb) = (weights(&a), weights(&b));
    assert_eq!(wa.len(), wb.len());
    for (x, y) in wa.iter().zip(&wb) {
        assert_eq!(x, y, "weights differ after resume");
    }
    // The run did learn something: Q moved away from its initialisation.
    let mut init = Trainer::new(tiny(0), &rom, &tmp("c")).unwrap();
    init.checkpoint().unwrap();
    assert_ne!(weights(&tmp_keep("c"))[0], wa[0]);
    for d in [a, b, tmp_keep("c")] {
        let _ = std::fs::remove_dir_all(d);
    }
}

fn tmp_keep(name: &str) -> PathBuf {
    std::env::temp_dir().join(format!("gats-train-test-{}-{name}", std::process::id()))
}

#[test]
fn checkpoint_loads_back_to_identical_outputs() {
    let rom = rom();
    let dir = tmp("ck");
    let mut t = Trainer::new(tiny(50), &rom, &dir).unwrap();
    t.run(true).unwrap();
    let ck = RunCheckpoint::load(&dir, &NET_NAMES, &[]).unwrap();
    let mut rng = Pcg64::seed_from_u64(99);
    let loaded = Agent::new(
        &ck.meta.config,
        ck.meta.num_actions,
        &candle_core::Device::Cpu,
        &mut rng,
    )
    .unwrap();
    for (i, name) in NET_NAMES.iter().enumerate() {
        ckpt::load_into(&loaded.vars[i], &ck.tensors[*name], name).unwrap();
    }
    let mut states = Vec::new();
    assert!(t.replay.write_stack(30, &mut states));
    assert!(t.replay.write_stack(31, &mut states));
    assert_eq!(
        t.agent.q_values(Leaf::Q, &states).unwrap(),
        loaded.q_values(Leaf::Q, &states).unwrap()
    );
    let g1 = t
        .agent
        .generate_stacks(&states, &[1, 2], &mut Pcg64::seed_from_u64(5))
        .unwrap();
    let g2 = loaded
        .generate_stacks(&states, &[1, 2], &mut Pcg64::seed_from_u64(5))
        .unwrap();
    assert_eq!(g1, g2);
    // A truncated weight file is refused with its name, not a panic.
    let q = ckpt::dir_of(&dir).join("q.safetensors");
    let bytes = std::fs::read(&q).unwrap();
    std::fs::write(&q, &bytes[..bytes.len() / 3]).unwrap();
    let err = RunCheckpoint::load(&dir, &NET_NAMES, &[])
        .err()
        .expect("truncated file accepted");
    assert!(err.to_string().contains("q.safetensors"), "{err}");
    let _ = std::fs::remove_dir_all(dir);
}

/// `gats-train export` then `gats-train eval` on the export (f16 weights, no target net or
/// critic): the figures land in the export's own meta.json and eval.csv, with the RP's
/// confusion matrix counting every held-out transition of both plays.
#[test]
fn eval_runs_on_an_exported_model() {
    let rom = rom();
    let run = tmp("export-run");
    Trainer::new(tiny(60), &rom, &run)
        .unwrap()
        .run(true)
        .unwrap();
    let out = tmp("export-out");
    let bin = env!("CARGO_BIN_EXE_gats-train");
    let rom_path = rom.path().to_str().unwrap();
    let ok = |args: &[&str]| {
        let o = std::process::Command::new(bin)
            .args(["--rom", rom_path])
            .args(args)
            .output()
            .unwrap();
        assert!(
            o.status.success(),
            "gats-train {args:?}: {}",
            String::from_utf8_lossy(&o.stderr)
        );
    };
    let (run_s, out_s) = (run.to_str().unwrap(), out.to_str().unwrap());
    ok(&["export", "--model", run_s, "--out", out_s]);
    ok(&[
        "eval",
        "--model",
        out_s,
        "--episodes",
        "1",
        "--max-steps",
        "120",
        "--horizon",
        "2",
        "--samples",
        "4",
        "--play-steps",
        "40",
        "--plays",
        "2",
    ]);
    let csv = std::fs::read_to_string(out.join("eval.csv")).unwrap();
    assert_eq!(csv.lines().count(), 3, "header + 2 steps: {csv}");
    assert!(
        csv.starts_with("k,ball_px,copy_ball_px,ball_presence"),
        "{csv}"
    );
    let play = std::fs::read_to_string(out.join("eval_play.csv")).unwrap();
    let envs: Vec<&str> = play
        .lines()
        .skip(1)
        .map(|l| &l[..l.find(',').unwrap()])
        .collect();
    assert_eq!(envs, ["dream", "dream_argmax_reward", "real"], "{play}");
    assert!(out.join("eval.png").exists() && out.join("eval_frames.png").exists());
    let meta: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("meta.json")).unwrap()).unwrap();
    let f = &meta["fidelity"];
    let confusion: Vec<Vec<u64>> = serde_json::from_value(f["rp_confusion"].clone()).unwrap();
    let counted: u64 = confusion.iter().flatten().sum();
    assert_eq!(counted, f["transitions"].as_u64().unwrap());
    assert!(counted > 200, "{counted} held-out transitions of two plays");
    assert_eq!(f["plays"], 2);
    assert_eq!(f["rollouts"], 8, "4 samples from each play");
    for key in [
        "ball_px",
        "copy_ball_px",
        "ball_presence",
        "changed_l1",
        "copy_changed_l1",
    ] {
        assert_eq!(
            f[key].as_array().map(Vec::len),
            Some(2),
            "{key}: {}",
            f[key]
        );
    }
    // Presence agreement is a share; the long-horizon play is recorded for both envs.
    let presence = f["copy_ball_presence"][0].as_f64().unwrap();
    assert!((0.0..=1.0).contains(&presence), "{presence}");
    // What presence misses is a ball lost or kept, a serve early or late; copying only
    // keeps a ball that left and misses a serve.
    for k in 0..2 {
        let at = |name: &str| f[name][k].as_f64().unwrap();
        let model = [
            "ball_presence",
            "ball_lost",
            "ball_kept",
            "serve_early",
            "serve_late",
        ];
        let copy = ["copy_ball_presence", "copy_ball_kept", "copy_serve_late"];
        for (who, parts) in [("model", &model[..]), ("copy", &copy[..])] {
            let sum: f64 = parts.iter().map(|p| at(p)).sum();
            assert!((sum - 1.0).abs() < 1e-9, "{who} k = {}: {sum}", k + 1);
        }
    }
    // The leaves' gap (Q′ on generated frames) beside Q's, both against Q on real ones.
    for key in ["q_gap", "q_prime_gap"] {
        let gap = f[key].as_f64().unwrap_or(f64::NAN);
        assert!(gap.is_finite() && gap >= 0.0, "{key} {gap}");
    }
    let header = csv.lines().next().unwrap();
    assert!(
        header
            .ends_with("ball_lost,ball_kept,copy_ball_kept,serve_early,serve_late,copy_serve_late"),
        "{header}"
    );
    assert_eq!(f["real_steps"].as_u64(), Some(40));
    assert_eq!(f["dream_steps"].as_u64(), Some(40));

    // play: real episodes on the planner of depth 1, capped, one CSV row each.
    ok(&[
        "play",
        "--model",
        out_s,
        "--depth",
        "1",
        "--episodes",
        "2",
        "--max-episode-steps",
        "30",
    ]);
    let csv = std::fs::read_to_string(out.join("play_depth1.csv")).unwrap();
    let rows: Vec<&str> = csv.lines().skip(1).collect();
    assert_eq!(rows.len(), 2, "{csv}");
    assert!(
        rows[0].starts_with("9001,1,q,model,0.25,") && rows[0].ends_with(",30"),
        "{csv}"
    );
    assert!(rows[1].starts_with("9002,"), "{csv}");
    // The same plans in the true game, in a file of their own.
    ok(&[
        "play",
        "--model",
        out_s,
        "--depth",
        "1",
        "--world",
        "emulator",
        "--episodes",
        "1",
        "--max-episode-steps",
        "20",
    ]);
    let csv = std::fs::read_to_string(out.join("play_depth1_emulator.csv")).unwrap();
    assert!(
        csv.lines()
            .nth(1)
            .is_some_and(|r| r.starts_with("9001,1,q,emulator,0.25,") && r.ends_with(",20")),
        "{csv}"
    );
    // plan-check: one row per state and planned action, a summary of as many states.
    ok(&["plan-check", "--model", out_s, "--max-episode-steps", "12"]);
    let rows = std::fs::read_to_string(out.join("plan_check.csv")).unwrap();
    assert_eq!(rows.lines().count(), 1 + 12 * 3, "{rows}");
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("plan_check.json")).unwrap())
            .unwrap();
    assert_eq!(summary["states"], 12);
    let agree = summary["agree_model_true"].as_f64().unwrap();
    assert!((0.0..=1.0).contains(&agree), "{summary}");
}

/// `--precision` is for the commands that only infer: a training stage under bf16 or int8
/// would train on their gradients, so it is refused before anything runs.
#[test]
fn training_refuses_a_precision_other_than_f32() {
    let out = tmp("precision-refused");
    for (precision, args) in [
        ("bf16", vec!["train", "--steps", "10", "--out"]),
        ("auto", vec!["model", "--data", "nowhere", "--out"]),
        ("int8", vec!["collect", "--steps", "10", "--out"]),
    ] {
        let o = std::process::Command::new(env!("CARGO_BIN_EXE_gats-train"))
            .args(["--precision", precision])
            .args(&args)
            .arg(&out)
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(
            !o.status.success(),
            "gats-train {args:?} ran under {precision}"
        );
        assert!(err.contains("training is f32"), "{err}");
        assert!(!out.exists(), "{precision}: it wrote {}", out.display());
    }
}

//! The recipe's stages on tiny budgets: a collected dataset is reproducible from its seed,
//! the model stage trains the model nets with Q frozen and resumes exactly, and both
//! `train` and `model` warm-start from an exported model.

use clap::Parser;
use gats_schemas::EnvOptions;
use gats_server::env::Rom;
use gats_server::learn::config::CriticStep;
use gats_server::learn::nets::NET_NAMES;
use gats_server::learn::stages::{self, ModelStage, StageInputs};
use gats_server::learn::train::Trainer;
use gats_server::learn::Config;
use gats_server::learn::RunCheckpoint;
use gats_server::nets::bundle::GDM_EMA;
use gats_server::nets::Nets;
use std::collections::HashMap;
use std::path::{Path, PathBuf};

#[derive(Parser)]
struct Cli {
    #[command(flatten)]
    config: Config,
}

fn tiny() -> Config {
    Cli::parse_from([
        "gats-train",
        "--steps",
        "60",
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
        "--log-every",
        "20",
        "--ckpt-every",
        "60",
        "--self-feed-ramp",
        "4",
        "--chain-batch",
        "2",
        "--chain-len",
        "3",
    ])
    .config
}

fn rom() -> Rom {
    Rom::locate(None).expect("ROM: run scripts/setup")
}

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("gats-stages-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

/// A dataset of `steps` of random play without sticky actions (seed 4), at `tmp(name)`.
fn random_play(name: &str, steps: u64) -> PathBuf {
    let opts = EnvOptions {
        repeat_action_probability: 0.0,
        ..EnvOptions::default()
    };
    let data = tmp(name);
    stages::collect(&rom(), None, opts, steps, 4, &data, true).unwrap();
    data
}

/// Every tensor of net `name` in the checkpoint or export at `dir`, as f32.
fn net(dir: &Path, name: &str) -> HashMap<String, Vec<f32>> {
    let ck = RunCheckpoint::load(dir, &[name], &[]).unwrap();
    ck.tensors[name]
        .iter()
        .map(|(k, t)| {
            let v = t.to_dtype(candle_core::DType::F32).unwrap();
            (k.clone(), v.flatten_all().unwrap().to_vec1().unwrap())
        })
        .collect()
}

/// The GDM weights of served nets, as [`net`] reads a checkpoint's.
fn served_gdm(nets: &Nets) -> HashMap<String, Vec<f32>> {
    let data = nets.vars().gdm.data().lock().unwrap();
    data.iter()
        .map(|(k, v)| {
            (
                k.clone(),
                v.as_tensor().flatten_all().unwrap().to_vec1().unwrap(),
            )
        })
        .collect()
}

fn gats_train(args: &[&str]) {
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_gats-train"))
        .args(["--rom", rom().path().to_str().unwrap()])
        .args(args)
        .output()
        .unwrap();
    assert!(
        o.status.success(),
        "gats-train {args:?}: {}",
        String::from_utf8_lossy(&o.stderr)
    );
}

/// `gats-train export --model model --out tmp(name)`: the export's directory.
fn export_of(model: &Path, name: &str) -> PathBuf {
    let out = tmp(name);
    gats_train(&[
        "export",
        "--model",
        model.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    out
}

/// A tiny trained run exported as gats-serve would load it.
fn export() -> PathBuf {
    let run = tmp("run");
    Trainer::new(tiny(), &rom(), &run)
        .unwrap()
        .run(true)
        .unwrap();
    export_of(&run, "export")
}

#[test]
fn stages_chain_from_an_export() {
    let rom = rom();
    let exported = export();
    let opts = EnvOptions {
        repeat_action_probability: 0.0,
        ..EnvOptions::default()
    };

    // collect: the same seed and policy give the same dataset, byte for byte.
    let (d1, d2) = (tmp("data1"), tmp("data2"));
    let a = stages::collect(&rom, None, opts.clone(), 300, 8, &d1, true).unwrap();
    let b = stages::collect(&rom, None, opts.clone(), 300, 8, &d2, true).unwrap();
    assert_eq!(a, b);
    assert_eq!(a.steps, 300);
    assert_eq!(a.shares.agent, 0.0, "no agent: no agent stretches");
    let (replay, info) = stages::load_dataset(&d1).unwrap();
    assert_eq!(info, a);
    assert!(replay.len() >= 300);
    // A damaged dataset is refused with its file named.
    let bin = d2.join("dataset.bin");
    let mut bytes = std::fs::read(&bin).unwrap();
    let mid = bytes.len() / 2;
    bytes[mid] ^= 0xff;
    std::fs::write(&bin, bytes).unwrap();
    let err = stages::load_dataset(&d2).expect_err("damaged dataset accepted");
    assert!(err.to_string().contains("dataset.bin"), "{err}");

    // model: from the export, 6 updates; Q stays the export's, the GDM moves.
    let (m1, m2) = (tmp("model1"), tmp("model2"));
    let inputs = |updates| StageInputs {
        data: &d1,
        init_from: Some(&exported),
        q_from: None,
        updates,
    };
    // With the GDM's moving average on (`--gdm-ema`), which must resume exactly too.
    let averaged = || Config {
        gdm_ema: 0.5,
        ..tiny()
    };
    let mut whole = ModelStage::new(averaged(), inputs(6), &m1).unwrap();
    whole.run(1, 3, true).unwrap();
    assert_eq!(whole.updates, 6);
    assert_eq!(
        whole.cfg.repeat_action_probability, 0.0,
        "the data's sticky setting"
    );
    assert_eq!(
        net(&m1, "q"),
        net(&exported, "q"),
        "Q is frozen in the model stage"
    );
    assert_ne!(net(&m1, "gdm"), net(&exported, "gdm"), "the GDM trained");
    let csv = std::fs::read_to_string(m1.join("metrics.csv")).unwrap();
    assert_eq!(csv.lines().count(), 7, "header + a row per update: {csv}");
    assert!(m1.join("curves.png").exists() && m1.join("frames.png").exists());

    // The same stage stopped at 3 and resumed to 6 ends with the same nets.
    let mut first = ModelStage::new(averaged(), inputs(3), &m2).unwrap();
    first.run(1, 3, true).unwrap();
    drop(first);
    assert_eq!(ModelStage::resume(&m2, None).unwrap().updates, 3);
    // Resumed from the command line, --updates raising the total.
    gats_train(&[
        "model",
        "--resume",
        m2.to_str().unwrap(),
        "--updates=6",
        "--row-every",
        "1",
        "--save-every",
        "3",
        "--quiet",
    ]);
    for name in NET_NAMES.into_iter().chain([GDM_EMA]) {
        assert_eq!(
            net(&m1, name),
            net(&m2, name),
            "{name} differs after resume"
        );
    }
    // The same rows, but for the wall-clock rate.
    let rows = |dir: &Path| -> Vec<Vec<String>> {
        let csv = std::fs::read_to_string(dir.join("metrics.csv")).unwrap();
        let rate = csv
            .lines()
            .next()
            .and_then(|h| h.split(',').position(|c| c == "updates_per_s"))
            .expect("a rate column");
        csv.lines()
            .map(|l| {
                l.split(',')
                    .enumerate()
                    .filter(|&(i, _)| i != rate)
                    .map(|(_, x)| x.to_string())
                    .collect()
            })
            .collect()
    };
    assert_eq!(rows(&m1), rows(&m2));
    // The average is the GDM that is served, exported and warm-started from.
    let (raw, ema) = (net(&m1, "gdm"), net(&m1, GDM_EMA));
    assert_ne!(raw, ema, "the average lags the trained weights");
    let (served, _) = Nets::load(&m1).unwrap();
    assert_eq!(
        served_gdm(&served),
        ema,
        "gats-serve and eval load the average"
    );
    let averaged_export = export_of(&m1, "averaged-export");
    let f16 = |w: &HashMap<String, Vec<f32>>| -> HashMap<String, Vec<f32>> {
        w.iter()
            .map(|(k, v)| {
                let t = candle_core::Tensor::new(v.as_slice(), &candle_core::Device::Cpu)
                    .and_then(|t| t.to_dtype(candle_core::DType::F16))
                    .and_then(|t| t.to_dtype(candle_core::DType::F32))
                    .unwrap();
                (k.clone(), t.to_vec1().unwrap())
            })
            .collect()
    };
    assert_eq!(net(&averaged_export, "gdm"), f16(&ema));
    let _ = std::fs::remove_dir_all(averaged_export);
    // One update from the export: the average is half the start and half the step.
    let one = tmp("model-ema1");
    ModelStage::new(averaged(), inputs(1), &one)
        .unwrap()
        .run(1, 1, true)
        .unwrap();
    let (start, stepped, avg) = (net(&exported, "gdm"), net(&one, "gdm"), net(&one, GDM_EMA));
    for (k, a) in &avg {
        for (i, &x) in a.iter().enumerate() {
            let want = 0.5 * start[k][i] + 0.5 * stepped[k][i];
            assert!(
                (x - want).abs() <= 1e-6 * want.abs().max(1.0),
                "{k}[{i}]: {x} vs {want}"
            );
        }
    }
    let _ = std::fs::remove_dir_all(one);
    let no_init = StageInputs {
        init_from: None,
        ..inputs(2)
    };
    assert!(ModelStage::new(tiny(), no_init, &tmp("bad"))
        .unwrap()
        .run(2, 3, true)
        .is_err());

    // train --init-from: the run starts from the export's Q (its target net too).
    let warm = tmp("warm");
    gats_train(&[
        "train",
        "--depth",
        "0",
        "--ngf",
        "4",
        "--steps",
        "20",
        "--learning-starts",
        "100",
        "--replay-capacity",
        "1000",
        "--log-every",
        "10",
        "--ckpt-every",
        "20",
        "--init-from",
        exported.to_str().unwrap(),
        "--out",
        warm.to_str().unwrap(),
    ]);
    assert_eq!(net(&warm, "q"), net(&exported, "q"));
    assert_eq!(net(&warm, "q_target"), net(&exported, "q"));

    // model --q-from: the model nets from one place, Q (and Q′'s start) from a value run
    // that has learned (its Q is no longer the export's).
    let learned = tmp("learned");
    gats_train(&[
        "train",
        "--depth",
        "0",
        "--ngf",
        "4",
        "--steps",
        "20",
        "--learning-starts",
        "8",
        "--train-freq",
        "1",
        "--batch-size",
        "4",
        "--replay-capacity",
        "1000",
        "--log-every",
        "10",
        "--ckpt-every",
        "20",
        "--init-from",
        exported.to_str().unwrap(),
        "--out",
        learned.to_str().unwrap(),
    ]);
    assert_ne!(net(&learned, "q"), net(&exported, "q"));
    let m3 = tmp("model3");
    gats_train(&[
        "model",
        "--data",
        d1.to_str().unwrap(),
        "--init-from",
        exported.to_str().unwrap(),
        "--q-from",
        learned.to_str().unwrap(),
        "--updates",
        "2",
        "--row-every",
        "1",
        "--save-every",
        "2",
        "--ngf",
        "4",
        "--gan-batch",
        "2",
        "--quiet",
        "--out",
        m3.to_str().unwrap(),
    ]);
    assert_eq!(net(&m3, "q"), net(&learned, "q"));
    // Its checkpoint counts the agent steps behind its Q: the value run's 20.
    let meta = RunCheckpoint::load(&m3, &[], &[]).unwrap().meta;
    assert_eq!((meta.step, meta.model_updates), (20, 2));
    assert_eq!(net(&m3, "q_target"), net(&learned, "q"));
    assert_ne!(
        net(&m3, "q_prime"),
        net(&learned, "q"),
        "Q′ fine-tuned from Q"
    );
    for d in [m3, learned] {
        let _ = std::fs::remove_dir_all(d);
    }
    // prune: the export's GDM cut from ngf 4 to 2 beside the same Q, Q′ and RP, served
    // as it is, and fine-tuned by a model stage at the new width from there.
    let cut = tmp("pruned");
    let meta_path = exported.join("meta.json");
    let mut evaluated: serde_json::Value =
        serde_json::from_slice(&std::fs::read(&meta_path).unwrap()).unwrap();
    evaluated["fidelity"] = serde_json::json!({ "ball_px": [0.5] });
    std::fs::write(&meta_path, serde_json::to_vec(&evaluated).unwrap()).unwrap();
    gats_train(&[
        "prune",
        "--model",
        exported.to_str().unwrap(),
        "--ngf",
        "2",
        "--out",
        cut.to_str().unwrap(),
    ]);
    let (nets, meta) = gats_server::nets::Nets::load(&cut).unwrap();
    assert_eq!((nets.gdm.config().ngf, meta.config.nets.ngf), (2, 2));
    assert!(
        meta.fidelity.is_none(),
        "the wide GDM's eval is not the cut one's"
    );
    for name in ["q", "q_prime", "rp"] {
        assert_eq!(net(&cut, name), net(&exported, name), "{name} kept");
    }
    let narrow = Config { ngf: 2, ..tiny() };
    let m4 = tmp("model4");
    let pruned = StageInputs {
        init_from: Some(&cut),
        ..inputs(2)
    };
    ModelStage::new(narrow, pruned, &m4)
        .unwrap()
        .run(1, 2, true)
        .unwrap();
    let trained = net(&m4, "gdm");
    assert_ne!(trained, net(&cut, "gdm"), "the narrow GDM trained");
    assert_eq!(trained["e0.weight"].len(), 2 * 5 * 16);
    // A stage at the old width cannot start from the cut: the shapes are named.
    let wrong = StageInputs {
        init_from: Some(&cut),
        ..inputs(2)
    };
    let err = ModelStage::new(tiny(), wrong, &tmp("wide-from-narrow"))
        .err()
        .expect("ngf 4 from an ngf 2 GDM accepted");
    assert!(err.to_string().contains("shape"), "{err}");
    for d in [cut, m4, tmp("wide-from-narrow")] {
        let _ = std::fs::remove_dir_all(d);
    }
    // --gdm-teacher: a GDM taught by the GDM it starts from has nothing to learn from it
    // (its first update's pixel losses, all against the teacher, are exactly 0, where the
    // true frames give more); the teacher comes back with a resumed stage.
    let taught = |weight: f32, out: &Path| {
        let cfg = Config {
            gdm_teacher: Some(exported.clone()),
            gdm_teacher_weight: weight,
            ..tiny()
        };
        let mut stage = ModelStage::new(cfg, inputs(1), out).unwrap();
        assert!(stage.agent.teacher.is_some());
        stage.run(1, 1, true).unwrap();
        let csv = std::fs::read_to_string(out.join("metrics.csv")).unwrap();
        let row: Vec<f64> = csv
            .lines()
            .nth(1)
            .unwrap()
            .split(',')
            .map(|v| v.parse().unwrap())
            .collect();
        (row[1], row[2])
    };
    let (m5, m6) = (tmp("model5"), tmp("model6"));
    assert_eq!(taught(1.0, &m5), (0.0, 0.0), "losses against itself");
    let (l1, l2) = taught(0.0, &m6);
    assert!(
        l1 > 0.0 && l2 > 0.0,
        "losses against the true frames: {l1} {l2}"
    );
    // --gdm-best-of: the row reports the chosen planes' loss over the first draw's (at most
    // 1: the first draw is among the candidates); a single draw reports none.
    let best_of = |dir: &Path| -> f64 {
        let t = gats_server::learn::metrics::Table::read(&dir.join("metrics.csv")).unwrap();
        t.series("best_of")[0].1
    };
    assert!(best_of(&m6).is_nan(), "K = 1 has no ratio");
    let m7 = tmp("model7");
    let cfg = Config {
        gdm_best_of: 3,
        ..tiny()
    };
    ModelStage::new(cfg, inputs(1), &m7)
        .unwrap()
        .run(1, 1, true)
        .unwrap();
    let ratio = best_of(&m7);
    assert!(
        ratio > 0.0 && ratio <= 1.0,
        "best of 3 over the first: {ratio}"
    );
    let _ = std::fs::remove_dir_all(m7);
    let resumed = ModelStage::resume(&m5, None).unwrap();
    assert_eq!(resumed.cfg.gdm_teacher.as_deref(), Some(exported.as_path()));
    assert!(resumed.agent.teacher.is_some());
    drop(resumed);
    let err = Trainer::new(
        Config {
            gdm_teacher: Some(exported.clone()),
            ..tiny()
        },
        &rom,
        &tmp("teacher-train"),
    )
    .err()
    .expect("train --gdm-teacher accepted");
    assert!(err.to_string().contains("model-stage flag"), "{err}");
    for d in [m5, m6, tmp("teacher-train")] {
        let _ = std::fs::remove_dir_all(d);
    }
    // The export of a model stage serves: export it and collect with its agent.
    let served = export_of(&m1, "served");
    let d3 = tmp("data3");
    gats_train(&[
        "collect",
        "--agent",
        served.to_str().unwrap(),
        "--steps",
        "100",
        "--quiet",
        "--out",
        d3.to_str().unwrap(),
    ]);
    let (_, info) = stages::load_dataset(&d3).unwrap();
    assert!(info.shares.agent > 0.0 && info.agent.is_some());
    for d in [exported, d1, d2, d3, m1, m2, warm, served, tmp("run")] {
        let _ = std::fs::remove_dir_all(d);
    }
}

/// The weights of an agent's net `name`, as f32.
fn weights(agent: &gats_server::learn::nets::Agent, name: &str) -> HashMap<String, Vec<f32>> {
    let data = agent.var_map(name).unwrap().data().lock().unwrap();
    data.iter()
        .map(|(k, v)| {
            (
                k.clone(),
                v.as_tensor().flatten_all().unwrap().to_vec1().unwrap(),
            )
        })
        .collect()
}

/// `--critic-warmup` trains the critic alone before the generator's first update, at
/// `--critic-lr`.
#[test]
fn the_critic_warms_up_alone_at_its_own_rate() {
    let data = random_play("critic-data", 200);
    // The largest change of a trained critic weight over a warm-up of two updates at `lr`,
    // and whether the GDM stayed as it was.
    let warm = |lr: f64, name: &str| -> (f32, bool) {
        let out = tmp(name);
        let cfg = Config {
            critic_warmup: 2,
            critic_lr: Some(lr),
            ..tiny()
        };
        let inputs = StageInputs {
            data: &data,
            init_from: None,
            q_from: None,
            updates: 0,
        };
        let mut stage = ModelStage::new(cfg, inputs, &out).unwrap();
        let (critic, gdm) = (
            weights(&stage.agent, "critic"),
            weights(&stage.agent, "gdm"),
        );
        stage.run(1, 1, true).unwrap();
        let moved = weights(&stage.agent, "critic")
            .iter()
            .filter(|(k, _)| !k.ends_with("sn_u"))
            .flat_map(|(k, v)| v.iter().zip(&critic[k]).map(|(a, b)| (a - b).abs()))
            .fold(0f32, f32::max);
        let _ = std::fs::remove_dir_all(out);
        (moved, weights(&stage.agent, "gdm") == gdm)
    };
    let (fast, kept) = warm(1e-3, "critic-fast");
    let (slow, _) = warm(1e-4, "critic-slow");
    assert!(kept, "the warm-up leaves the generator alone");
    // Adam moves a weight by about its rate per step.
    assert!((5e-4..=2.5e-3).contains(&fast), "{fast}");
    assert!((5e-5..=2.5e-4).contains(&slow), "{slow}");
    let _ = std::fs::remove_dir_all(data);
}

/// A stage warm-started from a run directory whose critic has other shapes (another
/// `--critic-step`: its action input) takes the run's other nets and a fresh critic, where
/// it used to stop on the loader's shape error.
#[test]
fn a_run_whose_critic_judged_another_step_warm_starts_a_fresh_critic() {
    let data = random_play("critic-shape-data", 200);
    let inputs = |init_from| StageInputs {
        data: &data,
        init_from,
        q_from: None,
        updates: 1,
    };
    let run = tmp("critic-shape-run");
    ModelStage::new(tiny(), inputs(None), &run)
        .unwrap()
        .run(1, 1, true)
        .unwrap();
    let last = Config {
        critic_step: CriticStep::Last,
        rollout_len: 3,
        ..tiny()
    };
    let out = tmp("critic-shape-next");
    let next = ModelStage::new(last.clone(), inputs(Some(&run)), &out)
        .expect("a critic of other shapes starts afresh");
    assert_eq!(
        weights(&next.agent, "gdm"),
        net(&run, "gdm"),
        "the run's GDM"
    );
    let theirs = net(&run, "critic");
    let fresh = weights(&next.agent, "critic");
    let fc = "fc.weight";
    assert_ne!(
        fresh[fc].len(),
        theirs[fc].len(),
        "{fc}: the action input's width"
    );
    // The conv layers fit both, and are not the run's either: the whole critic is fresh.
    assert_ne!(fresh["c0.weight"], theirs["c0.weight"]);
    // The same setting as the run's keeps its critic.
    let again = ModelStage::new(tiny(), inputs(Some(&run)), &tmp("critic-shape-same")).unwrap();
    assert_eq!(weights(&again.agent, "critic"), theirs);
    let _ = std::fs::remove_dir_all(data);
}

/// `--gdm-serve-latent` (with `--gdm-serve-ways`): the model stage measures the prior on
/// its dataset, keeps it
/// through an export (the served nets then draw the bit), and the flag is refused where
/// no dataset is there to measure it on.
#[test]
fn the_serve_latent_is_measured_on_the_stage_data_and_served_from_its_export() {
    let rom = rom();
    // Random play from a reset: the first serve comes 14 steps in, then points.
    let data = random_play("latent-data", 400);
    let (replay, _) = stages::load_dataset(&data).unwrap();
    let (survey, events) = stages::survey(&replay);
    let (want, hidden) = survey.hazard().unwrap();
    assert!(
        want > 0.0 && want < 1.0 && hidden > 10,
        "{want} over {hidden}"
    );
    let (ways, served) = survey.directions().unwrap();
    assert!(served > 0 && (ways.iter().sum::<f32>() - 1.0).abs() < 1e-5);
    assert!(!events.serves.is_empty() && !events.exits.is_empty());
    let shows = |t: u64| {
        gats_server::env::Objects::detect(replay.frame(t))
            .ball
            .is_some()
    };
    for &t in &events.exits {
        assert!(
            shows(t) && (t + 1..=t + 5).all(|u| !shows(u)),
            "exit at {t}"
        );
    }
    for &t in &events.serves {
        assert!(
            (t - 3..=t).all(|u| !shows(u)) && shows(t + 1),
            "serve at {t}"
        );
    }
    // The clock times the first serve from the reset and the later ones from each point:
    // certain by the longest wait of each kind, never before the shortest.
    let clock = survey.clock();
    for table in [clock.after_point, clock.after_reset] {
        let first = table.iter().position(|&p| p > 0.0).expect("a serve timed");
        assert!(first >= 4, "a wait shorter than a stack: {table:?}");
        assert!(table[first..].contains(&1.0), "{table:?}");
    }
    let latent = |cfg: Config| Config {
        gdm_serve_latent: true,
        gdm_serve_ways: true,
        ..cfg
    };
    let out = tmp("latent-model");
    let inputs = StageInputs {
        data: &data,
        init_from: None,
        q_from: None,
        updates: 2,
    };
    let mut stage = ModelStage::new(latent(tiny()), inputs, &out).unwrap();
    assert_eq!(stage.cfg.gdm_serve_hazard, want);
    assert_eq!(stage.cfg.gdm_serve_directions, ways);
    assert_eq!(stage.cfg.gdm_serve_clock, clock);
    stage.run(1, 2, true).unwrap();
    drop(stage);
    assert_eq!(
        ModelStage::resume(&out, None).unwrap().cfg.gdm_serve_hazard,
        want,
        "a resumed stage keeps its prior"
    );
    let served = export_of(&out, "latent-served");
    let (nets, meta) = gats_server::nets::Nets::load(&served).unwrap();
    assert_eq!(meta.config.nets.gdm_serve_hazard, want);
    assert_eq!(meta.config.nets.gdm_serve_directions, ways);
    assert_eq!(meta.config.nets.gdm_serve_clock, clock);
    assert!(nets.has_serve_latent());

    // A model served before the clock gets it from `gats-train serve-clock`; the rest
    // of its meta.json stays as it was.
    let path = served.join("meta.json");
    let mut old: serde_json::Value =
        serde_json::from_slice(&std::fs::read(&path).unwrap()).unwrap();
    old["config"]
        .as_object_mut()
        .unwrap()
        .remove("gdm_serve_clock");
    std::fs::write(&path, serde_json::to_vec(&old).unwrap()).unwrap();
    assert!(!gats_server::nets::Nets::load(&served)
        .unwrap()
        .1
        .config
        .nets
        .gdm_serve_clock
        .is_on());
    assert_eq!(stages::write_serve_clock(&served, &data).unwrap(), clock);
    let mut now: serde_json::Value =
        serde_json::from_slice(&std::fs::read(&path).unwrap()).unwrap();
    now["config"]
        .as_object_mut()
        .unwrap()
        .remove("gdm_serve_clock");
    assert_eq!(now, old);
    let plain = tmp("plain-meta");
    std::fs::create_dir_all(&plain).unwrap();
    old["config"]["gdm_serve_hazard"] = 0.0.into();
    std::fs::write(plain.join("meta.json"), serde_json::to_vec(&old).unwrap()).unwrap();
    let err = stages::write_serve_clock(&plain, &data).unwrap_err();
    assert!(err.to_string().contains("no serve latent"), "{err}");

    let err = Trainer::new(latent(tiny()), &rom, &tmp("latent-train"))
        .err()
        .expect("train --gdm-serve-latent accepted");
    assert!(err.to_string().contains("model-stage flag"), "{err}");
    for d in [data, out, served, plain, tmp("latent-train")] {
        let _ = std::fs::remove_dir_all(d);
    }
}

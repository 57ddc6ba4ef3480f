//! The learning blocks on small real data: the GDM learns the motion of a short Pong
//! trajectory (one step, and eight steps of its own rollouts), the RP learns its rewards,
//! and DQN solves a tiny deterministic corridor.

use clap::Parser;
use gats_schemas::EnvOptions;
use gats_server::ckpt::tensors_of;
use gats_server::env::{AtariEnv, Rom};
use gats_server::learn::nets::{Agent, Chains, FRAMES, NET_NAMES, SIDE};
use gats_server::learn::replay::{Replay, Taken};
use gats_server::learn::Config;
use gats_server::nets::Leaf;
use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64;

#[derive(Parser)]
struct Cli {
    #[command(flatten)]
    config: Config,
}

fn config(args: &[&str]) -> Config {
    Cli::parse_from(std::iter::once("gats-train").chain(args.iter().copied())).config
}

/// Plays real Pong (no sticky actions) with runs of random actions into a replay buffer.
fn pong_replay(steps: usize, seed: u64) -> Replay {
    let rom = Rom::locate(None).expect("ROM: run scripts/setup");
    let opts = EnvOptions {
        repeat_action_probability: 0.0,
        noop_max: 0,
        ..EnvOptions::default()
    };
    let mut env = AtariEnv::new(&rom, opts).unwrap();
    let mut rng = Pcg64::seed_from_u64(seed);
    let mut replay = Replay::new(steps + 64, SIDE, FRAMES);
    env.reset(Some(seed));
    replay.push_start(env.newest_frame());
    let mut a = 0;
    for _ in 0..steps {
        if rng.gen_bool(0.2) {
            a = [0, 2, 3][rng.gen_range(0..3)];
        }
        let s = env.step(a).unwrap();
        replay.push_step(
            Taken {
                action: a as u8,
                reward: s.reward as f32,
                terminal: s.terminated,
            },
            env.newest_frame(),
        );
        if s.terminated || s.truncated {
            env.reset(None);
            replay.push_start(env.newest_frame());
        }
    }
    replay
}

/// Errors (pixel levels) of the GDM's `h`-step self-fed rollout (the real actions) from
/// each of `starts`, beside copying the start frame: over all pixels, and over the pixels
/// where frame t+h differs from frame t (ball, paddles, score).
struct Rollout {
    /// Mean |error| over all pixels, model and copy.
    all: f64,
    copy_all: f64,
    /// Mean |error| over the pixels that change.
    changed: f64,
    copy_changed: f64,
    /// PSNR (dB) over all pixels.
    psnr: f64,
    copy_psnr: f64,
}

fn rollout_errors(
    agent: &Agent,
    replay: &Replay,
    h: usize,
    starts: impl Iterator<Item = u64>,
    rng: &mut Pcg64,
) -> Rollout {
    let (mut m, mut c, mut n) = (0.0, 0.0, 0.0);
    let (mut ma, mut ca, mut se, mut sc, mut na) = (0.0, 0.0, 0.0, 0.0, 0.0);
    for t in starts {
        if !replay.valid_sequence(t, h) {
            continue;
        }
        let mut s = Vec::new();
        replay.write_stack(t, &mut s);
        for k in 0..h {
            let a = replay.taken(t + k as u64).unwrap().action as usize;
            s = agent.generate_stacks(&s, &[a], rng).unwrap();
        }
        let gen = &s[(FRAMES - 1) * SIDE * SIDE..];
        let (real, first) = (replay.frame(t + h as u64), replay.frame(t));
        for i in 0..SIDE * SIDE {
            let em = (gen[i] as f64 - real[i] as f64).abs();
            let ec = (first[i] as f64 - real[i] as f64).abs();
            (ma, ca, na) = (ma + em, ca + ec, na + 1.0);
            (se, sc) = (se + em * em, sc + ec * ec);
            if real[i] != first[i] {
                (m, c, n) = (m + em, c + ec, n + 1.0);
            }
        }
    }
    let psnr = |se: f64| 10.0 * (255.0f64 * 255.0 / (se / na)).log10();
    Rollout {
        all: ma / na,
        copy_all: ca / na,
        changed: m / n,
        copy_changed: c / n,
        psnr: psnr(se),
        copy_psnr: psnr(sc),
    }
}

/// 1-step errors from every 7th step of the 600-step trajectory.
fn one_step_errors(agent: &Agent, replay: &Replay, rng: &mut Pcg64) -> Rollout {
    rollout_errors(agent, replay, 1, (3..590u64).step_by(7), rng)
}

#[test]
fn gdm_learns_the_motion_of_a_short_trajectory_and_rp_its_rewards() {
    let replay = pong_replay(600, 1);
    let cfg = config(&[
        "--ngf",
        "8",
        "--gan-batch",
        "8",
        "--batch-size",
        "4",
        "--rollout-len",
        "3",
        "--self-feed-ramp",
        "60",
        "--gdm-residual",
        "true",
        "--motion-weight",
        "50",
        "--model-lr",
        "1e-3",
        "--rp-nonzero-fraction",
        "0.5",
    ]);
    let mut rng = Pcg64::seed_from_u64(2);
    let agent = Agent::new(&cfg, 6, &candle_core::Device::Cpu, &mut rng).unwrap();
    let mut opts = agent.optimisers(&cfg).unwrap();
    let mut chains = Chains::default();
    let before = one_step_errors(&agent, &replay, &mut rng);
    let (before, copy) = (before.changed, before.copy_changed);
    // A residual GDM starts as "nothing moves".
    assert!((before - copy).abs() < 1.0, "{before} vs {copy}");
    let t0 = std::time::Instant::now();
    let mut last = None;
    for u in 0..150 {
        last = agent
            .model_update(&mut opts, &mut chains, (&replay).into(), &cfg, u, &mut rng)
            .unwrap();
    }
    let Rollout {
        all,
        copy_all,
        changed,
        copy_changed,
        ..
    } = one_step_errors(&agent, &replay, &mut rng);
    eprintln!(
        "{:.1} s for 150 updates; 1-step error on changed pixels {changed:.1} (copy-last \
         {copy_changed:.1}), on all pixels {all:.2} (copy-last {copy_all:.2}); last {last:?}",
        t0.elapsed().as_secs_f64()
    );
    // It moves what moves: well below "nothing moves" where the frame changes...
    assert!(
        changed < 0.7 * copy_changed,
        "1-step error on changed pixels {changed:.1} vs copy-last {copy_changed:.1}"
    );
    // ...without smearing the static background.
    assert!(all < 2.0, "1-step error over all pixels {all:.2} levels");

    // RP accuracy on every nonzero-reward transition and as many zero ones.
    let nonzero: Vec<u64> = (0..600)
        .filter(|&t| replay.valid_sequence(t, 1) && replay.taken(t).unwrap().reward != 0.0)
        .collect();
    assert!(
        nonzero.len() >= 3,
        "the trajectory has {} points",
        nonzero.len()
    );
    let zero: Vec<u64> = (0..600)
        .filter(|&t| replay.valid_sequence(t, 1) && replay.taken(t).unwrap().reward == 0.0)
        .step_by(7)
        .take(nonzero.len() * 2)
        .collect();
    let correct = |ts: &[u64]| -> usize {
        let mut s = Vec::new();
        let mut next = Vec::new();
        for &t in ts {
            replay.write_stack(t, &mut s);
            next.extend_from_slice(replay.frame(t + 1));
        }
        let dev = &agent.dev;
        let n = ts.len();
        let acts: Vec<usize> = ts
            .iter()
            .map(|&t| replay.taken(t).unwrap().action as usize)
            .collect();
        let (logits, _) = agent
            .rp
            .forward(
                &gats_server::nets::signed_frames(&s, n, FRAMES, SIDE, dev).unwrap(),
                &gats_server::nets::signed_frames(&next, n, 1, SIDE, dev).unwrap(),
                &gats_server::nets::one_hot(&acts, 6, dev).unwrap(),
            )
            .unwrap();
        let pred: Vec<u32> = logits.argmax(1).unwrap().to_vec1().unwrap();
        pred.iter()
            .zip(ts)
            .filter(|(p, &t)| {
                **p as usize == gats_server::nets::rp::reward_class(replay.taken(t).unwrap().reward)
            })
            .count()
    };
    let (c_nz, c_z) = (correct(&nonzero), correct(&zero));
    eprintln!(
        "RP: {c_nz}/{} nonzero, {c_z}/{} zero correct",
        nonzero.len(),
        zero.len()
    );
    assert!(
        c_nz as f64 >= 0.75 * nonzero.len() as f64,
        "RP got {c_nz}/{} rewards",
        nonzero.len()
    );
    assert!(
        c_z as f64 >= 0.9 * zero.len() as f64,
        "RP got {c_z}/{} non-rewards",
        zero.len()
    );
}

/// A corridor of 5 cells drawn as an 84×84 frame (a bright block at the agent's cell);
/// action 1 moves right, 0 left; reaching the right end pays +1 and ends the episode.
fn corridor_frame(pos: usize) -> Vec<u8> {
    let mut f = vec![0u8; SIDE * SIDE];
    for y in 36..48 {
        for x in 0..12 {
            f[y * SIDE + 8 + pos * 16 + x] = 255;
        }
    }
    f
}

#[test]
fn dqn_solves_a_tiny_deterministic_corridor() {
    let cfg = config(&[
        "--optimizer",
        "adam",
        "--lr",
        "5e-4",
        "--batch-size",
        "32",
        "--gamma",
        "0.9",
    ]);
    let mut rng = Pcg64::seed_from_u64(4);
    let agent = Agent::new(&cfg, 2, &candle_core::Device::Cpu, &mut rng).unwrap();
    let mut opts = agent.optimisers(&cfg).unwrap();
    let mut replay = Replay::new(4000, SIDE, FRAMES);
    // Random exploration, episodes of at most 12 steps from a random cell.
    while replay.len() < 3000 {
        let mut pos = rng.gen_range(0..4usize);
        replay.push_start(&corridor_frame(pos));
        for _ in 0..12 {
            let a = rng.gen_range(0..2usize);
            pos = if a == 1 {
                pos + 1
            } else {
                pos.saturating_sub(1)
            };
            let done = pos == 4;
            replay.push_step(
                Taken {
                    action: a as u8,
                    reward: done as u8 as f32,
                    terminal: done,
                },
                &corridor_frame(pos),
            );
            if done {
                break;
            }
        }
    }
    for u in 0..300 {
        agent
            .q_update(&mut opts.q, &replay, &cfg, &mut rng)
            .unwrap();
        if u % 25 == 24 {
            agent.sync_target().unwrap();
        }
    }
    // Greedy policy goes right from every cell, and values rise toward the goal.
    let mut v = Vec::new();
    for pos in 0..4 {
        let stack: Vec<u8> = (0..FRAMES).flat_map(|_| corridor_frame(pos)).collect();
        let q = agent.q_values(Leaf::Q, &stack).unwrap().remove(0);
        assert!(q[1] > q[0], "cell {pos}: Q = {q:?}, should prefer right");
        v.push(q[1]);
    }
    assert!(
        v.windows(2).all(|w| w[1] > w[0]),
        "values {v:?} should rise toward the goal"
    );
    assert!(
        (v[3] - 1.0).abs() < 0.25,
        "Q(next to goal, right) = {} should be near 1",
        v[3]
    );
}

/// The "GDM overfits a short real trajectory to a low 8-step error": trained with
/// 4-step self-fed rollouts on 160 real steps, the GDM's own 8-step rollouts predict the
/// motion (the error on the pixels that change over those 8 steps well below copying the
/// first frame) at the fidelity goal's 30 dB over all pixels. Measured: changed-pixel error
/// 23.4 vs 39.6 for the copy, PSNR 31.4 dB after 200 updates (the copy: 34.0 dB; a Pong
/// frame is mostly static background, which the model still blurs a little).
#[test]
fn gdm_overfits_a_short_trajectory_to_a_low_8_step_error() {
    let replay = pong_replay(160, 1);
    let cfg = config(&[
        "--ngf",
        "8",
        "--gan-batch",
        "8",
        "--rollout-len",
        "4",
        "--self-feed-ramp",
        "100",
        "--gdm-residual",
        "true",
        "--motion-weight",
        "50",
        "--model-lr",
        "1e-3",
    ]);
    let mut rng = Pcg64::seed_from_u64(2);
    let agent = Agent::new(&cfg, 6, &candle_core::Device::Cpu, &mut rng).unwrap();
    let mut opts = agent.optimisers(&cfg).unwrap();
    let mut chains = Chains::default();
    let starts = || (3..152u64).step_by(5);
    let before = rollout_errors(&agent, &replay, 8, starts(), &mut rng);
    let t0 = std::time::Instant::now();
    for u in 0..200 {
        agent
            .model_update(&mut opts, &mut chains, (&replay).into(), &cfg, u, &mut rng)
            .unwrap();
    }
    let r = rollout_errors(&agent, &replay, 8, starts(), &mut rng);
    eprintln!(
        "{:.1} s for 200 updates; 8-step error on changed pixels {:.1} (copy {:.1}, before \
         training {:.1}), PSNR {:.2} dB (copy {:.2})",
        t0.elapsed().as_secs_f64(),
        r.changed,
        r.copy_changed,
        before.changed,
        r.psnr,
        r.copy_psnr
    );
    assert!(
        r.changed < 0.7 * r.copy_changed,
        "8-step error on changed pixels {:.1} vs copy {:.1}",
        r.changed,
        r.copy_changed
    );
    assert!(r.psnr >= 30.0, "8-step PSNR {:.2} dB", r.psnr);
}

/// Squared error between Q′ on generated next states and Q on the real ones, over the
/// transitions at `ts`, and the generated stacks (the same `seed` draws the same noise).
fn q_prime_gap(agent: &Agent, replay: &Replay, ts: &[u64], seed: u64) -> (f64, Vec<u8>) {
    let (mut s, mut real) = (Vec::new(), Vec::new());
    for &t in ts {
        assert!(replay.write_stack(t, &mut s) && replay.write_stack(t + 1, &mut real));
    }
    let acts: Vec<usize> = ts
        .iter()
        .map(|&t| replay.taken(t).unwrap().action as usize)
        .collect();
    let gen = agent
        .generate_stacks(&s, &acts, &mut Pcg64::seed_from_u64(seed))
        .unwrap();
    let qp = agent.q_values(Leaf::QPrime, &gen).unwrap();
    let q = agent.q_values(Leaf::Q, &real).unwrap();
    let (mut sum, mut n) = (0.0, 0);
    for (a, b) in qp.iter().flatten().zip(q.iter().flatten()) {
        sum += ((a - b) as f64).powi(2);
        n += 1;
    }
    (sum / n as f64, gen)
}

/// `--q-prime-target distill --q-prime-only true`: Q′ learns to value the GDM's frames as
/// Q values the real ones (all actions), and the GDM, critic and RP are not touched.
#[test]
fn a_q_prime_only_stage_distils_q_onto_generated_frames() {
    let replay = pong_replay(200, 3);
    let cfg = config(&[
        "--ngf",
        "8",
        "--batch-size",
        "16",
        "--model-lr",
        "1e-3",
        "--q-prime-target",
        "distill",
        "--q-prime-only",
        "true",
    ]);
    let mut rng = Pcg64::seed_from_u64(5);
    let agent = Agent::new(&cfg, 6, &candle_core::Device::Cpu, &mut rng).unwrap();
    let mut opts = agent.optimisers(&cfg).unwrap();
    let mut chains = Chains::default();
    let ts: Vec<u64> = (4..190).step_by(6).collect();
    let (before, gen_before) = q_prime_gap(&agent, &replay, &ts, 9);
    for u in 0..150 {
        let stats = agent
            .model_update(&mut opts, &mut chains, (&replay).into(), &cfg, u, &mut rng)
            .unwrap()
            .expect("enough data");
        assert!(stats.qp_loss.is_finite() && stats.l1.is_nan(), "{stats:?}");
    }
    let (after, gen_after) = q_prime_gap(&agent, &replay, &ts, 9);
    assert!(
        after < 0.1 * before,
        "Q' vs Q squared error {after:.2e}, before {before:.2e}"
    );
    assert_eq!(gen_before, gen_after, "the GDM was trained");
}

/// `--chain-weight` scales the long chains' part of the generator's loss: at 0 a chained
/// update moves the GDM exactly as one without chains, at 1 it does not.
#[test]
fn the_chain_weight_scales_the_chains_part_of_the_gdm_loss() {
    let replay = pong_replay(200, 4);
    let base = [
        "--ngf",
        "8",
        "--gan-batch",
        "4",
        "--rollout-len",
        "2",
        "--gdm-residual",
        "true",
        "--model-lr",
        "1e-3",
    ];
    let gdm_after = |extra: &[&str]| {
        let cfg = config(&[&base[..], extra].concat());
        let mut rng = Pcg64::seed_from_u64(6);
        let agent = Agent::new(&cfg, 6, &candle_core::Device::Cpu, &mut rng).unwrap();
        let mut opts = agent.optimisers(&cfg).unwrap();
        let mut chains = Chains::default();
        // One update: the chains draw from `rng` after the rollout, so a second update's
        // rollout would differ between the runs.
        agent
            .model_update(&mut opts, &mut chains, (&replay).into(), &cfg, 0, &mut rng)
            .unwrap()
            .expect("enough data");
        assert_eq!(chains.len(), cfg.chain_batch);
        // The GDM's weights, by name (one Adam step moves them by ±lr: too little to
        // change a u8 frame of a fresh residual GDM, whose last layer starts at zero).
        let gdm = &agent.vars[NET_NAMES.iter().position(|&n| n == "gdm").unwrap()];
        let mut weights: Vec<(String, Vec<f32>)> = tensors_of(gdm)
            .into_iter()
            .map(|(name, t)| (name, t.flatten_all().unwrap().to_vec1().unwrap()))
            .collect();
        weights.sort_by(|a, b| a.0.cmp(&b.0));
        weights
    };
    let plain = gdm_after(&[]);
    let chains = ["--chain-batch", "4", "--chain-len", "8", "--chain-weight"];
    let unweighted = gdm_after(&[&chains[..], &["0"]].concat()) == plain;
    assert!(unweighted, "chains at weight 0 moved the GDM");
    let weighted = gdm_after(&[&chains[..], &["1"]].concat()) == plain;
    assert!(!weighted, "chains at weight 1 did not move the GDM");
}

//! Reduced-precision inference against f32 on the shipped model and real Pong states:
//! bf16 (`--precision bf16`, the nets' products on AMX tiles) and int8 (`--precision int8`,
//! on AVX-512 VNNI), each skipped where the CPU lacks it. A test binary of its own: the
//! precision is the whole process's, so no other test may run under it and these two
//! take turns ([`TURN`]).

use gats_schemas::EnvOptions;
use gats_server::env::{AtariEnv, Objects, Rom};
use gats_server::nets::{draw_noise, Leaf, Nets, Precision};
use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64;

const PIX: usize = 84 * 84;

/// `n` states of random play (runs of one action) and an action for each.
fn states(n: usize, seed: u64) -> (Vec<u8>, Vec<usize>) {
    let rom = Rom::locate(None).expect("ROM: run scripts/setup");
    let mut env = AtariEnv::new(&rom, EnvOptions::default()).expect("env");
    env.reset(Some(seed));
    let mut rng = Pcg64::seed_from_u64(seed);
    let (mut obs, mut actions) = (Vec::new(), Vec::new());
    let mut action = 0;
    for t in 0..n * 5 {
        if t % 4 == 0 {
            action = rng.gen_range(0..6);
        }
        let s = env.step(action).expect("step");
        if s.terminated || s.truncated {
            env.reset(None);
        } else if t % 5 == 4 && t > 60 {
            obs.extend_from_slice(&env.observation());
            actions.push(rng.gen_range(0..6));
        }
    }
    (obs, actions)
}

/// Held by the test that has set the process's precision.
static TURN: std::sync::Mutex<()> = std::sync::Mutex::new(());

#[test]
fn bf16_inference_stays_close_to_f32_on_the_shipped_model() {
    let bounds = Bounds {
        flips: 0,
        ball: 0.5,
        q: 0.01,
    };
    where_available(
        Precision::Bf16,
        gats_kernels::amx::available(),
        "AMX-BF16 tiles",
        bounds,
    );
}

#[test]
fn int8_inference_stays_close_to_f32_on_the_shipped_model() {
    // int8 moves a faint pixel by a few levels more often than bf16 does, and one at the
    // detector's threshold (87 + 20) makes or drops a ball, or shifts a centroid further
    // (seen: 1 frame of 84 with a pixel at 106 against 108, the ball's worst shift 0.70 px).
    // Its largest Q error over the 84 × 6 values was 4 % of their range (0.033 of 0.84),
    // the greedy action the same in 81 of 84 states.
    let bounds = Bounds {
        flips: 2,
        ball: 1.0,
        q: 0.05,
    };
    where_available(
        Precision::Int8,
        gats_kernels::vnni::available(),
        "AVX-512 VNNI",
        bounds,
    );
}

/// [`stays_close_to_f32`] in its turn where the CPU has what `p` needs (`needs`), else
/// that `p` is refused.
fn where_available(p: Precision, available: bool, needs: &str, bounds: Bounds) {
    let _turn = TURN.lock().unwrap_or_else(|e| e.into_inner());
    if !available {
        eprintln!("this CPU has no {needs}: skipped");
        assert!(
            p.apply().is_err(),
            "{} must be refused without {needs}",
            p.name()
        );
        return;
    }
    stays_close_to_f32(p, bounds);
}

/// How far a reduced precision may move the objects from where f32 puts them.
struct Bounds {
    /// Frames (of about 84) whose ball is there in one and not in the other.
    flips: usize,
    /// The largest shift of the ball's centroid, in pixels.
    ball: f32,
    /// The largest Q error, as a share of the values' range.
    q: f32,
}

/// The shipped model's dream frames, rewards and Q values under `p` beside f32's.
fn stays_close_to_f32(p: Precision, bounds: Bounds) {
    let model = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/pong");
    let (nets, _) = Nets::load(&model).expect("the shipped model");
    let (obs, actions) = states(96, 7);
    let n = actions.len();
    assert!(n >= 64, "{n} states");
    let noise = draw_noise(&mut Pcg64::seed_from_u64(1), n, 84);
    let run = |p: Precision| {
        p.apply().expect("precision");
        let (frames, rewards) = nets.dream(&obs, &actions, noise.clone()).expect("dream");
        let q = nets.q_values(Leaf::Q, &obs).expect("q");
        (frames, rewards, q)
    };
    let (f32_frames, f32_rewards, f32_q) = run(Precision::F32);
    let (low_frames, low_rewards, low_q) = run(p);
    Precision::F32.apply().expect("f32");
    let p = p.name();
    assert_ne!(f32_frames, low_frames, "{p} ran the same arithmetic as f32");

    // Frames: a few pixel levels at most, on a small share of the pixels; the objects
    // where they were.
    let diffs: Vec<u8> = f32_frames
        .iter()
        .zip(&low_frames)
        .map(|(a, b)| a.abs_diff(*b))
        .collect();
    let changed = diffs.iter().filter(|&&d| d > 2).count() as f64 / diffs.len() as f64;
    let worst = diffs.iter().copied().max().unwrap_or(0);
    eprintln!("pixels off by > 2 levels: {changed:.5}, worst {worst}");
    assert!(
        changed < 1e-3,
        "{changed} of the pixels moved by more than 2 levels"
    );
    let (mut ball, mut paddle, mut flips) = (Vec::new(), Vec::new(), 0);
    for (a, b) in f32_frames.chunks(PIX).zip(low_frames.chunks(PIX)) {
        let e = Objects::detect(b).errors(&Objects::detect(a));
        flips += usize::from(!e.ball_agree);
        ball.extend(e.ball_px);
        paddle.extend(e.player_px);
    }
    eprintln!("{p} made or lost a ball in {flips} of {n} frames");
    assert!(
        flips <= bounds.flips,
        "{p} made or lost a ball in {flips} of {n} frames"
    );
    // A one-level change of a faint pixel at the detector's threshold moves a centroid a
    // little (bf16: the ball's worst seen 0.16 px, the taller paddle's 0.48); the typical
    // object does not move at all. Each keeps its own bound.
    for (name, mut moved, bound) in [("ball", ball, bounds.ball), ("player paddle", paddle, 1.0)] {
        moved.sort_by(f32::total_cmp);
        let (median, worst) = (moved[moved.len() / 2], moved[moved.len() - 1]);
        eprintln!(
            "{name} moved: median {median} px, at most {worst} px, over {}",
            moved.len()
        );
        assert!(median < 0.05, "{name} moved by {median} px (median)");
        assert!(worst < bound, "{name} moved by {worst} px");
    }

    // Rewards: the same expected reward to a hundredth, the same episode ends.
    for (a, b) in f32_rewards.iter().zip(&low_rewards) {
        assert!((a.expected() - b.expected()).abs() < 0.01, "{a:?} vs {b:?}");
        assert_eq!(a.terminal(), b.terminal());
    }

    // Q: within its share of the values' range, the same greedy action nearly everywhere.
    let range = f32_q.iter().flatten().fold(0f32, |m, v| m.max(v.abs()));
    let err = f32_q
        .iter()
        .flatten()
        .zip(low_q.iter().flatten())
        .fold(0f32, |m, (a, b)| m.max((a - b).abs()));
    let argmax = |v: &Vec<f32>| (0..v.len()).max_by(|&i, &j| v[i].total_cmp(&v[j]));
    let same = f32_q
        .iter()
        .zip(&low_q)
        .filter(|(a, b)| argmax(a) == argmax(b))
        .count();
    eprintln!("Q: largest error {err} (values up to {range}); greedy agrees {same}/{n}");
    assert!(
        err < bounds.q * range,
        "Q off by {err} against values up to {range}"
    );
    assert!(
        same * 10 >= n * 9,
        "greedy action differs in {} of {n}",
        n - same
    );
}

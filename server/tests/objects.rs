//! The Pong object detector against the console RAM on real frames, and on made-up
//! frames where the answer is known by construction.

use gats_schemas::EnvOptions;
use gats_server::env::objects::{BACKGROUND, SIDE};
use gats_server::env::{AtariEnv, Objects, Rom};
use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64;

fn median(mut v: Vec<f32>) -> f32 {
    v.sort_by(f32::total_cmp);
    v[v.len() / 2]
}

fn p90(mut v: Vec<f32>) -> f32 {
    v.sort_by(f32::total_cmp);
    v[v.len() * 9 / 10]
}

/// Random play in runs of one action (so that the paddles travel), with sticky actions as
/// given: per step the detector on the newest frame beside the RAM's positions.
fn play(sticky: f64, seed: u64, steps: usize) -> Vec<(Objects, Objects)> {
    let rom = Rom::locate(None).expect("ROM: run scripts/setup");
    let opts = EnvOptions {
        repeat_action_probability: sticky,
        ..EnvOptions::default()
    };
    let mut env = AtariEnv::new(&rom, opts).expect("env");
    env.reset(Some(seed));
    let mut rng = Pcg64::seed_from_u64(seed);
    let mut action = 0;
    let mut out = Vec::new();
    for t in 0..steps {
        if t % 3 == 0 {
            action = rng.gen_range(0..6);
        }
        let s = env.step(action).expect("step");
        if s.terminated || s.truncated {
            env.reset(None);
            continue;
        }
        out.push((
            Objects::detect(env.newest_frame()),
            Objects::from_rams(&env.pooled_rams()),
        ));
    }
    out
}

#[test]
fn detector_tracks_the_ram_positions_on_real_frames() {
    for (sticky, seed) in [(0.0, 5), (0.25, 9001)] {
        let pairs = play(sticky, seed, 1500);
        let mut ball = Vec::new();
        let (mut agree, mut seen) = (0, 0);
        let (mut player, mut opponent) = (Vec::new(), Vec::new());
        for (d, r) in &pairs {
            seen += 1;
            agree += (d.ball.is_some() == r.ball.is_some()) as usize;
            if let (Some(a), Some(b)) = (d.ball, r.ball) {
                ball.push(((a.0 - b.0).powi(2) + (a.1 - b.1).powi(2)).sqrt());
            }
            // Paddles wholly on the playfield (at the walls the detector sees a part).
            let visible = |y: f32| (18.0..=72.0).contains(&y);
            for (det, ram, errs) in [
                (d.player, r.player, &mut player),
                (d.opponent, r.opponent, &mut opponent),
            ] {
                if let (Some(a), Some(b)) = (det, ram) {
                    if visible(b) {
                        errs.push((a - b).abs());
                    }
                }
            }
        }
        let agreement = agree as f32 / seen as f32;
        eprintln!(
            "sticky {sticky}: ball {} samples, median {:.3} p90 {:.3} px; presence {agreement:.3}; \
             player {} median {:.3} p90 {:.3}; opponent {} median {:.3} p90 {:.3}",
            ball.len(),
            median(ball.clone()),
            p90(ball.clone()),
            player.len(),
            median(player.clone()),
            p90(player.clone()),
            opponent.len(),
            median(opponent.clone()),
            p90(opponent.clone()),
        );
        assert!(
            ball.len() > 300,
            "too few frames with a ball: {}",
            ball.len()
        );
        assert!(median(ball.clone()) < 0.25 && p90(ball) < 0.6);
        // Disagreements are frames where the ball straddles the search area's edge.
        assert!(agreement > 0.95, "ball presence agreement {agreement}");
        assert!(player.len() > 300 && opponent.len() > 300);
        assert!(median(player.clone()) < 0.3 && p90(player) < 0.8);
        assert!(median(opponent.clone()) < 0.3 && p90(opponent) < 0.8);
    }
}

fn blank() -> Vec<u8> {
    vec![BACKGROUND; SIDE * SIDE]
}

#[test]
fn detector_on_made_up_frames() {
    // Nothing on the playfield: nothing found.
    let empty = Objects::detect(&blank());
    assert_eq!(empty, Objects::default());

    // A two-pixel ball, one pixel brighter: its weighted centroid.
    let mut f = blank();
    f[40 * SIDE + 30] = 147; // weight 60
    f[41 * SIDE + 30] = 207; // weight 120
    let o = Objects::detect(&f);
    let (x, y) = o.ball.expect("a ball");
    assert!((x - 30.0).abs() < 1e-5 && (y - (40.0 * 60.0 + 41.0 * 120.0) / 180.0).abs() < 1e-4);
    assert_eq!((o.player, o.opponent), (None, None));

    // A faint pixel (within the threshold of the background) is no ball.
    let mut f = blank();
    f[40 * SIDE + 30] = BACKGROUND + 15;
    assert_eq!(Objects::detect(&f).ball, None);

    // Paddles: a run of rows 30..=36 on the right, 50..=56 on the left; the ball passing
    // through the player's columns (a shorter run) does not move the player's paddle.
    let mut f = blank();
    for r in 30..=36 {
        for c in 73..=75 {
            f[r * SIDE + c] = 147;
        }
    }
    for r in 50..=56 {
        for c in 8..=10 {
            f[r * SIDE + c] = 180;
        }
    }
    f[60 * SIDE + 74] = 236;
    let o = Objects::detect(&f);
    assert!((o.player.expect("player") - 33.0).abs() < 1e-5);
    assert!((o.opponent.expect("opponent") - 53.0).abs() < 1e-5);
    assert_eq!(o.ball, None);

    // Pixels outside the playfield (score, walls) are never objects.
    let mut f = blank();
    f[5 * SIDE + 30] = 236;
    f[80 * SIDE + 30] = 236;
    assert_eq!(Objects::detect(&f), Objects::default());
}

#[test]
fn the_tracker_returns_the_ball() {
    // On real Pong, sticky actions on, the tracker wins points and loses fewer than random
    // play does: it makes rallies.
    let rom = Rom::locate(None).expect("ROM: run scripts/setup");
    let score = |tracker: bool| {
        let mut env = AtariEnv::new(&rom, EnvOptions::default()).expect("env");
        env.reset(Some(77));
        let mut rng = Pcg64::seed_from_u64(77);
        let (mut won, mut lost) = (0, 0);
        for _ in 0..3000 {
            let a = if tracker {
                gats_server::env::objects::track(env.newest_frame(), 1.0)
            } else {
                rng.gen_range(0..6)
            };
            let s = env.step(a as i64).expect("step");
            won += (s.reward > 0.0) as u32;
            lost += (s.reward < 0.0) as u32;
            if s.terminated || s.truncated {
                env.reset(None);
            }
        }
        (won, lost)
    };
    let (tw, tl) = score(true);
    let (rw, rl) = score(false);
    eprintln!("tracker {tw}:{tl}, random {rw}:{rl} in 3000 steps");
    assert!(tw > rw && tl < rl, "tracker {tw}:{tl}, random {rw}:{rl}");
}

#[test]
fn errors_and_changed_pixels_on_made_up_frames() {
    use gats_server::env::objects::changed_pixel_l1;
    let ball_at = |r: usize, c: usize| {
        let mut f = blank();
        f[r * SIDE + c] = 236;
        f
    };
    let (real, pred, synced) = (ball_at(40, 30), ball_at(43, 34), ball_at(40, 28));
    let e = Objects::detect(&pred).errors(&Objects::detect(&real));
    assert!((e.ball_px.expect("both have a ball") - 5.0).abs() < 1e-5);
    assert!(e.ball_agree);
    assert_eq!((e.player_px, e.opponent_px), (None, None));
    // A frame without the ball disagrees on presence and has no ball error.
    let e = Objects::detect(&blank()).errors(&Objects::detect(&real));
    assert_eq!((e.ball_px, e.ball_agree), (None, false));

    // Changed pixels: where real differs from synced, (40,30) and (40,28). Copying synced
    // is wrong by 149 on both; the prediction (no ball on either) only where the real ball
    // is; a perfect prediction scores 0; no changed pixel, no count.
    assert_eq!(changed_pixel_l1(&synced, &real, &synced), (2.0 * 149.0, 2));
    assert_eq!(changed_pixel_l1(&pred, &real, &synced), (149.0, 2));
    assert_eq!(changed_pixel_l1(&real, &real, &synced), (0.0, 2));
    assert_eq!(changed_pixel_l1(&pred, &real, &real), (0.0, 0));
}

#[test]
fn off_background_counts_the_ball_on_real_frames_and_speckle_on_made_up_ones() {
    use gats_server::env::objects::{off_background, FAINT};
    let rom = Rom::locate(None).expect("ROM: run scripts/setup");
    let mut env = AtariEnv::new(&rom, EnvOptions::default()).expect("env");
    env.reset(Some(5));
    let mut rng = Pcg64::seed_from_u64(5);
    let (mut with_ball, mut most) = (0, 0);
    for _ in 0..600 {
        let s = env.step(rng.gen_range(0..6)).expect("step");
        if s.terminated || s.truncated {
            env.reset(None);
        }
        let frame = env.newest_frame();
        let n = off_background(frame);
        // The real playfield is the background but for the ball's few pixels.
        if Objects::detect(frame).ball.is_some() {
            assert!(n >= 1);
            with_ball += 1;
        }
        most = most.max(n);
    }
    assert!(with_ball > 200, "the ball is often in play: {with_ball}");
    assert!(most <= 12, "at most a ball's worth of pixels: {most}");

    // Faint speckle the object detector ignores is counted; the walls and paddles' columns
    // are not the playfield.
    let mut f = blank();
    assert_eq!(off_background(&f), 0);
    for c in 20..40 {
        f[30 * SIDE + c] = BACKGROUND + FAINT + 1;
    }
    f[30 * SIDE + 50] = BACKGROUND + FAINT;
    f[5 * SIDE + 30] = 236;
    f[40 * SIDE + 74] = 147;
    assert_eq!(off_background(&f), 20);
    assert_eq!(Objects::detect(&f).ball, None);
}

#[test]
fn absence_counts_the_frames_without_the_ball() {
    use gats_server::env::objects::Absence;
    let mut ball = blank();
    ball[40 * SIDE + 30] = 236;
    let empty = blank();
    let at = |frames, since_reset| Absence {
        frames,
        since_reset,
    };
    let a = Absence::at_reset(&empty);
    assert_eq!(a, at(1, true));
    assert_eq!(a.then(&empty).then(&empty), at(3, true));
    assert_eq!(a.then(&ball), at(0, false), "a ball ends the reset's wait");
    assert_eq!(a.then(&ball).then(&empty), at(1, false));
    assert_eq!(Absence::at_reset(&ball), at(0, true));
    // A stack tells only what its frames show.
    let stack = |frames: [&Vec<u8>; 4]| frames.map(Vec::as_slice).concat();
    assert_eq!(
        Absence::of_stack(&stack([&ball, &empty, &empty, &empty])),
        Some(at(3, false))
    );
    assert_eq!(
        Absence::of_stack(&stack([&empty, &empty, &empty, &ball])),
        Some(at(0, false))
    );
    assert_eq!(Absence::of_stack(&stack([&empty; 4])), None);
}

/// The env keeps count of the frames without the ball since its reset, as its own
/// frames show them, across points and through a snapshot's restore.
#[test]
fn the_env_counts_how_long_the_ball_has_been_gone() {
    use gats_server::env::objects::Absence;
    let rom = Rom::locate(None).expect("ROM: run scripts/setup");
    let mut env = AtariEnv::new(&rom, EnvOptions::default()).expect("env");
    assert_eq!(env.ball_absence(), None, "never reset");
    env.reset(Some(4));
    let mut expect = Absence::at_reset(env.newest_frame());
    let mut rng = Pcg64::seed_from_u64(4);
    let (mut longest, mut points) = (0, 0);
    let mut saved = None;
    for t in 0..1500 {
        let s = env.step(rng.gen_range(0..6)).expect("step");
        expect = expect.then(env.newest_frame());
        assert_eq!(env.ball_absence(), Some(expect), "step {t}");
        longest = longest.max(expect.frames);
        points += (s.reward != 0.0) as u32;
        if t == 700 {
            saved = Some((env.snapshot(), expect));
        }
        if s.terminated || s.truncated {
            break;
        }
    }
    assert!(
        points >= 3 && longest >= 15,
        "{points} points, longest wait {longest}"
    );
    let (snap, then) = saved.expect("700 steps");
    env.restore(&snap);
    assert_eq!(env.ball_absence(), Some(then));
}

/// The quick presence check agrees with the detector on real frames and made-up ones.
#[test]
fn shows_ball_agrees_with_the_detector() {
    let rom = Rom::locate(None).expect("ROM: run scripts/setup");
    let mut env = AtariEnv::new(&rom, EnvOptions::default()).expect("env");
    env.reset(Some(11));
    let mut rng = Pcg64::seed_from_u64(11);
    let mut frames = vec![blank()];
    for _ in 0..600 {
        if env.step(rng.gen_range(0..6)).expect("step").terminated {
            break;
        }
        frames.push(env.newest_frame().to_vec());
    }
    let mut faint = blank();
    faint[40 * SIDE + 30] = BACKGROUND + 20;
    frames.push(faint);
    let mut edge = blank();
    edge[76 * SIDE + 72] = 0;
    frames.push(edge);
    let shown = frames.iter().filter(|f| Objects::shows_ball(f)).count();
    assert!(
        shown > 300 && shown < frames.len() - 20,
        "{shown} of {}",
        frames.len()
    );
    for f in &frames {
        assert_eq!(Objects::shows_ball(f), Objects::detect(f).ball.is_some());
    }
}

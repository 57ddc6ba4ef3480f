//! Fidelity of a learned model on held-out real trajectories, at the level of Pong's
//! objects and of pixels, each figure beside the copy-the-synced-frame baseline:
//! k-step self-fed rollouts (k = 1..=horizon) scored by ball centroid error, ball
//! presence agreement, both paddles' vertical error, changed-pixel L1 and PSNR; RP
//! mistakes per episode; the relative gap of Q on a generated vs the real next state;
//! and long-horizon play statistics of the dream beside the real env's under one policy.
//!
//! The held-out play mixes the agent, a frame-based ball tracker and random actions
//! ([`MixedPolicy`]), so that it has rallies, points to both sides and serves.

use super::plot::Strip;
use super::replay::{Replay, Taken};
use crate::env::objects::{changed_pixel_l1, off_background, track, ObjectErrors};
use crate::env::{AtariEnv, Objects, Rom};
use crate::nets::latent::Absence;
use crate::nets::rp::{reward_class, REWARD_CLASSES};
use crate::nets::{one_hot, signed_frames};
use crate::nets::{Leaf, Nets, FRAMES, SIDE};
use crate::sim::dream::{l1_psnr, AfterEnd};
use crate::sim::{Dream, Simulator};
use candle_core::D;
use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64;
use serde::Serialize;

const PIX: usize = SIDE * SIDE;

/// The fidelity report (`meta.json`'s `fidelity`): lists are per rollout step k = 1..,
/// `copy_*` the same figure for copying the frame the rollout started from.
#[derive(Debug, Clone, Serialize)]
pub struct Fidelity {
    /// Median ball centroid error (px), over rollouts where both frames have a ball.
    pub ball_px: Vec<f64>,
    /// Copying's.
    pub copy_ball_px: Vec<f64>,
    /// Share of rollouts where the generated and the true frame agree on a ball.
    pub ball_presence: Vec<f64>,
    /// Copying's.
    pub copy_ball_presence: Vec<f64>,
    /// What presence agreement misses, in four shares of the rollouts that add up to
    /// `1 − ball_presence`, by the synced frame: it and the true frame have a ball, the
    /// generated one none (a ball lost in flight).
    pub ball_lost: Vec<f64>,
    /// The synced frame has a ball, the true one none (it left), the generated one still
    /// has one (a ball kept past its exit).
    pub ball_kept: Vec<f64>,
    /// Copying's: the exits since the sync.
    pub copy_ball_kept: Vec<f64>,
    /// Neither the synced nor the true frame has a ball, the generated one has (a serve
    /// drawn early).
    pub serve_early: Vec<f64>,
    /// The synced frame has no ball, the true one has (a serve), the generated one none (a
    /// serve drawn late or not at all).
    pub serve_late: Vec<f64>,
    /// Copying's: the serves since the sync. (Copying never loses a ball or serves
    /// early.)
    pub copy_serve_late: Vec<f64>,
    /// Median vertical error of the player's paddle (px).
    pub player_px: Vec<f64>,
    /// Copying's.
    pub copy_player_px: Vec<f64>,
    /// Median vertical error of the opponent's paddle (px).
    pub opponent_px: Vec<f64>,
    /// Copying's.
    pub copy_opponent_px: Vec<f64>,
    /// Mean L1 (0..255) over the pixels the true frame changed since the synced one.
    pub changed_l1: Vec<f64>,
    /// Copying's.
    pub copy_changed_l1: Vec<f64>,
    /// Mean PSNR (dB) of the k-step self-fed prediction.
    pub psnr: Vec<f64>,
    /// Mean L1 (pixel units, 0..255) likewise.
    pub l1: Vec<f64>,
    /// Mean PSNR of copying.
    pub copy_psnr: Vec<f64>,
    /// Rollouts per k.
    pub rollouts: usize,
    /// RP reward-class mistakes per held-out episode (on real next frames).
    pub rp_mistakes_per_episode: f64,
    /// RP mistakes per episode on generated next frames (what the planner sees).
    pub rp_mistakes_per_episode_generated: f64,
    /// RP confusion on real next frames: `[true class][predicted class]`, classes in
    /// `REWARD_CLASSES` order (−1, 0, +1), counts over all transitions.
    pub rp_confusion: [[u64; 3]; 3],
    /// Mean |Q(ŝ′) − Q(s′)| / mean |Q(s′)| over actions, ŝ′ with a generated last frame.
    pub q_gap: f64,
    /// The same with Q′ on the generated frames, `mean |Q′(ŝ′) − Q(s′)| / mean |Q(s′)|`:
    /// the gap of the values a plan's leaves take (Q′ is trained on generated frames).
    pub q_prime_gap: f64,
    /// Held-out episodes and transitions used.
    pub episodes: u64,
    /// Transitions used.
    pub transitions: usize,
    /// Held-out plays pooled (each its own seed; `samples` rollouts from each).
    pub plays: usize,
}

/// What the evaluation policy does for a stretch of steps.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Mode {
    Agent,
    Tracker,
    Random,
}

/// Shares of the [`MixedPolicy`]'s stretches (they need not sum to 1: they are weights).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, serde::Deserialize)]
pub struct Shares {
    /// The agent's greedy Q.
    pub agent: f64,
    /// The ball tracker.
    pub tracker: f64,
    /// Uniform random actions.
    pub random: f64,
}

impl Default for Shares {
    fn default() -> Self {
        Shares {
            agent: 0.4,
            tracker: 0.4,
            random: 0.2,
        }
    }
}

/// The evaluation (and data collection) policy: in stretches of
/// [`MixedPolicy::STRETCH`] steps, the agent's greedy Q, the ball tracker or uniform
/// random actions ([`Shares`], by default 40 / 40 / 20 %); 5 % random actions within the
/// first two. Rallies come from the tracker, points to both sides and serves from all
/// three; the agent's share shows the states it visits itself.
pub struct MixedPolicy {
    rng: Pcg64,
    shares: Shares,
    mode: Mode,
    left: u32,
    num_actions: usize,
}

impl MixedPolicy {
    /// Steps each mode lasts.
    pub const STRETCH: u32 = 32;

    /// A policy over `num_actions` actions with the default shares, its draws from `seed`.
    pub fn new(num_actions: usize, seed: u64) -> Self {
        Self::with_shares(num_actions, seed, Shares::default())
    }

    /// The same with other shares.
    pub fn with_shares(num_actions: usize, seed: u64, shares: Shares) -> Self {
        MixedPolicy {
            rng: Pcg64::seed_from_u64(seed ^ 0x706f_6c69_6379),
            shares,
            mode: Mode::Random,
            left: 0,
            num_actions,
        }
    }

    /// The action for the frame stack `obs`; `q` gives the agent's action values for it
    /// (called only in the agent's stretches).
    pub fn act(
        &mut self,
        obs: &[u8],
        q: impl FnOnce(&[u8]) -> anyhow::Result<Vec<f32>>,
    ) -> anyhow::Result<usize> {
        if self.left == 0 {
            let Shares {
                agent,
                tracker,
                random,
            } = self.shares;
            let u = self.rng.gen::<f64>() * (agent + tracker + random);
            self.mode = if u < agent {
                Mode::Agent
            } else if u < agent + tracker {
                Mode::Tracker
            } else {
                Mode::Random
            };
            self.left = Self::STRETCH;
        }
        self.left -= 1;
        if self.mode == Mode::Random || self.rng.gen_bool(0.05) {
            return Ok(self.rng.gen_range(0..self.num_actions));
        }
        Ok(match self.mode {
            Mode::Agent => crate::plan::argmax(&q(obs)?),
            _ => track(&obs[obs.len() - PIX..], 1.0),
        })
    }
}

/// What [`record`] played.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Recorded {
    /// Agent steps.
    pub steps: u64,
    /// Episodes that ended.
    pub ended: u64,
    /// Points won by the player.
    pub won: u64,
    /// Points won by the opponent.
    pub lost: u64,
}

/// Plays real Pong with `policy` (`q` gives the agent's values) from a reset with `seed`
/// into `replay`, resetting when an episode ends, until `enough` says so (it sees the
/// tally before each step); `on_step` runs after each step (progress).
pub fn record(
    env: &mut AtariEnv,
    policy: &mut MixedPolicy,
    q: impl Fn(&[u8]) -> anyhow::Result<Vec<f32>>,
    replay: &mut Replay,
    seed: u64,
    mut enough: impl FnMut(&Recorded) -> bool,
    mut on_step: impl FnMut(),
) -> anyhow::Result<Recorded> {
    let mut tally = Recorded::default();
    env.reset(Some(seed));
    replay.push_start(env.newest_frame());
    let mut obs = env.observation();
    while !enough(&tally) {
        let a = policy.act(&obs, &q)?;
        let s = env.step(a as i64)?;
        replay.push_step(
            Taken {
                action: a as u8,
                reward: s.reward as f32,
                terminal: s.terminated,
            },
            env.newest_frame(),
        );
        tally.steps += 1;
        tally.won += (s.reward > 0.0) as u64;
        tally.lost += (s.reward < 0.0) as u64;
        if s.terminated || s.truncated {
            tally.ended += 1;
            env.reset(None);
            replay.push_start(env.newest_frame());
        }
        env.write_observation(&mut obs);
        on_step();
    }
    Ok(tally)
}

/// Plays held-out real Pong with [`MixedPolicy`] from `seed` until `episodes` end or
/// `max_steps` pass, and stores it in a replay buffer; returns it with the episodes
/// played (at least 1).
pub fn collect(
    nets: &Nets,
    rom: &Rom,
    opts: gats_schemas::EnvOptions,
    episodes: u64,
    max_steps: u64,
    seed: u64,
) -> anyhow::Result<(Replay, u64)> {
    let mut env = AtariEnv::new(rom, opts)?;
    let mut policy = MixedPolicy::new(nets.num_actions, seed);
    let mut replay = Replay::new((max_steps + episodes + 16).max(1100) as usize, SIDE, FRAMES);
    let q = |o: &[u8]| Ok(nets.q_values(Leaf::Q, o)?.remove(0));
    let enough = |t: &Recorded| t.ended >= episodes || t.steps >= max_steps;
    let played = record(&mut env, &mut policy, q, &mut replay, seed, enough, || {})?;
    Ok((replay, played.ended.max(1)))
}

/// Long-horizon statistics of one run of play.
#[derive(Debug, Clone, Copy, Default, Serialize, PartialEq)]
pub struct PlayStats {
    /// Agent steps played.
    pub steps: u64,
    /// Points the player (the agent's side) won per 1,000 steps.
    pub player_points_per_1k: f64,
    /// Points the opponent won per 1,000 steps.
    pub opponent_points_per_1k: f64,
    /// Mean steps from the start of a rally (an episode start or the last point) to its
    /// point.
    pub mean_rally_steps: f64,
    /// Share of frames with a ball on the playfield.
    pub ball_share: f64,
    /// Mean playfield pixels per frame off the background
    /// ([`off_background`](crate::env::objects::off_background)): the ball's few in
    /// the real game; more in a dream that leaves trails or speckle.
    pub off_background_px: f64,
    /// Episodes begun (resets).
    pub episodes: u64,
}

/// The steps of a long-horizon run whose frames [`LongHorizon`] keeps, to show.
pub const SNAPSHOT_STEPS: [u64; 8] = [1, 10, 25, 50, 100, 200, 400, 800];

#[derive(Default)]
struct Tally {
    steps: u64,
    won: u64,
    lost: u64,
    rally: u64,
    rallies: Vec<u64>,
    ball: u64,
    off: u64,
    episodes: u64,
    snapshots: Vec<Vec<u8>>,
}

impl Tally {
    fn start(&mut self) {
        self.episodes += 1;
        self.rally = 0;
    }

    fn step(&mut self, reward: f64, frame: &[u8]) {
        self.steps += 1;
        self.rally += 1;
        self.ball += Objects::detect(frame).ball.is_some() as u64;
        self.off += off_background(frame) as u64;
        if SNAPSHOT_STEPS.contains(&self.steps) {
            self.snapshots.push(frame.to_vec());
        }
        if reward != 0.0 {
            if reward > 0.0 {
                self.won += 1;
            } else {
                self.lost += 1;
            }
            self.rallies.push(self.rally);
            self.rally = 0;
        }
    }

    fn stats(&self) -> PlayStats {
        let per_1k = |n: u64| n as f64 * 1000.0 / self.steps.max(1) as f64;
        PlayStats {
            steps: self.steps,
            player_points_per_1k: per_1k(self.won),
            opponent_points_per_1k: per_1k(self.lost),
            mean_rally_steps: if self.rallies.is_empty() {
                f64::NAN
            } else {
                self.rallies.iter().sum::<u64>() as f64 / self.rallies.len() as f64
            },
            ball_share: self.ball as f64 / self.steps.max(1) as f64,
            off_background_px: self.off as f64 / self.steps.max(1) as f64,
            episodes: self.episodes,
        }
    }
}

/// Long-horizon play in the dream and in the real env under one policy.
#[derive(Debug, Clone, PartialEq)]
pub struct LongHorizon {
    /// The dream as served: rewards drawn from the RP's probabilities.
    pub dream: PlayStats,
    /// The same dream scored with the RP's most likely reward instead (the frames, and so
    /// the play, are the same): what a dream that took the argmax would count.
    pub dream_argmax: PlayStats,
    /// The real env.
    pub real: PlayStats,
    /// The dream's and the real env's frames at [`SNAPSHOT_STEPS`] of the whole run (as
    /// far as it went), in that order.
    pub snapshots: [Vec<Vec<u8>>; 2],
}

/// [`MixedPolicy`] for `steps` agent steps in the dream of `sim` (reset from a real
/// reset when a dreamed episode ends) and, with the same policy seed, in the real env;
/// the policy's agent part acts greedily on `q` (values of a frame stack).
pub fn long_horizon<S: Simulator>(
    sim: &S,
    q: impl Fn(&[u8]) -> anyhow::Result<Vec<f32>> + Copy,
    rom: &Rom,
    opts: gats_schemas::EnvOptions,
    steps: u64,
    seed: u64,
) -> anyhow::Result<LongHorizon> {
    let n = sim.num_actions();
    let mut dream: Dream<S> = Dream::new(AtariEnv::new(rom, opts.clone())?, None);
    let mut policy = MixedPolicy::new(n, seed);
    let (mut tally, mut argmax) = (Tally::default(), Tally::default());
    dream.reset(Some(seed), sim);
    tally.start();
    argmax.start();
    while tally.steps < steps {
        let a = policy.act(&dream.observation(sim)?, q)?;
        let s = dream
            .step(a as i64, sim, AfterEnd::Refuse)
            .map_err(|e| anyhow::anyhow!("{e}"))?;
        let frame = dream.newest_frame(sim)?;
        tally.step(s.reward, &frame);
        let likeliest = crate::plan::argmax(&s.probs);
        argmax.step(REWARD_CLASSES[likeliest] as f64, &frame);
        if s.terminated || s.truncated {
            dream.reset(None, sim);
            tally.start();
            argmax.start();
        }
    }

    let dreamed = tally.stats();
    let dream_snapshots = std::mem::take(&mut tally.snapshots);
    let mut env = AtariEnv::new(rom, opts)?;
    let mut policy = MixedPolicy::new(n, seed);
    let mut tally = Tally::default();
    env.reset(Some(seed));
    tally.start();
    let mut obs = env.observation();
    while tally.steps < steps {
        let a = policy.act(&obs, q)?;
        let s = env.step(a as i64)?;
        tally.step(s.reward, env.newest_frame());
        if s.terminated || s.truncated {
            env.reset(None);
            tally.start();
        }
        env.write_observation(&mut obs);
    }
    Ok(LongHorizon {
        dream: dreamed,
        dream_argmax: argmax.stats(),
        real: tally.stats(),
        snapshots: [dream_snapshots, tally.snapshots],
    })
}

/// Self-fed GDM rollouts of `horizon` steps from `starts` with the real actions:
/// per start, the generated frames.
fn rollouts(
    nets: &Nets,
    replay: &Replay,
    starts: &[u64],
    horizon: usize,
    rng: &mut Pcg64,
) -> anyhow::Result<Vec<Vec<Vec<u8>>>> {
    let mut states = Vec::new();
    for &t in starts {
        replay.write_stack(t, &mut states);
    }
    // The dream knows how long the ball has been gone, as a paired session does.
    let mut absences: Vec<Option<Absence>> = starts.iter().map(|&t| replay.absence(t)).collect();
    let mut out = vec![Vec::new(); starts.len()];
    for k in 0..horizon {
        let acts: Vec<usize> = starts
            .iter()
            .map(|&t| replay.taken(t + k as u64).map_or(0, |x| x.action as usize))
            .collect();
        states = nets.generate_stacks_timed(&states, &absences, &acts, rng)?;
        for ((i, o), a) in out.iter_mut().enumerate().zip(&mut absences) {
            let st = &states[(i + 1) * FRAMES * PIX - PIX..(i + 1) * FRAMES * PIX];
            *a = a.map(|a| a.then(st));
            o.push(st.to_vec());
        }
    }
    Ok(out)
}

/// Rows real | generated | 3×|difference| of one `horizon`-step rollout from a random
/// start in `replay`, for a PNG ([`plot::frame_strip`](super::plot::frame_strip));
/// `None` if no such sequence is stored yet.
pub fn rollout_strip(
    nets: &Nets,
    replay: &Replay,
    horizon: usize,
    rng: &mut Pcg64,
) -> anyhow::Result<Option<Strip<'static>>> {
    let Some(ts) = replay.sample(rng, 1, horizon, 0.0) else {
        return Ok(None);
    };
    let gen = rollouts(nets, replay, &ts, horizon, rng)?.remove(0);
    let real: Vec<Vec<u8>> = (1..=horizon)
        .map(|k| replay.frame(ts[0] + k as u64).to_vec())
        .collect();
    let diff = real
        .iter()
        .zip(&gen)
        .map(|(r, g)| {
            r.iter()
                .zip(g)
                .map(|(&a, &b)| (a.abs_diff(b) as u16 * 3).min(255) as u8)
                .collect()
        })
        .collect();
    Ok(Some(Strip {
        title: "A self-fed GDM rollout from a held-out start, with the real actions",
        columns: (1..=horizon).map(|k| format!("k={k}")).collect(),
        rows: vec![("real", real), ("GDM", gen), ("|diff|x3", diff)],
    }))
}

/// The figures of one rollout step k, pooled over rollouts: `[model, copy]`.
#[derive(Debug, Clone, Default)]
struct AtK {
    ball: [Vec<f32>; 2],
    presence: [u64; 2],
    /// Presence misses by kind: lost, kept, early, late ([`Fidelity::ball_lost`]..).
    misses: [[u64; 4]; 2],
    player: [Vec<f32>; 2],
    opponent: [Vec<f32>; 2],
    changed: [(f64, u64); 2],
    psnr: [f64; 2],
    l1: f64,
    n: [u64; 2],
}

impl AtK {
    /// Adds the prediction `pred` (objects `found`) of the true frame `real` (objects
    /// `truth`), rolled out from `synced` (whose ball `had`), as entry `i` (0 model, 1
    /// copy).
    fn add(
        &mut self,
        i: usize,
        pred: &[u8],
        found: &Objects,
        real: &[u8],
        truth: &Objects,
        (synced, had): (&[u8], bool),
    ) {
        let e: ObjectErrors = found.errors(truth);
        self.ball[i].extend(e.ball_px);
        self.presence[i] += e.ball_agree as u64;
        let miss = match (had, truth.ball.is_some(), found.ball.is_some()) {
            (true, true, false) => Some(0),
            (true, false, true) => Some(1),
            (false, false, true) => Some(2),
            (false, true, false) => Some(3),
            _ => None,
        };
        if let Some(m) = miss {
            self.misses[i][m] += 1;
        }
        self.player[i].extend(e.player_px);
        self.opponent[i].extend(e.opponent_px);
        let (sum, count) = changed_pixel_l1(pred, real, synced);
        self.changed[i].0 += sum;
        self.changed[i].1 += count;
        self.psnr[i] += l1_psnr(pred, real).1;
        self.n[i] += 1;
    }

    /// Entry `i`'s share of presence misses of kind `m` (lost, kept, early, late).
    fn miss_share(&self, i: usize, m: usize) -> f64 {
        self.misses[i][m] as f64 / self.n[i].max(1) as f64
    }
}

/// The median of `v` (NaN when empty).
fn median(v: &[f32]) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    let mut v = v.to_vec();
    v.sort_by(f32::total_cmp);
    let m = v.len() / 2;
    if v.len() % 2 == 1 {
        v[m] as f64
    } else {
        (v[m - 1] as f64 + v[m] as f64) / 2.0
    }
}

/// Evaluates `nets` on held-out plays, each a replay of real play with the episodes it
/// holds: `samples` rollouts from each, every figure pooled over all of them (medians of
/// all the rollouts' errors, RP mistakes per episode over all the episodes), so that more
/// plays give figures less tied to one game's states.
pub fn fidelity(
    nets: &Nets,
    plays: &[(Replay, u64)],
    horizon: usize,
    samples: usize,
    seed: u64,
) -> anyhow::Result<Fidelity> {
    // The start points from their own stream: the states every model is judged on do
    // not move with the random numbers a model's generation draws.
    let mut starts_rng = Pcg64::seed_from_u64(seed);
    let mut rng = Pcg64::seed_from_u64(seed ^ 0x6e6f_6973_6520_7273);
    let mut at_k = vec![AtK::default(); horizon];
    let (mut mistakes, mut gap, mut scale) = ([0usize; 2], [0.0; 2], 0.0);
    let mut confusion = [[0u64; 3]; 3];
    let (mut rollouts_done, mut transitions) = (0, 0);
    for (replay, _) in plays {
        let starts = replay
            .sample(&mut starts_rng, samples, horizon, 0.0)
            .ok_or_else(|| anyhow::anyhow!("held-out set too short for {horizon}-step rollouts"))?;
        rollouts_done += starts.len();
        rollout_errors(nets, replay, &starts, &mut at_k, &mut rng)?;
        transitions += rp_and_q(
            nets,
            replay,
            &mut mistakes,
            &mut confusion,
            (&mut gap, &mut scale),
            &mut rng,
        )?;
    }
    let episodes: u64 = plays.iter().map(|(_, e)| e).sum::<u64>().max(1);
    let col = |f: fn(&AtK) -> f64| at_k.iter().map(f).collect::<Vec<f64>>();
    let relative = |gap: f64| if scale > 0.0 { gap / scale } else { f64::NAN };
    Ok(Fidelity {
        ball_px: col(|a| median(&a.ball[0])),
        copy_ball_px: col(|a| median(&a.ball[1])),
        ball_presence: col(|a| a.presence[0] as f64 / a.n[0].max(1) as f64),
        copy_ball_presence: col(|a| a.presence[1] as f64 / a.n[1].max(1) as f64),
        ball_lost: col(|a| a.miss_share(0, 0)),
        ball_kept: col(|a| a.miss_share(0, 1)),
        copy_ball_kept: col(|a| a.miss_share(1, 1)),
        serve_early: col(|a| a.miss_share(0, 2)),
        serve_late: col(|a| a.miss_share(0, 3)),
        copy_serve_late: col(|a| a.miss_share(1, 3)),
        player_px: col(|a| median(&a.player[0])),
        copy_player_px: col(|a| median(&a.player[1])),
        opponent_px: col(|a| median(&a.opponent[0])),
        copy_opponent_px: col(|a| median(&a.opponent[1])),
        changed_l1: col(|a| a.changed[0].0 / a.changed[0].1.max(1) as f64),
        copy_changed_l1: col(|a| a.changed[1].0 / a.changed[1].1.max(1) as f64),
        psnr: col(|a| a.psnr[0] / a.n[0].max(1) as f64),
        l1: col(|a| a.l1 / a.n[0].max(1) as f64),
        copy_psnr: col(|a| a.psnr[1] / a.n[1].max(1) as f64),
        rollouts: rollouts_done,
        rp_mistakes_per_episode: mistakes[0] as f64 / episodes as f64,
        rp_mistakes_per_episode_generated: mistakes[1] as f64 / episodes as f64,
        rp_confusion: confusion,
        q_gap: relative(gap[0]),
        q_prime_gap: relative(gap[1]),
        episodes,
        transitions,
        plays: plays.len(),
    })
}

/// Each rollout step's errors of the self-fed rollouts from `starts`, model and copy,
/// added to `at_k`.
fn rollout_errors(
    nets: &Nets,
    replay: &Replay,
    starts: &[u64],
    at_k: &mut [AtK],
    rng: &mut Pcg64,
) -> anyhow::Result<()> {
    let horizon = at_k.len();
    for chunk in starts.chunks(16) {
        let gen = rollouts(nets, replay, chunk, horizon, rng)?;
        for (g, &t) in gen.iter().zip(chunk) {
            let synced = replay.frame(t);
            let copied = Objects::detect(synced);
            for (k, acc) in at_k.iter_mut().enumerate() {
                let real = replay.frame(t + k as u64 + 1);
                let truth = Objects::detect(real);
                let from = (synced, copied.ball.is_some());
                acc.add(0, &g[k], &Objects::detect(&g[k]), real, &truth, from);
                acc.add(1, synced, &copied, real, &truth, from);
                acc.l1 += l1_psnr(&g[k], real).0 * 255.0;
            }
        }
    }
    Ok(())
}

/// Over every stored transition of `replay`: the RP's mistakes on the real and on the
/// generated next frames (`mistakes`), its confusion on the real ones, and the sums of
/// the Q gaps (`|Q(ŝ′) − Q(s′)|`, `|Q′(ŝ′) − Q(s′)|`) and `|Q(s′)|`. Returns the
/// transitions counted.
fn rp_and_q(
    nets: &Nets,
    replay: &Replay,
    mistakes: &mut [usize; 2],
    confusion: &mut [[u64; 3]; 3],
    (gap, scale): (&mut [f64; 2], &mut f64),
    rng: &mut Pcg64,
) -> anyhow::Result<usize> {
    let all: Vec<u64> = (0..replay.len() as u64)
        .filter(|&t| replay.valid_sequence(t, 1))
        .collect();
    for chunk in all.chunks(32) {
        let mut s = Vec::new();
        let mut s_next = Vec::new();
        for &t in chunk {
            replay.write_stack(t, &mut s);
            replay.write_stack(t + 1, &mut s_next);
        }
        let taken: Vec<Taken> = chunk
            .iter()
            .map(|&t| replay.taken(t).expect("valid"))
            .collect();
        let acts: Vec<usize> = taken.iter().map(|x| x.action as usize).collect();
        let m = chunk.len();
        let dev = &nets.dev;
        let x = signed_frames(&s, m, FRAMES, SIDE, dev)?;
        let a = one_hot(&acts, nets.num_actions, dev)?;
        let real_next: Vec<u8> = chunk
            .iter()
            .flat_map(|&t| replay.frame(t + 1).iter().copied())
            .collect();
        let gen = nets.generate_stacks(&s, &acts, rng)?;
        let gen_next: Vec<u8> = gen
            .chunks(FRAMES * PIX)
            .flat_map(|c| c[(FRAMES - 1) * PIX..].iter().copied())
            .collect();
        for (i, next) in [&real_next, &gen_next].into_iter().enumerate() {
            let (logits, _) = nets
                .rp
                .forward(&x, &signed_frames(next, m, 1, SIDE, dev)?, &a)?;
            let pred: Vec<u32> = logits.argmax(D::Minus1)?.to_vec1()?;
            for (&p, t) in pred.iter().zip(&taken) {
                let truth = reward_class(t.reward);
                if i == 0 {
                    confusion[truth][p as usize] += 1;
                }
                if p as usize != truth {
                    mistakes[i] += 1;
                }
            }
        }
        let q_real = nets.q_values(Leaf::Q, &s_next)?;
        for (i, leaf) in [Leaf::Q, Leaf::QPrime].into_iter().enumerate() {
            let q_gen = nets.q_values(leaf, &gen)?;
            for (r, g) in q_real.iter().zip(&q_gen) {
                for (a, b) in r.iter().zip(g) {
                    gap[i] += (a - b).abs() as f64;
                }
            }
        }
        *scale += q_real.iter().flatten().map(|a| a.abs() as f64).sum::<f64>();
    }
    Ok(all.len())
}

/// One real episode played by [`play`].
#[derive(Debug, Clone, Copy, Serialize, PartialEq)]
pub struct Episode {
    /// The reset seed.
    pub seed: u64,
    /// Undiscounted return (Pong: points won minus points lost).
    pub ret: f64,
    /// Agent steps.
    pub steps: u64,
}

/// How [`play`] plays.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlaySpec {
    /// Planning depth (0: argmax of the leaf values alone).
    pub depth: usize,
    /// Which Q values the leaves take.
    pub leaf: Leaf,
    /// Episodes to play.
    pub episodes: u64,
    /// Reset seed of the first episode; the others follow it.
    pub seed: u64,
    /// What the plans are made in.
    pub world: PlayWorld,
    /// Expand every action, not one per distinct effect (as `gats-serve` plans do by
    /// default).
    pub all_actions: bool,
}

/// What [`play`] plans in.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum PlayWorld {
    /// The learned model (GDM + RP).
    Model,
    /// The true game (the emulator restored to each state, sticky actions off): the
    /// bound no learned model can beat with the same leaf values.
    Emulator,
}

impl PlayWorld {
    /// The name `gats-train play --world` takes.
    pub fn name(self) -> &'static str {
        match self {
            PlayWorld::Model => "model",
            PlayWorld::Emulator => "emulator",
        }
    }
}

/// Plays `spec.episodes` real episodes, seeds `seed, seed + 1, …`, greedily on the
/// full-tree planner of `spec.depth` over `spec.world` (the learned model or the true
/// game), leaves valued by `spec.leaf`. `on_step` is called after every step (for
/// progress).
pub fn play(
    nets: &Nets,
    rom: &Rom,
    opts: gats_schemas::EnvOptions,
    spec: PlaySpec,
    mut on_step: impl FnMut(),
) -> anyhow::Result<Vec<Episode>> {
    use crate::plan::oracle::{Emulator, OnObservations};
    use crate::plan::{argmax, ActionClasses, AnyPlanner, Planner, PlannerKind, Restricted, World};
    let PlaySpec {
        depth,
        leaf,
        episodes,
        seed,
        world,
        all_actions,
    } = spec;
    let planner = AnyPlanner::new(PlannerKind::Tree, depth, 1)?;
    let mut env = AtariEnv::new(rom, opts.clone())?;
    let classes = if all_actions {
        ActionClasses::all(env.num_actions())
    } else {
        ActionClasses::by_effect(&env.action_meanings())
    };
    let restricted = Restricted {
        model: nets,
        actions: classes.actions(),
    };
    let values = nets.leaves(leaf);
    let model = World {
        model: &restricted,
        value: &values,
        gamma: 0.99,
    };
    let oracle = match world {
        PlayWorld::Model => None,
        PlayWorld::Emulator => {
            Some(Emulator::new(rom, opts)?.with_actions(classes.actions().to_vec()))
        }
    };
    let on_obs = OnObservations(&values);
    let mut rng = Pcg64::seed_from_u64(seed ^ 0x706c_6179);
    let mut out = Vec::new();
    for e in 0..episodes {
        env.reset(Some(seed + e));
        let (mut ret, mut steps) = (0.0, 0);
        loop {
            let plan = match &oracle {
                None => planner.plan(&env.observation(), &model, &mut rng)?,
                Some(emu) => {
                    let game = World {
                        model: emu,
                        value: &on_obs,
                        gamma: model.gamma,
                    };
                    planner.plan(&Emulator::state_of(&mut env), &game, &mut rng)?
                }
            };
            // Per action, as gats-serve chooses: each takes its effect's value.
            let action = argmax(&classes.widen(plan.values));
            let s = env.step(action as i64)?;
            ret += s.reward;
            steps += 1;
            on_step();
            if s.terminated || s.truncated {
                break;
            }
        }
        out.push(Episode {
            seed: seed + e,
            ret,
            steps,
        });
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Pooled plays count every play's rollouts, transitions, episodes and RP confusion,
    /// and rates stay per episode of all of them: the same play twice gives twice the
    /// counts and the same RP mistakes per episode on its real frames (the RP's
    /// predictions on real frames do not depend on the draws).
    #[test]
    fn plays_pool_their_counts_and_keep_their_rates() {
        let rom = Rom::locate(None).expect("these tests need the ROM: run scripts/setup");
        let nets = Nets::seeded_small(4);
        let opts = gats_schemas::EnvOptions::default();
        let play = collect(&nets, &rom, opts, 1, 150, 77).unwrap();
        let one = fidelity(&nets, std::slice::from_ref(&play), 2, 8, 5).unwrap();
        let two = fidelity(&nets, &[play.clone(), play], 2, 8, 5).unwrap();
        assert_eq!((one.plays, two.plays), (1, 2));
        assert_eq!(two.rollouts, 2 * one.rollouts);
        assert_eq!(two.transitions, 2 * one.transitions);
        assert_eq!(two.episodes, 2 * one.episodes);
        let doubled = one.rp_confusion.map(|row| row.map(|n| 2 * n));
        assert_eq!(two.rp_confusion, doubled);
        assert!(one.rp_mistakes_per_episode > 0.0, "an untrained RP errs");
        assert_eq!(two.rp_mistakes_per_episode, one.rp_mistakes_per_episode);
        assert_eq!(two.ball_px.len(), 2);
    }

    /// Presence misses are told apart by the synced frame's ball: in flight and lost, left
    /// and kept, not yet served and drawn, served and not drawn; agreements count none.
    #[test]
    fn presence_misses_are_sorted_by_the_synced_frames_ball() {
        let with = |ball: bool| Objects {
            ball: ball.then_some((40.0, 40.0)),
            player: None,
            opponent: None,
        };
        let frame = vec![0u8; PIX];
        // (synced has a ball, the true frame has, the prediction has) → kind.
        let cases = [
            ((true, true, false), Some(0)),
            ((true, false, true), Some(1)),
            ((false, false, true), Some(2)),
            ((false, true, false), Some(3)),
            ((true, true, true), None),
            ((true, false, false), None),
            ((false, false, false), None),
            ((false, true, true), None),
        ];
        for ((had, real, pred), kind) in cases {
            let mut at = AtK::default();
            at.add(0, &frame, &with(pred), &frame, &with(real), (&frame, had));
            let mut want = [0u64; 4];
            if let Some(m) = kind {
                want[m] = 1;
            }
            assert_eq!(
                at.misses[0], want,
                "synced {had}, real {real}, predicted {pred}"
            );
            assert_eq!(at.presence[0], u64::from(kind.is_none()));
        }
    }
}

//! Fidelity of a learned model on held-out real trajectories: k-step self-fed rollout
//! PSNR and L1 (k = 1..8), RP mistakes per episode, and the relative gap of Q on a
//! generated vs the real next state.

use super::nets::{Agent, FRAMES, SIDE};
use super::replay::{Replay, Taken};
use crate::env::{AtariEnv, Rom};
use crate::nets::rp::reward_class;
use crate::nets::{one_hot, signed_frames};
use candle_core::D;
use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64;
use serde::Serialize;

const PIX: usize = SIDE * SIDE;

/// The fidelity report.
#[derive(Debug, Clone, Serialize)]
pub struct Fidelity {
    /// Mean PSNR (dB) of the k-step self-fed prediction, k = 1..=horizon.
    pub psnr: Vec<f64>,
    /// Mean L1 (pixel units, 0..255) likewise.
    pub l1: Vec<f64>,
    /// Mean PSNR of "the next frame equals the last one", the floor a model must beat.
    pub copy_psnr: Vec<f64>,
    /// RP reward-class mistakes per held-out episode (on real next frames).
    pub rp_mistakes_per_episode: f64,
    /// RP mistakes per episode on generated next frames (what the planner sees).
    pub rp_mistakes_per_episode_generated: f64,
    /// RP confusion on real next frames: `[true class][predicted class]`, classes in
    /// `REWARD_CLASSES` order (−1, 0, +1), counts over all transitions.
    pub rp_confusion: [[u64; 3]; 3],
    /// Mean |Q(ŝ′) − Q(s′)| / mean |Q(s′)| over actions, ŝ′ with a generated last frame.
    pub q_gap: f64,
    /// Held-out episodes and transitions used.
    pub episodes: u64,
    /// Transitions used.
    pub transitions: usize,
}

/// Plays `episodes` held-out episodes with ε-greedy Q (ε = 0.05) from `seed` and stores
/// them in a replay buffer.
pub fn collect(
    agent: &Agent,
    rom: &Rom,
    opts: gats_schemas::EnvOptions,
    episodes: u64,
    max_steps: u64,
    seed: u64,
) -> anyhow::Result<(Replay, u64)> {
    let mut env = AtariEnv::new(rom, opts)?;
    let mut rng = Pcg64::seed_from_u64(seed);
    let mut replay = Replay::new((max_steps + episodes + 16).max(1100) as usize, SIDE, FRAMES);
    let (mut done_episodes, mut steps) = (0, 0);
    env.reset(Some(seed));
    replay.push_start(env.newest_frame());
    let mut obs = env.observation();
    while done_episodes < episodes && steps < max_steps {
        let a = if rng.gen_bool(0.05) {
            rng.gen_range(0..agent.num_actions)
        } else {
            crate::plan::argmax(&agent.q_values(&agent.q, &obs)?[0])
        };
        let s = env.step(a as i64)?;
        replay.push_step(
            Taken {
                action: a as u8,
                reward: s.reward as f32,
                terminal: s.terminated,
            },
            env.newest_frame(),
        );
        steps += 1;
        if s.terminated || s.truncated {
            done_episodes += 1;
            env.reset(None);
            replay.push_start(env.newest_frame());
        }
        env.write_observation(&mut obs);
    }
    Ok((replay, done_episodes.max(1)))
}

fn psnr(a: &[u8], b: &[u8]) -> f64 {
    let mse = a
        .iter()
        .zip(b)
        .map(|(&x, &y)| (x as f64 - y as f64).powi(2))
        .sum::<f64>()
        / a.len() as f64;
    if mse == 0.0 {
        99.0
    } else {
        10.0 * (255.0f64 * 255.0 / mse).log10()
    }
}

fn l1(a: &[u8], b: &[u8]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(&x, &y)| (x as f64 - y as f64).abs())
        .sum::<f64>()
        / a.len() as f64
}

/// Self-fed GDM rollouts of `horizon` steps from `starts` with the real actions:
/// per start, the generated frames.
fn rollouts(
    agent: &Agent,
    replay: &Replay,
    starts: &[u64],
    horizon: usize,
    rng: &mut Pcg64,
) -> anyhow::Result<Vec<Vec<Vec<u8>>>> {
    let mut states = Vec::new();
    for &t in starts {
        replay.write_stack(t, &mut states);
    }
    let mut out = vec![Vec::new(); starts.len()];
    for k in 0..horizon {
        let acts: Vec<usize> = starts
            .iter()
            .map(|&t| replay.taken(t + k as u64).map_or(0, |x| x.action as usize))
            .collect();
        states = agent.generate(&states, &acts, rng)?;
        for (i, o) in out.iter_mut().enumerate() {
            let st = &states[(i + 1) * FRAMES * PIX - PIX..(i + 1) * FRAMES * PIX];
            o.push(st.to_vec());
        }
    }
    Ok(out)
}

/// Rows real | generated | 3×|difference| of one `horizon`-step rollout from a random
/// start in `replay`, for a PNG strip; `None` if no such sequence is stored yet.
pub fn rollout_strip(
    agent: &Agent,
    replay: &Replay,
    horizon: usize,
    rng: &mut Pcg64,
) -> anyhow::Result<Option<Vec<Vec<Vec<u8>>>>> {
    let Some(ts) = replay.sample(rng, 1, horizon, 0.0) else {
        return Ok(None);
    };
    let gen = rollouts(agent, replay, &ts, horizon, rng)?.remove(0);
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
    Ok(Some(vec![real, gen, diff]))
}

/// Evaluates `agent` on the held-out transitions in `replay` (`episodes` of them).
pub fn fidelity(
    agent: &Agent,
    replay: &Replay,
    episodes: u64,
    horizon: usize,
    samples: usize,
    seed: u64,
) -> anyhow::Result<Fidelity> {
    let mut rng = Pcg64::seed_from_u64(seed);
    let starts = replay
        .sample(&mut rng, samples, horizon, 0.0)
        .ok_or_else(|| anyhow::anyhow!("held-out set too short for {horizon}-step rollouts"))?;
    let (mut psnr_k, mut l1_k, mut copy_k) =
        (vec![0.0; horizon], vec![0.0; horizon], vec![0.0; horizon]);
    for chunk in starts.chunks(16) {
        let gen = rollouts(agent, replay, chunk, horizon, &mut rng)?;
        for (g, &t) in gen.iter().zip(chunk) {
            for k in 0..horizon {
                let real = replay.frame(t + k as u64 + 1);
                psnr_k[k] += psnr(&g[k], real);
                l1_k[k] += l1(&g[k], real);
                copy_k[k] += psnr(replay.frame(t), real);
            }
        }
    }
    let n = starts.len() as f64;
    for v in [&mut psnr_k, &mut l1_k, &mut copy_k] {
        v.iter_mut().for_each(|x| *x /= n);
    }

    // RP mistakes and the Q gap over every stored transition.
    let all: Vec<u64> = (0..replay.len() as u64)
        .filter(|&t| replay.valid_sequence(t, 1))
        .collect();
    // Mistakes on real and on generated next frames.
    let (mut mistakes, mut gap, mut scale) = ([0usize; 2], 0.0, 0.0);
    let mut confusion = [[0u64; 3]; 3];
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
        let dev = &agent.dev;
        let x = signed_frames(&s, m, FRAMES, SIDE, dev)?;
        let a = one_hot(&acts, agent.num_actions, dev)?;
        let real_next: Vec<u8> = chunk
            .iter()
            .flat_map(|&t| replay.frame(t + 1).iter().copied())
            .collect();
        let gen = agent.generate(&s, &acts, &mut rng)?;
        let gen_next: Vec<u8> = gen
            .chunks(FRAMES * PIX)
            .flat_map(|c| c[(FRAMES - 1) * PIX..].iter().copied())
            .collect();
        for (i, next) in [&real_next, &gen_next].into_iter().enumerate() {
            let (logits, _) = agent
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
        let q_real = agent.q_values(&agent.q, &s_next)?;
        let q_gen = agent.q_values(&agent.q, &gen)?;
        for (r, g) in q_real.iter().zip(&q_gen) {
            for (a, b) in r.iter().zip(g) {
                gap += (a - b).abs() as f64;
                scale += a.abs() as f64;
            }
        }
    }
    Ok(Fidelity {
        psnr: psnr_k,
        l1: l1_k,
        copy_psnr: copy_k,
        rp_mistakes_per_episode: mistakes[0] as f64 / episodes as f64,
        rp_mistakes_per_episode_generated: mistakes[1] as f64 / episodes as f64,
        rp_confusion: confusion,
        q_gap: if scale > 0.0 { gap / scale } else { f64::NAN },
        episodes,
        transitions: all.len(),
    })
}

//! Replay buffer with every frame stored once (not as 4× stacks).
//!
//! Slot `t` holds the frame observed at time `t`, whether it opened an episode, and the
//! transition taken from it (action, reward, terminal), if any. The stack of `t` is the
//! `frames` newest frames up to `t`, padded at an episode start with the start frame
//! (as Gymnasium's `FrameStackObservation`). A transition at `t` goes to frame `t + 1`.

use crate::env::objects::Objects;
use crate::nets::latent::{Absence, CLOCK_LEN};
use crate::nets::rp::{reward_class, REWARD_CLASSES};
use rand::Rng;
use serde::{Deserialize, Serialize};

/// The transition taken from one frame.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Taken {
    /// The agent's action.
    pub action: u8,
    /// The env reward (unclipped).
    pub reward: f32,
    /// The step ended the episode by termination (not truncation).
    pub terminal: bool,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
struct Slot {
    start: bool,
    taken: Option<Taken>,
}

/// A ring of frames.
#[derive(Debug, Clone)]
pub struct Replay {
    side: usize,
    frames_per_state: usize,
    capacity: usize,
    pixels: Vec<u8>,
    slots: Vec<Slot>,
    /// Absolute time of the next frame to write.
    next: u64,
    /// Times with a transition whose reward is nonzero, for oversampling.
    nonzero: Vec<u64>,
}

/// One sampled transition, as indices into the buffer.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Transition {
    /// Time of the state.
    pub t: u64,
    /// What was taken from it.
    pub taken: Taken,
}

impl Replay {
    /// A buffer of `capacity` frames of `side×side`, states of `frames_per_state` frames.
    pub fn new(capacity: usize, side: usize, frames_per_state: usize) -> Self {
        assert!(capacity > frames_per_state + 1);
        Replay {
            side,
            frames_per_state,
            capacity,
            pixels: vec![0; capacity * side * side],
            slots: vec![
                Slot {
                    start: false,
                    taken: None
                };
                capacity
            ],
            next: 0,
            nonzero: Vec::new(),
        }
    }

    /// Bytes held by the frames at full capacity.
    pub fn memory_bytes(&self) -> usize {
        self.pixels.len() + self.slots.len() * std::mem::size_of::<Slot>()
    }

    /// Frames stored so far (at most the capacity).
    pub fn len(&self) -> usize {
        (self.next as usize).min(self.capacity)
    }

    /// Nothing stored yet.
    pub fn is_empty(&self) -> bool {
        self.next == 0
    }

    /// The transitions it holds, in order: each state's time, its stack and the frame it
    /// led to (every `t` with [`Replay::valid_sequence`] of length 1).
    pub fn transitions(&self) -> impl Iterator<Item = (u64, Vec<u8>, &[u8])> + '_ {
        (self.oldest()..self.next).filter_map(move |t| {
            if !self.valid_sequence(t, 1) {
                return None;
            }
            let mut stack = Vec::with_capacity(self.frames_per_state * self.side * self.side);
            self.write_stack(t, &mut stack);
            Some((t, stack, self.frame(t + 1)))
        })
    }

    /// [`Replay::sample`] with about `fraction` of the sequences drawn around each group's
    /// `events` (times of transitions; the fractions sum to at most 1): each such
    /// sequence holds one of its group's events at a uniform place among its `len`.
    pub fn sample_around<R: Rng>(
        &self,
        rng: &mut R,
        n: usize,
        len: usize,
        groups: &[(&[u64], f64)],
    ) -> Option<Vec<u64>> {
        let groups: Vec<(&[u64], f64)> = groups
            .iter()
            .filter(|(events, f)| !events.is_empty() && *f > 0.0)
            .copied()
            .collect();
        if groups.is_empty() {
            return self.sample(rng, n, len, 0.0);
        }
        let mut out = self.sample(rng, n, len, 0.0)?;
        let mut tries = 0;
        for slot in out.iter_mut() {
            // Group by group, each at its share of what the groups before it left.
            let mut left = 1.0;
            let Some(events) = groups.iter().find_map(|&(events, f)| {
                let p = (f / left).clamp(0.0, 1.0);
                left -= f;
                rng.gen_bool(p).then_some(events)
            }) else {
                continue;
            };
            loop {
                tries += 1;
                if tries > 1000 * n {
                    return None;
                }
                let e = events[rng.gen_range(0..events.len())];
                let t = e.saturating_sub(rng.gen_range(0..len as u64));
                if self.valid_sequence(t, len) && t + len as u64 > e {
                    *slot = t;
                    break;
                }
            }
        }
        Some(out)
    }

    fn oldest(&self) -> u64 {
        self.next.saturating_sub(self.capacity as u64)
    }

    fn slot(&self, t: u64) -> usize {
        (t % self.capacity as u64) as usize
    }

    /// Appends the first frame of an episode (the newest frame of the reset observation).
    pub fn push_start(&mut self, frame: &[u8]) -> u64 {
        self.push(frame, true)
    }

    /// Records the transition taken from the newest frame and appends the frame it led to.
    pub fn push_step(&mut self, taken: Taken, next_frame: &[u8]) -> u64 {
        assert!(self.next > 0, "push_start first");
        let last = self.next - 1;
        let s = self.slot(last);
        self.slots[s].taken = Some(taken);
        if taken.reward != 0.0 {
            self.nonzero.push(last);
        }
        self.push(next_frame, false)
    }

    fn push(&mut self, frame: &[u8], start: bool) -> u64 {
        let n = self.side * self.side;
        assert_eq!(frame.len(), n);
        let t = self.next;
        let s = self.slot(t);
        self.pixels[s * n..(s + 1) * n].copy_from_slice(frame);
        self.slots[s] = Slot { start, taken: None };
        self.next += 1;
        let oldest = self.oldest();
        if self
            .nonzero
            .first()
            .is_some_and(|&f| f < oldest + self.frames_per_state as u64)
        {
            self.nonzero
                .retain(|&x| x >= oldest + self.frames_per_state as u64);
        }
        t
    }

    /// How long the ball has been gone from the frames at `t` (counted back to the
    /// episode's start, at most [`CLOCK_LEN`] frames back); `None` where the frames
    /// before it were overwritten, or are not the detector's 84×84.
    pub fn absence(&self, t: u64) -> Option<Absence> {
        if self.side != crate::env::objects::SIDE {
            return None;
        }
        let mut back = 0u16;
        let mut cur = t;
        loop {
            if Objects::shows_ball(self.frame(cur)) {
                return Some(Absence {
                    frames: back,
                    since_reset: false,
                });
            }
            back += 1;
            if self.is_start(cur) {
                return Some(Absence {
                    frames: back,
                    since_reset: true,
                });
            }
            if cur <= self.oldest() || back as usize > CLOCK_LEN {
                return (back as usize > CLOCK_LEN).then_some(Absence {
                    frames: back,
                    since_reset: false,
                });
            }
            cur -= 1;
        }
    }

    /// The frame at time `t` began an episode.
    pub fn is_start(&self, t: u64) -> bool {
        self.slots[self.slot(t)].start
    }

    /// The frame at time `t`.
    pub fn frame(&self, t: u64) -> &[u8] {
        let n = self.side * self.side;
        let s = self.slot(t);
        &self.pixels[s * n..(s + 1) * n]
    }

    /// Times of the stack ending at `t`, oldest first; `None` if it reaches frames
    /// already overwritten.
    fn stack_times(&self, t: u64) -> Option<Vec<u64>> {
        let k = self.frames_per_state;
        let mut times = vec![t; k];
        let mut cur = t;
        for i in (0..k - 1).rev() {
            if !self.slots[self.slot(cur)].start && cur > self.oldest() {
                cur -= 1;
            } else if !self.slots[self.slot(cur)].start {
                return None;
            }
            times[i] = cur;
        }
        Some(times)
    }

    /// Writes the stack ending at `t` (`frames·side²` bytes) into `out`.
    pub fn write_stack(&self, t: u64, out: &mut Vec<u8>) -> bool {
        match self.stack_times(t) {
            Some(times) => {
                for u in times {
                    out.extend_from_slice(self.frame(u));
                }
                true
            }
            None => false,
        }
    }

    /// Transitions `t, t+1, …, t+len-1` are all stored, follow each other within one
    /// episode (only the last may be terminal), and the stack at `t` is complete.
    pub fn valid_sequence(&self, t: u64, len: usize) -> bool {
        if t < self.oldest() || t + len as u64 >= self.next || self.stack_times(t).is_none() {
            return false;
        }
        (0..len as u64).all(|i| {
            let s = &self.slots[self.slot(t + i)];
            match s.taken {
                Some(tk) => !(tk.terminal && i + 1 < len as u64),
                None => false,
            }
        })
    }

    /// The parts of an n-step target from the valid transition at `t`: the discounted sum
    /// of the clipped rewards of up to `n` transitions `t, t+1, …` of its episode, how many
    /// were summed (`m`, so the bootstrap state is the one at `t + m`), and whether the
    /// last of them ended the episode (then there is no bootstrap). It stops early at a
    /// terminal step, at the last frame of a truncated episode and at the newest frame.
    pub fn n_step_return(&self, t: u64, n: usize, gamma: f32) -> (f32, u64, bool) {
        let (mut sum, mut discount, mut m) = (0.0f32, 1.0f32, 0u64);
        while (m as usize) < n && t + m + 1 < self.next {
            let Some(tk) = self.taken(t + m) else { break };
            sum += discount * REWARD_CLASSES[reward_class(tk.reward)];
            discount *= gamma;
            m += 1;
            if tk.terminal {
                return (sum, m, true);
            }
        }
        (sum, m, false)
    }

    /// The transition taken at `t` (which must be valid).
    pub fn taken(&self, t: u64) -> Option<Taken> {
        self.slots[self.slot(t)].taken
    }

    /// Samples `n` times `t` at which a sequence of `len` transitions starts, uniformly;
    /// with `nonzero_fraction > 0`, about that share is drawn among transitions with a
    /// nonzero reward at `t` (RP batches oversample the rare rewards). `None` when
    /// the buffer has no valid sequence yet.
    pub fn sample<R: Rng>(
        &self,
        rng: &mut R,
        n: usize,
        len: usize,
        nonzero_fraction: f64,
    ) -> Option<Vec<u64>> {
        self.sample_with(rng, n, len, nonzero_fraction, false)
    }

    /// RP minibatches: single transitions, `nonzero_fraction` of them drawn around the
    /// nonzero rewards. With `successors`, that share is split evenly between the rewarding
    /// transitions and the ones right after them: those hard negatives look like a point
    /// (the score has just changed inside the stack), and uniform draws almost never hit
    /// them.
    pub fn sample_rewards<R: Rng>(
        &self,
        rng: &mut R,
        n: usize,
        nonzero_fraction: f64,
        successors: bool,
    ) -> Option<Vec<u64>> {
        self.sample_with(rng, n, 1, nonzero_fraction, successors)
    }

    fn sample_with<R: Rng>(
        &self,
        rng: &mut R,
        n: usize,
        len: usize,
        nonzero_fraction: f64,
        successors: bool,
    ) -> Option<Vec<u64>> {
        let (lo, hi) = (self.oldest(), self.next);
        if hi <= lo + len as u64 + 1 {
            return None;
        }
        let mut out = Vec::with_capacity(n);
        let mut tries = 0;
        while out.len() < n {
            tries += 1;
            if tries > 1000 * n {
                return None;
            }
            let t = if !self.nonzero.is_empty() && rng.gen_bool(nonzero_fraction) {
                let r = self.nonzero[rng.gen_range(0..self.nonzero.len())];
                r + (successors && rng.gen_bool(0.5)) as u64
            } else {
                rng.gen_range(lo..hi)
            };
            if self.valid_sequence(t, len) {
                out.push(t);
            }
        }
        Some(out)
    }

    /// `log(π_sample(c) / π_buffer(c))` for the reward classes c = (−1, 0, +1), with
    /// `π_sample` the class frequencies of [`Replay::sample_rewards`] with these arguments
    /// and `π_buffer` those of the stored transitions (0 for a class never seen). Added to
    /// a classifier's logits in its training loss, it makes the logits estimate the
    /// buffer's posterior instead of the oversampled one (logit adjustment, Menon et al.
    /// 2021).
    pub fn sampling_log_ratio(&self, nonzero_fraction: f64, successors: bool) -> [f32; 3] {
        let n = self.next.saturating_sub(self.oldest()) as f64;
        let class = |t: u64| self.taken(t).map(|x| reward_class(x.reward));
        // Class counts of the buffer, and of the oversampled pool (weights 1, or ½ for a
        // reward and ½ for its successor).
        let (mut buffer, mut pool) = ([0.0f64; 3], [0.0f64; 3]);
        for &r in &self.nonzero {
            let Some(c) = class(r) else { continue };
            buffer[c] += 1.0;
            match (successors, class(r + 1)) {
                (false, _) => pool[c] += 1.0,
                (true, Some(next)) => {
                    pool[c] += 0.5;
                    pool[next] += 0.5;
                }
                // The newest transition's successor is not stored yet: never drawn.
                (true, None) => pool[c] += 0.5,
            }
        }
        let nonzero: f64 = buffer.iter().sum();
        buffer[1] = n - nonzero;
        let pooled: f64 = pool.iter().sum();
        if !(n > 0.0 && pooled > 0.0) {
            return [0.0; 3];
        }
        let f = nonzero_fraction.clamp(0.0, 1.0);
        std::array::from_fn(|c| {
            let data = buffer[c] / n;
            if data > 0.0 {
                ((f * pool[c] / pooled + (1.0 - f) * data) / data).ln() as f32
            } else {
                0.0
            }
        })
    }

    /// A compact form for checkpoints: metadata + lz4-compressed frames (Atari frames
    /// compress 20–50×).
    pub fn to_bytes(&self) -> Vec<u8> {
        let meta = ReplayMeta {
            side: self.side,
            frames_per_state: self.frames_per_state,
            capacity: self.capacity,
            next: self.next,
            slots: self.slots.clone(),
            nonzero: self.nonzero.clone(),
        };
        let meta = serde_json::to_vec(&meta).expect("replay metadata serialises");
        let pixels = lz4_flex::compress_prepend_size(&self.pixels);
        let mut out = Vec::with_capacity(16 + meta.len() + pixels.len());
        out.extend_from_slice(b"GATSRPL1");
        out.extend_from_slice(&(meta.len() as u64).to_le_bytes());
        out.extend_from_slice(&meta);
        out.extend_from_slice(&pixels);
        out
    }

    /// Reads [`Replay::to_bytes`]'s form.
    pub fn from_bytes(bytes: &[u8]) -> Result<Replay, String> {
        let body = bytes
            .strip_prefix(b"GATSRPL1")
            .ok_or("not a gats replay file")?;
        let (len, rest) = body.split_at_checked(8).ok_or("truncated replay file")?;
        let n = u64::from_le_bytes(len.try_into().map_err(|_| "truncated")?) as usize;
        let (meta, pixels) = rest
            .split_at_checked(n)
            .ok_or("truncated replay metadata")?;
        let m: ReplayMeta =
            serde_json::from_slice(meta).map_err(|e| format!("replay metadata: {e}"))?;
        let pixels = lz4_flex::decompress_size_prepended(pixels)
            .map_err(|e| format!("replay frames: {e}"))?;
        if pixels.len() != m.capacity * m.side * m.side || m.slots.len() != m.capacity {
            return Err("replay sizes do not match".into());
        }
        Ok(Replay {
            side: m.side,
            frames_per_state: m.frames_per_state,
            capacity: m.capacity,
            pixels,
            slots: m.slots,
            next: m.next,
            nonzero: m.nonzero,
        })
    }
}

#[derive(Serialize, Deserialize)]
struct ReplayMeta {
    side: usize,
    frames_per_state: usize,
    capacity: usize,
    next: u64,
    slots: Vec<Slot>,
    nonzero: Vec<u64>,
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    fn frame(v: u8) -> Vec<u8> {
        vec![v; 4]
    }

    fn step(r: &mut Replay, v: u8, reward: f32, terminal: bool) {
        r.push_step(
            Taken {
                action: v % 6,
                reward,
                terminal,
            },
            &frame(v),
        );
    }

    /// How long the ball has been gone, counted back through the frames to the
    /// episode's start (which the count says), and unknown past overwritten frames.
    #[test]
    fn the_absence_counts_back_to_the_last_ball_or_the_start() {
        use crate::env::objects::{BACKGROUND, SIDE};
        let empty = vec![BACKGROUND; SIDE * SIDE];
        let mut ball = empty.clone();
        ball[40 * SIDE + 30] = 236;
        let taken = Taken {
            action: 0,
            reward: 0.0,
            terminal: false,
        };
        let mut r = Replay::new(8, SIDE, 4);
        r.push_start(&empty);
        r.push_step(taken, &empty);
        let at = |frames, since_reset| {
            Some(Absence {
                frames,
                since_reset,
            })
        };
        assert_eq!(r.absence(0), at(1, true));
        assert_eq!(r.absence(1), at(2, true));
        r.push_step(taken, &ball);
        assert_eq!(r.absence(2), at(0, false));
        for _ in 0..3 {
            r.push_step(taken, &empty);
        }
        assert_eq!(r.absence(5), at(3, false));
        // Overwrite the ball: the count reaches the oldest frame and cannot go on.
        for _ in 0..5 {
            r.push_step(taken, &empty);
        }
        assert_eq!(r.absence(10), None);
    }

    /// Around events: every sequence of a fraction-1 draw holds an event, each spot of
    /// the sequence taken; fraction 0 (or no events) is the uniform draw, RNG stream and all.
    #[test]
    fn sequences_drawn_around_events_hold_one_at_every_place() {
        let mut r = Replay::new(256, 2, 4);
        r.push_start(&frame(0));
        for v in 1..200u8 {
            step(&mut r, v, 0.0, false);
        }
        let events = [60u64, 150];
        let mut rng = rand_pcg::Pcg64::seed_from_u64(4);
        let ts = r
            .sample_around(&mut rng, 400, 5, &[(&events, 1.0)])
            .unwrap();
        let mut places = [0usize; 5];
        for &t in &ts {
            let e = events.iter().find(|&&e| (t..t + 5).contains(&e));
            let e = e.unwrap_or_else(|| panic!("sequence at {t} holds no event"));
            places[(e - t) as usize] += 1;
        }
        assert!(places.iter().all(|&p| p > 40), "{places:?}");
        let (mut a, mut b) = (
            rand_pcg::Pcg64::seed_from_u64(5),
            rand_pcg::Pcg64::seed_from_u64(5),
        );
        assert_eq!(
            r.sample_around(&mut a, 50, 5, &[(&events, 0.0)]),
            r.sample(&mut b, 50, 5, 0.0)
        );
        assert_eq!(
            r.sample_around(&mut a, 50, 5, &[(&[], 0.5)]),
            r.sample(&mut b, 50, 5, 0.0)
        );
        // Two groups at 0.25 and 0.5: each draws its share of the sequences.
        let others = [100u64];
        let ts = r
            .sample_around(&mut rng, 2000, 5, &[(&events, 0.25), (&others, 0.5)])
            .unwrap();
        let near = |e: &[u64]| {
            ts.iter()
                .filter(|&&t| e.iter().any(|&e| (t..t + 5).contains(&e)))
                .count()
        };
        let (first, second) = (near(&events) as f64 / 2000.0, near(&others) as f64 / 2000.0);
        // Uniform draws land near an event about 5 in 196 times.
        assert!(
            (first - 0.25).abs() < 0.05 && (second - 0.5).abs() < 0.05,
            "{first} {second}"
        );
    }

    #[test]
    fn n_step_returns_stop_at_terminals_truncations_and_the_newest_frame() {
        let mut r = Replay::new(64, 2, 4);
        r.push_start(&frame(1)); // t = 0
        step(&mut r, 2, 0.0, false); // taken at 0
        step(&mut r, 3, 2.0, false); // at 1: clipped to +1
        step(&mut r, 4, 0.0, false); // at 2
        step(&mut r, 5, -1.0, true); // at 3: terminal
        r.push_start(&frame(10)); // t = 5
        step(&mut r, 11, 1.0, false); // at 5; frame 6 ends a truncated episode
        r.push_start(&frame(20)); // t = 7
        step(&mut r, 21, 0.0, false); // at 7
        step(&mut r, 22, 1.0, false); // at 8; frame 9 is the newest
        let g = 0.5;
        // n = 1 is the one-step target: r_t, bootstrap from t + 1.
        assert_eq!(r.n_step_return(1, 1, g), (1.0, 1, false));
        // Three steps within the episode.
        assert_eq!(r.n_step_return(0, 3, g), (0.0 + 0.5 * 1.0 + 0.0, 3, false));
        // Stops at the terminal step, with no bootstrap.
        assert_eq!(r.n_step_return(1, 5, g), (1.0 - 0.25, 3, true)); // +1, 0, γ²·(−1)
                                                                     // Stops at the end of a truncated episode (its last frame has no transition).
        assert_eq!(r.n_step_return(5, 3, g), (1.0, 1, false));
        // Stops at the newest frame.
        assert_eq!(r.n_step_return(7, 3, g), (0.5, 2, false));
    }

    #[test]
    fn stacks_pad_at_episode_starts_and_respect_boundaries() {
        let mut r = Replay::new(32, 2, 4);
        r.push_start(&frame(1));
        step(&mut r, 2, 0.0, false);
        step(&mut r, 3, 1.0, true);
        r.push_start(&frame(10));
        step(&mut r, 11, 0.0, false);
        let mut s = Vec::new();
        assert!(r.write_stack(1, &mut s));
        assert_eq!(s.chunks(4).map(|c| c[0]).collect::<Vec<_>>(), [1, 1, 1, 2]);
        s.clear();
        // The stack of the second episode's second frame never reaches into the first.
        assert!(r.write_stack(4, &mut s));
        assert_eq!(
            s.chunks(4).map(|c| c[0]).collect::<Vec<_>>(),
            [10, 10, 10, 11]
        );
        // Transitions: 0 → 1 → 2 (terminal); frame 2 has none; 3 → 4.
        assert!(r.valid_sequence(0, 2));
        assert!(!r.valid_sequence(0, 3), "crosses the episode end");
        assert!(r.valid_sequence(1, 1), "a terminal last transition is fine");
        assert!(
            !r.valid_sequence(2, 1),
            "the final frame of an episode has no transition"
        );
        assert!(r.valid_sequence(3, 1));
        assert!(
            !r.valid_sequence(4, 1),
            "the newest frame has no transition yet"
        );
    }

    #[test]
    fn overwritten_frames_are_never_sampled() {
        let mut r = Replay::new(8, 2, 4);
        r.push_start(&frame(0));
        for v in 1..30 {
            step(&mut r, v, if v % 5 == 0 { 1.0 } else { 0.0 }, false);
        }
        let mut rng = rand_pcg::Pcg64::seed_from_u64(0);
        let ts = r.sample(&mut rng, 200, 1, 0.5).unwrap();
        for t in ts {
            assert!(t >= 30 - 8 + 3, "t = {t} reaches overwritten frames");
            let mut s = Vec::new();
            assert!(r.write_stack(t, &mut s));
            assert_eq!(
                s.chunks(4).map(|c| c[0] as u64).collect::<Vec<_>>(),
                [t - 3, t - 2, t - 1, t]
            );
        }
    }

    #[test]
    fn nonzero_rewards_are_oversampled() {
        let mut r = Replay::new(1000, 2, 4);
        r.push_start(&frame(0));
        for v in 1..=900u32 {
            step(
                &mut r,
                (v % 250) as u8,
                if v % 100 == 0 { -1.0 } else { 0.0 },
                false,
            );
        }
        let mut rng = rand_pcg::Pcg64::seed_from_u64(3);
        let ts = r.sample(&mut rng, 1000, 1, 0.5).unwrap();
        let share = ts
            .iter()
            .filter(|&&t| r.taken(t).unwrap().reward != 0.0)
            .count() as f64
            / 1000.0;
        assert!(
            (0.4..0.6).contains(&share),
            "nonzero share {share}, natural rate 1%"
        );
    }

    /// The shift turns the oversampled class frequencies back into the buffer's: a
    /// minibatch's empirical class shares times exp(−shift), renormalised, are the buffer's;
    /// with successors, a quarter of the batch is the transition right after a reward.
    #[test]
    fn sampling_log_ratio_undoes_the_oversampling() {
        let mut r = Replay::new(1000, 2, 4);
        r.push_start(&frame(0));
        for v in 1..=900u32 {
            let reward = if v % 100 == 0 { -1.0 } else { 0.0 };
            step(&mut r, (v % 250) as u8, reward, false);
        }
        let rewarded = |t: u64| r.taken(t).is_some_and(|x| x.reward != 0.0);
        for successors in [false, true] {
            let shift = r.sampling_log_ratio(0.5, successors);
            let mut rng = rand_pcg::Pcg64::seed_from_u64(5);
            let ts = r.sample_rewards(&mut rng, 20_000, 0.5, successors).unwrap();
            let share = |f: &dyn Fn(u64) -> bool| {
                ts.iter().filter(|&&t| f(t)).count() as f64 / ts.len() as f64
            };
            let p_neg = share(&|t| rewarded(t));
            let after = share(&|t| t > 0 && rewarded(t - 1));
            let want_after = if successors { 0.25 } else { 0.005 };
            assert!(
                (after - want_after).abs() < 0.02,
                "successors {successors}: {after} of the batch follows a reward"
            );
            let a = p_neg * (-shift[0] as f64).exp();
            let b = (1.0 - p_neg) * (-shift[1] as f64).exp();
            let corrected = a / (a + b);
            assert!(
                (corrected - 9.0 / 900.0).abs() < 0.003,
                "successors {successors}: corrected nonzero share {corrected}, buffer 1%, \
                 sampled {p_neg}"
            );
            assert_eq!(shift[2], 0.0, "no +1 rewards stored");
        }
        assert_eq!(
            Replay::new(1000, 2, 4).sampling_log_ratio(0.5, true),
            [0.0; 3]
        );
    }

    #[test]
    fn compact_form_roundtrips_and_compresses() {
        let mut r = Replay::new(64, 84, 4);
        r.push_start(&vec![87; 84 * 84]);
        for v in 0..40u8 {
            let mut f = vec![87u8; 84 * 84];
            f[v as usize * 10] = 200;
            r.push_step(
                Taken {
                    action: v % 6,
                    reward: 0.0,
                    terminal: false,
                },
                &f,
            );
        }
        let bytes = r.to_bytes();
        assert!(
            bytes.len() * 20 < r.memory_bytes(),
            "{} bytes for {}",
            bytes.len(),
            r.memory_bytes()
        );
        let back = Replay::from_bytes(&bytes).unwrap();
        assert_eq!(back.pixels, r.pixels);
        assert_eq!(back.next, r.next);
        assert!(Replay::from_bytes(&bytes[..bytes.len() / 2]).is_err());
    }
}

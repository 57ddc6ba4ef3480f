//! The real Atari env with Gymnasium's semantics made explicit: ale-py's `AtariEnv`
//! at frameskip 1 wrapped in `AtariPreprocessing` (frame skip with max-pool of the last
//! two frames, noop starts, grayscale, area resize) and `FrameStackObservation`
//! (padding with the reset frame), with sticky actions done here per emulator frame
//! with our own seeded RNG, exactly where ALE does them.

use super::ale::{Ale, GrayScreens, Ram, ACTION_NAMES, RAM_BYTES, SCREEN_HEIGHT, SCREEN_WIDTH};
use super::objects::{Absence, SIDE};
use super::resize::{AreaResize, RowCachedResize};
use super::rom::Rom;
use gats_schemas::{EnvOptions, StepInfo};
use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64;

const RAW: usize = SCREEN_HEIGHT * SCREEN_WIDTH;
/// ALE's id of NOOP.
const NOOP: i32 = 0;

/// Why an env call was refused. The env is unchanged after any of these.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum EnvError {
    /// An option is out of range.
    #[error("invalid option: {0}")]
    InvalidOption(String),
    /// The action is outside the action space.
    #[error("action {action} is not in Discrete({n})")]
    InvalidAction {
        /// The action asked for.
        action: i64,
        /// Size of the action space.
        n: usize,
    },
    /// Step before the first reset or after the episode ended.
    #[error("{0}; call reset first")]
    NeedsReset(&'static str),
}

/// Checks options before any emulator is made.
pub fn validate_options(o: &EnvOptions) -> Result<(), EnvError> {
    let bad = |m: String| Err(EnvError::InvalidOption(m));
    if !(0.0..=1.0).contains(&o.repeat_action_probability) {
        return bad(format!(
            "repeat_action_probability must be in [0, 1], got {}",
            o.repeat_action_probability
        ));
    }
    if !(1..=64).contains(&o.frameskip) {
        return bad(format!("frameskip must be in 1..=64, got {}", o.frameskip));
    }
    if o.noop_max > 10_000 {
        return bad(format!(
            "noop_max must be at most 10000, got {}",
            o.noop_max
        ));
    }
    if !(1..=SCREEN_WIDTH as u32).contains(&o.screen_size) {
        return bad(format!(
            "screen_size must be in 1..={SCREEN_WIDTH} (area resize downscales), got {}",
            o.screen_size
        ));
    }
    if !(1..=64).contains(&o.stack_size) {
        return bad(format!(
            "stack_size must be in 1..=64, got {}",
            o.stack_size
        ));
    }
    if o.max_episode_steps == Some(0) {
        return bad("max_episode_steps must be at least 1".into());
    }
    if o.max_num_frames_per_episode == Some(0) {
        return bad("max_num_frames_per_episode must be at least 1 (omit it for no limit)".into());
    }
    Ok(())
}

#[derive(serde::Serialize, serde::Deserialize)]
struct SavedEnv {
    snapshot: EnvSnapshot,
    rng: Pcg64,
    seeded: bool,
}

/// Emulator states travel as ALE's own encoding.
mod ale_bytes {
    use super::super::ale::AleState;
    use serde::{Deserialize, Deserializer, Serializer};
    use std::sync::Arc;

    pub fn serialize<S: Serializer>(state: &Arc<AleState>, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_bytes(&state.encode())
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Arc<AleState>, D::Error> {
        let bytes = serde_bytes::ByteBuf::deserialize(d)?;
        Ok(Arc::new(AleState::decode(&bytes)))
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
enum Phase {
    NeverReset,
    Running,
    Ended,
}

/// Result of one agent step.
#[derive(Debug, Clone, PartialEq)]
pub struct Step {
    /// Sum of rewards over the skipped frames.
    pub reward: f64,
    /// The game reached a terminal state.
    pub terminated: bool,
    /// A step or frame limit cut the episode.
    pub truncated: bool,
}

/// Everything needed to put an env back exactly where it was: emulator state, frame
/// buffers, stack, sticky-action memory, episode counters. Cheap to clone (the
/// emulator state is shared). Does not include the RNG: restoring a snapshot replays
/// the same frames only under the same draws (or with sticky actions off).
#[derive(Clone, serde::Serialize, serde::Deserialize)]
pub struct EnvSnapshot {
    #[serde(with = "ale_bytes")]
    ale: std::sync::Arc<super::ale::AleState>,
    buf: [Vec<u8>; 2],
    stack: Vec<Vec<u8>>,
    head: usize,
    last_action: i32,
    phase: Phase,
    elapsed_steps: u64,
    episode_return: f64,
    #[serde(default)]
    absence: Option<Absence>,
}

impl EnvSnapshot {
    /// The observation at this snapshot, oldest frame first.
    pub fn observation(&self) -> Vec<u8> {
        let k = self.stack.len();
        (0..k)
            .flat_map(|i| self.stack[(self.head + i) % k].iter().copied())
            .collect()
    }
}

/// One real Atari environment.
pub struct AtariEnv {
    ale: Ale,
    options: EnvOptions,
    /// ALE ids of the action space, indexed by agent action.
    actions: Vec<i32>,
    rng: Pcg64,
    seeded: bool,
    resize: RowCachedResize,
    gray: GrayScreens,
    /// AtariPreprocessing's `obs_buffer[0]` and `[1]`.
    buf: [Vec<u8>; 2],
    /// The RAM at the frames of `buf` (not in snapshots: only for detector checks).
    rams: [Ram; 2],
    /// Ring of the last `stack_size` processed frames; `head` is the oldest.
    stack: Vec<Vec<u8>>,
    head: usize,
    /// The ALE action applied on the last frame (what sticky actions repeat).
    last_action: i32,
    phase: Phase,
    elapsed_steps: u64,
    episode_return: f64,
    /// How long the ball has been gone (84×84 frames only: the detector's size).
    absence: Option<Absence>,
}

impl AtariEnv {
    /// Makes an env; it must be reset before stepping.
    pub fn new(rom: &Rom, options: EnvOptions) -> Result<AtariEnv, EnvError> {
        validate_options(&options)?;
        let mut ale = Ale::new(rom, 0);
        let actions = if options.full_action_space {
            ale.legal_actions()
        } else {
            ale.minimal_actions()
        };
        let s = options.screen_size as usize;
        Ok(AtariEnv {
            ale,
            actions,
            rng: Pcg64::seed_from_u64(0),
            seeded: false,
            resize: RowCachedResize::new(AreaResize::new(SCREEN_HEIGHT, SCREEN_WIDTH, s, s)),
            gray: GrayScreens::default(),
            buf: [vec![0; RAW], vec![0; RAW]],
            rams: [[0; RAM_BYTES]; 2],
            stack: vec![vec![0; s * s]; options.stack_size as usize],
            head: 0,
            last_action: NOOP,
            phase: Phase::NeverReset,
            elapsed_steps: 0,
            episode_return: 0.0,
            absence: None,
            options,
        })
    }

    /// The options in force.
    pub fn options(&self) -> &EnvOptions {
        &self.options
    }

    /// Number of actions.
    pub fn num_actions(&self) -> usize {
        self.actions.len()
    }

    /// ALE names of the actions, indexed by agent action.
    pub fn action_meanings(&self) -> Vec<String> {
        self.actions
            .iter()
            .map(|&a| ACTION_NAMES[a as usize].to_string())
            .collect()
    }

    /// Observation shape `[stack, size, size]`.
    pub fn observation_shape(&self) -> [u32; 3] {
        [
            self.options.stack_size,
            self.options.screen_size,
            self.options.screen_size,
        ]
    }

    /// Starts an episode. `Some(seed)` reseeds the RNG and puts the emulator back to the
    /// state the ROM loads into, as ale-py's reload does (bit for bit: ALE's seed
    /// moves nothing in Pong, see [`Ale::reload`]); `None` continues the RNG stream
    /// (seeding from entropy the first time).
    pub fn reset(&mut self, seed: Option<u64>) {
        let seed = match (seed, self.seeded) {
            (Some(s), _) => Some(s),
            (None, false) => Some(rand::random()),
            (None, true) => None,
        };
        if let Some(s) = seed {
            self.rng = Pcg64::seed_from_u64(s);
            self.ale.reload();
            self.seeded = true;
        }
        self.ale.reset_game();
        self.last_action = NOOP;
        let noops = if self.options.noop_max > 0 {
            self.rng.gen_range(1..=self.options.noop_max)
        } else {
            0
        };
        for _ in 0..noops {
            self.frame(NOOP);
            if self.ale.game_over() || self.frame_limit_hit() {
                self.ale.reset_game();
                self.last_action = NOOP;
            }
        }
        let [b0, b1] = &mut self.buf;
        self.gray.fetch(&mut self.ale, b0);
        b1.fill(0);
        let frame = self.pooled_frame();
        for f in &mut self.stack {
            f.copy_from_slice(&frame);
        }
        self.head = 0;
        self.phase = Phase::Running;
        self.elapsed_steps = 0;
        self.episode_return = 0.0;
        self.absence = (frame.len() == SIDE * SIDE).then(|| Absence::at_reset(&frame));
    }

    /// One agent step: `frameskip` emulator frames of `action`.
    pub fn step(&mut self, action: i64) -> Result<Step, EnvError> {
        match self.phase {
            Phase::NeverReset => return Err(EnvError::NeedsReset("the env was never reset")),
            Phase::Ended => return Err(EnvError::NeedsReset("the episode has ended")),
            Phase::Running => {}
        }
        let n = self.actions.len();
        let ale_action = usize::try_from(action)
            .ok()
            .and_then(|a| self.actions.get(a).copied())
            .ok_or(EnvError::InvalidAction { action, n })?;
        let fs = self.options.frameskip as usize;
        let (mut reward, mut terminated, mut truncated) = (0.0, false, false);
        for t in 0..fs {
            reward += self.frame(ale_action) as f64;
            terminated = self.ale.game_over();
            truncated = self.frame_limit_hit();
            if terminated || truncated {
                break;
            }
            if fs >= 2 && t == fs - 2 {
                self.gray.fetch(&mut self.ale, &mut self.buf[1]);
                self.rams[1] = self.ale.ram();
            } else if t == fs - 1 {
                self.gray.fetch(&mut self.ale, &mut self.buf[0]);
                self.rams[0] = self.ale.ram();
            }
        }
        let frame = self.pooled_frame();
        self.stack[self.head].copy_from_slice(&frame);
        self.head = (self.head + 1) % self.stack.len();
        self.absence = self.absence.map(|a| a.then(&frame));
        self.elapsed_steps += 1;
        self.episode_return += reward;
        if self
            .options
            .max_episode_steps
            .is_some_and(|m| self.elapsed_steps >= m)
        {
            truncated = true;
        }
        if terminated || truncated {
            self.phase = Phase::Ended;
        }
        Ok(Step {
            reward,
            terminated,
            truncated,
        })
    }

    /// The current observation, oldest frame first, into `out` (`stack·size²` bytes).
    pub fn write_observation(&self, out: &mut Vec<u8>) {
        out.clear();
        let k = self.stack.len();
        for i in 0..k {
            out.extend_from_slice(&self.stack[(self.head + i) % k]);
        }
    }

    /// The current observation as a new vector.
    pub fn observation(&self) -> Vec<u8> {
        let mut v = Vec::new();
        self.write_observation(&mut v);
        v
    }

    /// The RGB screen of the last emulator frame, 210×160×3.
    pub fn render_rgb(&mut self) -> Vec<u8> {
        let mut v = vec![0; RAW * 3];
        self.ale.screen_rgb(&mut v);
        v
    }

    /// The info dict.
    pub fn info(&mut self) -> StepInfo {
        StepInfo {
            lives: self.ale.lives() as i64,
            episode_frame_number: self.ale.episode_frame_number(),
            frame_number: self.ale.frame_number(),
            elapsed_steps: self.elapsed_steps,
            episode_return: self.episode_return,
            ..Default::default()
        }
    }

    /// The console RAM at the two emulator frames max-pooled into the newest frame of the
    /// last step, older first: ground truth for object detectors.
    pub fn pooled_rams(&self) -> [Ram; 2] {
        [self.rams[1], self.rams[0]]
    }

    /// Saves the env's state (≈ 3 µs for the emulator plus the frame buffers).
    pub fn snapshot(&mut self) -> EnvSnapshot {
        EnvSnapshot {
            ale: std::sync::Arc::new(self.ale.clone_state()),
            buf: self.buf.clone(),
            stack: self.stack.clone(),
            head: self.head,
            last_action: self.last_action,
            phase: self.phase,
            elapsed_steps: self.elapsed_steps,
            episode_return: self.episode_return,
            absence: self.absence,
        }
    }

    /// Puts the env back to a snapshot taken from an env of the same options.
    pub fn restore(&mut self, s: &EnvSnapshot) {
        self.ale.restore_state(&s.ale);
        self.buf.clone_from(&s.buf);
        self.stack.clone_from(&s.stack);
        self.head = s.head;
        self.last_action = s.last_action;
        self.phase = s.phase;
        self.elapsed_steps = s.elapsed_steps;
        self.episode_return = s.episode_return;
        self.absence = s.absence;
    }

    /// The whole env state, RNG included, as bytes (for training checkpoints): a
    /// restored env continues exactly as this one would.
    pub fn save_state(&mut self) -> Vec<u8> {
        let saved = SavedEnv {
            snapshot: self.snapshot(),
            rng: self.rng.clone(),
            seeded: self.seeded,
        };
        rmp_serde::to_vec(&saved).expect("env state serialises")
    }

    /// Restores [`AtariEnv::save_state`] into an env made with the same options.
    pub fn load_state(&mut self, bytes: &[u8]) -> Result<(), String> {
        let s: SavedEnv = rmp_serde::from_slice(bytes).map_err(|e| format!("env state: {e}"))?;
        let snap = &s.snapshot;
        if snap.stack.len() != self.stack.len() || snap.buf.iter().any(|b| b.len() != RAW) {
            return Err("env state does not match these options".into());
        }
        self.restore(snap);
        self.rng = s.rng;
        self.seeded = s.seeded;
        Ok(())
    }

    /// The newest processed frame (`size²` bytes).
    pub fn newest_frame(&self) -> &[u8] {
        let k = self.stack.len();
        &self.stack[(self.head + k - 1) % k]
    }

    /// How long the ball has been gone from the frames since the reset (84×84 frames
    /// only; `None` before the first reset).
    pub fn ball_absence(&self) -> Option<Absence> {
        self.absence
    }

    /// Whether the env has been reset at least once (its frames mean something).
    pub fn was_reset(&self) -> bool {
        self.phase != Phase::NeverReset
    }

    /// Whether the episode has ended (terminated or truncated).
    pub fn episode_ended(&self) -> bool {
        self.phase == Phase::Ended
    }

    /// One emulator frame with sticky actions: with probability p the previous
    /// action is repeated (drawn every frame, as ALE does).
    fn frame(&mut self, action: i32) -> i32 {
        if self.rng.gen::<f64>() >= self.options.repeat_action_probability {
            self.last_action = action;
        }
        self.ale.act(self.last_action)
    }

    fn frame_limit_hit(&mut self) -> bool {
        self.options
            .max_num_frames_per_episode
            .is_some_and(|m| self.ale.episode_frame_number() >= m)
    }

    /// AtariPreprocessing's `_get_obs`: max-pool in place into buffer 0, then resize.
    fn pooled_frame(&mut self) -> Vec<u8> {
        if self.options.frameskip > 1 {
            let [b0, b1] = &mut self.buf;
            for (a, b) in b0.iter_mut().zip(b1.iter()) {
                *a = (*a).max(*b);
            }
        }
        let s = self.options.screen_size as usize;
        let mut out = vec![0; s * s];
        self.resize.apply(&self.buf[0], &mut out);
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rom() -> Rom {
        Rom::locate(None).expect("these tests need the ROM: run scripts/setup")
    }

    fn opts(sticky: f64, noop_max: u32) -> EnvOptions {
        EnvOptions {
            repeat_action_probability: sticky,
            noop_max,
            ..EnvOptions::default()
        }
    }

    fn run(env: &mut AtariEnv, seed: u64, actions: &[i64]) -> Vec<(Vec<u8>, f64, bool)> {
        env.reset(Some(seed));
        let mut out = vec![(env.observation(), 0.0, false)];
        for &a in actions {
            let s = env.step(a).unwrap();
            out.push((env.observation(), s.reward, s.terminated));
            if s.terminated || s.truncated {
                break;
            }
        }
        out
    }

    #[test]
    fn same_seed_same_episode_with_sticky_actions_and_noops() {
        let actions: Vec<i64> = (0..300).map(|i| (i * 7 % 6) as i64).collect();
        let mut a = AtariEnv::new(&rom(), opts(0.25, 30)).unwrap();
        let mut b = AtariEnv::new(&rom(), opts(0.25, 30)).unwrap();
        let ra = run(&mut a, 11, &actions);
        assert_eq!(ra, run(&mut b, 11, &actions));
        // A reseeded reset of the same env replays the episode too.
        assert_eq!(ra, run(&mut a, 11, &actions));
        // Another seed changes sticky draws and noop count, hence the frames.
        assert_ne!(ra, run(&mut b, 12, &actions));
    }

    #[test]
    fn sticky_probability_one_repeats_noop_forever() {
        // With p = 1 every frame repeats the previous action, which is NOOP after reset:
        // the run equals one where the agent only ever sends NOOP.
        let mut sticky = AtariEnv::new(&rom(), opts(1.0, 0)).unwrap();
        let mut noop = AtariEnv::new(&rom(), opts(0.0, 0)).unwrap();
        let moving: Vec<i64> = (0..100).map(|i| 2 + (i / 10 % 2)).collect();
        assert_eq!(run(&mut sticky, 3, &moving), run(&mut noop, 3, &[0; 100]));
        // Whereas without stickiness the paddle moves and the frames differ.
        assert_ne!(run(&mut noop, 3, &moving), run(&mut sticky, 3, &[0; 100]));
    }

    #[test]
    fn observation_is_a_stack_padded_with_the_reset_frame() {
        let mut env = AtariEnv::new(&rom(), opts(0.0, 0)).unwrap();
        env.reset(Some(0));
        let obs = env.observation();
        assert_eq!(obs.len(), 4 * 84 * 84);
        let f = 84 * 84;
        assert!((1..4).all(|i| obs[i * f..(i + 1) * f] == obs[..f]));
        let first = obs[..f].to_vec();
        for _ in 0..3 {
            env.step(2).unwrap();
        }
        let after = env.observation();
        // Oldest first: slot 0 still the reset frame, slots shift as steps arrive.
        assert_eq!(after[..f], first[..]);
        env.step(2).unwrap();
        assert_eq!(env.observation()[..3 * f], after[f..]);
    }

    #[test]
    fn stepping_refuses_bad_actions_and_needs_reset() {
        let mut env = AtariEnv::new(
            &rom(),
            EnvOptions {
                max_episode_steps: Some(2),
                ..opts(0.0, 0)
            },
        )
        .unwrap();
        assert!(matches!(env.step(0), Err(EnvError::NeedsReset(_))));
        env.reset(Some(1));
        assert_eq!(
            env.step(6),
            Err(EnvError::InvalidAction { action: 6, n: 6 })
        );
        assert_eq!(
            env.step(-1),
            Err(EnvError::InvalidAction { action: -1, n: 6 })
        );
        assert!(!env.step(0).unwrap().truncated);
        assert!(env.step(0).unwrap().truncated);
        assert!(matches!(env.step(0), Err(EnvError::NeedsReset(_))));
        env.reset(None);
        assert!(env.step(5).is_ok());
    }

    #[test]
    fn saved_state_continues_exactly() {
        let actions: Vec<i64> = (0..200).map(|i| (i * 5 % 6) as i64).collect();
        let mut a = AtariEnv::new(&rom(), opts(0.25, 30)).unwrap();
        a.reset(Some(9));
        for &x in &actions[..50] {
            a.step(x).unwrap();
        }
        let saved = a.save_state();
        let mut b = AtariEnv::new(&rom(), opts(0.25, 30)).unwrap();
        b.load_state(&saved).unwrap();
        for &x in &actions[50..] {
            assert_eq!(a.step(x).unwrap(), b.step(x).unwrap());
            assert_eq!(a.observation(), b.observation());
        }
        assert!(b.load_state(&saved[..10]).is_err());
    }

    #[test]
    fn full_action_space_has_18_named_actions() {
        let env = AtariEnv::new(
            &rom(),
            EnvOptions {
                full_action_space: true,
                ..EnvOptions::default()
            },
        )
        .unwrap();
        assert_eq!(env.num_actions(), 18);
        let minimal = AtariEnv::new(&rom(), EnvOptions::default()).unwrap();
        assert_eq!(
            minimal.action_meanings(),
            ["NOOP", "FIRE", "RIGHT", "LEFT", "RIGHTFIRE", "LEFTFIRE"]
        );
    }

    #[test]
    fn out_of_range_options_are_refused() {
        for o in [
            EnvOptions {
                frameskip: 0,
                ..EnvOptions::default()
            },
            EnvOptions {
                repeat_action_probability: 1.5,
                ..EnvOptions::default()
            },
            EnvOptions {
                screen_size: 161,
                ..EnvOptions::default()
            },
            EnvOptions {
                stack_size: 0,
                ..EnvOptions::default()
            },
        ] {
            assert!(
                matches!(validate_options(&o), Err(EnvError::InvalidOption(_))),
                "{o:?}"
            );
        }
    }
}

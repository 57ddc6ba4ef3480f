//! A safe, owned handle on one ALE 0.6 emulator (ale-sys). ALE's own sticky actions
//! and frame skipping stay off: both are done in Rust (see `atari.rs`) so that they are
//! seeded by us and captured by cloned states.

use super::rom::Rom;
use std::ffi::CString;
use std::sync::{Arc, Condvar, Mutex, Once, Weak};
use std::time::Duration;

/// Raw screen height of the Atari 2600.
pub const SCREEN_HEIGHT: usize = 210;
/// Raw screen width of the Atari 2600.
pub const SCREEN_WIDTH: usize = 160;

/// ALE's names of the 18 actions, indexed by ALE action id.
pub const ACTION_NAMES: [&str; 18] = [
    "NOOP",
    "FIRE",
    "UP",
    "RIGHT",
    "LEFT",
    "DOWN",
    "UPRIGHT",
    "UPLEFT",
    "DOWNRIGHT",
    "DOWNLEFT",
    "UPFIRE",
    "RIGHTFIRE",
    "LEFTFIRE",
    "DOWNFIRE",
    "UPRIGHTFIRE",
    "UPLEFTFIRE",
    "DOWNRIGHTFIRE",
    "DOWNLEFTFIRE",
];

static QUIET: Once = Once::new();

/// Grayscale screens exactly as [`Ale::screen_grayscale`] makes them, but made row by
/// row from the raw palette indices, and only for the rows whose indices differ from the
/// last screen this converter made (in Pong, between two frames, the ball's and the
/// paddles' rows): ALE converts every pixel of every screen, 7 % of a served real env's
/// CPU. The grey level of each palette index is learnt from ALE's own conversion of the
/// first screen that shows it, so the result is ALE's by construction. Any emulator's
/// screens may be passed in any order (the comparison is by content). 100 KB.
#[derive(Clone)]
pub struct GrayScreens {
    /// Grey level of each palette index; above 255: not yet seen.
    lut: [u16; 256],
    /// The last screen's raw indices and their grey levels.
    raw: Vec<u8>,
    gray: Vec<u8>,
    /// The screen being converted.
    next: Vec<u8>,
    /// Whether `raw` and `gray` hold a screen.
    primed: bool,
}

impl Default for GrayScreens {
    fn default() -> Self {
        let n = SCREEN_HEIGHT * SCREEN_WIDTH;
        GrayScreens {
            lut: [u16::MAX; 256],
            raw: vec![0; n],
            gray: vec![0; n],
            next: vec![0; n],
            primed: false,
        }
    }
}

impl GrayScreens {
    /// The emulator's screen in grayscale into `out` (210×160).
    pub fn fetch(&mut self, ale: &mut Ale, out: &mut [u8]) {
        ale.screen_raw(&mut self.next);
        if !self.convert_changed_rows() {
            // A palette index not seen before: this screen is ALE's conversion, and its
            // grey levels are learnt from it.
            ale.screen_grayscale(&mut self.gray);
            for (&p, &g) in self.next.iter().zip(&self.gray) {
                self.lut[p as usize] = g as u16;
            }
        }
        std::mem::swap(&mut self.raw, &mut self.next);
        self.primed = true;
        out.copy_from_slice(&self.gray);
    }

    /// Converts the rows of `next` that differ from `raw` into `gray`; false (leaving
    /// `gray` part-made) where an index has no grey level yet.
    fn convert_changed_rows(&mut self) -> bool {
        let mut unknown = 0u16;
        for ((next, raw), gray) in self
            .next
            .chunks_exact(SCREEN_WIDTH)
            .zip(self.raw.chunks_exact(SCREEN_WIDTH))
            .zip(self.gray.chunks_exact_mut(SCREEN_WIDTH))
        {
            if self.primed && next == raw {
                continue;
            }
            for (g, &p) in gray.iter_mut().zip(next) {
                let v = self.lut[p as usize];
                unknown |= v & 0xFF00;
                *g = v as u8;
            }
        }
        unknown == 0
    }
}

/// One emulator. Not shared between threads at once (`Send`, not `Sync`).
pub struct Ale {
    ptr: *mut ale_sys::ALEInterface,
    /// The state the ROM loaded into, for [`Ale::reload`].
    loaded: Option<AleState>,
    /// Where the emulator goes back to when dropped, if it has room.
    spares: Option<Arc<Spares>>,
}

/// A loaded emulator not in use.
struct Idle {
    ptr: *mut ale_sys::ALEInterface,
    loaded: AleState,
}

// SAFETY: an idle emulator is owned by the pool alone until it is handed out.
unsafe impl Send for Idle {}

impl Idle {
    /// The emulator in use again, going back to `spares` when dropped.
    fn into_ale(self, spares: Option<Arc<Spares>>) -> Ale {
        Ale {
            ptr: self.ptr,
            loaded: Some(self.loaded),
            spares,
        }
    }
}

/// Loaded emulators kept for reuse ([`Rom::with_spares`]): taking one is a state restore
/// where making one loads the ROM (about 0.1 s under ALE's global lock, so a server made
/// its envs one at a time, ~9 a second, however many clients asked).
pub struct Spares {
    idle: Mutex<Vec<Idle>>,
    taken: Condvar,
    keep: usize,
}

impl std::fmt::Debug for Spares {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Spares {{ keep: {}, idle: {} }}", self.keep, self.len())
    }
}

impl Drop for Spares {
    fn drop(&mut self) {
        // Each goes as an emulator of no pool: deleted.
        for idle in self.lock().drain(..) {
            drop(idle.into_ale(None));
        }
    }
}

impl Spares {
    /// An empty pool that keeps at most `keep` emulators.
    pub fn new(keep: usize) -> Arc<Spares> {
        Arc::new(Spares {
            idle: Mutex::new(Vec::new()),
            taken: Condvar::new(),
            keep,
        })
    }

    /// Emulators ready now.
    pub fn len(&self) -> usize {
        self.lock().len()
    }

    /// None are ready.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, Vec<Idle>> {
        self.idle.lock().unwrap_or_else(|p| p.into_inner())
    }

    fn take(&self) -> Option<Idle> {
        let idle = self.lock().pop();
        self.taken.notify_one();
        idle
    }

    /// Keeps `idle` if the pool has room, else hands it back.
    fn put(&self, idle: Idle) -> Result<(), Idle> {
        let mut kept = self.lock();
        if kept.len() >= self.keep {
            return Err(idle);
        }
        kept.push(idle);
        Ok(())
    }

    /// Keeps the pool full from a background thread, which ends with the pool.
    pub fn fill_in_background(self: &Arc<Self>, rom: Rom) {
        let pool: Weak<Spares> = Arc::downgrade(self);
        let spawned = std::thread::Builder::new()
            .name("ale-spares".into())
            .spawn(move || loop {
                let Some(pool) = pool.upgrade() else { return };
                let short = {
                    let idle = pool.lock();
                    let (idle, _) = pool
                        .taken
                        .wait_timeout_while(idle, Duration::from_millis(500), |v| {
                            v.len() >= pool.keep
                        })
                        .unwrap_or_else(|p| p.into_inner());
                    idle.len() < pool.keep
                };
                if short {
                    // Filled meanwhile by a dropped env: the new one is deleted.
                    if let Err(extra) = pool.put(Ale::loaded(&rom, 0).into_idle()) {
                        drop(extra.into_ale(None));
                    }
                }
            });
        // Without the thread the pool only keeps what dropped envs give back.
        if let Err(e) = spawned {
            tracing::warn!("no thread to load spare emulators: {e}");
        }
    }
}

// SAFETY: an ALEInterface is a self-contained C++ object; it is only ever used through
// `&mut self` (one thread at a time), which is all ALE requires.
unsafe impl Send for Ale {}

/// A saved emulator state (cloneState), restorable into the emulator that made it.
pub struct AleState {
    ptr: *mut ale_sys::ALEState,
}

// SAFETY: the state is plain data owned by this handle.
unsafe impl Send for AleState {}
// SAFETY: after cloneState the state is only read (restoreState takes it by const
// reference, encodeState reads it), so sharing it between threads is sound.
unsafe impl Sync for AleState {}

impl AleState {
    /// Serialises the state (ALE's encodeState), for checkpoints.
    pub fn encode(&self) -> Vec<u8> {
        // SAFETY: the buffer is sized by encodeStateLen.
        unsafe {
            let n = ale_sys::encodeStateLen(self.ptr);
            let mut buf = vec![0u8; n.max(0) as usize];
            ale_sys::encodeState(self.ptr, buf.as_mut_ptr() as *mut std::os::raw::c_char, n);
            buf
        }
    }

    /// Rebuilds a state from [`AleState::encode`]'s bytes.
    pub fn decode(bytes: &[u8]) -> AleState {
        // SAFETY: ALE copies the buffer into a new state object that we own.
        AleState {
            ptr: unsafe {
                ale_sys::decodeState(
                    bytes.as_ptr() as *const std::os::raw::c_char,
                    bytes.len() as i32,
                )
            },
        }
    }
}

impl Drop for AleState {
    fn drop(&mut self) {
        // SAFETY: ptr came from cloneState and is deleted once.
        unsafe { ale_sys::deleteState(self.ptr) }
    }
}

/// ALE 0.6 builds and tears down emulators through shared state (settings, ROM
/// detection, the system registry) that is not thread-safe: concurrent seeded resets (a
/// batched vector reset reloads every ROM at once) corrupted the C++ heap. Creating,
/// loading and deleting emulators is serialised here; stepping distinct emulators stays
/// parallel.
static ALE_GLOBAL: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn global_lock() -> std::sync::MutexGuard<'static, ()> {
    ALE_GLOBAL.lock().unwrap_or_else(|p| p.into_inner())
}

/// Bytes of the Atari 2600's RAM.
pub const RAM_BYTES: usize = 128;

/// A copy of the console RAM.
pub type Ram = [u8; RAM_BYTES];

fn cstr(s: &str) -> CString {
    CString::new(s).expect("ALE keys are static strings without NUL")
}

impl Ale {
    /// Starts an emulator on a checked ROM with ALE's RNG seeded by `seed`: one of the
    /// ROM's spares, reloaded, if it has one ready (the seed moves nothing in Pong, see
    /// [`Ale::reload`]), else a new one.
    pub fn new(rom: &Rom, seed: i32) -> Ale {
        let spares = rom.spares().cloned();
        if let Some(idle) = spares.as_ref().and_then(|s| s.take()) {
            let mut ale = idle.into_ale(spares);
            ale.reload();
            return ale;
        }
        let mut ale = Ale::loaded(rom, seed);
        ale.spares = spares;
        ale
    }

    /// A new emulator with the ROM loaded (never from spares).
    fn loaded(rom: &Rom, seed: i32) -> Ale {
        // SAFETY: setLoggerMode only sets a global; Once makes it race-free.
        QUIET.call_once(|| unsafe { ale_sys::setLoggerMode(2) });
        // SAFETY: ALE_new returns a fresh object, freed in Drop.
        let ptr = {
            let _global = global_lock();
            unsafe { ale_sys::ALE_new() }
        };
        let mut ale = Ale {
            ptr,
            loaded: None,
            spares: None,
        };
        ale.load(rom, seed);
        ale
    }

    /// The emulator as an idle spare (it must have been loaded, and be no spare's).
    fn into_idle(mut self) -> Idle {
        debug_assert!(self.spares.is_none());
        let loaded = self.loaded.take().expect("a loaded emulator");
        let ptr = self.ptr;
        // The emulator lives on in the spare: nothing of it is freed here.
        std::mem::forget(self);
        Idle { ptr, loaded }
    }

    /// Puts the emulator back to the state [`Ale::new`]'s ROM load left it in, in
    /// microseconds where loading again takes 70–200 ms (under the global lock: it
    /// serialised every env creation and seeded reset of a server). Equal bit for bit to
    /// loading the ROM again with any seed, frames, RAM and frame counters alike
    /// (`reload_equals_loading_the_rom_again`): the state holds the whole console, and
    /// ALE's RNG, the one thing it leaves out, drives only sticky actions (off here) and
    /// the RIOT timer at reset, which Pong's frames do not depend on.
    pub fn reload(&mut self) {
        if let Some(state) = &self.loaded {
            // SAFETY: both pointers are valid; ALE copies from the state.
            unsafe { ale_sys::restoreState(self.ptr, state.ptr) }
        }
    }

    /// (Re)loads the ROM with ALE's RNG seeded by `seed`, as ale-py does on a seeded reset.
    fn load(&mut self, rom: &Rom, seed: i32) {
        let global = global_lock();
        let path = cstr(&rom.path().to_string_lossy());
        // SAFETY: valid object and NUL-terminated strings; the ROM was md5-checked, so
        // loadROM cannot hit ALE's abort paths.
        unsafe {
            ale_sys::setInt(self.ptr, cstr("random_seed").as_ptr(), seed);
            ale_sys::setFloat(self.ptr, cstr("repeat_action_probability").as_ptr(), 0.0);
            ale_sys::setInt(self.ptr, cstr("frame_skip").as_ptr(), 1);
            ale_sys::setInt(self.ptr, cstr("max_num_frames_per_episode").as_ptr(), 0);
            ale_sys::loadROM(self.ptr, path.as_ptr());
        }
        drop(global);
        self.loaded = Some(self.clone_state());
    }

    /// Emulates one frame with ALE action id `action`; returns the reward.
    pub fn act(&mut self, action: i32) -> i32 {
        // SAFETY: valid object; action ids come from the legal/minimal sets.
        unsafe { ale_sys::act(self.ptr, action) }
    }

    /// Resets the game (ALE's own reset sequence).
    pub fn reset_game(&mut self) {
        // SAFETY: valid object.
        unsafe { ale_sys::reset_game(self.ptr) }
    }

    /// The game reached a terminal state.
    pub fn game_over(&mut self) -> bool {
        // SAFETY: valid object.
        unsafe { ale_sys::game_over(self.ptr) }
    }

    /// Lives left.
    pub fn lives(&mut self) -> i32 {
        // SAFETY: valid object.
        unsafe { ale_sys::lives(self.ptr) }
    }

    /// Frames since the emulator started.
    pub fn frame_number(&mut self) -> u64 {
        // SAFETY: valid object.
        unsafe { ale_sys::getFrameNumber(self.ptr) as u64 }
    }

    /// Frames since the last reset.
    pub fn episode_frame_number(&mut self) -> u64 {
        // SAFETY: valid object.
        unsafe { ale_sys::getEpisodeFrameNumber(self.ptr) as u64 }
    }

    /// ALE action ids of the game's minimal action set.
    pub fn minimal_actions(&mut self) -> Vec<i32> {
        // SAFETY: the buffer is sized by getMinimalActionSize.
        unsafe {
            let n = ale_sys::getMinimalActionSize(self.ptr) as usize;
            let mut v = vec![0i32; n];
            ale_sys::getMinimalActionSet(self.ptr, v.as_mut_ptr());
            v
        }
    }

    /// ALE action ids of all 18 actions.
    pub fn legal_actions(&mut self) -> Vec<i32> {
        // SAFETY: the buffer is sized by getLegalActionSize.
        unsafe {
            let n = ale_sys::getLegalActionSize(self.ptr) as usize;
            let mut v = vec![0i32; n];
            ale_sys::getLegalActionSet(self.ptr, v.as_mut_ptr());
            v
        }
    }

    /// Writes the grayscale screen (210×160) into `out`.
    pub fn screen_grayscale(&mut self, out: &mut [u8]) {
        assert_eq!(out.len(), SCREEN_HEIGHT * SCREEN_WIDTH);
        // SAFETY: out holds exactly one screen.
        unsafe { ale_sys::getScreenGrayscale(self.ptr, out.as_mut_ptr()) }
    }

    /// Writes the raw screen (210×160 palette indices) into `out`.
    pub fn screen_raw(&mut self, out: &mut [u8]) {
        assert_eq!(out.len(), SCREEN_HEIGHT * SCREEN_WIDTH);
        // SAFETY: out holds exactly one screen of one-byte pixels.
        unsafe { ale_sys::getScreen(self.ptr, out.as_mut_ptr()) }
    }

    /// Writes the RGB screen (210×160×3) into `out`.
    pub fn screen_rgb(&mut self, out: &mut [u8]) {
        assert_eq!(out.len(), SCREEN_HEIGHT * SCREEN_WIDTH * 3);
        // SAFETY: out holds exactly one RGB screen.
        unsafe { ale_sys::getScreenRGB(self.ptr, out.as_mut_ptr()) }
    }

    /// The console's 128 bytes of RAM (game state: Pong keeps its ball and paddles there).
    pub fn ram(&mut self) -> Ram {
        let mut out = [0u8; RAM_BYTES];
        // SAFETY: valid object; the 2600 has 128 bytes of RAM, the size getRAM writes.
        unsafe {
            debug_assert_eq!(ale_sys::getRAMSize(self.ptr), RAM_BYTES as i32);
            ale_sys::getRAM(self.ptr, out.as_mut_ptr());
        }
        out
    }

    /// Saves the emulator state (≈ 3 µs). The screen is not part of it.
    pub fn clone_state(&mut self) -> AleState {
        // SAFETY: valid object; the state is owned by the returned handle.
        AleState {
            ptr: unsafe { ale_sys::cloneState(self.ptr) },
        }
    }

    /// Restores a state made by [`Ale::clone_state`]. The screen stays stale until the next act.
    pub fn restore_state(&mut self, state: &AleState) {
        // SAFETY: both pointers are valid; ALE copies from the state.
        unsafe { ale_sys::restoreState(self.ptr, state.ptr) }
    }
}

impl Drop for Ale {
    fn drop(&mut self) {
        if let (Some(pool), Some(loaded)) = (self.spares.take(), self.loaded.take()) {
            let idle = Idle {
                ptr: self.ptr,
                loaded,
            };
            match pool.put(idle) {
                Ok(()) => return,
                Err(idle) => self.loaded = Some(idle.loaded),
            }
        }
        // The saved state goes before its emulator.
        self.loaded = None;
        let _global = global_lock();
        // SAFETY: ptr came from ALE_new and is freed once.
        unsafe { ale_sys::ALE_del(self.ptr) }
    }
}

#[cfg(test)]
pub(super) mod tests {
    use super::*;

    /// Frames, RAM and both frame counters of `frames` emulator frames from a reset, with
    /// actions from a fixed xorshift stream.
    pub(super) fn play(ale: &mut Ale, frames: usize) -> Vec<(Vec<u8>, Ram, u64, u64)> {
        let actions = ale.minimal_actions();
        ale.reset_game();
        let mut x: u64 = 0x9E37_79B9_7F4A_7C15;
        let mut screen = vec![0u8; SCREEN_HEIGHT * SCREEN_WIDTH];
        (0..frames)
            .map(|_| {
                x ^= x << 13;
                x ^= x >> 7;
                x ^= x << 17;
                ale.act(actions[(x >> 40) as usize % actions.len()]);
                ale.screen_grayscale(&mut screen);
                let counters = (ale.frame_number(), ale.episode_frame_number());
                (screen.clone(), ale.ram(), counters.0, counters.1)
            })
            .collect()
    }

    #[test]
    fn gray_screens_are_ales_own_for_every_screen() {
        // One converter fed every frame of two emulators in turn (different games: one
        // reset often), each fetch against ALE's conversion of the same screen.
        let rom = Rom::locate(None).expect("these tests need the ROM: run scripts/setup");
        let (mut a, mut b) = (Ale::new(&rom, 0), Ale::new(&rom, 1));
        let actions = a.minimal_actions();
        let mut gray = GrayScreens::default();
        let n = SCREEN_HEIGHT * SCREEN_WIDTH;
        let (mut want, mut got) = (vec![0u8; n], vec![0u8; n]);
        let mut x: u64 = 0x2545_F491_4F6C_DD1D;
        let mut changed = 0;
        for t in 0..3000 {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            let ale = if t % 3 == 0 { &mut b } else { &mut a };
            ale.act(actions[(x >> 40) as usize % actions.len()]);
            if t % 700 == 0 {
                ale.reset_game();
            }
            ale.screen_grayscale(&mut want);
            let before = got.clone();
            gray.fetch(ale, &mut got);
            assert!(got == want, "screen {t}");
            changed += usize::from(got != before);
        }
        assert!(changed > 1000, "the screens changed ({changed} of 3000)");
    }

    #[test]
    fn reload_equals_loading_the_rom_again() {
        let rom = Rom::locate(None).expect("these tests need the ROM: run scripts/setup");
        // One emulator played far from its load, then reloaded, against fresh loads
        // seeded differently: every frame of a long episode the same.
        let mut used = Ale::new(&rom, 0);
        play(&mut used, 3000);
        for seed in [0, 1, 42, -7, i32::MAX] {
            let mut fresh = Ale::new(&rom, seed);
            used.reload();
            let (a, b) = (play(&mut used, 4000), play(&mut fresh, 4000));
            let first = a.iter().zip(&b).position(|(x, y)| x != y);
            assert_eq!(first, None, "seed {seed}: first differing frame");
        }
    }
}

#[cfg(test)]
mod spare_tests {
    use super::*;

    #[test]
    fn a_dropped_emulator_is_kept_and_handed_out_again_reloaded() {
        let plain = Rom::locate(None).expect("these tests need the ROM: run scripts/setup");
        // A pool without its filling thread: it holds only what dropped envs give back.
        let spares = Spares::new(1);
        let rom = plain.clone().sharing(spares.clone());
        let mut used = Ale::new(&rom, 0);
        tests::play(&mut used, 3000);
        drop(used);
        assert_eq!(spares.len(), 1, "the dropped emulator was kept");
        let mut spare = Ale::new(&rom, 5);
        assert_eq!(spares.len(), 0, "and handed out again");
        let mut fresh = Ale::new(&plain, 5);
        assert!(tests::play(&mut spare, 2000) == tests::play(&mut fresh, 2000));
        // A full pool deletes what it cannot keep.
        let extra = Ale::new(&rom, 0);
        drop(spare);
        drop(extra);
        assert_eq!(spares.len(), 1);
    }

    #[test]
    fn a_pool_with_spares_fills_itself_up_to_its_size() {
        let rom = Rom::locate(None)
            .expect("these tests need the ROM: run scripts/setup")
            .with_spares(2);
        let spares = rom.spares().unwrap().clone();
        let ready = |n: usize| {
            let deadline = std::time::Instant::now() + Duration::from_secs(60);
            while spares.len() < n && std::time::Instant::now() < deadline {
                std::thread::sleep(Duration::from_millis(20));
            }
            spares.len()
        };
        assert_eq!(ready(2), 2);
        let taken: Vec<Ale> = (0..3).map(|i| Ale::new(&rom, i)).collect();
        // Two came from the pool (and the third was loaded); the thread fills it again.
        assert_eq!(ready(2), 2);
        drop(taken);
        assert_eq!(spares.len(), 2, "never more than its size");
    }
}

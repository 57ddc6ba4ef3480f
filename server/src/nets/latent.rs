//! The GDM's serve latent: the one thing about Pong's next frame that its last four
//! frames do not settle.
//!
//! After a point the ball is gone from the playfield for 17 to 20 frames (its flight off
//! the field varies), and after a reset for 8 to 15 (the no-op start). From the fifth
//! frame of that wait the score's change has left the stack and every stack of the wait
//! looks alike, so to the frames whether the next one shows the ball is a coin (about 1 in
//! 16 on the shipped agent's data). A GDM trained toward L1 learns the
//! median next frame, which has no ball: its dream never serves (`models/pong/README.md`,
//! step 21). A GDM without a sparsity prior hedges with a faint ball instead, and its
//! long dream fills with such leftovers.
//!
//! With the latent, the noise plane of a stack whose frames all show no ball carries one
//! bit as an offset of the whole plane: +1 (the ball comes now) or −1 (not yet), in the
//! plane's units after its scaling by the noise's standard deviation. In training the bit
//! is read from the true next frame (the posterior); in generation it is drawn with the
//! hazard measured on the training data (the prior), from the plane's own first value, so
//! that the noise a seed fixes still fixes the dream. Stacks that show the ball take no
//! offset: the GDM continues what it sees, as it always did.
//!
//! The wait is not memoryless, though, and a stepper that knows how long
//! the ball has been gone ([`Absence`]: dream and paired sessions, eval's rollouts) draws
//! the bit from the **clock** instead, the chance that the ball comes after that many
//! frames, measured on the same data; where only the stack is known (a plan from a
//! client's frames), the flat hazard stays.

use super::{FRAMES, PIX};
pub use crate::env::objects::Absence;
use crate::env::objects::Objects;

/// No frame of the `FRAMES × PIX` stack shows the ball: the next frame's ball is the
/// latent's to say.
pub fn ball_hidden(stack: &[u8]) -> bool {
    matches!(case(stack), Case::Hidden)
}

/// What a stack leaves open about the ball.
enum Case {
    /// No frame shows it: whether it comes.
    Hidden,
    /// Only the newest frame shows it, here: which way it goes.
    Served((f32, f32)),
    /// The frames settle it.
    Seen,
}

fn case(stack: &[u8]) -> Case {
    debug_assert_eq!(stack.len(), FRAMES * PIX);
    let (older, newest) = stack.split_at((FRAMES - 1) * PIX);
    // Only the newest frame's ball needs a position; the older ones, only whether.
    if older.chunks(PIX).any(Objects::shows_ball) {
        return Case::Seen;
    }
    match Objects::detect(newest).ball {
        None => Case::Hidden,
        Some(at) => Case::Served(at),
    }
}

/// The way the ball goes from `from` to `to`: 0 right and down, 1 right and up, 2 left
/// and down, 3 left and up (rows grow downwards).
fn direction(from: (f32, f32), to: (f32, f32)) -> usize {
    2 * (to.0 < from.0) as usize + (to.1 < from.1) as usize
}

/// The plane's offsets (after its scaling) for the four ways a served ball goes.
const DIRECTION_OFFSETS: [f32; 4] = [2.0, 3.0, -2.0, -3.0];

/// The longest wait a [`Clock`] tells apart, in frames; a ball gone longer comes at once.
pub const CLOCK_LEN: usize = 32;

/// The chance that a hidden ball comes in the next frame, by how long it has been gone
/// ([`Absence::frames`]), after a point and after a reset (all 0: no clock).
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize, serde::Deserialize)]
pub struct Clock {
    /// After a point (the ball left the playfield).
    pub after_point: [f32; CLOCK_LEN],
    /// Since a reset, before the first serve.
    pub after_reset: [f32; CLOCK_LEN],
}

impl Clock {
    /// There is a clock.
    pub fn is_on(&self) -> bool {
        self.after_point
            .iter()
            .chain(&self.after_reset)
            .any(|&p| p > 0.0)
    }

    /// The chance that a ball gone as `absence` says comes in the next frame.
    pub fn chance(&self, absence: Absence) -> f32 {
        let table = if absence.since_reset {
            &self.after_reset
        } else {
            &self.after_point
        };
        table.get(absence.frames as usize).copied().unwrap_or(1.0)
    }

    /// Chances in `[0, 1]`.
    pub fn validate(&self) -> Result<(), String> {
        let all = self.after_point.iter().chain(&self.after_reset);
        if all.clone().all(|p| (0.0..=1.0).contains(p)) {
            Ok(())
        } else {
            Err(format!(
                "gdm_serve_clock holds a chance outside [0, 1]: {self:?}"
            ))
        }
    }
}

/// The latent's prior, measured on the training data (all 0: no latent).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Prior {
    /// Chance that a hidden ball comes in the next frame, however long it has been gone.
    pub hazard: f32,
    /// Chances of the four ways a just-served ball goes ([`direction`]'s order); all 0:
    /// the latent does not say.
    pub directions: [f32; 4],
    /// The chance by how long it has been gone, where that is known.
    pub clock: Clock,
}

impl Prior {
    /// There is a latent.
    pub fn is_on(&self) -> bool {
        self.hazard > 0.0
    }

    fn has_directions(&self) -> bool {
        self.directions.iter().sum::<f32>() > 0.0
    }
}

/// The standard normal's CDF (Abramowitz–Stegun 7.1.26 for erfc, error below 1.5e-7).
fn normal_cdf(x: f32) -> f32 {
    let x = x as f64 / std::f64::consts::SQRT_2;
    let t = 1.0 / (1.0 + 0.327_591_1 * x.abs());
    let poly = t
        * (0.254_829_592
            + t * (-0.284_496_736
                + t * (1.421_413_741 + t * (-1.453_152_027 + t * 1.061_405_429))));
    let erfc = poly * (-x * x).exp();
    (if x >= 0.0 {
        1.0 - 0.5 * erfc
    } else {
        0.5 * erfc
    }) as f32
}

/// Adds `v` (after the plane's scaling by `noise_std`) to one noise plane.
fn offset(plane: &mut [f32], v: f32, noise_std: f32) {
    let v = v / noise_std;
    for x in plane {
        *x += v;
    }
}

fn sign(bit: bool) -> f32 {
    if bit {
        1.0
    } else {
        -1.0
    }
}

/// Generation: for each stack of `states` whose ball is hidden, the ball comes with the
/// prior's clock where `absences` says how long it has been gone (one per stack, or
/// none at all), else with its hazard; for each whose ball was just served, it goes each
/// way with the prior's chances. Each draw is made from the stack's noise plane's first
/// value (a standard normal), and the plane carries what was drawn. `noise` holds one
/// `PIX` plane per stack.
pub fn draw(
    states: &[u8],
    absences: &[Option<Absence>],
    noise: &mut [f32],
    prior: &Prior,
    noise_std: f32,
) {
    let stacks = states.chunks(FRAMES * PIX).zip(noise.chunks_mut(PIX));
    for (i, (stack, plane)) in stacks.enumerate() {
        let u = normal_cdf(plane[0]);
        match case(stack) {
            Case::Hidden => {
                let chance = match absences.get(i).copied().flatten() {
                    Some(a) if prior.clock.is_on() => prior.clock.chance(a),
                    _ => prior.hazard,
                };
                offset(plane, sign(u < chance), noise_std)
            }
            Case::Served(_) if prior.has_directions() => {
                let mut below = 0.0;
                let way = (0..4)
                    .find(|&k| {
                        below += prior.directions[k];
                        u < below
                    })
                    .unwrap_or(3);
                offset(plane, DIRECTION_OFFSETS[way], noise_std);
            }
            _ => {}
        }
    }
}

/// Training: for each stack whose ball is hidden, the plane carries whether the true
/// next frame (`next`, one `PIX` frame per stack) shows the ball; for each whose ball was
/// just served (with a prior that has directions), which way the true next frame's ball
/// went.
pub fn observe(states: &[u8], next: &[u8], noise: &mut [f32], prior: &Prior, noise_std: f32) {
    let per_stack = states.chunks(FRAMES * PIX).zip(next.chunks(PIX));
    for ((stack, frame), plane) in per_stack.zip(noise.chunks_mut(PIX)) {
        match (case(stack), Objects::detect(frame).ball) {
            (Case::Hidden, ball) => offset(plane, sign(ball.is_some()), noise_std),
            (Case::Served(from), Some(to)) if prior.has_directions() => {
                offset(plane, DIRECTION_OFFSETS[direction(from, to)], noise_std)
            }
            _ => {}
        }
    }
}

/// What the latent's prior is measured from: one pass over a dataset's transitions
/// ([`Survey::add`]), each stack with its next frame and, where known, how long the ball
/// had been gone.
#[derive(Debug, Clone, Default)]
pub struct Survey {
    /// Stacks with a hidden ball, and those whose next frame shows it.
    hidden: u64,
    comes: u64,
    /// Just-served balls by the way they went ([`direction`]'s order).
    ways: [u64; 4],
    /// Hidden-ball stacks of known absence by its frames (after a point, after a reset),
    /// and those whose next frame shows the ball.
    waits: [[u64; CLOCK_LEN]; 2],
    returns: [[u64; CLOCK_LEN]; 2],
}

impl Survey {
    /// Counts one transition; true where it is a serve (the stack hides the ball, the
    /// next frame shows it).
    pub fn add(&mut self, stack: &[u8], next: &[u8], absence: Option<Absence>) -> bool {
        match case(stack) {
            Case::Hidden => {
                let comes = Objects::shows_ball(next);
                self.hidden += 1;
                self.comes += comes as u64;
                if let Some(a) = absence.filter(|a| (a.frames as usize) < CLOCK_LEN) {
                    let (kind, n) = (a.since_reset as usize, a.frames as usize);
                    self.waits[kind][n] += 1;
                    self.returns[kind][n] += comes as u64;
                }
                comes
            }
            Case::Served(from) => {
                if let Some(to) = Objects::detect(next).ball {
                    self.ways[direction(from, to)] += 1;
                }
                false
            }
            Case::Seen => false,
        }
    }

    /// The share of hidden-ball stacks whose next frame shows it, with their count;
    /// `None` where there are none.
    pub fn hazard(&self) -> Option<(f32, u64)> {
        (self.hidden > 0).then(|| (self.comes as f32 / self.hidden as f32, self.hidden))
    }

    /// The shares of the four ways a just-served ball went, with their count; `None`
    /// where there was no serve.
    pub fn directions(&self) -> Option<([f32; 4], u64)> {
        let n: u64 = self.ways.iter().sum();
        (n > 0).then(|| (self.ways.map(|c| c as f32 / n as f32), n))
    }

    /// The clock: per absence, the share of its waits that ended in the next frame. A
    /// wait longer than any seen ends at once (chance 1); one shorter than any seen never
    /// happens (0). All 0 where no absence was known.
    pub fn clock(&self) -> Clock {
        let table = |kind: usize| {
            let (waits, returns) = (&self.waits[kind], &self.returns[kind]);
            let last = waits.iter().rposition(|&w| w > 0);
            let mut t = [0.0f32; CLOCK_LEN];
            for (n, p) in t.iter_mut().enumerate() {
                *p = match last {
                    Some(l) if n > l => 1.0,
                    Some(_) if waits[n] > 0 => returns[n] as f32 / waits[n] as f32,
                    _ => 0.0,
                };
            }
            t
        };
        if self.waits.iter().flatten().all(|&w| w == 0) {
            return Clock::default();
        }
        Clock {
            after_point: table(0),
            after_reset: table(1),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::env::objects::BACKGROUND;
    use crate::nets::draw_noise;
    use rand::SeedableRng;
    use rand_pcg::Pcg64;

    const SIDE: usize = 84;

    fn prior(hazard: f32) -> Prior {
        Prior {
            hazard,
            ..Prior::default()
        }
    }

    /// A survey of `(stack, next, absence)` transitions.
    fn survey<'a>(
        transitions: impl IntoIterator<Item = (&'a Vec<u8>, &'a Vec<u8>, Option<Absence>)>,
    ) -> Survey {
        let mut s = Survey::default();
        for (stack, next, absence) in transitions {
            s.add(stack, next, absence);
        }
        s
    }

    /// An empty playfield, with a 2×2 ball at `(x, y)` if given.
    fn frame(ball: Option<(usize, usize)>) -> Vec<u8> {
        let mut f = vec![BACKGROUND; PIX];
        if let Some((x, y)) = ball {
            for (r, c) in [(y, x), (y, x + 1), (y + 1, x), (y + 1, x + 1)] {
                f[r * SIDE + c] = 236;
            }
        }
        f
    }

    fn stack(balls: [Option<(usize, usize)>; FRAMES]) -> Vec<u8> {
        balls.iter().flat_map(|&b| frame(b)).collect()
    }

    #[test]
    fn the_ball_is_hidden_only_where_no_frame_of_the_stack_shows_it() {
        assert!(ball_hidden(&stack([None; FRAMES])));
        let mut balls = [None; FRAMES];
        balls[0] = Some((40, 40));
        assert!(!ball_hidden(&stack(balls)), "an old frame's ball counts");
        balls = [None; FRAMES];
        balls[FRAMES - 1] = Some((20, 60));
        assert!(!ball_hidden(&stack(balls)));
    }

    #[test]
    fn the_cdf_matches_known_values() {
        for (x, p) in [
            (0.0, 0.5),
            (1.0, 0.841_344_7),
            (-1.959_964, 0.025),
            (3.0, 0.998_65),
        ] {
            assert!(
                (normal_cdf(x) - p).abs() < 1e-5,
                "Φ({x}) = {}",
                normal_cdf(x)
            );
        }
    }

    #[test]
    fn the_prior_serves_hidden_balls_at_its_hazard_and_leaves_visible_ones_alone() {
        let n = 4000;
        let hidden = stack([None; FRAMES]);
        let shown = stack([Some((40, 40)); FRAMES]);
        let states: Vec<u8> = (0..n)
            .flat_map(|i| if i % 2 == 0 { &hidden } else { &shown }.clone())
            .collect();
        let raw = draw_noise(&mut Pcg64::seed_from_u64(3), n, SIDE);
        let mut noise = raw.clone();
        let std = 0.1;
        draw(&states, &[], &mut noise, &prior(0.25), std);
        let mut comes = 0;
        for i in 0..n {
            let (before, after) = (&raw[i * PIX..(i + 1) * PIX], &noise[i * PIX..(i + 1) * PIX]);
            let shift: Vec<f32> = before.iter().zip(after).map(|(b, a)| a - b).collect();
            if i % 2 == 1 {
                assert!(
                    shift.iter().all(|&d| d == 0.0),
                    "a visible ball takes no offset"
                );
                continue;
            }
            // One offset over the whole plane: ±1 after the scaling by the noise's std.
            let d = shift[0] * std;
            assert!((d.abs() - 1.0).abs() < 1e-4, "offset {d}");
            assert!(shift.iter().all(|&s| (s - shift[0]).abs() < 1e-3));
            comes += (d > 0.0) as usize;
        }
        let rate = comes as f32 / (n / 2) as f32;
        assert!(
            (rate - 0.25).abs() < 0.03,
            "served in {rate} of hidden stacks"
        );
        // The same noise draws the same bits: a seed fixes the dream.
        let mut again = raw.clone();
        draw(&states, &[], &mut again, &prior(0.25), std);
        assert_eq!(again, noise);
    }

    #[test]
    fn training_reads_the_bit_from_the_true_next_frame() {
        let states = [stack([None; FRAMES]), stack([None; FRAMES])].concat();
        let next = [frame(Some((42, 30))), frame(None)].concat();
        let mut noise = vec![0.0; 2 * PIX];
        observe(&states, &next, &mut noise, &prior(0.1), 0.5);
        assert!(
            noise[..PIX].iter().all(|&x| x == 2.0),
            "the ball comes: +1 / 0.5"
        );
        assert!(noise[PIX..].iter().all(|&x| x == -2.0), "not yet: −1 / 0.5");
    }

    #[test]
    fn the_hazard_is_the_share_of_hidden_stacks_followed_by_the_ball() {
        let hidden = stack([None; FRAMES]);
        let shown = stack([Some((30, 30)); FRAMES]);
        let (ball, empty) = (frame(Some((42, 42))), frame(None));
        let pairs = [
            (&hidden, &empty),
            (&hidden, &empty),
            (&hidden, &empty),
            (&hidden, &ball),
            (&shown, &ball),
            (&shown, &empty),
        ];
        let got = survey(pairs.map(|(s, n)| (s, n, None))).hazard();
        assert_eq!(got, Some((0.25, 4)));
        let none = survey([(&shown, &ball, None)]).hazard();
        assert_eq!(none, None);
    }

    #[test]
    fn a_just_served_ball_takes_the_way_it_goes() {
        let served = stack([None, None, None, Some((40, 40))]);
        let seen = stack([None, None, Some((38, 41)), Some((40, 40))]);
        let up_right = frame(Some((42, 38)));
        let with_ways = Prior {
            hazard: 0.1,
            directions: [0.0, 0.0, 1.0, 0.0],
            ..Prior::default()
        };
        // Training: the true next frame's way (right and up: 1, offset 3).
        let states = [served.clone(), seen.clone()].concat();
        let next = [up_right.clone(), up_right.clone()].concat();
        let mut noise = vec![0.0; 2 * PIX];
        observe(&states, &next, &mut noise, &with_ways, 0.5);
        assert!(noise[..PIX].iter().all(|&x| x == 6.0), "3 / 0.5");
        assert!(
            noise[PIX..].iter().all(|&x| x == 0.0),
            "two frames settle the way"
        );
        // Without directions in the prior a served ball takes no offset.
        let mut plain = vec![0.0; 2 * PIX];
        observe(&states, &next, &mut plain, &prior(0.1), 0.5);
        assert!(plain.iter().all(|&x| x == 0.0));
        // Generation: the prior's only way (left and down: 2, offset −2).
        let mut drawn = vec![0.0; 2 * PIX];
        draw(&states, &[], &mut drawn, &with_ways, 0.5);
        assert!(drawn[..PIX].iter().all(|&x| x == -4.0));
        assert!(drawn[PIX..].iter().all(|&x| x == 0.0));
        // Measured: one served stack, gone right and up.
        let pairs = [(&served, &up_right, None), (&seen, &up_right, None)];
        assert_eq!(survey(pairs).directions(), Some(([0.0, 1.0, 0.0, 0.0], 1)));
    }

    fn gone(frames: u16, since_reset: bool) -> Option<Absence> {
        Some(Absence {
            frames,
            since_reset,
        })
    }

    /// The clock is, per absence, the share of its waits that ended: a wait longer than
    /// any seen ends at once, one shorter than any seen never does; resets apart.
    #[test]
    fn the_clock_is_the_share_of_waits_of_each_length_that_ended() {
        let hidden = stack([None; FRAMES]);
        let (ball, empty) = (frame(Some((42, 42))), frame(None));
        let mut rows = Vec::new();
        // After a point: two waits at 17 frames, one ended; one at 18, ended.
        rows.extend([(17, false, &empty), (17, false, &ball), (18, false, &ball)]);
        // After a reset: one wait at 9, not ended.
        rows.push((9, true, &empty));
        let s = survey(rows.iter().map(|&(n, r, next)| (&hidden, next, gone(n, r))));
        let clock = s.clock();
        assert_eq!(clock.chance(gone(17, false).unwrap()), 0.5);
        assert_eq!(clock.chance(gone(18, false).unwrap()), 1.0);
        assert_eq!(
            clock.chance(gone(5, false).unwrap()),
            0.0,
            "never seen so short"
        );
        assert_eq!(
            clock.chance(gone(19, false).unwrap()),
            1.0,
            "longer than any seen"
        );
        assert_eq!(clock.chance(gone(9, true).unwrap()), 0.0);
        assert_eq!(clock.chance(gone(10, true).unwrap()), 1.0);
        assert_eq!(
            clock.chance(gone(500, false).unwrap()),
            1.0,
            "past the table"
        );
        // Unknown absences count toward the flat hazard only.
        let flat = survey([(&hidden, &ball, None)]);
        assert_eq!(flat.clock(), Clock::default());
        assert!(!flat.clock().is_on());
        assert_eq!(flat.hazard(), Some((1.0, 1)));
    }

    /// Where the absence is known the clock decides the bit, whatever the noise; where it
    /// is not, the flat hazard does.
    #[test]
    fn a_known_absence_draws_the_bit_from_the_clock() {
        let mut after_point = [0.0; CLOCK_LEN];
        after_point[20..].fill(1.0);
        let p = Prior {
            hazard: 0.5,
            clock: Clock {
                after_point,
                after_reset: [1.0; CLOCK_LEN],
            },
            ..Prior::default()
        };
        let n = 400;
        let states: Vec<u8> = (0..n).flat_map(|_| stack([None; FRAMES])).collect();
        let raw = draw_noise(&mut Pcg64::seed_from_u64(5), n, SIDE);
        let bits = |absences: &[Option<Absence>]| -> Vec<bool> {
            let mut noise = raw.clone();
            draw(&states, absences, &mut noise, &p, 1.0);
            (0..n).map(|i| noise[i * PIX] > raw[i * PIX]).collect()
        };
        assert!(
            bits(&vec![gone(12, false); n]).iter().all(|&b| !b),
            "too soon"
        );
        assert!(bits(&vec![gone(20, false); n]).iter().all(|&b| b), "due");
        assert!(
            bits(&vec![gone(12, true); n]).iter().all(|&b| b),
            "a reset's clock"
        );
        let unknown = bits(&[]);
        let comes = unknown.iter().filter(|&&b| b).count();
        assert!(
            (150..250).contains(&comes),
            "flat hazard 0.5: {comes} of {n}"
        );
        // Without a clock a known absence changes nothing.
        let flat = Prior {
            clock: Clock::default(),
            ..p
        };
        let mut a = raw.clone();
        let mut b = raw.clone();
        draw(&states, &vec![gone(20, false); n], &mut a, &flat, 1.0);
        draw(&states, &[], &mut b, &flat, 1.0);
        assert_eq!(a, b);
    }
}

//! Pong's objects in the 84×84 observations: the ball and both paddles, found from the
//! pixels alone, so that real and generated frames are measured the same way.
//!
//! In the preprocessed frame the score is in rows 0–8, the walls in rows 9–13 and 77–83,
//! the background of the playfield is 87, the opponent's paddle is in columns 8–10 and
//! the player's in columns 73–75. The ball is a blob of one or two pixels between them.
//! A pixel belongs to an object where it differs from the background by more than
//! [`THRESHOLD`]; each position is the intensity-weighted centroid of its pixels.
//!
//! Checked against the console RAM (`server/tests/objects.rs`): ball x = RAM[49],
//! y = RAM[54], opponent y = RAM[50], player y = RAM[51], each at the two emulator frames
//! max-pooled into the observation ([`Objects::from_rams`] is that mapping).

use super::ale::Ram;

/// Side of the frames the detector reads.
pub const SIDE: usize = 84;
/// The playfield's background level.
pub const BACKGROUND: u8 = 87;
/// How far from the background a pixel must be to belong to an object.
pub const THRESHOLD: u8 = 20;
/// Playfield rows (inclusive), between the walls.
pub const ROWS: (usize, usize) = (14, 76);
/// Columns of the ball's search area (inclusive), between the paddles.
pub const BALL_COLS: (usize, usize) = (11, 72);
/// Columns of the opponent's (left, orange) paddle.
pub const OPPONENT_COLS: (usize, usize) = (8, 10);
/// Columns of the player's (right, green) paddle.
pub const PLAYER_COLS: (usize, usize) = (73, 75);

/// Where the objects are in one frame, in pixels of the 84×84 frame.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Objects {
    /// Ball centre `(x, y)`, if the ball is on the playfield between the paddles.
    pub ball: Option<(f32, f32)>,
    /// Centre row of the player's paddle (of its visible part, at the walls).
    pub player: Option<f32>,
    /// Centre row of the opponent's paddle.
    pub opponent: Option<f32>,
}

fn weight(v: u8) -> f32 {
    let d = v.abs_diff(BACKGROUND);
    if d > THRESHOLD {
        d as f32
    } else {
        0.0
    }
}

/// Centre row of a paddle: the weighted centroid of its longest run of object rows in
/// `cols` (the ball crossing the paddle's columns is a shorter run, left out).
fn paddle(frame: &[u8], cols: (usize, usize)) -> Option<f32> {
    let row_weight =
        |r: usize| -> f32 { (cols.0..=cols.1).map(|c| weight(frame[r * SIDE + c])).sum() };
    let (mut best, mut cur): ((usize, f32, f32), (usize, f32, f32)) = Default::default();
    for r in ROWS.0..=ROWS.1 {
        let w = row_weight(r);
        if w > 0.0 {
            cur = (cur.0 + 1, cur.1 + w, cur.2 + w * r as f32);
            if cur.0 > best.0 {
                best = cur;
            }
        } else {
            cur = Default::default();
        }
    }
    (best.0 > 0).then(|| best.2 / best.1)
}

impl Objects {
    /// Finds the objects in one `84×84` frame.
    ///
    /// # Panics
    /// If `frame` is not `84·84` bytes.
    pub fn detect(frame: &[u8]) -> Objects {
        assert_eq!(frame.len(), SIDE * SIDE, "the detector reads 84×84 frames");
        let (mut w, mut wx, mut wy) = (0.0f32, 0.0f32, 0.0f32);
        for r in ROWS.0..=ROWS.1 {
            for c in BALL_COLS.0..=BALL_COLS.1 {
                let v = weight(frame[r * SIDE + c]);
                w += v;
                wx += v * c as f32;
                wy += v * r as f32;
            }
        }
        Objects {
            ball: (w > 0.0).then(|| (wx / w, wy / w)),
            player: paddle(frame, PLAYER_COLS),
            opponent: paddle(frame, OPPONENT_COLS),
        }
    }

    /// Whether the frame shows the ball ([`Objects::detect`]'s `ball.is_some()`, without
    /// the centroid and the paddles: it stops at the first pixel of the ball).
    pub fn shows_ball(frame: &[u8]) -> bool {
        assert_eq!(frame.len(), SIDE * SIDE, "the detector reads 84×84 frames");
        (ROWS.0..=ROWS.1).any(|r| {
            frame[r * SIDE + BALL_COLS.0..=r * SIDE + BALL_COLS.1]
                .iter()
                .any(|v| v.abs_diff(BACKGROUND) > THRESHOLD)
        })
    }

    /// Where the objects are according to the console RAM of the two emulator frames
    /// max-pooled into an observation (the mean of the two positions, which the pooled
    /// frame shows). The ball counts as present where both frames put it inside the
    /// ball's search area. Paddles are always present here; their rows may lie behind
    /// the walls.
    pub fn from_rams(rams: &[Ram; 2]) -> Objects {
        let mean = |i: usize| (rams[0][i] as f32 + rams[1][i] as f32) / 2.0;
        let ball_at = |ram: &Ram| {
            let (x, y) = (ball_x(ram[49] as f32), ball_y(ram[54] as f32));
            let inside = |v: f32, (lo, hi): (usize, usize)| v >= lo as f32 && v <= hi as f32;
            inside(x, BALL_COLS) && inside(y, ROWS)
        };
        Objects {
            ball: (ball_at(&rams[0]) && ball_at(&rams[1]))
                .then(|| (ball_x(mean(49)), ball_y(mean(54)))),
            // 210 screen rows onto 84: 0.4 px per RAM unit; offsets fitted on real frames.
            player: Some(0.4 * mean(51) - 2.64),
            opponent: Some(0.4 * mean(50) - 3.30),
        }
    }
}

/// How long the ball has been gone, as a stepper of frames knows it (four frames do not:
/// the serve latent's clock reads it, `crate::nets::latent`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
pub struct Absence {
    /// Frames in a row without the ball, the newest counted (0: the newest shows it).
    pub frames: u16,
    /// The episode began within them: no ball has shown since the reset.
    pub since_reset: bool,
}

impl Absence {
    /// At a reset whose first frame is `frame`.
    pub fn at_reset(frame: &[u8]) -> Absence {
        Absence {
            frames: !Objects::shows_ball(frame) as u16,
            since_reset: true,
        }
    }

    /// Once `frame` follows.
    pub fn then(self, frame: &[u8]) -> Absence {
        if Objects::shows_ball(frame) {
            Absence::default()
        } else {
            Absence {
                frames: self.frames.saturating_add(1),
                ..self
            }
        }
    }

    /// What a stack of frames (oldest first) says by itself: the count where one of its
    /// frames shows the ball, `None` where none does (the ball may have been gone for
    /// any time).
    pub fn of_stack(stack: &[u8]) -> Option<Absence> {
        let newest_shown = stack
            .chunks(SIDE * SIDE)
            .rev()
            .position(Objects::shows_ball)?;
        Some(Absence {
            frames: newest_shown as u16,
            since_reset: false,
        })
    }
}

/// RAM[49] to a column: 160 screen columns onto 84 (0.525 px per unit).
fn ball_x(ram: f32) -> f32 {
    0.525 * ram - 25.69
}

/// RAM[54] to a row: 210 screen rows onto 84 (0.4 px per unit).
fn ball_y(ram: f32) -> f32 {
    0.4 * ram - 5.17
}

/// How far from the background a playfield pixel may be and still count as background
/// in [`off_background`]: resizing leaves real frames' empty playfield exactly at 87.
pub const FAINT: u8 = 2;

/// Playfield pixels (between the walls and the paddles' columns) further than [`FAINT`]
/// from the background: the ball's few pixels in a real frame; in a generated one also
/// whatever the generator leaves behind (trails, speckle) that the object detector's
/// threshold does not see.
pub fn off_background(frame: &[u8]) -> usize {
    assert_eq!(frame.len(), SIDE * SIDE, "the detector reads 84×84 frames");
    (ROWS.0..=ROWS.1)
        .flat_map(|r| (BALL_COLS.0..=BALL_COLS.1).map(move |c| frame[r * SIDE + c]))
        .filter(|v| v.abs_diff(BACKGROUND) > FAINT)
        .count()
}

/// Pong's minimal-set action that moves the player's paddle up (RIGHT).
pub const UP: usize = 2;
/// The action that moves it down (LEFT).
pub const DOWN: usize = 3;

/// A frame-based ball tracker, the evaluation policy's rally maker: moves the player's
/// paddle toward the ball's row (toward the middle while there is no ball), still within
/// `dead_zone` pixels of it.
pub fn track(frame: &[u8], dead_zone: f32) -> usize {
    let o = Objects::detect(frame);
    let target = o.ball.map_or((ROWS.0 + ROWS.1) as f32 / 2.0, |b| b.1);
    match o.player {
        Some(y) if y > target + dead_zone => UP,
        Some(y) if y < target - dead_zone => DOWN,
        _ => 0,
    }
}

/// How far one frame's objects are from the true frame's.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ObjectErrors {
    /// Distance between the ball centres (px), where both frames have a ball.
    pub ball_px: Option<f32>,
    /// Both frames have a ball, or neither has.
    pub ball_agree: bool,
    /// Vertical distance between the player's paddles (px), where both are found.
    pub player_px: Option<f32>,
    /// The same for the opponent's paddle.
    pub opponent_px: Option<f32>,
}

impl Objects {
    /// This frame's objects held against `truth`'s.
    pub fn errors(&self, truth: &Objects) -> ObjectErrors {
        let gap = |a: Option<f32>, b: Option<f32>| Some((a? - b?).abs());
        ObjectErrors {
            ball_px: match (self.ball, truth.ball) {
                (Some(a), Some(b)) => Some(((a.0 - b.0).powi(2) + (a.1 - b.1).powi(2)).sqrt()),
                _ => None,
            },
            ball_agree: self.ball.is_some() == truth.ball.is_some(),
            player_px: gap(self.player, truth.player),
            opponent_px: gap(self.opponent, truth.opponent),
        }
    }
}

/// The L1 error of `pred` against `real` (pixel units, 0..255) over the pixels where
/// `real` differs from `synced` (the frame a rollout started from): the moving objects,
/// where copying `synced` is wrong by construction. `(sum, count)`, to pool over frames.
pub fn changed_pixel_l1(pred: &[u8], real: &[u8], synced: &[u8]) -> (f64, u64) {
    pred.iter()
        .zip(real)
        .zip(synced)
        .filter(|((_, r), s)| r != s)
        .fold((0.0, 0), |(sum, n), ((p, r), _)| {
            (sum + p.abs_diff(*r) as f64, n + 1)
        })
}

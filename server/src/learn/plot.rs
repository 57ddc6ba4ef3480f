//! Pictures people would rather see than read: charts of curves with a title, labelled
//! axes with ticks and a legend, and strips of frames, as PNG, drawn with the `image`
//! crate and an 8×8 bitmap font (`font8x8`). The CSV beside each PNG has the numbers.

use font8x8::UnicodeFonts;
use image::{Rgb, RgbImage};
use std::path::Path;

/// Colours of the series, in order.
const COLOURS: [[u8; 3]; 4] = [
    [31, 119, 180],
    [214, 39, 40],
    [44, 160, 44],
    [148, 103, 189],
];
const INK: Rgb<u8> = Rgb([40, 40, 40]);
const GRID: Rgb<u8> = Rgb([225, 225, 225]);
const WIDTH: u32 = 720;
const PANEL_HEIGHT: u32 = 300;
const LEFT: u32 = 78;
const RIGHT: u32 = 16;
const TOP: u32 = 34;
const BOTTOM: u32 = 46;

/// One chart: a title, axis labels and one or more named series of (x, y) points.
pub struct Panel<'a> {
    /// Drawn above the plot.
    pub title: &'a str,
    /// Below the x axis.
    pub x_label: &'a str,
    /// Above the y axis.
    pub y_label: &'a str,
    /// `(name, points)`; non-finite points are skipped; names go in the legend.
    pub series: Vec<(&'a str, Vec<(f64, f64)>)>,
}

fn put(img: &mut RgbImage, x: i64, y: i64, c: Rgb<u8>) {
    if x >= 0 && y >= 0 && (x as u32) < img.width() && (y as u32) < img.height() {
        img.put_pixel(x as u32, y as u32, c);
    }
}

/// Writes `s` with its top-left corner at (x, y), 8 px a character.
fn text(img: &mut RgbImage, x: i64, y: i64, s: &str, c: Rgb<u8>) {
    for (i, ch) in s.chars().enumerate() {
        let glyph = font8x8::BASIC_FONTS
            .get(ch)
            .or_else(|| font8x8::BASIC_FONTS.get('?'))
            .unwrap_or([0; 8]);
        for (row, bits) in glyph.iter().enumerate() {
            for col in 0..8 {
                if bits >> col & 1 == 1 {
                    put(img, x + i as i64 * 8 + col, y + row as i64, c);
                }
            }
        }
    }
}

fn text_width(s: &str) -> i64 {
    s.chars().count() as i64 * 8
}

/// About five round tick values covering [lo, hi].
fn ticks(lo: f64, hi: f64) -> Vec<f64> {
    let raw = (hi - lo) / 5.0;
    let mag = 10f64.powf(raw.log10().floor());
    let step = [1.0, 2.0, 5.0, 10.0]
        .iter()
        .map(|m| m * mag)
        .find(|s| *s >= raw)
        .unwrap_or(10.0 * mag);
    let (first, last) = (
        (lo / step - 1e-9).ceil() as i64,
        (hi / step + 1e-9).floor() as i64,
    );
    (first..=last).map(|k| k as f64 * step).collect()
}

/// A tick's label: as many decimals as its axis's tick spacing `step` needs, so that
/// ticks 0.001 apart read 0.912, 0.913, … rather than 0.91 twice.
fn label(v: f64, step: f64) -> String {
    if v.abs() >= 1e5 {
        return format!("{:.0}k", v / 1e3);
    }
    let decimals = (-step.log10().floor()).clamp(0.0, 6.0) as usize;
    format!("{v:.decimals$}")
}

/// [`ticks`]' spacing (0 for fewer than two ticks).
fn spacing(t: &[f64]) -> f64 {
    match t {
        [a, b, ..] => b - a,
        _ => 0.0,
    }
}

fn line(img: &mut RgbImage, a: (f64, f64), b: (f64, f64), c: Rgb<u8>) {
    let steps = ((b.0 - a.0).abs().max((b.1 - a.1).abs()) as usize).max(1);
    for s in 0..=steps {
        let f = s as f64 / steps as f64;
        let (x, y) = (a.0 + f * (b.0 - a.0), a.1 + f * (b.1 - a.1));
        put(img, x as i64, y as i64, c);
        put(img, x as i64, y as i64 + 1, c);
    }
}

fn draw_panel(img: &mut RgbImage, top: u32, p: &Panel) {
    let (x_min, x_max) = (LEFT as f64, (WIDTH - RIGHT) as f64);
    let (y_min, y_max) = ((top + TOP) as f64, (top + PANEL_HEIGHT - BOTTOM) as f64);
    text(
        img,
        (WIDTH as i64 - text_width(p.title)) / 2,
        top as i64 + 8,
        p.title,
        INK,
    );
    text(img, 8, top as i64 + TOP as i64 - 14, p.y_label, INK);
    text(
        img,
        (x_min as i64 + x_max as i64 - text_width(p.x_label)) / 2,
        y_max as i64 + 26,
        p.x_label,
        INK,
    );
    let pts: Vec<Vec<(f64, f64)>> = p
        .series
        .iter()
        .map(|(_, s)| {
            s.iter()
                .copied()
                .filter(|(x, y)| x.is_finite() && y.is_finite())
                .collect()
        })
        .collect();
    let all = pts.iter().flatten();
    let (x0, x1, y0, y1) = all.fold(
        (f64::MAX, f64::MIN, f64::MAX, f64::MIN),
        |(a, b, c, d), q| (a.min(q.0), b.max(q.0), c.min(q.1), d.max(q.1)),
    );
    if x0 > x1 {
        text(
            img,
            x_min as i64 + 8,
            y_min as i64 + 8,
            "(no data yet)",
            INK,
        );
        return;
    }
    let (x0, x1) = if x1 - x0 < 1e-9 {
        (x0 - 1.0, x1 + 1.0)
    } else {
        (x0, x1)
    };
    let pad = ((y1 - y0) * 0.05).max(1e-9);
    let (y0, y1) = if y1 - y0 < 1e-9 {
        (y0 - 1.0, y1 + 1.0)
    } else {
        (y0 - pad, y1 + pad)
    };
    let px = |x: f64| x_min + (x - x0) / (x1 - x0) * (x_max - x_min);
    let py = |y: f64| y_max - (y - y0) / (y1 - y0) * (y_max - y_min);
    let ys = ticks(y0, y1);
    for &t in &ys {
        let y = py(t) as i64;
        for x in x_min as i64..x_max as i64 {
            put(img, x, y, GRID);
        }
        let s = label(t, spacing(&ys));
        text(img, x_min as i64 - 6 - text_width(&s), y - 4, &s, INK);
    }
    let xs = ticks(x0, x1);
    for &t in &xs {
        let x = px(t) as i64;
        for y in y_min as i64..y_max as i64 {
            put(img, x, y, GRID);
        }
        let s = label(t, spacing(&xs));
        text(img, x - text_width(&s) / 2, y_max as i64 + 8, &s, INK);
    }
    for x in x_min as i64..=x_max as i64 {
        put(img, x, y_max as i64, INK);
    }
    for y in y_min as i64..=y_max as i64 {
        put(img, x_min as i64, y, INK);
    }
    let mut legend_y = y_min as i64 + 6;
    for (i, (s, (name, _))) in pts.iter().zip(&p.series).enumerate() {
        let c = Rgb(COLOURS[i % COLOURS.len()]);
        for pair in s.windows(2) {
            line(
                img,
                (px(pair[0].0), py(pair[0].1)),
                (px(pair[1].0), py(pair[1].1)),
                c,
            );
        }
        if s.len() == 1 {
            let (x, y) = (px(s[0].0) as i64, py(s[0].1) as i64);
            for d in -2..=2 {
                put(img, x + d, y, c);
                put(img, x, y + d, c);
            }
        }
        if p.series.len() > 1 {
            let lx = x_max as i64 - 12 - text_width(name) - 20;
            line(
                img,
                (lx as f64, legend_y as f64 + 3.0),
                (lx as f64 + 14.0, legend_y as f64 + 3.0),
                c,
            );
            text(img, lx + 20, legend_y, name, c);
            legend_y += 12;
        }
    }
}

/// Draws `panels` stacked vertically into one PNG. Returns an error only on I/O.
pub fn charts(path: &Path, panels: &[Panel]) -> std::io::Result<()> {
    let h = PANEL_HEIGHT * panels.len().max(1) as u32;
    let mut img = RgbImage::from_pixel(WIDTH, h, Rgb([255, 255, 255]));
    for (i, p) in panels.iter().enumerate() {
        draw_panel(&mut img, i as u32 * PANEL_HEIGHT, p);
    }
    img.save(path).map_err(std::io::Error::other)
}

/// Learning curves: each named series in its own panel, against `x_label`.
pub fn line_chart(
    path: &Path,
    x_label: &str,
    series: &[(&str, Vec<(f64, f64)>)],
) -> std::io::Result<()> {
    let panels: Vec<Panel> = series
        .iter()
        .map(|(name, pts)| Panel {
            title: name,
            x_label,
            y_label: name,
            series: vec![(name, pts.clone())],
        })
        .collect();
    charts(path, &panels)
}

/// A picture of frames: a title, one labelled row per entry of `rows` (e.g. real,
/// generated, |difference|) and a label above each column (e.g. the step), each frame
/// drawn at twice its size.
pub struct Strip<'a> {
    /// Drawn above everything.
    pub title: &'a str,
    /// Above each column, in order (fewer than the columns leaves the rest blank).
    pub columns: Vec<String>,
    /// `(label, frames)`: the label left of the row; frames are `side × side` grayscale.
    pub rows: Vec<(&'a str, Vec<Vec<u8>>)>,
}

/// Writes `strip` as a PNG of `side × side` frames.
pub fn frame_strip(path: &Path, strip: &Strip, side: usize) -> std::io::Result<()> {
    const SCALE: usize = 2;
    const GAP: usize = 4;
    let cell = side * SCALE + GAP;
    let cols = strip.rows.iter().map(|r| r.1.len()).max().unwrap_or(0);
    let left = strip
        .rows
        .iter()
        .map(|r| text_width(r.0) as usize)
        .max()
        .unwrap_or(0)
        + 2 * GAP;
    let top = 2 * 14;
    let w = (left + cols * cell).max(text_width(strip.title) as usize + 2 * GAP);
    let h = top + strip.rows.len() * cell + GAP;
    let mut img = RgbImage::from_pixel(w as u32, h as u32, Rgb([255, 255, 255]));
    text(&mut img, GAP as i64, 3, strip.title, INK);
    for (c, name) in strip.columns.iter().enumerate().take(cols) {
        let x = left + c * cell + (side * SCALE).saturating_sub(text_width(name) as usize) / 2;
        text(&mut img, x as i64, 17, name, INK);
    }
    for (r, (name, frames)) in strip.rows.iter().enumerate() {
        let y0 = top + r * cell;
        text(
            &mut img,
            GAP as i64,
            (y0 + side * SCALE / 2 - 4) as i64,
            name,
            INK,
        );
        for (c, frame) in frames.iter().enumerate() {
            for (i, &v) in frame.iter().take(side * side).enumerate() {
                let (x, y) = (left + c * cell + i % side * SCALE, y0 + i / side * SCALE);
                for (dx, dy) in (0..SCALE).flat_map(|dx| (0..SCALE).map(move |dy| (dx, dy))) {
                    img.put_pixel((x + dx) as u32, (y + dy) as u32, Rgb([v, v, v]));
                }
            }
        }
    }
    img.save(path).map_err(std::io::Error::other)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ticks_are_round_and_cover_the_range() {
        assert_eq!(ticks(0.0, 10.0), vec![0.0, 2.0, 4.0, 6.0, 8.0, 10.0]);
        let t = ticks(-21.3, 3.7);
        assert_eq!(t.first(), Some(&-20.0));
        assert_eq!(t.last(), Some(&0.0));
        let t = ticks(0.31, 0.38);
        assert_eq!(t.len(), 4, "{t:?}");
        assert!(
            t.iter().all(|v| (0.31 - 1e-9..=0.38 + 1e-9).contains(v)),
            "{t:?}"
        );
    }

    /// Tick labels are as fine as their spacing: no two ticks of an axis read the same.
    #[test]
    fn tick_labels_tell_their_ticks_apart() {
        for (lo, hi) in [
            (0.905, 0.925),
            (0.0301, 0.0312),
            (0.0, 10.0),
            (1.0, 400.0),
            (0.9992, 1.0),
        ] {
            let t = ticks(lo, hi);
            let labels: Vec<String> = t.iter().map(|&v| label(v, spacing(&t))).collect();
            let mut unique = labels.clone();
            unique.dedup();
            assert_eq!(unique.len(), labels.len(), "{lo}..{hi}: {labels:?}");
        }
        assert_eq!(label(2.0, 2.0), "2");
        assert_eq!(label(0.912, 0.002), "0.912");
        assert_eq!(label(250_000.0, 50_000.0), "250k");
    }

    #[test]
    fn charts_draw_text_and_series() {
        let dir = std::env::temp_dir().join(format!("gats-plot-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("c.png");
        charts(
            &path,
            &[Panel {
                title: "ball error",
                x_label: "k",
                y_label: "px",
                series: vec![
                    ("model", vec![(1.0, 1.0), (2.0, 3.0)]),
                    ("copy", vec![(1.0, 2.0), (2.0, 5.0)]),
                ],
            }],
        )
        .unwrap();
        let img = image::open(&path).unwrap().to_rgb8();
        let count = |c: [u8; 3]| img.pixels().filter(|p| p.0 == c).count();
        assert!(count(COLOURS[0]) > 100 && count(COLOURS[1]) > 100);
        assert!(count(INK.0) > 500, "axes and text are drawn");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn frame_strips_are_labelled_and_show_every_frame_at_twice_its_size() {
        let dir = std::env::temp_dir().join(format!("gats-strip-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("s.png");
        let frame = |v: u8| vec![v; 16];
        let strip = Strip {
            title: "two rows",
            columns: vec!["k=1".into(), "k=2".into()],
            rows: vec![
                ("real", vec![frame(10), frame(20)]),
                ("model", vec![frame(30)]),
            ],
        };
        frame_strip(&path, &strip, 4).unwrap();
        let img = image::open(&path).unwrap().to_rgb8();
        let count = |v: u8| img.pixels().filter(|p| p.0 == [v, v, v]).count();
        for v in [10, 20, 30] {
            assert_eq!(count(v), 64, "frame {v}: 4×4 at 2×");
        }
        assert!(
            img.pixels().filter(|p| **p == INK).count() > 100,
            "text is drawn"
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }
}

//! Pictures people would rather see than read: line charts of learning curves and strips
//! of frames, as PNG, drawn with the `image` crate alone (no font: axes carry no text;
//! the CSV beside each PNG has the numbers).

use image::{GrayImage, Luma, Rgb, RgbImage};
use std::path::Path;

/// Colours of the series, in order.
const COLOURS: [[u8; 3]; 4] = [
    [31, 119, 180],
    [214, 39, 40],
    [44, 160, 44],
    [148, 103, 189],
];

/// Draws each series (x, y) as a line in its own panel, stacked vertically, with a
/// zero line where zero is in range. Returns an error only on I/O.
pub fn line_chart(path: &Path, series: &[(&str, Vec<(f64, f64)>)]) -> std::io::Result<()> {
    let (w, ph) = (640u32, 200u32);
    let h = ph * series.len().max(1) as u32;
    let mut img = RgbImage::from_pixel(w, h, Rgb([255, 255, 255]));
    for (i, (_, pts)) in series.iter().enumerate() {
        let top = i as u32 * ph;
        let pts: Vec<(f64, f64)> = pts
            .iter()
            .copied()
            .filter(|(x, y)| x.is_finite() && y.is_finite())
            .collect();
        for x in 0..w {
            img.put_pixel(x, top + ph - 1, Rgb([200, 200, 200]));
        }
        if pts.len() < 2 {
            continue;
        }
        let (x0, x1) = pts
            .iter()
            .fold((f64::MAX, f64::MIN), |(a, b), p| (a.min(p.0), b.max(p.0)));
        let (y0, y1) = pts
            .iter()
            .fold((f64::MAX, f64::MIN), |(a, b), p| (a.min(p.1), b.max(p.1)));
        let (y0, y1) = if y1 - y0 < 1e-9 {
            (y0 - 1.0, y1 + 1.0)
        } else {
            (y0, y1)
        };
        let px = |x: f64| 10.0 + (x - x0) / (x1 - x0).max(1e-9) * (w as f64 - 20.0);
        let py = |y: f64| top as f64 + 10.0 + (y1 - y) / (y1 - y0) * (ph as f64 - 20.0);
        if y0 < 0.0 && y1 > 0.0 {
            let zy = py(0.0) as u32;
            for x in (0..w).step_by(3) {
                img.put_pixel(x, zy, Rgb([160, 160, 160]));
            }
        }
        let c = Rgb(COLOURS[i % COLOURS.len()]);
        for pair in pts.windows(2) {
            let (ax, ay, bx, by) = (px(pair[0].0), py(pair[0].1), px(pair[1].0), py(pair[1].1));
            let steps = ((bx - ax).abs().max((by - ay).abs()) as usize).max(1);
            for s in 0..=steps {
                let f = s as f64 / steps as f64;
                let (x, y) = (ax + f * (bx - ax), ay + f * (by - ay));
                if x >= 0.0 && (x as u32) < w && y >= 0.0 && (y as u32) < h {
                    img.put_pixel(x as u32, y as u32, c);
                }
            }
        }
    }
    img.save(path).map_err(std::io::Error::other)
}

/// A strip of grayscale frames: one row per entry of `rows` (e.g. real, generated,
/// |difference|), frames side by side, 2 px gaps.
pub fn frame_strip(path: &Path, rows: &[Vec<Vec<u8>>], side: usize) -> std::io::Result<()> {
    let cols = rows.iter().map(Vec::len).max().unwrap_or(0);
    let gap = 2;
    let (w, h) = (
        (cols * (side + gap)) as u32,
        (rows.len() * (side + gap)) as u32,
    );
    let mut img = GrayImage::from_pixel(w.max(1), h.max(1), Luma([255]));
    for (r, row) in rows.iter().enumerate() {
        for (c, frame) in row.iter().enumerate() {
            for (i, &v) in frame.iter().take(side * side).enumerate() {
                let (x, y) = (c * (side + gap) + i % side, r * (side + gap) + i / side);
                img.put_pixel(x as u32, y as u32, Luma([v]));
            }
        }
    }
    img.save(path).map_err(std::io::Error::other)
}

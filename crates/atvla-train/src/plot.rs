//! `loss.png`: the run's curves (loss, gradient norm, learning rate against the step), drawn
//! with the `image` crate and 8×8 bitmap glyphs, so no plotting stack or font file is needed.

use std::path::Path;

use font8x8::{UnicodeFonts, BASIC_FONTS};
use image::{Rgb, RgbImage};

use crate::error::{Result, TrainError};
use crate::metrics::Record;

const W: u32 = 960;
const PANEL_H: u32 = 240;
const LEFT: i64 = 96;
const RIGHT: i64 = 24;
const TOP: i64 = 28;
const BOTTOM: i64 = 36;
pub const BG: Rgb<u8> = Rgb([255, 255, 255]);
pub const AXIS: Rgb<u8> = Rgb([60, 60, 60]);
pub const GRID: Rgb<u8> = Rgb([225, 225, 225]);
const TEXT: Rgb<u8> = Rgb([30, 30, 30]);

/// A value axis: linear, or log10 when the values span more than a factor of 30.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Axis {
    pub lo: f64,
    pub hi: f64,
    pub log: bool,
}

impl Axis {
    /// The range of the finite values (positive ones for a log axis), padded by 5 %.
    pub fn fit(values: &[f64]) -> Option<Self> {
        let finite: Vec<f64> = values.iter().copied().filter(|v| v.is_finite()).collect();
        let (mut lo, mut hi) = finite
            .iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &v| {
                (a.min(v), b.max(v))
            });
        if finite.is_empty() {
            return None;
        }
        let log = lo > 0.0 && hi / lo > 30.0;
        if log {
            lo = lo.log10();
            hi = hi.log10();
        }
        let pad = if hi > lo {
            0.05 * (hi - lo)
        } else {
            0.5 * lo.abs().max(1e-12)
        };
        Some(Self {
            lo: lo - pad,
            hi: hi + pad,
            log,
        })
    }

    /// Where `v` falls on the axis, 0 at `lo` and 1 at `hi`.
    pub fn frac(&self, v: f64) -> f64 {
        let v = if self.log { v.log10() } else { v };
        (v - self.lo) / (self.hi - self.lo)
    }

    /// The value at fraction `f`.
    pub fn value(&self, f: f64) -> f64 {
        let v = self.lo + f * (self.hi - self.lo);
        if self.log {
            10f64.powf(v)
        } else {
            v
        }
    }
}

/// A tick label short enough for the margin.
pub fn label(v: f64) -> String {
    let a = v.abs();
    if a != 0.0 && !(1e-2..1e4).contains(&a) {
        format!("{v:.2e}")
    } else if a >= 100.0 {
        format!("{v:.0}")
    } else {
        format!("{v:.3}")
    }
}

pub fn put(img: &mut RgbImage, x: i64, y: i64, c: Rgb<u8>) {
    if x >= 0 && y >= 0 && (x as u32) < img.width() && (y as u32) < img.height() {
        img.put_pixel(x as u32, y as u32, c);
    }
}

pub fn text(img: &mut RgbImage, x: i64, y: i64, s: &str) {
    for (i, ch) in s.chars().enumerate() {
        let glyph = BASIC_FONTS.get(ch).unwrap_or([0; 8]);
        for (r, bits) in glyph.iter().enumerate() {
            for b in 0..8 {
                if bits & (1 << b) != 0 {
                    put(img, x + i as i64 * 8 + b, y + r as i64, TEXT);
                }
            }
        }
    }
}

pub fn line(img: &mut RgbImage, (x0, y0): (i64, i64), (x1, y1): (i64, i64), c: Rgb<u8>) {
    // Bresenham, drawn two pixels thick.
    let (dx, dy) = ((x1 - x0).abs(), -(y1 - y0).abs());
    let (sx, sy) = (if x0 < x1 { 1 } else { -1 }, if y0 < y1 { 1 } else { -1 });
    let (mut x, mut y, mut err) = (x0, y0, dx + dy);
    loop {
        put(img, x, y, c);
        put(img, x, y + 1, c);
        if x == x1 && y == y1 {
            break;
        }
        let e2 = 2 * err;
        if e2 >= dy {
            err += dy;
            x += sx;
        }
        if e2 <= dx {
            err += dx;
            y += sy;
        }
    }
}

/// One panel: `values` against `steps`, in the band starting at row `y0`.
fn panel(img: &mut RgbImage, y0: i64, title: &str, steps: &[u64], values: &[f64], c: Rgb<u8>) {
    let (x_lo, x_hi) = (LEFT, W as i64 - RIGHT);
    let (y_top, y_bot) = (y0 + TOP, y0 + PANEL_H as i64 - BOTTOM);
    let Some(axis) = Axis::fit(values) else {
        text(img, x_lo, y0 + 8, &format!("{title}: no finite values"));
        return;
    };
    let s_lo = steps.first().copied().unwrap_or(0) as f64;
    let s_hi = (steps.last().copied().unwrap_or(1) as f64).max(s_lo + 1.0);
    let px = |s: u64| x_lo + ((s as f64 - s_lo) / (s_hi - s_lo) * (x_hi - x_lo) as f64) as i64;
    let py = |v: f64| y_bot - (axis.frac(v) * (y_bot - y_top) as f64).round() as i64;
    for k in 0..=4 {
        let f = k as f64 / 4.0;
        let y = y_bot - (f * (y_bot - y_top) as f64) as i64;
        line(img, (x_lo, y), (x_hi, y), GRID);
        let l = label(axis.value(f));
        text(img, x_lo - 8 - 8 * l.len() as i64, y - 4, &l);
        let s = (s_lo + f * (s_hi - s_lo)).round() as u64;
        let x = px(s);
        line(img, (x, y_bot), (x, y_bot + 4), AXIS);
        let sl = s.to_string();
        text(img, x - 4 * sl.len() as i64, y_bot + 10, &sl);
    }
    line(img, (x_lo, y_top), (x_lo, y_bot), AXIS);
    line(img, (x_lo, y_bot), (x_hi, y_bot), AXIS);
    let scale = if axis.log { " (log scale)" } else { "" };
    text(img, x_lo, y0 + 8, &format!("{title}{scale}"));
    let mut prev: Option<(i64, i64)> = None;
    for (&s, &v) in steps.iter().zip(values) {
        if !v.is_finite() || (axis.log && v <= 0.0) {
            prev = None;
            continue;
        }
        let p = (px(s), py(v));
        match prev {
            Some(q) => line(img, q, p, c),
            None => put(img, p.0, p.1, c),
        }
        prev = Some(p);
    }
}

/// Draws the curves of `records` (in step order) into a PNG at `path`.
pub fn render(records: &[Record], path: &Path) -> Result<()> {
    let mut img = RgbImage::from_pixel(W, 3 * PANEL_H, BG);
    let steps: Vec<u64> = records.iter().map(|r| r.step).collect();
    let series: [(&str, Vec<f64>, Rgb<u8>); 3] = [
        (
            "flow-matching loss vs step",
            records.iter().map(|r| r.loss).collect(),
            Rgb([31, 119, 180]),
        ),
        (
            "gradient norm (before clipping)",
            records.iter().map(|r| r.grad_norm).collect(),
            Rgb([214, 39, 40]),
        ),
        (
            "learning rate",
            records.iter().map(|r| r.lr).collect(),
            Rgb([44, 160, 44]),
        ),
    ];
    for (i, (title, values, c)) in series.iter().enumerate() {
        panel(
            &mut img,
            i as i64 * PANEL_H as i64,
            title,
            &steps,
            values,
            *c,
        );
    }
    let tmp = path.with_extension("png.tmp");
    img.save_with_format(&tmp, image::ImageFormat::Png)
        .map_err(|e| TrainError::file(&tmp, e.to_string()))?;
    std::fs::rename(&tmp, path).map_err(|e| TrainError::io(path, e))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn axes_fit_and_invert() {
        let a = Axis::fit(&[1.0, 2.0, 3.0]).unwrap();
        assert!(!a.log);
        assert!((a.value(a.frac(2.5)) - 2.5).abs() < 1e-12);
        let l = Axis::fit(&[1e-3, 1.0, f64::NAN]).unwrap();
        assert!(l.log);
        assert!((l.value(l.frac(0.01)) - 0.01).abs() < 1e-12);
        assert!(Axis::fit(&[f64::NAN]).is_none());
        assert_eq!(label(2.5e-5), "2.50e-5");
        assert_eq!(label(0.125), "0.125");
    }

    #[test]
    fn render_draws_the_curve() {
        let recs: Vec<Record> = (1..=50)
            .map(|s| Record {
                step: s,
                loss: 2.0 / s as f64,
                grad_norm: 1.0,
                lr: 1e-4,
                epoch: 0.0,
                samples: s,
                step_s: 0.1,
                samples_per_s: 10.0,
                ag_loss: None,
                cp_loss: None,
                ag_crop_loss: None,
                crops: None,
                rss_bytes: None,
                peak_rss_bytes: None,
            })
            .collect();
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("loss.png");
        render(&recs, &p).unwrap();
        let img = image::open(&p).unwrap().to_rgb8();
        assert_eq!(img.dimensions(), (W, 3 * PANEL_H));
        // The loss curve's colour is on the image, inside the first panel.
        let blue = img
            .enumerate_pixels()
            .filter(|(_, y, p)| *y < PANEL_H && **p == Rgb([31, 119, 180]))
            .count();
        assert!(blue > 200, "{blue} curve pixels");
    }
}

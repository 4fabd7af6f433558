//! `u_vs_delta_e.png`: the calibration samples as `U_t` against `Δe_t` (eq. threshold-selection
//! picks `τ*` on this plane), with vertical lines at `τ*` and at the 70th-percentile initial
//! threshold, in the style of `loss.png` ([`atvla_train::plot`]).

use std::path::Path;

use image::{Rgb, RgbImage};

use crate::error::{Error, Result};
use crate::offline::{CalibrationRecord, CalibrationReport};
use atvla_train::plot::{label, line, put, text, Axis, AXIS, BG, GRID};

const W: u32 = 800;
const H: u32 = 600;
const LEFT: i64 = 96;
const RIGHT: i64 = 24;
const TOP: i64 = 56;
const BOTTOM: i64 = 56;
/// Refined samples.
pub const POINT: Rgb<u8> = Rgb([31, 119, 180]);
/// Invalid rollouts (`Δe = 0` by rule).
pub const INVALID: Rgb<u8> = Rgb([150, 150, 150]);
/// `τ*`.
pub const TAU: Rgb<u8> = Rgb([214, 39, 40]);
/// The initial threshold.
pub const INITIAL: Rgb<u8> = Rgb([255, 127, 14]);

/// A linear axis over `values` and the extra marks, padded by 5 %.
fn linear(values: impl Iterator<Item = f64>) -> Axis {
    let (lo, hi) = values
        .filter(|v| v.is_finite())
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| {
            (a.min(v), b.max(v))
        });
    if !lo.is_finite() {
        return Axis {
            lo: -1.0,
            hi: 1.0,
            log: false,
        };
    }
    let pad = if hi > lo {
        0.05 * (hi - lo)
    } else {
        0.5 * lo.abs().max(1e-6)
    };
    Axis {
        lo: lo - pad,
        hi: hi + pad,
        log: false,
    }
}

pub fn dashed_vertical(img: &mut RgbImage, x: i64, y_top: i64, y_bot: i64, c: Rgb<u8>, dash: i64) {
    let mut y = y_top;
    while y < y_bot {
        let end = (y + dash).min(y_bot);
        line(img, (x, y), (x, end), c);
        line(img, (x + 1, y), (x + 1, end), c);
        y += 2 * dash;
    }
}

/// Draws the scatter into a PNG at `path`.
pub fn render(
    records: &[CalibrationRecord],
    report: &CalibrationReport,
    path: &Path,
) -> Result<()> {
    let mut img = RgbImage::from_pixel(W, H, BG);
    let (x_lo, x_hi) = (LEFT, W as i64 - RIGHT);
    let (y_top, y_bot) = (TOP, H as i64 - BOTTOM);
    let xa = linear(
        records
            .iter()
            .map(|r| r.u)
            .chain([report.tau, report.initial_tau]),
    );
    let ya = linear(records.iter().map(|r| r.delta_e()).chain([0.0]));
    let px = |v: f64| x_lo + (xa.frac(v) * (x_hi - x_lo) as f64).round() as i64;
    let py = |v: f64| y_bot - (ya.frac(v) * (y_bot - y_top) as f64).round() as i64;
    for k in 0..=4 {
        let f = k as f64 / 4.0;
        let y = y_bot - (f * (y_bot - y_top) as f64) as i64;
        line(&mut img, (x_lo, y), (x_hi, y), GRID);
        let l = label(ya.value(f));
        text(&mut img, x_lo - 8 - 8 * l.len() as i64, y - 4, &l);
        let x = x_lo + (f * (x_hi - x_lo) as f64) as i64;
        line(&mut img, (x, y_bot), (x, y_bot + 4), AXIS);
        let l = label(xa.value(f));
        text(&mut img, x - 4 * l.len() as i64, y_bot + 10, &l);
    }
    // Δe = 0: above it cropping helped.
    line(&mut img, (x_lo, py(0.0)), (x_hi, py(0.0)), AXIS);
    line(&mut img, (x_lo, y_top), (x_lo, y_bot), AXIS);
    line(&mut img, (x_lo, y_bot), (x_hi, y_bot), AXIS);
    dashed_vertical(&mut img, px(report.initial_tau), y_top, y_bot, INITIAL, 6);
    dashed_vertical(&mut img, px(report.tau), y_top, y_bot, TAU, 1_000);
    for r in records {
        let c = if r.refined { POINT } else { INVALID };
        let (x, y) = (px(r.u), py(r.delta_e()));
        for dx in -2..=2 {
            for dy in -2..=2 {
                if dx * dx + dy * dy <= 5 {
                    put(&mut img, x + dx, y + dy, c);
                }
            }
        }
    }
    let title = format!(
        "U_t vs delta e = e_base - e_crop ({} samples, {} invalid)",
        report.samples, report.invalid_rollouts
    );
    text(&mut img, x_lo, 10, &title);
    let legend = format!(
        "red: tau* = {} (trigger rate {:.3}, budget {})   orange: initial tau (p70) = {}",
        label(report.tau),
        report.trigger_rate,
        report.budget,
        label(report.initial_tau)
    );
    text(&mut img, x_lo, 28, &legend);
    let xl = "U_t (eq. uncertainty, model action space)";
    text(
        &mut img,
        (x_lo + x_hi) / 2 - 4 * xl.len() as i64,
        H as i64 - 18,
        xl,
    );
    text(&mut img, 8, TOP - 16, "delta e");
    let tmp = path.with_extension("png.tmp");
    img.save_with_format(&tmp, image::ImageFormat::Png)
        .map_err(|e| Error::file(&tmp, e.to_string()))?;
    std::fs::rename(&tmp, path).map_err(|e| Error::io(path, e))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::offline::{calibrate_records, SampleId};

    #[test]
    fn scatter_marks_points_and_both_thresholds() {
        let recs: Vec<CalibrationRecord> = (0..20)
            .map(|i| CalibrationRecord {
                id: SampleId {
                    episode: 0,
                    frame: i,
                    index: i,
                },
                u: i as f64 * 0.01,
                e_base: 1.0,
                e_crop: 1.0 - (i as f64 - 10.0) * 0.02,
                e_base_one: None,
                refined: i != 3,
                invalid_reason: None,
            })
            .collect();
        let report = calibrate_records(&recs, 0.3).unwrap();
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("u_vs_delta_e.png");
        render(&recs, &report, &p).unwrap();
        let img = image::open(&p).unwrap().to_rgb8();
        assert_eq!(img.dimensions(), (W, H));
        let count = |c: Rgb<u8>| img.pixels().filter(|p| **p == c).count();
        assert!(count(POINT) >= 19 * 9, "{} point pixels", count(POINT));
        assert!(count(INVALID) >= 9);
        // τ* is a solid line over the plot's height, the initial τ a dashed one.
        assert!(count(TAU) >= (H as usize - 112), "{}", count(TAU));
        assert!(count(INITIAL) >= 100);
    }
}

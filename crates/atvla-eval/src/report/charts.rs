//! The report's charts: success per row, the distribution of U against τ*, U against the
//! effector's distance to the button.

use super::*;

/// success.png: success rate per row with its 95 % interval.
pub(crate) fn success_chart(rows: &[Row], path: &Path) -> Result<()> {
    const W: u32 = 900;
    const H: u32 = 360;
    let (left, right, top, bottom) = (64i64, 24i64, 36i64, 64i64);
    let mut img = image::RgbImage::from_pixel(W, H, BG);
    let (y_top, y_bot) = (top, H as i64 - bottom);
    let py = |v: f64| y_bot - (v.clamp(0.0, 1.0) * (y_bot - y_top) as f64).round() as i64;
    for k in 0..=4 {
        let f = k as f64 / 4.0;
        line(&mut img, (left, py(f)), (W as i64 - right, py(f)), GRID);
        let l = format!("{:.2}", f);
        text(&mut img, left - 8 - 8 * l.len() as i64, py(f) - 4, &l);
    }
    line(&mut img, (left, y_top), (left, y_bot), AXIS);
    line(&mut img, (left, y_bot), (W as i64 - right, y_bot), AXIS);
    text(
        &mut img,
        left,
        12,
        "closed-loop success, 95 % Wilson interval",
    );
    let slot = (W as i64 - right - left) / rows.len().max(1) as i64;
    let bar = Rgb([31, 119, 180]);
    let whisker = Rgb([214, 39, 40]);
    for (i, r) in rows.iter().enumerate() {
        let x0 = left + i as i64 * slot + slot / 4;
        let x1 = x0 + slot / 2;
        let s = &r.summary;
        for x in x0..x1 {
            for y in py(s.success_rate)..y_bot {
                put(&mut img, x, y, bar);
            }
        }
        let xc = (x0 + x1) / 2;
        let (lo, hi) = (py(s.success_ci95.0), py(s.success_ci95.1));
        line(&mut img, (xc, hi), (xc, lo), whisker);
        line(&mut img, (xc - 6, hi), (xc + 6, hi), whisker);
        line(&mut img, (xc - 6, lo), (xc + 6, lo), whisker);
        let name: String = r.key.chars().take((slot / 8) as usize).collect();
        text(&mut img, xc - 4 * name.len() as i64, y_bot + 10, &name);
        let v = format!("{:.2}", s.success_rate);
        text(&mut img, xc - 4 * v.len() as i64, y_bot + 26, &v);
    }
    img.save(path)
        .with_context(|| format!("writing {}", path.display()))
}

/// uncertainty.png: the histogram of `U_t` over AtVLA's closed-loop calls, τ marked.
pub(crate) fn histogram(us: &[f64], tau: f64, path: &Path) -> Result<()> {
    const W: u32 = 900;
    const H: u32 = 320;
    const BINS: usize = 30;
    let (left, right, top, bottom) = (64i64, 24i64, 36i64, 40i64);
    let mut img = image::RgbImage::from_pixel(W, H, BG);
    let hi = us.iter().copied().fold(tau, f64::max).max(1e-12) * 1.05;
    let mut counts = [0usize; BINS];
    for &u in us {
        counts[((u / hi * BINS as f64) as usize).min(BINS - 1)] += 1;
    }
    let top_count = counts.iter().copied().max().unwrap_or(0).max(1);
    let (x_lo, x_hi, y_top, y_bot) = (left, W as i64 - right, top, H as i64 - bottom);
    let px = |u: f64| x_lo + (u / hi * (x_hi - x_lo) as f64).round() as i64;
    for k in 0..=4 {
        let f = k as f64 / 4.0;
        let y = y_bot - (f * (y_bot - y_top) as f64) as i64;
        line(&mut img, (x_lo, y), (x_hi, y), GRID);
        let l = format!("{}", (f * top_count as f64).round());
        text(&mut img, x_lo - 8 - 8 * l.len() as i64, y - 4, &l);
        let x = x_lo + (f * (x_hi - x_lo) as f64) as i64;
        let l = label(f * hi);
        text(&mut img, x - 4 * l.len() as i64, y_bot + 10, &l);
    }
    let bw = (x_hi - x_lo) / BINS as i64;
    for (b, &c) in counts.iter().enumerate() {
        let h = (c as f64 / top_count as f64 * (y_bot - y_top) as f64).round() as i64;
        for x in x_lo + b as i64 * bw + 1..x_lo + (b as i64 + 1) * bw {
            for y in y_bot - h..y_bot {
                put(&mut img, x, y, Rgb([31, 119, 180]));
            }
        }
    }
    line(&mut img, (x_lo, y_top), (x_lo, y_bot), AXIS);
    line(&mut img, (x_lo, y_bot), (x_hi, y_bot), AXIS);
    crate::scatter::dashed_vertical(&mut img, px(tau), y_top, y_bot, crate::scatter::TAU, 1_000);
    let above = us.iter().filter(|&&u| u > tau).count();
    let title = format!(
        "U_t over {} AtVLA calls; red: tau = {} ({} above)",
        us.len(),
        label(tau),
        above
    );
    text(&mut img, x_lo, 12, &title);
    img.save(path)
        .with_context(|| format!("writing {}", path.display()))
}

/// u_vs_distance.png: U_t of every call of the τ* row against the effector's distance to the
/// red plate's centre, fired calls in red, τ* dashed.
pub(crate) fn u_vs_distance(episodes: &[Episode], tau: f64, path: &Path) -> Result<()> {
    const W: u32 = 900;
    const H: u32 = 360;
    let (left, right, top, bottom) = (64i64, 24i64, 36i64, 40i64);
    let pts: Vec<(f64, f64, bool)> = episodes
        .iter()
        .flat_map(|e| &e.calls)
        .filter_map(|c| c.uncertainty.map(|u| (c.plate_distance_px, u, c.fired)))
        .collect();
    let mut img = image::RgbImage::from_pixel(W, H, BG);
    let x_hi = pts.iter().map(|p| p.0).fold(50.0, f64::max) * 1.02;
    let u_hi = pts.iter().map(|p| p.1).fold(tau, f64::max).max(1e-12) * 1.05;
    let (x0, x1, y0, y1) = (left, W as i64 - right, top, H as i64 - bottom);
    let px = |d: f64| x0 + (d / x_hi * (x1 - x0) as f64).round() as i64;
    let py = |u: f64| y1 - (u / u_hi * (y1 - y0) as f64).round() as i64;
    for k in 0..=4 {
        let f = k as f64 / 4.0;
        line(&mut img, (x0, py(f * u_hi)), (x1, py(f * u_hi)), GRID);
        let l = label(f * u_hi);
        text(&mut img, x0 - 8 - 8 * l.len() as i64, py(f * u_hi) - 4, &l);
        let l = format!("{:.0}", f * x_hi);
        text(&mut img, px(f * x_hi) - 4 * l.len() as i64, y1 + 10, &l);
    }
    line(&mut img, (x0, y0), (x0, y1), AXIS);
    line(&mut img, (x0, y1), (x1, y1), AXIS);
    let (blue, red) = (Rgb([31, 119, 180]), Rgb([214, 39, 40]));
    for &(d, u, fired) in &pts {
        let (cx, cy) = (px(d), py(u));
        for dx in -2..=2 {
            for dy in -2..=2 {
                put(&mut img, cx + dx, cy + dy, if fired { red } else { blue });
            }
        }
    }
    let yt = py(tau);
    let mut x = x0;
    while x < x1 {
        line(
            &mut img,
            (x, yt),
            ((x + 6).min(x1), yt),
            crate::scatter::TAU,
        );
        x += 12;
    }
    let title = format!(
        "U_t against the distance to the red plate's centre (px at 448), {} AtVLA calls at tau* = {}; red: fired",
        pts.len(),
        label(tau)
    );
    text(&mut img, x0, 12, &title);
    img.save(path)
        .with_context(|| format!("writing {}", path.display()))
}

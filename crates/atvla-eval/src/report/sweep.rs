//! The closed-loop τ sweep: AtVLA's success against its trigger rate as τ moves through the
//! quantiles of `U_t`, each point beside a random gate at the trigger rate it reached. It asks
//! the gate's question (is U better than chance at choosing *when* to refine?) at the trigger
//! rates the design names (15–45 % of calls), which the calibrated τ\* may not reach: τ\* is
//! chosen for the expected benefit of eq. threshold-selection and sits above every frame when
//! refinement never lowers the error.

use super::*;
use crate::stats::Paired;
use rows::RowRun;

/// The shares of the gate-never row's calls that each sweep τ leaves above it.
pub const SWEEP_FIRE_SHARES: [f64; 3] = [0.15, 0.30, 0.45];

/// One τ of the sweep: the U-gated row and the random gate at its closed-loop trigger rate.
#[derive(Debug, Serialize)]
pub(crate) struct SweepPoint {
    /// The share of the reference calls above `tau`.
    pub(crate) share: f64,
    pub(crate) tau: f64,
    pub(crate) gate: Summary,
    pub(crate) random: Summary,
    /// The share of each row's fired calls made over the red plate (within its radius of the
    /// centre): where the crop can decide the press.
    pub(crate) gate_fired_over_plate: Option<f64>,
    pub(crate) random_fired_over_plate: Option<f64>,
    /// U gate against the random gate, episode by episode.
    pub(crate) paired: Option<Paired>,
}

/// The τ that leaves a share `share` of `us` strictly above it: with k = round(share · n),
/// midway between the k-th and the (k + 1)-th largest, so exactly k lie above unless ties
/// straddle it (then the tie is left below); k = 0 gives the largest itself. `None` without a
/// finite U or for a share outside [0, 1].
pub fn tau_for_share(us: &[f64], share: f64) -> Option<f64> {
    if !(0.0..=1.0).contains(&share) {
        return None;
    }
    let mut v: Vec<f64> = us.iter().copied().filter(|u| u.is_finite()).collect();
    if v.is_empty() {
        return None;
    }
    v.sort_by(|a, b| b.total_cmp(a));
    let above = (share * v.len() as f64).round() as usize;
    Some(match above {
        0 => v[0],
        k if k >= v.len() => v[v.len() - 1] - 1e-9_f64.max(v[v.len() - 1].abs() * 1e-9),
        // Between the k-th largest and the next: exactly k values above.
        k => 0.5 * (v[k - 1] + v[k]),
    })
}

/// The U_t of every call of a row (those with K ≥ 2 samples).
pub(crate) fn call_us(row: &Row) -> Vec<f64> {
    row.episodes
        .iter()
        .flat_map(|e| &e.calls)
        .filter_map(|c| c.uncertainty)
        .collect()
}

/// The share of `episodes`' fired calls whose effector was over the red plate (`None`
/// without a fired call).
pub(crate) fn fired_over_plate(episodes: &[Episode]) -> Option<f64> {
    let fired: Vec<f64> = episodes
        .iter()
        .flat_map(|e| &e.calls)
        .filter(|c| c.fired)
        .map(|c| c.plate_distance_px)
        .collect();
    let over = fired
        .iter()
        .filter(|&&d| d <= atvla_sim::scene::PLATE_RADIUS_PX)
        .count();
    (!fired.is_empty()).then(|| over as f64 / fired.len() as f64)
}

/// Runs the sweep on `seeds`: for each of [`SWEEP_FIRE_SHARES`], τ from the U of the
/// gate-never row's calls (the policy the gate starts from), the AtVLA model at that τ, then a
/// random gate at the trigger rate it had. Empty without an AtVLA model or a gate-never row.
pub(crate) fn sweep(
    c: &ReportConfig,
    m: &Manifest,
    rows: &[Row],
    seeds: &[u64],
) -> Result<Vec<SweepPoint>> {
    let (Some(e), Some(never)) = (
        m.entry(Mode::Atvla),
        rows.iter().find(|r| r.key == "atvla-never"),
    ) else {
        return Ok(Vec::new());
    };
    let us = call_us(never);
    let mut points = Vec::new();
    for share in SWEEP_FIRE_SHARES {
        let Some(tau) = tau_for_share(&us, share) else {
            continue;
        };
        let pct = (share * 100.0).round();
        let gate = RowRun {
            key: format!("sweep-u{pct:02}"),
            label: format!("AtVLA, τ with {pct} % of calls above"),
            mode: Mode::Atvla,
            crop: CropSource::Policy,
            overrides: Overrides {
                gate: Some(Gate::Above(tau)),
                ..Overrides::default()
            },
            random_gate: None,
            filmstrips: 0,
        }
        .evaluate(c, e, seeds)?;
        let random = RowRun {
            key: format!("sweep-random{pct:02}"),
            label: format!("AtVLA, random gate at that row's rate ({pct} %)"),
            mode: Mode::Atvla,
            crop: CropSource::Policy,
            overrides: Overrides::default(),
            random_gate: Some(gate.summary.trigger_rate),
            filmstrips: 0,
        }
        .evaluate(c, e, seeds)?;
        let paired = crate::stats::paired(&gate.successes(), &random.successes(), 10_000, 17);
        points.push(SweepPoint {
            share,
            tau,
            gate_fired_over_plate: fired_over_plate(&gate.episodes),
            random_fired_over_plate: fired_over_plate(&random.episodes),
            gate: gate.summary,
            random: random.summary,
            paired,
        });
    }
    Ok(points)
}

/// The sweep's table: each τ, the trigger rate it reached, both gates' success and their test.
pub(crate) fn sweep_table(points: &[SweepPoint]) -> String {
    let mut t = String::from(
        "| τ | calls above τ (gate never) | trigger rate | fired over the plate, U / random | success, U gate | 95 % CI | success, random gate at that rate | 95 % CI | only U | only random | difference | 95 % bootstrap CI | exact McNemar p |\n\
         |---:|---:|---:|---:|---:|---|---:|---|---:|---:|---:|---|---:|\n",
    );
    for p in points {
        let (g, r) = (&p.gate, &p.random);
        let test = p
            .paired
            .as_ref()
            .map_or("| - | - | - | - | - |".into(), |x| {
                format!(
                    "| {} | {} | {:+.3} | [{:+.3}, {:+.3}] | {:.4} |",
                    x.only_a,
                    x.only_b,
                    x.difference,
                    x.difference_ci95.0,
                    x.difference_ci95.1,
                    x.p_value
                )
            });
        let _ = writeln!(
            t,
            "| {} | {:.2} | {:.2} | {} / {} | {} / {} | [{:.2}, {:.2}] | {} / {} | [{:.2}, {:.2}] {}",
            label(p.tau),
            p.share,
            g.trigger_rate,
            share_text(p.gate_fired_over_plate),
            share_text(p.random_fired_over_plate),
            g.successes,
            g.episodes,
            g.success_ci95.0,
            g.success_ci95.1,
            r.successes,
            r.episodes,
            r.success_ci95.0,
            r.success_ci95.1,
            test
        );
    }
    t
}

fn share_text(v: Option<f64>) -> String {
    v.map_or("-".into(), |x| format!("{x:.2}"))
}

/// tau_sweep.png: success against trigger rate for the U gate (blue) and the random gate
/// (orange), each with its 95 % interval; both curves start at the gate-never row (rate 0) and
/// end at the forced row (rate 1); τ\*'s point circled in red.
pub(crate) fn sweep_chart(points: &[SweepPoint], rows: &[Row], path: &Path) -> Result<()> {
    const W: u32 = 900;
    const H: u32 = 420;
    let (left, right, top, bottom) = (64i64, 24i64, 52i64, 44i64);
    let find = |k: &str| rows.iter().find(|r| r.key == k).map(|r| &r.summary);
    let mut u_curve: Vec<&Summary> = Vec::new();
    let mut r_curve: Vec<&Summary> = Vec::new();
    if let Some(s) = find("atvla-never") {
        u_curve.push(s);
        r_curve.push(s);
    }
    if let (Some(a), Some(b)) = (find("atvla"), find("atvla-random")) {
        u_curve.push(a);
        r_curve.push(b);
    }
    for p in points {
        u_curve.push(&p.gate);
        r_curve.push(&p.random);
    }
    if let Some(s) = find("atvla-forced") {
        u_curve.push(s);
        r_curve.push(s);
    }
    let by_rate =
        |v: &mut Vec<&Summary>| v.sort_by(|a, b| a.trigger_rate.total_cmp(&b.trigger_rate));
    by_rate(&mut u_curve);
    by_rate(&mut r_curve);
    let y_hi = u_curve
        .iter()
        .chain(&r_curve)
        .map(|s| s.success_ci95.1)
        .fold(0.1, f64::max);
    let y_hi = ((y_hi + 0.05) * 10.0).ceil() / 10.0;
    let mut img = image::RgbImage::from_pixel(W, H, BG);
    let (x0, x1, y0, y1) = (left, W as i64 - right, top, H as i64 - bottom);
    let px = |r: f64| x0 + (r.clamp(0.0, 1.0) * (x1 - x0) as f64).round() as i64;
    let py = |s: f64| y1 - ((s / y_hi).clamp(0.0, 1.0) * (y1 - y0) as f64).round() as i64;
    // Success gridlines every 0.1 (every 0.2 above 0.6), trigger rate every 0.25.
    let tenths = (y_hi * 10.0).round() as i64;
    let every = if tenths > 6 { 2 } else { 1 };
    for k in (0..=tenths).step_by(every) {
        let v = k as f64 / 10.0;
        line(&mut img, (x0, py(v)), (x1, py(v)), GRID);
        let l = format!("{v:.1}");
        text(&mut img, x0 - 8 - 8 * l.len() as i64, py(v) - 4, &l);
    }
    for k in 0..=4 {
        let f = k as f64 / 4.0;
        let l = format!("{f:.2}");
        text(&mut img, px(f) - 4 * l.len() as i64, y1 + 10, &l);
    }
    line(&mut img, (x0, y0), (x0, y1), AXIS);
    line(&mut img, (x0, y1), (x1, y1), AXIS);
    let blue = Rgb([31, 119, 180]);
    let orange = crate::scatter::INITIAL;
    for (curve, colour, dx) in [(&r_curve, orange, 3i64), (&u_curve, blue, -3)] {
        for w in curve.windows(2) {
            let (a, b) = (w[0], w[1]);
            line(
                &mut img,
                (px(a.trigger_rate), py(a.success_rate)),
                (px(b.trigger_rate), py(b.success_rate)),
                colour,
            );
        }
        for s in curve.iter() {
            let x = px(s.trigger_rate) + dx;
            line(
                &mut img,
                (x, py(s.success_ci95.1)),
                (x, py(s.success_ci95.0)),
                colour,
            );
            for ddx in -3..=3 {
                for ddy in -3..=3 {
                    put(&mut img, x + ddx, py(s.success_rate) + ddy, colour);
                }
            }
        }
    }
    if let Some(s) = find("atvla") {
        let (cx, cy) = (px(s.trigger_rate) - 3, py(s.success_rate));
        for a in 0..64 {
            let t = a as f64 / 64.0 * std::f64::consts::TAU;
            let (x, y) = (
                cx + (8.0 * t.cos()).round() as i64,
                cy + (8.0 * t.sin()).round() as i64,
            );
            put(&mut img, x, y, crate::scatter::TAU);
        }
    }
    text(
        &mut img,
        x0,
        12,
        "closed-loop success against trigger rate, 95 % Wilson intervals",
    );
    text(
        &mut img,
        x0,
        28,
        "blue: U gate (tau at quantiles of U); orange: random gate at the same rate; red ring: tau*",
    );
    img.save(path)
        .with_context(|| format!("writing {}", path.display()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tau_for_share_leaves_that_share_above() {
        let us: Vec<f64> = (0..200).map(|i| f64::from(i) * 0.01).collect();
        for share in [0.0, 0.15, 0.30, 0.45, 1.0] {
            let t = tau_for_share(&us, share).unwrap();
            let above = us.iter().filter(|&&u| u > t).count();
            assert_eq!(above, (share * 200.0).round() as usize, "share {share}");
        }
        // Ties: τ between distinct values only, so a tie is all in or all out.
        let tied = [1.0, 1.0, 1.0, 0.5];
        let t = tau_for_share(&tied, 0.25).unwrap();
        assert_eq!(tied.iter().filter(|&&u| u > t).count(), 0);
        let t = tau_for_share(&tied, 0.75).unwrap();
        assert_eq!(tied.iter().filter(|&&u| u > t).count(), 3);
        assert_eq!(tau_for_share(&[f64::NAN], 0.3), None);
        assert_eq!(tau_for_share(&[1.0], 1.5), None);
        assert_eq!(tau_for_share(&[], 0.3), None);
    }
}

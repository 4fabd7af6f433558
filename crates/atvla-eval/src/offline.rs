//! Offline scoring of a policy against recorded actions: the per-sample error reduction of crop
//! refinement for threshold calibration (Appendix "Threshold Calibration", `Δe_t = e_base −
//! e_crop` and eq. threshold-selection), and the action error of each policy variant for
//! `atvla eval offline`.
//!
//! **The error.** `e_t` is the near-term translational action error: the mean over the first `h`
//! actions (`h` = the embodiment's executed horizon) and the translational dims `D_tr` of
//! `|a_pred − a_gt|`, an L1 (mean absolute) error in the model's normalised action space, the
//! space the model predicts in (delta actions, z-scored by the run's norm stats). That is the
//! space `U_t` is computed in (eq. uncertainty-app), so `τ` and `Δe` are read on the one scale the
//! gate sees, and the normalisation weighs Δx, Δy, Δz alike whatever the robot's units; in robot
//! space the same error is this one rescaled per dim by the normalisation's scale (the action std
//! under z-scoring). The paper does not name
//! the norm; L1 has the per-element mean form of `U_t` and is not dominated by a rare outlier.
//! Chunk steps past the episode's end (LeRobot `action_is_pad`) are left out.

use std::path::Path;

use atvla::policy::atvla::PolicyOutput;
use atvla::policy::calibrate::{calibrate, Calibration, CalibrationSample};
use atvla_embodiment::{AtvlaParams, Embodiment, EmbodimentSpec, PRESETS};
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use atvla_train::data::Targets;

/// Which part of a chunk an error covers.
#[derive(Debug, Clone, PartialEq)]
pub struct ErrorWindow {
    /// Leading chunk steps (`h` for the near-term error, `H` for the whole chunk).
    pub steps: usize,
    /// Action dims (`D_tr`, or every dim of the embodiment).
    pub dims: Vec<usize>,
}

/// Mean `|pred − target|` over the window's steps that are not padding and its dims.
/// `pred` is `[H, pred_width]` (the model's padded width), `target` `[H, target_width]`.
pub fn mean_abs_error(
    pred: &[f32],
    pred_width: usize,
    target: &[f32],
    target_width: usize,
    is_pad: &[bool],
    window: &ErrorWindow,
) -> Result<f64> {
    let bad = |m: String| Err(Error::Mismatch(format!("action error: {m}")));
    if pred_width == 0 || target_width == 0 || window.dims.is_empty() {
        return bad("empty action rows or no dims".into());
    }
    let horizon = target.len() / target_width;
    if target.len() != horizon * target_width || pred.len() < horizon * pred_width {
        return bad(format!(
            "{} predicted values at width {pred_width} against {} recorded at width \
             {target_width}",
            pred.len(),
            target.len()
        ));
    }
    if let Some(&d) = window
        .dims
        .iter()
        .find(|&&d| d >= target_width || d >= pred_width)
    {
        return bad(format!("dim {d} is outside the {target_width} action dims"));
    }
    let (mut sum, mut n) = (0.0f64, 0usize);
    for j in 0..window.steps.min(horizon) {
        if is_pad.get(j).copied().unwrap_or(false) {
            continue;
        }
        for &d in &window.dims {
            sum += (pred[j * pred_width + d] as f64 - target[j * target_width + d] as f64).abs();
            n += 1;
        }
    }
    if n == 0 {
        return bad(format!(
            "every one of the first {} chunk steps is padding",
            window.steps
        ));
    }
    Ok(sum / n as f64)
}

/// The two windows every sample is scored on.
#[derive(Debug, Clone, PartialEq)]
pub struct Scoring {
    /// `h` steps × `D_tr`: `e_t` of the paper.
    pub near_term: ErrorWindow,
    /// The whole chunk × every action dim of the embodiment.
    pub full_chunk: ErrorWindow,
    /// The model's padded action width.
    pub model_width: usize,
    /// The embodiment's action dims (the width of [`Targets::actions`]).
    pub action_dim: usize,
}

impl Scoring {
    pub fn new(
        h: usize,
        dims: &[usize],
        horizon: usize,
        action_dim: usize,
        model_width: usize,
    ) -> Self {
        Self {
            near_term: ErrorWindow {
                steps: h,
                dims: dims.to_vec(),
            },
            full_chunk: ErrorWindow {
                steps: horizon,
                dims: (0..action_dim).collect(),
            },
            model_width,
            action_dim,
        }
    }

    fn error(&self, pred: &[f32], t: &Targets, w: &ErrorWindow) -> Result<f64> {
        mean_abs_error(
            pred,
            self.model_width,
            &t.actions,
            self.action_dim,
            &t.action_is_pad,
            w,
        )
    }
}

/// Where a sample comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct SampleId {
    pub episode: i64,
    pub frame: i64,
    pub index: i64,
}

/// One calibration sample: both paths of one step (one line of `samples.jsonl`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CalibrationRecord {
    #[serde(flatten)]
    pub id: SampleId,
    /// `U_t` (eq. uncertainty-app).
    pub u: f64,
    /// Near-term translational error of the base path (the mean of the K chunks).
    pub e_base: f64,
    /// The same error of the crop-refined chunk; `= e_base` when the rollout was invalid.
    pub e_crop: f64,
    /// The error of the first of the K base chunks, drawn with the noise the refined chunk
    /// reuses (`e_base_one − e_crop` compares one sample with one sample, like for like;
    /// `e_base − e_crop` is what the gate trades); `= e_base` when the rollout was invalid.
    #[serde(default)]
    pub e_base_one: Option<f64>,
    /// Whether refinement ran (false: invalid rollout, the crop path fell back to the base).
    pub refined: bool,
    /// Why the rollout was invalid (Appendix "Invalid Rollout Handling").
    pub invalid_reason: Option<String>,
}

impl CalibrationRecord {
    /// `Δe_t = e_base − e_crop` (positive: cropping helps).
    pub fn delta_e(&self) -> f64 {
        self.e_base - self.e_crop
    }
}

/// Scores one policy call made with the gate forced open (`Gate::Always`): the diagnostics carry
/// the base chunk beside the refined one, so both paths come from one call on one cached prefix
/// and one noise draw. An invalid rollout makes the crop path the base path (`Δe = 0`).
pub fn score_forced(
    id: SampleId,
    out: &PolicyOutput,
    targets: &Targets,
    scoring: &Scoring,
) -> Result<CalibrationRecord> {
    let d = &out.diagnostics;
    let u = d.uncertainty.ok_or_else(|| {
        Error::Config("calibration needs U_t: sample K ≥ 2 chunks (--samples)".into())
    })?;
    let w = &scoring.near_term;
    let (base, crop) = match (&d.base_actions, d.refined) {
        (Some(base), true) => (base.as_slice(), Some(out.actions.as_slice())),
        _ => (out.actions.as_slice(), None),
    };
    let e_base = scoring.error(base, targets, w)?;
    let e_base_one = match (&d.base_first_sample, crop) {
        (Some(first), Some(_)) => Some(scoring.error(first, targets, w)?),
        _ => Some(e_base),
    };
    let e_crop = match crop {
        Some(c) => scoring.error(c, targets, w)?,
        None => e_base,
    };
    let invalid_reason = crop.is_none().then(|| {
        d.invalid_reason
            .as_ref()
            .map_or_else(|| "refinement did not run".to_string(), |r| r.to_string())
    });
    Ok(CalibrationRecord {
        id,
        u,
        e_base,
        e_crop,
        e_base_one,
        refined: crop.is_some(),
        invalid_reason,
    })
}

/// `calibration.json`: the calibrated gate and what it was measured on.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct CalibrationReport {
    /// `τ*` (eq. threshold-selection); refine iff `U_t > τ*`.
    pub tau: f64,
    /// `Pr(U > τ*)` on the calibration set.
    pub trigger_rate: f64,
    /// `E[Δe · 1(U > τ*)]`.
    pub expected_benefit: f64,
    pub fired: usize,
    /// The 70th-percentile initial threshold, its trigger rate and benefit.
    pub initial_tau: f64,
    pub initial_trigger_rate: f64,
    pub initial_benefit: f64,
    pub budget: f64,
    pub samples: usize,
    /// Samples whose rollout was invalid (their `Δe` is 0).
    pub invalid_rollouts: usize,
    /// `E[e_base]`, `E[e_crop]` and `E[Δe]` over all samples (refining every step).
    pub mean_e_base: f64,
    pub mean_e_crop: f64,
    pub mean_delta_e: f64,
}

impl CalibrationReport {
    fn from_calibration(c: Calibration, records: &[CalibrationRecord], budget: f64) -> Self {
        let n = records.len() as f64;
        let mean = |f: &dyn Fn(&CalibrationRecord) -> f64| records.iter().map(f).sum::<f64>() / n;
        Self {
            tau: c.tau,
            trigger_rate: c.trigger_rate,
            expected_benefit: c.expected_benefit,
            fired: c.fired,
            initial_tau: c.initial_tau,
            initial_trigger_rate: c.initial_trigger_rate,
            initial_benefit: c.initial_benefit,
            budget,
            samples: records.len(),
            invalid_rollouts: records.iter().filter(|r| !r.refined).count(),
            mean_e_base: mean(&|r| r.e_base),
            mean_e_crop: mean(&|r| r.e_crop),
            mean_delta_e: mean(&|r| r.delta_e()),
        }
    }
}

/// One U_t decile of the calibration samples: how much refinement changed the near-term error.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct UDecile {
    /// The decile's U_t range `[lo, hi]` and its sample count.
    pub u_lo: f64,
    pub u_hi: f64,
    pub samples: usize,
    /// Mean `e_base − e_crop` (the K-mean against the refined chunk: what the gate trades) and
    /// its 95 % bootstrap interval.
    pub delta_e_gate: f64,
    pub delta_e_gate_ci95: (f64, f64),
    /// Mean `e_base_one − e_crop` (one sample against one sample, the same noise: like for
    /// like) and its interval; `None` for records without the first sample's error.
    pub delta_e_one: Option<f64>,
    pub delta_e_one_ci95: Option<(f64, f64)>,
}

/// What the held-out samples say about the gate, before any closed loop.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct GateEvidence {
    pub deciles: Vec<UDecile>,
    /// AUROC of U_t for "refinement helped" (`Δe > 0`, the gate's comparison); 0.5 is chance.
    pub auroc_gate: Option<f64>,
    /// The same for the like-for-like `Δe`.
    pub auroc_one: Option<f64>,
    /// `(trigger rate, E[Δe · 1(U > τ)])` at τ = each U quantile (0, 5, …, 100 % fired), with
    /// `E[Δe]·rate`, what a random gate at that rate gains.
    pub benefit_curve: Vec<(f64, f64, f64)>,
}

/// Δe by U decile (both comparisons, bootstrap intervals seeded by `seed`), the AUROC of U for
/// Δe > 0, and the expected benefit against the trigger rate beside the random-selection line.
pub fn gate_evidence(records: &[CalibrationRecord], seed: u64) -> GateEvidence {
    use crate::stats::{auroc, bootstrap_mean_ci};
    let mut r: Vec<&CalibrationRecord> = records.iter().filter(|r| r.u.is_finite()).collect();
    r.sort_by(|a, b| a.u.total_cmp(&b.u));
    let n = r.len();
    let one = |x: &CalibrationRecord| x.e_base_one.map(|e| e - x.e_crop);
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    let deciles = (0..10)
        .filter_map(|d| {
            let part = &r[d * n / 10..(d + 1) * n / 10];
            let first = part.first()?;
            let gate: Vec<f64> = part.iter().map(|x| x.delta_e()).collect();
            let ones: Option<Vec<f64>> = part.iter().map(|x| one(x)).collect();
            Some(UDecile {
                u_lo: first.u,
                u_hi: part.last().map_or(first.u, |x| x.u),
                samples: part.len(),
                delta_e_gate: mean(&gate),
                delta_e_gate_ci95: bootstrap_mean_ci(&gate, 2000, seed ^ d as u64),
                delta_e_one: ones.as_deref().map(mean),
                delta_e_one_ci95: ones
                    .as_deref()
                    .map(|v| bootstrap_mean_ci(v, 2000, seed ^ (d as u64 + 100))),
            })
        })
        .collect();
    let us: Vec<f64> = r.iter().map(|x| x.u).collect();
    let auroc_gate = auroc(
        &us,
        &r.iter().map(|x| x.delta_e() > 0.0).collect::<Vec<_>>(),
    );
    let auroc_one = r
        .iter()
        .map(|x| one(x).map(|d| d > 0.0))
        .collect::<Option<Vec<bool>>>()
        .and_then(|l| auroc(&us, &l));
    let total: f64 = r.iter().map(|x| x.delta_e()).sum();
    let benefit_curve = (0..=20)
        .map(|k| {
            // The top `m` samples by U fire.
            let m = (k * n) / 20;
            let gain: f64 = r[n - m..].iter().map(|x| x.delta_e()).sum();
            let rate = m as f64 / n.max(1) as f64;
            (rate, gain / n.max(1) as f64, total / n.max(1) as f64 * rate)
        })
        .collect();
    GateEvidence {
        deciles,
        auroc_gate,
        auroc_one,
        benefit_curve,
    }
}

/// `τ*` under the trigger budget from the scored samples (eq. threshold-selection over
/// `(U_t, Δe_t)`).
pub fn calibrate_records(records: &[CalibrationRecord], budget: f64) -> Result<CalibrationReport> {
    let samples: Vec<CalibrationSample> = records
        .iter()
        .map(|r| CalibrationSample {
            u: r.u,
            delta_e: r.delta_e(),
        })
        .collect();
    let c = calibrate(&samples, budget)?;
    Ok(CalibrationReport::from_calibration(c, records, budget))
}

/// One sample scored under one policy variant.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ModeRecord {
    #[serde(flatten)]
    pub id: SampleId,
    pub near_term: f64,
    pub full_chunk: f64,
    pub u: Option<f64>,
    pub fired: bool,
    pub refined: bool,
}

/// Scores the chunk a policy returned (whichever path its gate chose).
pub fn score(
    id: SampleId,
    out: &PolicyOutput,
    targets: &Targets,
    scoring: &Scoring,
) -> Result<ModeRecord> {
    let d = &out.diagnostics;
    Ok(ModeRecord {
        id,
        near_term: scoring.error(&out.actions, targets, &scoring.near_term)?,
        full_chunk: scoring.error(&out.actions, targets, &scoring.full_chunk)?,
        u: d.uncertainty,
        fired: d.fired,
        refined: d.refined,
    })
}

/// One row of the `eval offline` table.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ModeSummary {
    pub mode: String,
    pub samples: usize,
    /// Mean near-term translational error (`e_t`).
    pub near_term_error: f64,
    /// Mean error over the whole chunk and every action dim.
    pub full_chunk_error: f64,
    /// `τ` of the gate (mode atvla).
    pub tau: Option<f64>,
    /// Fraction of steps where `U_t > τ` (mode atvla).
    pub trigger_rate: Option<f64>,
    /// Fraction of steps whose returned chunk is the refined one.
    pub refined_rate: f64,
    /// Steps where the gate fired and the rollout was invalid.
    pub invalid_rollouts: usize,
}

/// Means over the scored samples of one variant; `tau` given for a gated variant.
pub fn summarize(mode: &str, tau: Option<f64>, records: &[ModeRecord]) -> Result<ModeSummary> {
    if records.is_empty() {
        return Err(Error::Config(format!("mode {mode}: no samples scored")));
    }
    let n = records.len() as f64;
    let mean = |f: &dyn Fn(&ModeRecord) -> f64| records.iter().map(f).sum::<f64>() / n;
    let fired = records.iter().filter(|r| r.fired).count();
    Ok(ModeSummary {
        mode: mode.to_string(),
        samples: records.len(),
        near_term_error: mean(&|r| r.near_term),
        full_chunk_error: mean(&|r| r.full_chunk),
        tau,
        trigger_rate: tau.map(|_| fired as f64 / n),
        refined_rate: mean(&|r| f64::from(u8::from(r.refined))),
        invalid_rollouts: records.iter().filter(|r| r.fired && !r.refined).count(),
    })
}

/// The summaries as a Markdown table.
pub fn table(rows: &[ModeSummary]) -> String {
    let mut s = String::from(
        "| mode | samples | near-term transl. error | full-chunk error | tau | trigger rate | \
         invalid rollouts |\n|---|---:|---:|---:|---:|---:|---:|\n",
    );
    for r in rows {
        let opt = |v: Option<f64>| v.map_or_else(|| "-".to_string(), |v| format!("{v:.4}"));
        s.push_str(&format!(
            "| {} | {} | {:.5} | {:.5} | {} | {} | {} |\n",
            r.mode,
            r.samples,
            r.near_term_error,
            r.full_chunk_error,
            opt(r.tau),
            opt(r.trigger_rate),
            r.invalid_rollouts
        ));
    }
    s
}

/// The embodiment's spec with the calibrated `τ` (and the `D_tr`, `h`, `K` it was calibrated
/// with), ready to be written as a JSON file that [`Embodiment::load`] reads back. A norm-stats
/// file the spec named is kept by path (absolute, so the copy can live anywhere); stats the
/// spec held inline stay inline.
pub fn calibrated_spec(spec: &EmbodimentSpec, params: AtvlaParams) -> Result<EmbodimentSpec> {
    let mut s = spec.clone();
    s.atvla = params;
    if let Some(p) = s.norm_stats_path.take() {
        let abs = std::fs::canonicalize(&p).map_err(|e| Error::io(&p, e))?;
        s.norm_stats = None;
        s.norm_stats_path = Some(abs);
    }
    // Validates the parameters against the spec.
    Embodiment::from_spec(s.clone())?;
    Ok(s)
}

/// Writes `spec` to `path` and reads it back through the embodiment loader. Refuses to replace a
/// built-in preset's file (or a verbatim copy of one): presets change by review, not by a run.
pub fn write_spec(spec: &EmbodimentSpec, path: &Path) -> Result<Embodiment> {
    if let Ok(existing) = std::fs::read_to_string(path) {
        let parsed: Option<EmbodimentSpec> = serde_json::from_str(&existing).ok();
        let is_preset = PRESETS.iter().any(|name| {
            atvla_embodiment::preset_json(name)
                .and_then(|j| serde_json::from_str::<EmbodimentSpec>(j).ok())
                .is_some_and(|p| Some(&p) == parsed.as_ref())
        });
        if is_preset {
            return Err(Error::Config(format!(
                "{} is a built-in embodiment preset: write the calibrated spec elsewhere \
                 (--spec-out)",
                path.display()
            )));
        }
    }
    let json = serde_json::to_string_pretty(spec).map_err(|e| Error::file(path, e.to_string()))?;
    std::fs::write(path, json + "\n").map_err(|e| Error::io(path, e))?;
    Ok(Embodiment::from_json_file(path)?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use atvla::policy::atvla::Diagnostics;
    use atvla::policy::InvalidRollout;
    use atvla_embodiment::State;

    fn targets(actions: Vec<f32>, pads: Vec<bool>) -> Targets {
        Targets {
            state: State {
                raw: vec![],
                model: vec![],
            },
            actions,
            action_is_pad: pads,
        }
    }

    const ID: SampleId = SampleId {
        episode: 0,
        frame: 0,
        index: 0,
    };

    #[test]
    fn error_on_hand_made_chunks() {
        // H = 3, two real dims, model width 4 (two padding dims that must be ignored).
        let target = vec![0.0, 0.0, 1.0, 1.0, 2.0, 2.0];
        let pred = vec![
            0.5, -1.0, 9.0, 9.0, //
            1.0, 2.0, 9.0, 9.0, //
            2.0, 2.0, 9.0, 9.0,
        ];
        let w = |steps, dims: &[usize]| ErrorWindow {
            steps,
            dims: dims.to_vec(),
        };
        let none = [false; 3];
        // First step, dim 0 only: |0.5 − 0|.
        let e = mean_abs_error(&pred, 4, &target, 2, &none, &w(1, &[0])).unwrap();
        assert_eq!(e, 0.5);
        // Two steps, both dims: (0.5 + 1 + 0 + 1) / 4.
        let e = mean_abs_error(&pred, 4, &target, 2, &none, &w(2, &[0, 1])).unwrap();
        assert_eq!(e, 0.625);
        // A window longer than the chunk is the whole chunk: 2.5 / 6.
        let e = mean_abs_error(&pred, 4, &target, 2, &none, &w(10, &[0, 1])).unwrap();
        assert!((e - 2.5 / 6.0).abs() < 1e-12);
        // A padded step is left out: steps 0 and 2 only, (0.5 + 1 + 0 + 0) / 4.
        let pads = [false, true, false];
        let e = mean_abs_error(&pred, 4, &target, 2, &pads, &w(3, &[0, 1])).unwrap();
        assert_eq!(e, 0.375);
        // Errors: all padding, a dim beyond the embodiment's, a short prediction.
        assert!(mean_abs_error(&pred, 4, &target, 2, &[true; 3], &w(3, &[0])).is_err());
        assert!(mean_abs_error(&pred, 4, &target, 2, &none, &w(1, &[2])).is_err());
        assert!(mean_abs_error(&pred[..8], 4, &target, 2, &none, &w(1, &[0])).is_err());
    }

    fn output(actions: Vec<f32>, base: Option<Vec<f32>>, u: f64) -> PolicyOutput {
        PolicyOutput {
            actions,
            horizon: 2,
            action_dim: 1,
            diagnostics: Diagnostics {
                uncertainty: Some(u),
                fired: true,
                refined: base.is_some(),
                base_actions: base,
                ..Default::default()
            },
        }
    }

    #[test]
    fn forced_scoring_reads_both_paths_and_falls_back_on_invalid_rollouts() {
        let scoring = Scoring::new(1, &[0], 2, 1, 1);
        let t = targets(vec![1.0, 5.0], vec![false, false]);
        // Refined: the base path is 0.4 off on the first step, the crop 0.1.
        let out = output(vec![1.1, 0.0], Some(vec![0.6, 0.0]), 0.25);
        let r = score_forced(ID, &out, &t, &scoring).unwrap();
        assert!((r.e_base - 0.4).abs() < 1e-6 && (r.e_crop - 0.1).abs() < 1e-6);
        assert!((r.delta_e() - 0.3).abs() < 1e-6);
        assert!(r.refined && r.invalid_reason.is_none() && r.u == 0.25);
        // Invalid rollout: the returned chunk is the base one; Δe = 0 and the reason is kept.
        let mut out = output(vec![0.6, 0.0], None, 0.5);
        out.diagnostics.invalid_reason = Some(InvalidRollout::NoFiniteCandidate);
        let r = score_forced(ID, &out, &t, &scoring).unwrap();
        assert!((r.e_base - 0.4).abs() < 1e-6);
        assert_eq!((r.delta_e(), r.refined), (0.0, false));
        assert!(r.invalid_reason.is_some());
        // Without U_t (K = 1) there is nothing to calibrate on.
        let mut out = output(vec![0.6, 0.0], None, 0.5);
        out.diagnostics.uncertainty = None;
        assert!(score_forced(ID, &out, &t, &scoring).is_err());
    }

    /// Records with the given `(U, Δe)`: `e_base = 1`, `e_crop = 1 − Δe` (an invalid rollout
    /// where `Δe` is `None`).
    fn records(xs: &[(f64, Option<f64>)]) -> Vec<CalibrationRecord> {
        xs.iter()
            .enumerate()
            .map(|(i, &(u, de))| CalibrationRecord {
                id: SampleId {
                    episode: 0,
                    frame: i as i64,
                    index: i as i64,
                },
                u,
                e_base: 1.0,
                e_crop: 1.0 - de.unwrap_or(0.0),
                e_base_one: None,
                refined: de.is_some(),
                invalid_reason: de.is_none().then(|| "no_finite_candidate".to_string()),
            })
            .collect()
    }

    #[test]
    fn known_answer_under_the_budget() {
        // Ten samples, U = 0.1 … 1.0. Cropping helps a lot on the four most uncertain steps'
        // neighbourhood, but the single largest gain needs the top four to fire:
        //   U:  0.1  0.2  0.3  0.4  0.5  0.6  0.7  0.8  0.9  1.0
        //   Δe: -.5  -.5  -.5  -.5  -.5   0   0.8  0.1  0.2  0.3   (U = 0.6 invalid: Δe = 0)
        // Unconstrained best: τ = 0.6 fires {0.7 … 1.0}: (0.8 + 0.1 + 0.2 + 0.3)/10 = 0.14, at a
        // trigger rate of 0.4 > 0.3. Under the budget (≤ 3 of 10): τ = 0.7 → 0.06,
        // τ = 0.8 → 0.05, τ = 0.9 → 0.03. So τ* = 0.7, rate 0.3, benefit 0.06.
        let de = [-0.5, -0.5, -0.5, -0.5, -0.5, f64::NAN, 0.8, 0.1, 0.2, 0.3];
        let xs: Vec<(f64, Option<f64>)> = de
            .iter()
            .enumerate()
            .map(|(i, &d)| (0.1 * (i + 1) as f64, (!d.is_nan()).then_some(d)))
            .collect();
        let rs = records(&xs);
        let unconstrained = calibrate_records(&rs, 1.0).unwrap();
        assert!((unconstrained.tau - 0.6).abs() < 1e-12);
        assert!((unconstrained.trigger_rate - 0.4).abs() < 1e-12);
        assert!((unconstrained.expected_benefit - 0.14).abs() < 1e-12);
        let c = calibrate_records(&rs, 0.3).unwrap();
        assert!((c.tau - 0.7).abs() < 1e-12, "{c:?}");
        assert!(c.trigger_rate <= 0.3);
        assert_eq!(c.fired, 3);
        assert!((c.expected_benefit - 0.06).abs() < 1e-12);
        assert_eq!((c.samples, c.invalid_rollouts), (10, 1));
        // The 70th percentile (0.73) fires the same three samples.
        assert!((c.initial_tau - 0.73).abs() < 1e-12);
        assert!((c.initial_benefit - 0.06).abs() < 1e-12);
        assert!((c.mean_e_base - 1.0).abs() < 1e-12);
        assert!((c.mean_delta_e - (-2.5 + 1.4) / 10.0).abs() < 1e-12);
        // A tighter budget moves τ* up to the best single firing: τ = 0.9 fires only U = 1.0.
        let c = calibrate_records(&rs, 0.1).unwrap();
        assert!((c.tau - 0.9).abs() < 1e-12 && c.fired == 1);
        // Cropping never helps: never fire.
        let rs = records(&[(0.1, Some(-0.1)), (0.2, None), (0.3, Some(-0.2))]);
        let c = calibrate_records(&rs, 0.3).unwrap();
        assert_eq!((c.tau, c.fired, c.expected_benefit), (0.3, 0, 0.0));
        assert!(calibrate_records(&[], 0.3).is_err());
        assert!(calibrate_records(&records(&[(0.1, Some(0.0))]), 1.5).is_err());
    }

    #[test]
    fn mode_summary_and_table() {
        let rec = |near, fired, refined| ModeRecord {
            id: ID,
            near_term: near,
            full_chunk: 2.0 * near,
            u: Some(0.1),
            fired,
            refined,
        };
        let rs = [
            rec(1.0, true, true),
            rec(2.0, true, false),
            rec(3.0, false, false),
            rec(2.0, false, false),
        ];
        let s = summarize("atvla", Some(0.05), &rs).unwrap();
        assert_eq!((s.samples, s.invalid_rollouts), (4, 1));
        assert_eq!((s.near_term_error, s.full_chunk_error), (2.0, 4.0));
        assert_eq!((s.trigger_rate, s.refined_rate), (Some(0.5), 0.25));
        let p = summarize("pi0", None, &rs).unwrap();
        assert_eq!(p.trigger_rate, None);
        let t = table(&[p, s]);
        assert_eq!(t.lines().count(), 4);
        assert!(
            t.contains("| atvla | 4 | 2.00000 | 4.00000 | 0.0500 | 0.5000 | 1 |"),
            "{t}"
        );
        assert!(summarize("pi0", None, &[]).is_err());
    }

    #[test]
    fn calibrated_spec_reads_back_and_presets_are_not_overwritten() {
        let emb = Embodiment::load("libero").unwrap();
        let params = AtvlaParams {
            tau: Some(0.125),
            ..emb.atvla().clone()
        };
        let spec = calibrated_spec(emb.spec(), params.clone()).unwrap();
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("libero.json");
        let back = write_spec(&spec, &p).unwrap();
        assert_eq!(back.atvla(), &params);
        assert_eq!(
            Embodiment::load(&p.display().to_string())
                .unwrap()
                .atvla()
                .tau,
            Some(0.125)
        );
        // Writing over a copy of the built-in preset is refused.
        let preset = dir.path().join("preset.json");
        std::fs::write(&preset, atvla_embodiment::preset_json("libero").unwrap()).unwrap();
        assert!(write_spec(&spec, &preset).is_err());
        // A τ the spec rejects is an error, not a file.
        let bad = AtvlaParams {
            tau: Some(-1.0),
            ..emb.atvla().clone()
        };
        assert!(calibrated_spec(emb.spec(), bad).is_err());
    }

    #[test]
    fn gate_evidence_finds_the_decile_where_refinement_helps() {
        // Δe = 0 for the lower 80 % of U, +0.5 for the top 20 %: AUROC 1 when only those help.
        let xs: Vec<(f64, Option<f64>)> = (0..100)
            .map(|i| (i as f64, Some(if i >= 80 { 0.5 } else { 0.0 })))
            .collect();
        let ev = gate_evidence(&records(&xs), 3);
        assert_eq!(ev.deciles.len(), 10);
        assert!(ev.deciles[..8].iter().all(|d| d.delta_e_gate == 0.0));
        assert!(ev.deciles[8..]
            .iter()
            .all(|d| (d.delta_e_gate - 0.5).abs() < 1e-12));
        assert_eq!(ev.deciles[9].delta_e_gate_ci95, (0.5, 0.5));
        assert_eq!(ev.auroc_gate, Some(1.0));
        // Records without the first sample's error have no like-for-like column.
        assert_eq!(ev.auroc_one, None);
        // Firing the top 20 % gains everything; a random 20 % a fifth of it.
        let (rate, gain, random) = ev.benefit_curve[4];
        assert!((rate - 0.2).abs() < 1e-12 && (gain - 0.1).abs() < 1e-12);
        assert!((random - 0.02).abs() < 1e-12);
    }
}

//! Per-embodiment threshold calibration of the uncertainty gate (Appendix "Threshold
//! Calibration", eq. `eq:threshold-selection`):
//!
//! `τ* = argmax_τ E[Δe_t · 1(U_t > τ)]  subject to  Pr(U_t > τ) ≤ 0.3`,
//!
//! with `Δe_t = e_t^base − e_t^crop` the measured reduction of near-term translational action error
//! from cropping on an episode-disjoint calibration set. Expectations and probabilities are
//! empirical means over the samples.
//!
//! Candidate thresholds are the observed `U` values (each `τ = U_i` fires exactly the samples with
//! `U > U_i`; between two observed values the firing set, hence the objective, is constant) plus
//! the 70th percentile of `U` (the paper's documented initial threshold, reported as
//! [`Calibration::initial_tau`]). With candidates restricted to observed values the gate always
//! spares at least the minimum-`U` sample; with the default 0.3 budget that is never binding.
//!
//! Ties in the objective are broken towards the lower trigger rate (cheaper: refinement must earn
//! its cost), then towards the smaller `τ`. Hence if every `Δe ≤ 0` the result is `τ = max U`
//! (never fire, benefit 0), and since every firing set `{U > τ}` is attained at the left end of
//! its gap, which is an observed `U`, the selected `τ*` is always an observed value (the
//! percentile only wins the search if it coincides with one).

use thiserror::Error;

/// The paper's trigger-rate budget (≈30 % of replanning steps).
pub const DEFAULT_TRIGGER_BUDGET: f64 = 0.3;

/// Percentile of `U` used as the initial threshold (the 70th; `1 − budget`).
pub const INITIAL_PERCENTILE: f64 = 70.0;

/// One calibration sample.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CalibrationSample {
    /// Uncertainty `U_t` (eq. `eq:uncertainty`).
    pub u: f64,
    /// Error reduction from cropping, `Δe_t = e_base − e_crop` (positive = cropping helps).
    pub delta_e: f64,
}

/// The calibrated gate.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Calibration {
    /// The selected threshold `τ*`; refine iff `U > τ*`.
    pub tau: f64,
    /// Achieved `Pr(U > τ*)` on the calibration set.
    pub trigger_rate: f64,
    /// Achieved `E[Δe · 1(U > τ*)]` (mean over all samples, not only the fired ones).
    pub expected_benefit: f64,
    /// Number of calibration samples with `U > τ*`.
    pub fired: usize,
    /// The 70th-percentile initial threshold.
    pub initial_tau: f64,
    /// `Pr(U > initial_tau)`.
    pub initial_trigger_rate: f64,
    /// `E[Δe · 1(U > initial_tau)]`.
    pub initial_benefit: f64,
}

/// Why calibration failed.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum CalibrationError {
    /// No samples.
    #[error("no calibration samples")]
    Empty,
    /// A sample has a NaN/inf `U` or `Δe`.
    #[error("calibration sample {0} is non-finite")]
    NonFinite(usize),
    /// The budget must lie in `[0, 1]`.
    #[error("trigger budget {0} must lie in [0, 1]")]
    BadBudget(f64),
    /// The percentile must lie in `[0, 100]`.
    #[error("percentile {0} must lie in [0, 100]")]
    BadPercentile(f64),
}

/// Percentile `q ∈ [0, 100]` with linear interpolation between order statistics (NumPy's default
/// `method="linear"`): position `q/100 · (n − 1)` in the sorted values.
pub fn percentile(values: &[f64], q: f64) -> Result<f64, CalibrationError> {
    if values.is_empty() {
        return Err(CalibrationError::Empty);
    }
    if !(0.0..=100.0).contains(&q) {
        return Err(CalibrationError::BadPercentile(q));
    }
    if let Some(i) = values.iter().position(|v| !v.is_finite()) {
        return Err(CalibrationError::NonFinite(i));
    }
    let mut v = values.to_vec();
    v.sort_by(f64::total_cmp);
    let pos = q / 100.0 * (v.len() - 1) as f64;
    let lo = pos.floor() as usize;
    let hi = (lo + 1).min(v.len() - 1);
    let frac = pos - lo as f64;
    Ok(v[lo] + (v[hi] - v[lo]) * frac)
}

/// Selects `τ*` by eq. `eq:threshold-selection` under `Pr(U > τ) ≤ budget` (see the module docs
/// for the candidate set and the tie rule). `O(n log n)`.
pub fn calibrate(
    samples: &[CalibrationSample],
    budget: f64,
) -> Result<Calibration, CalibrationError> {
    if samples.is_empty() {
        return Err(CalibrationError::Empty);
    }
    if !(0.0..=1.0).contains(&budget) {
        return Err(CalibrationError::BadBudget(budget));
    }
    if let Some(i) = samples
        .iter()
        .position(|s| !(s.u.is_finite() && s.delta_e.is_finite()))
    {
        return Err(CalibrationError::NonFinite(i));
    }
    let n = samples.len();
    let mut sorted: Vec<CalibrationSample> = samples.to_vec();
    sorted.sort_by(|a, b| a.u.total_cmp(&b.u));
    // suffix[i] = Σ_{j ≥ i} Δe_j over the ascending order.
    let mut suffix = vec![0.0f64; n + 1];
    for i in (0..n).rev() {
        suffix[i] = suffix[i + 1] + sorted[i].delta_e;
    }
    // Firing set of τ: the samples with U > τ, i.e. sorted[idx..] with idx = #{U ≤ τ}.
    let evaluate = |tau: f64| -> (usize, f64) {
        let idx = sorted.partition_point(|s| s.u <= tau);
        (n - idx, suffix[idx] / n as f64)
    };
    let us: Vec<f64> = sorted.iter().map(|s| s.u).collect();
    let initial_tau = percentile(&us, INITIAL_PERCENTILE)?;

    let mut best: Option<(f64, usize, f64)> = None; // (tau, fired, benefit)
    for tau in us.iter().copied().chain(std::iter::once(initial_tau)) {
        let (fired, benefit) = evaluate(tau);
        if fired as f64 > budget * n as f64 {
            continue;
        }
        let better = match best {
            None => true,
            Some((bt, bf, bb)) => {
                benefit > bb || (benefit == bb && (fired < bf || (fired == bf && tau < bt)))
            }
        };
        if better {
            best = Some((tau, fired, benefit));
        }
    }
    // τ = max U fires nothing and always satisfies the budget, so `best` is set.
    let (tau, fired, expected_benefit) = best.unwrap_or((us[n - 1], 0, 0.0));
    let (init_fired, initial_benefit) = evaluate(initial_tau);
    Ok(Calibration {
        tau,
        trigger_rate: fired as f64 / n as f64,
        expected_benefit,
        fired,
        initial_tau,
        initial_trigger_rate: init_fired as f64 / n as f64,
        initial_benefit,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    fn s(u: f64, delta_e: f64) -> CalibrationSample {
        CalibrationSample { u, delta_e }
    }

    /// O(n²) oracle over the same candidate set and tie rule.
    fn brute(samples: &[CalibrationSample], budget: f64) -> (f64, f64, f64) {
        let n = samples.len() as f64;
        let us: Vec<f64> = samples.iter().map(|x| x.u).collect();
        let mut cands = us.clone();
        cands.push(percentile(&us, 70.0).unwrap());
        let mut best: Option<(f64, f64, f64)> = None;
        for &t in &cands {
            let fired = samples.iter().filter(|x| x.u > t).count() as f64;
            let ben = samples
                .iter()
                .map(|x| if x.u > t { x.delta_e } else { 0.0 })
                .sum::<f64>()
                / n;
            if fired / n > budget + 1e-15 {
                continue;
            }
            let rate = fired / n;
            let better = match best {
                None => true,
                Some((bt, br, bb)) => {
                    ben > bb + 1e-12
                        || ((ben - bb).abs() <= 1e-12 && (rate < br || (rate == br && t < bt)))
                }
            };
            if better {
                best = Some((t, rate, ben));
            }
        }
        best.unwrap()
    }

    #[test]
    fn hand_example() {
        // U:  0.1  0.2  0.3  0.4  0.5  0.6  0.7  0.8  0.9  1.0
        // Δe: -1   0    0    0    0    0    0    2   -1    3
        // Budget 0.3 allows ≤ 3 firings. τ = 0.7 fires {0.8, 0.9, 1.0}: (2 - 1 + 3)/10 = 0.4;
        // τ = 0.9 fires {1.0}: 0.3. τ = 0.8 fires {0.9, 1.0}: 0.2. So τ* = 0.7.
        let de = [-1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 2.0, -1.0, 3.0];
        let xs: Vec<_> = (0..10).map(|i| s(0.1 * (i + 1) as f64, de[i])).collect();
        let c = calibrate(&xs, DEFAULT_TRIGGER_BUDGET).unwrap();
        assert!((c.tau - 0.7).abs() < 1e-12);
        assert_eq!(c.fired, 3);
        assert!((c.trigger_rate - 0.3).abs() < 1e-12);
        assert!((c.expected_benefit - 0.4).abs() < 1e-12);
        // 70th percentile of 0.1..1.0: position 0.7·9 = 6.3 -> 0.7 + 0.3·0.1 = 0.73.
        assert!((c.initial_tau - 0.73).abs() < 1e-12);
        assert_eq!(c.initial_trigger_rate, 0.3);
    }

    #[test]
    fn all_negative_never_fires() {
        let xs: Vec<_> = (0..20)
            .map(|i| s(i as f64 * 0.05, -0.1 - i as f64))
            .collect();
        let c = calibrate(&xs, 0.3).unwrap();
        assert_eq!(c.tau, xs[19].u); // max U
        assert_eq!(c.fired, 0);
        assert_eq!(c.trigger_rate, 0.0);
        assert_eq!(c.expected_benefit, 0.0);
    }

    #[test]
    fn all_zero_benefit_prefers_fewest_triggers() {
        let xs: Vec<_> = (0..10).map(|i| s(i as f64, 0.0)).collect();
        let c = calibrate(&xs, 0.3).unwrap();
        assert_eq!((c.tau, c.fired), (9.0, 0));
    }

    #[test]
    fn budget_is_respected_and_binding() {
        // Cropping always helps: the best is to fire as much as the budget allows.
        let xs: Vec<_> = (0..100).map(|i| s(i as f64, 1.0)).collect();
        let c = calibrate(&xs, 0.3).unwrap();
        assert_eq!(c.fired, 30);
        assert_eq!(c.tau, 69.0);
        let c = calibrate(&xs, 0.0).unwrap();
        assert_eq!((c.fired, c.tau), (0, 99.0));
        // Budget 1 fires all but the minimum (candidates are observed values).
        let c = calibrate(&xs, 1.0).unwrap();
        assert_eq!(c.fired, 99);
    }

    #[test]
    fn duplicate_u_values() {
        // Three samples share U = 0.5; τ = 0.5 fires none of them.
        let xs = [
            s(0.5, 1.0),
            s(0.5, 1.0),
            s(0.5, 1.0),
            s(0.1, 0.0),
            s(0.9, 2.0),
        ];
        let c = calibrate(&xs, 0.3).unwrap();
        assert_eq!((c.tau, c.fired), (0.5, 1));
        assert!((c.expected_benefit - 0.4).abs() < 1e-12);
        // With budget 0.8 the three ties can fire together (τ = 0.1: 4 of 5).
        let c = calibrate(&xs, 0.8).unwrap();
        assert_eq!((c.tau, c.fired), (0.1, 4));
    }

    #[test]
    fn matches_brute_force() {
        let mut rng = rand::rngs::StdRng::seed_from_u64(99);
        for trial in 0..50 {
            let n = 1 + trial * 3;
            let xs: Vec<_> = (0..n)
                .map(|_| {
                    // Coarse U values to create ties; Δe correlated with U plus noise.
                    let u = (rng.random_range(0.0..1.0f64) * 20.0).round() / 20.0;
                    s(u, u - 0.6 + rng.random_range(-0.3..0.3))
                })
                .collect();
            for budget in [0.1, 0.3, 0.5] {
                let c = calibrate(&xs, budget).unwrap();
                let (t, r, b) = brute(&xs, budget);
                assert!((c.expected_benefit - b).abs() < 1e-9, "trial {trial}");
                assert!((c.trigger_rate - r).abs() < 1e-12, "trial {trial}");
                assert_eq!(c.tau, t, "trial {trial}");
                assert!(c.trigger_rate <= budget);
            }
        }
    }

    #[test]
    fn percentile_matches_numpy_linear() {
        // numpy.percentile([1, 2, 3, 4], 70) = 3.1 (position 2.1).
        assert!((percentile(&[4.0, 1.0, 3.0, 2.0], 70.0).unwrap() - 3.1).abs() < 1e-12);
        assert_eq!(percentile(&[5.0], 70.0).unwrap(), 5.0);
        assert_eq!(percentile(&[1.0, 2.0], 0.0).unwrap(), 1.0);
        assert_eq!(percentile(&[1.0, 2.0], 100.0).unwrap(), 2.0);
        assert!(percentile(&[], 70.0).is_err());
        assert!(percentile(&[1.0], 101.0).is_err());
    }

    #[test]
    fn errors_and_single_sample() {
        assert_eq!(calibrate(&[], 0.3), Err(CalibrationError::Empty));
        assert_eq!(
            calibrate(&[s(0.1, 0.0)], 1.5),
            Err(CalibrationError::BadBudget(1.5))
        );
        assert_eq!(
            calibrate(&[s(0.1, 0.0), s(f64::NAN, 0.0)], 0.3),
            Err(CalibrationError::NonFinite(1))
        );
        let c = calibrate(&[s(0.4, 5.0)], 0.3).unwrap();
        assert_eq!((c.tau, c.fired, c.expected_benefit), (0.4, 0, 0.0));
    }
}

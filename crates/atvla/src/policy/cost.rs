//! The paper's task-level cost model (§Experiments, "Q4: What is the system cost of adaptive
//! cropping?"):
//!
//! `C_π0 = N (C_base + C_A)`, `C_AtVLA = N (C_base + K·C_A + r (C_crop + C_A))`,
//!
//! with `C_base` one visual encoding + prefix prefill, `C_A` one action-expert sampling pass
//! (all Euler steps), `C_crop` the incremental crop encoding + prefix extension, `K` the number of
//! gating samples, `r` the crop-trigger rate and `N` the number of replanning steps. The ratio
//! does not depend on `N`. Feed measured phase times (any unit, e.g. milliseconds) to compare the
//! model with the paper's projection.
//!
//! The paper's representative setting: `K = 4`, `r ≈ 0.3`, `C_A ≈ 10–15 %` and `C_crop ≈ 20–25 %`
//! of a full pi0 replanning pass (`C_base + C_A = 1`) gives `1 + 3·C_A + r (C_crop + C_A)` =
//! 1.39–1.57, the quoted "1.4–1.6×". (Reading the 20–25 % as `C_crop + C_A` instead would give
//! 1.36–1.53.)

use thiserror::Error;

/// Measured (or assumed) cost of each phase of one replanning step, in any common unit.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PhaseCosts {
    /// `C_base`: vision encoding of all views + prefix prefill.
    pub base: f64,
    /// `C_A`: one action-expert sampling pass (all denoising steps, one sample).
    pub action: f64,
    /// `C_crop`: crop encoding + prefill of the appended crop tokens.
    pub crop: f64,
}

impl PhaseCosts {
    /// Costs given as fractions of a full pi0 replanning pass (`C_base + C_A = 1`), as in Q4.
    pub fn from_fractions(action: f64, crop: f64) -> Self {
        Self {
            base: 1.0 - action,
            action,
            crop,
        }
    }
}

/// Why a cost projection is undefined.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum CostError {
    /// A phase cost is negative or non-finite.
    #[error("phase cost {name} = {value} must be finite and non-negative")]
    BadCost { name: &'static str, value: f64 },
    /// The pi0 cost `C_base + C_A` is zero, so the ratio is undefined.
    #[error("pi0 cost C_base + C_A is zero")]
    ZeroBaseline,
    /// `K` must be at least 1.
    #[error("number of samples K must be >= 1")]
    NoSamples,
    /// The trigger rate must lie in `[0, 1]`.
    #[error("trigger rate {0} must lie in [0, 1]")]
    BadRate(f64),
}

fn check(c: &PhaseCosts) -> Result<(), CostError> {
    for (name, value) in [("C_base", c.base), ("C_A", c.action), ("C_crop", c.crop)] {
        if !(value.is_finite() && value >= 0.0) {
            return Err(CostError::BadCost { name, value });
        }
    }
    if c.base + c.action == 0.0 {
        return Err(CostError::ZeroBaseline);
    }
    Ok(())
}

/// `C_π0 = N (C_base + C_A)` (Q4).
pub fn pi0_cost(c: &PhaseCosts, replans: usize) -> Result<f64, CostError> {
    check(c)?;
    Ok(replans as f64 * (c.base + c.action))
}

/// `C_AtVLA = N (C_base + K·C_A + r (C_crop + C_A))` (Q4).
pub fn atvla_cost(
    c: &PhaseCosts,
    samples: usize,
    trigger_rate: f64,
    replans: usize,
) -> Result<f64, CostError> {
    check(c)?;
    if samples == 0 {
        return Err(CostError::NoSamples);
    }
    if !(0.0..=1.0).contains(&trigger_rate) {
        return Err(CostError::BadRate(trigger_rate));
    }
    Ok(replans as f64 * (c.base + samples as f64 * c.action + trigger_rate * (c.crop + c.action)))
}

/// Projected `C_AtVLA / C_π0` at trigger rate `r` with `K` gating samples (Q4); independent of `N`.
pub fn cost_ratio(c: &PhaseCosts, samples: usize, trigger_rate: f64) -> Result<f64, CostError> {
    Ok(atvla_cost(c, samples, trigger_rate, 1)? / pi0_cost(c, 1)?)
}

/// The trigger rate at which the projected ratio reaches `target` (inverse of [`cost_ratio`] in
/// `r`), clamped to `[0, 1]`; `None` when refinement costs nothing (`C_crop + C_A = 0`).
pub fn trigger_rate_for_ratio(
    c: &PhaseCosts,
    samples: usize,
    target: f64,
) -> Result<Option<f64>, CostError> {
    let fixed = cost_ratio(c, samples, 0.0)?;
    let per_rate = (c.crop + c.action) / (c.base + c.action);
    if per_rate == 0.0 {
        return Ok(None);
    }
    Ok(Some(((target - fixed) / per_rate).clamp(0.0, 1.0)))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn paper_numbers() {
        // K = 4, r = 0.3: 1 + 3·C_A + 0.3·(C_crop + C_A).
        let lo = cost_ratio(&PhaseCosts::from_fractions(0.10, 0.20), 4, 0.3).unwrap();
        let hi = cost_ratio(&PhaseCosts::from_fractions(0.15, 0.25), 4, 0.3).unwrap();
        assert!((lo - 1.39).abs() < 1e-12, "{lo}"); // 1 + 0.30 + 0.3·0.30
        assert!((hi - 1.57).abs() < 1e-12, "{hi}"); // 1 + 0.45 + 0.3·0.40
        assert_eq!((lo * 10.0).round() / 10.0, 1.4);
        assert_eq!((hi * 10.0).round() / 10.0, 1.6);
        // Every combination inside the quoted ranges stays within 1.4–1.6 (rounded).
        for ca in [0.10, 0.125, 0.15] {
            for cc in [0.20, 0.225, 0.25] {
                let r = cost_ratio(&PhaseCosts::from_fractions(ca, cc), 4, 0.3).unwrap();
                assert!((1.35..1.65).contains(&r), "{ca} {cc} {r}");
            }
        }
    }

    #[test]
    fn absolute_costs_and_limits() {
        // Measured ms: base 60, expert 10, crop 15.
        let c = PhaseCosts {
            base: 60.0,
            action: 10.0,
            crop: 15.0,
        };
        assert_eq!(pi0_cost(&c, 100).unwrap(), 7000.0);
        // 100·(60 + 40 + 0.5·25) = 11250
        assert_eq!(atvla_cost(&c, 4, 0.5, 100).unwrap(), 11250.0);
        assert!((cost_ratio(&c, 4, 0.5).unwrap() - 11250.0 / 7000.0).abs() < 1e-12);
        // K = 1, r = 0 is pi0.
        assert_eq!(cost_ratio(&c, 1, 0.0).unwrap(), 1.0);
        // Inverse in r.
        let r = trigger_rate_for_ratio(&c, 4, cost_ratio(&c, 4, 0.3).unwrap())
            .unwrap()
            .unwrap();
        assert!((r - 0.3).abs() < 1e-12);
        let free = PhaseCosts {
            base: 1.0,
            action: 0.0,
            crop: 0.0,
        };
        assert_eq!(trigger_rate_for_ratio(&free, 4, 2.0).unwrap(), None);
    }

    #[test]
    fn errors() {
        let c = PhaseCosts::from_fractions(0.1, 0.2);
        assert_eq!(atvla_cost(&c, 0, 0.3, 1), Err(CostError::NoSamples));
        assert_eq!(cost_ratio(&c, 4, 1.5), Err(CostError::BadRate(1.5)));
        assert!(matches!(
            cost_ratio(&c, 4, f64::NAN),
            Err(CostError::BadRate(_))
        ));
        let bad = PhaseCosts {
            base: -1.0,
            action: 0.1,
            crop: 0.1,
        };
        assert!(matches!(
            pi0_cost(&bad, 1),
            Err(CostError::BadCost { name: "C_base", .. })
        ));
        let zero = PhaseCosts {
            base: 0.0,
            action: 0.0,
            crop: 1.0,
        };
        assert_eq!(cost_ratio(&zero, 4, 0.3), Err(CostError::ZeroBaseline));
    }
}

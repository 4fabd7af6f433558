//! The uncertainty gate of §"Uncertainty-Gated Action Prediction": refine iff `U_t > τ`.
//!
//! One type says which gate runs, so "off" and "always" are not spelled as magic thresholds.

use serde::{Deserialize, Serialize};

/// When the policy refines a step.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Gate {
    /// Never refine: the K samples are still drawn and `U_t` reported (the mean is returned).
    #[default]
    Never,
    /// Refine iff `U_t > τ` (eq. uncertainty; `U_t ≤ τ` takes the confident path). `τ = −∞`
    /// refines every step on which `U_t` is a number.
    Above(f64),
    /// Refine on every step regardless of `U_t` (threshold calibration, eq. threshold-selection).
    Always,
}

impl Gate {
    /// The gate from an optional calibrated `τ` (absent = never refine).
    pub fn from_tau(tau: Option<f64>) -> Self {
        tau.map_or(Gate::Never, Gate::Above)
    }

    /// The configured `τ`, if the gate compares against one.
    pub fn tau(&self) -> Option<f64> {
        match *self {
            Gate::Above(t) => Some(t),
            Gate::Never | Gate::Always => None,
        }
    }

    /// Whether the gate can fire at all (attention is captured only then).
    pub fn can_fire(&self) -> bool {
        !matches!(self, Gate::Never)
    }

    /// Whether `U_t` needs at least two samples to be computed for this gate.
    pub fn needs_uncertainty(&self) -> bool {
        matches!(self, Gate::Above(_))
    }

    /// The gate decision for a step whose uncertainty is `u` (`None` when K = 1). A NaN `U_t` never
    /// fires `Above`.
    pub fn fires(&self, u: Option<f64>) -> bool {
        match *self {
            Gate::Never => false,
            Gate::Always => true,
            Gate::Above(tau) => u.is_some_and(|u| u > tau),
        }
    }

    /// Rejects a gate no `U_t` can be compared with (`τ` NaN).
    pub fn validate(&self) -> Result<(), String> {
        match *self {
            Gate::Above(t) if t.is_nan() => Err("τ is NaN".into()),
            _ => Ok(()),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn above_is_strict_and_nan_never_fires() {
        let g = Gate::Above(0.5);
        assert!(!g.fires(Some(0.5)));
        assert!(g.fires(Some(0.500_001)));
        assert!(!g.fires(Some(f64::NAN)));
        assert!(!g.fires(None));
        assert!(Gate::Above(f64::NEG_INFINITY).fires(Some(0.0)));
        assert!(!Gate::Above(f64::INFINITY).fires(Some(f64::MAX)));
    }

    #[test]
    fn never_and_always_ignore_u() {
        for u in [None, Some(0.0), Some(1e9), Some(f64::NAN)] {
            assert!(!Gate::Never.fires(u));
            assert!(Gate::Always.fires(u));
        }
        assert!(!Gate::Never.can_fire());
        assert!(Gate::Always.can_fire() && Gate::Above(1.0).can_fire());
    }

    #[test]
    fn from_tau_and_validation() {
        assert_eq!(Gate::from_tau(None), Gate::Never);
        assert_eq!(Gate::from_tau(Some(0.1)), Gate::Above(0.1));
        assert!(Gate::Above(f64::NAN).validate().is_err());
        assert!(Gate::Above(0.0).validate().is_ok());
        assert_eq!(
            serde_json::to_string(&Gate::Above(0.25)).unwrap(),
            r#"{"above":0.25}"#
        );
    }
}

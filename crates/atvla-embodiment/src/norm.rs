//! openpi normalisation statistics (`norm_stats.json`) and the two normalisations pi0-family models use.
//!
//! Source: `openpi: src/openpi/transforms.py` (`Normalize`, `Unnormalize`) and
//! `src/openpi/shared/normalize.py`. pi0 uses z-score, pi0-FAST and pi0.5 use quantiles
//! (`use_quantile_norm = model_type != PI0` in `training/config.py`).
//!
//! Width handling follows openpi where openpi defines it and is lenient where numpy would raise:
//! - z-score unnormalise pads the stats with mean 0 / std 1 (`pad_to_dim`), so extra dims become
//!   `x · (1 + 1e-6)`, exactly as in openpi;
//! - quantile unnormalise only touches the first `len(q01)` dims;
//! - normalise truncates wider stats to the vector (openpi slices `stats[..., :x.shape[-1]]`); for
//!   narrower stats numpy would fail to broadcast, we pad the same way unnormalise does.

use std::path::Path;

use serde::{Deserialize, Serialize};

/// Added to the denominators, as in openpi.
pub const EPS: f64 = 1e-6;

/// Which normalisation a model was trained with.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum NormMode {
    /// `(x − mean) / (std + 1e-6)` (pi0).
    #[default]
    Zscore,
    /// `(x − q01) / (q99 − q01 + 1e-6) · 2 − 1` (pi0-FAST, pi0.5).
    Quantile,
}

/// Statistics of one vector (openpi `NormStats`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Stats {
    /// Per-dimension mean.
    pub mean: Vec<f64>,
    /// Per-dimension standard deviation.
    pub std: Vec<f64>,
    /// 1st percentile (may be null in openpi files).
    #[serde(default)]
    pub q01: Option<Vec<f64>>,
    /// 99th percentile (may be null in openpi files).
    #[serde(default)]
    pub q99: Option<Vec<f64>>,
}

/// Statistics for the state and the actions.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct NormStats {
    /// Stats of the state vector; `None` leaves the state unnormalised.
    #[serde(default)]
    pub state: Option<Stats>,
    /// Stats of the action vector; `None` leaves actions unnormalised.
    #[serde(default)]
    pub actions: Option<Stats>,
}

/// A problem with normalisation statistics.
#[derive(Debug, thiserror::Error)]
pub enum NormError {
    /// The file could not be read.
    #[error("cannot read norm stats {path}: {source}")]
    Io {
        /// File path.
        path: String,
        /// Cause.
        source: std::io::Error,
    },
    /// The JSON does not have the openpi layout.
    #[error("invalid norm stats JSON: {0}")]
    Json(#[from] serde_json::Error),
    /// Lengths disagree, values are not finite, or quantiles are missing for quantile mode.
    #[error("invalid norm stats for {key:?}: {reason}")]
    Invalid {
        /// `state` or `actions`.
        key: &'static str,
        /// What is wrong.
        reason: String,
    },
}

#[derive(Deserialize)]
struct Wrapped {
    norm_stats: NormStats,
}

impl NormStats {
    /// Parses openpi's `{"norm_stats": {"state": {...}, "actions": {...}}}`; the bare inner object is
    /// accepted too. Other keys under `norm_stats` are ignored (openpi only normalises `state` and
    /// `actions` in the policy pipeline).
    pub fn from_json_str(s: &str) -> Result<Self, NormError> {
        let v: serde_json::Value = serde_json::from_str(s)?;
        let stats = if v.get("norm_stats").is_some() {
            serde_json::from_value::<Wrapped>(v)?.norm_stats
        } else {
            serde_json::from_value::<NormStats>(v)?
        };
        Ok(stats)
    }

    /// Reads a `norm_stats.json` file.
    pub fn from_json_file(path: impl AsRef<Path>) -> Result<Self, NormError> {
        let path = path.as_ref();
        let s = std::fs::read_to_string(path).map_err(|source| NormError::Io {
            path: path.display().to_string(),
            source,
        })?;
        Self::from_json_str(&s)
    }

    /// Checks lengths and finiteness; in quantile mode both quantiles must be present.
    pub fn validate(&self, mode: NormMode) -> Result<(), NormError> {
        for (key, stats) in [("state", &self.state), ("actions", &self.actions)] {
            let Some(s) = stats else { continue };
            let bad = |reason: String| NormError::Invalid { key, reason };
            if s.mean.len() != s.std.len() {
                return Err(bad(format!(
                    "mean has {} values, std {}",
                    s.mean.len(),
                    s.std.len()
                )));
            }
            let all = s
                .mean
                .iter()
                .chain(&s.std)
                .chain(s.q01.iter().flatten())
                .chain(s.q99.iter().flatten());
            if all.clone().any(|x| !x.is_finite()) {
                return Err(bad("non-finite value".into()));
            }
            match (&s.q01, &s.q99) {
                (Some(a), Some(b)) if a.len() != b.len() => {
                    return Err(bad(format!("q01 has {} values, q99 {}", a.len(), b.len())))
                }
                (None, _) | (_, None) if mode == NormMode::Quantile => {
                    return Err(bad("quantile normalisation needs q01 and q99".into()))
                }
                _ => {}
            }
        }
        Ok(())
    }
}

impl Stats {
    /// Mean and std of dim `i`, padded with 0 / 1 past the stats' width (openpi).
    fn zscore_at(&self, i: usize) -> (f64, f64) {
        (
            self.mean.get(i).copied().unwrap_or(0.0),
            self.std.get(i).copied().unwrap_or(1.0),
        )
    }

    /// `(q01, q99)`; dims past their width are left untouched.
    fn quantiles(&self) -> (&[f64], &[f64]) {
        (
            self.q01.as_deref().unwrap_or(&[]),
            self.q99.as_deref().unwrap_or(&[]),
        )
    }

    /// Normalises `x` in place.
    pub fn normalize(&self, mode: NormMode, x: &mut [f64]) {
        match mode {
            NormMode::Zscore => {
                for (i, v) in x.iter_mut().enumerate() {
                    let (m, s) = self.zscore_at(i);
                    *v = (*v - m) / (s + EPS);
                }
            }
            NormMode::Quantile => {
                let (q01, q99) = self.quantiles();
                for (v, (lo, hi)) in x.iter_mut().zip(q01.iter().zip(q99)) {
                    *v = (*v - lo) / (hi - lo + EPS) * 2.0 - 1.0;
                }
            }
        }
    }

    /// Inverse of [`Stats::normalize`], in place.
    pub fn unnormalize(&self, mode: NormMode, x: &mut [f64]) {
        match mode {
            NormMode::Zscore => {
                for (i, v) in x.iter_mut().enumerate() {
                    let (m, s) = self.zscore_at(i);
                    *v = *v * (s + EPS) + m;
                }
            }
            NormMode::Quantile => {
                let (q01, q99) = self.quantiles();
                for (v, (lo, hi)) in x.iter_mut().zip(q01.iter().zip(q99)) {
                    *v = (*v + 1.0) / 2.0 * (hi - lo + EPS) + lo;
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const FILE: &str = r#"{"norm_stats": {
        "state": {"mean": [1.0, 2.0], "std": [0.5, 2.0], "q01": [0.0, -1.0], "q99": [2.0, 3.0]},
        "actions": {"mean": [0.1], "std": [0.2], "q01": null, "q99": null}
    }}"#;

    #[test]
    fn parses_openpi_layout_and_bare_layout() {
        let s = NormStats::from_json_str(FILE).unwrap();
        assert_eq!(s.state.as_ref().unwrap().mean, vec![1.0, 2.0]);
        assert_eq!(s.actions.as_ref().unwrap().q01, None);
        s.validate(NormMode::Zscore).unwrap();
        assert!(
            s.validate(NormMode::Quantile).is_err(),
            "actions have no quantiles"
        );
        let bare = NormStats::from_json_str(r#"{"state": {"mean": [0], "std": [1]}}"#).unwrap();
        assert!(bare.actions.is_none());
        assert!(
            NormStats::from_json_str(r#"{"state": {"mean": [0, 1], "std": [1]}}"#)
                .unwrap()
                .validate(NormMode::Zscore)
                .is_err()
        );
    }

    #[test]
    fn zscore_matches_openpi_formula_and_pads() {
        let s = NormStats::from_json_str(FILE).unwrap().state.unwrap();
        let mut x = vec![2.0, 0.0, 5.0];
        s.normalize(NormMode::Zscore, &mut x);
        assert_eq!(x[0], (2.0 - 1.0) / (0.5 + 1e-6));
        assert_eq!(x[1], (0.0 - 2.0) / (2.0 + 1e-6));
        assert_eq!(x[2], 5.0 / (1.0 + 1e-6), "padded with mean 0 / std 1");
        s.unnormalize(NormMode::Zscore, &mut x);
        for (a, b) in x.iter().zip([2.0, 0.0, 5.0]) {
            assert!((a - b).abs() < 1e-12);
        }
        // openpi's unnormalise of a padded dim is x·(1+1e-6), not identity.
        let mut y = vec![0.0, 0.0, 3.0];
        s.unnormalize(NormMode::Zscore, &mut y);
        assert_eq!(y[2], 3.0 * (1.0 + 1e-6));
    }

    #[test]
    fn quantile_matches_openpi_formula_and_leaves_extra_dims() {
        let s = NormStats::from_json_str(FILE).unwrap().state.unwrap();
        let mut x = vec![1.0, 3.0, 7.0];
        s.normalize(NormMode::Quantile, &mut x);
        assert_eq!(x[0], (1.0 - 0.0) / (2.0 - 0.0 + 1e-6) * 2.0 - 1.0);
        assert_eq!(x[1], (3.0 + 1.0) / (3.0 + 1.0 + 1e-6) * 2.0 - 1.0);
        assert_eq!(x[2], 7.0);
        s.unnormalize(NormMode::Quantile, &mut x);
        for (a, b) in x.iter().zip([1.0, 3.0, 7.0]) {
            assert!((a - b).abs() < 1e-12);
        }
    }
}

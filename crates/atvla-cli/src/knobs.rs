//! Flags shared by the subcommands that run the AtVLA policy: the embodiment, and the per-embodiment
//! parameters it supplies (the paper calibrates τ per embodiment, Appendix "Threshold Calibration";
//! h and D_tr follow the robot's replanning and action space), each overridable on the command line.

use anyhow::Result;
use atvla::policy::atvla::{Mode, PolicyConfig};
use atvla::policy::gate::Gate;
use atvla_embodiment::AtvlaParams;

/// Overrides of the embodiment's AtVLA parameters.
#[derive(clap::Args, Debug, Clone, Default)]
pub struct KnobArgs {
    /// Gate threshold τ: refine when U_t > τ (default: the embodiment's calibrated τ; an
    /// embodiment without one never refines).
    #[arg(long)]
    pub tau: Option<f64>,
    /// Refine on every step, whatever U_t (calibration and inspection runs).
    #[arg(long, conflicts_with = "tau")]
    pub force_refine: bool,
    /// Never refine, whatever τ the policy carries: K chunks sampled and their mean executed
    /// (the "gate never fires" control).
    #[arg(long, conflicts_with_all = ["tau", "force_refine"])]
    pub no_refine: bool,
    /// D_tr: the action dims whose disagreement across the K samples forms U_t, comma-separated
    /// (default: the embodiment's).
    #[arg(long, value_delimiter = ',')]
    pub translational_dims: Option<Vec<usize>>,
    /// h: actions executed before the next query; their attention forms the saliency map
    /// (default: the embodiment's, LIBERO 5).
    #[arg(long)]
    pub executed: Option<usize>,
    /// K: chunks sampled for the gate (default: the embodiment's, usually 4).
    #[arg(long)]
    pub samples: Option<usize>,
}

/// τ, D_tr, h and K after the command-line overrides.
#[derive(Debug, Clone, PartialEq)]
pub struct Resolved {
    pub gate: Gate,
    pub translational_dims: Vec<usize>,
    pub executed: usize,
    pub samples: usize,
}

impl Resolved {
    /// The policy configuration of `mode` under these knobs (the gate, K, h, D_tr) and `seed`.
    pub fn policy_config(&self, mode: Mode, seed: u64) -> PolicyConfig {
        PolicyConfig {
            mode,
            samples: self.samples,
            horizon_executed: self.executed,
            gate: self.gate,
            translational_dims: self.translational_dims.clone(),
            seed,
            ..PolicyConfig::default()
        }
    }
}

impl KnobArgs {
    /// Applies the overrides to the embodiment's parameters.
    pub fn resolve(&self, p: &AtvlaParams) -> Result<Resolved> {
        if self.force_refine && self.no_refine {
            anyhow::bail!("--force-refine and --no-refine exclude each other");
        }
        let gate = if self.force_refine {
            Gate::Always
        } else if self.no_refine {
            Gate::Never
        } else {
            Gate::from_tau(self.tau.or(p.tau))
        };
        let r = Resolved {
            gate,
            translational_dims: self
                .translational_dims
                .clone()
                .unwrap_or_else(|| p.translational_dims.clone()),
            executed: self.executed.unwrap_or(p.executed_horizon),
            samples: self.samples.unwrap_or(p.samples),
        };
        if r.samples == 0 || r.executed == 0 || r.translational_dims.is_empty() {
            anyhow::bail!(
                "K (--samples), h (--executed) and D_tr (--translational-dims) must be non-empty / positive, got K = {}, h = {}, D_tr = {:?}",
                r.samples,
                r.executed,
                r.translational_dims
            );
        }
        if let Some(t) = self.tau {
            if !t.is_finite() {
                anyhow::bail!("--tau must be finite, got {t}");
            }
        }
        Ok(r)
    }

    /// Where each resolved value comes from, for the start-up log: `(name, value, source)` with
    /// `source` the flag (`override`) or `from`, e.g. the embodiment file.
    pub fn provenance(&self, r: &Resolved, from: &str) -> Vec<(String, String, String)> {
        let src = |overridden: bool| {
            if overridden {
                "override".to_string()
            } else {
                format!("from {from}")
            }
        };
        let gate = match r.gate {
            Gate::Above(t) => format!("τ {t}"),
            Gate::Always => "refine every call".into(),
            Gate::Never => "never refine (no τ)".into(),
        };
        vec![
            (
                "gate".into(),
                gate,
                src(self.tau.is_some() || self.force_refine || self.no_refine),
            ),
            (
                "h".into(),
                r.executed.to_string(),
                src(self.executed.is_some()),
            ),
            (
                "D_tr".into(),
                format!("{:?}", r.translational_dims),
                src(self.translational_dims.is_some()),
            ),
            (
                "K".into(),
                r.samples.to_string(),
                src(self.samples.is_some()),
            ),
        ]
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use atvla_embodiment::Embodiment;

    #[test]
    fn flags_override_the_embodiment() {
        let p = Embodiment::load("libero").unwrap().spec().atvla.clone();
        let none = KnobArgs::default().resolve(&p).unwrap();
        assert_eq!(none.executed, p.executed_horizon);
        assert_eq!(none.samples, p.samples);
        assert_eq!(none.gate, Gate::from_tau(p.tau));
        let k = KnobArgs {
            tau: Some(0.0),
            translational_dims: Some(vec![1]),
            executed: Some(3),
            samples: Some(2),
            force_refine: false,
            no_refine: false,
        };
        let r = k.resolve(&p).unwrap();
        assert_eq!(
            r,
            Resolved {
                gate: Gate::Above(0.0),
                translational_dims: vec![1],
                executed: 3,
                samples: 2
            }
        );
        let forced = KnobArgs {
            force_refine: true,
            ..KnobArgs::default()
        };
        assert_eq!(forced.resolve(&p).unwrap().gate, Gate::Always);
        // --no-refine wins over a calibrated τ, and says it is an override.
        let calibrated = AtvlaParams {
            tau: Some(0.5),
            ..p.clone()
        };
        let never = KnobArgs {
            no_refine: true,
            ..KnobArgs::default()
        };
        let r = never.resolve(&calibrated).unwrap();
        assert_eq!(r.gate, Gate::Never);
        assert_eq!(never.provenance(&r, "X")[0].2, "override");
        let r = KnobArgs::default().resolve(&calibrated).unwrap();
        let prov = KnobArgs::default().provenance(&r, "DIR/embodiment.json");
        assert_eq!(prov[0].1, "τ 0.5");
        assert_eq!(prov[0].2, "from DIR/embodiment.json");
        let zero = KnobArgs {
            samples: Some(0),
            ..KnobArgs::default()
        };
        assert!(zero.resolve(&p).is_err());
    }
}

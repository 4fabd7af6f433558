//! Flags shared by the subcommands that run the AtVLA policy: the embodiment, and the per-embodiment
//! parameters it supplies (the paper calibrates τ per embodiment, Appendix "Threshold Calibration";
//! h and D_tr follow the robot's replanning and action space), each overridable on the command line.

use anyhow::Result;
use atvla::policy::atvla::{Mode, PolicyConfig};
use atvla::policy::gate::Gate;
use atvla_embodiment::{AtvlaParams, Embodiment};

/// `--embodiment` plus overrides of the AtVLA parameters it carries.
#[derive(clap::Args, Debug, Clone)]
pub struct EmbodimentArgs {
    /// Embodiment: a built-in preset (libero, aloha, droid, tabletop) or an embodiment JSON file. It maps
    /// request keys to camera slots and supplies the norm stats location, τ, D_tr, h and K.
    #[arg(long, default_value = "libero", alias = "adapter")]
    pub embodiment: String,
    #[command(flatten)]
    pub knobs: KnobArgs,
}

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
        let gate = if self.force_refine {
            Gate::Always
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
}

impl EmbodimentArgs {
    /// Loads the embodiment and resolves the knobs against it.
    pub fn load(&self) -> Result<(Embodiment, Resolved)> {
        let emb = Embodiment::load(&self.embodiment)?;
        let r = self.knobs.resolve(&emb.spec().atvla)?;
        Ok((emb, r))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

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
        let zero = KnobArgs {
            samples: Some(0),
            ..KnobArgs::default()
        };
        assert!(zero.resolve(&p).is_err());
    }
}

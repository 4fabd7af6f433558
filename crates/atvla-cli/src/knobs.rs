//! Flags shared by the subcommands that run the AtVLA policy: the embodiment, and the per-embodiment
//! parameters it supplies (the paper calibrates τ per embodiment, Appendix "Threshold Calibration";
//! h and D_tr follow the robot's replanning and action space), each overridable on the command line.

use anyhow::Result;
use atvla::policy::gate::Gate;
use atvla::policy::open::Overrides;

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
    /// K_r: chunks drawn on the crop-extended prefix when refinement fires, their mean executed
    /// (default: the embodiment's, else 1, the paper's single refined generation; at most K).
    #[arg(long)]
    pub refine_samples: Option<usize>,
}

impl KnobArgs {
    /// The gate these flags ask for, if any (`None` keeps the policy's calibrated τ).
    pub fn gate(&self) -> Result<Option<Gate>> {
        if self.force_refine && self.no_refine {
            anyhow::bail!("--force-refine and --no-refine exclude each other");
        }
        if let Some(t) = self.tau {
            if !t.is_finite() {
                anyhow::bail!("--tau must be finite, got {t}");
            }
        }
        Ok(if self.force_refine {
            Some(Gate::Always)
        } else if self.no_refine {
            Some(Gate::Never)
        } else {
            self.tau.map(Gate::Above)
        })
    }

    /// Writes these flags into the library's overrides.
    pub fn apply(&self, o: &mut Overrides) -> Result<()> {
        o.gate = self.gate()?;
        o.translational_dims.clone_from(&self.translational_dims);
        o.executed = self.executed;
        o.samples = self.samples;
        o.refine_samples = self.refine_samples;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn flags_become_the_librarys_overrides() {
        let mut o = Overrides::default();
        KnobArgs::default().apply(&mut o).unwrap();
        assert_eq!((o.gate, o.executed, o.samples), (None, None, None));
        let k = KnobArgs {
            tau: Some(0.0),
            translational_dims: Some(vec![1]),
            executed: Some(3),
            samples: Some(2),
            refine_samples: Some(2),
            force_refine: false,
            no_refine: false,
        };
        k.apply(&mut o).unwrap();
        assert_eq!(o.gate, Some(Gate::Above(0.0)));
        assert_eq!(o.translational_dims, Some(vec![1]));
        assert_eq!((o.executed, o.samples), (Some(3), Some(2)));
        assert_eq!(o.refine_samples, Some(2));
        let gate = |k: KnobArgs| k.gate().unwrap();
        let forced = KnobArgs {
            force_refine: true,
            ..KnobArgs::default()
        };
        assert_eq!(gate(forced), Some(Gate::Always));
        let never = KnobArgs {
            no_refine: true,
            ..KnobArgs::default()
        };
        assert_eq!(gate(never), Some(Gate::Never));
        let both = KnobArgs {
            no_refine: true,
            force_refine: true,
            ..KnobArgs::default()
        };
        assert!(both.gate().is_err());
        let nan = KnobArgs {
            tau: Some(f64::NAN),
            ..KnobArgs::default()
        };
        assert!(nan.gate().is_err());
    }
}

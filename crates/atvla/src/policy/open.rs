//! How a policy directory becomes a policy: [`open`] reads what the directory says about itself
//! (`atvla_embodiment::policy_dir`: `policy.json`, `embodiment.json`, `norm_stats.json`), applies
//! the caller's [`Overrides`], checks the normalisation against the one of training, and loads the
//! model and its tokenizer. Every command that runs a policy (serving, inspection, offline and
//! closed-loop evaluation, calibration, the demo's report) opens it here, so each scores the
//! policy exactly as it is served.

use std::path::{Path, PathBuf};

use atvla_embodiment::policy_dir::{PolicyDir, TOKENIZER_FILE};
use atvla_embodiment::{AtvlaParams, Embodiment, NormStats};
use atvla_types::Mode;
use candle_core::{DType, Device};

use crate::data::tokenizer::{PromptStyle, PromptTokenizer};
use crate::error::{Error, Result};
use crate::model::Pi0Model;
use crate::policy::atvla::{AtvlaPolicy, PolicyConfig};
use crate::policy::gate::Gate;

/// What a caller sets instead of the directory's own values; `None` keeps the directory's.
#[derive(Debug, Clone)]
pub struct Overrides {
    /// `tokenizer.json` (default: `DIR/tokenizer.json`).
    pub tokenizer: Option<PathBuf>,
    /// Default: the directory's `policy.json`, else openpi's.
    pub prompt_style: Option<PromptStyle>,
    /// A preset name or a JSON spec (default: `DIR/embodiment.json`, else the caller's fallback).
    pub embodiment: Option<String>,
    /// The gate (default: `U_t > τ` at the embodiment's calibrated τ; none calibrated = never).
    pub gate: Option<Gate>,
    /// `D_tr`, the action dims whose disagreement forms `U_t` (eq. uncertainty).
    pub translational_dims: Option<Vec<usize>>,
    /// `h`, the actions executed before the next query.
    pub executed: Option<usize>,
    /// `K`, the chunks sampled for the gate.
    pub samples: Option<usize>,
    /// `K_r`, the chunks drawn on the crop-extended prefix when the gate fires.
    pub refine_samples: Option<usize>,
    /// An openpi `norm_stats.json` (default: the embodiment's own, else the first of its
    /// `norm_stats_in_checkpoint` found in the directory).
    pub norm_stats: Option<PathBuf>,
    /// Go on (with a warning) when the stats or the normalisation mode are not those of training.
    pub allow_stats_mismatch: bool,
    pub dtype: DType,
    pub device: Device,
}

impl Default for Overrides {
    fn default() -> Self {
        Self {
            tokenizer: None,
            prompt_style: None,
            embodiment: None,
            gate: None,
            translational_dims: None,
            executed: None,
            samples: None,
            refine_samples: None,
            norm_stats: None,
            allow_stats_mismatch: false,
            dtype: DType::F32,
            device: Device::Cpu,
        }
    }
}

/// τ (as the gate), `D_tr`, `h`, `K` and `K_r` after the overrides.
#[derive(Debug, Clone, PartialEq)]
pub struct Knobs {
    pub gate: Gate,
    pub translational_dims: Vec<usize>,
    pub executed: usize,
    pub samples: usize,
    pub refine_samples: usize,
}

impl Knobs {
    /// The embodiment's parameters `p` under the overrides `o`.
    pub fn resolve(p: &AtvlaParams, o: &Overrides) -> Result<Self> {
        if let Some(Gate::Above(t)) = o.gate {
            if !t.is_finite() {
                return Err(Error::input(format!("τ must be finite, got {t}")));
            }
        }
        let k = Knobs {
            gate: o.gate.unwrap_or(Gate::from_tau(p.tau)),
            translational_dims: o
                .translational_dims
                .clone()
                .unwrap_or_else(|| p.translational_dims.clone()),
            executed: o.executed.unwrap_or(p.executed_horizon),
            samples: o.samples.unwrap_or(p.samples),
            refine_samples: o.refine_samples.unwrap_or(p.refine_samples),
        };
        if k.samples == 0 || k.executed == 0 || k.translational_dims.is_empty() {
            return Err(Error::input(format!(
                "K (--samples), h (--executed) and D_tr (--translational-dims) must be non-empty / positive, got K = {}, h = {}, D_tr = {:?}",
                k.samples, k.executed, k.translational_dims
            )));
        }
        if k.refine_samples == 0 || k.refine_samples > k.samples {
            return Err(Error::input(format!(
                "K_r (--refine-samples) must lie in 1..=K = {}, got {}",
                k.samples, k.refine_samples
            )));
        }
        Ok(k)
    }

    /// The policy configuration of `mode` under these knobs (the gate, K, h, D_tr) and `seed`.
    pub fn policy_config(&self, mode: Mode, seed: u64) -> PolicyConfig {
        PolicyConfig {
            mode,
            samples: self.samples,
            refine_samples: self.refine_samples,
            horizon_executed: self.executed,
            gate: self.gate,
            translational_dims: self.translational_dims.clone(),
            seed,
            ..PolicyConfig::default()
        }
    }

    /// `(name, value, source)` for the start-up log; `source` is `override` or `from FROM`.
    fn provenance(&self, o: &Overrides, from: &str) -> Vec<Provenance> {
        let src = |overridden: bool| {
            if overridden {
                "override".to_string()
            } else {
                format!("from {from}")
            }
        };
        let gate = match self.gate {
            Gate::Above(t) => format!("τ {t}"),
            Gate::Always => "refine every call".into(),
            Gate::Never => "never refine (no τ)".into(),
        };
        vec![
            Provenance::new("gate", gate, src(o.gate.is_some())),
            Provenance::new("h", self.executed, src(o.executed.is_some())),
            Provenance::new(
                "D_tr",
                format!("{:?}", self.translational_dims),
                src(o.translational_dims.is_some()),
            ),
            Provenance::new("K", self.samples, src(o.samples.is_some())),
            Provenance::new("K_r", self.refine_samples, src(o.refine_samples.is_some())),
        ]
    }
}

/// Where one setting of an opened policy came from.
#[derive(Debug, Clone, PartialEq)]
pub struct Provenance {
    pub name: String,
    pub value: String,
    /// `override`, `from FILE`, `default`, or the stats file.
    pub source: String,
}

impl Provenance {
    fn new(name: &str, value: impl ToString, source: impl Into<String>) -> Self {
        Self {
            name: name.into(),
            value: value.to_string(),
            source: source.into(),
        }
    }
}

/// An opened policy's pieces, and where each setting came from.
pub struct OpenedPolicy {
    pub model: Pi0Model,
    pub tokenizer: PromptTokenizer,
    /// With the stats attached.
    pub embodiment: Embodiment,
    pub knobs: Knobs,
    /// The stats file read, if one was.
    pub norm_stats: Option<PathBuf>,
    /// In start-up order.
    pub provenance: Vec<Provenance>,
}

impl OpenedPolicy {
    /// The provenance as log lines ("gate: τ 1.37 (from DIR/embodiment.json)").
    pub fn log(&self) {
        for p in &self.provenance {
            tracing::info!("{}: {} ({})", p.name, p.value, p.source);
        }
    }

    /// The policy of `mode` under the opened knobs, its sampler seeded by `seed`; the embodiment
    /// and knobs come back beside it (the caller maps states and actions with them).
    pub fn into_policy(self, mode: Mode, seed: u64) -> Result<(AtvlaPolicy, Embodiment, Knobs)> {
        let cfg = self.knobs.policy_config(mode, seed);
        let policy = AtvlaPolicy::new(self.model, Some(self.tokenizer), cfg)?;
        Ok((policy, self.embodiment, self.knobs))
    }
}

/// Opens the policy directory `dir` under `o`: the embodiment (`o.embodiment`, else the
/// directory's, else `fallback_embodiment`), its stats (checked against the directory's training
/// stats), the knobs, the model and the tokenizer.
pub fn open(dir: &Path, o: &Overrides, fallback_embodiment: &str) -> Result<OpenedPolicy> {
    let described = PolicyDir::open(dir)?;
    let (embodiment, emb_source) = embodiment_of(dir, described.as_ref(), o, fallback_embodiment)?;
    let mut provenance = vec![Provenance::new(
        "embodiment",
        embodiment.name(),
        emb_source.clone(),
    )];
    let knobs = Knobs::resolve(embodiment.atvla(), o)?;
    provenance.extend(knobs.provenance(o, emb_source.trim_start_matches("from ")));
    let action_dim = embodiment.spec().action_dim;
    if let Some(&d) = knobs.translational_dims.iter().find(|&&d| d >= action_dim) {
        return Err(Error::config(format!(
            "D_tr has dim {d}, embodiment `{}` has {action_dim} action dims",
            embodiment.name()
        )));
    }
    let (embodiment, stats_path, stats_source) = attach_stats(embodiment, o, dir)?;
    provenance.push(Provenance::new(
        "norm stats",
        format!("{:?}", embodiment.spec().normalization).to_lowercase(),
        stats_source.clone(),
    ));
    if let Some(pd) = &described {
        let spec = embodiment.spec();
        let check = pd.check_stats(spec.normalization, spec.norm_stats.as_ref(), &stats_source);
        match check {
            Err(e) if o.allow_stats_mismatch => {
                tracing::warn!("{e} — going on (--allow-stats-mismatch)")
            }
            Err(e) => return Err(e.into()),
            Ok(()) => {}
        }
    }
    let (style, style_source) = match (o.prompt_style, &described) {
        (Some(s), _) => (s, "override".to_string()),
        (None, Some(pd)) => (
            if pd.manifest.prompt_style == "lerobot" {
                PromptStyle::LeRobot
            } else {
                PromptStyle::OpenPi
            },
            format!("from {}", pd.dir.join("policy.json").display()),
        ),
        (None, None) => (PromptStyle::OpenPi, "default".to_string()),
    };
    provenance.push(Provenance::new(
        "prompt style",
        format!("{style:?}"),
        style_source,
    ));
    let (model, tokenizer) =
        model_and_tokenizer(dir, o.tokenizer.as_deref(), style, o.dtype, &o.device)?;
    Ok(OpenedPolicy {
        model,
        tokenizer,
        embodiment,
        knobs,
        norm_stats: stats_path,
        provenance,
    })
}

/// The embodiment `o` names, else the directory's, else `fallback` (with a warning: the
/// directory does not describe itself), and where it came from.
fn embodiment_of(
    dir: &Path,
    described: Option<&PolicyDir>,
    o: &Overrides,
    fallback: &str,
) -> Result<(Embodiment, String)> {
    Ok(match (&o.embodiment, described) {
        (Some(name), _) => (Embodiment::load(name)?, "override".to_string()),
        (None, Some(pd)) => (
            pd.embodiment()?,
            format!("from {}", pd.embodiment_path().display()),
        ),
        (None, None) => {
            tracing::warn!(
                "{} does not describe itself (no policy.json): embodiment `{fallback}` and the \
                 defaults are used; re-export it with `atvla train` to record them",
                dir.display()
            );
            (Embodiment::load(fallback)?, "default".to_string())
        }
    })
}

/// Attaches the stats `o.norm_stats`, else the first of the embodiment's
/// `norm_stats_in_checkpoint` found in `dir`, else leaves the embodiment's own. Returns the file
/// read, if one was, and where the stats came from for the log and the training check.
fn attach_stats(
    embodiment: Embodiment,
    o: &Overrides,
    dir: &Path,
) -> Result<(Embodiment, Option<PathBuf>, String)> {
    let had_own = embodiment.has_norm_stats();
    let path = o
        .norm_stats
        .clone()
        .or_else(|| embodiment.norm_stats_in(dir));
    let embodiment = match &path {
        Some(p) => {
            let bad = |e: &dyn std::fmt::Display| {
                Error::config(format!("norm stats {}: {e}", p.display()))
            };
            let stats = NormStats::from_json_file(p).map_err(|e| bad(&e))?;
            embodiment.with_norm_stats(stats).map_err(|e| bad(&e))?
        }
        None => embodiment,
    };
    let source = match (&o.norm_stats, &path) {
        (Some(p), _) => format!("--norm-stats {}", p.display()),
        (None, Some(p)) => p.display().to_string(),
        (None, None) if had_own => format!("embodiment `{}`", embodiment.name()),
        (None, None) => "none".to_string(),
    };
    Ok((embodiment, path, source))
}

/// The model of `dir` and its prompt tokenizer (`tokenizer`, else `DIR/tokenizer.json`).
pub fn model_and_tokenizer(
    dir: &Path,
    tokenizer: Option<&Path>,
    style: PromptStyle,
    dtype: DType,
    device: &Device,
) -> Result<(Pi0Model, PromptTokenizer)> {
    let model = Pi0Model::from_dir(dir, dtype, device)?;
    let tok_path = tokenizer
        .map(Path::to_path_buf)
        .unwrap_or_else(|| dir.join(TOKENIZER_FILE));
    if !tok_path.exists() {
        return Err(Error::input(format!(
            "no tokenizer: {} does not exist (pass --tokenizer PATH/tokenizer.json)",
            tok_path.display()
        )));
    }
    let tok = PromptTokenizer::from_file(&tok_path, model.cfg.max_token_len, style)?;
    Ok((model, tok))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn overrides_replace_the_embodiments_knobs_and_say_so() {
        let p = Embodiment::load("libero").unwrap().atvla().clone();
        let none = Knobs::resolve(&p, &Overrides::default()).unwrap();
        assert_eq!(none.executed, p.executed_horizon);
        assert_eq!(none.samples, p.samples);
        assert_eq!(none.gate, Gate::from_tau(p.tau));
        let o = Overrides {
            gate: Some(Gate::Above(0.0)),
            translational_dims: Some(vec![1]),
            executed: Some(3),
            samples: Some(2),
            refine_samples: Some(2),
            ..Overrides::default()
        };
        assert_eq!(
            Knobs::resolve(&p, &o).unwrap(),
            Knobs {
                gate: Gate::Above(0.0),
                translational_dims: vec![1],
                executed: 3,
                samples: 2,
                refine_samples: 2,
            }
        );
        assert_eq!(none.refine_samples, 1, "the paper's single refined chunk");
        // Never wins over a calibrated τ, and says it is an override.
        let calibrated = AtvlaParams {
            tau: Some(0.5),
            ..p.clone()
        };
        let never = Overrides {
            gate: Some(Gate::Never),
            ..Overrides::default()
        };
        let k = Knobs::resolve(&calibrated, &never).unwrap();
        assert_eq!(k.gate, Gate::Never);
        assert_eq!(k.provenance(&never, "X")[0].source, "override");
        let k = Knobs::resolve(&calibrated, &Overrides::default()).unwrap();
        let prov = k.provenance(&Overrides::default(), "DIR/embodiment.json");
        assert_eq!(prov[0].value, "τ 0.5");
        assert_eq!(prov[0].source, "from DIR/embodiment.json");
        for bad in [
            Overrides {
                samples: Some(0),
                ..Overrides::default()
            },
            Overrides {
                gate: Some(Gate::Above(f64::NAN)),
                ..Overrides::default()
            },
            // K_r above K (the embodiment's 4), and zero.
            Overrides {
                refine_samples: Some(5),
                ..Overrides::default()
            },
            Overrides {
                refine_samples: Some(0),
                ..Overrides::default()
            },
        ] {
            assert!(Knobs::resolve(&p, &bad).is_err());
        }
    }
}

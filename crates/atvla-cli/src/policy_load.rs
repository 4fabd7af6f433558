//! How a policy directory becomes a policy: one set of flags ([`PolicyArgs`], flattened into
//! every command that opens one) and one call ([`open`]) shared by `serve`, `look`, `calibrate`,
//! `eval offline` and `eval sim`, so the offline commands score the policy exactly as it is
//! served.
//!
//! A directory that describes itself (`atvla_embodiment::policy_dir`: `policy.json`,
//! `embodiment.json`, `norm_stats.json`) needs no other flag; every flag is an override, and the
//! start-up log says for each value where it came from. Stats or a normalisation mode other than
//! the ones of training are refused unless `--allow-stats-mismatch`.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use atvla::data::tokenizer::{PromptStyle, PromptTokenizer};
use atvla::model::Pi0Model;
use atvla_embodiment::policy_dir::{PolicyDir, TOKENIZER_FILE};
use atvla_embodiment::Embodiment;
use atvla_serve::NormStats;
use candle_core::{DType, Device};

use crate::device::DeviceArg;
use crate::knobs::{KnobArgs, Resolved};
use crate::{DTypeArg, StyleArg};

/// The flags of every command that opens a policy directory.
#[derive(clap::Args, Debug, Clone)]
pub struct PolicyArgs {
    /// Policy directory: model.safetensors + atvla.json or LeRobot's config.json; an `atvla
    /// train` export also carries embodiment.json (h, D_tr, K, τ once calibrated),
    /// norm_stats.json, policy.json and tokenizer.json, and then needs no other flag.
    #[arg(long, alias = "policy.path")]
    pub checkpoint: PathBuf,
    /// tokenizer.json (default: CHECKPOINT/tokenizer.json).
    #[arg(long)]
    pub tokenizer: Option<PathBuf>,
    /// Prompt style (default: the directory's policy.json, else openpi).
    #[arg(long, value_enum)]
    pub prompt_style: Option<StyleArg>,
    /// Embodiment: a preset (libero, aloha, droid, tabletop) or a JSON spec (default: the
    /// directory's embodiment.json, else the command's default). It maps request keys to camera
    /// slots and supplies the normalisation, τ, D_tr, h and K.
    #[arg(long, alias = "adapter")]
    pub embodiment: Option<String>,
    #[command(flatten)]
    pub knobs: KnobArgs,
    /// openpi norm_stats.json (default: the embodiment's own, else the first of its
    /// `norm_stats_in_checkpoint` found under CHECKPOINT).
    #[arg(long)]
    pub norm_stats: Option<PathBuf>,
    /// Serve with normalisation stats or a mode other than those the directory was trained with
    /// (policy.json); without it that is refused.
    #[arg(long)]
    pub allow_stats_mismatch: bool,
    #[arg(long, value_enum, default_value_t = DTypeArg::F32)]
    pub dtype: DTypeArg,
    /// Where the model runs: cpu, cuda or cuda:N (CUDA needs a build with `--features cuda`).
    #[arg(long, default_value = "cpu")]
    pub device: DeviceArg,
}

impl PolicyArgs {
    /// `checkpoint` with every other flag at its default.
    pub fn new(checkpoint: PathBuf) -> Self {
        Self {
            checkpoint,
            tokenizer: None,
            prompt_style: None,
            embodiment: None,
            knobs: KnobArgs::default(),
            norm_stats: None,
            allow_stats_mismatch: false,
            dtype: DTypeArg::F32,
            device: DeviceArg::Cpu,
        }
    }
}

/// An opened policy's pieces, and where each setting came from.
pub struct Opened {
    pub model: Pi0Model,
    pub tokenizer: PromptTokenizer,
    /// With the stats attached.
    pub embodiment: Embodiment,
    pub knobs: Resolved,
    /// The stats file read, if one was.
    pub norm_stats: Option<PathBuf>,
    /// `(setting, value, source)` in start-up order.
    pub provenance: Vec<(String, String, String)>,
}

impl Opened {
    /// The provenance as log lines ("τ 1.37 (from DIR/embodiment.json)").
    pub fn log(&self) {
        for (name, value, source) in &self.provenance {
            tracing::info!("{name}: {value} ({source})");
        }
    }
}

/// Opens the policy of `a`: embodiment (`--embodiment`, else the directory's, else
/// `fallback_embodiment`), its stats (checked against the directory's training stats), the knobs,
/// the model and the tokenizer.
pub fn open(a: &PolicyArgs, fallback_embodiment: &str) -> Result<Opened> {
    let dir = &a.checkpoint;
    let described =
        PolicyDir::open(dir).with_context(|| format!("reading policy {}", dir.display()))?;
    let mut provenance = Vec::new();
    let (embodiment, emb_source) = match (&a.embodiment, &described) {
        (Some(name), _) => (Embodiment::load(name)?, "override".to_string()),
        (None, Some(pd)) => (
            pd.embodiment()?,
            format!("from {}", pd.embodiment_path().display()),
        ),
        (None, None) => {
            tracing::warn!(
                "{} does not describe itself (no policy.json): embodiment `{fallback_embodiment}` \
                 and the flags' defaults are used; re-export it with `atvla train` to record them",
                dir.display()
            );
            (
                Embodiment::load(fallback_embodiment)?,
                "default".to_string(),
            )
        }
    };
    provenance.push((
        "embodiment".to_string(),
        embodiment.name().to_string(),
        emb_source.clone(),
    ));
    let knobs_from = emb_source.trim_start_matches("from ").to_string();
    let knobs = a.knobs.resolve(embodiment.atvla())?;
    provenance.extend(a.knobs.provenance(&knobs, &knobs_from));
    if let Some(&d) = knobs
        .translational_dims
        .iter()
        .find(|&&d| d >= embodiment.spec().action_dim)
    {
        bail!(
            "D_tr has dim {d}, embodiment `{}` has {} action dims",
            embodiment.name(),
            embodiment.spec().action_dim
        );
    }
    let had_own_stats = embodiment.has_norm_stats();
    let (embodiment, stats_path) = with_norm_stats(embodiment, a.norm_stats.as_deref(), dir)?;
    let stats_source = match (&a.norm_stats, &stats_path) {
        (Some(p), _) => format!("--norm-stats {}", p.display()),
        (None, Some(p)) => p.display().to_string(),
        (None, None) if had_own_stats => format!("embodiment `{}`", embodiment.name()),
        (None, None) => "none".to_string(),
    };
    provenance.push((
        "norm stats".to_string(),
        format!("{:?}", embodiment.spec().normalization).to_lowercase(),
        stats_source.clone(),
    ));
    if let Some(pd) = &described {
        let check = pd.check_stats(
            embodiment.spec().normalization,
            embodiment.spec().norm_stats.as_ref(),
            &stats_source,
        );
        match check {
            Err(e) if a.allow_stats_mismatch => {
                tracing::warn!("{e} — going on (--allow-stats-mismatch)")
            }
            Err(e) => return Err(e.into()),
            Ok(()) => {}
        }
    }
    let (style, style_source) = match (a.prompt_style, &described) {
        (Some(s), _) => (s.into(), "override".to_string()),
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
    provenance.push((
        "prompt style".to_string(),
        format!("{style:?}"),
        style_source,
    ));
    let device = a.device.open()?;
    let (model, tokenizer) =
        model_and_tokenizer(dir, a.tokenizer.as_deref(), style, a.dtype.dtype(), &device)?;
    Ok(Opened {
        model,
        tokenizer,
        embodiment,
        knobs,
        norm_stats: stats_path,
        provenance,
    })
}

/// Attaches the norm stats the server uses: the file `explicit`, else the first of the
/// embodiment's `norm_stats_in_checkpoint` found under `checkpoint`, else whatever stats the
/// embodiment carries itself. Returns the file read, if one was.
pub fn with_norm_stats(
    embodiment: Embodiment,
    explicit: Option<&Path>,
    checkpoint: &Path,
) -> Result<(Embodiment, Option<PathBuf>)> {
    let stats = explicit
        .map(Path::to_path_buf)
        .or_else(|| embodiment.norm_stats_in(checkpoint));
    let embodiment = match &stats {
        Some(p) => embodiment
            .with_norm_stats(NormStats::from_json_file(p)?)
            .with_context(|| format!("norm stats {}", p.display()))?,
        None => embodiment,
    };
    Ok((embodiment, stats))
}

/// The model of `checkpoint` and its prompt tokenizer (`tokenizer`, else
/// `CHECKPOINT/tokenizer.json`).
pub fn model_and_tokenizer(
    checkpoint: &Path,
    tokenizer: Option<&Path>,
    style: PromptStyle,
    dtype: DType,
    dev: &Device,
) -> Result<(Pi0Model, PromptTokenizer)> {
    let model = Pi0Model::from_dir(checkpoint, dtype, dev)
        .with_context(|| format!("loading {}", checkpoint.display()))?;
    let tok_path = tokenizer
        .map(Path::to_path_buf)
        .unwrap_or_else(|| checkpoint.join(TOKENIZER_FILE));
    if !tok_path.exists() {
        bail!(
            "no tokenizer: {} does not exist (pass --tokenizer PATH/tokenizer.json)",
            tok_path.display()
        );
    }
    let tok = PromptTokenizer::from_file(&tok_path, model.cfg.max_token_len, style)?;
    Ok((model, tok))
}

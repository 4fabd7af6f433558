//! The flags of a policy directory ([`PolicyArgs`], flattened into every command that opens one)
//! and the library call they feed ([`atvla::policy::open`]), shared by `serve`, `look`,
//! `calibrate`, `eval offline` and `eval sim`, so the offline commands score the policy exactly
//! as it is served.
//!
//! A directory that describes itself (`atvla_embodiment::policy_dir`: `policy.json`,
//! `embodiment.json`, `norm_stats.json`) needs no other flag; every flag is an override, and the
//! start-up log says for each value where it came from. Stats or a normalisation mode other than
//! the ones of training are refused unless `--allow-stats-mismatch`.

use std::path::PathBuf;

use anyhow::{Context, Result};
use atvla::policy::open::{OpenedPolicy, Overrides};

use crate::device::DeviceArg;
use crate::knobs::KnobArgs;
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

impl PolicyArgs {
    /// The library's overrides these flags stand for.
    pub fn overrides(&self) -> Result<Overrides> {
        let mut o = Overrides {
            tokenizer: self.tokenizer.clone(),
            prompt_style: self.prompt_style.map(Into::into),
            embodiment: self.embodiment.clone(),
            norm_stats: self.norm_stats.clone(),
            allow_stats_mismatch: self.allow_stats_mismatch,
            dtype: self.dtype.dtype(),
            device: self.device.open()?,
            ..Overrides::default()
        };
        self.knobs.apply(&mut o)?;
        Ok(o)
    }
}

/// Opens the policy of `a` ([`atvla::policy::open::open`]; `fallback_embodiment` for a directory
/// that does not name its own).
pub fn open(a: &PolicyArgs, fallback_embodiment: &str) -> Result<OpenedPolicy> {
    let dir = &a.checkpoint;
    atvla::policy::open::open(dir, &a.overrides()?, fallback_embodiment)
        .with_context(|| format!("opening policy {}", dir.display()))
}

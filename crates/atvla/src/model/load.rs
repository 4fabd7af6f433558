//! Loading π0 from a policy directory: the configuration (`atvla.json` or LeRobot's
//! `config.json`) sized by the weights found, the memory-mapped `model.safetensors`, and the
//! check that every key on disk is one π0 reads.

use std::path::Path;

use candle_core::{DType, Device};

use crate::config::Pi0Config;
use crate::error::{Error, Result};
use crate::model::box_head::BOX_HEAD;
use crate::model::checkpoint::Weights;
use crate::model::crop_embedding::CROP_POS_MLP;
use crate::model::pi0::{param_shapes, Pi0Model, PALIGEMMA};
use crate::model::prefix::VISION_TOWER;
use crate::model::vision::REGISTER_TOKENS;

/// How [`Pi0Model::from_dir_with`] treats the checkpoint.
#[derive(Debug, Clone, Copy, Default)]
pub struct LoadOptions {
    /// Accept (and ignore) keys π0 does not use; by default they are an error naming them.
    pub allow_unknown_keys: bool,
}

impl Pi0Model {
    /// Opens a policy directory: `model.safetensors` plus `atvla.json` (our size description)
    /// or LeRobot's `config.json`. Register tokens found in the checkpoint set `N_r`.
    ///
    /// Keys π0 does not use are an error naming them (a pi0.5 checkpoint, a typo, a foreign
    /// model).
    pub fn from_dir(dir: &Path, dtype: DType, device: &Device) -> Result<Self> {
        Self::from_dir_with(dir, dtype, device, LoadOptions::default())
    }

    /// As [`Self::from_dir`], with [`LoadOptions`].
    pub fn from_dir_with(
        dir: &Path,
        dtype: DType,
        device: &Device,
        opts: LoadOptions,
    ) -> Result<Self> {
        let (cfg, weights) = open_checkpoint(dir, opts, device)?;
        Self::load(&weights, &cfg, dtype, device)
    }
}

/// Opens a policy directory for reading: its configuration (`atvla.json` or LeRobot's
/// `config.json`, with `N_r` and the crop-position MLP sized from the weights found) and its
/// memory-mapped weights. Keys π0 does not use are an error naming them unless
/// `opts.allow_unknown_keys` (a pi0.5 checkpoint, a typo, a foreign model).
pub fn open_checkpoint(
    dir: &Path,
    opts: LoadOptions,
    device: &Device,
) -> Result<(Pi0Config, Weights)> {
    let allow_unknown = opts.allow_unknown_keys;
    let mut cfg = load_config(dir)?;
    let weights = Weights::open(&dir.join("model.safetensors"))?;
    let vision = format!("{PALIGEMMA}.{VISION_TOWER}");
    if let Some([n, _]) = weights
        .shape(&format!("{vision}.{REGISTER_TOKENS}"))
        .as_deref()
    {
        cfg.vision.num_registers = *n;
    }
    if let Some([h, _]) = weights
        .shape(&format!("{CROP_POS_MLP}.fc1.weight"))
        .as_deref()
    {
        cfg.crop_pos_hidden = Some(*h);
    }
    if let Some([h, _]) = weights.shape(&format!("{BOX_HEAD}.fc1.weight")).as_deref() {
        cfg.box_head_hidden = Some(*h);
    }
    cfg.validate()?;
    let known = param_shapes(&cfg, device)?;
    let unknown = weights.unknown_keys(known.iter().map(|(n, _)| n.as_str()));
    if !unknown.is_empty() && !allow_unknown {
        let hint = if unknown
            .iter()
            .any(|k| k.contains("time_mlp_in") || k.contains(".dense."))
        {
            " (adaptive-norm / time-MLP keys: this looks like a pi0.5 checkpoint, which is not supported)"
        } else {
            ""
        };
        return Err(Error::Checkpoint {
            path: weights.path().display().to_string(),
            msg: format!(
                "{} unknown tensor(s), first `{}`{hint}",
                unknown.len(),
                unknown[0]
            ),
        });
    }
    Ok((cfg, weights))
}

/// Reads `atvla.json` if present, else LeRobot's `config.json`.
pub fn load_config(dir: &Path) -> Result<Pi0Config> {
    let ours = dir.join("atvla.json");
    if ours.exists() {
        return Pi0Config::from_json_file(&ours);
    }
    let lr = dir.join("config.json");
    if lr.exists() {
        let text = std::fs::read_to_string(&lr).map_err(|source| Error::Io {
            path: lr.display().to_string(),
            source,
        })?;
        let json: serde_json::Value =
            serde_json::from_str(&text).map_err(|source| Error::Json {
                path: lr.display().to_string(),
                source,
            })?;
        return Pi0Config::from_lerobot_config(&json);
    }
    Err(Error::config(format!(
        "{}: neither atvla.json nor config.json found",
        dir.display()
    )))
}

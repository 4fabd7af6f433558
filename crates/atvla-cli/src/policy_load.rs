//! How a checkpoint directory, an embodiment, a tokenizer and norm stats become the pieces of a
//! policy, shared by `serve`, `calibrate` and `eval-offline` so the offline commands score the
//! policy exactly as it is served.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use atvla::data::tokenizer::{PromptStyle, PromptTokenizer};
use atvla::model::Pi0Model;
use atvla_embodiment::Embodiment;
use atvla_serve::NormStats;
use candle_core::{DType, Device};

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
        .unwrap_or_else(|| checkpoint.join("tokenizer.json"));
    if !tok_path.exists() {
        bail!(
            "no tokenizer: {} does not exist (pass --tokenizer PATH/tokenizer.json)",
            tok_path.display()
        );
    }
    let tok = PromptTokenizer::from_file(&tok_path, model.cfg.max_token_len, style)?;
    Ok((model, tok))
}

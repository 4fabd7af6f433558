//! Checkpoints of a run, in LeRobot's layout (`lerobot/utils/train_utils.py`
//! `save_checkpoint`):
//!
//! ```text
//! OUT/checkpoints/000100/pretrained_model/   model.safetensors (LoRA merged), atvla.json,
//!                                            config.json, norm_stats.json, tokenizer.json,
//!                                            embodiment.json, policy.json
//! OUT/checkpoints/000100/training_state/     trainable.safetensors, optimizer.safetensors,
//!                                            state.json (step, data position, seed, config)
//! OUT/checkpoints/last -> 000100
//! ```
//!
//! A checkpoint is written under a temporary name, synced, renamed into place, and only then is
//! `last` switched to it (a symlink replaced by `rename`), so a kill at any moment leaves `last`
//! naming a complete checkpoint.

use std::collections::HashMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use crate::optim::Moments;
use crate::{AdamW, TrainableParams};
use atvla::model::checkpoint::{self, CheckpointLayout};
use atvla::Pi0Config;
use atvla_embodiment::policy_dir::{self, NORM_STATS_FILE};
use atvla_embodiment::{EmbodimentSpec, NormStats};
use candle_core::{DType, Device, Tensor};
use serde::{Deserialize, Serialize};

use crate::error::{Result, TrainError};

pub const CHECKPOINTS: &str = "checkpoints";
pub const LAST: &str = "last";
pub const PRETRAINED: &str = "pretrained_model";
pub const TRAINING_STATE: &str = "training_state";

/// Which dataset a run reads (checked on resume: a different dataset would not retrace it).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct DatasetFingerprint {
    pub total_episodes: usize,
    pub total_frames: usize,
    /// Samples in one training epoch (after the calibration hold-out).
    pub train_samples: usize,
}

/// Where a run stands after `step` updates.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunState {
    /// Updates taken.
    pub step: u64,
    /// Samples handed out by the data source.
    pub data_position: u64,
    /// The optimiser's own step counter (equals `step`; kept for the bias corrections).
    pub optimizer_step: u64,
    /// The run's configuration without its length (`TrainConfig::identity`).
    pub config: serde_json::Value,
    pub dataset: DatasetFingerprint,
    /// The loss of the last update.
    pub loss: f64,
}

/// What the servable `pretrained_model/` directory holds besides the merged weights.
#[derive(Debug, Clone)]
pub struct Export {
    pub model: Pi0Config,
    pub layout: CheckpointLayout,
    /// The run's starting `model.safetensors`, held open for the whole run: the export writes
    /// each frozen tensor (and the `W` under each adapter over a frozen weight) exactly as
    /// stored there (`TrainableParams::export_plan`), and a file replaced or removed meanwhile
    /// cannot change what it writes. Its pages are released after each read.
    pub stored: Arc<checkpoint::Weights>,
    /// The dtype the frozen base ran in, recorded in the file (`Weights::base_dtype`).
    pub base_dtype: DType,
    /// Write every tensor in `base_dtype` (`TrainConfig::round_export`); otherwise the trained
    /// tensors go in f32 and the frozen ones as stored, so a hand-off from one phase to the
    /// next rounds nothing.
    pub round: bool,
    pub norm_stats: NormStats,
    /// The embodiment of the run (written as `embodiment.json`, τ cleared, stats by reference).
    pub embodiment: EmbodimentSpec,
    /// `openpi` or `lerobot` (recorded in `policy.json`).
    pub prompt_style: String,
    pub tokenizer: Option<PathBuf>,
    /// The base checkpoint's LeRobot `config.json`, copied so LeRobot loads the export.
    pub lerobot_config: Option<PathBuf>,
}

fn sync_file(path: &Path) -> Result<()> {
    std::fs::File::open(path)
        .and_then(|f| f.sync_all())
        .map_err(|e| TrainError::io(path, e))
}

fn sync_dir(path: &Path) -> Result<()> {
    // A directory fsync makes the renames inside it durable.
    std::fs::File::open(path)
        .and_then(|f| f.sync_all())
        .map_err(|e| TrainError::io(path, e))
}

/// Writes `bytes` to `path` and syncs it.
pub fn write_synced(path: &Path, bytes: &[u8]) -> Result<()> {
    let mut f = std::fs::File::create(path).map_err(|e| TrainError::io(path, e))?;
    f.write_all(bytes)
        .and_then(|_| f.sync_all())
        .map_err(|e| TrainError::io(path, e))
}

fn save_tensors(map: &HashMap<String, Tensor>, path: &Path) -> Result<()> {
    candle_core::safetensors::save(map, path).map_err(|e| TrainError::file(path, e.to_string()))?;
    sync_file(path)
}

fn mkdir(path: &Path) -> Result<()> {
    std::fs::create_dir_all(path).map_err(|e| TrainError::io(path, e))
}

fn json<T: Serialize>(v: &T) -> Result<Vec<u8>> {
    serde_json::to_vec_pretty(v).map_err(|e| TrainError::Config(e.to_string()))
}

/// The servable directory: merged weights in the base's layout (dtypes as [`Export::round`]
/// says), the size description,
/// normalisation stats and tokenizer, and the description of how it was trained
/// (`atvla_embodiment::policy_dir`), so `atvla serve --checkpoint DIR` (and LeRobot, through the
/// copied `config.json`) loads it as it is.
pub fn write_pretrained(dir: &Path, params: &TrainableParams, export: &Export) -> Result<()> {
    mkdir(dir)?;
    let weights = dir.join("model.safetensors");
    let round_to = export.round.then_some(export.base_dtype);
    checkpoint::save_plan(
        params.export_plan(Some(&export.stored), round_to),
        export.layout,
        export.base_dtype,
        &weights,
    )?;
    sync_file(&weights)?;
    write_synced(&dir.join("atvla.json"), &json(&export.model)?)?;
    let stats = serde_json::json!({ "norm_stats": export.norm_stats });
    write_synced(&dir.join(NORM_STATS_FILE), &json(&stats)?)?;
    let described = policy_dir::files(
        &export.embodiment,
        &export.norm_stats,
        &export.prompt_style,
        export.tokenizer.is_some(),
    )
    .map_err(|e| TrainError::Config(e.to_string()))?;
    for (name, bytes) in described {
        write_synced(&dir.join(name), &bytes)?;
    }
    for (src, name) in [
        (&export.tokenizer, "tokenizer.json"),
        (&export.lerobot_config, "config.json"),
    ] {
        if let Some(src) = src {
            let dst = dir.join(name);
            std::fs::copy(src, &dst).map_err(|e| TrainError::io(src, e))?;
            sync_file(&dst)?;
        }
    }
    Ok(())
}

/// The trainable tensors and AdamW's moments by parameter name.
fn training_tensors(opt: &AdamW) -> (HashMap<String, Tensor>, HashMap<String, Tensor>) {
    let mut params = HashMap::new();
    let mut moments = HashMap::new();
    for (g, group) in opt.groups.iter().enumerate() {
        for (i, (name, var)) in group.params.iter().enumerate() {
            params.insert(name.clone(), var.as_tensor().detach());
            if let Some(Some(m)) = opt.moments.get(g).and_then(|ms| ms.get(i)) {
                moments.insert(format!("m/{name}"), m.m.clone());
                moments.insert(format!("v/{name}"), m.v.clone());
            }
        }
    }
    (params, moments)
}

/// The directory name of step `step` (LeRobot pads to 6 digits).
pub fn step_dir_name(step: u64) -> String {
    format!("{step:06}")
}

/// The environment variable of `failpoint`.
pub const FAILPOINT_ENV: &str = "ATVLA_FAILPOINT";

/// A test hook: with `ATVLA_FAILPOINT=checkpoint:POINT@STEP` the process aborts (no unwinding,
/// no cleanup: what a SIGKILL or a power cut leaves) at `POINT` of checkpoint `STEP`'s write,
/// so the crash-safety of [`save`] is tested at each of its steps. Unset, it does nothing.
fn failpoint(point: &str, step: u64) {
    if let Ok(v) = std::env::var(FAILPOINT_ENV) {
        if v == format!("checkpoint:{point}@{step}") {
            eprintln!("{FAILPOINT_ENV}={v}: aborting");
            std::process::abort();
        }
    }
}

/// Writes checkpoint `state.step` atomically and points `last` at it. Returns its directory.
pub fn save(
    out: &Path,
    params: &TrainableParams,
    opt: &AdamW,
    state: &RunState,
    export: &Export,
) -> Result<PathBuf> {
    let root = out.join(CHECKPOINTS);
    mkdir(&root)?;
    let name = step_dir_name(state.step);
    let tmp = root.join(format!(".{name}.tmp"));
    if tmp.exists() {
        std::fs::remove_dir_all(&tmp).map_err(|e| TrainError::io(&tmp, e))?;
    }
    let ts = tmp.join(TRAINING_STATE);
    mkdir(&ts)?;
    let (p, m) = training_tensors(opt);
    save_tensors(&p, &ts.join("trainable.safetensors"))?;
    failpoint("trainable", state.step);
    save_tensors(&m, &ts.join("optimizer.safetensors"))?;
    write_synced(&ts.join("state.json"), &json(state)?)?;
    failpoint("training_state", state.step);
    write_pretrained(&tmp.join(PRETRAINED), params, export)?;
    failpoint("pretrained", state.step);
    sync_dir(&ts)?;
    sync_dir(&tmp)?;
    let fin = root.join(&name);
    if fin.exists() {
        // A resumed run re-reaching a step it saved before replaces that copy.
        std::fs::remove_dir_all(&fin).map_err(|e| TrainError::io(&fin, e))?;
    }
    std::fs::rename(&tmp, &fin).map_err(|e| TrainError::io(&fin, e))?;
    failpoint("renamed", state.step);
    let link_tmp = root.join(".last.tmp");
    let _ = std::fs::remove_file(&link_tmp);
    std::os::unix::fs::symlink(&name, &link_tmp).map_err(|e| TrainError::io(&link_tmp, e))?;
    failpoint("linked", state.step);
    std::fs::rename(&link_tmp, root.join(LAST)).map_err(|e| TrainError::io(&root, e))?;
    sync_dir(&root)?;
    Ok(fin)
}

/// The checkpoint `last` names and its state, or `None` when the run has none yet.
pub fn load_last(out: &Path) -> Result<Option<(PathBuf, RunState)>> {
    let last = out.join(CHECKPOINTS).join(LAST);
    if std::fs::symlink_metadata(&last).is_err() {
        return Ok(None);
    }
    let dir = std::fs::canonicalize(&last).map_err(|e| {
        TrainError::file(&last, format!("does not name a checkpoint directory: {e}"))
    })?;
    let sp = dir.join(TRAINING_STATE).join("state.json");
    let text = std::fs::read_to_string(&sp).map_err(|e| TrainError::io(&sp, e))?;
    let state: RunState = serde_json::from_str(&text)
        .map_err(|e| TrainError::file(&sp, format!("corrupt run state: {e}")))?;
    Ok(Some((dir, state)))
}

fn load_tensors(path: &Path, device: &Device) -> Result<HashMap<String, Tensor>> {
    candle_core::safetensors::load(path, device)
        .map_err(|e| TrainError::file(path, format!("corrupt or unreadable tensors: {e}")))
}

/// Puts the checkpoint's trainable values and moments back into `opt`'s variables (the same
/// `Var`s the model reads) and restores its step counter.
pub fn restore(dir: &Path, opt: &mut AdamW, state: &RunState, device: &Device) -> Result<()> {
    let ts = dir.join(TRAINING_STATE);
    let pp = ts.join("trainable.safetensors");
    let mp = ts.join("optimizer.safetensors");
    let p = load_tensors(&pp, device)?;
    let m = load_tensors(&mp, device)?;
    for (g, group) in opt.groups.iter().enumerate() {
        for (i, (name, var)) in group.params.iter().enumerate() {
            let t = p.get(name).ok_or_else(|| {
                TrainError::Resume(format!(
                    "{} has no trainable tensor `{name}`: it was written with another trainable set",
                    pp.display()
                ))
            })?;
            if t.dims() != var.dims() || t.dtype() != var.dtype() {
                return Err(TrainError::Resume(format!(
                    "{}: `{name}` is {:?} {:?}, the run trains {:?} {:?}",
                    pp.display(),
                    t.dtype(),
                    t.dims(),
                    var.dtype(),
                    var.dims()
                )));
            }
            var.set(t)?;
            opt.moments[g][i] = match (m.get(&format!("m/{name}")), m.get(&format!("v/{name}"))) {
                (Some(a), Some(b)) => Some(Moments {
                    m: a.clone(),
                    v: b.clone(),
                }),
                (None, None) => None,
                _ => {
                    return Err(TrainError::Resume(format!(
                        "{}: only one of the two moments of `{name}` is present",
                        mp.display()
                    )))
                }
            };
        }
    }
    if p.len() != opt.groups.iter().map(|g| g.params.len()).sum::<usize>() {
        return Err(TrainError::Resume(format!(
            "{} holds {} tensors, the run trains {}",
            pp.display(),
            p.len(),
            opt.groups.iter().map(|g| g.params.len()).sum::<usize>()
        )));
    }
    opt.step = state.optimizer_step;
    Ok(())
}

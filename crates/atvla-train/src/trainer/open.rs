//! Opening a run, step by step (what `Trainer::new` composes): the previous run in `out`, the
//! base checkpoint and the model with the AtVLA modules added, the dataset side (the
//! normalisation statistics, the rows and the crop branch), the trainable parameters, resuming
//! from the last checkpoint, and the run's configuration written beside it.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use crate::select::group_of;
use crate::{AdamW, TrainableParams};
use atvla::data::tokenizer::{PromptStyle, PromptTokenizer};
use atvla::model::checkpoint::{add_modules, load_params_with, Weights};
use atvla::model::pi0::open_checkpoint;
use atvla::model::LoadOptions;
use atvla::objective::{BatchSource, Objectives};
use atvla::policy::atvla::{Mode, PolicyConfig};
use atvla::policy::gate::Gate;
use atvla::Pi0Config;
use atvla_dataset::boxes::Boxes;
use atvla_dataset::loader::Split;
use atvla_dataset::LeRobotDataset;
use atvla_embodiment::{Embodiment, EmbodimentSpec, NormStats};
use candle_core::{DType, Device};

use crate::config::{AddModules, AtvlaConfig, TrainConfig};
use crate::crops::CropAssembler;
use crate::curriculum::CropInput;
use crate::data::{
    key_map, norm_stats, run_split, tokenizer_path, DatasetSource, Layout, RegionSource, RowBuilder,
};
use crate::error::{Result, TrainError};
use crate::metrics::MetricsLog;
use crate::state::{self, DatasetFingerprint, RunState};

use super::{CropBranch, TrainerPaths};

/// Seeds the initialisation of added modules (independent of the LoRA initialisation).
const ADD_STREAM: u64 = 0x0ADD_0ADD_0ADD_0ADD;

fn read_norm_stats(path: &Path) -> Result<NormStats> {
    NormStats::from_json_file(path).map_err(|e| TrainError::file(path, e.to_string()))
}

/// The base checkpoint of a run: its configuration, the model the run trains (with the AtVLA
/// modules `add` asks for), its weights, and the dtype the frozen base runs in.
pub(super) fn open_base(
    cfg: &TrainConfig,
    paths: &TrainerPaths,
    device: &Device,
) -> Result<(Pi0Config, Pi0Config, Weights, DType)> {
    let (base_cfg, weights) = open_checkpoint(&paths.checkpoint, LoadOptions::default(), device)?;
    let model_cfg = with_added_modules(&base_cfg, &cfg.add);
    // The base's dtype, not the first key's: an earlier phase's export keeps what it
    // trained in f32 beside a bf16 base.
    let dtype = cfg
        .base_dtype
        .resolve(weights.base_dtype().unwrap_or(DType::F32));
    Ok((base_cfg, model_cfg, weights, dtype))
}

/// What a run reads from its dataset besides the samples: the split, the normalisation
/// statistics (and where they came from), the embodiment the export records, the tokenizer,
/// how samples become rows, the step's objectives and the crop branch.
pub(super) struct RunData {
    pub split: Split,
    pub stats: NormStats,
    pub norm_stats_from: String,
    pub export_spec: EmbodimentSpec,
    pub tok_path: PathBuf,
    pub rows: RowBuilder,
    pub objectives: Objectives,
    pub crops: Option<CropBranch>,
}

/// The dataset side of a run over `ds` for the model `model_cfg`: the key map and the
/// embodiment checked against both, the episode split, the statistics, the rows.
pub(super) fn open_data(
    cfg: &TrainConfig,
    paths: &TrainerPaths,
    ds: &LeRobotDataset,
    model_cfg: &Pi0Config,
) -> Result<RunData> {
    let map = key_map(&cfg.data, ds)?;
    let emb = Embodiment::load(&cfg.data.embodiment)?;
    let layout = Layout::new(ds, &map, &emb, model_cfg)?;
    let split = run_split(ds, cfg)?;
    let (stats, norm_stats_from) = resolve_norm_stats(paths, &emb, ds, &layout, &split)?;
    let emb = emb.with_norm_stats(stats.clone())?;
    let export_spec = emb.spec().clone();
    let tok_path = tokenizer_path(&paths.checkpoint, paths.tokenizer.as_deref())?;
    let (rows, objectives, crops) = row_builder(cfg, paths, ds, layout, emb, model_cfg, &tok_path)?;
    Ok(RunData {
        split,
        stats,
        norm_stats_from,
        export_spec,
        tok_path,
        rows,
        objectives,
        crops,
    })
}

/// What a resumed run checks it still trains on: the dataset's size and the training split's.
pub(super) fn dataset_fingerprint(ds: &LeRobotDataset, split: &Split) -> DatasetFingerprint {
    DatasetFingerprint {
        total_episodes: ds.episodes.len(),
        total_frames: ds.len(),
        train_samples: split.train.len(),
    }
}

/// Writes the run's configuration as `train_config.json` (synced), what a resume compares.
pub(super) fn write_config(cfg: &TrainConfig, cfg_path: &Path) -> Result<()> {
    let cfg_json = serde_json::to_vec_pretty(cfg).map_err(|e| TrainError::Config(e.to_string()))?;
    state::write_synced(cfg_path, &cfg_json)
}

/// The run `out` already holds: refused when starting fresh, required (its last checkpoint,
/// if any) when resuming.
pub(super) fn previous_run(
    out: &Path,
    cfg_path: &Path,
    resume: bool,
) -> Result<Option<(PathBuf, RunState)>> {
    if resume {
        if !cfg_path.is_file() {
            return Err(TrainError::Resume(format!(
                "{} holds no run (no train_config.json)",
                out.display()
            )));
        }
        state::load_last(out)
    } else {
        if cfg_path.exists() {
            return Err(TrainError::Config(format!(
                "{} already holds a run: pass --resume to continue it, or choose another --out",
                out.display()
            )));
        }
        Ok(None)
    }
}

/// The model the run trains: the base's configuration with the AtVLA modules `add` asks for.
fn with_added_modules(base: &Pi0Config, add: &AddModules) -> Pi0Config {
    let mut m = base.clone();
    if add.registers > 0 {
        m.vision.num_registers = add.registers;
    }
    if add.crop_pos_mlp.is_some() {
        m.crop_pos_hidden = add.crop_pos_mlp;
    }
    if add.box_head.is_some() {
        m.box_head_hidden = add.box_head;
    }
    m
}

/// The normalisation statistics and where they came from: `--norm-stats`, else the
/// embodiment's, else the checkpoint's, else computed over the training episodes.
fn resolve_norm_stats(
    paths: &TrainerPaths,
    emb: &Embodiment,
    ds: &LeRobotDataset,
    layout: &Layout,
    split: &Split,
) -> Result<(NormStats, String)> {
    Ok(if let Some(p) = &paths.norm_stats {
        (read_norm_stats(p)?, p.display().to_string())
    } else if emb.has_norm_stats() {
        let s = emb.spec().norm_stats.clone().unwrap_or_default();
        (s, format!("embodiment `{}`", emb.name()))
    } else if let Some(p) = emb.norm_stats_in(&paths.checkpoint) {
        (read_norm_stats(&p)?, p.display().to_string())
    } else {
        let s = norm_stats(ds, layout, emb, &split.train)?;
        let from = format!(
            "computed over the {} training episodes",
            split.train_episodes.len()
        );
        (s, from)
    })
}

/// How dataset samples become training rows (the embodiment with the run's statistics, the
/// tokenizer, the box sidecar's regions), the step's objective weights and the crop branch.
fn row_builder(
    cfg: &TrainConfig,
    paths: &TrainerPaths,
    ds: &LeRobotDataset,
    layout: Layout,
    emb: Embodiment,
    model_cfg: &Pi0Config,
    tok_path: &Path,
) -> Result<(RowBuilder, Objectives, Option<CropBranch>)> {
    let style = match cfg.data.prompt_style.as_str() {
        "lerobot" => PromptStyle::LeRobot,
        _ => PromptStyle::OpenPi,
    };
    let tokenizer = PromptTokenizer::from_file(tok_path, model_cfg.max_token_len, style)?;
    let regions = match &cfg.atvla {
        Some(a) => Some(region_source(a, ds, &paths.dataset, &layout)?),
        None => None,
    };
    let (objectives, crops) = crop_branch(cfg, regions.as_ref(), &emb, model_cfg, tok_path, style)?;
    let rows = RowBuilder {
        layout,
        embodiment: emb,
        tokenizer,
        image_size: model_cfg.vision.image_size,
        max_state_dim: model_cfg.max_state_dim,
        max_action_dim: model_cfg.max_action_dim,
        regions,
    };
    Ok((rows, objectives, crops))
}

/// The step's objective weights and, for a run with AtVLA's `atvla` section, the crop branch
/// with the deployed locate stage's settings (K, h, D_tr of the embodiment, the gate always
/// open).
fn crop_branch(
    cfg: &TrainConfig,
    regions: Option<&RegionSource>,
    emb: &Embodiment,
    model_cfg: &Pi0Config,
    tok_path: &Path,
    style: PromptStyle,
) -> Result<(Objectives, Option<CropBranch>)> {
    let (Some(a), Some(src)) = (&cfg.atvla, regions) else {
        return Ok((Objectives::pi0(), None));
    };
    let p = emb.atvla();
    check_atvla(a, model_cfg, p.executed_horizon)?;
    let objectives = Objectives {
        lambda_ag: a.lambda_ag,
        lambda_cp: a.lambda_cp,
        lambda_ag_crop: a.lambda_ag_crop,
        near_term: p.executed_horizon,
    };
    let branch = CropBranch {
        assembler: CropAssembler {
            crops: a.crops,
            slot: src.slot,
            image_size: model_cfg.vision.image_size,
            grid: model_cfg.vision.grid(),
            patch: model_cfg.vision.patch_size,
            seed: cfg.seed,
        },
        policy: PolicyConfig {
            mode: Mode::Atvla,
            samples: p.samples,
            horizon_executed: p.executed_horizon,
            gate: Gate::Always,
            translational_dims: p.translational_dims.clone(),
            ..PolicyConfig::default()
        },
        tokenizer: tok_path.to_owned(),
        max_token_len: model_cfg.max_token_len,
        style,
        loaded: None,
    };
    Ok((objectives, Some(branch)))
}

/// The run's parameters: what it trains in full read in f32 (exact where an earlier phase
/// wrote it so), the frozen rest in the base's dtype, the AtVLA modules the base lacks added,
/// the per-group rate multipliers applied.
pub(super) fn trainable_params(
    cfg: &TrainConfig,
    weights: &Weights,
    base_cfg: &Pi0Config,
    model_cfg: &Pi0Config,
    dtype: DType,
    device: &Device,
) -> Result<TrainableParams> {
    let spec = cfg.trainable_spec();
    let f32_if_trained = |key: &str| {
        Some(if group_of(&spec, model_cfg, key).is_some() {
            DType::F32
        } else {
            dtype
        })
    };
    let mut base = load_params_with(weights, base_cfg, &f32_if_trained, device)?;
    if model_cfg != base_cfg {
        let added = add_modules(
            &mut base,
            base_cfg,
            model_cfg,
            cfg.seed ^ ADD_STREAM,
            device,
        )?;
        tracing::info!(
            added = added.len(),
            "added AtVLA modules to the checkpoint: {added:?}"
        );
    }
    // The optimiser gets clones of the same `Var`s (shared storage): restoring or updating
    // one updates the tensors the model is built from.
    let mut params =
        TrainableParams::new(base, model_cfg, &spec, cfg.optimizer.weight_decay, cfg.seed)?;
    for g in params.groups.iter_mut() {
        if let Some(s) = cfg.optimizer.lr_scale.get(&g.name) {
            g.lr_scale = *s;
        }
    }
    Ok(params)
}

/// Resumes from the last checkpoint (after checking it is this run on this dataset: the
/// optimiser state, the data position and the last loss restored) or starts at step 0; the
/// metrics log either way, and the last loss.
pub(super) fn continue_or_start(
    last: Option<(PathBuf, RunState)>,
    cfg: &TrainConfig,
    fingerprint: &DatasetFingerprint,
    (opt, source): (&mut AdamW, &mut DatasetSource),
    out: &Path,
    resume: bool,
    device: &Device,
) -> Result<(MetricsLog, f64)> {
    let metrics_path = out.join("metrics.jsonl");
    let Some((dir, st)) = last else {
        if resume {
            tracing::warn!(
                "{} has no checkpoint yet: starting the run from step 0",
                out.display()
            );
        }
        return Ok((MetricsLog::open(&metrics_path, None)?, f64::NAN));
    };
    if st.config != cfg.identity() {
        return Err(TrainError::Resume(format!(
            "the configuration differs from the one {} was trained with (only `steps` may \
             change on resume); saved: {}",
            dir.display(),
            st.config
        )));
    }
    if st.dataset != *fingerprint {
        return Err(TrainError::Resume(format!(
            "the dataset differs from the run's: saved {:?}, now {:?}",
            st.dataset, fingerprint
        )));
    }
    state::restore(&dir, opt, &st, device)?;
    source.seek(st.data_position)?;
    tracing::info!(step = st.step, checkpoint = %dir.display(), "resuming");
    Ok((MetricsLog::open(&metrics_path, Some(st.step))?, st.loss))
}

/// The box sidecar of `a` and the camera it annotates, checked against the dataset and the
/// model's camera slots.
fn region_source(
    a: &AtvlaConfig,
    ds: &LeRobotDataset,
    root: &Path,
    layout: &Layout,
) -> Result<RegionSource> {
    let path = {
        let p = Path::new(&a.boxes);
        if p.is_absolute() {
            p.to_path_buf()
        } else {
            root.join(p)
        }
    };
    if a.boxes.is_empty() {
        return Err(TrainError::Config(
            "atvla.boxes: no box sidecar given (crops, L_ag and L_cp read the task-relevant \
             boxes; `atvla train --boxes FILE`)"
                .into(),
        ));
    }
    let boxes = Boxes::read(&path, ds)?;
    let camera = match &a.camera {
        Some(c) => c.clone(),
        None => {
            let mut cams: Vec<&str> = boxes.boxes.keys().map(|k| k.camera.as_str()).collect();
            cams.dedup();
            cams.sort_unstable();
            cams.dedup();
            match cams.as_slice() {
                [one] => one.to_string(),
                [] => {
                    return Err(TrainError::file(&path, "the box sidecar holds no box"));
                }
                many => {
                    return Err(TrainError::Config(format!(
                        "{}: boxes for several cameras ({}): set atvla.camera",
                        path.display(),
                        many.join(", ")
                    )))
                }
            }
        }
    };
    let slot = layout
        .slots
        .iter()
        .position(|s| s.as_deref() == Some(camera.as_str()))
        .ok_or_else(|| {
            TrainError::Mismatch(format!(
                "the crop camera `{camera}` feeds no model camera slot (slots: {:?})",
                layout.slots
            ))
        })?;
    Ok(RegionSource {
        boxes: Arc::new(boxes),
        camera,
        slot,
    })
}

/// What the AtVLA objectives need of the model.
fn check_atvla(a: &AtvlaConfig, m: &Pi0Config, near_term: usize) -> Result<()> {
    if a.lambda_cp > 0.0 && m.box_head_hidden.is_none() {
        return Err(TrainError::Config(
            "atvla.lambda_cp > 0 needs a box head: the checkpoint has none; add one with \
             add.box_head"
                .into(),
        ));
    }
    if (a.lambda_ag > 0.0 || a.lambda_ag_crop > 0.0)
        && (near_term == 0 || near_term > m.action_horizon)
    {
        return Err(TrainError::Config(format!(
            "L_ag reads the first h = {near_term} action tokens: the embodiment's \
             executed_horizon must be 1..={}",
            m.action_horizon
        )));
    }
    if a.crops != CropInput::None && m.crop_pos_hidden.is_none() {
        tracing::warn!(
            "the model has no crop-position MLP (add.crop_pos_mlp): crop tokens carry no box \
             embedding"
        );
    }
    Ok(())
}

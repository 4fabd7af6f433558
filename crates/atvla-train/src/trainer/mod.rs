//! The run loop: open and check everything (dataset, embodiment, base checkpoint, tokenizer,
//! normalisation), then update, log, and checkpoint until the configured step, resuming from
//! the last checkpoint when asked.

use std::path::PathBuf;
use std::sync::Arc;
use std::time::Instant;

use crate::{train_step, AdamW, Schedule, SingleProcess, StepOptions, StepReport, TrainableParams};
use atvla::data::tokenizer::{PromptStyle, PromptTokenizer};
use atvla::objective::{flow_matching_loss, training_loss, Batch, BatchSource};
use atvla::policy::atvla::{AtvlaPolicy, PolicyConfig};
use atvla::Pi0Config;
use atvla_dataset::LeRobotDataset;
use candle_core::{DType, Device};
use rand::SeedableRng;

use crate::config::TrainConfig;
use crate::crops::{CropAssembler, CropCounts, ReadyBatches, RowRegion};
use crate::curriculum::CropInput;
use crate::data::{DatasetSource, Row};
use crate::error::{Result, TrainError};
use crate::metrics::{MetricsLog, Record};
use crate::state::{self, DatasetFingerprint, Export, RunState};

mod open;
use open::{
    continue_or_start, dataset_fingerprint, open_base, open_data, previous_run, trainable_params,
    write_config,
};

/// The files a run reads and writes.
#[derive(Debug, Clone)]
pub struct TrainerPaths {
    /// LeRobot dataset root (`meta/info.json`).
    pub dataset: PathBuf,
    /// Base policy directory (`model.safetensors` + `config.json` or `atvla.json`).
    pub checkpoint: PathBuf,
    /// Run directory: `train_config.json`, `metrics.jsonl`, `loss.png`, `checkpoints/`.
    pub out: PathBuf,
    /// `tokenizer.json`; default: the one in `checkpoint`.
    pub tokenizer: Option<PathBuf>,
    /// openpi `norm_stats.json`; default: the embodiment's, the checkpoint's, else computed
    /// over the training episodes.
    pub norm_stats: Option<PathBuf>,
}

/// What one finished update reports to the caller (progress bars, logs).
#[derive(Debug, Clone)]
pub struct Progress {
    pub total_steps: u64,
    pub report: StepReport,
    pub record: Record,
    /// Set when this update was followed by a checkpoint.
    pub saved: Option<PathBuf>,
}

/// A training run, ready to step.
pub struct Trainer {
    pub cfg: TrainConfig,
    pub paths: TrainerPaths,
    pub model_cfg: Pi0Config,
    /// Where the normalisation statistics came from (for the log).
    pub norm_stats_from: String,
    params: TrainableParams,
    opt: AdamW,
    schedule: Schedule,
    source: DatasetSource,
    step_opts: StepOptions,
    export: Export,
    fingerprint: DatasetFingerprint,
    metrics: MetricsLog,
    last_loss: f64,
    /// The crop branch (runs with `atvla.crops`), with what its rollout crops need.
    crops: Option<CropBranch>,
}

/// The crop branch of a run: the assembler and the deployed locate stage's settings.
struct CropBranch {
    assembler: CropAssembler,
    policy: PolicyConfig,
    tokenizer: PathBuf,
    max_token_len: usize,
    style: PromptStyle,
    /// The rollout policy's tokenizer, handed back after each micro-batch: parsed once per run,
    /// not once per step (PaliGemma's tokenizer.json is tens of MB of JSON).
    loaded: Option<PromptTokenizer>,
}

/// Separates the rollout policies' noise stream from the other streams.
const ROLLOUT_STREAM: u64 = 0x5A11_E7C7_0B5E_55ED;

/// The seed of update `step`'s noise and time: a SplitMix64 finaliser over (seed, step), so
/// the stream of any step is reproducible without replaying the ones before it.
pub fn step_seed(seed: u64, step: u64) -> u64 {
    let mut z = seed ^ step.wrapping_mul(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

impl Trainer {
    /// Opens a fresh run (`resume = false`: `out` must not hold one) or continues the run in
    /// `out` from its last checkpoint (`resume = true`).
    pub fn new(
        cfg: TrainConfig,
        paths: TrainerPaths,
        resume: bool,
        device: Device,
    ) -> Result<Self> {
        cfg.validate()?;
        let out = &paths.out;
        let cfg_path = out.join("train_config.json");
        let last = previous_run(out, &cfg_path, resume)?;

        let ds = Arc::new(LeRobotDataset::open(&paths.dataset)?);
        let (base_cfg, model_cfg, weights, dtype) = open_base(&cfg, &paths, &device)?;
        let data = open_data(&cfg, &paths, &ds, &model_cfg)?;

        let layout_kind = weights.layout();
        let stored = Arc::new(weights);
        let params = trainable_params(&cfg, &stored, &base_cfg, &model_cfg, dtype, &device)?;
        let mut opt = AdamW::new(cfg.adamw(), params.groups.clone())?;
        let fingerprint = dataset_fingerprint(&ds, &data.split);
        let mut source = DatasetSource::new(
            ds,
            data.rows,
            data.split.train,
            &cfg.data,
            cfg.seed,
            cfg.batch_size,
            device.clone(),
        )?;
        let lerobot_config = paths.checkpoint.join("config.json");
        let export = Export {
            model: model_cfg.clone(),
            layout: layout_kind,
            stored,
            base_dtype: dtype,
            round: cfg.round_export,
            norm_stats: data.stats,
            embodiment: data.export_spec,
            prompt_style: cfg.data.prompt_style.clone(),
            tokenizer: Some(data.tok_path),
            lerobot_config: lerobot_config.is_file().then_some(lerobot_config),
        };

        std::fs::create_dir_all(out).map_err(|e| TrainError::io(out, e))?;
        let (metrics, last_loss) = continue_or_start(
            last,
            &cfg,
            &fingerprint,
            (&mut opt, &mut source),
            out,
            resume,
            &device,
        )?;
        write_config(&cfg, &cfg_path)?;
        let step_opts = StepOptions {
            accumulation: cfg.accumulation,
            dtype,
            recompute: cfg.recompute,
            objectives: data.objectives,
            shards: cfg.shards,
        };
        Ok(Self {
            schedule: cfg.schedule(),
            cfg,
            paths,
            model_cfg,
            norm_stats_from: data.norm_stats_from,
            params,
            opt,
            source,
            step_opts,
            export,
            fingerprint,
            metrics,
            last_loss,
            crops: data.crops,
        })
    }

    /// The dtype the frozen base runs in (trained tensors are f32 `Var`s, cast to it).
    pub fn base_dtype(&self) -> DType {
        self.step_opts.dtype
    }

    /// Updates taken so far.
    pub fn step(&self) -> u64 {
        self.opt.step
    }

    /// `(trainable, total)` parameter counts.
    pub fn parameter_counts(&self) -> (usize, usize) {
        let trainable: usize = self
            .opt
            .groups
            .iter()
            .flat_map(|g| g.params.iter())
            .map(|(_, v)| v.elem_count())
            .sum();
        let lora: usize = self
            .params
            .adapters
            .values()
            .map(|a| a.a.elem_count() + a.b.elem_count())
            .sum();
        let base: usize = self.params.tensors.values().map(|t| t.elem_count()).sum();
        (trainable, base + lora)
    }

    /// Samples in one training epoch.
    pub fn epoch_len(&self) -> usize {
        self.source.epoch_len()
    }

    /// The batch of dataset rows `indices`, built as the training batches are.
    pub fn batch_of(&self, indices: &[usize]) -> Result<Batch> {
        self.source.batch_of(indices)
    }

    /// The flow-matching loss of the current parameters on dataset rows `indices`, with noise
    /// and time drawn from `seed` (the same for every call): an evaluation loss, no gradient
    /// kept.
    ///
    /// A run with AtVLA's objectives evaluates them all (`L_π0 + λ_cp·L_cp + λ_ag·L_ag`), with
    /// the ground-truth crop of every annotated row (the curriculum at its start: no rollout, no
    /// dropout), so the value does not depend on the draws.
    pub fn loss_on(&self, indices: &[usize], seed: u64) -> Result<f64> {
        let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
        let device = self.source.device().clone();
        let model = self
            .params
            .model(&self.model_cfg, self.step_opts.dtype, &device)?;
        let Some(branch) = &self.crops else {
            let batch = self.source.batch_of(indices)?;
            let loss = flow_matching_loss(&model, &batch, &mut rng)?.detach();
            return Ok(loss.to_dtype(DType::F64)?.to_scalar::<f64>()?);
        };
        let rows = self.source.rows_of(indices)?;
        let regions = regions_of(&rows)?;
        let mut no_rollout = |_: &atvla::policy::atvla::Observation| -> Result<_> {
            Err(TrainError::Config(
                "an evaluation at the curriculum's start draws no rollout crop".into(),
            ))
        };
        let (crop, targets, _) =
            branch
                .assembler
                .assemble(&regions, 0, 0.0, &mut no_rollout, &device)?;
        let mut batch = self.source.rows.batch(rows, &device)?;
        batch.crop = crop;
        batch.grounding = targets;
        let loss = training_loss(&model, &batch, &self.step_opts.objectives, &mut rng)?
            .total
            .detach();
        Ok(loss.to_dtype(DType::F64)?.to_scalar::<f64>()?)
    }

    /// The next update's micro-batches with their crop segments and region targets. Rollout
    /// crops run the deployed locate stage on a model over the current weights (inference
    /// kernels, no gradient), its noise seeded by the batch's data position.
    fn crop_batches(
        &mut self,
        branch: &mut CropBranch,
        progress: f64,
    ) -> Result<(ReadyBatches, CropCounts)> {
        let mut ready = ReadyBatches::default();
        let mut counts = CropCounts::default();
        for _ in 0..self.cfg.accumulation {
            let first = self.source.position();
            let rows = self.source.next_rows()?;
            let device = self.source.device().clone();
            let mut policy: Option<AtvlaPolicy> = None;
            let mut spare = branch.loaded.take();
            let (tok_path, max_len, style) =
                (&branch.tokenizer, branch.max_token_len, branch.style);
            let mut locate = |obs: &atvla::policy::atvla::Observation| -> Result<_> {
                if policy.is_none() {
                    let model =
                        self.params
                            .model(&self.model_cfg, self.step_opts.dtype, &device)?;
                    let tok = match spare.take() {
                        Some(t) => t,
                        None => PromptTokenizer::from_file(tok_path, max_len, style)?,
                    };
                    let cfg = PolicyConfig {
                        seed: step_seed(self.cfg.seed ^ ROLLOUT_STREAM, first),
                        ..branch.policy.clone()
                    };
                    policy = Some(AtvlaPolicy::new(model, Some(tok), cfg)?);
                }
                match &policy {
                    Some(p) => Ok(p.locate_crop(obs)?),
                    None => Err(TrainError::Config("no rollout policy".into())),
                }
            };
            let regions = regions_of(&rows)?;
            let (crop, targets, c) =
                branch
                    .assembler
                    .assemble(&regions, first, progress, &mut locate, &device)?;
            branch.loaded = policy.and_then(|mut p| p.tokenizer.take()).or(spare);
            counts.merge(&c);
            let mut batch = self.source.rows.batch(rows, &device)?;
            batch.crop = crop;
            batch.grounding = targets;
            ready.push(first, batch, self.source.position());
        }
        Ok((ready, counts))
    }

    fn save(&self) -> Result<PathBuf> {
        let st = RunState {
            step: self.opt.step,
            data_position: self.source.position(),
            optimizer_step: self.opt.step,
            config: self.cfg.identity(),
            dataset: self.fingerprint.clone(),
            loss: self.last_loss,
        };
        let dir = state::save(&self.paths.out, &self.params, &self.opt, &st, &self.export)?;
        let recs = crate::metrics::read(self.metrics.path())?;
        crate::plot::render(&recs, &self.paths.out.join("loss.png"))?;
        Ok(dir)
    }

    /// Runs updates until the configured step, calling `on_step` after each.
    pub fn run(&mut self, on_step: &mut dyn FnMut(&Progress)) -> Result<()> {
        self.run_until(self.cfg.steps, on_step)
    }

    /// As [`Self::run`], stopping after update `last` (at most the configured steps); schedules
    /// and the crop curriculum stay those of the whole run, whose progress is `step / steps`
    /// (so changing `steps` on resume stretches what remains of them).
    pub fn run_until(&mut self, last: u64, on_step: &mut dyn FnMut(&Progress)) -> Result<()> {
        let total = self.cfg.steps;
        let last = last.min(total);
        let epoch_len = self.source.epoch_len() as f64;
        while self.opt.step < last {
            let step = self.opt.step + 1;
            let mut rng = rand::rngs::StdRng::seed_from_u64(step_seed(self.cfg.seed, step));
            let t0 = Instant::now();
            let (report, crop_counts) = self.update(step, total, &mut rng)?;
            let dt = t0.elapsed().as_secs_f64();
            self.last_loss = report.loss;
            let record = self.record(step, &report, crop_counts, dt, epoch_len);
            if step.is_multiple_of(self.cfg.log_every) || step == total {
                self.metrics.append(&record)?;
            }
            let saved = if step.is_multiple_of(self.cfg.save_every) || step == total {
                let dir = self.save()?;
                tracing::info!(step, checkpoint = %dir.display(), "saved");
                Some(dir)
            } else {
                None
            };
            on_step(&Progress {
                total_steps: total,
                report,
                record,
                saved,
            });
        }
        Ok(())
    }

    /// Update `step` of `total`: one [`train_step`] over the data source or, with the crop
    /// branch, over micro-batches prepared with their crops, and how many rows took each crop
    /// source (when the stage has crops).
    fn update(
        &mut self,
        step: u64,
        total: u64,
        rng: &mut rand::rngs::StdRng,
    ) -> Result<(StepReport, Option<CropCounts>)> {
        Ok(match self.crops.take() {
            None => {
                let r = train_step(
                    &self.params,
                    &self.model_cfg,
                    &mut self.opt,
                    &self.schedule,
                    &mut self.source,
                    &SingleProcess,
                    &self.step_opts,
                    rng,
                )?;
                (r, None)
            }
            Some(mut branch) => {
                // Crops are chosen before the step, on the weights the step starts from.
                let progress = (step - 1) as f64 / total as f64;
                let prepared = self.crop_batches(&mut branch, progress);
                self.crops = Some(branch);
                let (mut ready, counts) = prepared?;
                let has_crops = self
                    .crops
                    .as_ref()
                    .is_some_and(|b| b.assembler.crops != CropInput::None);
                let r = train_step(
                    &self.params,
                    &self.model_cfg,
                    &mut self.opt,
                    &self.schedule,
                    &mut ready,
                    &SingleProcess,
                    &self.step_opts,
                    rng,
                )?;
                (r, has_crops.then_some(counts))
            }
        })
    }

    /// The metrics record of update `step` (`dt` seconds; `epoch_len` samples an epoch).
    fn record(
        &self,
        step: u64,
        report: &StepReport,
        crops: Option<CropCounts>,
        dt: f64,
        epoch_len: f64,
    ) -> Record {
        let samples = self.source.position();
        let per_step = (self.cfg.batch_size * self.cfg.accumulation) as f64;
        let resident = crate::metrics::resident();
        Record {
            step,
            loss: report.loss,
            grad_norm: report.grad_norm,
            lr: report.lr,
            epoch: samples as f64 / epoch_len,
            samples,
            step_s: dt,
            samples_per_s: per_step / dt.max(1e-9),
            ag_loss: report.ag_loss,
            cp_loss: report.cp_loss,
            ag_crop_loss: report.ag_crop_loss,
            crops,
            rss_bytes: resident.map(|r| r.rss_bytes),
            peak_rss_bytes: resident.map(|r| r.peak_rss_bytes),
        }
    }
}

/// The crop branch's inputs of each row (rows of a crop run always carry them).
fn regions_of(rows: &[Row]) -> Result<Vec<&RowRegion>> {
    rows.iter()
        .map(|r| {
            r.region
                .as_ref()
                .ok_or_else(|| TrainError::Config("a row of a crop run carries no region".into()))
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn step_seeds_differ_per_step_and_seed() {
        let a: Vec<u64> = (1..100).map(|s| step_seed(0, s)).collect();
        let mut u = a.clone();
        u.sort_unstable();
        u.dedup();
        assert_eq!(u.len(), a.len());
        assert_ne!(step_seed(0, 1), step_seed(1, 1));
        assert_eq!(step_seed(7, 3), step_seed(7, 3));
    }
}

//! `--stage2`: the AtVLA stage-2 step (Appendix "Training Paradigm") on synthetic inputs. Every
//! row has two views, a region `b_gt` on the base view and a crop segment; `L_ag` (λ 1, through
//! the attention rollout of the first `h` action tokens) and `L_cp` (λ 0.1, the box head) are on;
//! the trainable set is the paper's stage 2 (registers, projector, crop-position MLP, box head,
//! LoRA in all three towers). With `--crops rollout` (the default) each row's crop comes from
//! the deployed locate stage on the current weights before the step, as the curriculum's
//! rollout crops do at α = 1 (K samples on one cached prefix, the attention rollout, the
//! window search), through the trainer's own `CropAssembler`; `--crops ground-truth` crops
//! `pad_clip(b_gt)` instead (stage 1's input, no locate).

use std::cell::Cell;
use std::time::Instant;

use atvla::data::image::{resize_with_pad, PixelBox, ResizePad, RgbImage};
use atvla::data::tokenizer::{PromptStyle, PromptTokenizer};
use atvla::objective::{Batch, BatchSource, Objectives};
use atvla::policy::atvla::{AtvlaPolicy, Mode, PolicyConfig};
use atvla::policy::gate::Gate;
use atvla::Pi0Config;
use atvla_train::crops::{CropAssembler, RowRegion};
use atvla_train::curriculum::{CropCurriculum, CropInput};
use atvla_train::TrainableParams;
use candle_core::{DType, Device, Tensor};

/// Side of the synthetic frames (LIBERO renders 256²; they are resized with padding to 224).
const FRAME: usize = 256;
/// `h`: the action tokens `L_ag` grounds and the policy executes (LIBERO replans every 5).
pub const NEAR_TERM: usize = 5;

/// Where the crops of the step come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Crops {
    /// The deployed locate stage on the current weights, for every row (α = 1, no dropout).
    Rollout,
    /// `pad_clip(b_gt)` (stage 1's crops).
    GroundTruth,
}

impl std::str::FromStr for Crops {
    type Err = anyhow::Error;
    fn from_str(s: &str) -> anyhow::Result<Self> {
        match s {
            "rollout" => Ok(Crops::Rollout),
            "ground-truth" => Ok(Crops::GroundTruth),
            other => anyhow::bail!("--crops must be rollout or ground-truth, got `{other}`"),
        }
    }
}

/// The `atvla-paper` curriculum's stage-2 phase as a training config: its objectives, its
/// trainable set and the modules it adds, read from the preset rather than restated here.
pub fn paper_stage2() -> anyhow::Result<atvla_train::TrainConfig> {
    let c = atvla_train::Curriculum::preset("atvla-paper")?;
    let p = c
        .stages
        .last()
        .and_then(|s| s.phases.last())
        .ok_or_else(|| anyhow::anyhow!("the atvla-paper curriculum has no phase"))?;
    Ok(c.phase_config(p))
}

/// Stage 2's objectives: the preset's `λ_ag` and `λ_cp` over the first [`NEAR_TERM`] actions.
pub fn objectives(stage: &atvla_train::TrainConfig) -> anyhow::Result<Objectives> {
    let a = stage
        .atvla
        .as_ref()
        .ok_or_else(|| anyhow::anyhow!("the stage-2 phase has no AtVLA objectives"))?;
    Ok(Objectives {
        lambda_ag: a.lambda_ag,
        lambda_cp: a.lambda_cp,
        lambda_ag_crop: a.lambda_ag_crop,
        near_term: NEAR_TERM,
    })
}

/// The model of the stage-2 step: the preset with the box head `L_cp` trains (the width the
/// curriculum adds).
pub fn config(mut cfg: Pi0Config, stage: &atvla_train::TrainConfig) -> anyhow::Result<Pi0Config> {
    anyhow::ensure!(
        cfg.vision.num_registers > 0 && cfg.crop_pos_hidden.is_some(),
        "--stage2 needs a model with register tokens and the crop-position MLP (--preset atvla)"
    );
    let width = stage
        .add
        .box_head
        .ok_or_else(|| anyhow::anyhow!("the stage-2 phase adds no box head"))?;
    cfg.box_head_hidden.get_or_insert(width);
    Ok(cfg)
}

/// The stage-2 batches: the base batch's rows with their crops and region targets, rebuilt
/// before every step so that rollout crops read the weights the step starts from.
pub struct Stage2Source<'p> {
    pub base: Batch,
    regions: Vec<RowRegion>,
    assembler: CropAssembler,
    params: &'p TrainableParams,
    cfg: Pi0Config,
    dtype: DType,
    device: Device,
    tokenizer: Vec<u8>,
    pos: u64,
    /// Seconds the last batch spent in the locate stage (all its rows).
    pub locate_s: Cell<f64>,
}

impl<'p> Stage2Source<'p> {
    /// `base` with two views; each row gets random 256² frames (the batch's model inputs are
    /// their resize-with-pad) and `b_gt` a 48-px square on the base view.
    pub fn new(
        mut base: Batch,
        crops: Crops,
        params: &'p TrainableParams,
        cfg: &Pi0Config,
        dtype: DType,
        device: &Device,
    ) -> anyhow::Result<Self> {
        let (b, cams) = (base.len(), base.images.dim(1)?);
        anyhow::ensure!(cams >= 2, "--stage2 runs two views (--cameras 2)");
        let s = cfg.vision.image_size;
        let geom = ResizePad::new(FRAME, FRAME, s, s)?;
        let mut regions = Vec::with_capacity(b);
        let mut inputs = Vec::with_capacity(b * cams * 3 * s * s);
        for row in 0..b {
            let frames: Vec<Option<RgbImage>> = (0..cams)
                .map(|c| Some(noise_frame((row * cams + c) as u64)))
                .collect();
            for f in frames.iter().flatten() {
                inputs.extend(resize_with_pad(f, s, s)?.0.data);
            }
            let x = (40 + 37 * row % 160) as f64;
            regions.push(RowRegion {
                frames,
                geom,
                gt: Some(PixelBox::new(x, x, x + 48.0, x + 48.0)),
                detail: None,
                state: vec![0.1; 8],
                prompt: "put the bowl on the plate".into(),
            });
        }
        base.images = Tensor::from_vec(inputs, (b, cams, 3, s, s), device)?;
        let crops = match crops {
            Crops::GroundTruth => CropInput::GroundTruth,
            Crops::Rollout => CropInput::Curriculum(CropCurriculum {
                ramp_start: 0.0,
                ramp_end: 1e-9,
                alpha_max: 1.0,
                p_drop_max: 0.0,
            }),
        };
        Ok(Self {
            base,
            regions,
            assembler: CropAssembler {
                crops,
                slot: 0,
                image_size: s,
                grid: cfg.vision.grid(),
                patch: cfg.vision.patch_size,
                seed: 0,
            },
            params,
            cfg: cfg.clone(),
            dtype,
            device: device.clone(),
            tokenizer: atvla_sim::TOKENIZER_JSON.to_vec(),
            pos: 0,
            locate_s: Cell::new(0.0),
        })
    }
}

/// A deterministic noise image (every pixel its own value, so the saliency is not flat).
fn noise_frame(seed: u64) -> RgbImage {
    let n = FRAME * FRAME * 3;
    let data = (0..n as u64)
        .map(|i| ((i.wrapping_mul(2654435761) ^ seed.wrapping_mul(40503)) % 251) as u8)
        .collect();
    RgbImage {
        height: FRAME,
        width: FRAME,
        data,
    }
}

impl BatchSource for Stage2Source<'_> {
    fn next_batch(&mut self) -> atvla::Result<Batch> {
        let t = Instant::now();
        let mut policy: Option<AtvlaPolicy> = None;
        let (params, cfg, dtype, device) = (self.params, &self.cfg, self.dtype, &self.device);
        let tokenizer = &self.tokenizer;
        let mut locate = |obs: &atvla::policy::atvla::Observation| -> atvla_train::Result<_> {
            if policy.is_none() {
                let model = params.model(cfg, dtype, device)?;
                let tok =
                    PromptTokenizer::from_bytes(tokenizer, cfg.max_token_len, PromptStyle::OpenPi)?;
                let pc = PolicyConfig {
                    mode: Mode::Atvla,
                    gate: Gate::Always,
                    horizon_executed: NEAR_TERM,
                    seed: 7,
                    ..PolicyConfig::default()
                };
                policy = Some(AtvlaPolicy::new(model, Some(tok), pc)?);
            }
            let Some(p) = policy.as_ref() else {
                return Err(atvla_train::TrainError::Config("no rollout policy".into()));
            };
            Ok(p.locate_crop(obs)?)
        };
        let regions: Vec<&RowRegion> = self.regions.iter().collect();
        let (crop, targets, counts) = self
            .assembler
            .assemble(&regions, self.pos, 1.0, &mut locate, device)
            .map_err(|e| atvla::Error::internal(e.to_string()))?;
        self.locate_s.set(t.elapsed().as_secs_f64());
        eprintln!(
            "[bench_train] crops: {} rollout, {} invalid rollout, {} ground truth ({:.1} s)",
            counts.rollout,
            counts.invalid_rollout,
            counts.ground_truth,
            self.locate_s.get()
        );
        self.pos += 1;
        let mut batch = self.base.clone();
        batch.crop = crop;
        batch.grounding = targets;
        Ok(batch)
    }
    fn position(&self) -> u64 {
        self.pos
    }
    fn seek(&mut self, position: u64) -> atvla::Result<()> {
        self.pos = position;
        Ok(())
    }
}

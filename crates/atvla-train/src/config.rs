//! The run's configuration: one JSON file (or a preset), fully resolved into the trainer's typed
//! pieces (`crate::{TrainableSpec, AdamWConfig, Schedule}`) and saved beside the run, so a
//! resume can check it continues the same run.

use std::collections::BTreeMap;

use crate::select::Group;
use crate::{AdamWConfig, LoraSpec, Schedule, TrainableSpec};
use candle_core::DType;
use serde::{Deserialize, Serialize};

use crate::curriculum::CropInput;
use crate::error::{Result, TrainError};
use crate::presets;

/// The error of a value out of range, as [`TrainConfig::validate`] names it.
fn config_error(m: String) -> Result<()> {
    Err(TrainError::Config(m))
}

/// Everything a run depends on besides the dataset and the base checkpoint.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainConfig {
    /// Optimiser updates in the whole run.
    pub steps: u64,
    /// Samples per micro-batch.
    pub batch_size: usize,
    /// Micro-batches averaged into one update.
    #[serde(default = "one")]
    pub accumulation: usize,
    /// Row shards of each micro-batch computed at once on the compute threads
    /// ([`crate::step::StepOptions::shards`]): for small models, whose products are too small
    /// to split across threads (the embedded demo's π0 uses 2). The update equals the
    /// unsharded one up to float rounding; activation memory grows with the shards.
    #[serde(default = "one", skip_serializing_if = "is_one")]
    pub shards: usize,
    /// Seeds the data order, the LoRA initialisation and each step's noise and time.
    #[serde(default)]
    pub seed: u64,
    /// dtype of the frozen base; trainable tensors are always f32.
    #[serde(default)]
    pub base_dtype: BaseDtype,
    /// Write the export in the base's dtype, rounding what the run trained. By default the
    /// trained tensors (and adapted weights, merged) are written in f32 and the frozen ones as
    /// stored, so a phase hands the next exactly what it trained.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub round_export: bool,
    /// Recompute each joint layer in the backward (`atvla::nn::remat`): activation memory
    /// of one layer instead of all of them, for one extra forward.
    #[serde(default = "yes")]
    pub recompute: bool,
    /// Write a checkpoint every this many updates (and after the last).
    pub save_every: u64,
    /// Append a metrics line every this many updates.
    #[serde(default = "one_u64")]
    pub log_every: u64,
    pub trainable: TrainableConfig,
    pub optimizer: OptimizerConfig,
    pub schedule: ScheduleConfig,
    pub data: DataConfig,
    /// AtVLA's modules added to the base checkpoint when it lacks them (a plain π0 in stage 0).
    #[serde(default, skip_serializing_if = "AddModules::is_empty")]
    pub add: AddModules,
    /// AtVLA's crop branch and objectives (stages 1 and 2); absent: π0's objective on the base
    /// view.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub atvla: Option<AtvlaConfig>,
}

/// Sizes of AtVLA's modules to add (`atvla::model::checkpoint::add_modules`); 0 adds nothing.
/// A module the checkpoint already has must have the same size.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AddModules {
    /// Register tokens `N_r` (4 in the paper).
    #[serde(default)]
    pub registers: usize,
    /// Hidden width of the crop-position MLP to add (256 in the paper), if any.
    #[serde(
        default,
        with = "atvla::config::optional_width",
        skip_serializing_if = "Option::is_none"
    )]
    pub crop_pos_mlp: Option<usize>,
    /// Hidden width of the box head of `L_cp` to add, if any.
    #[serde(
        default,
        with = "atvla::config::optional_width",
        skip_serializing_if = "Option::is_none"
    )]
    pub box_head: Option<usize>,
}

impl AddModules {
    pub fn is_empty(&self) -> bool {
        *self == Self::default()
    }
}

/// AtVLA's crop branch and objectives (eq. training-objective).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AtvlaConfig {
    /// The box sidecar (JSON Lines, `atvla_dataset::boxes`); a relative path is read from the
    /// dataset root.
    pub boxes: String,
    /// The dataset camera the boxes and crops belong to (default: the only camera with boxes).
    #[serde(default)]
    pub camera: Option<String>,
    /// Where each sample's crop comes from: none (base view only), the annotation, or eq.
    /// crop-curriculum.
    pub crops: CropInput,
    /// `λ_ag` of eq. ag-loss (1.0 in stage 2; 0 = off).
    #[serde(default)]
    pub lambda_ag: f64,
    /// `λ_cp` of the box loss (0.1 in eq. training-objective; 0 = off).
    #[serde(default)]
    pub lambda_cp: f64,
    /// `λ_ag^c` of the crop-grounding term (`atvla::objective::Objectives::lambda_ag_crop`:
    /// eq. ag-loss over the crop's patches toward the sidecar's `detail_box`; not in the paper;
    /// 0 = off).
    #[serde(default, skip_serializing_if = "is_zero")]
    pub lambda_ag_crop: f64,
}

pub(crate) fn is_zero(v: &f64) -> bool {
    *v == 0.0
}

fn one() -> usize {
    1
}
fn is_one(n: &usize) -> bool {
    *n == 1
}
fn one_u64() -> u64 {
    1
}
fn yes() -> bool {
    true
}
fn is_false(b: &bool) -> bool {
    !*b
}

/// The dtype the frozen base is held in.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum BaseDtype {
    /// As stored in the checkpoint (π0 checkpoints ship bf16).
    #[default]
    Checkpoint,
    F32,
    Bf16,
}

impl BaseDtype {
    /// The dtype, given the checkpoint's.
    pub fn resolve(self, checkpoint: DType) -> DType {
        match self {
            BaseDtype::Checkpoint => checkpoint,
            BaseDtype::F32 => DType::F32,
            BaseDtype::Bf16 => DType::BF16,
        }
    }
}

/// Which parameters train (see `crate::select`); the default trains nothing.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainableConfig {
    #[serde(default)]
    pub registers: bool,
    #[serde(default)]
    pub last_siglip_blocks: usize,
    #[serde(default)]
    pub projector: bool,
    #[serde(default)]
    pub action_head: bool,
    #[serde(default)]
    pub crop_pos_mlp: bool,
    /// The box head of `L_cp` (`atvla::model::box_head`; main text eq. training-objective). Not
    /// written when false, so runs saved before the field existed keep their resume identity.
    #[serde(default, skip_serializing_if = "is_false")]
    pub box_head: bool,
    /// Every parameter the named groups leave (LeRobot's default PI0 fine-tune; training from
    /// scratch, as the embedded demo's base model). Not written when false.
    #[serde(default, skip_serializing_if = "is_false")]
    pub full: bool,
    /// With `full`: the vision tower stays frozen but for the groups named above (LeRobot
    /// PI0's `freeze_vision_encoder`). Not written when false.
    #[serde(default, skip_serializing_if = "is_false")]
    pub freeze_vision: bool,
    #[serde(default)]
    pub lora: Option<LoraConfig>,
}

impl TrainableConfig {
    /// Nothing trains.
    pub fn is_empty(&self) -> bool {
        !(self.registers
            || self.last_siglip_blocks > 0
            || self.projector
            || self.action_head
            || self.crop_pos_mlp
            || self.box_head
            || self.full
            || self.lora.is_some())
    }
}

/// LoRA on the attention and MLP projections of the chosen towers.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LoraConfig {
    pub rank: usize,
    pub alpha: f64,
    #[serde(default = "yes")]
    pub siglip: bool,
    #[serde(default = "yes")]
    pub gemma: bool,
    #[serde(default = "yes")]
    pub expert: bool,
}

/// AdamW's constants and the per-group multipliers of the schedule's rate.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OptimizerConfig {
    pub betas: [f64; 2],
    pub eps: f64,
    pub weight_decay: f64,
    /// Global gradient-norm clip; `null`: off.
    pub max_grad_norm: Option<f64>,
    /// Group name (`registers`, `siglip_blocks`, `projector`, `action_head`, `crop_pos_mlp`,
    /// `lora`) → multiplier of the schedule's rate.
    #[serde(default)]
    pub lr_scale: BTreeMap<String, f64>,
}

/// The learning-rate schedule.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum ScheduleConfig {
    Constant {
        lr: f64,
    },
    WarmupCosine {
        peak_lr: f64,
        decay_lr: f64,
        warmup_steps: u64,
        decay_steps: u64,
    },
}

/// How dataset samples become model inputs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DataConfig {
    /// Embodiment preset (`libero`, `aloha`, `droid`) or JSON file: cameras, state, action
    /// dims, delta-action mask and normalisation, as `atvla serve` uses them.
    pub embodiment: String,
    /// Dataset keys → embodiment keys: a preset name (`lerobot-libero`, `openpi-libero`), an
    /// inline map, or `null` to detect from the dataset's features.
    #[serde(default)]
    pub key_map: Option<KeyMapConfig>,
    /// `openpi` (the default: openpi's prompt cleaning) or `lerobot` (`task + "\n"`).
    #[serde(default = "openpi")]
    pub prompt_style: String,
    /// Threads decoding samples.
    #[serde(default = "two")]
    pub workers: usize,
    /// Samples decoded ahead.
    #[serde(default = "eight")]
    pub queue: usize,
    #[serde(default = "yes")]
    pub shuffle: bool,
    /// Whole episodes held out of training (for the gate's threshold calibration).
    #[serde(default)]
    pub calibration_fraction: f64,
}

fn openpi() -> String {
    "openpi".into()
}
fn two() -> usize {
    2
}
fn eight() -> usize {
    8
}

/// A key-map preset by name or written out.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum KeyMapConfig {
    Preset(String),
    Inline(atvla_dataset::keymap::KeyMap),
}

impl TrainConfig {
    /// A built-in preset (`presets/train/NAME.json`): `lerobot-pi0-lora`, LeRobot PI0's
    /// optimiser and scheduler presets (`PI0Config.get_optimizer_preset`,
    /// `get_scheduler_preset`: AdamW (0.9, 0.95), eps 1e-8, decay 0.01, clip 1.0; 1 000 warm-up
    /// steps, cosine from 2.5e-5 to 2.5e-6 over 30 000) over LoRA rank 32 in all three towers
    /// plus the action head, on LIBERO; `paper-lora`, the same at the paper's constant 1e-4
    /// (batch 4).
    pub fn preset(name: &str) -> Result<Self> {
        let cfg: Self = presets::TRAIN.preset(name)?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// A preset name or a JSON file.
    pub fn load(name_or_path: &str) -> Result<Self> {
        let cfg: Self = presets::TRAIN.load(name_or_path)?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// Every value in range, naming the first one that is not.
    pub fn validate(&self) -> Result<()> {
        self.validate_values()
    }

    /// Every value in range, naming the first one that is not (the checks a curriculum phase
    /// shares with a single run).
    pub(crate) fn validate_values(&self) -> Result<()> {
        self.validate_loop()?;
        self.validate_optimizer()?;
        self.validate_schedule()?;
        self.validate_trainable()?;
        self.validate_data()?;
        self.validate_atvla()
    }

    /// The loop's sizes: steps, batch, accumulation, shards, how often to save and log.
    fn validate_loop(&self) -> Result<()> {
        if self.steps == 0 {
            return config_error("steps must be at least 1".into());
        }
        if self.batch_size == 0 {
            return config_error("batch_size must be at least 1".into());
        }
        if self.accumulation == 0 {
            return config_error("accumulation must be at least 1".into());
        }
        if self.shards == 0 || self.shards > self.batch_size {
            return config_error(format!(
                "shards must be 1..={} (the batch size), not {}",
                self.batch_size, self.shards
            ));
        }
        if self.save_every == 0 || self.log_every == 0 {
            return config_error("save_every and log_every must be at least 1".into());
        }
        Ok(())
    }

    /// AdamW's hyper-parameters, the clip norm and the per-group learning-rate scales.
    fn validate_optimizer(&self) -> Result<()> {
        let [b1, b2] = self.optimizer.betas;
        if !(0.0..1.0).contains(&b1) || !(0.0..1.0).contains(&b2) {
            return config_error(format!(
                "optimizer.betas must lie in [0, 1), got [{b1}, {b2}]"
            ));
        }
        if self.optimizer.eps <= 0.0 || self.optimizer.weight_decay < 0.0 {
            return config_error("optimizer.eps must be > 0 and weight_decay ≥ 0".into());
        }
        if let Some(c) = self.optimizer.max_grad_norm {
            if c <= 0.0 || !c.is_finite() {
                return config_error(format!("optimizer.max_grad_norm must be > 0, got {c}"));
            }
        }
        let groups = [
            Group::Registers,
            Group::SiglipBlock,
            Group::Projector,
            Group::ActionHead,
            Group::CropPosMlp,
            Group::BoxHead,
            Group::Full,
        ]
        .map(Group::name);
        for (g, s) in &self.optimizer.lr_scale {
            if g != "lora" && !groups.contains(&g.as_str()) {
                return config_error(format!(
                    "optimizer.lr_scale: unknown group `{g}` (groups: {}, lora)",
                    groups.join(", ")
                ));
            }
            if *s < 0.0 || !s.is_finite() {
                return config_error(format!("optimizer.lr_scale.{g} must be ≥ 0, got {s}"));
            }
        }
        Ok(())
    }

    /// The learning-rate schedule's rates and length.
    fn validate_schedule(&self) -> Result<()> {
        match self.schedule {
            ScheduleConfig::Constant { lr } if lr < 0.0 || !lr.is_finite() => {
                return config_error(format!("schedule.lr must be ≥ 0, got {lr}"));
            }
            ScheduleConfig::WarmupCosine {
                peak_lr,
                decay_lr,
                decay_steps,
                ..
            } if peak_lr <= 0.0 || decay_lr < 0.0 || decay_steps == 0 => {
                return config_error(
                    "schedule: peak_lr must be > 0, decay_lr ≥ 0, decay_steps ≥ 1".into(),
                );
            }
            _ => {}
        }
        Ok(())
    }

    /// What trains: the LoRA adapters' settings, and that something trains at all.
    fn validate_trainable(&self) -> Result<()> {
        if let Some(l) = &self.trainable.lora {
            if l.rank == 0 || l.alpha <= 0.0 {
                return config_error("trainable.lora: rank must be ≥ 1 and alpha > 0".into());
            }
            if !(l.siglip || l.gemma || l.expert) {
                return config_error(
                    "trainable.lora: no tower selected (siglip, gemma, expert)".into(),
                );
            }
            if self.trainable.full {
                return config_error(
                    "trainable: `full` trains every weight already; drop `lora` (adapters on \
                     trained weights only duplicate them)"
                        .into(),
                );
            }
        }
        let t = &self.trainable;
        if t.is_empty() {
            return config_error("trainable: nothing to train".into());
        }
        if t.freeze_vision && !t.full {
            return config_error(
                "trainable.freeze_vision narrows `full` (every other parameter): set `full` too"
                    .into(),
            );
        }
        Ok(())
    }

    /// The data pipeline's prompt style, workers and calibration split.
    fn validate_data(&self) -> Result<()> {
        if !["openpi", "lerobot"].contains(&self.data.prompt_style.as_str()) {
            return config_error(format!(
                "data.prompt_style must be `openpi` or `lerobot`, got `{}`",
                self.data.prompt_style
            ));
        }
        if self.data.workers == 0 || self.data.queue == 0 {
            return config_error("data.workers and data.queue must be at least 1".into());
        }
        if !(0.0..1.0).contains(&self.data.calibration_fraction) {
            return config_error(format!(
                "data.calibration_fraction must lie in [0, 1), got {}",
                self.data.calibration_fraction
            ));
        }
        Ok(())
    }

    /// AtVLA's objective weights (eq. training-objective) and the crop curriculum.
    fn validate_atvla(&self) -> Result<()> {
        if let Some(a) = &self.atvla {
            for (name, v) in [
                ("atvla.lambda_ag", a.lambda_ag),
                ("atvla.lambda_cp", a.lambda_cp),
                ("atvla.lambda_ag_crop", a.lambda_ag_crop),
            ] {
                if !(v.is_finite() && v >= 0.0) {
                    return config_error(format!("{name} must be a finite number ≥ 0, got {v}"));
                }
            }
            if let CropInput::Curriculum(c) = &a.crops {
                c.validate()
                    .map_err(|m| TrainError::Config(format!("atvla.crops: {m}")))?;
            }
            if a.lambda_ag_crop > 0.0 && a.crops == CropInput::None {
                return config_error(
                    "atvla.lambda_ag_crop > 0 grounds the crop's attention: it needs crops \
                     (atvla.crops ground_truth or a curriculum; a curriculum phase: crop)"
                        .into(),
                );
            }
            if a.lambda_cp > 0.0 && !self.trainable.box_head && self.add.box_head.is_none() {
                tracing::warn!(
                    "atvla.lambda_cp > 0 with a frozen box head: L_cp trains only the towers"
                );
            }
        }
        Ok(())
    }

    pub fn trainable_spec(&self) -> TrainableSpec {
        let t = &self.trainable;
        TrainableSpec {
            registers: t.registers,
            last_siglip_blocks: t.last_siglip_blocks,
            projector: t.projector,
            action_head: t.action_head,
            crop_pos_mlp: t.crop_pos_mlp,
            box_head: t.box_head,
            full: t.full,
            freeze_vision: t.freeze_vision,
            lora: t.lora.as_ref().map(|l| LoraSpec {
                rank: l.rank,
                alpha: l.alpha,
                siglip: l.siglip,
                gemma: l.gemma,
                expert: l.expert,
            }),
        }
    }

    pub fn adamw(&self) -> AdamWConfig {
        let o = &self.optimizer;
        AdamWConfig {
            beta1: o.betas[0],
            beta2: o.betas[1],
            eps: o.eps,
            max_grad_norm: o.max_grad_norm,
        }
    }

    pub fn schedule(&self) -> Schedule {
        match self.schedule {
            ScheduleConfig::Constant { lr } => Schedule::Constant { lr },
            ScheduleConfig::WarmupCosine {
                peak_lr,
                decay_lr,
                warmup_steps,
                decay_steps,
            } => Schedule::WarmupCosine {
                peak_lr,
                decay_lr,
                warmup_steps,
                decay_steps,
            },
        }
    }

    /// The configuration with the run length removed: what must equal between a checkpoint
    /// and the run resuming it (a resume may extend `steps`).
    pub fn identity(&self) -> serde_json::Value {
        let mut v = serde_json::to_value(self).unwrap_or_default();
        if let Some(m) = v.as_object_mut() {
            m.remove("steps");
        }
        v
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn presets_validate_and_roundtrip_through_json() {
        for name in crate::presets::TRAIN.names() {
            let c = TrainConfig::load(name).unwrap();
            let back: TrainConfig =
                serde_json::from_str(&serde_json::to_string(&c).unwrap()).unwrap();
            assert_eq!(back, c);
        }
        assert_eq!(
            TrainConfig::preset("lerobot-pi0-lora").unwrap().schedule(),
            Schedule::lerobot_pi0()
        );
        assert_eq!(
            TrainConfig::preset("lerobot-pi0-lora").unwrap().adamw(),
            AdamWConfig::lerobot_pi0()
        );
        assert_eq!(
            TrainConfig::preset("paper-lora").unwrap().schedule(),
            Schedule::Constant { lr: 1e-4 }
        );
        // paper-lora is lerobot-pi0-lora at the paper's constant rate, nothing else.
        let (l, p) = (
            TrainConfig::preset("lerobot-pi0-lora").unwrap(),
            TrainConfig::preset("paper-lora").unwrap(),
        );
        assert_eq!(
            TrainConfig {
                schedule: l.schedule.clone(),
                ..p
            },
            l
        );
        let e = TrainConfig::load("paper-lor").unwrap_err().to_string();
        assert!(e.contains("did you mean `paper-lora`?"), "{e}");
    }

    /// The crop-grounding weight: absent = 0 (and not written), refused when negative or without
    /// crops to ground, and the documented example section parses.
    #[test]
    fn the_crop_grounding_weight_needs_crops() {
        let doc = r#"{"boxes": "boxes.jsonl", "camera": "observation.images.image",
            "crops": {"kind": "curriculum", "ramp_start": 0.4, "ramp_end": 0.9, "alpha_max": 1.0, "p_drop_max": 0.3},
            "lambda_ag": 1.0, "lambda_cp": 0.0, "lambda_ag_crop": 0.0}"#;
        let a: AtvlaConfig = serde_json::from_str(doc).unwrap();
        assert!(!serde_json::to_string(&a)
            .unwrap()
            .contains("lambda_ag_crop"));
        let mut c = TrainConfig::preset("paper-lora").unwrap();
        c.atvla = Some(AtvlaConfig {
            lambda_ag_crop: 1.0,
            ..a.clone()
        });
        c.validate().unwrap();
        c.atvla = Some(AtvlaConfig {
            crops: CropInput::None,
            lambda_ag_crop: 1.0,
            ..a.clone()
        });
        let e = c.validate().unwrap_err().to_string();
        assert!(
            e.contains("lambda_ag_crop") && e.contains("needs crops"),
            "{e}"
        );
        c.atvla = Some(AtvlaConfig {
            lambda_ag_crop: -1.0,
            ..a
        });
        let e = c.validate().unwrap_err().to_string();
        assert!(e.contains("atvla.lambda_ag_crop"), "{e}");
    }

    #[test]
    fn bad_values_are_named() {
        let mut c = TrainConfig::preset("paper-lora").unwrap();
        c.optimizer.lr_scale.insert("gemma".into(), 2.0);
        assert!(c
            .validate()
            .unwrap_err()
            .to_string()
            .contains("unknown group `gemma`"));
        let mut c = TrainConfig::preset("paper-lora").unwrap();
        c.trainable = TrainableConfig {
            registers: false,
            last_siglip_blocks: 0,
            projector: false,
            action_head: false,
            crop_pos_mlp: false,
            box_head: false,
            full: false,
            freeze_vision: false,
            lora: None,
        };
        assert!(c
            .validate()
            .unwrap_err()
            .to_string()
            .contains("nothing to train"));
        c.trainable.projector = true;
        c.trainable.freeze_vision = true;
        assert!(c
            .validate()
            .unwrap_err()
            .to_string()
            .contains("freeze_vision narrows `full`"));
        let err = serde_json::from_str::<TrainConfig>(r#"{"steps": 1, "stepz": 2}"#)
            .unwrap_err()
            .to_string();
        assert!(err.contains("stepz"), "{err}");
        assert!(TrainConfig::load("no-such-preset")
            .unwrap_err()
            .to_string()
            .contains("neither a preset"));
    }

    #[test]
    fn an_untrained_box_head_is_not_written() {
        // Off, it is not written: a run saved before the field existed keeps its identity.
        let v = serde_json::to_value(TrainConfig::preset("paper-lora").unwrap()).unwrap();
        assert!(v["trainable"].get("box_head").is_none(), "{v}");
        let mut c = TrainConfig::preset("paper-lora").unwrap();
        c.trainable.box_head = true;
        c.validate().unwrap();
        assert_eq!(
            serde_json::to_value(&c).unwrap()["trainable"]["box_head"],
            true
        );
    }

    #[test]
    fn shards_are_checked_and_one_is_not_written() {
        let mut c = TrainConfig::preset("paper-lora").unwrap();
        // One shard is not written: a run saved before the field existed keeps its identity.
        assert!(serde_json::to_value(&c).unwrap().get("shards").is_none());
        for bad in [0, c.batch_size + 1] {
            c.shards = bad;
            let e = c.validate().unwrap_err().to_string();
            assert!(e.contains("shards must be 1..="), "{e}");
        }
        c.shards = c.batch_size;
        c.validate().unwrap();
        assert_eq!(serde_json::to_value(&c).unwrap()["shards"], c.batch_size);
    }

    #[test]
    fn resume_identity_ignores_only_the_run_length() {
        let a = TrainConfig::preset("paper-lora").unwrap();
        let mut b = a.clone();
        b.steps += 10;
        assert_eq!(a.identity(), b.identity());
        b.seed += 1;
        assert_ne!(a.identity(), b.identity());
    }
}

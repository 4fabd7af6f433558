//! AtVLA's staged post-training as data (paper, Appendix "Training Paradigm"): stages made of
//! phases, each a run of the trainer with its own steps, rate, batch, trainable set, objective
//! weights and crop input; the crop curriculum of stage 2 (eq. crop-curriculum) as pure
//! functions ([`crop_schedule`]); and the whole plan as a table ([`plan`], `atvla train
//! --print-schedule`).
//!
//! ```text
//! stage0  a  4K  1e-4  registers                       L_π0                    base view only
//!         b 16K  2e-5  registers + last 4 SigLIP blocks L_π0                    base view only
//! stage1  a 10K  1e-4  crop-pos MLP + box head + LoRA   L_π0 + λ_cp·L_cp        ground-truth crops
//! stage2  a 40K  1e-4  LoRA ×3 + registers + projector  L_π0 + λ_cp·L_cp + λ_ag·L_ag
//!                      + crop-pos MLP + box head         crops: GT → rollout (α), dropout p_drop
//! ```
//!
//! The objective is the main text's eq. training-objective, `L = L_π0 + λ_cp·L_cp + λ_ag·L_ag`
//! with `λ_cp = 0.1`, `λ_ag = 1.0`; the appendix's eq. joint-loss omits `L_cp`, which
//! `λ_cp = 0` selects.

use std::collections::BTreeSet;

use atvla_types::Mode;
use serde::{Deserialize, Serialize};

use crate::config::{
    is_zero, AddModules, AtvlaConfig, BaseDtype, DataConfig, OptimizerConfig, ScheduleConfig,
    TrainConfig, TrainableConfig,
};
use crate::error::{Result, TrainError};
use crate::presets;

pub mod crop_schedule;
pub mod plan;

pub use crop_schedule::{crop_source, ramp, CropCurriculum, CropInput, CropSampler, CropSource};
pub use plan::{plan_of_run, render_plan, trainable_groups, Milestone, PlanRow};

/// `atvla-demo`: demo updates per thousand of the paper's (the published numbers' setting).
pub const DEMO_STEPS_PER_1K: f64 = 30.0;

/// Episodes `atvla-paper` holds out for calibrating τ (episode-disjoint, as in the paper).
pub const PAPER_CALIBRATION_FRACTION: f64 = 0.1;
/// `atvla-demo-quick`: the setting `atvla demo train --quick` retrains in minutes.
pub const DEMO_QUICK_STEPS_PER_1K: f64 = 8.0;

/// The whole post-training procedure: the settings every phase shares, and the stages in order.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Curriculum {
    /// Seeds every phase's data order, LoRA initialisation, noise and crop draws.
    #[serde(default)]
    pub seed: u64,
    #[serde(default)]
    pub base_dtype: BaseDtype,
    #[serde(default = "yes")]
    pub recompute: bool,
    /// Row shards of each phase's micro-batches computed at once ([`TrainConfig::shards`]).
    #[serde(default = "one", skip_serializing_if = "is_one")]
    pub shards: usize,
    /// Checkpoint interval of each phase's run (each also saves after its last step).
    pub save_every: u64,
    #[serde(default = "one_u64")]
    pub log_every: u64,
    /// AdamW's constants, the same in every phase (the rate is the phase's).
    pub optimizer: OptimizerConfig,
    pub data: DataConfig,
    /// AtVLA's modules added to the starting checkpoint when it lacks them (a plain π0).
    #[serde(default)]
    pub add: AddModules,
    /// The box sidecar of the dataset (`atvla_dataset::boxes`; relative to the dataset root),
    /// needed by every phase with crops, `L_ag` or `L_cp` (`atvla train --boxes` sets it).
    #[serde(default)]
    pub boxes: Option<String>,
    /// The annotated camera (default: the only camera the sidecar annotates).
    #[serde(default)]
    pub camera: Option<String>,
    pub stages: Vec<Stage>,
}

/// A stage: consecutive phases (stage 0 has two: registers alone, then + the last SigLIP
/// blocks).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Stage {
    pub name: String,
    pub phases: Vec<Phase>,
}

/// One run of the trainer inside a stage.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Phase {
    pub name: String,
    /// Optimiser updates.
    pub steps: u64,
    pub batch_size: usize,
    #[serde(default = "one")]
    pub accumulation: usize,
    pub schedule: ScheduleConfig,
    pub trainable: TrainableConfig,
    pub objectives: Objectives,
    pub crop: CropInput,
}

impl Phase {
    /// Whether the phase reads the box sidecar: crops, `L_ag` or `L_cp`.
    pub fn needs_regions(&self) -> bool {
        self.crop.uses_crops()
            || self.objectives.lambda_ag > 0.0
            || self.objectives.lambda_cp > 0.0
            || self.objectives.lambda_ag_crop > 0.0
    }
}

/// The weights of eq. training-objective: `L = L_π0 + λ_cp·L_cp + λ_ag·L_ag`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Objectives {
    /// `λ_cp`: the crop-box loss (main text: 0.1).
    pub lambda_cp: f64,
    /// `λ_ag`: attention grounding, eq. ag-loss (1.0, active from stage 2's first step).
    pub lambda_ag: f64,
    /// `λ_ag^c`: eq. ag-loss over the crop's patches toward the sidecar's `detail_box`
    /// (`atvla::objective::Objectives::lambda_ag_crop`; not in the paper; absent = 0).
    #[serde(default, skip_serializing_if = "is_zero")]
    pub lambda_ag_crop: f64,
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

/// Command-line changes to a curriculum, applied in this order: scale, explicit steps, batch,
/// rate scale, explicit rates, λs, run settings.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Overrides {
    /// Multiplies every phase's steps (rounded, at least 1).
    pub step_scale: Option<f64>,
    /// `(phase id, steps)`: a phase id is `stage.phase`, or the stage's name alone when it has
    /// one phase.
    pub phase_steps: Vec<(String, u64)>,
    /// Every phase's batch size.
    pub batch_size: Option<usize>,
    /// Multiplies every phase's rate (keeps the ratios between phases).
    pub lr_scale: Option<f64>,
    /// `(phase id, rate)`: a constant schedule's rate, or a warm-up-cosine's peak (its floor
    /// scaled alike).
    pub phase_lr: Vec<(String, f64)>,
    /// `λ_cp` in every phase that uses `L_cp` (λ_cp > 0 or a trainable box head); 0 drops the
    /// term (eq. joint-loss) and freezes the box head, which only `L_cp` trains.
    pub lambda_cp: Option<f64>,
    /// `λ_ag` in every phase that uses `L_ag` (λ_ag > 0).
    pub lambda_ag: Option<f64>,
    /// `(phase id, λ_cp)`, after `lambda_cp`: one phase's `λ_cp` (0 drops `L_cp` there and
    /// freezes its box head). `stage1=0` is the appendix's stage 1, `L_align = L_π0` (eq.
    /// stage1-loss), against the main text's `λ_cp·L_cp` from stage 1 on.
    pub phase_lambda_cp: Vec<(String, f64)>,
    pub seed: Option<u64>,
    pub save_every: Option<u64>,
}

fn scale_schedule(s: &mut ScheduleConfig, k: f64) {
    match s {
        ScheduleConfig::Constant { lr } => *lr *= k,
        ScheduleConfig::WarmupCosine {
            peak_lr, decay_lr, ..
        } => {
            *peak_lr *= k;
            *decay_lr *= k;
        }
    }
}

fn set_rate(s: &mut ScheduleConfig, rate: f64) {
    let now = match s {
        ScheduleConfig::Constant { lr } => *lr,
        ScheduleConfig::WarmupCosine { peak_lr, .. } => *peak_lr,
    };
    match s {
        ScheduleConfig::Constant { lr } => *lr = rate,
        ScheduleConfig::WarmupCosine {
            peak_lr, decay_lr, ..
        } => {
            *decay_lr *= if now > 0.0 { rate / now } else { 0.0 };
            *peak_lr = rate;
        }
    }
}

fn bad<T>(m: String) -> Result<T> {
    Err(TrainError::Config(m))
}

fn valid_name(what: &str, name: &str) -> Result<()> {
    let ok = !name.is_empty()
        && name
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_');
    if !ok {
        return bad(format!(
            "{what} name `{name}` must be non-empty ASCII letters, digits, `-` or `_` (it names a run directory)"
        ));
    }
    Ok(())
}

impl Curriculum {
    /// A built-in preset (`presets/curriculum/NAME.json`):
    /// - `atvla-paper`, the paper's procedure (Appendix "Training Paradigm", "Optimization
    ///   Details"): 70K updates at batch 4, constant rates, AdamW and LoRA rank 32 as the
    ///   `paper-lora` train preset;
    /// - `atvla-tiny`, its structure at toy size for the tiny model (CI): a few steps per phase,
    ///   LoRA rank 4, the last SigLIP block (the tiny tower has two), an f32 base;
    /// - `atvla-demo`, its structure for the embedded demo's model (`Pi0Config::demo`, trained
    ///   from scratch by `atvla demo train` before these stages): every phase at
    ///   [`DEMO_STEPS_PER_1K`] updates per thousand of the paper's ([`Self::at_steps_per_1k`]),
    ///   batch 4, LoRA rank 16 (α = r, scale 1 as the paper's), the last SigLIP block (of 4),
    ///   an f32 base, the crop-position MLP and box head 64 wide; `atvla-demo-quick`, the same
    ///   at [`DEMO_QUICK_STEPS_PER_1K`].
    ///
    /// The tests check the paper's numbers, that the small presets keep its structure, and that
    /// the two demo presets are one curriculum at two lengths.
    pub fn preset(name: &str) -> Result<Self> {
        let c: Self = presets::CURRICULUM.preset(name)?;
        c.validate()?;
        Ok(c)
    }

    /// `self` with every phase at `k` updates per thousand of the same phase of `atvla-paper`
    /// (rounded, at least 1): `atvla demo train --steps-per-1k`.
    pub fn at_steps_per_1k(mut self, k: f64) -> Result<Self> {
        if !(k.is_finite() && k > 0.0) {
            return bad(format!("steps per 1k must be a positive number, not {k}"));
        }
        let paper = Self::preset("atvla-paper")?;
        for stage in &mut self.stages {
            let paper_stage = paper.stages.iter().find(|s| s.name == stage.name);
            for phase in &mut stage.phases {
                let p = paper_stage
                    .and_then(|s| s.phases.iter().find(|p| p.name == phase.name))
                    .ok_or_else(|| {
                        TrainError::Config(format!(
                            "phase {}.{} is not a phase of atvla-paper, so it has no paper length",
                            stage.name, phase.name
                        ))
                    })?;
                phase.steps = ((p.steps as f64 * k / 1000.0).round() as u64).max(1);
            }
        }
        Ok(self)
    }

    /// `self` (an AtVLA curriculum) with what variant `v` lacks taken out, phase by phase, so
    /// that the paper's four variants differ only in what their names say:
    /// - π0 ([`Mode::Pi0`]): no registers, no crop branch (no crops, `λ_ag = λ_cp = 0`, no
    ///   crop-position MLP or box head added or trained);
    /// - registers ([`Mode::Registers`]): the registers kept, the crop branch removed as for
    ///   π0;
    /// - external crop ([`Mode::ExternalCrop`]): no registers; every phase with crops sees the
    ///   ground-truth crop (the box comes from outside the policy, as at inference), no `L_ag`
    ///   (there is no attention to ground) and no box head (`λ_cp = 0`); a crop-grounding term
    ///   (`λ_ag^c`) stays in the phases with crops;
    /// - AtVLA ([`Mode::Atvla`]): the curriculum as it is.
    ///
    /// A phase left with nothing to train is dropped (π0's stage 0 registers-only phase), and a
    /// stage left with no phase; the steps of each variant are in its plan.
    pub fn variant(&self, v: Mode) -> Self {
        let mut c = self.clone();
        let registers = matches!(v, Mode::Registers | Mode::Atvla);
        let crops = matches!(v, Mode::ExternalCrop | Mode::Atvla);
        if !registers {
            c.add.registers = 0;
        }
        if !crops {
            c.add.crop_pos_mlp = None;
        }
        if v != Mode::Atvla {
            c.add.box_head = None;
        }
        for stage in &mut c.stages {
            for phase in &mut stage.phases {
                let t = &mut phase.trainable;
                t.registers &= registers;
                t.crop_pos_mlp &= crops;
                match v {
                    Mode::Atvla => {}
                    Mode::Pi0 | Mode::Registers => {
                        t.box_head = false;
                        phase.crop = CropInput::None;
                        phase.objectives = Objectives {
                            lambda_cp: 0.0,
                            lambda_ag: 0.0,
                            lambda_ag_crop: 0.0,
                        };
                    }
                    Mode::ExternalCrop => {
                        t.box_head = false;
                        if phase.crop.uses_crops() {
                            phase.crop = CropInput::GroundTruth;
                        }
                        // The crop's own grounding stays (its crops are the same images).
                        phase.objectives = Objectives {
                            lambda_cp: 0.0,
                            lambda_ag: 0.0,
                            ..phase.objectives
                        };
                    }
                }
            }
            stage.phases.retain(|p| !p.trainable.is_empty());
        }
        c.stages.retain(|s| !s.phases.is_empty());
        c
    }

    /// A preset name or a JSON file, validated.
    pub fn load(name_or_path: &str) -> Result<Self> {
        let c: Self = presets::CURRICULUM.load(name_or_path)?;
        c.validate()?;
        Ok(c)
    }

    /// `stage.phase`, the phase's name in overrides, errors and run directories.
    pub fn phase_id(stage: &Stage, phase: &Phase) -> String {
        format!("{}.{}", stage.name, phase.name)
    }

    /// Every value in range, naming the phase and field of the first one that is not.
    pub fn validate(&self) -> Result<()> {
        if self.stages.is_empty() {
            return bad("curriculum: stages is empty".into());
        }
        let mut stage_names = BTreeSet::new();
        for (si, stage) in self.stages.iter().enumerate() {
            valid_name(&format!("stages[{si}]"), &stage.name)?;
            if !stage_names.insert(&stage.name) {
                return bad(format!("curriculum: two stages named `{}`", stage.name));
            }
            if stage.phases.is_empty() {
                return bad(format!("{}: phases is empty", stage.name));
            }
            let mut phase_names = BTreeSet::new();
            for phase in &stage.phases {
                valid_name(&format!("{}.phases[]", stage.name), &phase.name)?;
                if !phase_names.insert(&phase.name) {
                    return bad(format!("{}: two phases named `{}`", stage.name, phase.name));
                }
                let id = Self::phase_id(stage, phase);
                self.validate_phase(phase)
                    .map_err(|e| TrainError::Config(format!("{id}: {}", bare(e))))?;
            }
        }
        Ok(())
    }

    fn validate_phase(&self, p: &Phase) -> Result<()> {
        // The phase's own fields first (messages name them as the phase spells them), then the
        // trainer's checks (steps, batch, rate, LoRA, optimiser, data), then the box head's.
        if let CropInput::Curriculum(c) = &p.crop {
            c.validate()
                .map_err(|m| TrainError::Config(format!("crop.{m}")))?;
        }
        let o = &p.objectives;
        for (name, v) in [
            ("lambda_cp", o.lambda_cp),
            ("lambda_ag", o.lambda_ag),
            ("lambda_ag_crop", o.lambda_ag_crop),
        ] {
            if !(v >= 0.0 && v.is_finite()) {
                return bad(format!("objectives.{name} must be ≥ 0, got {v}"));
            }
        }
        self.phase_config(p).validate_values()?;
        if p.trainable.box_head && o.lambda_cp == 0.0 {
            return bad(
                "trainable.box_head needs objectives.lambda_cp > 0 (only L_cp trains the box head)"
                    .into(),
            );
        }
        Ok(())
    }

    /// The trainer's configuration for one phase.
    pub fn phase_config(&self, p: &Phase) -> TrainConfig {
        TrainConfig {
            steps: p.steps,
            batch_size: p.batch_size,
            accumulation: p.accumulation,
            seed: self.seed,
            base_dtype: self.base_dtype,
            round_export: false,
            recompute: self.recompute,
            shards: self.shards,
            save_every: self.save_every,
            log_every: self.log_every,
            trainable: p.trainable.clone(),
            optimizer: self.optimizer.clone(),
            schedule: p.schedule.clone(),
            data: self.data.clone(),
            add: self.add,
            atvla: p.needs_regions().then(|| AtvlaConfig {
                boxes: self.boxes.clone().unwrap_or_default(),
                camera: self.camera.clone(),
                crops: p.crop,
                lambda_ag: p.objectives.lambda_ag,
                lambda_cp: p.objectives.lambda_cp,
                lambda_ag_crop: p.objectives.lambda_ag_crop,
            }),
        }
    }

    /// Total updates over all stages.
    pub fn total_steps(&self) -> u64 {
        self.stages
            .iter()
            .flat_map(|s| &s.phases)
            .map(|p| p.steps)
            .sum()
    }

    /// Every phase on the global step axis, with its crop milestones.
    pub fn plan(&self) -> Vec<PlanRow> {
        let mut rows = Vec::new();
        let mut start = 0u64;
        for stage in &self.stages {
            for p in &stage.phases {
                let end = start + p.steps;
                let milestones = match &p.crop {
                    CropInput::Curriculum(c) => c
                        .milestones()
                        .into_iter()
                        .map(|progress| Milestone {
                            progress,
                            step: start + (progress * p.steps as f64).round() as u64,
                            alpha: c.alpha(progress),
                            p_drop: c.p_drop(progress),
                        })
                        .collect(),
                    _ => Vec::new(),
                };
                rows.push(PlanRow {
                    stage: stage.name.clone(),
                    phase: p.name.clone(),
                    start,
                    end,
                    batch_size: p.batch_size,
                    accumulation: p.accumulation,
                    schedule: p.schedule.clone(),
                    trainable: trainable_groups(&p.trainable),
                    objectives: p.objectives,
                    crop: p.crop,
                    milestones,
                });
                start = end;
            }
        }
        rows
    }

    /// The phase `id` names (`stage.phase`, or a one-phase stage's name).
    fn phase_mut(&mut self, id: &str) -> Result<&mut Phase> {
        let ids: Vec<String> = self
            .stages
            .iter()
            .flat_map(|s| s.phases.iter().map(|p| Self::phase_id(s, p)))
            .collect();
        let found = self.stages.iter_mut().find_map(|s| {
            let name = s.name.clone();
            let single = s.phases.len() == 1;
            s.phases
                .iter_mut()
                .find(|p| format!("{name}.{}", p.name) == id || (single && name == id))
        });
        match found {
            Some(p) => Ok(p),
            None => bad(format!(
                "no phase `{id}` in the curriculum (phases: {})",
                ids.join(", ")
            )),
        }
    }

    /// Applies `o` (see [`Overrides`] for the order) and validates the result.
    pub fn apply_overrides(&mut self, o: &Overrides) -> Result<()> {
        if let Some(k) = o.step_scale {
            if !(k > 0.0 && k.is_finite()) {
                return bad(format!("step scale must be > 0, got {k}"));
            }
            for p in self.stages.iter_mut().flat_map(|s| &mut s.phases) {
                p.steps = ((p.steps as f64 * k).round() as u64).max(1);
            }
        }
        for (id, n) in &o.phase_steps {
            self.phase_mut(id)?.steps = *n;
        }
        if let Some(b) = o.batch_size {
            for p in self.stages.iter_mut().flat_map(|s| &mut s.phases) {
                p.batch_size = b;
            }
        }
        if let Some(k) = o.lr_scale {
            if !(k >= 0.0 && k.is_finite()) {
                return bad(format!("lr scale must be ≥ 0, got {k}"));
            }
            for p in self.stages.iter_mut().flat_map(|s| &mut s.phases) {
                scale_schedule(&mut p.schedule, k);
            }
        }
        for (id, lr) in &o.phase_lr {
            set_rate(&mut self.phase_mut(id)?.schedule, *lr);
        }
        if let Some(v) = o.lambda_cp {
            for p in self.stages.iter_mut().flat_map(|s| &mut s.phases) {
                if p.objectives.lambda_cp > 0.0 || p.trainable.box_head {
                    p.objectives.lambda_cp = v;
                    if v == 0.0 {
                        p.trainable.box_head = false;
                    }
                }
            }
        }
        if let Some(v) = o.lambda_ag {
            for p in self.stages.iter_mut().flat_map(|s| &mut s.phases) {
                if p.objectives.lambda_ag > 0.0 {
                    p.objectives.lambda_ag = v;
                }
            }
        }
        for (id, v) in &o.phase_lambda_cp {
            let p = self.phase_mut(id)?;
            p.objectives.lambda_cp = *v;
            if *v == 0.0 {
                p.trainable.box_head = false;
            }
        }
        if let Some(s) = o.seed {
            self.seed = s;
        }
        if let Some(s) = o.save_every {
            self.save_every = s;
        }
        self.validate()
    }
}

/// A configuration error's message without its `training configuration: ` prefix, so a phase
/// id can go in front.
fn bare(e: TrainError) -> String {
    match e {
        TrainError::Config(m) => m,
        other => other.to_string(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn paper_plan_has_the_papers_numbers() {
        let c = Curriculum::load("atvla-paper").unwrap();
        assert_eq!(c.total_steps(), 70_000);
        let plan = c.plan();
        let bounds: Vec<(u64, u64)> = plan.iter().map(|r| (r.start, r.end)).collect();
        assert_eq!(
            bounds,
            [
                (0, 4_000),
                (4_000, 20_000),
                (20_000, 30_000),
                (30_000, 70_000)
            ]
        );
        let lrs: Vec<ScheduleConfig> = plan.iter().map(|r| r.schedule.clone()).collect();
        let constant = |lr| ScheduleConfig::Constant { lr };
        assert_eq!(
            lrs,
            [
                constant(1e-4),
                constant(2e-5),
                constant(1e-4),
                constant(1e-4)
            ]
        );
        assert!(plan.iter().all(|r| r.batch_size == 4));
        assert_eq!(plan[0].trainable, ["registers"]);
        assert_eq!(plan[1].trainable, ["registers", "siglip_blocks(last 4)"]);
        assert_eq!(
            plan[2].trainable,
            ["lora(r32, α32: gemma+expert)", "crop_pos_mlp", "box_head"]
        );
        assert_eq!(
            plan[3].trainable,
            [
                "lora(r32, α32: siglip+gemma+expert)",
                "registers",
                "projector",
                "crop_pos_mlp",
                "box_head"
            ]
        );
        assert_eq!(plan[2].crop, CropInput::GroundTruth);
        assert_eq!(plan[2].objectives.lambda_ag, 0.0);
        assert_eq!(
            plan[3].objectives,
            Objectives {
                lambda_cp: 0.1,
                lambda_ag: 1.0,
                lambda_ag_crop: 0.0,
            }
        );
        let m: Vec<(u64, f64, f64)> = plan[3]
            .milestones
            .iter()
            .map(|m| (m.step, m.alpha, m.p_drop))
            .collect();
        assert_eq!(
            m,
            [
                (30_000, 0.0, 0.0),
                (46_000, 0.0, 0.0),
                (56_000, 0.5, 0.15),
                (66_000, 1.0, 0.3),
                (70_000, 1.0, 0.3)
            ]
        );
        assert!(plan[..3].iter().all(|r| r.milestones.is_empty()));
        let text = render_plan(&plan);
        assert!(text.contains("total: 70000 steps in 4 phase(s)"), "{text}");
        // The paper's AdamW.
        assert_eq!(
            c.optimizer,
            TrainConfig::preset("paper-lora").unwrap().optimizer
        );
    }

    #[test]
    fn presets_roundtrip_through_json_and_tiny_keeps_the_structure() {
        for name in presets::CURRICULUM.names() {
            let c = Curriculum::load(name).unwrap();
            let json = serde_json::to_string_pretty(&c).unwrap();
            let back: Curriculum = serde_json::from_str(&json).unwrap();
            assert_eq!(back, c, "{name}");
        }
        let (paper, tiny) = (
            Curriculum::preset("atvla-paper").unwrap(),
            Curriculum::preset("atvla-tiny").unwrap(),
        );
        let shape = |c: &Curriculum| -> Vec<(String, String, CropInput, Vec<String>)> {
            c.stages
                .iter()
                .flat_map(|s| {
                    s.phases.iter().map(|p| {
                        let mut groups = trainable_groups(&p.trainable);
                        groups.retain(|g| !g.starts_with("lora") && !g.starts_with("siglip"));
                        (s.name.clone(), p.name.clone(), p.crop, groups)
                    })
                })
                .collect()
        };
        assert_eq!(shape(&paper), shape(&tiny));
        assert!(tiny.total_steps() < 50);
        // The demo keeps the paper's structure, rates and objectives (only sizes and lengths
        // differ), and its two presets are one curriculum at two lengths.
        let demo = Curriculum::preset("atvla-demo").unwrap();
        assert_eq!(shape(&paper), shape(&demo));
        let rates = |c: &Curriculum| -> Vec<(ScheduleConfig, Objectives)> {
            c.stages
                .iter()
                .flat_map(|s| s.phases.iter().map(|p| (p.schedule.clone(), p.objectives)))
                .collect()
        };
        assert_eq!(rates(&paper), rates(&demo));
        assert_eq!(
            demo.clone().at_steps_per_1k(DEMO_STEPS_PER_1K).unwrap(),
            demo
        );
        assert_eq!(
            demo.clone()
                .at_steps_per_1k(DEMO_QUICK_STEPS_PER_1K)
                .unwrap(),
            Curriculum::preset("atvla-demo-quick").unwrap()
        );
        assert_eq!(
            paper.clone().at_steps_per_1k(1000.0).unwrap(),
            paper,
            "the paper at its own length"
        );
        assert!(demo.at_steps_per_1k(0.0).is_err());
        let e = Curriculum::load("atvla-dem").unwrap_err().to_string();
        assert!(e.contains("did you mean `atvla-demo`?"), "{e}");
    }

    #[test]
    fn crop_input_json_forms() {
        let c: CropInput = serde_json::from_str(
            r#"{"kind": "curriculum", "ramp_start": 0.4, "ramp_end": 0.9,
                "alpha_max": 1.0, "p_drop_max": 0.3}"#,
        )
        .unwrap();
        assert_eq!(c, CropInput::Curriculum(CropCurriculum::paper()));
        let n: CropInput = serde_json::from_str(r#"{"kind": "none"}"#).unwrap();
        assert_eq!(n, CropInput::None);
        let g: CropInput = serde_json::from_str(r#"{"kind": "ground_truth"}"#).unwrap();
        assert_eq!(g, CropInput::GroundTruth);
        let err = serde_json::from_str::<CropInput>(
            r#"{"kind": "curriculum", "ramp_start": 0.4, "ramp_end": 0.9,
                "alpha_max": 1.0, "p_drop_max": 0.3, "p_dorp": 1}"#,
        )
        .unwrap_err()
        .to_string();
        assert!(err.contains("p_dorp"), "{err}");
    }

    fn err_of(c: &Curriculum) -> String {
        c.validate().unwrap_err().to_string()
    }

    #[test]
    fn bad_values_name_the_phase_and_field() {
        let paper = Curriculum::preset("atvla-paper").unwrap();
        let mut c = paper.clone();
        c.stages[2].phases[0].crop = CropInput::Curriculum(CropCurriculum {
            ramp_start: 0.9,
            ramp_end: 0.4,
            ..CropCurriculum::paper()
        });
        let e = err_of(&c);
        assert!(
            e.contains("stage2.a: crop.ramp_start (0.9) must be < ramp_end (0.4)"),
            "{e}"
        );
        c.stages[2].phases[0].crop = CropInput::Curriculum(CropCurriculum {
            p_drop_max: 1.5,
            ..CropCurriculum::paper()
        });
        let e = err_of(&c);
        assert!(
            e.contains("stage2.a: crop.p_drop_max must lie in [0, 1], got 1.5"),
            "{e}"
        );

        let mut c = paper.clone();
        c.stages[0].phases[1].steps = 0;
        let e = err_of(&c);
        assert!(e.contains("stage0.b: steps must be at least 1"), "{e}");

        let mut c = paper.clone();
        c.stages[1].phases[0].objectives.lambda_cp = -1.0;
        let e = err_of(&c);
        assert!(
            e.contains("stage1.a: objectives.lambda_cp must be ≥ 0"),
            "{e}"
        );
        c.stages[1].phases[0].objectives.lambda_cp = 0.0;
        let e = err_of(&c);
        assert!(
            e.contains("stage1.a: trainable.box_head needs objectives.lambda_cp > 0"),
            "{e}"
        );

        let mut c = paper.clone();
        c.stages[1].name = "stage0".into();
        assert!(err_of(&c).contains("two stages named `stage0`"));
        let mut c = paper.clone();
        c.stages[0].phases[1].name = "a/b".into();
        assert!(err_of(&c).contains("name `a/b`"));
        let mut c = paper.clone();
        c.stages.clear();
        assert!(err_of(&c).contains("stages is empty"));

        let json = serde_json::to_string(&paper)
            .unwrap()
            .replace("\"lambda_ag\"", "\"lambda_agg\"");
        let e = serde_json::from_str::<Curriculum>(&json)
            .unwrap_err()
            .to_string();
        assert!(e.contains("lambda_agg"), "{e}");
        assert!(Curriculum::load("no-such-curriculum")
            .unwrap_err()
            .to_string()
            .contains("neither a curriculum preset"));
    }

    #[test]
    fn a_curriculum_file_loads() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("c.json");
        let mut c = Curriculum::preset("atvla-paper").unwrap();
        c.stages.truncate(1);
        std::fs::write(&path, serde_json::to_string(&c).unwrap()).unwrap();
        assert_eq!(Curriculum::load(path.to_str().unwrap()).unwrap(), c);
    }

    #[test]
    fn overrides_scale_set_and_revalidate() {
        let mut c = Curriculum::preset("atvla-paper").unwrap();
        c.apply_overrides(&Overrides {
            step_scale: Some(0.01),
            phase_steps: vec![("stage0.b".into(), 7), ("stage2".into(), 50)],
            batch_size: Some(2),
            lr_scale: Some(0.5),
            phase_lr: vec![("stage1.a".into(), 3e-4)],
            lambda_cp: Some(0.0),
            lambda_ag: Some(0.5),
            phase_lambda_cp: Vec::new(),
            seed: Some(9),
            save_every: Some(5),
        })
        .unwrap();
        let steps: Vec<u64> = c.plan().iter().map(|r| r.end - r.start).collect();
        assert_eq!(steps, [40, 7, 100, 50]);
        assert!(c.plan().iter().all(|r| r.batch_size == 2));
        let lrs: Vec<ScheduleConfig> = c.plan().iter().map(|r| r.schedule.clone()).collect();
        let constant = |lr| ScheduleConfig::Constant { lr };
        assert_eq!(
            lrs,
            [
                constant(5e-5),
                constant(1e-5),
                constant(3e-4),
                constant(5e-5)
            ]
        );
        // λ_cp = 0 is eq. joint-loss: no L_cp, so no box head anywhere.
        for p in c.stages.iter().flat_map(|s| &s.phases) {
            assert_eq!(p.objectives.lambda_cp, 0.0);
            assert!(!p.trainable.box_head);
        }
        assert_eq!(c.stages[2].phases[0].objectives.lambda_ag, 0.5);
        assert_eq!(c.stages[1].phases[0].objectives.lambda_ag, 0.0);
        assert_eq!((c.seed, c.save_every), (9, 5));
        // The appendix's stage 1 (L_align = L_π0) with the main text's stage 2.
        let mut c = Curriculum::preset("atvla-paper").unwrap();
        assert!(c.stages[1].phases[0].objectives.lambda_cp > 0.0);
        c.apply_overrides(&Overrides {
            phase_lambda_cp: vec![("stage1".into(), 0.0)],
            ..Default::default()
        })
        .unwrap();
        let s1 = &c.stages[1].phases[0];
        assert_eq!(s1.objectives.lambda_cp, 0.0);
        assert!(!s1.trainable.box_head);
        assert_eq!(c.stages[2].phases[0].objectives.lambda_cp, 0.1);
        assert!(c.stages[2].phases[0].trainable.box_head);

        let mut c = Curriculum::preset("atvla-paper").unwrap();
        let e = c
            .apply_overrides(&Overrides {
                phase_steps: vec![("stage0".into(), 3)],
                ..Default::default()
            })
            .unwrap_err()
            .to_string();
        // stage0 has two phases, so its name alone is ambiguous.
        assert!(e.contains("no phase `stage0`"), "{e}");
        assert!(e.contains("stage0.a, stage0.b, stage1.a, stage2.a"), "{e}");
        let e = c
            .apply_overrides(&Overrides {
                phase_steps: vec![("stage1.a".into(), 0)],
                ..Default::default()
            })
            .unwrap_err()
            .to_string();
        assert!(e.contains("stage1.a: steps must be at least 1"), "{e}");
        let mut s = ScheduleConfig::WarmupCosine {
            peak_lr: 2.5e-5,
            decay_lr: 2.5e-6,
            warmup_steps: 10,
            decay_steps: 100,
        };
        set_rate(&mut s, 5e-5);
        assert_eq!(
            s,
            ScheduleConfig::WarmupCosine {
                peak_lr: 5e-5,
                decay_lr: 5e-6,
                warmup_steps: 10,
                decay_steps: 100
            }
        );
    }

    #[test]
    fn phase_configs_are_trainer_runs() {
        let c = Curriculum::preset("atvla-paper").unwrap();
        let a = c.phase_config(&c.stages[0].phases[0]);
        assert_eq!(a.steps, 4_000);
        assert_eq!(a.schedule, ScheduleConfig::Constant { lr: 1e-4 });
        assert!(a.trainable.registers && a.trainable.lora.is_none());
        a.validate().unwrap();
        // Every phase adds the paper's modules when the checkpoint lacks them; stage 1 reads
        // the box sidecar for ground-truth crops and L_cp.
        assert_eq!(a.add.registers, 4);
        assert!(a.atvla.is_none(), "stage 0 is base view only");
        let s1 = c.phase_config(&c.stages[1].phases[0]);
        s1.validate().unwrap();
        let at = s1.atvla.expect("stage 1 has a crop branch");
        assert_eq!(at.crops, CropInput::GroundTruth);
        assert_eq!((at.lambda_cp, at.lambda_ag), (0.1, 0.0));
    }

    #[test]
    fn variants_differ_only_in_what_their_names_say() {
        let atvla = Curriculum::preset("atvla-demo-quick").unwrap();
        atvla.validate().unwrap();
        assert_eq!(atvla.variant(Mode::Atvla), atvla);
        let phases = |c: &Curriculum| -> Vec<(String, Phase)> {
            c.stages
                .iter()
                .flat_map(|s| {
                    s.phases
                        .iter()
                        .map(|p| (Curriculum::phase_id(s, p), p.clone()))
                })
                .collect()
        };
        for v in Mode::ALL {
            let c = atvla.variant(v);
            c.validate().unwrap();
            let regs = matches!(v, Mode::Registers | Mode::Atvla);
            let crops = matches!(v, Mode::ExternalCrop | Mode::Atvla);
            assert_eq!(c.add.registers > 0, regs, "{v:?}");
            assert_eq!(c.add.crop_pos_mlp.is_some(), crops, "{v:?}");
            assert_eq!(c.add.box_head.is_some(), v == Mode::Atvla, "{v:?}");
            let ps = phases(&c);
            for (id, p) in &ps {
                assert!(!p.trainable.is_empty(), "{v:?} {id}");
                assert!(!p.trainable.registers || regs, "{v:?} {id}");
                assert!(!p.trainable.crop_pos_mlp || crops, "{v:?} {id}");
                assert!(!p.crop.uses_crops() || crops, "{v:?} {id}");
                if v == Mode::ExternalCrop && p.crop.uses_crops() {
                    assert_eq!(p.crop, CropInput::GroundTruth, "{id}");
                }
                if v != Mode::Atvla {
                    assert_eq!((p.objectives.lambda_ag, p.objectives.lambda_cp), (0.0, 0.0));
                }
                // Everything else about the phase is AtVLA's.
                let (_, same) = phases(&atvla).into_iter().find(|(i, _)| i == id).unwrap();
                assert_eq!(
                    (p.steps, p.batch_size, &p.schedule, &p.trainable.lora),
                    (
                        same.steps,
                        same.batch_size,
                        &same.schedule,
                        &same.trainable.lora
                    ),
                    "{v:?} {id}"
                );
                assert_eq!(
                    p.trainable.last_siglip_blocks,
                    same.trainable.last_siglip_blocks
                );
                assert_eq!(p.trainable.projector, same.trainable.projector);
            }
            // Only π0 and external-crop lose a phase: stage 0's registers-only one.
            let ids: Vec<&str> = ps.iter().map(|(i, _)| i.as_str()).collect();
            let want: &[&str] = if regs {
                &["stage0.a", "stage0.b", "stage1.a", "stage2.a"]
            } else {
                &["stage0.b", "stage1.a", "stage2.a"]
            };
            assert_eq!(ids, want, "{v:?}");
        }
    }
}

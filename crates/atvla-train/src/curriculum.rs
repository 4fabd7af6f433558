//! AtVLA's staged post-training as data (paper, Appendix "Training Paradigm"): stages made of
//! phases, each a run of the trainer with its own steps, rate, batch, trainable set, objective
//! weights and crop input; the crop curriculum of stage 2 (eq. crop-curriculum) as pure
//! functions; and the whole plan as a table (`atvla train --print-schedule`).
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
use std::path::Path;

use atvla_types::Mode;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};

use crate::config::{
    AddModules, AtvlaConfig, BaseDtype, DataConfig, LoraConfig, OptimizerConfig, ScheduleConfig,
    TrainConfig, TrainableConfig,
};
use crate::error::{Result, TrainError};

/// The preset names `--curriculum` accepts besides a file.
pub const PRESETS: [&str; 4] = [
    "atvla-paper",
    "atvla-tiny",
    "atvla-demo",
    "atvla-demo-quick",
];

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
        self.crop.uses_crops() || self.objectives.lambda_ag > 0.0 || self.objectives.lambda_cp > 0.0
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
}

/// What the crop branch sees during a phase.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum CropInput {
    /// Base view only, crop branch off (stage 0).
    None,
    /// Every sample with the crop of its annotated region, no dropout (stage 1).
    GroundTruth,
    /// eq. crop-curriculum: ground truth → attention rollout with probability α, crop dropout
    /// with probability `p_drop` (stage 2).
    Curriculum(CropCurriculum),
}

/// The schedule of α and `p_drop` over a phase's progress: both 0 until `ramp_start`, linear
/// to `alpha_max` / `p_drop_max` at `ramp_end`, then constant (paper: 40 %, 90 %, 1, 0.3).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CropCurriculum {
    pub ramp_start: f64,
    pub ramp_end: f64,
    pub alpha_max: f64,
    pub p_drop_max: f64,
}

fn one() -> usize {
    1
}
fn one_u64() -> u64 {
    1
}
fn yes() -> bool {
    true
}

/// The ramp shared by α and `p_drop`: 0 before `start`, 1 from `end`, linear between.
pub fn ramp(progress: f64, start: f64, end: f64) -> f64 {
    ((progress - start) / (end - start)).clamp(0.0, 1.0)
}

impl CropCurriculum {
    /// The paper's stage-2 curriculum (Appendix, "Stable alignment", "Mixed transition",
    /// "Inference-alignment" phases).
    pub fn paper() -> Self {
        Self {
            ramp_start: 0.4,
            ramp_end: 0.9,
            alpha_max: 1.0,
            p_drop_max: 0.3,
        }
    }

    /// α at `progress` ∈ [0, 1] of the phase: the probability that a non-dropped sample's crop
    /// comes from attention rollout rather than the annotation.
    pub fn alpha(&self, progress: f64) -> f64 {
        self.alpha_max * ramp(progress, self.ramp_start, self.ramp_end)
    }

    /// `p_drop` at `progress`: the probability that a sample loses its whole crop segment.
    pub fn p_drop(&self, progress: f64) -> f64 {
        self.p_drop_max * ramp(progress, self.ramp_start, self.ramp_end)
    }

    /// Every value in [0, 1] and `ramp_start < ramp_end`; the message names the field.
    pub fn validate(&self) -> std::result::Result<(), String> {
        for (name, v) in [
            ("ramp_start", self.ramp_start),
            ("ramp_end", self.ramp_end),
            ("alpha_max", self.alpha_max),
            ("p_drop_max", self.p_drop_max),
        ] {
            if !(0.0..=1.0).contains(&v) {
                return Err(format!("{name} must lie in [0, 1], got {v}"));
            }
        }
        if self.ramp_start >= self.ramp_end {
            return Err(format!(
                "ramp_start ({}) must be < ramp_end ({})",
                self.ramp_start, self.ramp_end
            ));
        }
        Ok(())
    }

    /// The progress points worth showing: start, ramp start, ramp middle, ramp end, end
    /// (the paper's 0, 40, 65, 90, 100 %).
    pub fn milestones(&self) -> [f64; 5] {
        [
            0.0,
            self.ramp_start,
            0.5 * (self.ramp_start + self.ramp_end),
            self.ramp_end,
            1.0,
        ]
    }
}

impl CropInput {
    /// `(α, p_drop)` at `progress`, or `None` when the crop branch is off.
    pub fn probabilities(&self, progress: f64) -> Option<(f64, f64)> {
        match self {
            CropInput::None => None,
            CropInput::GroundTruth => Some((0.0, 0.0)),
            CropInput::Curriculum(c) => Some((c.alpha(progress), c.p_drop(progress))),
        }
    }

    /// Whether any sample of the phase carries a crop.
    pub fn uses_crops(&self) -> bool {
        !matches!(self, CropInput::None)
    }

    fn describe(&self) -> String {
        match self {
            CropInput::None => "none (base view only)".into(),
            CropInput::GroundTruth => "ground truth, no dropout".into(),
            CropInput::Curriculum(c) => format!(
                "curriculum: α 0→{} and p_drop 0→{} over {}–{} %",
                c.alpha_max,
                c.p_drop_max,
                percent(c.ramp_start),
                percent(c.ramp_end)
            ),
        }
    }
}

/// Where one sample's crop comes from (eq. crop-curriculum).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum CropSource {
    /// Crop dropout: the whole crop-view segment is removed (base-only input).
    Dropped,
    /// `b^gt`: the annotated region.
    GroundTruth,
    /// `b^roll`: the model's own attention rollout, which was valid.
    Rollout,
    /// `∅`: rollout was chosen but invalid, so the sample is base-only; never a ground-truth
    /// fallback, as at deployment.
    BaseOnlyInvalidRollout,
}

/// eq. crop-curriculum for one sample: dropped when `u_drop < p_drop`; otherwise rollout when
/// `u < α` and the rollout is valid, base-only when `u < α` and it is not, ground truth when
/// `u ≥ α`. `u_drop`, `u` ~ U(0, 1).
pub fn crop_source(
    u_drop: f64,
    u: f64,
    alpha: f64,
    p_drop: f64,
    rollout_valid: bool,
) -> CropSource {
    if u_drop < p_drop {
        CropSource::Dropped
    } else if u >= alpha {
        CropSource::GroundTruth
    } else if rollout_valid {
        CropSource::Rollout
    } else {
        CropSource::BaseOnlyInvalidRollout
    }
}

/// Draws [`crop_source`] from a seeded generator: two uniforms per sample whatever the
/// outcome, so the stream of later samples does not depend on earlier rollouts' validity.
pub struct CropSampler {
    rng: StdRng,
}

impl CropSampler {
    pub fn new(seed: u64) -> Self {
        Self {
            rng: StdRng::seed_from_u64(seed),
        }
    }

    /// One sample's source. `rollout_valid` is asked only when the rollout would be used
    /// (not dropped and `u < α`), so a caller computes the rollout only then.
    pub fn draw(
        &mut self,
        alpha: f64,
        p_drop: f64,
        rollout_valid: impl FnOnce() -> bool,
    ) -> CropSource {
        let u_drop: f64 = self.rng.random();
        let u: f64 = self.rng.random();
        let needs_rollout = u_drop >= p_drop && u < alpha;
        crop_source(u_drop, u, alpha, p_drop, needs_rollout && rollout_valid())
    }
}

/// α and `p_drop` at one progress point of a curriculum phase.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Milestone {
    pub progress: f64,
    /// The global step (over the whole curriculum) at this progress.
    pub step: u64,
    pub alpha: f64,
    pub p_drop: f64,
}

/// One phase of the plan, placed on the global step axis.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PlanRow {
    pub stage: String,
    pub phase: String,
    /// Global steps `[start, end)`.
    pub start: u64,
    pub end: u64,
    pub batch_size: usize,
    pub accumulation: usize,
    pub schedule: ScheduleConfig,
    pub trainable: Vec<String>,
    pub objectives: Objectives,
    pub crop: CropInput,
    /// For a crop curriculum: α and `p_drop` at [`CropCurriculum::milestones`].
    pub milestones: Vec<Milestone>,
}

/// The trainable groups of `t`, by the names of `crate::select` (plus `box_head`).
pub fn trainable_groups(t: &TrainableConfig) -> Vec<String> {
    let mut g = Vec::new();
    if let Some(l) = &t.lora {
        let towers: Vec<&str> = [
            (l.siglip, "siglip"),
            (l.gemma, "gemma"),
            (l.expert, "expert"),
        ]
        .into_iter()
        .filter_map(|(on, n)| on.then_some(n))
        .collect();
        g.push(format!(
            "lora(r{}, α{}: {})",
            l.rank,
            l.alpha,
            towers.join("+")
        ));
    }
    if t.registers {
        g.push("registers".into());
    }
    if t.last_siglip_blocks > 0 {
        g.push(format!("siglip_blocks(last {})", t.last_siglip_blocks));
    }
    for (on, name) in [
        (t.projector, "projector"),
        (t.action_head, "action_head"),
        (t.crop_pos_mlp, "crop_pos_mlp"),
        (t.box_head, "box_head"),
        (t.full, "full"),
    ] {
        if on {
            g.push(name.into());
        }
    }
    g
}

/// `p` as a percentage without the float noise of `0.4 × 100 = 40.00000000000001`.
fn percent(p: f64) -> f64 {
    (p * 100.0 * 1e9).round() / 1e9
}

fn describe_schedule(s: &ScheduleConfig) -> String {
    match *s {
        ScheduleConfig::Constant { lr } => format!("constant {lr:e}"),
        ScheduleConfig::WarmupCosine {
            peak_lr,
            decay_lr,
            warmup_steps,
            decay_steps,
        } => format!(
            "warmup_cosine {peak_lr:e}→{decay_lr:e} (warm-up {warmup_steps}, decay {decay_steps})"
        ),
    }
}

fn describe_objectives(o: &Objectives) -> String {
    let mut s = "L_π0".to_string();
    if o.lambda_cp > 0.0 {
        s += &format!(" + {}·L_cp", o.lambda_cp);
    }
    if o.lambda_ag > 0.0 {
        s += &format!(" + {}·L_ag", o.lambda_ag);
    }
    s
}

/// The plan of a single `--config` run, as one row.
pub fn plan_of_run(cfg: &TrainConfig) -> Vec<PlanRow> {
    vec![PlanRow {
        stage: "run".into(),
        phase: "-".into(),
        start: 0,
        end: cfg.steps,
        batch_size: cfg.batch_size,
        accumulation: cfg.accumulation,
        schedule: cfg.schedule.clone(),
        trainable: trainable_groups(&cfg.trainable),
        objectives: Objectives {
            lambda_cp: 0.0,
            lambda_ag: 0.0,
        },
        crop: CropInput::None,
        milestones: Vec::new(),
    }]
}

/// The plan as a text table, then each curriculum phase's α / `p_drop` milestones, then the
/// total.
pub fn render_plan(rows: &[PlanRow]) -> String {
    let header = [
        "stage",
        "phase",
        "global steps",
        "steps",
        "batch",
        "lr",
        "trainable",
        "objective",
        "crop input",
    ];
    let cells: Vec<[String; 9]> = rows
        .iter()
        .map(|r| {
            let batch = if r.accumulation > 1 {
                format!("{}×{}", r.batch_size, r.accumulation)
            } else {
                r.batch_size.to_string()
            };
            [
                r.stage.clone(),
                r.phase.clone(),
                format!("{}–{}", r.start, r.end),
                (r.end - r.start).to_string(),
                batch,
                describe_schedule(&r.schedule),
                r.trainable.join(" + "),
                describe_objectives(&r.objectives),
                r.crop.describe(),
            ]
        })
        .collect();
    let mut width = header.map(|h| h.chars().count());
    for row in &cells {
        for (w, c) in width.iter_mut().zip(row) {
            *w = (*w).max(c.chars().count());
        }
    }
    let line = |row: &[String]| -> String {
        let mut s = String::new();
        for (i, (c, w)) in row.iter().zip(width).enumerate() {
            s += c;
            if i + 1 < row.len() {
                s += &" ".repeat(w - c.chars().count() + 2);
            }
        }
        s.trim_end().to_string() + "\n"
    };
    let mut out = line(&header.map(String::from));
    for row in &cells {
        out += &line(row);
    }
    for r in rows.iter().filter(|r| !r.milestones.is_empty()) {
        out += &format!(
            "\n{}.{} crop curriculum (eq. crop-curriculum):\n",
            r.stage, r.phase
        );
        out += "  progress  global step  α     p_drop\n";
        for m in &r.milestones {
            out += &format!(
                "  {:<8}  {:<11}  {:<4}  {}\n",
                format!("{} %", percent(m.progress)),
                m.step,
                m.alpha,
                m.p_drop
            );
        }
    }
    let total: u64 = rows.iter().map(|r| r.end - r.start).sum();
    out += &format!("\ntotal: {total} steps in {} phase(s)\n", rows.len());
    out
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
    /// The paper's procedure (Appendix "Training Paradigm", "Optimization Details"): 70K
    /// updates at batch 4, constant rates, AdamW and LoRA rank 32 as the `paper-lora` preset.
    pub fn atvla_paper() -> Self {
        let base = TrainConfig::paper_lora();
        let lora_lang_action = LoraConfig {
            rank: 32,
            alpha: 32.0,
            siglip: false,
            gemma: true,
            expert: true,
        };
        let lora_all = LoraConfig {
            siglip: true,
            ..lora_lang_action.clone()
        };
        let none = TrainableConfig {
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
        let phase = |name: &str, steps, lr, trainable, objectives, crop| Phase {
            name: name.into(),
            steps,
            batch_size: 4,
            accumulation: 1,
            schedule: ScheduleConfig::Constant { lr },
            trainable,
            objectives,
            crop,
        };
        let pi0_only = Objectives {
            lambda_cp: 0.0,
            lambda_ag: 0.0,
        };
        Self {
            seed: 0,
            base_dtype: BaseDtype::Checkpoint,
            recompute: true,
            save_every: 1_000,
            log_every: 10,
            optimizer: base.optimizer,
            // The paper holds out an episode-disjoint subset of the demonstrations for τ's
            // calibration (appendix "Data"); it gives no fraction, we hold out 10 %.
            data: DataConfig {
                calibration_fraction: PAPER_CALIBRATION_FRACTION,
                ..base.data
            },
            // Table 5: 4 registers, a 256-wide crop-position MLP; the box head as wide.
            add: AddModules {
                registers: 4,
                crop_pos_mlp: Some(256),
                box_head: Some(256),
            },
            boxes: None,
            camera: None,
            stages: vec![
                Stage {
                    name: "stage0".into(),
                    phases: vec![
                        // Registers alone first, so they learn to hold global information
                        // before the image features may move.
                        phase(
                            "a",
                            4_000,
                            1e-4,
                            TrainableConfig {
                                registers: true,
                                ..none.clone()
                            },
                            pi0_only,
                            CropInput::None,
                        ),
                        phase(
                            "b",
                            16_000,
                            2e-5,
                            TrainableConfig {
                                registers: true,
                                last_siglip_blocks: 4,
                                ..none.clone()
                            },
                            pi0_only,
                            CropInput::None,
                        ),
                    ],
                },
                Stage {
                    name: "stage1".into(),
                    phases: vec![phase(
                        "a",
                        10_000,
                        1e-4,
                        TrainableConfig {
                            crop_pos_mlp: true,
                            box_head: true,
                            lora: Some(lora_lang_action),
                            ..none.clone()
                        },
                        Objectives {
                            lambda_cp: 0.1,
                            lambda_ag: 0.0,
                        },
                        CropInput::GroundTruth,
                    )],
                },
                Stage {
                    name: "stage2".into(),
                    phases: vec![phase(
                        "a",
                        40_000,
                        1e-4,
                        TrainableConfig {
                            registers: true,
                            projector: true,
                            crop_pos_mlp: true,
                            box_head: true,
                            lora: Some(lora_all),
                            ..none
                        },
                        Objectives {
                            lambda_cp: 0.1,
                            lambda_ag: 1.0,
                        },
                        CropInput::Curriculum(CropCurriculum::paper()),
                    )],
                },
            ],
        }
    }

    /// The paper's structure at toy size for the tiny model (CI): a few steps per phase,
    /// LoRA rank 4, the last SigLIP block (the tiny tower has two), f32 base.
    pub fn atvla_tiny() -> Self {
        let mut c = Self::atvla_paper().for_small_model(16, 4, 8.0);
        c.save_every = 1_000;
        c.log_every = 1;
        let steps = [[3, 3], [3, 0], [10, 0]];
        for (stage, n) in c.stages.iter_mut().zip(steps) {
            for (phase, s) in stage.phases.iter_mut().zip(n) {
                phase.steps = s;
                phase.batch_size = 2;
            }
        }
        c
    }

    /// The paper's structure for the embedded demo's model (`Pi0Config::demo`, trained from
    /// scratch by `atvla demo train` before these stages): every phase at `steps_per_1k` updates
    /// per thousand of the paper's (at least 1), batch 4, LoRA rank 16 (α = r, scale 1 as the
    /// paper's), the last SigLIP block (of 4), an f32 base; the crop-position MLP and box head
    /// 64 wide.
    pub fn atvla_demo(steps_per_1k: f64) -> Self {
        let mut c = Self::atvla_paper().for_small_model(64, 16, 16.0);
        c.save_every = 1_000_000;
        c.log_every = 5;
        for stage in &mut c.stages {
            for phase in &mut stage.phases {
                phase.steps = ((phase.steps as f64 * steps_per_1k / 1000.0).round() as u64).max(1);
            }
        }
        c
    }

    /// The paper's curriculum for a small model: f32 base, two data workers, 4 registers and
    /// the crop-position MLP and box head `width` wide, LoRA rank `rank` with `alpha`, the
    /// last SigLIP block where the paper trains the last four.
    fn for_small_model(mut self, width: usize, rank: usize, alpha: f64) -> Self {
        self.base_dtype = BaseDtype::F32;
        self.data.workers = 2;
        self.data.queue = 4;
        self.add = AddModules {
            registers: 4,
            crop_pos_mlp: Some(width),
            box_head: Some(width),
        };
        for stage in &mut self.stages {
            for phase in &mut stage.phases {
                if phase.trainable.last_siglip_blocks > 0 {
                    phase.trainable.last_siglip_blocks = 1;
                }
                if let Some(l) = &mut phase.trainable.lora {
                    l.rank = rank;
                    l.alpha = alpha;
                }
            }
        }
        self
    }

    /// `self` (an AtVLA curriculum) with what variant `v` lacks taken out, phase by phase, so
    /// that the paper's four variants differ only in what their names say:
    /// - π0 ([`Mode::Pi0`]): no registers, no crop branch (no crops, `λ_ag = λ_cp = 0`, no
    ///   crop-position MLP or box head added or trained);
    /// - registers ([`Mode::Registers`]): the registers kept, the crop branch removed as for
    ///   π0;
    /// - external crop ([`Mode::ExternalCrop`]): no registers; every phase with crops sees the
    ///   ground-truth crop (the box comes from outside the policy, as at inference), no `L_ag`
    ///   (there is no attention to ground) and no box head (`λ_cp = 0`);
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
                        };
                    }
                    Mode::ExternalCrop => {
                        t.box_head = false;
                        if phase.crop.uses_crops() {
                            phase.crop = CropInput::GroundTruth;
                        }
                        phase.objectives = Objectives {
                            lambda_cp: 0.0,
                            lambda_ag: 0.0,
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
        let c = match name_or_path {
            "atvla-paper" => Self::atvla_paper(),
            "atvla-tiny" => Self::atvla_tiny(),
            "atvla-demo" => Self::atvla_demo(DEMO_STEPS_PER_1K),
            "atvla-demo-quick" => Self::atvla_demo(DEMO_QUICK_STEPS_PER_1K),
            path => {
                let p = Path::new(path);
                if !p.is_file() {
                    return bad(format!(
                        "`{path}` is neither a curriculum preset ({}) nor a file",
                        PRESETS.join(", ")
                    ));
                }
                let text = std::fs::read_to_string(p).map_err(|e| TrainError::io(p, e))?;
                serde_json::from_str(&text).map_err(|e| TrainError::file(p, e.to_string()))?
            }
        };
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
        for (name, v) in [("lambda_cp", o.lambda_cp), ("lambda_ag", o.lambda_ag)] {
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

    const P: [f64; 5] = [0.0, 0.4, 0.65, 0.9, 1.0];

    #[test]
    fn alpha_and_p_drop_at_the_papers_milestones() {
        let c = CropCurriculum::paper();
        let alpha: Vec<f64> = P.iter().map(|&p| c.alpha(p)).collect();
        let p_drop: Vec<f64> = P.iter().map(|&p| c.p_drop(p)).collect();
        assert_eq!(alpha, [0.0, 0.0, 0.5, 1.0, 1.0]);
        assert_eq!(p_drop, [0.0, 0.0, 0.15, 0.3, 0.3]);
        assert_eq!(c.milestones(), P);
        // Flat before the ramp and after it, linear inside it.
        assert_eq!(c.alpha(0.2), 0.0);
        assert_eq!(c.alpha(0.95), 1.0);
        assert!((c.alpha(0.5) - 0.2).abs() < 1e-15);
        assert!((c.p_drop(0.8) - 0.24).abs() < 1e-15);
        for i in 1..=1000 {
            let (a, b) = ((i - 1) as f64 / 1000.0, i as f64 / 1000.0);
            assert!(c.alpha(b) >= c.alpha(a) && c.p_drop(b) >= c.p_drop(a));
        }
    }

    #[test]
    fn crop_input_probabilities() {
        assert_eq!(CropInput::None.probabilities(0.5), None);
        assert_eq!(CropInput::GroundTruth.probabilities(0.99), Some((0.0, 0.0)));
        let c = CropInput::Curriculum(CropCurriculum::paper());
        assert_eq!(c.probabilities(0.65), Some((0.5, 0.15)));
        assert!(!CropInput::None.uses_crops() && c.uses_crops());
    }

    #[test]
    fn crop_source_follows_eq_crop_curriculum() {
        use CropSource::*;
        // Dropout comes first, whatever u and validity.
        assert_eq!(crop_source(0.1, 0.0, 1.0, 0.3, true), Dropped);
        assert_eq!(crop_source(0.29, 0.9, 0.0, 0.3, false), Dropped);
        // Not dropped: u < α → rollout if valid, else base-only; u ≥ α → ground truth.
        assert_eq!(crop_source(0.3, 0.2, 0.5, 0.3, true), Rollout);
        assert_eq!(
            crop_source(0.3, 0.2, 0.5, 0.3, false),
            BaseOnlyInvalidRollout
        );
        assert_eq!(crop_source(0.3, 0.5, 0.5, 0.3, true), GroundTruth);
        assert_eq!(crop_source(0.3, 0.5, 0.5, 0.3, false), GroundTruth);
        // Stable-alignment phase (α = p_drop = 0): always ground truth.
        assert_eq!(crop_source(0.0, 0.0, 0.0, 0.0, false), GroundTruth);
        // Inference-alignment phase (α = 1): never ground truth for a non-dropped sample.
        for v in [true, false] {
            assert_ne!(crop_source(0.99, 0.999_999, 1.0, 0.3, v), GroundTruth);
        }
    }

    /// Over N = 200 000 draws each source's count is Binomial(N, q) with q from the analytic
    /// probabilities P(Dropped) = p, P(Rollout) = (1−p)·α·v, P(∅) = (1−p)·α·(1−v),
    /// P(GT) = (1−p)·(1−α) (v: the rollout validity rate). Each count must lie within
    /// 5 standard deviations, 5·√(N·q·(1−q)) ≤ 5·√(200 000 / 4) ≈ 1 118 draws (0.56 % of N); a
    /// correct sampler fails one such check with probability ≈ 6e-7.
    #[test]
    fn sampled_sources_match_the_analytic_probabilities() {
        use CropSource::*;
        const N: u64 = 200_000;
        let settings = [
            (0.0, 0.0, 0.7),
            (0.5, 0.15, 0.7),
            (1.0, 0.3, 0.7),
            (0.3, 0.1, 0.0),
            (0.8, 0.25, 1.0),
            (1.0, 0.3, 0.5),
        ];
        for (i, &(alpha, p_drop, valid_rate)) in settings.iter().enumerate() {
            let mut sampler = CropSampler::new(100 + i as u64);
            let mut validity = StdRng::seed_from_u64(900 + i as u64);
            let mut counts = std::collections::BTreeMap::<CropSource, u64>::new();
            let mut asked = 0u64;
            for _ in 0..N {
                let mut invalid_drawn = false;
                let s = sampler.draw(alpha, p_drop, || {
                    asked += 1;
                    let v = validity.random::<f64>() < valid_rate;
                    invalid_drawn = !v;
                    v
                });
                // An invalid rollout never falls back to ground truth.
                if invalid_drawn {
                    assert_eq!(s, BaseOnlyInvalidRollout);
                }
                assert!(s != GroundTruth || !invalid_drawn);
                *counts.entry(s).or_default() += 1;
            }
            let expected = [
                (Dropped, p_drop),
                (Rollout, (1.0 - p_drop) * alpha * valid_rate),
                (
                    BaseOnlyInvalidRollout,
                    (1.0 - p_drop) * alpha * (1.0 - valid_rate),
                ),
                (GroundTruth, (1.0 - p_drop) * (1.0 - alpha)),
            ];
            let total: f64 = expected.iter().map(|(_, q)| q).sum();
            assert!((total - 1.0).abs() < 1e-12);
            for (src, q) in expected {
                let n = counts.get(&src).copied().unwrap_or(0) as f64;
                let mean = N as f64 * q;
                let bound = 5.0 * (N as f64 * q * (1.0 - q)).sqrt();
                assert!(
                    (n - mean).abs() <= bound,
                    "α {alpha}, p_drop {p_drop}, v {valid_rate}: {src:?} {n} vs {mean} ± {bound}"
                );
                if q == 0.0 {
                    assert_eq!(n, 0.0, "{src:?} impossible at α {alpha}, p_drop {p_drop}");
                }
            }
            // Validity is asked exactly for the samples that would use the rollout.
            let used = counts.get(&Rollout).copied().unwrap_or(0)
                + counts.get(&BaseOnlyInvalidRollout).copied().unwrap_or(0);
            assert_eq!(asked, used);
        }
    }

    #[test]
    fn sampler_is_reproducible_from_its_seed() {
        let draws = |seed| {
            let mut s = CropSampler::new(seed);
            (0..64)
                .map(|i| s.draw(0.5, 0.2, || i % 3 != 0))
                .collect::<Vec<_>>()
        };
        assert_eq!(draws(7), draws(7));
        assert_ne!(draws(7), draws(8));
    }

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
                lambda_ag: 1.0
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
        assert_eq!(c.optimizer, TrainConfig::paper_lora().optimizer);
    }

    #[test]
    fn presets_roundtrip_through_json_and_tiny_keeps_the_structure() {
        for name in PRESETS {
            let c = Curriculum::load(name).unwrap();
            let json = serde_json::to_string_pretty(&c).unwrap();
            let back: Curriculum = serde_json::from_str(&json).unwrap();
            assert_eq!(back, c, "{name}");
        }
        let (paper, tiny) = (Curriculum::atvla_paper(), Curriculum::atvla_tiny());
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
        let paper = Curriculum::atvla_paper();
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
        let mut c = Curriculum::atvla_paper();
        c.stages.truncate(1);
        std::fs::write(&path, serde_json::to_string(&c).unwrap()).unwrap();
        assert_eq!(Curriculum::load(path.to_str().unwrap()).unwrap(), c);
    }

    #[test]
    fn overrides_scale_set_and_revalidate() {
        let mut c = Curriculum::atvla_paper();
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
        let mut c = Curriculum::atvla_paper();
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

        let mut c = Curriculum::atvla_paper();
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
        let c = Curriculum::atvla_paper();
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
    fn run_plan_is_one_row() {
        let cfg = TrainConfig::paper_lora();
        let rows = plan_of_run(&cfg);
        assert_eq!(rows.len(), 1);
        assert_eq!((rows[0].start, rows[0].end), (0, 30_000));
        let text = render_plan(&rows);
        assert!(text.contains("constant 1e-4"), "{text}");
        assert!(text.contains("total: 30000 steps in 1 phase(s)"), "{text}");
    }

    #[test]
    fn variants_differ_only_in_what_their_names_say() {
        let atvla = Curriculum::atvla_demo(DEMO_QUICK_STEPS_PER_1K);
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

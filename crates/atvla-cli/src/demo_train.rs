//! `atvla demo train`: the embedded demo end to end. Expert demonstrations of the tabletop
//! (`atvla-sim`) as a LeRobot dataset with its box sidecar; a small π0 (`Pi0Config::demo`)
//! trained from scratch on them, standing in for the published π0 checkpoint; the paper's four
//! variants post-trained from it by the AtVLA curriculum with what each variant lacks taken
//! out (`Curriculum::variant`); τ calibrated on held-out episodes; the models written to
//! `OUT/models` with a manifest, and the closed-loop report of `atvla demo` on them.
//!
//! Every step is an `atvla` command (`demo_steps`), called in this process with typed arguments
//! (the report through the `atvla_eval::report` library) and written to `OUT/commands.sh`, so
//! the run can be reproduced (or any step redone) by hand. A step whose output is complete
//! is skipped and a training step resumes, so an interrupted `demo train` continues where it
//! stopped.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use atvla::Pi0Config;
use atvla_train::config::{
    AddModules, AtvlaConfig, BaseDtype, DataConfig, OptimizerConfig, ScheduleConfig, TrainConfig,
    TrainableConfig,
};
use atvla_train::curriculum::CropInput;
use atvla_train::curriculum::{DEMO_QUICK_STEPS_PER_1K, DEMO_STEPS_PER_1K};
use atvla_train::Curriculum;
use atvla_types::Mode;
use serde::Serialize;

use atvla_eval::report::{Manifest, ModelEntry};
use atvla_eval::sim::EVAL_SEED_START;

use crate::demo_steps::{self, Steps};

/// Seeds the demonstrations start at; held-out evaluation seeds start at
/// [`atvla_eval::sim::EVAL_SEED_START`], far above.
const DEMO_SEED_START: u64 = 0;

/// The box sidecar `demo record` writes at the dataset root.
const BOXES: &str = "boxes.jsonl";

/// How much data and training a setting uses.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Setting {
    pub name: String,
    /// Expert episodes recorded (failed expert episodes are left out).
    pub demos: u64,
    /// Updates of the from-scratch π0 (every parameter, batch 8).
    pub pretrain_steps: u64,
    /// Weight of the localisation objective in the from-scratch run: `L_cp` on b^gt through
    /// a box head, standing in for the detection pretraining a published π0 inherits from
    /// PaliGemma (0 = π0's objective alone).
    pub pretrain_lambda_cp: f64,
    /// Weight of the attention-grounding objective in the from-scratch run: `L_ag` (eq.
    /// ag-loss) on the base view's b^gt, so the stand-in base attends to the plate as a
    /// published π0 attends to its target (0 = off).
    pub pretrain_lambda_ag: f64,
    /// Curriculum updates per thousand of the paper's (`Curriculum::at_steps_per_1k`).
    pub steps_per_1k: f64,
    /// Multiplies every curriculum phase's rate (the paper's constant rates are a 3 B model's
    /// fine-tuning rates; the demo's new modules start from zero on a model 3 000× smaller).
    pub curriculum_lr_scale: f64,
    /// Held-out closed-loop episodes per row of the report (the same seeds for every row).
    pub eval_episodes: u64,
    /// `λ_ag^c` in every curriculum phase with crops: eq. ag-loss over the crop's patches toward
    /// the button (the sidecar's `detail_box`), so the crop-conditioned variants' attention finds
    /// it, as the base's `L_ag` on b^gt finds the plate. Not in the paper; 0 (the default) =
    /// its recipe, and the setting's JSON then omits it (the committed run's setting).
    #[serde(skip_serializing_if = "is_zero")]
    pub crop_lambda_ag: f64,
}

impl Setting {
    /// The setting whose numbers the README reports.
    pub fn full() -> Self {
        Self {
            name: "full".into(),
            demos: 2_000,
            pretrain_steps: 5_000,
            pretrain_lambda_cp: PRETRAIN_LAMBDA_CP,
            pretrain_lambda_ag: PRETRAIN_LAMBDA_AG,
            steps_per_1k: DEMO_STEPS_PER_1K,
            curriculum_lr_scale: 3.0,
            eval_episodes: 200,
            crop_lambda_ag: CROP_LAMBDA_AG,
        }
    }

    /// `--quick`: everything retrained in about a quarter of an hour on 2 cores.
    pub fn quick() -> Self {
        Self {
            name: "quick".into(),
            demos: 400,
            pretrain_steps: 1_200,
            pretrain_lambda_cp: PRETRAIN_LAMBDA_CP,
            pretrain_lambda_ag: PRETRAIN_LAMBDA_AG,
            steps_per_1k: DEMO_QUICK_STEPS_PER_1K,
            curriculum_lr_scale: 3.0,
            eval_episodes: 100,
            crop_lambda_ag: CROP_LAMBDA_AG,
        }
    }
}

/// Episodes held out of every training run, for the calibration of τ.
const CALIBRATION_FRACTION: f64 = 0.15;
const PRETRAIN_BATCH: usize = 8;
/// Row shards of the from-scratch run's batches computed at once: this π0's products are too
/// small to split across two cores, its rows are not (`docs/bench-train.md`, demo size).
const PRETRAIN_SHARDS: usize = 2;
/// `λ_cp` of the from-scratch run (see [`Setting::pretrain_lambda_cp`]).
const PRETRAIN_LAMBDA_CP: f64 = 1.0;
/// `λ_ag` of the from-scratch run (see [`Setting::pretrain_lambda_ag`]); stage 2's value.
const PRETRAIN_LAMBDA_AG: f64 = 1.0;
/// `λ_ag^c` of the curriculum's crop phases (see [`Setting::crop_lambda_ag`]): off, the paper's
/// recipe; `--crop-lambda-ag 1` turns it on (docs/demo.md measures it).
const CROP_LAMBDA_AG: f64 = 0.0;

fn is_zero(v: &f64) -> bool {
    *v == 0.0
}
/// The box head's width: the curriculum's (the `atvla-demo` preset), so the AtVLA variant
/// continues the head the base was trained with.
const BOX_HEAD_WIDTH: usize = 64;

#[derive(clap::Args, Debug)]
pub struct DemoTrainArgs {
    /// Run directory: data/, base/, pretrain/, variants/VARIANT/, calibration/, models/, report/,
    /// commands.sh.
    #[arg(long, default_value = "demo-run")]
    out: PathBuf,
    /// The quick setting (400 demonstrations, 1 200 from-scratch updates, 8 curriculum updates
    /// per thousand of the paper's, 100 evaluation episodes).
    #[arg(long)]
    quick: bool,
    /// Seeds the model initialisation, data order, noise and crop draws of every run.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Override the setting's demonstrations (the setting is then named `custom`).
    #[arg(long)]
    demos: Option<u64>,
    /// Override the from-scratch π0's updates.
    #[arg(long)]
    pretrain_steps: Option<u64>,
    /// Override the weight of the from-scratch run's localisation objective (`L_cp`; 0 = off).
    #[arg(long)]
    pretrain_lambda_cp: Option<f64>,
    /// Override the weight of the from-scratch run's attention grounding (`L_ag`; 0 = off).
    #[arg(long)]
    pretrain_lambda_ag: Option<f64>,
    /// Override the curriculum's updates per thousand of the paper's.
    #[arg(long)]
    steps_per_1k: Option<f64>,
    /// Override the multiplier of every curriculum phase's rate.
    #[arg(long)]
    curriculum_lr_scale: Option<f64>,
    /// Override the evaluation episodes per variant.
    #[arg(long)]
    eval_episodes: Option<u64>,
    /// Override the weight of the crop-grounding term in the curriculum's crop phases (eq.
    /// ag-loss over the crop's patches toward the button; not in the paper; 0 = off).
    #[arg(long)]
    crop_lambda_ag: Option<f64>,
    /// Frames the report's linear probes read (default: the report's).
    #[arg(long)]
    probe_frames: Option<u64>,
    /// Also copy OUT/models into this directory (e.g. demo/models, what `atvla demo` reads).
    #[arg(long)]
    publish: Option<PathBuf>,
    /// No progress bars (log lines only).
    #[arg(long)]
    no_progress: bool,
}

/// The from-scratch π0 run: every parameter but the vision tower's (LeRobot PI0's
/// `freeze_vision_encoder`; trained, this tower's image tokens collapse onto one shared
/// vector, see docs/demo.md), AdamW with LeRobot PI0's constants, warm-up then cosine from
/// 1e-3 (a from-scratch transformer this small trains at 10× the rates of a fine-tune), π0's
/// objective on the base view plus the localisation terms of [`Setting::pretrain_lambda_ag`]
/// and [`Setting::pretrain_lambda_cp`] on b^gt (no crops).
pub fn pretrain_config(setting: &Setting, seed: u64) -> TrainConfig {
    let steps = setting.pretrain_steps;
    let boxes = setting.pretrain_lambda_cp > 0.0;
    let localise = boxes || setting.pretrain_lambda_ag > 0.0;
    TrainConfig {
        steps,
        batch_size: PRETRAIN_BATCH,
        accumulation: 1,
        shards: PRETRAIN_SHARDS,
        seed,
        base_dtype: BaseDtype::F32,
        round_export: false,
        recompute: false,
        save_every: (steps / 4).max(1),
        log_every: 5,
        trainable: TrainableConfig {
            full: true,
            freeze_vision: true,
            ..TrainableConfig::default()
        },
        optimizer: OptimizerConfig {
            betas: [0.9, 0.95],
            eps: 1e-8,
            weight_decay: 0.01,
            max_grad_norm: Some(1.0),
            lr_scale: Default::default(),
        },
        schedule: ScheduleConfig::WarmupCosine {
            peak_lr: 1e-3,
            decay_lr: 1e-4,
            warmup_steps: (steps / 10).max(1),
            decay_steps: steps,
        },
        data: demo_data(),
        add: AddModules {
            box_head: boxes.then_some(BOX_HEAD_WIDTH),
            ..Default::default()
        },
        atvla: localise.then(|| AtvlaConfig {
            boxes: BOXES.into(),
            camera: None,
            crops: CropInput::None,
            lambda_ag: setting.pretrain_lambda_ag,
            lambda_cp: setting.pretrain_lambda_cp,
            lambda_ag_crop: 0.0,
        }),
    }
}

fn demo_data() -> DataConfig {
    DataConfig {
        embodiment: "tabletop".into(),
        key_map: None,
        prompt_style: "openpi".into(),
        workers: 2,
        queue: 8,
        shuffle: true,
        calibration_fraction: CALIBRATION_FRACTION,
    }
}

/// Mode `v`'s curriculum: `atvla-demo` at the setting's length, the run's seed and held-out
/// fraction (the same episodes as the from-scratch run), ablated to the variant.
pub fn variant_curriculum(setting: &Setting, seed: u64, v: Mode) -> Result<Curriculum> {
    let mut c = Curriculum::preset("atvla-demo")?.at_steps_per_1k(setting.steps_per_1k)?;
    c.seed = seed;
    c.data = demo_data();
    for stage in &mut c.stages {
        for phase in &mut stage.phases {
            if let ScheduleConfig::Constant { lr } = &mut phase.schedule {
                *lr *= setting.curriculum_lr_scale;
            }
            if phase.crop.uses_crops() {
                phase.objectives.lambda_ag_crop = setting.crop_lambda_ag;
            }
        }
    }
    Ok(c.variant(v))
}

/// The exported model of a curriculum run: its last phase's last checkpoint.
fn curriculum_model(run: &Path, c: &Curriculum) -> Result<PathBuf> {
    let stage = c.stages.last().context("empty curriculum")?;
    let phase = stage.phases.last().context("empty stage")?;
    let dir = run.join(&stage.name).join(format!("phase-{}", phase.name));
    last_model(&dir)
}

/// RUN/checkpoints/last/pretrained_model of a finished trainer run.
fn last_model(run: &Path) -> Result<PathBuf> {
    let (dir, _) = atvla_train::state::load_last(run)?
        .with_context(|| format!("{} holds no checkpoint", run.display()))?;
    Ok(dir.join("pretrained_model"))
}

/// Whether trainer run `dir` reached `steps`.
fn finished(dir: &Path, steps: u64) -> bool {
    matches!(atvla_train::state::load_last(dir), Ok(Some((_, st))) if st.step >= steps)
}

fn write_json<T: Serialize>(path: &Path, v: &T) -> Result<()> {
    if let Some(d) = path.parent() {
        std::fs::create_dir_all(d).with_context(|| format!("creating {}", d.display()))?;
    }
    std::fs::write(path, serde_json::to_vec_pretty(v)?)
        .with_context(|| format!("writing {}", path.display()))
}

/// Copies the files of policy directory `from` (an export) into `to`.
fn copy_policy(from: &Path, to: &Path) -> Result<()> {
    std::fs::create_dir_all(to).with_context(|| format!("creating {}", to.display()))?;
    for e in std::fs::read_dir(from).with_context(|| format!("reading {}", from.display()))? {
        let e = e?;
        if e.file_type()?.is_file() {
            std::fs::copy(e.path(), to.join(e.file_name()))
                .with_context(|| format!("copying {}", e.path().display()))?;
        }
    }
    Ok(())
}

/// `metrics.jsonl` and `loss.png` of trainer run `run` into `to` (those that exist).
fn copy_training_logs(run: &Path, to: &Path) -> Result<()> {
    std::fs::create_dir_all(to).with_context(|| format!("creating {}", to.display()))?;
    for f in ["metrics.jsonl", "loss.png"] {
        if run.join(f).is_file() {
            std::fs::copy(run.join(f), to.join(f))
                .with_context(|| format!("copying {}", run.join(f).display()))?;
        }
    }
    Ok(())
}

/// Copies `from` into `to` recursively (created if needed; files there are replaced).
pub(crate) fn copy_dir(from: &Path, to: &Path) -> Result<()> {
    std::fs::create_dir_all(to).with_context(|| format!("creating {}", to.display()))?;
    for e in std::fs::read_dir(from).with_context(|| format!("reading {}", from.display()))? {
        let e = e?;
        let (src, dst) = (e.path(), to.join(e.file_name()));
        if e.file_type()?.is_dir() {
            copy_dir(&src, &dst)?;
        } else {
            std::fs::copy(&src, &dst).with_context(|| format!("copying {}", src.display()))?;
        }
    }
    Ok(())
}

pub fn run(a: DemoTrainArgs) -> Result<()> {
    let setting = setting_of(&a)?;
    let out = std::path::absolute(&a.out).with_context(|| format!("--out {}", a.out.display()))?;
    claim_run_dir(&out, &setting, a.seed)?;
    let mut steps = Steps {
        script: out.join("commands.sh"),
        done: 0,
        total: 4 + Mode::ALL.len() + 1,
    };
    let quiet = a.no_progress;
    let (data, base, pretrain) = (out.join("data"), out.join("base"), out.join("pretrain"));

    // 1. Demonstrations.
    if data.join("seeds.json").is_file() {
        steps.skip("demonstrations", "already recorded");
    } else {
        if data.exists() {
            std::fs::remove_dir_all(&data)
                .with_context(|| format!("removing the partial {}", data.display()))?;
        }
        steps.run(demo_steps::record(&data, setting.demos, DEMO_SEED_START))?;
    }

    // 2. The untrained π0 of the demo's shape.
    if base.join("model.safetensors").is_file() && base.join("tokenizer.json").is_file() {
        steps.skip("initial model", "already written");
    } else {
        steps.run(demo_steps::init(&base, a.seed))?;
        std::fs::write(base.join("tokenizer.json"), atvla_sim::TOKENIZER_JSON)
            .with_context(|| format!("writing {}", base.join("tokenizer.json").display()))?;
    }

    // 3. π0 from scratch: the demo's stand-in for the published checkpoint.
    let pre_cfg = pretrain_config(&setting, a.seed);
    let pre_file = out.join("configs/pretrain.json");
    write_json(&pre_file, &pre_cfg)?;
    if finished(&pretrain, pre_cfg.steps) {
        steps.skip("π0 from scratch", "finished");
    } else {
        let resume = pretrain.join("train_config.json").is_file();
        steps.run(demo_steps::train(&pre_file, &data, &base, &pretrain, resume).quiet(quiet))?;
    }
    let pre_model = last_model(&pretrain)?;

    // 4. The four variants, each post-trained from the same π0.
    let trained = train_variants(&mut steps, &setting, a.seed, &out, &pre_model, quiet)?;

    // 5. τ for the AtVLA model on the held-out episodes (eq. threshold-selection).
    let calib = out.join("calibration");
    let (_, atvla_model, _) = trained
        .iter()
        .find(|(v, ..)| *v == Mode::Atvla)
        .context("the AtVLA variant did not train")?;
    if calib.join("calibration.json").is_file() {
        steps.skip("calibration", "already calibrated");
    } else {
        steps.run(demo_steps::calibrate(atvla_model, &data, &calib, a.seed).quiet(quiet))?;
    }
    let tau = read_tau(&calib.join("calibration.json"))?;

    // 6. The models and their manifest, then the report `atvla demo` writes (a library call).
    let models = out.join("models");
    publish_models(&out, &models, &trained, tau, &setting, &a)?;
    steps.run(demo_steps::report(&models, &out.join("report"), a.probe_frames).quiet(quiet))?;
    if let Some(dst) = &a.publish {
        copy_dir(&models, dst)?;
        eprintln!("published the models to {}", dst.display());
    }
    eprintln!(
        "demo train done ({} setting): report {}",
        setting.name,
        out.join("report/report.md").display()
    );
    Ok(())
}

/// The setting of `a`: `--quick` or the full one, with the overrides (named `custom` then).
fn setting_of(a: &DemoTrainArgs) -> Result<Setting> {
    let mut setting = if a.quick {
        Setting::quick()
    } else {
        Setting::full()
    };
    let custom = [
        a.demos.map(|v| setting.demos = v),
        a.pretrain_steps.map(|v| setting.pretrain_steps = v),
        a.pretrain_lambda_cp.map(|v| setting.pretrain_lambda_cp = v),
        a.pretrain_lambda_ag.map(|v| setting.pretrain_lambda_ag = v),
        a.steps_per_1k.map(|v| setting.steps_per_1k = v),
        a.curriculum_lr_scale
            .map(|v| setting.curriculum_lr_scale = v),
        a.eval_episodes.map(|v| setting.eval_episodes = v),
        a.crop_lambda_ag.map(|v| setting.crop_lambda_ag = v),
    ];
    if custom.iter().any(Option::is_some) {
        setting.name = "custom".into();
    }
    if setting.demos == 0 || setting.pretrain_steps == 0 || setting.eval_episodes == 0 {
        bail!("--demos, --pretrain-steps and --eval-episodes must be at least 1");
    }
    if !(setting.curriculum_lr_scale.is_finite() && setting.curriculum_lr_scale > 0.0) {
        bail!(
            "--curriculum-lr-scale must be a positive number, got {}",
            setting.curriculum_lr_scale
        );
    }
    for (flag, v) in [
        ("--pretrain-lambda-cp", setting.pretrain_lambda_cp),
        ("--pretrain-lambda-ag", setting.pretrain_lambda_ag),
        ("--crop-lambda-ag", setting.crop_lambda_ag),
    ] {
        if !(v.is_finite() && v >= 0.0) {
            bail!("{flag} must be a number ≥ 0, got {v}");
        }
    }
    if !(setting.steps_per_1k.is_finite() && setting.steps_per_1k > 0.0) {
        bail!(
            "--steps-per-1k must be a positive number, got {}",
            setting.steps_per_1k
        );
    }
    Ok(setting)
}

/// Creates the run directory `out`, or checks that the run there is of this setting and seed.
fn claim_run_dir(out: &Path, setting: &Setting, seed: u64) -> Result<()> {
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let setting_file = out.join("setting.json");
    let this = serde_json::json!({"setting": setting, "seed": seed});
    if !setting_file.is_file() {
        return write_json(&setting_file, &this);
    }
    let saved: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(&setting_file)
            .with_context(|| format!("reading {}", setting_file.display()))?,
    )
    .with_context(|| format!("{} is not JSON", setting_file.display()))?;
    if saved != this {
        bail!(
            "{} holds a demo run of another setting or seed ({saved}): choose another --out",
            out.display()
        );
    }
    Ok(())
}

/// Post-trains each variant from `pre_model` (skipping those finished); returns each variant
/// with its exported model and its curriculum's updates.
fn train_variants(
    steps: &mut Steps,
    setting: &Setting,
    seed: u64,
    out: &Path,
    pre_model: &Path,
    quiet: bool,
) -> Result<Vec<(Mode, PathBuf, u64)>> {
    let data = out.join("data");
    let boxes = data.join(BOXES);
    let mut trained = Vec::new();
    for v in Mode::ALL {
        let cur = variant_curriculum(setting, seed, v)?;
        let file = out.join(format!("configs/{}.json", v.name()));
        write_json(&file, &cur)?;
        let run = out.join("variants").join(v.name());
        let what = format!("variant {}", v.name());
        let done = cur.stages.last().and_then(|st| {
            let p = st.phases.last()?;
            let dir = run.join(&st.name).join(format!("phase-{}", p.name));
            Some(finished(&dir, p.steps))
        });
        if done == Some(true) {
            steps.skip(&what, "finished");
        } else {
            let c = demo_steps::CurriculumRun {
                file: &file,
                data: &data,
                boxes: &boxes,
                checkpoint: pre_model,
                run: &run,
            };
            let resume = run.join("curriculum.json").is_file();
            steps.run(demo_steps::curriculum(what, &c, resume).quiet(quiet))?;
        }
        trained.push((v, curriculum_model(&run, &cur)?, cur.total_steps()));
    }
    Ok(trained)
}

/// `OUT/models`: each variant's policy directory, the manifest, every run's curves and the
/// calibration's evidence, with paths relative to `out` (the published copy names no machine
/// path).
fn publish_models(
    out: &Path,
    models: &Path,
    trained: &[(Mode, PathBuf, u64)],
    tau: f64,
    setting: &Setting,
    a: &DemoTrainArgs,
) -> Result<()> {
    let mut entries = Vec::new();
    for (v, model, steps_total) in trained {
        copy_policy(model, &models.join(v.name()))?;
        entries.push(ModelEntry {
            variant: *v,
            dir: v.name().to_string(),
            curriculum_steps: *steps_total,
            tau: (*v == Mode::Atvla).then_some(tau),
        });
    }
    copy_training_logs(&out.join("pretrain"), &models.join("training/pretrain"))?;
    for (v, _, _) in trained {
        let run = out.join("variants").join(v.name());
        let cur = variant_curriculum(setting, a.seed, *v)?;
        for st in &cur.stages {
            for p in &st.phases {
                let phase = format!("{}-phase-{}", st.name, p.name);
                let dir = run.join(&st.name).join(format!("phase-{}", p.name));
                copy_training_logs(&dir, &models.join("training").join(v.name()).join(phase))?;
            }
        }
    }
    let calib = out.join("calibration");
    let cal_dst = models.join("calibration");
    std::fs::create_dir_all(&cal_dst)?;
    if calib.join("u_vs_delta_e.png").is_file() {
        std::fs::copy(
            calib.join("u_vs_delta_e.png"),
            cal_dst.join("u_vs_delta_e.png"),
        )
        .with_context(|| format!("copying {}", calib.display()))?;
    }
    let cal_text = std::fs::read_to_string(calib.join("calibration.json"))
        .with_context(|| format!("reading {}", calib.join("calibration.json").display()))?;
    let prefix = format!("{}/", out.display());
    std::fs::write(
        cal_dst.join("calibration.json"),
        cal_text.replace(&prefix, ""),
    )
    .with_context(|| format!("writing {}", cal_dst.display()))?;
    let manifest = Manifest {
        setting: setting.name.clone(),
        seed: a.seed,
        demos: setting.demos,
        pretrain_steps: setting.pretrain_steps,
        eval_episodes: setting.eval_episodes,
        eval_seed_start: EVAL_SEED_START,
        model: Pi0Config::demo(),
        command: reproduce(a),
        models: entries,
        note: None,
    };
    write_json(&models.join("manifest.json"), &manifest)
}

/// The `atvla demo train` line that reproduces the models of `a`.
fn reproduce(a: &DemoTrainArgs) -> String {
    let mut v = vec!["atvla demo train".to_string()];
    if a.quick {
        v.push("--quick".into());
    }
    v.push(format!("--seed {}", a.seed));
    let opt = |name: &str, x: Option<String>| x.map(|x| format!("--{name} {x}"));
    v.extend(opt("demos", a.demos.map(|x| x.to_string())));
    v.extend(opt(
        "pretrain-steps",
        a.pretrain_steps.map(|x| x.to_string()),
    ));
    v.extend(opt(
        "pretrain-lambda-cp",
        a.pretrain_lambda_cp.map(|x| x.to_string()),
    ));
    v.extend(opt(
        "pretrain-lambda-ag",
        a.pretrain_lambda_ag.map(|x| x.to_string()),
    ));
    v.extend(opt("steps-per-1k", a.steps_per_1k.map(|x| x.to_string())));
    v.extend(opt(
        "curriculum-lr-scale",
        a.curriculum_lr_scale.map(|x| x.to_string()),
    ));
    v.extend(opt("eval-episodes", a.eval_episodes.map(|x| x.to_string())));
    v.extend(opt(
        "crop-lambda-ag",
        a.crop_lambda_ag.map(|x| x.to_string()),
    ));
    v.join(" ")
}

/// τ* from `atvla calibrate`'s calibration.json.
fn read_tau(path: &Path) -> Result<f64> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    let v: serde_json::Value =
        serde_json::from_str(&text).with_context(|| format!("{} is not JSON", path.display()))?;
    v["tau"]
        .as_f64()
        .with_context(|| format!("{} has no numeric `tau`", path.display()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_setting_validates_and_variants_share_the_held_out_split() {
        for setting in [Setting::quick(), Setting::full()] {
            let pre = pretrain_config(&setting, 3);
            pre.validate().unwrap();
            for v in Mode::ALL {
                let c = variant_curriculum(&setting, 3, v).unwrap();
                c.validate().unwrap();
                assert_eq!(c.seed, pre.seed);
                assert_eq!(c.data, pre.data);
                for st in &c.stages {
                    for p in &st.phases {
                        assert_eq!(c.phase_config(p).data, pre.data);
                    }
                }
            }
        }
    }

    /// `--crop-lambda-ag` reaches exactly the phases with crops of the crop-conditioned
    /// variants; off (the default), the setting's JSON is the committed run's.
    #[test]
    fn crop_grounding_reaches_the_crop_phases_only() {
        let mut setting = Setting::full();
        let json = serde_json::to_string(&setting).unwrap();
        assert!(!json.contains("crop_lambda_ag"), "{json}");
        setting.crop_lambda_ag = 1.0;
        assert!(serde_json::to_string(&setting)
            .unwrap()
            .contains("\"crop_lambda_ag\":1.0"));
        let mut with_crops = 0;
        for v in Mode::ALL {
            let c = variant_curriculum(&setting, 0, v).unwrap();
            c.validate().unwrap();
            for p in c.stages.iter().flat_map(|s| &s.phases) {
                let want = if p.crop.uses_crops() { 1.0 } else { 0.0 };
                assert_eq!(p.objectives.lambda_ag_crop, want, "{v:?} {}", p.name);
                with_crops += usize::from(p.crop.uses_crops());
                if matches!(v, Mode::Pi0 | Mode::Registers) {
                    assert!(!p.crop.uses_crops());
                }
            }
        }
        assert!(with_crops >= 2, "the crop variants have crop phases");
    }

    #[test]
    fn the_localisation_objective_adds_the_curriculums_box_head_on_the_base_view() {
        let mut setting = Setting::quick();
        let pre = pretrain_config(&setting, 0);
        let a = pre.atvla.as_ref().expect("λ_cp > 0 by default");
        assert_eq!(a.crops, CropInput::None);
        assert_eq!(
            (a.lambda_ag, a.lambda_cp),
            (PRETRAIN_LAMBDA_AG, PRETRAIN_LAMBDA_CP)
        );
        assert!(pre.trainable.full && pre.trainable.freeze_vision);
        assert_eq!(a.boxes, BOXES);
        assert_eq!(pre.add.box_head, Some(BOX_HEAD_WIDTH));
        assert_eq!((pre.add.registers, pre.add.crop_pos_mlp), (0, None));
        // The AtVLA variant adds a box head of the same width (a different one would not load).
        let atvla = variant_curriculum(&setting, 0, Mode::Atvla).unwrap();
        assert_eq!(atvla.add.box_head, Some(BOX_HEAD_WIDTH));
        setting.pretrain_lambda_cp = 0.0;
        let ag_only = pretrain_config(&setting, 0);
        assert_eq!(ag_only.add.box_head, None);
        assert_eq!(ag_only.atvla.as_ref().map(|a| a.lambda_cp), Some(0.0));
        setting.pretrain_lambda_ag = 0.0;
        let plain = pretrain_config(&setting, 0);
        assert!(plain.atvla.is_none() && plain.add.is_empty());
        plain.validate().unwrap();
    }

    /// `scripts/demo/over-target/tower.sh` trains its towers with copies of the full setting's
    /// `configs/pretrain.json` and of `Pi0Config::demo` with only the tower changed: a copy that
    /// drifted from what `atvla demo train` writes would no longer be "the committed π0's recipe".
    #[test]
    fn the_tower_scripts_configs_are_the_demos_with_only_the_tower_changed() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../scripts/demo/over-target");
        let read = |name: &str| -> serde_json::Value {
            let text = std::fs::read_to_string(dir.join(name)).unwrap();
            serde_json::from_str(&text).unwrap()
        };
        let pre = serde_json::to_value(pretrain_config(&Setting::full(), 0)).unwrap();
        assert_eq!(read("pretrain.json"), pre);
        for (name, changed) in [
            ("tower-wide.json", &["hidden_size", "intermediate_size"][..]),
            ("tower-p14.json", &["patch_size"][..]),
        ] {
            let file = read(name);
            let cfg: Pi0Config = serde_json::from_value(file.clone()).unwrap();
            cfg.validate().unwrap();
            let (mut want, mut got) = (serde_json::to_value(Pi0Config::demo()).unwrap(), file);
            for key in changed {
                assert_ne!(got["vision"][key], want["vision"][key], "{name}: {key}");
                got["vision"][key] = serde_json::Value::Null;
                want["vision"][key] = serde_json::Value::Null;
            }
            assert_eq!(
                got, want,
                "{name} differs from Pi0Config::demo beyond {changed:?}"
            );
        }
    }
}

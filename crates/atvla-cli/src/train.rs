//! `atvla train`: fine-tune a π0 checkpoint on a LeRobot dataset for π0's flow-matching
//! objective (`atvla-train`), with a progress bar, `metrics.jsonl`, `loss.png` and resumable
//! checkpoints in LeRobot's layout; or run (or print) AtVLA's staged curriculum
//! (`atvla_train::curriculum`), one such run per phase.

use std::path::{Path, PathBuf};
use std::str::FromStr;

use anyhow::{bail, Context, Result};
use atvla_train::curriculum::{plan_of_run, render_plan, Overrides};
use atvla_train::{Curriculum, TrainConfig, Trainer, TrainerPaths};
use candle_core::Device;
use indicatif::{ProgressBar, ProgressStyle};

use crate::device::DeviceArg;

/// Fine-tune a π0 checkpoint on a LeRobot dataset (LoRA and/or named parameter groups over a
/// frozen base). Writes OUT/train_config.json, OUT/metrics.jsonl, OUT/loss.png and
/// OUT/checkpoints/NNNNNN/{pretrained_model,training_state} (LeRobot's layout; `last` points at
/// the newest). `pretrained_model` is servable as is: `atvla serve --checkpoint …/pretrained_model`.
/// With --curriculum, each phase is such a run in OUT/STAGE/phase-PHASE/, started from the
/// previous phase's exported model; --print-schedule shows the whole plan.
/// `Default` is what clap gives a line without flags (a test in `demo_steps` checks the
/// fields the demo sets; every other field is `None`, `false` or empty, and the device CPU).
#[derive(clap::Args, Debug, Default)]
pub struct TrainArgs {
    /// A preset (lerobot-pi0-lora, paper-lora) or a JSON file (schema: `atvla_train::config`).
    /// With --resume it defaults to the run's own OUT/train_config.json.
    #[arg(long, required_unless_present_any = ["resume", "curriculum"], conflicts_with = "curriculum")]
    pub(crate) config: Option<String>,
    /// AtVLA's staged post-training: a preset (atvla-paper, atvla-tiny, atvla-demo,
    /// atvla-demo-quick) or a JSON file (schema: `atvla_train::curriculum`).
    #[arg(long)]
    pub(crate) curriculum: Option<String>,
    /// Print the plan (each phase's global steps, batch, rate, trainable groups, objective and
    /// crop input; α and p_drop along a crop curriculum) and exit. Needs no --dataset,
    /// --checkpoint or --out.
    #[arg(long)]
    pub(crate) print_schedule: bool,
    /// With --curriculum: the stage to run or print, by position (0, 1, 2) or name, or `all`
    /// (the default).
    #[arg(long, requires = "curriculum")]
    pub(crate) stage: Option<StageArg>,
    /// LeRobot dataset root (codebase v3.0 or v2.1).
    #[arg(long, required_unless_present = "print_schedule")]
    pub(crate) dataset: Option<PathBuf>,
    /// Base policy directory: model.safetensors + config.json (LeRobot) or atvla.json.
    #[arg(long, required_unless_present = "print_schedule")]
    pub(crate) checkpoint: Option<PathBuf>,
    /// Run directory.
    #[arg(long, required_unless_present = "print_schedule")]
    pub(crate) out: Option<PathBuf>,
    /// Continue the run in OUT from its last checkpoint (bit for bit as if never stopped); with
    /// --curriculum, finished phases are kept and the first unfinished one continues.
    #[arg(long)]
    pub(crate) resume: bool,
    /// Override the config's total steps.
    #[arg(long, conflicts_with = "curriculum")]
    pub(crate) steps: Option<u64>,
    /// Override the batch size (of every phase, with --curriculum).
    #[arg(long)]
    pub(crate) batch_size: Option<usize>,
    /// Override the checkpoint interval.
    #[arg(long)]
    pub(crate) save_every: Option<u64>,
    /// Override the seed.
    #[arg(long)]
    pub(crate) seed: Option<u64>,
    /// With --curriculum: multiply every phase's steps (rounded, at least 1).
    #[arg(long, requires = "curriculum")]
    pub(crate) step_scale: Option<f64>,
    /// With --curriculum: one phase's steps as ID=N, ID being `stage.phase` (e.g. stage0.b) or
    /// a one-phase stage's name. Repeatable.
    #[arg(long, requires = "curriculum", value_parser = parse_assignment::<u64>)]
    pub(crate) phase_steps: Vec<(String, u64)>,
    /// With --curriculum: multiply every phase's learning rate.
    #[arg(long, requires = "curriculum")]
    pub(crate) lr_scale: Option<f64>,
    /// With --curriculum: one phase's learning rate as ID=LR (e.g. stage2=5e-5). Repeatable.
    #[arg(long, requires = "curriculum", value_parser = parse_assignment::<f64>)]
    pub(crate) phase_lr: Vec<(String, f64)>,
    /// With --curriculum: λ_cp of the phases that use L_cp (0: the appendix's eq. joint-loss,
    /// box head frozen).
    #[arg(long, requires = "curriculum")]
    pub(crate) lambda_cp: Option<f64>,
    /// With --curriculum: one phase's λ_cp as ID=V, after --lambda-cp (0 drops L_cp there and
    /// freezes its box head; `stage1=0` is the appendix's stage 1, L_align = L_π0). Repeatable.
    #[arg(long, requires = "curriculum", value_parser = parse_assignment::<f64>)]
    pub(crate) phase_lambda_cp: Vec<(String, f64)>,
    /// With --curriculum: λ_ag of the phases that use L_ag.
    #[arg(long, requires = "curriculum")]
    pub(crate) lambda_ag: Option<f64>,
    /// With --curriculum: the dataset's box sidecar (JSON Lines, `atvla_dataset::boxes`), read
    /// by the phases with crops, L_ag or L_cp.
    #[arg(long, requires = "curriculum")]
    pub(crate) boxes: Option<PathBuf>,
    /// Override the data's embodiment (a preset such as libero or tabletop, or a JSON spec):
    /// how the dataset's state and actions map into model space.
    #[arg(long)]
    pub(crate) embodiment: Option<String>,
    /// tokenizer.json (default: CHECKPOINT/tokenizer.json).
    #[arg(long)]
    pub(crate) tokenizer: Option<PathBuf>,
    /// openpi norm_stats.json (default: the embodiment's, CHECKPOINT's, else computed over the
    /// training episodes; the one used is written beside every exported model).
    #[arg(long)]
    pub(crate) norm_stats: Option<PathBuf>,
    /// Where training runs (CUDA needs a build with `--features cuda`).
    #[arg(long, default_value = "cpu")]
    pub(crate) device: DeviceArg,
    /// No progress bar (log lines only).
    #[arg(long)]
    pub(crate) no_progress: bool,
}

/// `--stage`: a stage by position or name, or all of them.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum StageArg {
    All,
    Index(usize),
    Name(String),
}

impl FromStr for StageArg {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let s = s.trim();
        if s.is_empty() {
            return Err("empty stage (expected 0, 1, 2, …, a stage name, or all)".into());
        }
        Ok(match s {
            "all" => StageArg::All,
            _ => match s.parse() {
                Ok(i) => StageArg::Index(i),
                Err(_) => StageArg::Name(s.to_string()),
            },
        })
    }
}

impl StageArg {
    /// The positions of the stages this selects in `c`.
    fn select(&self, c: &Curriculum) -> Result<Vec<usize>> {
        let names = || {
            c.stages
                .iter()
                .enumerate()
                .map(|(i, s)| format!("{i} ({})", s.name))
                .collect::<Vec<_>>()
                .join(", ")
        };
        match self {
            StageArg::All => Ok((0..c.stages.len()).collect()),
            StageArg::Index(i) if *i < c.stages.len() => Ok(vec![*i]),
            StageArg::Name(n) => match c.stages.iter().position(|s| &s.name == n) {
                Some(i) => Ok(vec![i]),
                None => bail!("--stage {n}: no such stage (stages: {}, all)", names()),
            },
            StageArg::Index(i) => bail!("--stage {i}: no such stage (stages: {}, all)", names()),
        }
    }
}

/// `ID=VALUE`.
fn parse_assignment<T: FromStr>(s: &str) -> Result<(String, T), String>
where
    T::Err: std::fmt::Display,
{
    let (id, v) = s
        .split_once('=')
        .ok_or_else(|| format!("expected ID=VALUE, got `{s}`"))?;
    let v = v
        .trim()
        .parse()
        .map_err(|e| format!("`{v}` in `{s}`: {e}"))?;
    Ok((id.trim().to_string(), v))
}

/// The paths a run needs (clap requires them unless --print-schedule).
fn run_paths(a: &TrainArgs) -> Result<(PathBuf, PathBuf, PathBuf)> {
    let need = |p: &Option<PathBuf>, flag: &str| {
        p.clone().with_context(|| {
            format!("{flag} is required to train (only --print-schedule runs without it)")
        })
    };
    Ok((
        need(&a.dataset, "--dataset")?,
        need(&a.checkpoint, "--checkpoint")?,
        need(&a.out, "--out")?,
    ))
}

pub fn run(a: TrainArgs) -> Result<()> {
    if let Some(name) = a.curriculum.clone() {
        return run_curriculum(a, &name);
    }
    let mut cfg = match (&a.config, &a.out) {
        (Some(c), _) => TrainConfig::load(c)?,
        (None, None) => bail!("--resume without --config reads OUT/train_config.json: pass --out"),
        (None, Some(out)) => {
            let saved = out.join("train_config.json");
            if !saved.is_file() {
                bail!(
                    "{} holds no run to resume (no train_config.json): start one with --config",
                    out.display()
                );
            }
            TrainConfig::load(&saved.display().to_string())
                .with_context(|| format!("--resume without --config reads {}", saved.display()))?
        }
    };
    if let Some(s) = a.steps {
        cfg.steps = s;
    }
    if let Some(b) = a.batch_size {
        cfg.batch_size = b;
    }
    if let Some(s) = a.save_every {
        cfg.save_every = s;
    }
    if let Some(s) = a.seed {
        cfg.seed = s;
    }
    if let Some(e) = &a.embodiment {
        cfg.data.embodiment = e.clone();
    }
    if a.print_schedule {
        cfg.validate()?;
        print!("{}", render_plan(&plan_of_run(&cfg)));
        return Ok(());
    }
    let (dataset, checkpoint, out) = run_paths(&a)?;
    let device = a.device.open()?;
    let paths = TrainerPaths {
        dataset,
        checkpoint,
        out,
        tokenizer: a.tokenizer.clone(),
        norm_stats: a.norm_stats.clone(),
    };
    train_one(cfg, paths, a.resume, device, a.no_progress, "")?;
    Ok(())
}

fn run_curriculum(a: TrainArgs, name: &str) -> Result<()> {
    let mut cur = Curriculum::load(name)?;
    if let Some(e) = &a.embodiment {
        cur.data.embodiment = e.clone();
    }
    cur.apply_overrides(&Overrides {
        step_scale: a.step_scale,
        phase_steps: a.phase_steps.clone(),
        batch_size: a.batch_size,
        lr_scale: a.lr_scale,
        phase_lr: a.phase_lr.clone(),
        lambda_cp: a.lambda_cp,
        lambda_ag: a.lambda_ag,
        phase_lambda_cp: a.phase_lambda_cp.clone(),
        seed: a.seed,
        save_every: a.save_every,
    })
    .with_context(|| format!("--curriculum {name}"))?;
    let selected = a.stage.clone().unwrap_or(StageArg::All).select(&cur)?;
    if a.print_schedule {
        let names: Vec<&str> = selected
            .iter()
            .map(|&i| cur.stages[i].name.as_str())
            .collect();
        let rows: Vec<_> = cur
            .plan()
            .into_iter()
            .filter(|r| names.contains(&r.stage.as_str()))
            .collect();
        print!("{}", render_plan(&rows));
        return Ok(());
    }
    if let Some(b) = &a.boxes {
        cur.boxes = Some(
            std::path::absolute(b)
                .with_context(|| format!("--boxes {}", b.display()))?
                .display()
                .to_string(),
        );
    }
    // Refuse before any work, so no stage runs half a plan.
    for &i in &selected {
        let stage = &cur.stages[i];
        if cur.boxes.is_none() && stage.phases.iter().any(|p| p.needs_regions()) {
            bail!(
                "{} reads the task-relevant boxes (crops, L_ag, L_cp): pass --boxes FILE (the box \
                 sidecar, format `atvla_dataset::boxes`)",
                stage.name
            );
        }
    }
    let (dataset, checkpoint, out) = run_paths(&a)?;
    record_curriculum(&out, &cur)?;
    let device = a.device.open()?;
    let mut base = checkpoint;
    for &i in &selected {
        let stage = &cur.stages[i];
        for phase in &stage.phases {
            let id = Curriculum::phase_id(stage, phase);
            let dir = out.join(&stage.name).join(format!("phase-{}", phase.name));
            let resume = a.resume && dir.join("train_config.json").is_file();
            let paths = TrainerPaths {
                dataset: dataset.clone(),
                checkpoint: base.clone(),
                out: dir.clone(),
                tokenizer: a.tokenizer.clone(),
                norm_stats: a.norm_stats.clone(),
            };
            eprintln!("{id}: from {}", base.display());
            let cfg = cur.phase_config(phase);
            base = train_one(cfg, paths, resume, device.clone(), a.no_progress, &id)
                .with_context(|| format!("curriculum phase {id} (out: {})", dir.display()))?
                .join("pretrained_model");
        }
    }
    eprintln!("curriculum done: model {}", base.display());
    Ok(())
}

/// OUT/curriculum.json: the resolved curriculum (after overrides), so later invocations on the
/// same OUT (another --stage, --resume) cannot mix two plans.
fn record_curriculum(out: &Path, cur: &Curriculum) -> Result<()> {
    let path = out.join("curriculum.json");
    let now = serde_json::to_value(cur)?;
    if path.is_file() {
        let text = std::fs::read_to_string(&path)
            .with_context(|| format!("reading {}", path.display()))?;
        let saved: serde_json::Value = serde_json::from_str(&text)
            .with_context(|| format!("{} is not JSON", path.display()))?;
        if saved != now {
            bail!(
                "{} holds a run of another curriculum (or other overrides): choose another --out",
                out.display()
            );
        }
        return Ok(());
    }
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    std::fs::write(&path, serde_json::to_vec_pretty(&now)?)
        .with_context(|| format!("writing {}", path.display()))?;
    Ok(())
}

/// One trainer run to its configured step; returns its last checkpoint directory.
/// A bar over the run's `steps`, at `at` (a resumed run), hidden with `--no-progress`.
fn step_bar(steps: u64, at: u64, prefix: &str, hidden: bool) -> ProgressBar {
    let bar = if hidden {
        ProgressBar::hidden()
    } else {
        ProgressBar::new(steps)
    };
    bar.set_style(
        ProgressStyle::with_template(
            "{prefix}{bar:30} {pos}/{len} steps  {per_sec}  ETA {eta}  {msg}",
        )
        .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    bar.set_prefix(prefix.to_string());
    bar.set_position(at);
    bar.reset_eta();
    bar
}

fn train_one(
    cfg: TrainConfig,
    paths: TrainerPaths,
    resume: bool,
    device: Device,
    no_progress: bool,
    label: &str,
) -> Result<PathBuf> {
    let out = paths.out.clone();
    let mut trainer = Trainer::new(cfg, paths, resume, device)
        .with_context(|| format!("atvla train (out: {})", out.display()))?;
    let (trainable, total) = trainer.parameter_counts();
    tracing::info!(
        trainable,
        total,
        epoch_samples = trainer.epoch_len(),
        norm_stats = %trainer.norm_stats_from,
        start_step = trainer.step(),
        "training"
    );
    let prefix = if label.is_empty() {
        String::new()
    } else {
        format!("{label}: ")
    };
    eprintln!(
        "{prefix}training {trainable} of {total} parameters ({:.3} %), {} samples per epoch, norm stats: {}",
        100.0 * trainable as f64 / total.max(1) as f64,
        trainer.epoch_len(),
        trainer.norm_stats_from
    );
    let bar = step_bar(trainer.cfg.steps, trainer.step(), &prefix, no_progress);
    trainer.run(&mut |p| {
        bar.set_position(p.record.step);
        bar.set_message(format!(
            "loss {:.4}  |g| {:.3}  lr {:.2e}  {:.2} samples/s",
            p.record.loss, p.record.grad_norm, p.record.lr, p.record.samples_per_s
        ));
        if no_progress {
            tracing::info!(
                phase = label,
                step = p.record.step,
                loss = p.record.loss,
                grad_norm = p.record.grad_norm,
                lr = p.record.lr,
                "step"
            );
        }
        if let Some(dir) = &p.saved {
            bar.println(format!(
                "{prefix}step {}: checkpoint {}",
                p.record.step,
                dir.display()
            ));
        }
    })?;
    bar.finish();
    let last = atvla_train::state::load_last(&out)?
        .map(|(dir, _)| dir)
        .with_context(|| format!("{} has no checkpoint after its run", out.display()))?;
    eprintln!(
        "{prefix}done: {} steps; metrics {}, curves {}, model {}",
        trainer.step(),
        out.join("metrics.jsonl").display(),
        out.join("loss.png").display(),
        last.join("pretrained_model").display()
    );
    Ok(last)
}

//! `atvla train`: fine-tune a π0 checkpoint on a LeRobot dataset for π0's flow-matching
//! objective (`atvla-train`), with a progress bar, `metrics.jsonl`, `loss.png` and resumable
//! checkpoints in LeRobot's layout.

use std::path::PathBuf;

use anyhow::{Context, Result};
use atvla_train::{TrainConfig, Trainer, TrainerPaths};
use indicatif::{ProgressBar, ProgressStyle};

use crate::device::DeviceArg;

/// Fine-tune a π0 checkpoint on a LeRobot dataset (LoRA and/or named parameter groups over a
/// frozen base). Writes OUT/train_config.json, OUT/metrics.jsonl, OUT/loss.png and
/// OUT/checkpoints/NNNNNN/{pretrained_model,training_state} (LeRobot's layout; `last` points at
/// the newest). `pretrained_model` is servable as is: `atvla serve --checkpoint …/pretrained_model`.
#[derive(clap::Args, Debug)]
pub struct TrainArgs {
    /// A preset (lerobot-pi0-lora, paper-lora) or a JSON file (schema: `atvla_train::config`).
    /// With --resume it defaults to the run's own OUT/train_config.json.
    #[arg(long, required_unless_present = "resume")]
    config: Option<String>,
    /// LeRobot dataset root (codebase v3.0 or v2.1).
    #[arg(long)]
    dataset: PathBuf,
    /// Base policy directory: model.safetensors + config.json (LeRobot) or atvla.json.
    #[arg(long)]
    checkpoint: PathBuf,
    /// Run directory.
    #[arg(long)]
    out: PathBuf,
    /// Continue the run in OUT from its last checkpoint (bit for bit as if never stopped).
    #[arg(long)]
    resume: bool,
    /// Override the config's total steps.
    #[arg(long)]
    steps: Option<u64>,
    /// Override the config's batch size.
    #[arg(long)]
    batch_size: Option<usize>,
    /// Override the config's checkpoint interval.
    #[arg(long)]
    save_every: Option<u64>,
    /// Override the config's seed.
    #[arg(long)]
    seed: Option<u64>,
    /// tokenizer.json (default: CHECKPOINT/tokenizer.json).
    #[arg(long)]
    tokenizer: Option<PathBuf>,
    /// openpi norm_stats.json (default: the embodiment's, CHECKPOINT's, else computed over the
    /// training episodes; the one used is written beside every exported model).
    #[arg(long)]
    norm_stats: Option<PathBuf>,
    /// Where training runs (CUDA needs a build with `--features cuda`).
    #[arg(long, default_value = "cpu")]
    device: DeviceArg,
    /// No progress bar (log lines only).
    #[arg(long)]
    no_progress: bool,
}

pub fn run(a: TrainArgs) -> Result<()> {
    let saved = a.out.join("train_config.json");
    let mut cfg = match &a.config {
        Some(c) => TrainConfig::load(c)?,
        None if !saved.is_file() => anyhow::bail!(
            "{} holds no run to resume (no train_config.json): start one with --config",
            a.out.display()
        ),
        None => TrainConfig::load(&saved.display().to_string())
            .with_context(|| format!("--resume without --config reads {}", saved.display()))?,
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
    let device = a.device.open()?;
    let paths = TrainerPaths {
        dataset: a.dataset,
        checkpoint: a.checkpoint,
        out: a.out.clone(),
        tokenizer: a.tokenizer,
        norm_stats: a.norm_stats,
    };
    let mut trainer = Trainer::new(cfg, paths, a.resume, device)
        .with_context(|| format!("atvla train (out: {})", a.out.display()))?;
    let (trainable, total) = trainer.parameter_counts();
    tracing::info!(
        trainable,
        total,
        epoch_samples = trainer.epoch_len(),
        norm_stats = %trainer.norm_stats_from,
        start_step = trainer.step(),
        "training"
    );
    eprintln!(
        "training {trainable} of {total} parameters ({:.3} %), {} samples per epoch, norm stats: {}",
        100.0 * trainable as f64 / total.max(1) as f64,
        trainer.epoch_len(),
        trainer.norm_stats_from
    );
    let total_steps = trainer.cfg.steps;
    let bar = if a.no_progress {
        ProgressBar::hidden()
    } else {
        ProgressBar::new(total_steps)
    };
    bar.set_style(
        ProgressStyle::with_template("{bar:30} {pos}/{len} steps  {per_sec}  ETA {eta}  {msg}")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    bar.set_position(trainer.step());
    bar.reset_eta();
    trainer.run(&mut |p| {
        bar.set_position(p.record.step);
        bar.set_message(format!(
            "loss {:.4}  |g| {:.3}  lr {:.2e}  {:.2} samples/s",
            p.record.loss, p.record.grad_norm, p.record.lr, p.record.samples_per_s
        ));
        if a.no_progress {
            tracing::info!(
                step = p.record.step,
                loss = p.record.loss,
                grad_norm = p.record.grad_norm,
                lr = p.record.lr,
                "step"
            );
        }
        if let Some(dir) = &p.saved {
            bar.println(format!(
                "step {}: checkpoint {}",
                p.record.step,
                dir.display()
            ));
        }
    })?;
    bar.finish();
    eprintln!(
        "done: {} steps; metrics {}, curves {}, model {}",
        trainer.step(),
        a.out.join("metrics.jsonl").display(),
        a.out.join("loss.png").display(),
        a.out.join("checkpoints/last/pretrained_model").display()
    );
    Ok(())
}

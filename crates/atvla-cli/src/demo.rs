//! `atvla demo record` and `atvla eval sim`: the embedded tabletop task (`atvla-sim`) as a
//! LeRobot dataset of expert demonstrations with their box sidecar, and the closed-loop
//! evaluation of a checkpoint on it (`atvla-demo`) through the path `atvla serve` runs.

use std::io::Write;
use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use atvla::policy::atvla::AtvlaPolicy;
use atvla_eval::{evaluate, CropSource, Episode, LoopConfig, PolicyController, Summary};
use atvla_sim::{record_demos, RecordConfig};
use atvla_types::Mode;
use indicatif::{ProgressBar, ProgressStyle};

use crate::policy_load::{self, PolicyArgs};

/// Without a subcommand: the closed-loop report of the committed demo models (the README's
/// first command).
#[derive(clap::Args, Debug)]
#[command(args_conflicts_with_subcommands = true)]
pub struct DemoArgs {
    #[command(subcommand)]
    cmd: Option<DemoCmd>,
    #[command(flatten)]
    report: crate::demo_report::ReportArgs,
}

#[derive(clap::Subcommand, Debug)]
enum DemoCmd {
    /// The report (the same as no subcommand): every row on the same held-out seeds, the
    /// paired tests, the pictures and the probes.
    Report(crate::demo_report::ReportArgs),
    /// Record the scripted expert on seeds START..START+EPISODES into a new LeRobot v3.0 dataset
    /// (OUT), with OUT/boxes.jsonl (b_gt of every frame) and OUT/seeds.json. Failed expert
    /// episodes are left out.
    Record {
        #[arg(long)]
        out: PathBuf,
        #[arg(long, default_value_t = 100)]
        episodes: u64,
        #[arg(long, default_value_t = 0)]
        seed_start: u64,
    },
    /// `atvla eval sim` (this spelling is deprecated).
    #[command(hide = true)]
    Eval(EvalArgs),
    /// Everything the committed demo models came from: record demonstrations, train a small π0
    /// from scratch, post-train the paper's four variants (π0, + registers, π0 + cropping at an
    /// external box, AtVLA) by the curriculum, calibrate τ, evaluate and write the report.
    /// Interrupted runs continue where they stopped.
    Train(crate::demo_train::DemoTrainArgs),
    /// The report's linear probes alone: what the vision tokens of each model hold of the red
    /// plate's position and of the button's offset, in the 224 base view and in b^gt's crop
    /// re-encoded at 224 (with the crop's pixels as the reference). Prints the table.
    Probe {
        /// The models' directory (manifest.json + one policy directory per variant).
        #[arg(long, default_value = "demo/models")]
        models: PathBuf,
        /// Frames, one per seed from the first (which one: `--frame`); 70 % fit, 30 % scored.
        /// The report's `--probe-frames`; `--episodes` is the old spelling.
        #[arg(long, alias = "episodes", default_value_t = crate::demo_report::PROBE_FRAMES)]
        frames: u64,
        /// First seed (default: the manifest's first held-out seed).
        #[arg(long)]
        seed_start: Option<u64>,
        /// Which frame of each seed.
        #[arg(long, value_enum, default_value_t = crate::demo_report::ProbeFrame::Decisive)]
        frame: crate::demo_report::ProbeFrame,
    },
}

/// Where a fired call's crop comes from (`atvla_eval::CropSource`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub(crate) enum CropArg {
    /// The policy's own (rollout → window search in mode atvla); the oracle box in mode
    /// external-crop.
    Policy,
    /// The frame's ground-truth box b^gt, padded as in training (an oracle detector).
    Oracle,
    /// That window moved onto a grey distractor plate.
    Distractor,
}

#[derive(clap::Args, Debug, Clone)]
pub(crate) struct EvalArgs {
    /// The policy (default embodiment: tabletop).
    #[command(flatten)]
    pub policy: PolicyArgs,
    #[arg(long)]
    pub out: PathBuf,
    #[arg(long, default_value_t = 20)]
    pub episodes: u64,
    /// First held-out seed.
    #[arg(long, default_value_t = 100_000)]
    pub seed_start: u64,
    /// pi0 / registers: one chunk. atvla: K chunks, their mean executed unless the gate fires
    /// (at the policy's calibrated τ, or --tau; --force-refine always; --no-refine never: "mean
    /// of K"). external-crop: every call refined at the crop of --crop (default the oracle box,
    /// a box that is not the policy's attention).
    #[arg(long, value_parser = crate::mode_arg::ALL_MODES, default_value_t = Mode::Atvla)]
    pub mode: Mode,
    /// Where a fired call's crop comes from; oracle or distractor replace the policy's window
    /// (the gate still decides when, in mode atvla).
    #[arg(long, value_enum, default_value_t = CropArg::Policy)]
    pub crop: CropArg,
    /// Fire with this probability on every call, whatever U_t (the random gate at a given
    /// trigger rate; draws seeded per episode). Mode atvla only.
    #[arg(long, conflicts_with_all = ["tau", "force_refine", "no_refine"])]
    pub random_gate: Option<f64>,
    /// No filmstrips.
    #[arg(long)]
    pub no_filmstrips: bool,
    /// Filmstrips of the first N episodes only.
    #[arg(long)]
    pub max_filmstrips: Option<usize>,
    /// No progress bar.
    #[arg(long)]
    pub no_progress: bool,
    /// Log where each setting came from (off for the report's rows, which state their own).
    #[arg(skip = true)]
    pub log_provenance: bool,
}

impl EvalArgs {
    /// `mode` on `checkpoint`, every other flag at its default.
    pub(crate) fn new(checkpoint: PathBuf, out: PathBuf, mode: Mode) -> Self {
        Self {
            policy: PolicyArgs::new(checkpoint),
            out,
            episodes: 20,
            seed_start: 100_000,
            mode,
            crop: CropArg::Policy,
            random_gate: None,
            no_filmstrips: false,
            max_filmstrips: None,
            no_progress: false,
            log_provenance: true,
        }
    }
}

impl EvalArgs {
    /// The τ / refine overrides.
    pub(crate) fn knobs_mut(&mut self) -> &mut crate::knobs::KnobArgs {
        &mut self.policy.knobs
    }
}

pub fn run(a: DemoArgs) -> Result<()> {
    match a.cmd {
        None => crate::demo_report::run(a.report),
        Some(DemoCmd::Report(r)) => crate::demo_report::run(r),
        Some(DemoCmd::Train(t)) => crate::demo_train::run(t),
        Some(DemoCmd::Record {
            out,
            episodes,
            seed_start,
        }) => {
            if episodes == 0 {
                bail!("--episodes must be at least 1");
            }
            let seeds: Vec<u64> = (seed_start..seed_start + episodes).collect();
            let s = record_demos(&out, &seeds, &RecordConfig::default())
                .with_context(|| format!("recording into {}", out.display()))?;
            println!(
                "{} episodes ({} frames) in {}; boxes {}; the expert failed {} seed(s): {:?}",
                s.episode_seeds.len(),
                s.frames,
                s.root.display(),
                s.boxes.display(),
                s.failed_seeds.len(),
                s.failed_seeds
            );
            Ok(())
        }
        Some(DemoCmd::Probe {
            models,
            frames,
            seed_start,
            frame,
        }) => crate::demo_report::print_probes(&models, frames, seed_start, frame),
        Some(DemoCmd::Eval(e)) => {
            crate::deprecated("demo eval", "eval sim");
            run_eval(e)
        }
    }
}

/// `atvla eval sim`: one closed-loop evaluation, its table on stdout.
pub(crate) fn run_eval(e: EvalArgs) -> Result<()> {
    let (_, summary) = eval(&e)?;
    print!("{}", table(&summary, e.mode));
    println!("wrote {}", e.out.display());
    Ok(())
}

/// `atvla eval sim`: the episodes and their summary, written to OUT.
pub(crate) fn eval(a: &EvalArgs) -> Result<(Vec<Episode>, Summary)> {
    if a.episodes == 0 {
        bail!("--episodes must be at least 1");
    }
    if let Some(p) = a.random_gate {
        if !(0.0..=1.0).contains(&p) {
            bail!("--random-gate is a probability in [0, 1], got {p}");
        }
        if a.mode != Mode::Atvla {
            bail!("--random-gate needs --mode atvla (the other modes have no gate)");
        }
    }
    if a.crop != CropArg::Policy && !matches!(a.mode, Mode::Atvla | Mode::ExternalCrop) {
        bail!("--crop {:?} needs --mode atvla or external-crop", a.crop);
    }
    let opened = policy_load::open(&a.policy, "tabletop")?;
    if a.log_provenance {
        opened.log();
    }
    let (model, tok, knobs, embodiment) = (
        opened.model,
        opened.tokenizer,
        opened.knobs,
        opened.embodiment,
    );
    let policy = AtvlaPolicy::new(model, Some(tok), knobs.policy_config(a.mode, 0))?;
    let crop = match (a.crop, a.mode) {
        (CropArg::Policy, Mode::ExternalCrop) | (CropArg::Oracle, _) => CropSource::Oracle,
        (CropArg::Distractor, _) => CropSource::Distractor,
        (CropArg::Policy, _) => CropSource::Policy,
    };
    let mut ctrl = PolicyController::new(policy, embodiment, crop, a.random_gate);
    let seeds: Vec<u64> = (a.seed_start..a.seed_start + a.episodes).collect();
    let loop_cfg = LoopConfig {
        replan: knobs.executed,
        keep_frames: !a.no_filmstrips,
    };
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    let strips = a.out.join("filmstrips");
    if !a.no_filmstrips {
        std::fs::create_dir_all(&strips)?;
    }
    let bar = if a.no_progress {
        ProgressBar::hidden()
    } else {
        ProgressBar::new(a.episodes)
    };
    bar.set_style(
        ProgressStyle::with_template("{bar:30} {pos}/{len} episodes  ETA {eta}  {msg}")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    let mut lines = std::fs::File::create(a.out.join("episodes.jsonl"))?;
    let mut failure: Option<anyhow::Error> = None;
    let mut successes = 0usize;
    let mut strips_left = a.max_filmstrips.unwrap_or(usize::MAX);
    let (episodes, summary) = evaluate(&seeds, &loop_cfg, &mut ctrl, &mut |ep| {
        successes += usize::from(ep.success);
        bar.inc(1);
        bar.set_message(format!("{successes} successes"));
        let mut write = || -> Result<()> {
            writeln!(lines, "{}", serde_json::to_string(ep)?)?;
            if !ep.frames.is_empty() && strips_left > 0 {
                strips_left -= 1;
                let p = strips.join(format!("seed{}.png", ep.seed));
                atvla_eval::filmstrip::write(ep, &p, 8, 4)?;
            }
            Ok(())
        };
        if let Err(e) = write() {
            failure.get_or_insert(e);
        }
    })?;
    bar.finish_and_clear();
    if let Some(e) = failure {
        return Err(e.context(format!("writing into {}", a.out.display())));
    }
    std::fs::write(
        a.out.join("summary.json"),
        serde_json::to_vec_pretty(&summary)?,
    )?;
    Ok((episodes, summary))
}

/// The summary as a Markdown table.
fn table(s: &Summary, mode: Mode) -> String {
    let opt = |v: Option<f64>| v.map_or("-".to_string(), |x| format!("{:.3}", x));
    format!(
        "| mode | episodes | success | 95 % CI | reach | trigger rate | refined | crop hit | invalid rollouts | s/step | s/base call | s/refined call |\n\
         |---|---:|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|\n\
         | {:?} | {} | {:.3} | [{:.3}, {:.3}] | {:.3} | {:.3} | {:.3} | {} | {} | {:.3} | {} | {} |\n",
        mode,
        s.episodes,
        s.success_rate,
        s.success_ci95.0,
        s.success_ci95.1,
        s.reach_rate,
        s.trigger_rate,
        s.refine_rate,
        opt(s.crop_hit_rate),
        s.invalid_rollouts,
        s.secs_per_step,
        opt(s.secs_per_base_call),
        opt(s.secs_per_refined_call),
    )
}

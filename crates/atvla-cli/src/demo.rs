//! `atvla demo record` and `atvla eval sim`: the embedded tabletop task (`atvla-sim`) as a
//! LeRobot dataset of expert demonstrations with their box sidecar, and the closed-loop
//! evaluation of a checkpoint on it (`atvla-demo`) through the path `atvla serve` runs.

use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use atvla_eval::report::ProbeFrame;
use atvla_eval::sim::SimEval;
use atvla_eval::CropSource;
use atvla_sim::record::BoxOn;
use atvla_sim::{record_demos, ExpertConfig, RecordConfig, Start};
use atvla_types::Mode;

use crate::policy_load::PolicyArgs;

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
    Record(RecordArgs),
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
        #[arg(long, default_value = crate::demo_report::DEFAULT_MODELS)]
        models: PathBuf,
        /// Frames, one per seed from the first (which one: `--frame`); 70 % fit, 30 % scored.
        /// The report's `--probe-frames`; `--episodes` is the old spelling.
        #[arg(long, alias = "episodes", default_value_t = atvla_eval::report::PROBE_FRAMES)]
        frames: u64,
        /// First seed (default: the manifest's first held-out seed).
        #[arg(long)]
        seed_start: Option<u64>,
        /// Which frame of each seed.
        /// decisive (where the expert hovers over the plate's centre before its final move) or
        /// first (the episode's first frame).
        #[arg(long, default_value = "decisive", value_parser = parse_frame)]
        frame: ProbeFrame,
    },
}

#[derive(clap::Args, Debug, Clone)]
pub(crate) struct RecordArgs {
    #[arg(long)]
    pub out: PathBuf,
    #[arg(long, default_value_t = 100)]
    pub episodes: u64,
    #[arg(long, default_value_t = 0)]
    pub seed_start: u64,
    /// Where each episode's effector starts: anywhere (the demo's task) or over-target (just
    /// above the red plate: the final move and the press alone, a diagnostic of whether a
    /// policy reads the button).
    #[arg(long, default_value = "anywhere", value_parser = parse_start)]
    pub start: Start,
    /// Standard deviation of the noise on each of the expert's normalised Δx, Δy, Δz commands
    /// (0: a deterministic expert, whose only variation between demonstrations is the scene).
    #[arg(long, default_value_t = ExpertConfig::default().noise_std)]
    pub expert_noise: f64,
    /// Append the button's offset from the red plate's centre to `observation.state` (6 dims:
    /// the privileged-state control, which hands a policy the answer as a number; train it with
    /// an embodiment of 6 state dims and evaluate it with `atvla eval sim --privileged-state`).
    #[arg(long)]
    pub privileged_state: bool,
    /// Where the box sidecar's `box` is centred: plate (b^gt, the task's) or button (the control
    /// that hands the crop branch the answer by the crop's position; evaluate with `atvla eval
    /// sim --crop button`).
    #[arg(long, default_value = "plate", value_parser = parse_box_on)]
    pub box_on: BoxOn,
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
    /// (the gate still decides when, in mode atvla):
    /// policy (the policy's own: rollout → window search in mode atvla, the oracle box in mode
    /// external-crop), oracle (the frame's ground-truth box b^gt, padded as in training) or
    /// distractor (that window moved onto a grey distractor plate) or button (that window
    /// centred on the red plate's button: its position is the answer, for a policy trained on
    /// `atvla demo record --box-on button`).
    #[arg(long, default_value = "policy", value_parser = parse_crop)]
    pub crop: CropSource,
    /// Where each episode's effector starts (as `atvla demo record --start`).
    #[arg(long, default_value = "anywhere", value_parser = parse_start)]
    pub start: Start,
    /// Hand the policy the button's offset in its state, as `atvla demo record
    /// --privileged-state` recorded it (a policy trained on such demonstrations needs it; its
    /// embodiment has 6 state dims).
    #[arg(long)]
    pub privileged_state: bool,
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
}

fn parse_frame(s: &str) -> Result<ProbeFrame, String> {
    s.parse()
}

fn parse_crop(s: &str) -> Result<CropSource, String> {
    s.parse()
}

fn parse_start(s: &str) -> Result<Start, String> {
    s.parse()
}

fn parse_box_on(s: &str) -> Result<BoxOn, String> {
    s.parse()
}

impl EvalArgs {
    /// The library's evaluation these flags describe.
    fn sim_eval(&self) -> Result<SimEval> {
        Ok(SimEval {
            checkpoint: self.policy.checkpoint.clone(),
            overrides: self.policy.overrides()?,
            out: self.out.clone(),
            episodes: self.episodes,
            seed_start: self.seed_start,
            mode: self.mode,
            crop: self.crop,
            random_gate: self.random_gate,
            start: self.start,
            privileged_state: self.privileged_state,
            filmstrips: if self.no_filmstrips {
                Some(0)
            } else {
                self.max_filmstrips
            },
            progress: !self.no_progress,
            log_provenance: true,
        })
    }
}

impl DemoArgs {
    /// Whether the command trains (`demo train`).
    pub fn trains(&self) -> bool {
        matches!(self.cmd, Some(DemoCmd::Train(_)))
    }
}

pub fn run(a: DemoArgs) -> Result<()> {
    match a.cmd {
        None => crate::demo_report::run(a.report),
        Some(DemoCmd::Report(r)) => crate::demo_report::run(r),
        Some(DemoCmd::Train(t)) => crate::demo_train::run(t),
        Some(DemoCmd::Record(r)) => record(&r),
        Some(DemoCmd::Probe {
            models,
            frames,
            seed_start,
            frame,
        }) => {
            print!(
                "{}",
                atvla_eval::report::probes::probe_table(&models, frames, seed_start, frame)?
            );
            Ok(())
        }
        Some(DemoCmd::Eval(e)) => {
            crate::deprecated("demo eval", "eval sim");
            run_eval(e)
        }
    }
}

impl DemoArgs {
    /// The arguments of `atvla demo record`, if this is one.
    #[cfg(test)]
    pub(crate) fn record_args(&self) -> Option<&RecordArgs> {
        match &self.cmd {
            Some(DemoCmd::Record(r)) => Some(r),
            _ => None,
        }
    }

    /// The report `atvla demo` (no subcommand) writes.
    #[cfg(test)]
    pub(crate) fn report_config(&self) -> Option<atvla_eval::report::ReportConfig> {
        self.cmd.is_none().then(|| self.report.config())
    }
}

/// `atvla demo record`: the expert on seeds START..START+EPISODES into a new dataset.
pub(crate) fn record(a: &RecordArgs) -> Result<()> {
    if a.episodes == 0 {
        bail!("--episodes must be at least 1");
    }
    let seeds: Vec<u64> = (a.seed_start..a.seed_start + a.episodes).collect();
    if !(a.expert_noise.is_finite() && a.expert_noise >= 0.0) {
        bail!(
            "--expert-noise must be a non-negative number, got {}",
            a.expert_noise
        );
    }
    let cfg = RecordConfig {
        start: a.start,
        privileged_state: a.privileged_state,
        box_on: a.box_on,
        expert: ExpertConfig {
            noise_std: a.expert_noise,
            ..ExpertConfig::default()
        },
        ..RecordConfig::default()
    };
    let s = record_demos(&a.out, &seeds, &cfg)
        .with_context(|| format!("recording into {}", a.out.display()))?;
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

/// `atvla eval sim`: one closed-loop evaluation, its table on stdout.
pub(crate) fn run_eval(e: EvalArgs) -> Result<()> {
    let (_, summary) = atvla_eval::sim::evaluate_dir(&e.sim_eval()?)?;
    print!("{}", atvla_eval::sim::summary_table(&summary, e.mode));
    println!("wrote {}", e.out.display());
    Ok(())
}

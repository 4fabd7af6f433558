//! `atvla demo record` and `atvla demo eval`: the embedded tabletop task (`atvla-sim`) as a
//! LeRobot dataset of expert demonstrations with their box sidecar, and the closed-loop
//! evaluation of a checkpoint on it (`atvla-demo`) through the path `atvla serve` runs.

use std::io::Write;
use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use atvla::policy::atvla::AtvlaPolicy;
use atvla_demo::{evaluate, LoopConfig, PolicyController, Summary};
use atvla_sim::{record_demos, RecordConfig};
use indicatif::{ProgressBar, ProgressStyle};

use crate::device::DeviceArg;
use crate::knobs::KnobArgs;
use crate::policy_load;
use crate::serve::ServeMode;
use crate::{DTypeArg, StyleArg};

#[derive(clap::Args, Debug)]
pub struct DemoArgs {
    #[command(subcommand)]
    cmd: DemoCmd,
}

#[derive(clap::Subcommand, Debug)]
enum DemoCmd {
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
    /// Closed-loop evaluation of a checkpoint on seeds START..START+EPISODES (keep them apart
    /// from the recorded ones): success with a 95 % interval, trigger rate, policy time per
    /// step; OUT/summary.json, OUT/episodes.jsonl and a filmstrip PNG per episode.
    Eval(EvalArgs),
}

#[derive(clap::Args, Debug)]
struct EvalArgs {
    /// Policy directory (an `atvla train` export).
    #[arg(long)]
    checkpoint: PathBuf,
    #[arg(long)]
    out: PathBuf,
    #[arg(long, default_value_t = 20)]
    episodes: u64,
    /// First held-out seed.
    #[arg(long, default_value_t = 100_000)]
    seed_start: u64,
    #[arg(long, value_enum, default_value_t = ServeMode::Atvla)]
    mode: ServeMode,
    /// Embodiment: the tabletop's preset, or a JSON spec (e.g. one `atvla calibrate` wrote with
    /// its τ).
    #[arg(long, default_value = "tabletop")]
    embodiment: String,
    /// τ, h, K, D_tr overrides.
    #[command(flatten)]
    knobs: KnobArgs,
    /// openpi norm_stats.json (default: the one beside the checkpoint).
    #[arg(long)]
    norm_stats: Option<PathBuf>,
    #[arg(long)]
    tokenizer: Option<PathBuf>,
    #[arg(long, value_enum, default_value_t = StyleArg::Openpi)]
    prompt_style: StyleArg,
    #[arg(long, value_enum, default_value_t = DTypeArg::F32)]
    dtype: DTypeArg,
    #[arg(long, default_value = "cpu")]
    device: DeviceArg,
    /// No filmstrips.
    #[arg(long)]
    no_filmstrips: bool,
    /// No progress bar.
    #[arg(long)]
    no_progress: bool,
}

pub fn run(a: DemoArgs) -> Result<()> {
    match a.cmd {
        DemoCmd::Record {
            out,
            episodes,
            seed_start,
        } => {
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
        DemoCmd::Eval(e) => eval(e),
    }
}

fn eval(a: EvalArgs) -> Result<()> {
    if a.episodes == 0 {
        bail!("--episodes must be at least 1");
    }
    let embodiment = atvla_embodiment::Embodiment::load(&a.embodiment)?;
    let knobs = a.knobs.resolve(&embodiment.spec().atvla)?;
    let (embodiment, _) =
        policy_load::with_norm_stats(embodiment, a.norm_stats.as_deref(), &a.checkpoint)?;
    let dev = a.device.open()?;
    let (model, tok) = policy_load::model_and_tokenizer(
        &a.checkpoint,
        a.tokenizer.as_deref(),
        a.prompt_style.into(),
        a.dtype.dtype(),
        &dev,
    )?;
    let policy = AtvlaPolicy::new(model, Some(tok), knobs.policy_config(a.mode.into(), 0))?;
    let mut ctrl = PolicyController { policy, embodiment };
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
    let (_, summary) = evaluate(&seeds, &loop_cfg, &mut ctrl, &mut |ep| {
        successes += usize::from(ep.success);
        bar.inc(1);
        bar.set_message(format!("{successes} successes"));
        let mut write = || -> Result<()> {
            writeln!(lines, "{}", serde_json::to_string(ep)?)?;
            if !ep.frames.is_empty() {
                let p = strips.join(format!("seed{}.png", ep.seed));
                atvla_demo::filmstrip::write(ep, &p, 8, 4)?;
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
    print!("{}", table(&summary, a.mode));
    println!("wrote {}", a.out.display());
    Ok(())
}

/// The summary as a Markdown table.
fn table(s: &Summary, mode: ServeMode) -> String {
    let opt = |v: Option<f64>| v.map_or("-".to_string(), |x| format!("{:.3}", x));
    format!(
        "| mode | episodes | success | 95 % CI | trigger rate | refined | invalid rollouts | s/step | s/base call | s/refined call |\n\
         |---|---:|---:|---|---:|---:|---:|---:|---:|---:|\n\
         | {:?} | {} | {:.3} | [{:.3}, {:.3}] | {:.3} | {:.3} | {} | {:.3} | {} | {} |\n",
        mode,
        s.episodes,
        s.success_rate,
        s.success_ci95.0,
        s.success_ci95.1,
        s.trigger_rate,
        s.refine_rate,
        s.invalid_rollouts,
        s.secs_per_step,
        opt(s.secs_per_base_call),
        opt(s.secs_per_refined_call),
    )
}

//! One closed-loop evaluation of a policy directory on the tabletop task (`atvla eval sim`, and
//! each row of the demo's report): the policy opened as `atvla serve` opens it
//! ([`atvla::policy::open`]), run on held-out seeds, its episodes, filmstrips and summary written
//! to a directory.

use std::io::Write;
use std::path::PathBuf;

use atvla::policy::open::Overrides;
use atvla_sim::Start;
use atvla_types::Mode;
use indicatif::{ProgressBar, ProgressStyle};

use crate::closed_loop::{evaluate, CropSource, Episode, LoopConfig, PolicyController, Summary};
use crate::error::{fail, Context, Error, Result};

/// The embodiment of a policy directory that does not name its own.
pub const FALLBACK_EMBODIMENT: &str = "tabletop";

/// First held-out seed (the demonstrations use seeds from 0).
pub const EVAL_SEED_START: u64 = 100_000;

/// What to evaluate and how.
#[derive(Debug, Clone)]
pub struct SimEval {
    /// The policy directory.
    pub checkpoint: PathBuf,
    /// The directory's settings a caller replaces (the gate of a report row, K, h, ...).
    pub overrides: Overrides,
    /// Where `episodes.jsonl`, `summary.json` and `filmstrips/` go.
    pub out: PathBuf,
    pub episodes: u64,
    pub seed_start: u64,
    /// pi0 / registers: one chunk; atvla: K chunks, gated; external-crop: every call refined.
    pub mode: Mode,
    /// Where a fired call's crop comes from; [`CropSource::Policy`] in mode external-crop is the
    /// oracle box (that mode has no window of its own).
    pub crop: CropSource,
    /// Fire with this probability whatever U_t (the random gate; mode atvla only).
    pub random_gate: Option<f64>,
    /// Where each episode's effector starts (the demo's task: anywhere).
    pub start: Start,
    /// Hand the policy the button's offset in its state (the privileged-state control).
    pub privileged_state: bool,
    /// Filmstrips of the first this many episodes (`Some(0)`: none; `None`: all).
    pub filmstrips: Option<usize>,
    pub progress: bool,
    /// Log where each setting came from (off for the report's rows, which state their own).
    pub log_provenance: bool,
}

impl SimEval {
    /// `mode` on `checkpoint`, 20 episodes from [`EVAL_SEED_START`], every setting the
    /// directory's.
    pub fn new(checkpoint: PathBuf, out: PathBuf, mode: Mode) -> Self {
        Self {
            checkpoint,
            overrides: Overrides::default(),
            out,
            episodes: 20,
            seed_start: EVAL_SEED_START,
            mode,
            crop: CropSource::Policy,
            random_gate: None,
            start: Start::Anywhere,
            privileged_state: false,
            filmstrips: None,
            progress: true,
            log_provenance: true,
        }
    }

    fn check(&self) -> Result<()> {
        if self.episodes == 0 {
            fail!("--episodes must be at least 1");
        }
        if let Some(p) = self.random_gate {
            if !(0.0..=1.0).contains(&p) {
                fail!("--random-gate is a probability in [0, 1], got {p}");
            }
            if self.mode != Mode::Atvla {
                fail!("--random-gate needs --mode atvla (the other modes have no gate)");
            }
        }
        if self.crop != CropSource::Policy && !matches!(self.mode, Mode::Atvla | Mode::ExternalCrop)
        {
            fail!("--crop {:?} needs --mode atvla or external-crop", self.crop);
        }
        Ok(())
    }

    /// The crop the controller uses: mode external-crop has no window of its own, so "the
    /// policy's" crop there is the oracle box.
    fn crop_source(&self) -> CropSource {
        match (self.crop, self.mode) {
            (CropSource::Policy, Mode::ExternalCrop) => CropSource::Oracle,
            (c, _) => c,
        }
    }
}

/// Runs `e`: the episodes and their summary, written to `e.out` (`episodes.jsonl` as they finish,
/// `summary.json`, `filmstrips/seed{S}.png`).
pub fn evaluate_dir(e: &SimEval) -> Result<(Vec<Episode>, Summary)> {
    e.check()?;
    let opened = atvla::policy::open::open(&e.checkpoint, &e.overrides, FALLBACK_EMBODIMENT)
        .with_context(|| format!("opening policy {}", e.checkpoint.display()))?;
    if e.log_provenance {
        opened.log();
    }
    let (policy, embodiment, knobs) = opened.into_policy(e.mode, 0)?;
    let mut ctrl = PolicyController::new(policy, embodiment, e.crop_source(), e.random_gate);
    ctrl.privileged_state = e.privileged_state;
    let seeds: Vec<u64> = (e.seed_start..e.seed_start + e.episodes).collect();
    let mut strips_left = e.filmstrips.unwrap_or(usize::MAX);
    let loop_cfg = LoopConfig {
        replan: knobs.executed,
        keep_frames: strips_left > 0,
        start: e.start,
    };
    crate::error::create_dir(&e.out)?;
    let strips = e.out.join("filmstrips");
    if strips_left > 0 {
        crate::error::create_dir(&strips)?;
    }
    let bar = progress_bar(e.episodes, e.progress);
    let lines_path = e.out.join("episodes.jsonl");
    let mut lines = std::fs::File::create(&lines_path).map_err(|x| Error::io(&lines_path, x))?;
    let mut failure: Option<Error> = None;
    let mut successes = 0usize;
    let (episodes, summary) = evaluate(&seeds, &loop_cfg, &mut ctrl, &mut |ep| {
        successes += usize::from(ep.success);
        bar.inc(1);
        bar.set_message(format!("{successes} successes"));
        let mut write = || -> Result<()> {
            let line =
                serde_json::to_string(ep).map_err(|x| Error::file(&lines_path, x.to_string()))?;
            writeln!(lines, "{line}").map_err(|x| Error::io(&lines_path, x))?;
            if !ep.frames.is_empty() && strips_left > 0 {
                strips_left -= 1;
                let p = strips.join(format!("seed{}.png", ep.seed));
                crate::filmstrip::write(ep, &p, 8, 4)?;
            }
            Ok(())
        };
        if let Err(x) = write() {
            failure.get_or_insert(x);
        }
    })?;
    bar.finish_and_clear();
    if let Some(x) = failure {
        return Err(x).with_context(|| format!("writing into {}", e.out.display()));
    }
    let path = e.out.join("summary.json");
    let mut doc = serde_json::to_value(&summary).map_err(|x| Error::file(&path, x.to_string()))?;
    // What produced the numbers, so a summary read later needs no command line beside it.
    doc["setting"] = serde_json::json!({
        "checkpoint": e.checkpoint.display().to_string(),
        "mode": e.mode.name(),
        "crop": e.crop_source(),
        "random_gate": e.random_gate,
        "start": e.start.name(),
        "privileged_state": e.privileged_state,
        "seed_start": e.seed_start,
        "episodes": e.episodes,
        "gate": knobs.gate,
        "samples": knobs.samples,
        "executed": knobs.executed,
    });
    let json = serde_json::to_vec_pretty(&doc).map_err(|x| Error::file(&path, x.to_string()))?;
    crate::error::write(&path, json)?;
    Ok((episodes, summary))
}

/// A bar over `len` episodes, hidden unless `shown`.
pub(crate) fn progress_bar(len: u64, shown: bool) -> ProgressBar {
    let bar = if shown {
        ProgressBar::new(len)
    } else {
        ProgressBar::hidden()
    };
    bar.set_style(
        ProgressStyle::with_template("{bar:30} {pos}/{len} episodes  ETA {eta}  {msg}")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    bar
}

/// The summary as a Markdown table.
pub fn summary_table(s: &Summary, mode: Mode) -> String {
    let opt = |v: Option<f64>| v.map_or("-".to_string(), |x| format!("{:.3}", x));
    format!(
        "| mode | episodes | success | 95 % CI | reach | median miss (px) | aim slope (± se) | trigger rate | refined | crop hit | invalid rollouts | s/step | s/base call | s/refined call |\n\
         |---|---:|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|\n\
         | {:?} | {} | {:.3} | [{:.3}, {:.3}] | {:.3} | {:.1} | {} | {:.3} | {:.3} | {} | {} | {:.3} | {} | {} |\n",
        mode,
        s.episodes,
        s.success_rate,
        s.success_ci95.0,
        s.success_ci95.1,
        s.reach_rate,
        s.median_final_distance_px,
        s.aim_text(),
        s.trigger_rate,
        s.refine_rate,
        opt(s.crop_hit_rate),
        s.invalid_rollouts,
        s.secs_per_step,
        opt(s.secs_per_base_call),
        opt(s.secs_per_refined_call),
    )
}

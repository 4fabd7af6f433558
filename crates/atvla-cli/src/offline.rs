//! `atvla calibrate` and `atvla eval offline`: the policy scored against the recorded actions of
//! held-out episodes (`atvla_eval::offline` defines the error).
//!
//! * `calibrate` runs every held-out step with refinement forced, so one call yields `U_t`, the
//!   base chunk and the crop-refined chunk; `τ*` then follows eq. threshold-selection under the
//!   trigger budget (Appendix "Threshold Calibration"), and is written into a copy of the
//!   embodiment's spec (`atvla.tau`), one τ per embodiment.
//! * `eval offline` scores the chunk each policy variant returns (pi0, registers, atvla with its
//!   gate at τ).
//!
//! The held-out episodes are those the training run held out (`data.calibration_fraction`,
//! read from the run's `train_config.json` beside an `atvla train` export), or given.

use std::io::Write;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use atvla::data::tokenizer::PromptTokenizer;
use atvla::model::Pi0Model;
use atvla::policy::atvla::{AtvlaPolicy, Mode, PolicyConfig, PolicyOutput};
use atvla::policy::gate::Gate;
use atvla_dataset::loader::episode_split;
use atvla_dataset::LeRobotDataset;
use atvla_embodiment::policy_dir::PolicyDir;
use atvla_embodiment::{AtvlaParams, EmbodimentSpec};
use atvla_eval::heldout::{
    episode_rows, run_config_of, run_split, strided, HeldOut, HeldOutSample,
};
use atvla_eval::offline::{
    calibrate_records, calibrated_spec, score, score_forced, summarize, table, write_spec,
    CalibrationRecord, SampleId, Scoring,
};
use atvla_train::config::DataConfig;
use atvla_train::data::key_map;
use atvla_train::TrainConfig;
use indicatif::{ProgressBar, ProgressStyle};
use serde_json::{json, Value};

use crate::knobs::KnobArgs;
use crate::policy_load::{self, PolicyArgs};
use crate::StyleArg;
use atvla::policy::open::{Knobs, OpenedPolicy};

/// What `calibrate` and `eval offline` share: the policy, the dataset and the held-out frames.
#[derive(clap::Args, Debug)]
pub struct OfflineArgs {
    /// The policy (an `atvla train` export: RUN/checkpoints/NNNNNN/pretrained_model). Default
    /// embodiment: the directory's, else the run's `data.embodiment`, else libero.
    #[command(flatten)]
    pub policy: PolicyArgs,
    /// LeRobot dataset root (codebase v3.0 or v2.1).
    #[arg(long)]
    pub dataset: PathBuf,
    /// Evaluate these episodes, comma-separated (instead of the run's held-out ones).
    #[arg(long, value_delimiter = ',', conflicts_with = "calibration_fraction")]
    pub episodes: Option<Vec<i64>>,
    /// Hold out this fraction of the episodes as `atvla train` does (with --split-seed).
    #[arg(long)]
    pub calibration_fraction: Option<f64>,
    /// Seed of the episode shuffle for --calibration-fraction (default: the run's seed, else 0).
    #[arg(long)]
    pub split_seed: Option<u64>,
    /// The run's train_config.json (default: RUN/train_config.json beside an export).
    #[arg(long)]
    pub train_config: Option<PathBuf>,
    /// Score episodes the policy was trained on (--episodes, --calibration-fraction): refused
    /// without it, since τ calibrated or errors measured on training episodes are optimistic.
    #[arg(long)]
    pub allow_training_episodes: bool,
    /// Score every N-th frame of each episode (frame index a multiple of N).
    #[arg(long, default_value_t = 1)]
    pub stride: usize,
    /// Score at most this many frames (the first ones, after the stride).
    #[arg(long)]
    pub max_samples: Option<usize>,
    /// Seed of the sampler noise (advanced on every step, in frame order).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// No progress bar.
    #[arg(long)]
    pub no_progress: bool,
}

/// Pick τ* for the uncertainty gate on held-out episodes.
#[derive(clap::Args, Debug)]
pub struct CalibrateArgs {
    #[command(flatten)]
    pub common: OfflineArgs,
    /// Trigger-rate budget: Pr(U_t > τ) ≤ BUDGET.
    #[arg(long, default_value_t = atvla::policy::calibrate::DEFAULT_TRIGGER_BUDGET)]
    pub budget: f64,
    /// Output directory: calibration.json, samples.jsonl, u_vs_delta_e.png, the spec.
    #[arg(long, default_value = "calibrate-out")]
    pub out: PathBuf,
    /// Where to write the embodiment spec with atvla.tau set (default: OUT/EMBODIMENT.json).
    #[arg(long)]
    pub spec_out: Option<PathBuf>,
    /// Write τ* into a copy of the policy directory here instead of into the directory itself
    /// (a directory that describes itself carries its τ in embodiment.json).
    #[arg(long)]
    pub out_policy: Option<PathBuf>,
}

impl OfflineArgs {
    /// `policy` on `dataset` with every other flag at its default.
    pub fn new(policy: PolicyArgs, dataset: PathBuf) -> Self {
        Self {
            policy,
            dataset,
            episodes: None,
            calibration_fraction: None,
            split_seed: None,
            train_config: None,
            allow_training_episodes: false,
            stride: 1,
            max_samples: None,
            seed: 0,
            no_progress: false,
        }
    }
}

impl CalibrateArgs {
    /// Calibration of `common` with every other flag at its default.
    pub fn new(common: OfflineArgs) -> Self {
        Self {
            common,
            budget: atvla::policy::calibrate::DEFAULT_TRIGGER_BUDGET,
            out: PathBuf::from("calibrate-out"),
            spec_out: None,
            out_policy: None,
        }
    }
}

/// Action error of a checkpoint on held-out episodes, per policy variant.
#[derive(clap::Args, Debug)]
pub struct EvalArgs {
    #[command(flatten)]
    pub common: OfflineArgs,
    /// Variants, comma-separated (default: pi0, registers when the checkpoint has them, atvla).
    /// On one checkpoint pi0 and registers run identically (the checkpoint decides whether
    /// register tokens exist; registers only insists on them): the paper's π0 vs π0 + Registers
    /// comparison is between two checkpoints, one evaluation each.
    #[arg(long, value_parser = crate::mode_arg::OWN_CROP_MODES, value_delimiter = ',')]
    pub modes: Option<Vec<Mode>>,
    /// Output directory: eval.json, eval_samples.jsonl.
    #[arg(long, default_value = "eval-out")]
    pub out: PathBuf,
}

/// Everything loaded once for a command.
struct Setup {
    held: HeldOut,
    model: Pi0Model,
    tokenizer: PromptTokenizer,
    knobs: Knobs,
    /// The spec as given (before the checkpoint's norm stats were attached).
    spec: EmbodimentSpec,
    scoring: Scoring,
    /// Metadata of the run for the JSON outputs.
    info: Value,
}

fn data_config(run: Option<&TrainConfig>, embodiment: &str) -> DataConfig {
    run.map(|r| r.data.clone()).unwrap_or_else(|| DataConfig {
        embodiment: embodiment.to_string(),
        key_map: None,
        prompt_style: "openpi".into(),
        workers: 1,
        queue: 1,
        shuffle: false,
        calibration_fraction: 0.0,
    })
}

/// The held-out rows and how they were chosen.
fn held_out_rows(
    a: &OfflineArgs,
    ds: &LeRobotDataset,
    run: Option<(&TrainConfig, &Path)>,
) -> Result<(Vec<usize>, String)> {
    let (rows, how) = chosen_rows(a, ds, run)?;
    if let Some((cfg, path)) = run {
        let trained = trained_on(ds, cfg, &a.policy.checkpoint)?;
        let mut seen: Vec<i64> = rows
            .iter()
            .filter_map(|&r| ds.episode_index.get(r).copied())
            .filter(|e| trained.contains(e))
            .collect();
        seen.sort_unstable();
        seen.dedup();
        if !seen.is_empty() {
            if !a.allow_training_episodes {
                bail!(
                    "episodes {seen:?} were trained on (the run of {}: data.calibration_fraction \
                     {}, seed {}); a τ calibrated or an error measured on them is optimistic. \
                     Use the run's held-out episodes (no --episodes / --calibration-fraction), \
                     or pass --allow-training-episodes",
                    path.display(),
                    cfg.data.calibration_fraction,
                    cfg.seed
                );
            }
            tracing::warn!("scoring episodes the policy was trained on: {seen:?}");
        }
    }
    Ok((rows, how))
}

/// The episodes run `cfg` trained on, if `ds` is the dataset it read (its fingerprint in the
/// checkpoint's training state matches; a checkpoint without one is assumed to match).
fn trained_on(ds: &LeRobotDataset, cfg: &TrainConfig, checkpoint: &Path) -> Result<Vec<i64>> {
    let state = checkpoint
        .parent()
        .map(|c| c.join("training_state/state.json"));
    if let Some(text) = state.and_then(|p| std::fs::read_to_string(p).ok()) {
        let v: Value = serde_json::from_str(&text).context("the checkpoint's state.json")?;
        let d = &v["dataset"];
        let same = d["total_episodes"].as_u64() == Some(ds.episodes.len() as u64)
            && d["total_frames"].as_u64() == Some(ds.len() as u64);
        if !same {
            return Ok(Vec::new());
        }
    }
    Ok(run_split(ds, cfg)?.train_episodes)
}

/// The rows `a` asks for, before the training-episode check.
fn chosen_rows(
    a: &OfflineArgs,
    ds: &LeRobotDataset,
    run: Option<(&TrainConfig, &Path)>,
) -> Result<(Vec<usize>, String)> {
    if let Some(eps) = &a.episodes {
        return Ok((episode_rows(ds, eps)?, "episodes given (--episodes)".into()));
    }
    if let Some(f) = a.calibration_fraction {
        if f <= 0.0 {
            bail!("--calibration-fraction must be in (0, 1), got {f}");
        }
        let seed = a.split_seed.or(run.map(|(r, _)| r.seed)).unwrap_or(0);
        let s = episode_split(ds, f, seed)?;
        let how = format!("calibration fraction {f}, split seed {seed}");
        return Ok((s.calibration, how));
    }
    let Some((cfg, path)) = run else {
        bail!(
            "which episodes are held out? {} is not an `atvla train` export (no \
             train_config.json beside it): pass --train-config RUN/train_config.json, \
             --calibration-fraction F [--split-seed S] or --episodes LIST",
            a.policy.checkpoint.display()
        );
    };
    if cfg.data.calibration_fraction <= 0.0 {
        bail!(
            "the run of {} held out no episodes (data.calibration_fraction = 0): every episode \
             was trained on. Retrain with a held-out fraction, or choose episodes with \
             --episodes LIST / --calibration-fraction F and --allow-training-episodes",
            path.display()
        );
    }
    let s = run_split(ds, cfg)?;
    let how = format!(
        "held out by the run ({}: data.calibration_fraction {}, seed {})",
        path.display(),
        cfg.data.calibration_fraction,
        cfg.seed
    );
    Ok((s.calibration, how))
}

/// The training run's config of `a`'s checkpoint (`--train-config`, else found beside it), and
/// its path.
fn run_config(a: &OfflineArgs) -> Result<(Option<TrainConfig>, Option<PathBuf>)> {
    let run_path = a
        .train_config
        .clone()
        .or_else(|| run_config_of(&a.policy.checkpoint));
    let run = match &run_path {
        Some(p) => Some(
            TrainConfig::load(&p.display().to_string())
                .with_context(|| format!("reading the run's {}", p.display()))?,
        ),
        None => None,
    };
    Ok((run, run_path))
}

/// Opens the policy of `a` under `knob_args`; a directory that does not describe itself takes
/// the run's embodiment and prompt style, as it was trained.
fn open_policy(
    a: &OfflineArgs,
    knob_args: KnobArgs,
    run: Option<&TrainConfig>,
) -> Result<OpenedPolicy> {
    let fallback = run.map_or_else(|| "libero".to_string(), |r| r.data.embodiment.clone());
    let mut policy_args = a.policy.clone();
    policy_args.knobs = knob_args;
    if policy_args.prompt_style.is_none() && PolicyDir::open(&a.policy.checkpoint)?.is_none() {
        policy_args.prompt_style = run.and_then(|r| match r.data.prompt_style.as_str() {
            "lerobot" => Some(StyleArg::Lerobot),
            _ => None,
        });
    }
    let opened = policy_load::open(&policy_args, &fallback)?;
    opened.log();
    Ok(opened)
}

fn setup(a: &OfflineArgs, knob_args: KnobArgs) -> Result<Setup> {
    let checkpoint = &a.policy.checkpoint;
    let (run, run_path) = run_config(a)?;
    let opened = open_policy(a, knob_args, run.as_ref())?;
    let embodiment = opened.embodiment;
    let emb_name = embodiment.name().to_string();
    let spec = embodiment.spec().clone();
    let knobs = opened.knobs;
    let stats = opened.norm_stats;
    if !embodiment.has_norm_stats() {
        tracing::warn!(
            "no norm stats for embodiment `{}`: errors are measured on unnormalised actions",
            spec.name
        );
    }
    let ds = LeRobotDataset::open(&a.dataset)
        .with_context(|| format!("opening dataset {}", a.dataset.display()))?;
    let data_cfg = data_config(run.as_ref(), &emb_name);
    let map = key_map(&data_cfg, &ds)?;
    let run_ref = run.as_ref().zip(run_path.as_deref());
    let (rows, split) = held_out_rows(a, &ds, run_ref)?;
    let mut rows = strided(&ds, &rows, a.stride)?;
    if let Some(m) = a.max_samples {
        rows.truncate(m);
    }
    let (model, tokenizer) = (opened.model, opened.tokenizer);
    let held = HeldOut::new(ds, &map, embodiment, &model.cfg, rows)?;
    tracing::info!(
        frames = held.len(),
        episodes = ?held.episodes(),
        split = %split,
        "held-out frames"
    );
    let scoring = Scoring::new(
        knobs.executed,
        &knobs.translational_dims,
        model.cfg.action_horizon,
        spec.action_dim,
        model.cfg.max_action_dim,
    );
    let info = json!({
        "checkpoint": checkpoint.display().to_string(),
        "dataset": a.dataset.display().to_string(),
        "embodiment": spec.name,
        "norm_stats": stats.map(|p| p.display().to_string()),
        "split": split,
        "episodes": held.episodes(),
        "stride": a.stride,
        "seed": a.seed,
        "samples_k": knobs.samples,
        "executed_horizon": knobs.executed,
        "translational_dims": knobs.translational_dims,
        "error": "mean |a_pred - a_gt| (L1) in the model's normalised action space; near-term: \
                  first h actions x D_tr; full chunk: all H actions x all action dims; padded \
                  steps left out",
    });
    Ok(Setup {
        held,
        model,
        tokenizer,
        knobs,
        spec,
        scoring,
        info,
    })
}

fn bar(len: usize, msg: &str, hidden: bool) -> ProgressBar {
    let pb = if hidden {
        ProgressBar::hidden()
    } else {
        ProgressBar::new(len as u64)
    };
    if let Ok(style) = ProgressStyle::with_template(
        "{msg} {bar:40} {pos}/{len} [{elapsed_precise} < {eta_precise}]",
    ) {
        pb.set_style(style);
    }
    pb.set_message(msg.to_string());
    pb
}

/// Runs `policy` on every held-out frame in order, handing each output to `f`.
fn each_step<T>(
    held: &HeldOut,
    policy: &AtvlaPolicy,
    pb: &ProgressBar,
    mut f: impl FnMut(&HeldOutSample, &PolicyOutput) -> Result<T>,
) -> Result<Vec<T>> {
    let mut out = Vec::with_capacity(held.len());
    for k in 0..held.len() {
        let s = held.get(k)?;
        let o = policy
            .infer(&s.observation)
            .with_context(|| format!("policy on episode {} frame {}", s.episode, s.frame))?;
        out.push(f(&s, &o)?);
        pb.inc(1);
    }
    pb.finish_and_clear();
    Ok(out)
}

fn id(s: &HeldOutSample) -> SampleId {
    SampleId {
        episode: s.episode,
        frame: s.frame,
        index: s.index,
    }
}

fn write_json(path: &Path, v: &Value) -> Result<()> {
    std::fs::write(path, serde_json::to_string_pretty(v)? + "\n")
        .with_context(|| format!("writing {}", path.display()))
}

fn merge(mut a: Value, b: Value) -> Value {
    if let (Value::Object(m), Value::Object(n)) = (&mut a, b) {
        m.extend(n);
    }
    a
}

pub fn calibrate(a: CalibrateArgs) -> Result<()> {
    if !(0.0..=1.0).contains(&a.budget) {
        bail!("--budget must lie in [0, 1], got {}", a.budget);
    }
    let c = &a.common;
    let k = &c.policy.knobs;
    if k.tau.is_some() || k.no_refine {
        bail!("calibrate chooses τ and refines every step: drop --tau / --no-refine");
    }
    let knob_args = KnobArgs {
        force_refine: true,
        ..k.clone()
    };
    let st = setup(c, knob_args)?;
    if st.knobs.samples < 2 {
        bail!("calibration needs U_t, hence K ≥ 2 samples (--samples)");
    }
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    let spec_out = a
        .spec_out
        .clone()
        .unwrap_or_else(|| a.out.join(format!("{}.json", st.spec.name)));
    let policy = AtvlaPolicy::new(
        st.model,
        Some(st.tokenizer),
        PolicyConfig {
            gate: Gate::Always,
            ..st.knobs.policy_config(Mode::Atvla, c.seed)
        },
    )?;
    let samples_path = a.out.join("samples.jsonl");
    let records = forced_records(&st.held, &st.scoring, &policy, &samples_path, c.no_progress)?;
    let report = calibrate_records(&records, a.budget)?;
    let png = a.out.join("u_vs_delta_e.png");
    atvla_eval::scatter::render(&records, &report, &png)?;
    let params = AtvlaParams {
        tau: Some(report.tau),
        translational_dims: st.knobs.translational_dims.clone(),
        executed_horizon: st.knobs.executed,
        samples: st.knobs.samples,
        refine_samples: st.knobs.refine_samples,
    };
    let spec = calibrated_spec(&st.spec, params.clone())?;
    write_spec(&spec, &spec_out)?;
    let policy_out = record_tau(c, a.out_policy.as_deref(), &params)?;
    // Δe by U decile, the AUROC of U and the benefit curve: the offline evidence for the gate.
    let evidence = atvla_eval::offline::gate_evidence(&records, c.seed);
    let j = merge(
        merge(serde_json::to_value(&report)?, st.info),
        json!({
            "spec": spec_out.display().to_string(),
            "policy": policy_out.as_ref().map(|p| p.display().to_string()),
            "gate_evidence": evidence,
        }),
    );
    write_json(&a.out.join("calibration.json"), &j)?;
    println!(
        "tau* = {:.6} (trigger rate {:.3} ≤ budget {}, expected benefit {:.6}); initial tau \
         (p70) = {:.6} (benefit {:.6}); {} samples, {} invalid rollouts",
        report.tau,
        report.trigger_rate,
        report.budget,
        report.expected_benefit,
        report.initial_tau,
        report.initial_benefit,
        report.samples,
        report.invalid_rollouts
    );
    println!(
        "wrote {}, {}, {} and the spec {}",
        a.out.join("calibration.json").display(),
        samples_path.display(),
        png.display(),
        spec_out.display()
    );
    Ok(())
}

/// Every frame of `held` scored by `policy` refining always (the records of eq.
/// threshold-selection), each written to `samples_path` as it is scored.
fn forced_records(
    held: &HeldOut,
    scoring: &Scoring,
    policy: &AtvlaPolicy,
    samples_path: &Path,
    no_progress: bool,
) -> Result<Vec<CalibrationRecord>> {
    let mut lines = std::io::BufWriter::new(
        std::fs::File::create(samples_path)
            .with_context(|| format!("creating {}", samples_path.display()))?,
    );
    let pb = bar(held.len(), "calibrate", no_progress);
    let records = each_step(held, policy, &pb, |s, o| {
        let r = score_forced(id(s), o, &s.targets, scoring)?;
        writeln!(lines, "{}", serde_json::to_string(&r)?)?;
        Ok(r)
    })?;
    lines.flush()?;
    Ok(records)
}

/// Records the calibrated τ (with the h, D_tr, K it was calibrated under) in the policy
/// directory's embodiment.json, or in a copy of the directory at `out_policy`. Returns the
/// directory written, `None` when the checkpoint does not describe itself (the spec written
/// beside calibration.json is then the record).
fn record_tau(
    c: &OfflineArgs,
    out_policy: Option<&Path>,
    params: &AtvlaParams,
) -> Result<Option<PathBuf>> {
    let src = &c.policy.checkpoint;
    let Some(described) = PolicyDir::open(src)? else {
        if let Some(dst) = out_policy {
            bail!(
                "--out-policy {}: {} does not describe itself (no policy.json), so there is no \
                 embodiment.json to carry τ; use the spec written beside calibration.json",
                dst.display(),
                src.display()
            );
        }
        return Ok(None);
    };
    if let Some(e) = &c.policy.embodiment {
        // τ belongs to the embodiment it was calibrated under, not to the directory's.
        if let Some(dst) = out_policy {
            bail!(
                "--out-policy {}: τ was calibrated under --embodiment {e}, not the directory's \
                 embodiment.json; drop one of the two",
                dst.display()
            );
        }
        tracing::warn!(
            "τ calibrated under --embodiment {e}: {} is left as it is",
            described.embodiment_path().display()
        );
        return Ok(None);
    }
    let target = match out_policy {
        Some(dst) => {
            if dst.exists() {
                bail!(
                    "{} exists: --out-policy writes a new directory",
                    dst.display()
                );
            }
            crate::demo_train::copy_dir(src, dst)?;
            PolicyDir::open(dst)?
                .with_context(|| format!("{} lost its policy.json in the copy", dst.display()))?
        }
        None => described,
    };
    target.set_atvla(params.clone())?;
    tracing::info!(
        "τ* written to {} (serve it with `atvla serve --checkpoint {}`)",
        target.embodiment_path().display(),
        target.dir.display()
    );
    Ok(Some(target.dir))
}

pub fn eval_offline(a: EvalArgs) -> Result<()> {
    let c = &a.common;
    let st = setup(c, c.policy.knobs.clone())?;
    let modes = a.modes.clone().unwrap_or_else(|| {
        let mut m = vec![Mode::Pi0];
        if st.model.cfg.vision.num_registers > 0 {
            m.push(Mode::Registers);
        }
        m.push(Mode::Atvla);
        m
    });
    let tau = st.knobs.gate.tau();
    if modes.contains(&Mode::Atvla) && tau.is_none() {
        bail!(
            "mode atvla needs τ: embodiment `{}` has none calibrated. Run `atvla calibrate` on \
             the policy directory (it records τ there), or give --tau",
            st.spec.name
        );
    }
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    let samples_path = a.out.join("eval_samples.jsonl");
    let mut lines = std::io::BufWriter::new(
        std::fs::File::create(&samples_path)
            .with_context(|| format!("creating {}", samples_path.display()))?,
    );
    let (mut model, mut tokenizer) = (Some(st.model), Some(st.tokenizer));
    let mut summaries = Vec::new();
    for m in modes {
        let (Some(mo), tok) = (model.take(), tokenizer.take()) else {
            bail!("the model was not handed back by the previous mode");
        };
        let gate = match m {
            Mode::Atvla => st.knobs.gate,
            // external-crop never arrives here: `--modes` parses `OWN_CROP_MODES`.
            Mode::Pi0 | Mode::Registers | Mode::ExternalCrop => Gate::Never,
        };
        let mut policy = AtvlaPolicy::new(
            mo,
            tok,
            PolicyConfig {
                gate,
                ..st.knobs.policy_config(m, c.seed)
            },
        )
        .with_context(|| format!("mode {} (drop it from --modes)", m.name()))?;
        let pb = bar(st.held.len(), m.name(), c.no_progress);
        let records = each_step(&st.held, &policy, &pb, |s, o| {
            let r = score(id(s), o, &s.targets, &st.scoring)?;
            let line = merge(json!({"mode": m.name()}), serde_json::to_value(&r)?);
            writeln!(lines, "{}", serde_json::to_string(&line)?)?;
            Ok(r)
        })?;
        let gate_tau = (m == Mode::Atvla).then_some(tau).flatten();
        summaries.push(summarize(m.name(), gate_tau, &records)?);
        tokenizer = policy.tokenizer.take();
        model = Some(policy.into_model());
    }
    lines.flush()?;
    print!("{}", table(&summaries));
    let j = merge(st.info, json!({"modes": summaries}));
    let path = a.out.join("eval.json");
    write_json(&path, &j)?;
    println!("wrote {} and {}", path.display(), samples_path.display());
    Ok(())
}

//! `atvla demo`: the closed-loop report of the demo models (`demo/models`, written by `atvla
//! demo train`): each of the paper's four variants on the same held-out tabletop seeds through
//! `atvla eval sim` (the path `atvla serve` runs), the scripted expert as the reference, and
//! OUT/report.md with its pictures — success with 95 % intervals, U against τ, where the AtVLA
//! policy looks and what it crops, and the vision tower's patch-norm maps without and with
//! registers.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use atvla::data::image::{crop_and_resize, overlay_saliency, resize_with_pad, to_png, ImageF32};
use atvla::data::tokenizer::{PromptStyle, PromptTokenizer};
use atvla::model::Pi0Model;
use atvla::policy::atvla::{AtvlaPolicy, PolicyConfig};
use atvla::Pi0Config;
use atvla_eval::probe::probe_r2;
use atvla_eval::{evaluate, Episode, ExpertController, LoopConfig, Summary};

use crate::demo::CropArg;
use crate::knobs::KnobArgs;
use atvla_sim::env::Env;
use atvla_sim::expert::ExpertConfig;
use atvla_train::plot::{label, line, put, text, AXIS, BG, GRID};
use atvla_types::{Mode, Observation, PixelBox, RgbImage};
use candle_core::{DType, Device, Tensor};
use image::Rgb;
use serde::{Deserialize, Serialize};

/// First held-out seed of the closed-loop evaluation (demonstrations use seeds from 0).
pub const EVAL_SEED_START: u64 = 100_000;
/// The ground-truth box in saliency.png.
const GREEN: [u8; 3] = [40, 220, 40];
/// Filmstrips written per variant.
const FILMSTRIPS: usize = 3;

/// `OUT/models/manifest.json`: what `atvla demo train` produced and how.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    /// `quick` or `full`.
    pub setting: String,
    pub seed: u64,
    pub demos: u64,
    pub pretrain_steps: u64,
    pub eval_episodes: u64,
    pub eval_seed_start: u64,
    pub model: Pi0Config,
    /// The command that reproduces the models.
    pub command: String,
    pub models: Vec<ModelEntry>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ModelEntry {
    pub variant: Mode,
    /// Policy directory, relative to the manifest.
    pub dir: String,
    /// Post-training updates after the from-scratch π0 (the variant's curriculum).
    pub curriculum_steps: u64,
    /// The calibrated τ (AtVLA).
    pub tau: Option<f64>,
}

#[derive(clap::Args, Debug)]
pub struct ReportArgs {
    /// The models' directory (manifest.json + one policy directory per variant).
    #[arg(long, default_value = "demo/models")]
    models: PathBuf,
    /// Report directory: report.md, PNGs, eval/<row>/.
    #[arg(long, default_value = "demo-report")]
    out: PathBuf,
    /// Episodes per row (default: the manifest's).
    #[arg(long)]
    episodes: Option<u64>,
    /// First held-out seed (default: the manifest's); every row runs the same seeds.
    #[arg(long)]
    seed_start: Option<u64>,
    /// Frames the linear probes read (one decisive frame per seed from the first held-out seed);
    /// fewer than 20 leaves the probes out of the report.
    #[arg(long, default_value_t = PROBE_FRAMES)]
    pub(crate) probe_frames: u64,
    /// No progress bars.
    #[arg(long)]
    no_progress: bool,
}

fn read_manifest(models: &Path) -> Result<Manifest> {
    let p = models.join("manifest.json");
    if !p.is_file() {
        bail!(
            "{} has no manifest.json: pass --models DIR (the models `atvla demo train` wrote, \
             OUT/models), or run from the repository root, where demo/models holds the \
             committed ones",
            models.display()
        );
    }
    let text = std::fs::read_to_string(&p).with_context(|| format!("reading {}", p.display()))?;
    serde_json::from_str(&text).with_context(|| format!("{} is not a demo manifest", p.display()))
}

fn read_json<T: for<'de> Deserialize<'de>>(p: &Path) -> Result<T> {
    let text = std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?;
    serde_json::from_str(&text).with_context(|| format!("parsing {}", p.display()))
}

/// When a row's gate fires.
#[derive(Debug, Clone, Copy, PartialEq)]
enum RowGate {
    /// One chunk, no gate (modes pi0, registers) or every call (external-crop).
    Mode,
    /// K samples, their mean executed, never refined.
    Never,
    /// `U_t > τ*`.
    Tau,
    /// Every call.
    Always,
    /// At random, at the trigger rate the τ* row had in closed loop.
    RandomAtTauRate,
}

/// One row of the report: which model, run how.
struct RowSpec {
    key: &'static str,
    label: &'static str,
    variant: Mode,
    mode: Mode,
    gate: RowGate,
    crop: CropArg,
}

/// The rows, in the order they run (the random gate needs the τ* row's trigger rate).
fn row_specs() -> Vec<RowSpec> {
    let r = |key, label, variant, mode, gate, crop| RowSpec {
        key,
        label,
        variant,
        mode,
        gate,
        crop,
    };
    use CropArg::{Distractor, Policy};
    use Mode as M;
    use RowGate as G;
    vec![
        r("pi0", "π0 (1 sample)", M::Pi0, M::Pi0, G::Mode, Policy),
        r(
            "pi0-mean4",
            "π0, mean of K = 4",
            M::Pi0,
            M::Atvla,
            G::Never,
            Policy,
        ),
        r(
            "registers",
            "+ registers",
            M::Registers,
            M::Registers,
            G::Mode,
            Policy,
        ),
        r(
            "atvla-never",
            "AtVLA, gate never fires (mean of K = 4)",
            M::Atvla,
            M::Atvla,
            G::Never,
            Policy,
        ),
        r(
            "oracle",
            "π0 + cropping at the oracle box (every call)",
            M::ExternalCrop,
            M::ExternalCrop,
            G::Mode,
            Policy,
        ),
        r(
            "atvla-forced",
            "AtVLA forced (refine every call)",
            M::Atvla,
            M::Atvla,
            G::Always,
            Policy,
        ),
        r(
            "atvla",
            "**AtVLA at τ\\***",
            M::Atvla,
            M::Atvla,
            G::Tau,
            Policy,
        ),
        r(
            "atvla-random",
            "AtVLA, random gate at τ\\*'s trigger rate",
            M::Atvla,
            M::Atvla,
            G::RandomAtTauRate,
            Policy,
        ),
        r(
            "atvla-distractor",
            "AtVLA at τ\\*, crop moved onto a grey plate",
            M::Atvla,
            M::Atvla,
            G::Tau,
            Distractor,
        ),
    ]
}

/// One row of the success table.
struct Row {
    key: String,
    label: String,
    steps: Option<u64>,
    summary: Summary,
    episodes: Vec<Episode>,
}

impl Row {
    fn successes(&self) -> Vec<bool> {
        self.episodes.iter().map(|e| e.success).collect()
    }
}

pub fn run(a: ReportArgs) -> Result<()> {
    let m = read_manifest(&a.models)?;
    let episodes = a.episodes.unwrap_or(m.eval_episodes);
    let seed_start = a.seed_start.unwrap_or(m.eval_seed_start);
    if episodes == 0 {
        bail!("--episodes must be at least 1");
    }
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    let seeds: Vec<u64> = (seed_start..seed_start + episodes).collect();
    let entry = |v: Mode| m.models.iter().find(|e| e.variant == v);
    let tau = entry(Mode::Atvla).and_then(|e| e.tau);
    let mut rows: Vec<Row> = Vec::new();
    for spec in row_specs() {
        let Some(e) = entry(spec.variant) else {
            continue;
        };
        let mut args = crate::demo::EvalArgs::new(
            a.models.join(&e.dir),
            a.out.join("eval").join(spec.key),
            spec.mode,
        );
        args.episodes = episodes;
        args.seed_start = seed_start;
        args.crop = spec.crop;
        args.max_filmstrips = Some(FILMSTRIPS);
        args.no_progress = a.no_progress;
        args.log_provenance = false;
        args.policy.embodiment = fallback_embodiment(&args.policy.checkpoint)?;
        match spec.gate {
            RowGate::Mode => {}
            // A policy directory may carry its calibrated τ: this row must not use it.
            RowGate::Never => args.knobs_mut().no_refine = true,
            RowGate::Always => args.knobs_mut().force_refine = true,
            RowGate::Tau => match tau {
                Some(t) => args.knobs_mut().tau = Some(t),
                None => continue,
            },
            RowGate::RandomAtTauRate => {
                let Some(r) = rows.iter().find(|r| r.key == "atvla") else {
                    continue;
                };
                args.random_gate = Some(r.summary.trigger_rate);
            }
        }
        eprintln!("== {}: {}", spec.key, spec.label);
        let (eps, summary) = crate::demo::eval(&args).with_context(|| {
            format!(
                "evaluating row {} ({})",
                spec.key,
                args.policy.checkpoint.display()
            )
        })?;
        rows.push(Row {
            key: spec.key.into(),
            label: spec.label.into(),
            steps: Some(e.curriculum_steps),
            summary,
            episodes: eps,
        });
    }
    // The scripted expert on the same seeds: the loop's reference (privileged, reads the scene).
    let mut expert = ExpertController::new(ExpertConfig::default());
    let (eps, summary) = evaluate(
        &seeds,
        &LoopConfig {
            replan: 1,
            keep_frames: false,
        },
        &mut expert,
        &mut |_| {},
    )?;
    rows.push(Row {
        key: "expert".into(),
        label: "scripted expert (privileged)".into(),
        steps: None,
        summary,
        episodes: eps,
    });

    let tests = paired_tests(&rows);
    success_chart(&rows, &a.out.join("success.png"))?;
    let at_tau = rows.iter().find(|r| r.key == "atvla");
    let us: Vec<f64> = at_tau
        .map(|r| {
            r.episodes
                .iter()
                .flat_map(|e| &e.calls)
                .filter_map(|c| c.uncertainty)
                .collect()
        })
        .unwrap_or_default();
    if let (Some(t), Some(r)) = (tau, at_tau) {
        histogram(&us, t, &a.out.join("uncertainty.png"))?;
        u_vs_distance(&r.episodes, t, &a.out.join("u_vs_distance.png"))?;
    }
    let mut looks = Vec::new();
    if let Some(e) = entry(Mode::Atvla) {
        for &seed in seeds.iter().take(3) {
            looks.push(look_once(&a.models.join(&e.dir), seed, &a.out)?);
        }
    }
    if let (Some(p), Some(r)) = (entry(Mode::Pi0), entry(Mode::Registers)) {
        artifact_maps(
            &a.models.join(&p.dir),
            &a.models.join(&r.dir),
            seeds[0],
            &a.out.join("artifacts.png"),
        )?;
    }
    let with_registers: Vec<PathBuf> = [Mode::Registers, Mode::Atvla]
        .iter()
        .filter_map(|&v| entry(v))
        .map(|e| a.models.join(&e.dir))
        .collect();
    if !with_registers.is_empty() {
        register_maps(&with_registers, seeds[0], &a.out.join("registers.png"))?;
    }
    let probe_seeds: Vec<u64> = (seed_start..seed_start + a.probe_frames).collect();
    let probes = probe_rows(&m, &a.models, &probe_seeds, ProbeFrame::Decisive)?;
    let calibration = read_calibration(&a.models);
    let cal_png = a.models.join("calibration/u_vs_delta_e.png");
    if cal_png.is_file() {
        std::fs::copy(&cal_png, a.out.join("calibration_u_vs_delta_e.png"))?;
    }
    let md = markdown(&Report {
        m: &m,
        rows: &rows,
        tests: &tests,
        tau,
        us: &us,
        looks: &looks,
        probes: &probes,
        probe_frames: a.probe_frames,
        calibration: calibration.as_ref(),
        models: &a.models,
        seed_start,
    });
    std::fs::write(a.out.join("report.md"), &md)?;
    let js: BTreeMap<&str, &Summary> = rows.iter().map(|r| (r.key.as_str(), &r.summary)).collect();
    std::fs::write(
        a.out.join("summary.json"),
        serde_json::to_vec_pretty(&serde_json::json!({"rows": js, "paired": tests}))?,
    )?;
    print!("{}", table(&rows));
    print!("{}", tests_table(&tests));
    println!("wrote {}", a.out.join("report.md").display());
    Ok(())
}

/// A paired comparison of two rows on the same seeds.
#[derive(Debug, Clone, Serialize)]
struct Test {
    a: String,
    b: String,
    question: &'static str,
    paired: atvla_eval::stats::Paired,
}

/// The comparisons the refutation criteria name (docs/demo.md), and the controls'.
fn paired_tests(rows: &[Row]) -> Vec<Test> {
    let pairs = [
        (
            "atvla",
            "atvla-never",
            "does gated refinement beat the same policy without it?",
        ),
        (
            "atvla",
            "pi0-mean4",
            "does it beat averaging K samples of π0?",
        ),
        (
            "atvla",
            "atvla-random",
            "is U better than chance at choosing when?",
        ),
        ("atvla", "atvla-distractor", "is it the crop's content?"),
        (
            "oracle",
            "pi0-mean4",
            "is the detail usable in a crop at this scale?",
        ),
        (
            "atvla-forced",
            "atvla-never",
            "does refining every call help?",
        ),
    ];
    pairs
        .iter()
        .filter_map(|&(x, y, q)| {
            let ra = rows.iter().find(|r| r.key == x)?;
            let rb = rows.iter().find(|r| r.key == y)?;
            let paired = atvla_eval::stats::paired(&ra.successes(), &rb.successes(), 10_000, 17)?;
            Some(Test {
                a: ra.label.clone(),
                b: rb.label.clone(),
                question: q,
                paired,
            })
        })
        .collect()
}

fn tests_table(tests: &[Test]) -> String {
    let mut t = String::from(
        "| comparison (paired, same seeds) | question | only first succeeds | only second | difference | 95 % bootstrap CI | exact McNemar p |\n\
         |---|---|---:|---:|---:|---|---:|\n",
    );
    for x in tests {
        let p = &x.paired;
        let _ = writeln!(
            t,
            "| {} vs {} | {} | {} | {} | {:+.3} | [{:+.3}, {:+.3}] | {:.4} |",
            x.a,
            x.b,
            x.question,
            p.only_a,
            p.only_b,
            p.difference,
            p.difference_ci95.0,
            p.difference_ci95.1,
            p.p_value
        );
    }
    t
}

fn table(rows: &[Row]) -> String {
    let base = rows
        .iter()
        .find(|r| r.key == "pi0")
        .map(|r| r.summary.secs_per_step)
        .unwrap_or(0.0);
    let mut t = String::from(
        "| row | success | 95 % CI | reach (ends over the plate) | median miss (px at 448) | trigger rate | invalid rollouts | crop hit | cost vs π0 |\n\
         |---|---:|---|---:|---:|---:|---:|---:|---:|\n",
    );
    for r in rows {
        let s = &r.summary;
        let cost = if r.steps.is_some() && base > 0.0 {
            format!("{:.2}×", s.secs_per_step / base)
        } else {
            "-".into()
        };
        let _ = writeln!(
            t,
            "| {} | {} / {} | [{:.2}, {:.2}] | {:.2} | {:.1} | {:.2} | {} | {} | {} |",
            r.label,
            s.successes,
            s.episodes,
            s.success_ci95.0,
            s.success_ci95.1,
            s.reach_rate,
            s.median_final_distance_px,
            s.trigger_rate,
            s.invalid_rollouts,
            s.crop_hit_rate.map_or("-".into(), |h| format!("{h:.2}")),
            cost
        );
    }
    t
}

/// What the AtVLA model did on one frame with refinement forced.
struct Looked {
    seed: u64,
    /// The frame's step in the expert's episode (the frame just before the final move).
    step: usize,
    u: Option<f64>,
    box_original: Option<PixelBox>,
    invalid: Option<String>,
    target: PixelBox,
    button_in_crop: Option<bool>,
}

/// The frame of episode `seed` where the scripted expert hovers over the plate's centre, about
/// to make its final move: the frame on which looking closer decides (the first frame if the
/// expert never pauses).
fn decisive_frame(seed: u64) -> Result<(atvla_sim::SimFrame, String, usize)> {
    let mut env = Env::new(seed);
    let mut expert = atvla_sim::expert::Expert::new(seed, ExpertConfig::default());
    let mut obs = env.observe();
    for _ in 0..atvla_sim::env::MAX_STEPS {
        let a = expert.act(env.scene(), env.effector());
        if matches!(expert.phase(), atvla_sim::expert::Phase::Pause(_)) {
            return Ok((obs, env.instruction().to_string(), env.steps()));
        }
        let r = env.step(a)?;
        if r.done {
            break;
        }
        obs = r.obs;
    }
    let env = Env::new(seed);
    Ok((env.observe(), env.instruction().to_string(), 0))
}

/// The first frame of episode `seed`.
fn first_frame(seed: u64) -> Result<(atvla_sim::SimFrame, String)> {
    let env = Env::new(seed);
    Ok((env.observe(), env.instruction().to_string()))
}

/// The tabletop preset for a model directory that does not describe itself (the models
/// committed before policy directories carried `embodiment.json`), else `None`: the directory's
/// own embodiment.
fn fallback_embodiment(dir: &Path) -> Result<Option<String>> {
    let described = atvla_embodiment::policy_dir::PolicyDir::open(dir)
        .with_context(|| format!("reading {}", dir.display()))?;
    Ok(described.is_none().then(|| "tabletop".to_string()))
}

fn load(dir: &Path) -> Result<(Pi0Model, PromptTokenizer)> {
    crate::policy_load::model_and_tokenizer(
        dir,
        None,
        PromptStyle::OpenPi,
        DType::F32,
        &Device::Cpu,
    )
}

/// look_seed{S}.png for the decisive frame of episode `seed`: the rollout saliency over the 448
/// frame with the chosen window (white) and b^gt (green); the crop as re-encoded at 224; the
/// same region of the 224 base view the policy saw, enlarged alike (what looking closer adds).
fn look_once(dir: &Path, seed: u64, out: &Path) -> Result<Looked> {
    let (model, tok) = load(dir)?;
    let (size, grid) = (model.cfg.vision.image_size, model.cfg.vision.grid());
    let emb = atvla_embodiment::Embodiment::load("tabletop")?;
    let (emb, _) = crate::policy_load::with_norm_stats(emb, None, dir)?;
    let knobs = KnobArgs {
        force_refine: true,
        ..KnobArgs::default()
    }
    .resolve(emb.atvla())?;
    let policy = AtvlaPolicy::new(
        model,
        Some(tok),
        PolicyConfig {
            return_saliency: true,
            ..knobs.policy_config(Mode::Atvla, seed)
        },
    )?;
    let (obs, prompt, step) = decisive_frame(seed)?;
    let raw: Vec<f64> = obs.state.iter().map(|&v| v as f64).collect();
    let state = emb.state(raw)?;
    let img = obs.image.clone();
    let o = policy.infer(&Observation {
        images: vec![Some(img.clone())],
        state: state.model.clone(),
        prompt,
        crop: None,
    })?;
    let d = &o.diagnostics;
    let (base, geom) = resize_with_pad(&img, size, size)?;
    let mut panels = Vec::new();
    if let Some((_, map)) = d.saliency.iter().flatten().find(|(c, _)| *c == 0) {
        let chosen = d.crop.map(|c| c.box_original);
        let mut over = overlay_saliency(&img, &map.values, grid, &geom, chosen, 0.55)?;
        let target = obs.task_box.normalized(over.width, over.height);
        atvla_eval::filmstrip::draw_box(&mut over, target, GREEN);
        panels.push(over);
    }
    if let Some((b, bi)) = d.crop.map(|c| (c.box_original, c.box_input)) {
        let crop = crop_and_resize(&img, b, size)?.to_u8();
        let base_u8 = base.to_u8();
        let same = crop_and_resize(&base_u8, bi, size)?.to_u8();
        // Side by side at the 448 frame's height.
        let pad = |p: RgbImage| -> Result<RgbImage> {
            let mut c = RgbImage::filled(img.height, img.width, [255, 255, 255])?;
            for r in 0..p.height.min(c.height) {
                let n = p.width.min(c.width) * 3;
                c.data[r * c.width * 3..r * c.width * 3 + n]
                    .copy_from_slice(&p.data[r * p.width * 3..r * p.width * 3 + n]);
            }
            Ok(c)
        };
        panels.push(pad(crop)?);
        panels.push(pad(same)?);
    }
    if !panels.is_empty() {
        to_png(
            &grid_of(&[panels])?,
            out.join(format!("look_seed{seed}.png")),
        )?;
    }
    let button = Env::new(seed).scene().detail_point();
    Ok(Looked {
        seed,
        step,
        u: d.uncertainty,
        box_original: d.crop.map(|c| c.box_original),
        invalid: d.invalid_reason.as_ref().map(|r| r.to_string()),
        target: obs.task_box,
        button_in_crop: d
            .crop
            .map(|c| atvla_eval::closed_loop::box_contains(c.box_normalized, button)),
    })
}

/// The norm of each patch token of the vision tower's residual stream before its final
/// LayerNorm (where high-norm artefacts appear, paper §"Register tokens"), scaled to [0, 1].
fn patch_norms(model: &Pi0Model, img: &RgbImage) -> Result<Vec<f32>> {
    let s = model.cfg.vision.image_size;
    let (f, _) = resize_with_pad(img, s, s)?;
    let x = Tensor::from_vec(f.data, (1, 3, s, s), &model.device)?;
    let out = model.encoder.vision.forward(&x, model.kernels)?;
    let nr = model.cfg.vision.num_registers;
    let n = out.pre_norm.dim(1)?;
    let patches = out.pre_norm.narrow(1, nr, n - nr)?;
    let norms: Vec<f32> = patches.sqr()?.sum(2)?.sqrt()?.flatten_all()?.to_vec1()?;
    let (lo, hi) = norms
        .iter()
        .fold((f32::INFINITY, f32::NEG_INFINITY), |(a, b), &v| {
            (a.min(v), b.max(v))
        });
    let span = (hi - lo).max(1e-12);
    Ok(norms.iter().map(|v| (v - lo) / span).collect())
}

/// artifacts.png: the patch-norm map of the π0 model (left) and the registers model (right) on
/// the same frame.
fn artifact_maps(pi0: &Path, regs: &Path, seed: u64, path: &Path) -> Result<()> {
    let (obs, _) = first_frame(seed)?;
    let img = obs.image;
    let mut panels = Vec::new();
    for dir in [pi0, regs] {
        let (model, _) = load(dir)?;
        let s = model.cfg.vision.image_size;
        let (_, geom) = resize_with_pad(&img, s, s)?;
        let map = patch_norms(&model, &img)?;
        panels.push(overlay_saliency(
            &img,
            &map,
            model.cfg.vision.grid(),
            &geom,
            None,
            0.7,
        )?);
    }
    to_png(&grid_of(&[panels])?, path)?;
    Ok(())
}

/// Rows of equally sized panels on a white background, 8 px apart.
fn grid_of(rows: &[Vec<RgbImage>]) -> Result<RgbImage> {
    let first = rows
        .first()
        .and_then(|r| r.first())
        .context("no panels to lay out")?;
    let (w, h, gap) = (first.width, first.height, 8);
    let cols = rows.iter().map(Vec::len).max().unwrap_or(0);
    let mut out = RgbImage::filled(
        rows.len() * (h + gap) - gap,
        cols * (w + gap) - gap,
        [255, 255, 255],
    )?;
    for (i, row) in rows.iter().enumerate() {
        for (k, p) in row.iter().enumerate() {
            if (p.width, p.height) != (w, h) {
                bail!("panels of different sizes");
            }
            for r in 0..h {
                let dst = ((i * (h + gap) + r) * out.width + k * (w + gap)) * 3;
                out.data[dst..dst + w * 3].copy_from_slice(&p.data[r * w * 3..(r + 1) * w * 3]);
            }
        }
    }
    Ok(out)
}

/// registers.png: for each model with registers (a row), where each register looks in the last
/// SigLIP block (its attention over the patches, scaled to its own range), on the same frame as
/// the other pictures, at half resolution.
fn register_maps(models: &[PathBuf], seed: u64, path: &Path) -> Result<()> {
    let (obs, _) = first_frame(seed)?;
    let img = obs.image;
    let mut rows = Vec::new();
    for dir in models {
        let (model, _) = load(dir)?;
        let s = model.cfg.vision.image_size;
        let (f, geom) = resize_with_pad(&img, s, s)?;
        let x = Tensor::from_vec(f.data, (1, 3, s, s), &model.device)?;
        let att: Vec<Vec<f32>> = model
            .encoder
            .vision
            .register_attention(&x, model.kernels)?
            .squeeze(0)?
            .to_vec2()?;
        let mut row = Vec::new();
        for a in att {
            let (lo, hi) = a
                .iter()
                .fold((f32::INFINITY, f32::NEG_INFINITY), |(l, h), &v| {
                    (l.min(v), h.max(v))
                });
            let span = (hi - lo).max(1e-12);
            let map: Vec<f32> = a.iter().map(|v| (v - lo) / span).collect();
            let over = overlay_saliency(&img, &map, model.cfg.vision.grid(), &geom, None, 0.7)?;
            row.push(atvla_eval::filmstrip::shrink(&over, 2));
        }
        rows.push(row);
    }
    to_png(&grid_of(&rows)?, path)?;
    Ok(())
}

/// success.png: success rate per row with its 95 % interval.
fn success_chart(rows: &[Row], path: &Path) -> Result<()> {
    const W: u32 = 900;
    const H: u32 = 360;
    let (left, right, top, bottom) = (64i64, 24i64, 36i64, 64i64);
    let mut img = image::RgbImage::from_pixel(W, H, BG);
    let (y_top, y_bot) = (top, H as i64 - bottom);
    let py = |v: f64| y_bot - (v.clamp(0.0, 1.0) * (y_bot - y_top) as f64).round() as i64;
    for k in 0..=4 {
        let f = k as f64 / 4.0;
        line(&mut img, (left, py(f)), (W as i64 - right, py(f)), GRID);
        let l = format!("{:.2}", f);
        text(&mut img, left - 8 - 8 * l.len() as i64, py(f) - 4, &l);
    }
    line(&mut img, (left, y_top), (left, y_bot), AXIS);
    line(&mut img, (left, y_bot), (W as i64 - right, y_bot), AXIS);
    text(
        &mut img,
        left,
        12,
        "closed-loop success, 95 % Wilson interval",
    );
    let slot = (W as i64 - right - left) / rows.len().max(1) as i64;
    let bar = Rgb([31, 119, 180]);
    let whisker = Rgb([214, 39, 40]);
    for (i, r) in rows.iter().enumerate() {
        let x0 = left + i as i64 * slot + slot / 4;
        let x1 = x0 + slot / 2;
        let s = &r.summary;
        for x in x0..x1 {
            for y in py(s.success_rate)..y_bot {
                put(&mut img, x, y, bar);
            }
        }
        let xc = (x0 + x1) / 2;
        let (lo, hi) = (py(s.success_ci95.0), py(s.success_ci95.1));
        line(&mut img, (xc, hi), (xc, lo), whisker);
        line(&mut img, (xc - 6, hi), (xc + 6, hi), whisker);
        line(&mut img, (xc - 6, lo), (xc + 6, lo), whisker);
        let name: String = r.key.chars().take((slot / 8) as usize).collect();
        text(&mut img, xc - 4 * name.len() as i64, y_bot + 10, &name);
        let v = format!("{:.2}", s.success_rate);
        text(&mut img, xc - 4 * v.len() as i64, y_bot + 26, &v);
    }
    img.save(path)
        .with_context(|| format!("writing {}", path.display()))
}

/// uncertainty.png: the histogram of `U_t` over AtVLA's closed-loop calls, τ marked.
fn histogram(us: &[f64], tau: f64, path: &Path) -> Result<()> {
    const W: u32 = 900;
    const H: u32 = 320;
    const BINS: usize = 30;
    let (left, right, top, bottom) = (64i64, 24i64, 36i64, 40i64);
    let mut img = image::RgbImage::from_pixel(W, H, BG);
    let hi = us.iter().copied().fold(tau, f64::max).max(1e-12) * 1.05;
    let mut counts = [0usize; BINS];
    for &u in us {
        counts[((u / hi * BINS as f64) as usize).min(BINS - 1)] += 1;
    }
    let top_count = counts.iter().copied().max().unwrap_or(0).max(1);
    let (x_lo, x_hi, y_top, y_bot) = (left, W as i64 - right, top, H as i64 - bottom);
    let px = |u: f64| x_lo + (u / hi * (x_hi - x_lo) as f64).round() as i64;
    for k in 0..=4 {
        let f = k as f64 / 4.0;
        let y = y_bot - (f * (y_bot - y_top) as f64) as i64;
        line(&mut img, (x_lo, y), (x_hi, y), GRID);
        let l = format!("{}", (f * top_count as f64).round());
        text(&mut img, x_lo - 8 - 8 * l.len() as i64, y - 4, &l);
        let x = x_lo + (f * (x_hi - x_lo) as f64) as i64;
        let l = label(f * hi);
        text(&mut img, x - 4 * l.len() as i64, y_bot + 10, &l);
    }
    let bw = (x_hi - x_lo) / BINS as i64;
    for (b, &c) in counts.iter().enumerate() {
        let h = (c as f64 / top_count as f64 * (y_bot - y_top) as f64).round() as i64;
        for x in x_lo + b as i64 * bw + 1..x_lo + (b as i64 + 1) * bw {
            for y in y_bot - h..y_bot {
                put(&mut img, x, y, Rgb([31, 119, 180]));
            }
        }
    }
    line(&mut img, (x_lo, y_top), (x_lo, y_bot), AXIS);
    line(&mut img, (x_lo, y_bot), (x_hi, y_bot), AXIS);
    atvla_eval::scatter::dashed_vertical(
        &mut img,
        px(tau),
        y_top,
        y_bot,
        atvla_eval::scatter::TAU,
        1_000,
    );
    let above = us.iter().filter(|&&u| u > tau).count();
    let title = format!(
        "U_t over {} AtVLA calls; red: tau = {} ({} above)",
        us.len(),
        label(tau),
        above
    );
    text(&mut img, x_lo, 12, &title);
    img.save(path)
        .with_context(|| format!("writing {}", path.display()))
}

/// u_vs_distance.png: U_t of every call of the τ* row against the effector's distance to the
/// red plate's centre, fired calls in red, τ* dashed.
fn u_vs_distance(episodes: &[Episode], tau: f64, path: &Path) -> Result<()> {
    const W: u32 = 900;
    const H: u32 = 360;
    let (left, right, top, bottom) = (64i64, 24i64, 36i64, 40i64);
    let pts: Vec<(f64, f64, bool)> = episodes
        .iter()
        .flat_map(|e| &e.calls)
        .filter_map(|c| c.uncertainty.map(|u| (c.plate_distance_px, u, c.fired)))
        .collect();
    let mut img = image::RgbImage::from_pixel(W, H, BG);
    let x_hi = pts.iter().map(|p| p.0).fold(50.0, f64::max) * 1.02;
    let u_hi = pts.iter().map(|p| p.1).fold(tau, f64::max).max(1e-12) * 1.05;
    let (x0, x1, y0, y1) = (left, W as i64 - right, top, H as i64 - bottom);
    let px = |d: f64| x0 + (d / x_hi * (x1 - x0) as f64).round() as i64;
    let py = |u: f64| y1 - (u / u_hi * (y1 - y0) as f64).round() as i64;
    for k in 0..=4 {
        let f = k as f64 / 4.0;
        line(&mut img, (x0, py(f * u_hi)), (x1, py(f * u_hi)), GRID);
        let l = label(f * u_hi);
        text(&mut img, x0 - 8 - 8 * l.len() as i64, py(f * u_hi) - 4, &l);
        let l = format!("{:.0}", f * x_hi);
        text(&mut img, px(f * x_hi) - 4 * l.len() as i64, y1 + 10, &l);
    }
    line(&mut img, (x0, y0), (x0, y1), AXIS);
    line(&mut img, (x0, y1), (x1, y1), AXIS);
    let (blue, red) = (Rgb([31, 119, 180]), Rgb([214, 39, 40]));
    for &(d, u, fired) in &pts {
        let (cx, cy) = (px(d), py(u));
        for dx in -2..=2 {
            for dy in -2..=2 {
                put(&mut img, cx + dx, cy + dy, if fired { red } else { blue });
            }
        }
    }
    let yt = py(tau);
    let mut x = x0;
    while x < x1 {
        line(
            &mut img,
            (x, yt),
            ((x + 6).min(x1), yt),
            atvla_eval::scatter::TAU,
        );
        x += 12;
    }
    let title = format!(
        "U_t against the distance to the red plate's centre (px at 448), {} AtVLA calls at tau* = {}; red: fired",
        pts.len(),
        label(tau)
    );
    text(&mut img, x0, 12, &title);
    img.save(path)
        .with_context(|| format!("writing {}", path.display()))
}

/// One linear probe: which tokens, of which model, and its held-out R² per target (`None`
/// where the target is fixed by construction: the crop is centred on the plate).
pub(crate) struct Probe {
    pub model: String,
    pub features: &'static str,
    pub dims: usize,
    pub r2_plate: Option<f64>,
    pub r2_button_offset: f64,
}

/// Which frame of each seed the probes read.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub(crate) enum ProbeFrame {
    /// Where the scripted expert hovers over the plate's centre before its final move (the
    /// effector's crosshair and shadow over the plate): the frame on which looking closer decides.
    Decisive,
    /// The episode's first frame (the effector at its start, away from the plate as a rule).
    First,
}

/// Frames the probes read: one frame of this many seeds from the report's first seed
/// (more than a row's episodes: a 256-dimensional probe needs many more frames than 140).
pub(crate) const PROBE_FRAMES: u64 = 1000;

/// The fewest frames a 70 / 30 split with 5-fold λ selection is run on.
pub(crate) const MIN_PROBE_FRAMES: u64 = 20;

/// The frames' targets, in 448 px: the red plate's centre and the button's offset from it.
struct Probed {
    frame: RgbImage,
    plate: [f64; 2],
    offset: [f64; 2],
    /// b^gt padded and clipped as the crops of training and of the oracle row.
    crop_box: PixelBox,
}

/// Token indices of the `2 × 2` patches around the centre of a `g × g` grid (after `nr`
/// registers): where the button lies in a crop centred on the plate (b^gt's crop holds the
/// button within ±16 px of its centre, a patch is 28 px).
fn central_patches(g: usize, nr: usize) -> [usize; 4] {
    let (a, b) = (g / 2 - 1, g / 2);
    [(a, a), (a, b), (b, a), (b, b)].map(|(r, c)| nr + r * g + c)
}

/// Token indices of the `2 × 2` patches of the `s`-px base view whose corner is nearest the plate's
/// centre `plate` (in `frame_px`-px frame coordinates; the frame is square, resized without pad).
fn plate_patches(plate: [f64; 2], frame_px: f64, s: usize, patch: usize, nr: usize) -> [usize; 4] {
    let g = s / patch;
    let corner = |v: f64| -> usize {
        let c = (v * s as f64 / frame_px / patch as f64).round() as usize;
        c.clamp(1, g - 1)
    };
    let (cx, cy) = (corner(plate[0]), corner(plate[1]));
    [(cy - 1, cx - 1), (cy - 1, cx), (cy, cx - 1), (cy, cx)].map(|(r, c)| nr + r * g + c)
}

/// The crop's central `2·patch` square of pixels, luminance pooled `2 × 2`: a reference that
/// holds the button's offset linearly (its dark pixels' first moment), whatever a tower keeps.
fn central_pixels(img: &ImageF32, patch: usize) -> Vec<f64> {
    let (w, half) = (img.w, patch);
    let (lo, hi) = (w / 2 - half, w / 2 + half);
    let lum = |r: usize, c: usize| -> f64 {
        (0..3)
            .map(|ch| f64::from(img.data[(ch * img.h + r) * w + c]))
            .sum::<f64>()
            / 3.0
    };
    let mut v = Vec::with_capacity((hi - lo) * (hi - lo) / 4);
    for r in (lo..hi).step_by(2) {
        for c in (lo..hi).step_by(2) {
            v.push((lum(r, c) + lum(r + 1, c) + lum(r, c + 1) + lum(r + 1, c + 1)) / 4.0);
        }
    }
    v
}

/// The paper's register claim at this scale, and whether the crop holds what the base view
/// does not: linear probes of the red plate's position and of the button's offset from the
/// plate's centre (px) on one frame of each of `seeds` (`which`) (70 % to fit, 30 % to score). Base view
/// (224): register outputs, pooled patch tokens, the first patch token, for π0 and each model with
/// registers. b^gt's crop (re-encoded at 224, as the oracle row and training crop): the central
/// 2 × 2 patches' embeddings before the encoder and their tokens after it, for π0 and each model
/// trained with crops, and the crop's central pixels as the reference.
pub(crate) fn probe_rows(
    m: &Manifest,
    models: &Path,
    seeds: &[u64],
    which: ProbeFrame,
) -> Result<Vec<Probe>> {
    let mut out = Vec::new();
    if (seeds.len() as u64) < MIN_PROBE_FRAMES {
        return Ok(out);
    }
    let px = atvla_sim::scene::MAIN_SIZE as f64;
    let mut frames = Vec::with_capacity(seeds.len());
    for &seed in seeds {
        let env = Env::new(seed);
        let t = env.scene().target();
        let obs = match which {
            ProbeFrame::First => env.observe(),
            ProbeFrame::Decisive => decisive_frame(seed)?.0,
        };
        let frame = obs.image;
        let crop_box = env.scene().task_box().pad_clip(frame.width, frame.height);
        frames.push(Probed {
            frame,
            plate: [t.centre[0] * px, t.centre[1] * px],
            offset: [
                (t.button[0] - t.centre[0]) * px,
                (t.button[1] - t.centre[1]) * px,
            ],
            crop_box,
        });
    }
    let train = seeds.len() * 7 / 10;
    let plate: Vec<[f64; 2]> = frames.iter().map(|f| f.plate).collect();
    let offset: Vec<[f64; 2]> = frames.iter().map(|f| f.offset).collect();
    let row = |t: Tensor| -> Result<Vec<f64>> {
        Ok(t.flatten_all()?
            .to_vec1::<f32>()?
            .into_iter()
            .map(f64::from)
            .collect())
    };
    let mut pixels_done = false;
    for v in [Mode::Pi0, Mode::Registers, Mode::ExternalCrop, Mode::Atvla] {
        let Some(e) = m.models.iter().find(|e| e.variant == v) else {
            continue;
        };
        let (model, _) = load(&models.join(&e.dir))?;
        let vision = &model.encoder.vision;
        let s = model.cfg.vision.image_size;
        let nr = model.cfg.vision.num_registers;
        let base_view = v != Mode::ExternalCrop;
        let crop_view = v != Mode::Registers;
        let centre = central_patches(model.cfg.vision.grid(), nr);
        let idx = Tensor::new(&centre.map(|i| i as u32), &model.device)?;
        // Base view: registers, pooled patches, first patch; crop: embeddings, tokens; pixels.
        let mut feats: [Vec<Vec<f64>>; 7] = Default::default();
        for f in &frames {
            if base_view {
                let (x, _) = resize_with_pad(&f.frame, s, s)?;
                let x = Tensor::from_vec(x.data, (1, 3, s, s), &model.device)?;
                let tok = vision.forward(&x, model.kernels)?.tokens.squeeze(0)?;
                let n = tok.dim(0)?;
                if nr > 0 {
                    feats[0].push(row(tok.narrow(0, 0, nr)?)?);
                }
                feats[1].push(row(tok.narrow(0, nr, n - nr)?.mean(0)?)?);
                feats[2].push(row(tok.narrow(0, nr, 1)?)?);
                let near = plate_patches(f.plate, px, s, model.cfg.vision.patch_size, nr);
                let near = Tensor::new(&near.map(|i| i as u32), &model.device)?;
                feats[6].push(row(tok.index_select(&near, 0)?)?);
            }
            if crop_view {
                let c = crop_and_resize(&f.frame, f.crop_box, s)?;
                if !pixels_done {
                    feats[5].push(central_pixels(&c, model.cfg.vision.patch_size));
                }
                let x = Tensor::from_vec(c.data, (1, 3, s, s), &model.device)?;
                let emb = vision.patch_embeddings(&x)?.squeeze(0)?;
                let first = Tensor::new(&centre.map(|i| (i - nr) as u32), &model.device)?;
                feats[3].push(row(emb.index_select(&first, 0)?)?);
                let tok = vision.forward(&x, model.kernels)?.tokens.squeeze(0)?;
                feats[4].push(row(tok.index_select(&idx, 0)?)?);
            }
        }
        pixels_done |= !feats[5].is_empty();
        let names = [
            "base view: register outputs",
            "base view: pooled patch tokens",
            "base view: first patch token",
            "b^gt crop: central 2×2 patch embeddings (before the encoder)",
            "b^gt crop: central 2×2 patch tokens",
            "b^gt crop: central 56×56 px (luminance, pooled 2×2; no model)",
            "base view: the 2×2 patch tokens nearest the plate's centre",
        ];
        for (k, f) in feats.iter().enumerate() {
            if f.is_empty() {
                continue;
            }
            out.push(Probe {
                model: if k == 5 { "–" } else { v.name() }.to_string(),
                features: names[k],
                dims: f[0].len(),
                r2_plate: (k < 3 || k == 6).then(|| probe_r2(f, &plate, train)),
                r2_button_offset: probe_r2(f, &offset, train),
            });
        }
    }
    Ok(out)
}

/// `atvla demo probe`: the probe table of the models in `models` on `frames` frames.
pub(crate) fn print_probes(
    models: &Path,
    frames: u64,
    seed_start: Option<u64>,
    which: ProbeFrame,
) -> Result<()> {
    if frames < MIN_PROBE_FRAMES {
        bail!(
            "--frames must be at least {MIN_PROBE_FRAMES} (the probes fit on 70 % and score the rest)"
        );
    }
    let m = read_manifest(models)?;
    let start = seed_start.unwrap_or(m.eval_seed_start);
    let seeds: Vec<u64> = (start..start + frames).collect();
    println!("| model | features | dims | R² plate position | R² button offset |");
    println!("|---|---|---:|---:|---:|");
    for p in probe_rows(&m, models, &seeds, which)? {
        println!("{}", probe_line(&p));
    }
    Ok(())
}

/// One row of the probe table.
pub(crate) fn probe_line(p: &Probe) -> String {
    format!(
        "| {} | {} | {} | {} | {:.3} |",
        p.model,
        p.features,
        p.dims,
        p.r2_plate.map_or("–".to_string(), |r| format!("{r:.3}")),
        p.r2_button_offset
    )
}

/// `models/calibration/calibration.json`, when `atvla demo train` copied it there.
fn read_calibration(models: &Path) -> Option<serde_json::Value> {
    read_json(&models.join("calibration/calibration.json")).ok()
}

struct Report<'a> {
    m: &'a Manifest,
    rows: &'a [Row],
    tests: &'a [Test],
    tau: Option<f64>,
    us: &'a [f64],
    looks: &'a [Looked],
    probes: &'a [Probe],
    probe_frames: u64,
    calibration: Option<&'a serde_json::Value>,
    models: &'a Path,
    seed_start: u64,
}

fn markdown(r: &Report) -> String {
    let m = r.m;
    let n = r.rows.first().map_or(0, |x| x.summary.episodes as u64);
    let mut s = String::new();
    let _ = writeln!(
        s,
        "# AtVLA on the embedded tabletop: press the button on the red plate\n"
    );
    let _ = writeln!(
        s,
        "Models: `{}` ({} setting, seed {}; reproduced by `{}`). {} expert demonstrations; a \
         {}-parameter π0 of the published structure (`Pi0Config::demo`) trained from scratch \
         for {} updates, then each variant post-trained by the AtVLA curriculum with what it \
         lacks removed. Closed loop on held-out seeds {}..{} (the same seeds, paired, for every \
         row), replanning every h = 5 actions, through the policy path `atvla serve` runs. \
         Task, expectations and refutation criteria: docs/demo.md (written before training).\n",
        r.models.display(),
        m.setting,
        m.seed,
        m.command,
        m.demos,
        approx_params(&m.model),
        m.pretrain_steps,
        r.seed_start,
        r.seed_start + n,
    );
    s += &table(r.rows);
    let _ = writeln!(
        s,
        "\nSuccess: a press within 8 px (at 448) of the 4-px button (2 px at the policy's 224 \
         input). Reach: the episode ends with the effector over the red plate (coarse \
         localisation). Trigger rate: calls whose gate fired. Crop hit: refined calls whose crop \
         contains the button. Cost: policy wall time per environment step against π0's, on this \
         machine (±0.15 run to run). τ* = {}.\n",
        r.tau.map_or("-".into(), label)
    );
    let _ = writeln!(s, "![success](success.png)\n");
    let _ = writeln!(s, "## Paired tests\n");
    s += &tests_table(r.tests);
    s += &verdict(r);
    if let Some(t) = r.tau {
        let above = r.us.iter().filter(|&&u| u > t).count();
        let _ = writeln!(
            s,
            "\n## Uncertainty in closed loop\n\n{} calls of the τ* row, {} above τ* = {}.\n\n\
             ![U histogram](uncertainty.png)\n\n![U against distance](u_vs_distance.png)\n",
            r.us.len(),
            above,
            label(t)
        );
    }
    if let Some(c) = r.calibration {
        s += &calibration_section(c);
    }
    if !r.looks.is_empty() {
        let _ = writeln!(
            s,
            "## Where the AtVLA policy looks\n\nThe frame of each episode where the scripted \
             expert hovers over the plate's centre (the decisive one), refinement forced: the \
             rollout saliency over the 448 frame with the window the search chose (white) and \
             b^gt (green); the crop as re-encoded at 224; the same region of the 224 base view \
             the policy otherwise sees, enlarged alike.\n"
        );
        for l in r.looks {
            let _ = writeln!(
                s,
                "- seed {} (step {}): U_t = {}, window {}, b^gt [{:.0}, {:.0}, {:.0}, {:.0}], \
                 button in the crop: {}{}\n\n  ![look](look_seed{}.png)\n",
                l.seed,
                l.step,
                l.u.map_or("-".into(), label),
                l.box_original.map_or("none".into(), |b| format!(
                    "[{:.0}, {:.0}, {:.0}, {:.0}]",
                    b.x1, b.y1, b.x2, b.y2
                )),
                l.target.x1,
                l.target.y1,
                l.target.x2,
                l.target.y2,
                l.button_in_crop.map_or("-".into(), |h| h.to_string()),
                l.invalid
                    .as_ref()
                    .map_or(String::new(), |r| format!("; invalid rollout: {r}")),
                l.seed
            );
        }
    }
    if !r.probes.is_empty() {
        let _ = writeln!(
            s,
            "## What the vision tokens hold (linear probes)\n\nRidge probes on standardised \
             features (λ chosen by 5-fold cross-validation) fitted on the decisive frame (the expert hovering over the plate's centre) of 70 % of \
             {} held-out seeds and scored (R², mean over x and y; 0 is the mean's, 1 \
             perfect) on the other 30 %: the red plate's position and the button's offset from \
             the plate's centre, from the 224 base view and from b^gt's crop re-encoded at 224 \
             (the oracle row's crop; centred on the plate, so its position is not asked). The \
             pixel row is what the crop holds before any tower.\n\n\
             | model | features | dims | R² plate position | R² button offset |\n|---|---|---:|---:|---:|",
            r.probe_frames
        );
        for p in r.probes {
            let _ = writeln!(s, "{}", probe_line(p));
        }
        s.push('\n');
    } else if r.probe_frames < MIN_PROBE_FRAMES {
        let _ = writeln!(
            s,
            "## What the vision tokens hold (linear probes)\n\nNot run: {} probe frames \
             (`--probe-frames`), fewer than the {MIN_PROBE_FRAMES} a 70 / 30 split needs.\n",
            r.probe_frames
        );
    }
    let _ = writeln!(
        s,
        "## Patch norms without and with registers\n\nThe norm of every patch token before \
         SigLIP's final LayerNorm on the same frame, each map scaled to its own range: π0 \
         (left), π0 + registers (right). High-norm outliers are the artefacts registers are \
         meant to absorb.\n\n![artifacts](artifacts.png)\n\nWhere each of the 4 registers \
         looks in the last SigLIP block (its attention over the patches, each map scaled to its \
         own range), π0 + registers (top) and AtVLA (bottom), after training:\n\n\
         ![registers](registers.png)\n"
    );
    let _ = writeln!(
        s,
        "## Episodes\n\n`eval/<row>/`: summary.json, episodes.jsonl (every call's U_t, gate, \
         crop box, whether it holds the button, distance to the plate, time) and filmstrips of \
         the first {FILMSTRIPS} episodes (the frames each call saw, the crop box drawn when \
         refinement fired). `atvla eval sim` reproduces any row on other seeds \
         (`--seed-start`, `--episodes`; `--mode`, `--tau`, `--force-refine`, `--random-gate`, \
         `--crop`)."
    );
    s
}

/// The offline evidence `atvla calibrate` measured on the held-out demonstration episodes.
fn calibration_section(c: &serde_json::Value) -> String {
    let mut s =
        String::from("\n## Offline evidence (held-out demonstrations, `atvla calibrate`)\n\n");
    let f = |k: &str| c[k].as_f64().map_or("-".into(), |v| format!("{v:.4}"));
    let _ = writeln!(
        s,
        "{} held-out frames, refinement forced on each: mean e_base (K-mean) {}, e_crop {}, Δe \
         {}; τ* = {} (trigger rate {} under the 30 % budget, expected benefit {}).\n",
        c["samples"].as_u64().unwrap_or(0),
        f("mean_e_base"),
        f("mean_e_crop"),
        f("mean_delta_e"),
        f("tau"),
        f("trigger_rate"),
        f("expected_benefit"),
    );
    let ev = &c["gate_evidence"];
    let a = |k: &str| ev[k].as_f64().map_or("-".into(), |v| format!("{v:.3}"));
    let _ = writeln!(
        s,
        "AUROC of U_t for Δe > 0: {} (K-mean vs refined, as the gate decides), {} (one sample \
         vs the refined sample, like for like); 0.5 is chance.\n\n\
         | U decile | U range | frames | Δe as the gate decides [95 % CI] | Δe like for like [95 % CI] |\n|---:|---|---:|---|---|",
        a("auroc_gate"),
        a("auroc_one")
    );
    let ci = |v: &serde_json::Value| match (v[0].as_f64(), v[1].as_f64()) {
        (Some(lo), Some(hi)) => format!("[{lo:+.3}, {hi:+.3}]"),
        _ => "-".into(),
    };
    for (i, d) in ev["deciles"].as_array().into_iter().flatten().enumerate() {
        let _ = writeln!(
            s,
            "| {} | {:.3}–{:.3} | {} | {:+.3} {} | {} {} |",
            i + 1,
            d["u_lo"].as_f64().unwrap_or(f64::NAN),
            d["u_hi"].as_f64().unwrap_or(f64::NAN),
            d["samples"].as_u64().unwrap_or(0),
            d["delta_e_gate"].as_f64().unwrap_or(f64::NAN),
            ci(&d["delta_e_gate_ci95"]),
            d["delta_e_one"]
                .as_f64()
                .map_or("-".into(), |v| format!("{v:+.3}")),
            ci(&d["delta_e_one_ci95"]),
        );
    }
    let _ = writeln!(
        s,
        "\nExpected benefit E[Δe·1(U > τ)] against the trigger rate, with a random gate at the \
         same rate:\n\n| trigger rate | U gate | random gate |\n|---:|---:|---:|"
    );
    for p in ev["benefit_curve"]
        .as_array()
        .into_iter()
        .flatten()
        .step_by(2)
    {
        let _ = writeln!(
            s,
            "| {:.2} | {:+.4} | {:+.4} |",
            p[0].as_f64().unwrap_or(f64::NAN),
            p[1].as_f64().unwrap_or(f64::NAN),
            p[2].as_f64().unwrap_or(f64::NAN)
        );
    }
    s += "\n![U against Δe](calibration_u_vs_delta_e.png)\n\n";
    s
}

fn approx_params(c: &Pi0Config) -> String {
    match atvla::model::pi0::param_shapes(c, &Device::Cpu) {
        Ok(shapes) => {
            let n: usize = shapes
                .iter()
                .map(|(_, s)| s.iter().product::<usize>())
                .sum();
            format!("{:.2} M", n as f64 / 1e6)
        }
        Err(_) => "?".into(),
    }
}

/// What the rows say against the refutation criteria of docs/demo.md, in words.
fn verdict(r: &Report) -> String {
    let get = |k: &str| r.rows.iter().find(|x| x.key == k).map(|x| &x.summary);
    let mut s = String::from("\n");
    if let Some(p) = get("pi0") {
        if p.reach_rate < 0.9 {
            let _ = writeln!(
                s,
                "- **π0 ends over the red plate in {:.0} % of the episodes (< 90 %): the base did \
                 not learn the coarse part, so the rows below do not reach the precision question \
                 the task asks.**",
                100.0 * p.reach_rate
            );
        }
    }
    let disjoint = |x: &Summary, y: &Summary| {
        x.success_ci95.0 > y.success_ci95.1 || y.success_ci95.0 > x.success_ci95.1
    };
    if let (Some(o), Some(m4)) = (get("oracle"), get("pi0-mean4")) {
        let _ = writeln!(
            s,
            "- Oracle crop against π0 mean of 4: {:.2} vs {:.2}, 95 % intervals {}. {}",
            o.success_rate,
            m4.success_rate,
            if disjoint(o, m4) {
                "disjoint"
            } else {
                "overlapping"
            },
            if o.success_rate <= m4.success_rate {
                "The crop's detail is not usable at this scale: inconclusive, not a refutation."
            } else if disjoint(o, m4) {
                "Looking closer at the right place helps at this scale."
            } else {
                "Not resolved at this number of episodes."
            }
        );
    }
    let pair = |a: &str, b: &str| {
        let la = r.rows.iter().find(|x| x.key == a)?.label.clone();
        let lb = r.rows.iter().find(|x| x.key == b)?.label.clone();
        r.tests.iter().find(|t| t.a == la && t.b == lb)
    };
    for (b, what) in [
        ("atvla-never", "the same policy with the gate closed"),
        ("pi0-mean4", "π0's mean of 4"),
        ("atvla-random", "a random gate at the same trigger rate"),
    ] {
        if let Some(t) = pair("atvla", b) {
            let p = &t.paired;
            let _ = writeln!(
                s,
                "- AtVLA at τ* against {what}: {:+.3} ({} vs {} discordant episodes, 95 % CI \
                 [{:+.3}, {:+.3}], exact McNemar p = {:.4}): {}.",
                p.difference,
                p.only_a,
                p.only_b,
                p.difference_ci95.0,
                p.difference_ci95.1,
                p.p_value,
                if p.p_value <= 0.05 && p.difference > 0.0 {
                    "better"
                } else if p.p_value <= 0.05 {
                    "worse"
                } else {
                    "no significant difference"
                }
            );
        }
    }
    let refuted_gate = pair("atvla", "atvla-never")
        .is_some_and(|t| !(t.paired.p_value <= 0.05 && t.paired.difference > 0.0));
    let refuted_u = pair("atvla", "atvla-random")
        .is_some_and(|t| !(t.paired.p_value <= 0.05 && t.paired.difference > 0.0));
    let reach = get("pi0").map(|p| p.reach_rate);
    let never_fired = get("atvla").is_some_and(|t| t.trigger_rate == 0.0);
    let _ = writeln!(
        s,
        "\nAgainst the criteria fixed before training: {}\n",
        match (refuted_gate, refuted_u) {
            _ if reach.is_some_and(|r| r < 0.9) => format!(
                "π0 ends over the plate in {:.0} % of the episodes, below the 90 % the test needs: \
                 the base did not learn the coarse part, so the gating claim is neither supported \
                 nor refuted here (the comparisons above are reported as measured).",
                100.0 * reach.unwrap_or(0.0)
            ),
            _ if never_fired => "the calibrated gate never fired in closed loop, so AtVLA at τ* \
                                 is its gate-closed policy: the gating claim is not supported \
                                 at this scale."
                .to_string(),
            (false, false) => "gated refinement beats the closed gate and the random gate: the \
                               gating claim holds at this scale."
                .to_string(),
            (true, _) => "AtVLA at τ* is not significantly better than with its gate closed: \
                          the gating claim is refuted at this scale."
                .to_string(),
            (false, true) => "AtVLA at τ* beats the closed gate, but U is not significantly \
                              better than a random gate at the same rate: the claim that U \
                              chooses when to look is refuted at this scale."
                .to_string(),
        }
    );
    if let Some(t) = get("atvla") {
        if !(0.15..=0.45).contains(&t.trigger_rate) {
            let _ = writeln!(
                s,
                "(The τ* row's closed-loop trigger rate, {:.2}, is outside the 15–45 % the \
                 design asks for.)\n",
                t.trigger_rate
            );
        }
    }
    s
}

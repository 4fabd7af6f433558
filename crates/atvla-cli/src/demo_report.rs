//! `atvla demo`: the closed-loop report of the demo models (`demo/models`, written by `atvla
//! demo train`): each of the paper's four variants on the same held-out tabletop seeds through
//! `atvla demo eval` (the path `atvla serve` runs), the scripted expert as the reference, and
//! OUT/report.md with its pictures — success with 95 % intervals, U against τ, where the AtVLA
//! policy looks and what it crops, and the vision tower's patch-norm maps without and with
//! registers.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use atvla::data::image::{
    crop_and_resize, overlay_saliency, resize_with_pad, to_png, ImageU8, PixelBox,
};
use atvla::data::tokenizer::{PromptStyle, PromptTokenizer};
use atvla::model::Pi0Model;
use atvla::policy::atvla::{AtvlaPolicy, Mode, Observation, PolicyConfig};
use atvla::Pi0Config;
use atvla_demo::closed_loop::rgb;
use atvla_demo::{evaluate, Episode, ExpertController, LoopConfig, Summary};

use crate::knobs::KnobArgs;
use atvla_sim::env::Env;
use atvla_sim::expert::ExpertConfig;
use atvla_train::curriculum::Variant;
use atvla_train::plot::{label, line, put, text, AXIS, BG, GRID};
use candle_core::{DType, Device, Tensor};
use image::{Rgb, RgbImage};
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
    pub variant: Variant,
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
    /// Report directory: report.md, PNGs, eval/<variant>/.
    #[arg(long, default_value = "demo-report")]
    out: PathBuf,
    /// Episodes per variant (default: the manifest's).
    #[arg(long)]
    episodes: Option<u64>,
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

fn read_episodes(p: &Path) -> Result<Vec<Episode>> {
    let text = std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?;
    text.lines()
        .filter(|l| !l.trim().is_empty())
        .enumerate()
        .map(|(i, l)| {
            serde_json::from_str(l).with_context(|| format!("{} line {}", p.display(), i + 1))
        })
        .collect()
}

/// One row of the success table.
struct Row {
    name: String,
    steps: Option<u64>,
    summary: Summary,
    episodes: Vec<Episode>,
}

pub fn run(a: ReportArgs) -> Result<()> {
    let m = read_manifest(&a.models)?;
    let episodes = a.episodes.unwrap_or(m.eval_episodes);
    if episodes == 0 {
        bail!("--episodes must be at least 1");
    }
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    let seeds: Vec<u64> = (m.eval_seed_start..m.eval_seed_start + episodes).collect();
    let mut rows = Vec::new();
    for e in &m.models {
        let dir = a.models.join(&e.dir);
        let eval = a.out.join("eval").join(e.variant.name());
        let mut args = vec![
            "demo".to_string(),
            "eval".into(),
            "--checkpoint".into(),
            dir.display().to_string(),
            "--out".into(),
            eval.display().to_string(),
            "--episodes".into(),
            episodes.to_string(),
            "--seed-start".into(),
            m.eval_seed_start.to_string(),
            "--mode".into(),
            e.variant.name().into(),
            "--max-filmstrips".into(),
            FILMSTRIPS.to_string(),
        ];
        if let Some(t) = e.tau {
            args.extend(["--tau".into(), t.to_string()]);
        }
        if a.no_progress {
            args.push("--no-progress".into());
        }
        eprintln!("== {}: atvla {}", e.variant.name(), args.join(" "));
        crate::run_argv(&args).with_context(|| format!("evaluating {}", dir.display()))?;
        rows.push(Row {
            name: e.variant.name().to_string(),
            steps: Some(e.curriculum_steps),
            summary: read_json(&eval.join("summary.json"))?,
            episodes: read_episodes(&eval.join("episodes.jsonl"))?,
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
        name: "expert (scripted, privileged)".into(),
        steps: None,
        summary,
        episodes: eps,
    });

    success_chart(&rows, &a.out.join("success.png"))?;
    let atvla = m.models.iter().find(|e| e.variant == Variant::Atvla);
    let tau = atvla.and_then(|e| e.tau);
    let us: Vec<f64> = rows
        .iter()
        .find(|r| r.name == Variant::Atvla.name())
        .map(|r| {
            r.episodes
                .iter()
                .flat_map(|e| &e.calls)
                .filter_map(|c| c.uncertainty)
                .collect()
        })
        .unwrap_or_default();
    if let Some(t) = tau {
        histogram(&us, t, &a.out.join("uncertainty.png"))?;
    }
    let look = match atvla {
        Some(e) => Some(look_once(&a.models.join(&e.dir), seeds[0], &a.out)?),
        None => None,
    };
    let with = |v: Variant| m.models.iter().find(|e| e.variant == v);
    if let (Some(p), Some(r)) = (with(Variant::Pi0), with(Variant::Registers)) {
        artifact_maps(
            &a.models.join(&p.dir),
            &a.models.join(&r.dir),
            seeds[0],
            &a.out.join("artifacts.png"),
        )?;
    }
    let with_registers: Vec<PathBuf> = [Variant::Registers, Variant::Atvla]
        .iter()
        .filter_map(|&v| with(v))
        .map(|e| a.models.join(&e.dir))
        .collect();
    if !with_registers.is_empty() {
        register_maps(&with_registers, seeds[0], &a.out.join("registers.png"))?;
    }
    let md = markdown(&m, &rows, tau, &us, look.as_ref(), &a);
    std::fs::write(a.out.join("report.md"), &md)?;
    let js: BTreeMap<&str, &Summary> = rows.iter().map(|r| (r.name.as_str(), &r.summary)).collect();
    std::fs::write(a.out.join("summary.json"), serde_json::to_vec_pretty(&js)?)?;
    print!("{}", table(&rows));
    println!("wrote {}", a.out.join("report.md").display());
    Ok(())
}

fn table(rows: &[Row]) -> String {
    let base = rows.first().map(|r| r.summary.secs_per_step).unwrap_or(0.0);
    let mut t = String::from(
        "| variant | post-training updates | episodes | success | 95 % CI | median final distance to the dot (px at 448) | trigger rate | refined | policy s/step | cost vs π0 |\n\
         |---|---:|---:|---:|---|---:|---:|---:|---:|---:|\n",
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
            "| {} | {} | {} | {:.3} | [{:.3}, {:.3}] | {:.1} | {:.3} | {:.3} | {:.4} | {} |",
            r.name,
            r.steps.map_or("-".into(), |n| n.to_string()),
            s.episodes,
            s.success_rate,
            s.success_ci95.0,
            s.success_ci95.1,
            s.median_final_distance_px,
            s.trigger_rate,
            s.refine_rate,
            s.secs_per_step,
            cost
        );
    }
    t
}

/// What the AtVLA model did on the first frame of the first held-out episode, refinement forced.
struct Looked {
    u: Option<f64>,
    /// The camera the crop came from (0 top view, 1 wrist).
    view: Option<usize>,
    box_original: Option<PixelBox>,
    invalid: Option<String>,
    target: [f32; 4],
}

/// The first frame of episode `seed` as the policy's observation.
fn first_frame(seed: u64) -> Result<(atvla_sim::env::Observation, String)> {
    let env = Env::new(seed);
    Ok((env.observe(), env.instruction().to_string()))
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

/// saliency_cam{0,1}.png (the rollout over each camera's original frame, the chosen box drawn
/// on its view, the ground-truth box on the top view) and crop.png (the crop as re-encoded at
/// 224), as `atvla look` writes them.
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
            ..knobs.policy_config(Mode::Atvla, 0)
        },
    )?;
    let (obs, prompt) = first_frame(seed)?;
    let raw: Vec<f64> = obs.state.iter().map(|&v| v as f64).collect();
    let state = emb.state(raw)?;
    let images = [rgb(&obs, false)?, rgb(&obs, true)?];
    let o = policy.infer(&Observation {
        images: images.iter().cloned().map(Some).collect(),
        state: state.model.clone(),
        prompt,
        external_box: None,
        crop_camera: 0,
    })?;
    let d = &o.diagnostics;
    // Every camera's saliency (the window search picks the view), the chosen box on its view,
    // the ground-truth box on the top view.
    for (cam, map) in d.saliency.iter().flatten() {
        let img = &images[*cam];
        let (_, geom) = resize_with_pad(img, size, size)?;
        let boxed = (d.view == Some(*cam)).then_some(d.box_original).flatten();
        let mut over = overlay_saliency(img, &map.values, grid, &geom, boxed, 0.55)?;
        if *cam == 0 {
            let (w, h) = (over.w as f32, over.h as f32);
            let [x1, y1, x2, y2] = obs.task_box;
            atvla_demo::filmstrip::draw_box(&mut over, [x1 / w, y1 / h, x2 / w, y2 / h], GREEN);
        }
        to_png(&over, out.join(format!("saliency_cam{cam}.png")))?;
    }
    if let (Some(cam), Some(b)) = (d.view, d.box_original) {
        to_png(
            &crop_and_resize(&images[cam], b, size)?.to_u8(),
            out.join("crop.png"),
        )?;
    }
    Ok(Looked {
        u: d.uncertainty,
        view: d.view,
        box_original: d.box_original,
        invalid: d.invalid_reason.as_ref().map(|r| r.to_string()),
        target: obs.task_box,
    })
}

/// The norm of each patch token of the vision tower's residual stream before its final
/// LayerNorm (where high-norm artefacts appear, paper §"Register tokens"), scaled to [0, 1].
fn patch_norms(model: &Pi0Model, img: &ImageU8) -> Result<Vec<f32>> {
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
    let img = rgb(&obs, false)?;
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
fn grid_of(rows: &[Vec<ImageU8>]) -> Result<ImageU8> {
    let first = rows
        .first()
        .and_then(|r| r.first())
        .context("no panels to lay out")?;
    let (w, h, gap) = (first.w, first.h, 8);
    let cols = rows.iter().map(Vec::len).max().unwrap_or(0);
    let mut out = ImageU8::filled(
        rows.len() * (h + gap) - gap,
        cols * (w + gap) - gap,
        [255, 255, 255],
    )?;
    for (i, row) in rows.iter().enumerate() {
        for (k, p) in row.iter().enumerate() {
            if (p.w, p.h) != (w, h) {
                bail!("panels of different sizes");
            }
            for r in 0..h {
                let dst = ((i * (h + gap) + r) * out.w + k * (w + gap)) * 3;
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
    let img = rgb(&obs, false)?;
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
            row.push(atvla_demo::filmstrip::shrink(&over, 2));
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
    let mut img = RgbImage::from_pixel(W, H, BG);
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
        let name: String = r.name.chars().take((slot / 8) as usize).collect();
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
    let mut img = RgbImage::from_pixel(W, H, BG);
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
    atvla_train::scatter::dashed_vertical(
        &mut img,
        px(tau),
        y_top,
        y_bot,
        atvla_train::scatter::TAU,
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

fn markdown(
    m: &Manifest,
    rows: &[Row],
    tau: Option<f64>,
    us: &[f64],
    look: Option<&Looked>,
    a: &ReportArgs,
) -> String {
    let mut s = String::new();
    let _ = writeln!(s, "# AtVLA on the embedded tabletop\n");
    let _ = writeln!(
        s,
        "Models: `{}` ({} setting, seed {}; reproduced by `{}`). {} expert demonstrations; a \
         {}-parameter π0 of the published structure (`Pi0Config::demo`) trained from scratch \
         for {} updates, then each variant post-trained by the AtVLA curriculum with what it \
         lacks removed. Closed loop on held-out seeds {}..{}, replanning every h = 5 actions, \
         through the policy path `atvla serve` runs.\n",
        a.models.display(),
        m.setting,
        m.seed,
        m.command,
        m.demos,
        approx_params(&m.model),
        m.pretrain_steps,
        m.eval_seed_start,
        m.eval_seed_start + rows.first().map_or(0, |r| r.summary.episodes as u64),
    );
    s += &table(rows);
    let _ = writeln!(
        s,
        "\nSuccess is a touch within 4 px (at 448) of the target's 3-px dot (1.5 px at the \
         policy's 224 input). `external-crop` crops every call at the frame's ground-truth \
         task box (an oracle detector); `atvla` refines when U_t > τ = {}, with the crop its \
         own attention rollout chose. Cost is policy wall time per environment step relative \
         to π0, on this machine.\n",
        tau.map_or("-".into(), label)
    );
    let _ = writeln!(s, "![success](success.png)\n");
    s += &verdict(rows);
    if tau.is_some() {
        let above = tau.map_or(0, |t| us.iter().filter(|&&u| u > t).count());
        let _ = writeln!(
            s,
            "\n## Uncertainty against τ\n\n{} AtVLA calls, {} above τ (closed loop; τ was \
             calibrated on held-out demonstration episodes under a 30 % trigger budget).\n\n\
             ![U histogram](uncertainty.png)\n",
            us.len(),
            above
        );
    }
    if let Some(l) = look {
        let _ = writeln!(
            s,
            "## Where the AtVLA policy looks\n\nFirst frame of seed {}, refinement forced: the \
             rollout saliency over each camera's original frame (top view 448², wrist 128²), \
             the crop the window search chose (box, on its camera), the ground-truth task box \
             (green, top view). U_t = {}; crop {}; ground truth [{:.0}, {:.0}, {:.0}, {:.0}] \
             on the top view.{}\n\n\
             ![saliency, top view](saliency_cam0.png) ![saliency, wrist](saliency_cam1.png) \
             ![crop](crop.png)\n",
            m.eval_seed_start,
            l.u.map_or("-".into(), label),
            match (l.view, l.box_original) {
                (Some(v), Some(b)) => format!(
                    "[{:.0}, {:.0}, {:.0}, {:.0}] on the {} camera",
                    b.x1,
                    b.y1,
                    b.x2,
                    b.y2,
                    if v == 0 { "top-view" } else { "wrist" }
                ),
                _ => "none".into(),
            },
            l.target[0],
            l.target[1],
            l.target[2],
            l.target[3],
            l.invalid
                .as_ref()
                .map_or(String::new(), |r| format!(" Invalid rollout: {r}."))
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
        "## Episodes\n\n`eval/<variant>/`: summary.json, episodes.jsonl (every call's U_t, \
         gate, crop box, time) and filmstrips of the first {FILMSTRIPS} episodes (the frames \
         each call saw, the crop box drawn when refinement fired)."
    );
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

/// What the table says about the paper's claims, in words: differences whose 95 % intervals
/// overlap are called unresolved.
fn verdict(rows: &[Row]) -> String {
    let get = |n: &str| rows.iter().find(|r| r.name == n).map(|r| &r.summary);
    let mut s = String::from("\n");
    let Some(base) = get(Variant::Pi0.name()) else {
        return s;
    };
    for v in [Variant::Registers, Variant::ExternalCrop, Variant::Atvla] {
        let Some(o) = get(v.name()) else { continue };
        let d = 100.0 * (o.success_rate - base.success_rate);
        let overlap =
            o.success_ci95.0 <= base.success_ci95.1 && base.success_ci95.0 <= o.success_ci95.1;
        let _ = writeln!(
            s,
            "- {} vs π0: {:+.1} points of success ({}), median final distance {:.1} vs {:.1} px.",
            v.name(),
            d,
            if overlap {
                "the 95 % intervals overlap: not resolved at this number of episodes"
            } else if d > 0.0 {
                "better, intervals disjoint"
            } else {
                "worse, intervals disjoint"
            },
            o.median_final_distance_px,
            base.median_final_distance_px
        );
    }
    s
}

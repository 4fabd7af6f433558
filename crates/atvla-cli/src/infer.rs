//! `atvla infer`: base π0 sampling on a prepared inputs file (the golden fixtures' format,
//! `atvla::data::batch`), each phase timed, the chunk printed and optionally written, and mapped
//! to robot actions by an embodiment.

use std::collections::HashMap;
use std::path::PathBuf;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use atvla::data::batch::{load_inputs, BatchInputs};
use atvla::data::tokenizer::{PromptStyle, PromptTokenizer};
use atvla::model::{Pi0Model, PrefillOptions, SampleOptions};
use atvla_embodiment::{Embodiment, NormStats};
use candle_core::{DType, Device, Tensor};

use crate::device::DeviceArg;
use crate::{DTypeArg, StyleArg};

/// Base π0 sampling on a prepared inputs file (no gate, no crop: τ, D_tr, h and K do not apply).
#[derive(clap::Args, Debug)]
pub struct InferArgs {
    /// Policy directory: model.safetensors + atvla.json or LeRobot's config.json.
    #[arg(long)]
    checkpoint: PathBuf,
    /// Inputs safetensors (tensor names: see `atvla::data::batch`).
    #[arg(long)]
    inputs: PathBuf,
    /// Where to write `actions` [B, H, A] (f32 safetensors; with --embodiment also
    /// `robot_actions` [B, H, action_dim]).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Fixed noise [B, H, A] (overrides `inputs.noise`).
    #[arg(long)]
    noise: Option<PathBuf>,
    /// Seed for the sampler noise when none is given.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    #[arg(long, value_enum, default_value_t = DTypeArg::F32)]
    dtype: DTypeArg,
    /// Where the model runs: cpu, cuda or cuda:N (CUDA needs a build with `--features cuda`).
    #[arg(long, default_value = "cpu")]
    device: DeviceArg,
    /// Prompt text (needs --tokenizer); otherwise `inputs.lang_tokens` is used.
    #[arg(long)]
    prompt: Option<String>,
    #[arg(long)]
    tokenizer: Option<PathBuf>,
    #[arg(long, value_enum, default_value_t = StyleArg::Openpi)]
    prompt_style: StyleArg,
    /// Also map the actions to robot space with this embodiment (preset or JSON file). Only its
    /// action dims, norm stats (its own, --norm-stats, or found in CHECKPOINT), delta mask and
    /// transform are used, on the inputs file's state unnormalised; its τ, D_tr, h and K do not
    /// apply to base sampling.
    #[arg(long)]
    embodiment: Option<String>,
    /// openpi norm_stats.json for --embodiment.
    #[arg(long, requires = "embodiment")]
    norm_stats: Option<PathBuf>,
    /// Run the whole inference this many times (benchmarks report every run).
    #[arg(long, default_value_t = 1)]
    repeat: usize,
    /// Write per-run phase times and peak memory as JSON.
    #[arg(long)]
    report: Option<PathBuf>,
}

pub fn run(a: InferArgs) -> Result<()> {
    let embodiment = embodiment_of(&a)?;
    let dtype = a.dtype.dtype();
    let dev = a.device.open()?;
    let t0 = Instant::now();
    let model = Pi0Model::from_dir(&a.checkpoint, dtype, &dev)
        .with_context(|| format!("loading {}", a.checkpoint.display()))?;
    let load_s = t0.elapsed().as_secs_f64();
    let cfg = model.cfg.clone();
    let tok = match (&a.tokenizer, &a.prompt) {
        (Some(p), Some(_)) => Some(PromptTokenizer::from_file(
            p,
            cfg.max_token_len,
            PromptStyle::from(a.prompt_style),
        )?),
        (None, Some(_)) => bail!("--prompt needs --tokenizer tokenizer.json"),
        _ => None,
    };
    let tok_ref = tok.as_ref().zip(a.prompt.as_deref());
    let batch = load_inputs(&a.inputs, &cfg, tok_ref, &dev)
        .with_context(|| format!("reading {}", a.inputs.display()))?;
    let noise = noise_of(&a, &model, &batch)?;
    let mut runs = Vec::new();
    let mut actions = None;
    for run in 0..a.repeat.max(1) {
        let (times, out) = timed_sample(&model, &batch, &noise)?;
        println!("run {run}: {}", times.line(cfg.num_steps));
        runs.push(times.json());
        actions = Some(out);
    }
    let actions = actions.context("no run")?;
    let rows = actions.to_vec3::<f32>()?;
    print_chunks(&rows, cfg.max_action_dim);
    let peak = atvla_train::metrics::peak_rss_bytes();
    println!(
        "load {load_s:.3} s | peak RSS {}",
        peak.map(|b| format!("{:.2} GiB", b as f64 / (1u64 << 30) as f64))
            .unwrap_or_else(|| "n/a".into())
    );
    if let Some(path) = &a.report {
        let j = serde_json::json!({
            "checkpoint": a.checkpoint.display().to_string(),
            "dtype": format!("{dtype:?}"),
            "device": a.device.to_string(),
            "threads": std::env::var("RAYON_NUM_THREADS").ok(),
            "load_s": load_s,
            "runs": runs,
            "peak_rss_bytes": peak,
        });
        std::fs::write(path, serde_json::to_string_pretty(&j)?)
            .with_context(|| format!("writing {}", path.display()))?;
    }
    let mut tensors = HashMap::new();
    if let Some(e) = &embodiment {
        tensors.insert(
            "robot_actions".to_string(),
            robot_actions(e, &rows, &batch, cfg.max_action_dim)?,
        );
    }
    if let Some(out) = &a.out {
        tensors.insert("actions".to_string(), actions.to_device(&Device::Cpu)?);
        candle_core::safetensors::save(&tensors, out)?;
        println!("wrote {}", out.display());
    }
    Ok(())
}

/// `--embodiment` with its stats (`--norm-stats`, else found in the checkpoint), if given.
fn embodiment_of(a: &InferArgs) -> Result<Option<Embodiment>> {
    let Some(name) = &a.embodiment else {
        return Ok(None);
    };
    let mut e = Embodiment::load(name)?;
    if let Some(p) = a
        .norm_stats
        .clone()
        .or_else(|| e.norm_stats_in(&a.checkpoint))
    {
        e = e
            .with_norm_stats(NormStats::from_json_file(&p)?)
            .with_context(|| format!("norm stats {}", p.display()))?;
    }
    Ok(Some(e))
}

/// The sampler's noise `[B, H, A]`: `--noise`, else the inputs file's, else Gaussian from
/// `--seed`.
fn noise_of(a: &InferArgs, model: &Pi0Model, batch: &BatchInputs) -> Result<Tensor> {
    let cfg = &model.cfg;
    let shape = [batch.state.dim(0)?, cfg.action_horizon, cfg.max_action_dim];
    if let Some(p) = &a.noise {
        let map = candle_core::safetensors::load(p, &model.device)?;
        let n = map
            .get("noise")
            .or_else(|| map.get("inputs.noise"))
            .context("noise file needs a tensor `noise` or `inputs.noise`")?;
        if n.dims() != shape {
            bail!("noise has shape {:?}, expected {:?}", n.dims(), shape);
        }
        return Ok(n.to_dtype(DType::F32)?);
    }
    if let Some(n) = batch.noise.clone() {
        return Ok(n);
    }
    Ok(atvla::model::gaussian_noise(&shape, a.seed, &model.device)?)
}

/// The seconds of each phase of one base-π0 inference.
struct PhaseSecs {
    vision: f64,
    /// Text embedding and the projector (the prefix embedding less the vision tower).
    embed: f64,
    prefill: f64,
    sampling: f64,
}

impl PhaseSecs {
    fn total(&self) -> f64 {
        self.vision + self.embed + self.prefill + self.sampling
    }

    fn line(&self, steps: usize) -> String {
        format!(
            "vision {:.4} s | text+embed {:.4} s | prefill {:.4} s | sampling ({steps} steps) {:.4} s | total {:.4} s",
            self.vision,
            self.embed,
            self.prefill,
            self.sampling,
            self.total()
        )
    }

    fn json(&self) -> serde_json::Value {
        serde_json::json!({
            "vision_s": self.vision,
            "embed_s": self.embed,
            "prefill_s": self.prefill,
            "sampling_s": self.sampling,
            "total_s": self.total(),
        })
    }
}

/// One inference: the prefix embedded, prefilled into the KV cache, the chunk sampled.
fn timed_sample(
    model: &Pi0Model,
    batch: &BatchInputs,
    noise: &Tensor,
) -> Result<(PhaseSecs, Tensor)> {
    let t1 = Instant::now();
    let prefix = model.embed_prefix(&batch.prefix)?;
    let embed_s = t1.elapsed().as_secs_f64();
    let t2 = Instant::now();
    let cache = model.prefill(&prefix, PrefillOptions::default())?;
    let prefill = t2.elapsed().as_secs_f64();
    let t3 = Instant::now();
    let out = model.sample(&cache, &batch.state, noise, 1, &SampleOptions::default())?;
    let times = PhaseSecs {
        vision: prefix.vision_secs,
        embed: embed_s - prefix.vision_secs,
        prefill,
        sampling: t3.elapsed().as_secs_f64(),
    };
    Ok((times, out.actions))
}

/// The first 8 dims of every action of every batch row.
fn print_chunks(rows: &[Vec<Vec<f32>>], dims: usize) {
    for (bi, chunk) in rows.iter().enumerate() {
        println!("batch {bi}: actions [{} x {dims}]", chunk.len());
        for (j, act) in chunk.iter().enumerate() {
            let shown: Vec<String> = act.iter().take(8).map(|v| format!("{v:+.5}")).collect();
            println!("  a[{j:2}] = [{} …]", shown.join(", "));
        }
    }
}

/// The chunks in `e`'s robot space `[B, H, action_dim]` (unnormalised, delta dims made
/// absolute on the inputs file's state), each row's first action printed.
fn robot_actions(
    e: &Embodiment,
    rows: &[Vec<Vec<f32>>],
    batch: &BatchInputs,
    max_action_dim: usize,
) -> Result<Tensor> {
    let states = batch.state.to_dtype(DType::F32)?.to_vec2::<f32>()?;
    let mut robot = Vec::new();
    let horizon = rows.first().map_or(0, Vec::len);
    for (bi, (chunk, state)) in rows.iter().zip(&states).enumerate() {
        let flat: Vec<f32> = chunk.iter().flatten().copied().collect();
        let raw = e.unnormalize_state(state);
        let acts = e
            .actions(&flat, chunk.len(), max_action_dim, &raw)
            .with_context(|| format!("mapping batch row {bi} to {} actions", e.name()))?;
        let first: Vec<String> = acts.data[..acts.dim]
            .iter()
            .map(|v| format!("{v:+.5}"))
            .collect();
        println!(
            "batch {bi}: {} actions [{} x {}], a[0] = [{}]",
            e.name(),
            acts.horizon,
            acts.dim,
            first.join(", ")
        );
        robot.extend(acts.data.iter().map(|&x| x as f32));
    }
    let shape = (rows.len(), horizon, e.spec().action_dim);
    Ok(Tensor::from_vec(robot, shape, &Device::Cpu)?)
}

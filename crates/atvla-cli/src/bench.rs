//! `atvla bench`: the paper's cost question (Q4) measured on one model in one run:
//! base π0 step, AtVLA with the gate never firing (K samples, attention captured), and AtVLA
//! refining on every step; then the projected per-step cost at a trigger rate `r` as a ratio to
//! base π0, both from the measured step times and from the paper's C_AtVLA model.

use std::path::PathBuf;
use std::time::Instant;

use crate::device::DeviceArg;
use crate::DTypeArg;
use anyhow::{Context, Result};
use atvla::data::image::RgbImage;
use atvla::data::tokenizer::{PromptStyle, PromptTokenizer};
use atvla::model::Pi0Model;
use atvla::policy::atvla::{AtvlaPolicy, Mode, Observation, PhaseTimes, PolicyConfig};
use atvla::policy::cost::{cost_ratio, PhaseCosts};
use atvla::policy::gate::Gate;
use atvla::Pi0Config;

#[derive(clap::Args)]
pub struct BenchArgs {
    /// Random model of this preset (atvla = π0 + 4 registers + crop MLP at the published size).
    #[arg(long, default_value = "atvla")]
    pub preset: String,
    /// Or load this policy directory.
    #[arg(long)]
    pub checkpoint: Option<PathBuf>,
    /// tokenizer.json (default: CHECKPOINT/tokenizer.json, else the demo's 512-piece tokenizer:
    /// on random weights the prompt's token ids only need to be in the vocabulary, and its
    /// count — printed — sets the prefix length).
    #[arg(long)]
    pub tokenizer: Option<PathBuf>,
    /// Camera views per observation (LIBERO: 2).
    #[arg(long, default_value_t = 2)]
    pub cameras: usize,
    /// K samples of the gate.
    #[arg(long, default_value_t = 4)]
    pub samples: usize,
    /// Measured runs per variant (after one warm-up).
    #[arg(long, default_value_t = 2)]
    pub runs: usize,
    /// Trigger rate r of the projection.
    #[arg(long, default_value_t = 0.3)]
    pub trigger_rate: f64,
    #[arg(long)]
    pub report: Option<PathBuf>,
    /// Where the model runs: cpu, cuda or cuda:N (CUDA needs a build with `--features cuda`).
    #[arg(long, default_value = "cpu")]
    pub device: DeviceArg,
    /// dtype of the Gemma matrices (bf16: π0's checkpoints; on the CPU the activations stay f32).
    #[arg(long, value_enum, default_value_t = DTypeArg::F32)]
    pub dtype: DTypeArg,
}

/// `--tokenizer`, else the checkpoint's, else the demo's (`atvla_sim::TOKENIZER_JSON`).
fn tokenizer(a: &BenchArgs, max_len: usize) -> Result<PromptTokenizer> {
    let path = a.tokenizer.clone().or_else(|| {
        let p = a.checkpoint.as_ref()?.join("tokenizer.json");
        p.is_file().then_some(p)
    });
    match path {
        Some(p) => PromptTokenizer::from_file(&p, max_len, PromptStyle::OpenPi)
            .with_context(|| format!("tokenizer {}", p.display())),
        None => Ok(PromptTokenizer::from_bytes(
            atvla_sim::TOKENIZER_JSON,
            max_len,
            PromptStyle::OpenPi,
        )?),
    }
}

/// A smooth synthetic RGB frame (gradients + a bright square) so the vision path sees structure.
fn frame(h: usize, w: usize, seed: usize) -> RgbImage {
    let mut data = Vec::with_capacity(h * w * 3);
    for r in 0..h {
        for c in 0..w {
            let spot = (r / 32 + c / 32 + seed).is_multiple_of(7);
            data.push(((r * 255) / h) as u8);
            data.push(((c * 255) / w) as u8);
            data.push(if spot {
                250
            } else {
                ((r + c + 40 * seed) % 256) as u8
            });
        }
    }
    RgbImage {
        height: h,
        width: w,
        data,
    }
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

struct Variant {
    name: &'static str,
    times: Vec<PhaseTimes>,
    fired: usize,
    refined: usize,
}

impl Variant {
    fn med(&self, f: impl Fn(&PhaseTimes) -> f64) -> f64 {
        median(self.times.iter().map(f).collect())
    }
}

pub fn run(a: BenchArgs) -> Result<()> {
    let dev = a.device.open()?;
    let dtype = a.dtype.dtype();
    let mut model = open_model(&a, dtype, &dev)?;
    let tok_len = model.cfg.max_token_len;
    let obs = Observation {
        images: (0..a.cameras).map(|i| Some(frame(224, 224, i))).collect(),
        state: vec![0.1; 8],
        prompt:
            "pick up the black bowl between the plate and the ramekin and place it on the plate"
                .into(),
        crop: None,
    };
    // The prefix length depends on the prompt's valid tokens (π0 pads to max_token_len).
    let prompt_tokens = tokenizer(&a, tok_len)?
        .encode(&obs.prompt)?
        .mask
        .iter()
        .filter(|&&m| m)
        .count();
    println!(
        "prompt: {prompt_tokens} valid tokens of {tok_len}; H = {}, {} Euler steps",
        model.cfg.action_horizon, model.cfg.num_steps
    );
    let (model_h, model_steps) = (model.cfg.action_horizon, model.cfg.num_steps);
    let mut results = Vec::new();
    for (name, cfg) in variants(a.samples) {
        let policy = AtvlaPolicy::new(model, Some(tokenizer(&a, tok_len)?), cfg)?;
        let v = measure(&policy, &obs, name, a.runs)?;
        model = policy.into_model();
        results.push(v);
    }
    let (measured, model_ratio) = projection(&results, a.samples, a.trigger_rate)?;
    if let Some(p) = &a.report {
        let j = serde_json::json!({
            "preset": a.preset, "cameras": a.cameras, "samples": a.samples, "runs": a.runs,
            "device": a.device.to_string(), "prompt_tokens": prompt_tokens,
            "max_token_len": tok_len, "action_horizon": model_h, "num_steps": model_steps,
            "trigger_rate": a.trigger_rate, "dtype": format!("{dtype:?}"),
            "gemm_path": dev.is_cpu().then(|| atvla::nn::gemm::path().description.clone()),
            "variants": results.iter().map(|v| serde_json::json!({
                "name": v.name, "fired": v.fired, "refined": v.refined, "times": v.times,
            })).collect::<Vec<_>>(),
            "projected_ratio_measured": measured,
            "projected_ratio_paper_model": model_ratio,
        });
        std::fs::write(p, serde_json::to_string_pretty(&j)?)
            .with_context(|| format!("writing {}", p.display()))?;
    }
    Ok(())
}

/// The checkpoint, or a random model of the preset, with a line saying what runs.
fn open_model(
    a: &BenchArgs,
    dtype: candle_core::DType,
    dev: &candle_core::Device,
) -> Result<Pi0Model> {
    let t0 = Instant::now();
    let model = match &a.checkpoint {
        Some(dir) => Pi0Model::from_dir(dir, dtype, dev)?,
        None => {
            let cfg = Pi0Config::preset(&a.preset)?;
            Pi0Model::random(&cfg, 0, dtype, dev)?.0
        }
    };
    println!(
        "model ready in {:.1} s ({} registers, crop MLP: {}, weights {dtype:?}, activations {:?})",
        t0.elapsed().as_secs_f64(),
        model.cfg.vision.num_registers,
        model.crop_pos.is_some(),
        model.activation_dtype()
    );
    if dev.is_cpu() {
        println!("gemm path: {}", atvla::nn::gemm::path().description);
    }
    Ok(model)
}

/// The three policies measured: base π0, AtVLA whose gate never fires, AtVLA refining always.
fn variants(samples: usize) -> [(&'static str, PolicyConfig); 3] {
    [
        (
            "base π0 (1 chunk, no gate)",
            PolicyConfig {
                mode: Mode::Pi0,
                ..PolicyConfig::default()
            },
        ),
        (
            "AtVLA, gate never fires",
            PolicyConfig {
                samples,
                // τ = +∞: the deployed gate's work (K samples, U_t, attention captured for a
                // rollout) on a step where U_t ≤ τ, so it never fires.
                gate: Gate::Above(f64::INFINITY),
                ..PolicyConfig::default()
            },
        ),
        (
            "AtVLA, refine every step",
            PolicyConfig {
                samples,
                gate: Gate::Always,
                ..PolicyConfig::default()
            },
        ),
    ]
}

/// One warm-up call, then `runs` measured calls of `policy` on `obs`, with their medians printed.
fn measure(
    policy: &AtvlaPolicy,
    obs: &Observation,
    name: &'static str,
    runs: usize,
) -> Result<Variant> {
    policy.infer(obs)?;
    let mut v = Variant {
        name,
        times: Vec::new(),
        fired: 0,
        refined: 0,
    };
    for _ in 0..runs.max(1) {
        let out = policy.infer(obs)?;
        v.fired += out.diagnostics.fired as usize;
        v.refined += out.diagnostics.refined as usize;
        v.times.push(out.diagnostics.times);
    }
    println!(
        "{:<28} total {:7.3} s  (vision {:.3}, prefill {:.3}, sampling {:.3}, rollout {:.3}, search {:.4}, crop encode {:.3}, crop prefill {:.3}, refine {:.3}); fired {}/{}",
        v.name,
        v.med(|t| t.total),
        v.med(|t| t.vision),
        v.med(|t| t.prefill),
        v.med(|t| t.sampling),
        v.med(|t| t.rollout),
        v.med(|t| t.search),
        v.med(|t| t.crop_encode),
        v.med(|t| t.crop_prefill),
        v.med(|t| t.refine),
        v.fired,
        v.times.len()
    );
    Ok(v)
}

/// AtVLA's cost against base π0 at trigger rate `r`, from the measured steps and from the
/// paper's model with the measured phase costs; printed, and returned in that order.
fn projection(results: &[Variant], samples: usize, r: f64) -> Result<(f64, f64)> {
    let (base, quiet, fire) = (&results[0], &results[1], &results[2]);
    let t_base = base.med(|t| t.total);
    let t_quiet = quiet.med(|t| t.total);
    let t_fire = fire.med(|t| t.total);
    let measured = (t_quiet + r * (t_fire - t_quiet)) / t_base;
    // The paper's model with measured phases: C_base = vision + prefill, C_A = one sampling pass,
    // C_crop = crop encode + crop prefill (the refine pass is the extra C_A).
    let c_base = base.med(|t| t.vision + t.prefill);
    let c_a = base.med(|t| t.sampling);
    let c_crop = fire.med(|t| t.crop_encode + t.crop_prefill);
    let costs = PhaseCosts {
        base: c_base,
        action: c_a,
        crop: c_crop,
    };
    let model_ratio = cost_ratio(&costs, samples, r).map_err(|e| anyhow::anyhow!("{e}"))?;
    println!(
        "projected cost at r = {r:.2}: {measured:.3}x base π0 from measured steps (quiet {t_quiet:.3} s, firing {t_fire:.3} s, base {t_base:.3} s); paper model C_AtVLA/C_π0 with these phase costs = {model_ratio:.3}x (K = {samples}, batched K costs {:.2}x one sample here)",
        quiet.med(|t| t.sampling) / c_a
    );
    Ok((measured, model_ratio))
}

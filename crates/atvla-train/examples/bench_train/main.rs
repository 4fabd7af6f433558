//! Training-step benchmark (not a test): π0's flow-matching step over a frozen base with LoRA
//! in all three towers, on a synthetic batch, printing one JSON object (samples/s, s/step,
//! peak RSS from `/proc/self/status` `VmHWM`, RSS after each step and its growth from step 2 to
//! the last, trainable/total parameters, the step's model FLOPs and the GFLOP/s achieved beside
//! this machine's sgemm measured in the same run).
//!
//! ```sh
//! RAYON_NUM_THREADS=2 cargo run --release -p atvla-train --example bench_train -- \
//!     --preset pi0 --dtype bf16 --lora-rank 32 --recompute on --batch 4 --cameras 1 --steps 5
//! # the embedded demo's from-scratch π0 (what `atvla demo train` runs, without the data)
//! RAYON_NUM_THREADS=2 cargo run --release -p atvla-train --example bench_train -- \
//!     --preset demo --full --dtype f32 --recompute off --batch 8 --steps 40
//! ```
//!
//! Options (defaults in brackets): `--preset tiny|pi0|atvla|demo` [tiny] or `--checkpoint DIR`
//! (a policy directory, as `Pi0Model::from_dir` reads; `demo` is the embedded demo's size),
//! `--full` (train every parameter but the vision tower, as `atvla demo train` trains π0 from
//! scratch, instead of LoRA), `--dtype f32|bf16` [bf16] (the frozen
//! Gemma matrices; the vision path, norms, small projections and every trainable tensor stay
//! f32), `--lora-rank R` [32] (0: no adapters), `--recompute on|off` [on], `--batch B` [4],
//! `--cameras C` [1], `--steps N` [5: flat memory is seen after step 2], `--seed S` [0],
//! `--shards N` [1] (row shards of the batch computed at once, `StepOptions::shards`),
//! `--device cpu|cuda|cuda:N` [cpu] (CUDA needs `--features cuda`). The action head trains in
//! full as well.
//! Progress and memory per phase go to stderr.

mod stage2;

use std::cell::RefCell;
use std::collections::BTreeMap;
use std::path::PathBuf;
use std::time::Instant;

use anyhow::{bail, Context};
use atvla::model::checkpoint::TensorSource;
use atvla::model::{load_config, Pi0Model, Weights};
use atvla::objective::{Batch, BatchSource};
use atvla::Pi0Config;
use atvla_train::{
    train_step, AdamW, AdamWConfig, LoraSpec, Schedule, SingleProcess, StepOptions,
    TrainableParams, TrainableSpec,
};
use candle_core::{DType, Device, Tensor};

/// The allocator the `atvla` binary uses: with glibc's, freed tensors below its mmap threshold
/// stay in its arenas, and the measured peak RSS of a real-size step grew by ~4 GiB per step.
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

struct Args {
    preset: String,
    checkpoint: Option<PathBuf>,
    dtype: DType,
    lora_rank: usize,
    recompute: bool,
    batch: usize,
    cameras: usize,
    steps: usize,
    seed: u64,
    /// Train every parameter but the vision tower (how `atvla demo train` trains π0 from
    /// scratch) instead of LoRA.
    full: bool,
    /// `cpu`, `cuda` or `cuda:N`.
    device: String,
    /// Row shards of the batch computed at once (`StepOptions::shards`).
    shards: usize,
    /// The AtVLA stage-2 step ([`stage2`]) with crops from this source.
    stage2: Option<stage2::Crops>,
}

fn parse_args() -> anyhow::Result<Args> {
    let mut a = Args {
        preset: "tiny".into(),
        checkpoint: None,
        dtype: DType::BF16,
        lora_rank: 32,
        recompute: true,
        batch: 4,
        cameras: 1,
        steps: 5,
        seed: 0,
        full: false,
        device: "cpu".into(),
        shards: 1,
        stage2: None,
    };
    let mut crops = stage2::Crops::Rollout;
    let mut it = std::env::args().skip(1);
    while let Some(flag) = it.next() {
        let mut value = || it.next().with_context(|| format!("{flag} needs a value"));
        match flag.as_str() {
            "--preset" => a.preset = value()?,
            "--checkpoint" => a.checkpoint = Some(PathBuf::from(value()?)),
            "--dtype" => {
                a.dtype = match value()?.as_str() {
                    "f32" => DType::F32,
                    "bf16" => DType::BF16,
                    other => bail!("--dtype must be f32 or bf16, got `{other}`"),
                }
            }
            "--lora-rank" => a.lora_rank = value()?.parse().context("--lora-rank")?,
            "--recompute" => {
                a.recompute = match value()?.as_str() {
                    "on" => true,
                    "off" => false,
                    other => bail!("--recompute must be on or off, got `{other}`"),
                }
            }
            "--batch" => a.batch = value()?.parse().context("--batch")?,
            "--cameras" => a.cameras = value()?.parse().context("--cameras")?,
            "--steps" => a.steps = value()?.parse().context("--steps")?,
            "--seed" => a.seed = value()?.parse().context("--seed")?,
            "--device" => a.device = value()?,
            "--shards" => a.shards = value()?.parse().context("--shards")?,
            "--stage2" => a.stage2 = Some(crops),
            "--crops" => crops = value()?.parse()?,
            "--full" => a.full = true,
            other => bail!(
                "unknown option `{other}` (see the doc comment of examples/bench_train/main.rs)"
            ),
        }
    }
    if a.batch == 0 || a.cameras == 0 || a.steps == 0 {
        bail!("--batch, --cameras and --steps must be at least 1");
    }
    if a.stage2.is_some() {
        a.stage2 = Some(crops);
        if a.cameras < 2 {
            bail!("--stage2 runs two views: add --cameras 2");
        }
    }
    if a.shards == 0 || a.shards > a.batch {
        bail!(
            "--shards must be 1..={} (the batch), got {}",
            a.batch,
            a.shards
        );
    }
    Ok(a)
}

/// A field of `/proc/self/status` in bytes (`VmHWM`: peak resident set, `VmRSS`: now).
fn proc_status_bytes(field: &str) -> Option<u64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = s.lines().find(|l| l.starts_with(field))?;
    let kib: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kib * 1024)
}

fn gib(b: Option<u64>) -> f64 {
    b.map_or(f64::NAN, |b| b as f64 / (1u64 << 30) as f64)
}

fn phase(name: &str) {
    eprintln!(
        "[bench_train] {name}: RSS {:.2} GiB, peak {:.2} GiB",
        gib(proc_status_bytes("VmRSS")),
        gib(proc_status_bytes("VmHWM"))
    );
}

/// Every tensor the model reads, kept in the dtype the model asks for (so building the model
/// from the map copies nothing): from a checkpoint, or random like
/// `checkpoint::random_params` (matrices `N(0, 0.02²)`, 1-D `N(0, 0.1²)`), drawn in f32 one
/// tensor at a time.
struct Materialize<'w> {
    weights: Option<&'w Weights>,
    seed: RefCell<u64>,
    out: RefCell<BTreeMap<String, Tensor>>,
}

impl TensorSource for Materialize<'_> {
    fn tensor(
        &self,
        canonical: &str,
        shape: &[usize],
        dtype: DType,
        device: &Device,
    ) -> atvla::Result<Tensor> {
        if let Some(t) = self.out.borrow().get(canonical) {
            return Ok(t.to_dtype(dtype)?);
        }
        let t = match self.weights {
            Some(w) => w.tensor(canonical, shape, dtype, device)?,
            None => {
                let mut s = self.seed.borrow_mut();
                *s += 1;
                let std = if shape.len() == 1 { 0.1 } else { 0.02 };
                random_normal(shape, std, *s, device)?.to_dtype(dtype)?
            }
        };
        self.out
            .borrow_mut()
            .insert(canonical.to_string(), t.clone());
        Ok(t)
    }
}

/// `N(0, std²)` of `shape`, drawn in parallel 1 Mi-element chunks (each its own seeded stream,
/// so the values do not depend on the thread count).
fn random_normal(shape: &[usize], std: f32, seed: u64, dev: &Device) -> atvla::Result<Tensor> {
    use rand::SeedableRng;
    use rand_distr::{Distribution, Normal};
    use rayon::prelude::*;
    const CHUNK: usize = 1 << 20;
    let n: usize = shape.iter().product();
    let dist = Normal::new(0f32, std).map_err(|e| atvla::Error::Config(e.to_string()))?;
    let mut v = vec![0f32; n];
    v.par_chunks_mut(CHUNK).enumerate().for_each(|(i, c)| {
        let mut rng = rand::rngs::StdRng::seed_from_u64(seed.wrapping_mul(1 << 32) + i as u64);
        c.iter_mut().for_each(|x| *x = dist.sample(&mut rng));
    });
    Ok(Tensor::from_vec(v, shape, dev)?)
}

/// The same synthetic batch every step; noise and time are drawn per step by the trainer.
struct Synthetic {
    batch: Batch,
    pos: u64,
}

impl BatchSource for Synthetic {
    fn next_batch(&mut self) -> atvla::Result<Batch> {
        self.pos += 1;
        Ok(self.batch.clone())
    }
    fn position(&self) -> u64 {
        self.pos
    }
    fn seek(&mut self, position: u64) -> atvla::Result<()> {
        self.pos = position;
        Ok(())
    }
}

/// Multiply-add FLOPs of one sample's forward pass (the products of every linear layer and of
/// attention; norms, activations and the loss are not counted): `(vision tower and projector,
/// the rest)`. The prompt counts in full (padding is computed too).
fn forward_flops(cfg: &Pi0Config, cams: usize) -> (f64, f64) {
    let v = &cfg.vision;
    let nv = v.tokens_per_view();
    let (dv, iv) = (v.hidden_size as f64, v.intermediate_size as f64);
    let per_cam = 2.0 * nv as f64 * (3 * v.patch_size * v.patch_size) as f64 * dv
        + v.num_layers as f64
            * (2.0 * nv as f64 * (4.0 * dv * dv + 2.0 * dv * iv) + 4.0 * (nv * nv) as f64 * dv)
        + 2.0 * nv as f64 * dv * cfg.llm.width as f64;
    let vision = cams as f64 * per_cam;
    // Prefix: image tokens and the prompt; suffix: the state token and the H actions.
    let t = (cams * nv + cfg.max_token_len) as f64;
    let sfx = (cfg.action_horizon + 1) as f64;
    let stream = |g: &atvla::config::GemmaConfig, n: f64| {
        let (d, qd, kvd) = (
            g.width as f64,
            (g.num_heads * g.head_dim) as f64,
            (g.num_kv_heads * g.head_dim) as f64,
        );
        g.depth as f64 * 2.0 * n * (2.0 * d * qd + 2.0 * d * kvd + 3.0 * d * g.mlp_dim as f64)
    };
    let qd = (cfg.llm.num_heads * cfg.llm.head_dim) as f64;
    let attention = cfg.llm.depth as f64 * 4.0 * qd * (t * t + sfx * (t + sfx));
    let ew = cfg.expert.width as f64;
    let head = 2.0
        * (cfg.max_state_dim as f64 * ew
            + cfg.action_horizon as f64 * (2.0 * cfg.max_action_dim as f64 * ew + 3.0 * ew * ew));
    (
        vision,
        stream(&cfg.llm, t) + stream(&cfg.expert, sfx) + attention + head,
    )
}

/// f32 GEMM throughput of this machine's `x·Wᵀ` (the library's path: MKL sgemm when linked),
/// GFLOP/s, median of repeats, for `x[m, k]`, `W[n, k]`.
fn sgemm_gflops(m: usize, k: usize, n: usize, dev: &Device) -> anyhow::Result<f64> {
    let x = Tensor::randn(0f32, 1.0, (m, k), dev)?;
    let w = Tensor::randn(0f32, 1.0, (n, k), dev)?;
    atvla::nn::gemm::x_wt(&x, &w)?;
    let mut t = Vec::new();
    let start = Instant::now();
    while t.len() < 5 || (start.elapsed().as_secs_f64() < 1.0 && t.len() < 500) {
        let t0 = Instant::now();
        atvla::nn::gemm::x_wt(&x, &w)?;
        t.push(t0.elapsed().as_secs_f64());
    }
    t.sort_by(f64::total_cmp);
    Ok(2.0 * (m * n * k) as f64 / t[t.len() / 2] / 1e9)
}

fn synthetic_batch(cfg: &Pi0Config, b: usize, cams: usize, dev: &Device) -> anyhow::Result<Batch> {
    let s = cfg.vision.image_size;
    let l = cfg.max_token_len;
    let (h, a) = (cfg.action_horizon, cfg.max_action_dim);
    let vocab = cfg.llm.vocab_size as u32;
    // A third of the prompt is padding, as short task strings are.
    let valid = (2 * l / 3).max(1);
    Ok(Batch {
        images: Tensor::rand(-1f32, 1f32, (b, cams, 3, s, s), dev)?,
        image_masks: vec![vec![true; cams]; b],
        lang_tokens: (0..b)
            .map(|bi| {
                (0..l)
                    .map(|i| {
                        if i < valid {
                            (3 + (i * 7919 + bi) as u32) % vocab
                        } else {
                            0
                        }
                    })
                    .collect()
            })
            .collect(),
        lang_masks: vec![(0..l).map(|i| i < valid).collect(); b],
        state: Tensor::randn(0f32, 1f32, (b, cfg.max_state_dim), dev)?,
        actions: Tensor::randn(0f32, 1f32, (b, h, a), dev)?,
        action_is_pad: vec![vec![false; h]; b],
        action_dim: a.min(14),
        noise: None,
        time: None,
        crop: None,
        grounding: Vec::new(),
    })
}

fn main() -> anyhow::Result<()> {
    atvla::alloc::keep_freed_pages();
    // As the `atvla` binary trains (see `atvla::threads`).
    atvla::threads::elementwise_on_calling_thread();
    let args = parse_args()?;
    let dev = match args.device.as_str() {
        "cpu" => Device::Cpu,
        d => {
            let n = match d.strip_prefix("cuda") {
                Some("") => 0,
                Some(rest) => rest
                    .strip_prefix(':')
                    .and_then(|n| n.parse().ok())
                    .with_context(|| format!("--device {d}: expected cpu, cuda or cuda:N"))?,
                None => bail!("--device {d}: expected cpu, cuda or cuda:N"),
            };
            // Errors without candle's `cuda` feature (build with `--features cuda`).
            Device::new_cuda(n).with_context(|| format!("opening CUDA device {n}"))?
        }
    };
    let t_load = Instant::now();
    let weights = match &args.checkpoint {
        Some(dir) => Some(Weights::open(&dir.join("model.safetensors"))?),
        None => None,
    };
    let cfg = match &args.checkpoint {
        Some(dir) => load_config(dir)?,
        None => Pi0Config::preset(&args.preset)?,
    };
    let stage = args.stage2.map(|_| stage2::paper_stage2()).transpose()?;
    let cfg = match &stage {
        Some(st) => stage2::config(cfg, st)?,
        None => cfg,
    };
    let mat = Materialize {
        weights: weights.as_ref(),
        seed: RefCell::new(args.seed),
        out: RefCell::new(BTreeMap::new()),
    };
    drop(Pi0Model::load_unstacked(&mat, &cfg, args.dtype, &dev)?);
    let base = mat.out.into_inner();
    let total: usize = base.values().map(|t| t.elem_count()).sum();
    phase("base loaded");

    let lora = (!args.full && args.lora_rank > 0).then(|| LoraSpec {
        rank: args.lora_rank,
        alpha: args.lora_rank as f64,
        ..Default::default()
    });
    let spec = match &stage {
        // The `atvla-paper` curriculum's stage-2 set, at `--lora-rank`.
        Some(st) => TrainableSpec {
            lora,
            ..st.trainable_spec()
        },
        None => TrainableSpec {
            action_head: true,
            full: args.full,
            freeze_vision: args.full,
            lora,
            ..Default::default()
        },
    };
    let params = TrainableParams::new(base, &cfg, &spec, 0.01, args.seed)?;
    let trainable: usize = params
        .groups
        .iter()
        .flat_map(|g| g.params.iter().map(|(_, v)| v.elem_count()))
        .sum();
    let mut opt = AdamW::new(AdamWConfig::lerobot_pi0(), params.groups.clone())?;
    let load_s = t_load.elapsed().as_secs_f64();
    phase("trainable set built");

    let batch = synthetic_batch(&cfg, args.batch, args.cameras, &dev)?;
    let mut stage2_source = match args.stage2 {
        Some(crops) => Some(stage2::Stage2Source::new(
            batch.clone(),
            crops,
            &params,
            &cfg,
            args.dtype,
            &dev,
        )?),
        None => None,
    };
    let mut synthetic = Synthetic { batch, pos: 0 };
    let opts = StepOptions {
        accumulation: 1,
        dtype: args.dtype,
        recompute: args.recompute,
        shards: args.shards,
        objectives: match &stage {
            Some(st) => stage2::objectives(st)?,
            None => Default::default(),
        },
    };
    let mut locate_s = Vec::with_capacity(args.steps);
    let sched = Schedule::Constant { lr: 2.5e-5 };
    let mut rng = <rand::rngs::StdRng as rand::SeedableRng>::seed_from_u64(args.seed);
    let mut step_s = Vec::with_capacity(args.steps);
    let mut losses = Vec::with_capacity(args.steps);
    let mut rss = Vec::with_capacity(args.steps);
    for i in 0..args.steps {
        let t = Instant::now();
        let source: &mut dyn BatchSource = match stage2_source.as_mut() {
            Some(s) => s,
            None => &mut synthetic,
        };
        let r = train_step(
            &params,
            &cfg,
            &mut opt,
            &sched,
            source,
            &SingleProcess,
            &opts,
            &mut rng,
        )?;
        step_s.push(t.elapsed().as_secs_f64());
        if let Some(s) = &stage2_source {
            locate_s.push(s.locate_s.get());
        }
        losses.push(r.loss);
        rss.push(proc_status_bytes("VmRSS"));
        phase(&format!(
            "step {} ({:.2} s, loss {:.4})",
            i + 1,
            step_s[i],
            r.loss
        ));
    }
    // The first step also pays for first-touch page faults of the moments and adapters.
    let steady = if step_s.len() > 1 {
        &step_s[1..]
    } else {
        &step_s[..]
    };
    let mean_s = steady.iter().sum::<f64>() / steady.len() as f64;
    // Memory must be flat once the moments and adapters exist: RSS after the last step minus
    // after step 2 (needs 3 steps or more).
    let growth = match (rss.get(1).copied().flatten(), rss.last().copied().flatten()) {
        (Some(a), Some(b)) if rss.len() >= 3 => Some(b as i64 - a as i64),
        _ => None,
    };
    // A matrix trained in full costs its forward product, dX and dW (3×); a frozen one that
    // the gradient passes through, forward and dX (2×: LoRA's bases, adapters not counted); a
    // frozen tower no gradient reaches (the vision tower under `--full`), the forward alone.
    // Stage 2's crop segment is one more view's tokens through the vision tower and Gemma; the
    // locate stage (inference, before the step) is timed apart and not counted.
    let views = args.cameras + usize::from(args.stage2.is_some());
    let (vision_f, rest_f) = forward_flops(&cfg, views);
    let (vision_factor, rest_factor) = if args.full { (1.0, 3.0) } else { (2.0, 2.0) };
    let step_gflop = args.batch as f64 * (vision_factor * vision_f + rest_factor * rest_f) / 1e9;
    // The machine's sgemm on this model's widest product (the prefix rows of a batch through
    // Gemma's gate/up projection) and on a large square, in the same run.
    let rows = args.batch * (views * cfg.vision.tokens_per_view() + cfg.max_token_len);
    let train_s: Vec<f64> = step_s
        .iter()
        .zip(locate_s.iter().chain(std::iter::repeat(&0.0)))
        .map(|(s, l)| s - l)
        .collect();
    let steady_train = if train_s.len() > 1 {
        &train_s[1..]
    } else {
        &train_s[..]
    };
    let mean_train_s = steady_train.iter().sum::<f64>() / steady_train.len() as f64;
    let sgemm_model = sgemm_gflops(rows, cfg.llm.width, 2 * cfg.llm.mlp_dim, &dev)?;
    let sgemm_square = sgemm_gflops(1024, 1024, 1024, &dev)?;
    let report = serde_json::json!({
        "impl": "atvla",
        "device": args.device,
        "preset": args.checkpoint.as_ref().map_or(args.preset.clone(), |d| d.display().to_string()),
        "dtype": format!("{:?}", args.dtype).to_lowercase(),
        "lora_rank": if args.full { 0 } else { args.lora_rank },
        "lora_towers": if args.full { vec![] } else { vec!["siglip", "gemma", "expert"] },
        "full_train": match (args.full, args.stage2.is_some()) {
            (true, _) => vec!["all but the vision tower"],
            (false, true) => vec!["registers", "projector", "crop_pos_mlp", "box_head"],
            (false, false) => vec!["action_head"],
        },
        "stage2": args.stage2.map(|c| serde_json::json!({
            "crops": format!("{c:?}"),
            "lambda_ag": opts.objectives.lambda_ag,
            "lambda_cp": opts.objectives.lambda_cp,
            "near_term": opts.objectives.near_term,
            "locate_s": locate_s,
            "train_s": train_s,
            "train_s_per_step": mean_train_s,
        })),
        "recompute": args.recompute,
        "shards": args.shards,
        "batch": args.batch,
        "cameras": args.cameras,
        "steps": args.steps,
        "threads": std::env::var("RAYON_NUM_THREADS").ok(),
        "load_s": load_s,
        "step_s": step_s,
        "s_per_step": mean_s,
        "samples_per_s": args.batch as f64 / mean_s,
        "losses": losses,
        "peak_rss_bytes": proc_status_bytes("VmHWM"),
        "rss_after_step_bytes": rss,
        "rss_growth_after_step2_bytes": growth,
        "step_gflop": step_gflop,
        "achieved_gflop_s": step_gflop / mean_train_s,
        "sgemm_gflop_s_model_shape": sgemm_model,
        "sgemm_model_shape_mkn": [rows, cfg.llm.width, 2 * cfg.llm.mlp_dim],
        "sgemm_gflop_s_1024": sgemm_square,
        "params_trainable": trainable,
        "params_total": total,
    });
    println!("{}", serde_json::to_string_pretty(&report)?);
    Ok(())
}

//! `atvla`: run, serve and benchmark AtVLA / π0 policies.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use candle_core::{DType, Device};
use clap::{Parser, Subcommand, ValueEnum};

use atvla::data::batch::load_inputs;
use atvla::data::tokenizer::{PromptStyle, PromptTokenizer};
use atvla::model::checkpoint::{self, CheckpointLayout};
use atvla::model::Pi0Model;
use atvla::model::{load_config, PrefillOptions, SampleOptions};
use atvla::policy::atvla::PolicyConfig;
use atvla::policy::gate::Gate;
use atvla::Pi0Config;

mod bench;
mod dataset;
mod look;
mod serve;

/// mimalloc keeps freed pages for reuse: with glibc's allocator every large intermediate tensor
/// (tens of MB at the published size) was a fresh mmap, page-faulted and zeroed by the kernel
/// on every op (≈17 % of a real-size inference in `perf`).
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

#[derive(Parser)]
#[command(
    name = "atvla",
    version,
    about = "AtVLA / π0 policies in Rust (candle)"
)]
struct Cli {
    /// Worker threads for the CPU kernels (default: all cores).
    #[arg(long, global = true, env = "ATVLA_THREADS")]
    threads: Option<usize>,
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Clone, Copy, ValueEnum)]
enum DTypeArg {
    F32,
    Bf16,
}

impl DTypeArg {
    fn dtype(self) -> DType {
        match self {
            DTypeArg::F32 => DType::F32,
            DTypeArg::Bf16 => DType::BF16,
        }
    }
}

#[derive(Clone, Copy, ValueEnum)]
enum LayoutArg {
    Lerobot,
    Openpi,
}

#[derive(Clone, Copy, ValueEnum)]
enum StyleArg {
    Openpi,
    Lerobot,
}

impl From<StyleArg> for PromptStyle {
    fn from(s: StyleArg) -> Self {
        match s {
            StyleArg::Openpi => PromptStyle::OpenPi,
            StyleArg::Lerobot => PromptStyle::LeRobot,
        }
    }
}

#[derive(Subcommand)]
enum Cmd {
    /// Sample one action chunk per batch row from an inputs file and write the actions.
    Infer {
        /// Policy directory: model.safetensors + atvla.json or LeRobot's config.json.
        #[arg(long)]
        checkpoint: PathBuf,
        /// Inputs safetensors (tensor names: see `atvla::data::batch`).
        #[arg(long)]
        inputs: PathBuf,
        /// Where to write `actions` [B, H, A] (f32 safetensors).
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
        /// Prompt text (needs --tokenizer); otherwise `inputs.lang_tokens` is used.
        #[arg(long)]
        prompt: Option<String>,
        #[arg(long)]
        tokenizer: Option<PathBuf>,
        #[arg(long, value_enum, default_value_t = StyleArg::Openpi)]
        prompt_style: StyleArg,
        /// Run the whole inference this many times (benchmarks report every run).
        #[arg(long, default_value_t = 1)]
        repeat: usize,
        /// Write per-run phase times and peak memory as JSON.
        #[arg(long)]
        report: Option<PathBuf>,
    },
    /// Serve a policy to openpi clients over websockets (openpi's protocol; GET /healthz).
    Serve {
        /// Policy directory: model.safetensors + atvla.json or LeRobot's config.json
        /// (optionally tokenizer.json and norm_stats.json).
        #[arg(long)]
        checkpoint: PathBuf,
        /// tokenizer.json (default: CHECKPOINT/tokenizer.json).
        #[arg(long)]
        tokenizer: Option<PathBuf>,
        #[arg(long, value_enum, default_value_t = StyleArg::Openpi)]
        prompt_style: StyleArg,
        /// Embodiment adapter: libero, aloha, droid, or an adapter JSON file.
        #[arg(long, default_value = "libero")]
        adapter: String,
        /// openpi norm_stats.json (default: CHECKPOINT/norm_stats.json when present).
        #[arg(long)]
        norm_stats: Option<PathBuf>,
        /// pi0 | registers | atvla
        #[arg(long, default_value = "atvla")]
        mode: String,
        /// Gate threshold τ (calibrated per embodiment; omit to never refine).
        #[arg(long)]
        tau: Option<f64>,
        /// K chunks sampled for the gate.
        #[arg(long, default_value_t = 4)]
        samples: usize,
        /// h: actions executed before the next query (LIBERO replans every 5).
        #[arg(long, default_value_t = 5)]
        executed: usize,
        /// Refine on every request (calibration runs).
        #[arg(long)]
        force_refine: bool,
        /// D_tr: the action dims whose disagreement forms U (comma-separated; LIBERO/DROID
        /// end-effector deltas are 0,1,2; for joint-space robots choose the dims that matter).
        #[arg(long, value_delimiter = ',', default_value = "0,1,2")]
        translational_dims: Vec<usize>,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        #[arg(long, value_enum, default_value_t = DTypeArg::F32)]
        dtype: DTypeArg,
        #[arg(long, default_value = "127.0.0.1")]
        host: String,
        #[arg(long, default_value_t = 8000)]
        port: u16,
        /// Inferences at once across all connections.
        #[arg(long, default_value_t = 1)]
        max_concurrency: usize,
        #[arg(long, default_value_t = 16 << 20)]
        max_message_bytes: usize,
        /// Per-request timeout in seconds (0: none).
        #[arg(long, default_value_t = 600.0)]
        timeout_s: f64,
        /// Require `Authorization: Api-Key <key>`.
        #[arg(long, env = "ATVLA_API_KEY")]
        api_key: Option<String>,
    },
    /// Time base π0, AtVLA with a quiet gate and AtVLA refining every step on one model, and
    /// project the cost at a trigger rate (the paper's Q4).
    BenchPolicy(bench::BenchArgs),
    /// Show where the policy looks: saliency over each camera, the chosen crop, diagnostics.
    Look(look::LookArgs),
    /// LeRobot datasets: info, sample, show, boxes.
    Dataset(dataset::DatasetArgs),
    /// Normalisation statistics of a LeRobot dataset (openpi norm_stats.json or LeRobot stats.json).
    Stats(dataset::StatsArgs),
    /// Write a randomly initialised checkpoint (published names) for tests and benchmarks.
    InitRandom {
        /// Size preset (pi0 | tiny) unless --config is given.
        #[arg(long, default_value = "tiny")]
        preset: String,
        /// An atvla.json describing any other size.
        #[arg(long)]
        config: Option<PathBuf>,
        /// Register tokens N_r.
        #[arg(long)]
        registers: Option<usize>,
        #[arg(long)]
        out: PathBuf,
        #[arg(long, value_enum, default_value_t = LayoutArg::Lerobot)]
        layout: LayoutArg,
        #[arg(long, value_enum, default_value_t = DTypeArg::F32)]
        dtype: DTypeArg,
        #[arg(long, default_value_t = 0)]
        seed: u64,
    },
}

fn main() -> Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info")),
        )
        .with_writer(std::io::stderr)
        .init();
    let cli = Cli::parse();
    if let Some(n) = cli.threads {
        // candle's CPU backend and gemm size their pools from this variable.
        std::env::set_var("RAYON_NUM_THREADS", n.to_string());
    }
    match cli.cmd {
        Cmd::Infer {
            checkpoint,
            inputs,
            out,
            noise,
            seed,
            dtype,
            prompt,
            tokenizer,
            prompt_style,
            repeat,
            report,
        } => infer(InferArgs {
            repeat: repeat.max(1),
            report,
            checkpoint,
            inputs,
            out,
            noise,
            seed,
            dtype: dtype.dtype(),
            prompt,
            tokenizer,
            style: prompt_style.into(),
        }),
        Cmd::Serve {
            checkpoint,
            tokenizer,
            prompt_style,
            adapter,
            norm_stats,
            mode,
            tau,
            samples,
            executed,
            force_refine,
            translational_dims,
            seed,
            dtype,
            host,
            port,
            max_concurrency,
            max_message_bytes,
            timeout_s,
            api_key,
        } => serve::run(serve::ServeArgs {
            checkpoint,
            tokenizer,
            prompt_style: prompt_style.into(),
            adapter,
            norm_stats,
            dtype: dtype.dtype(),
            policy: PolicyConfig {
                mode: serve::parse_mode(&mode)?,
                samples,
                horizon_executed: executed,
                gate: if force_refine {
                    Gate::Always
                } else {
                    Gate::from_tau(tau)
                },
                translational_dims,
                seed,
                ..PolicyConfig::default()
            },
            server: atvla_serve::ServerConfig {
                host,
                port,
                max_message_bytes,
                max_concurrent_inferences: max_concurrency,
                request_timeout: serve::timeout(timeout_s),
                api_key,
                ..atvla_serve::ServerConfig::default()
            },
        }),
        Cmd::BenchPolicy(args) => bench::run(args),
        Cmd::Look(args) => look::run(args),
        Cmd::Dataset(args) => dataset::run(args),
        Cmd::Stats(args) => dataset::run_stats(args),
        Cmd::InitRandom {
            preset,
            config,
            registers,
            out,
            layout,
            dtype,
            seed,
        } => init_random(preset, config, registers, out, layout, dtype.dtype(), seed),
    }
}

struct InferArgs {
    repeat: usize,
    report: Option<PathBuf>,
    checkpoint: PathBuf,
    inputs: PathBuf,
    out: Option<PathBuf>,
    noise: Option<PathBuf>,
    seed: u64,
    dtype: DType,
    prompt: Option<String>,
    tokenizer: Option<PathBuf>,
    style: PromptStyle,
}

fn infer(a: InferArgs) -> Result<()> {
    let dev = Device::Cpu;
    let t0 = Instant::now();
    let model = Pi0Model::from_dir(&a.checkpoint, a.dtype, &dev)
        .with_context(|| format!("loading {}", a.checkpoint.display()))?;
    let load_s = t0.elapsed().as_secs_f64();
    let cfg = model.cfg.clone();
    let tok = match (&a.tokenizer, &a.prompt) {
        (Some(p), Some(_)) => Some(PromptTokenizer::from_file(p, cfg.max_token_len, a.style)?),
        (None, Some(_)) => bail!("--prompt needs --tokenizer tokenizer.json"),
        _ => None,
    };
    let tok_ref = match (&tok, &a.prompt) {
        (Some(t), Some(p)) => Some((t, p.as_str())),
        _ => None,
    };
    let batch = load_inputs(&a.inputs, &cfg, tok_ref, &dev)
        .with_context(|| format!("reading {}", a.inputs.display()))?;
    let b = batch.state.dim(0)?;
    let shape = (b, cfg.action_horizon, cfg.max_action_dim);
    let noise = if let Some(p) = &a.noise {
        let map = candle_core::safetensors::load(p, &dev)?;
        let n = map
            .get("noise")
            .or_else(|| map.get("inputs.noise"))
            .context("noise file needs a tensor `noise` or `inputs.noise`")?;
        if n.dims() != [shape.0, shape.1, shape.2] {
            bail!("noise has shape {:?}, expected {:?}", n.dims(), shape);
        }
        n.to_dtype(DType::F32)?
    } else if let Some(n) = batch.noise.clone() {
        n
    } else {
        atvla::model::gaussian_noise(&[shape.0, shape.1, shape.2], a.seed, &dev)?
    };
    let mut runs = Vec::new();
    let mut actions = None;
    for run in 0..a.repeat {
        let t1 = Instant::now();
        let prefix = model.embed_prefix(&batch.prefix)?;
        let embed_s = t1.elapsed().as_secs_f64();
        let t2 = Instant::now();
        let cache = model.prefill(&prefix, PrefillOptions::default())?;
        let prefill_s = t2.elapsed().as_secs_f64();
        let t3 = Instant::now();
        let out = model.sample(&cache, &batch.state, &noise, 1, &SampleOptions::default())?;
        let sample_s = t3.elapsed().as_secs_f64();
        let total = embed_s + prefill_s + sample_s;
        println!(
            "run {run}: vision {:.4} s | text+embed {:.4} s | prefill {:.4} s | sampling ({} steps) {:.4} s | total {:.4} s",
            prefix.vision_secs,
            embed_s - prefix.vision_secs,
            prefill_s,
            cfg.num_steps,
            sample_s,
            total
        );
        runs.push(serde_json::json!({
            "vision_s": prefix.vision_secs,
            "embed_s": embed_s - prefix.vision_secs,
            "prefill_s": prefill_s,
            "sampling_s": sample_s,
            "total_s": total,
        }));
        actions = Some(out.actions);
    }
    let actions = actions.context("no run")?;
    let rows = actions.to_vec3::<f32>()?;
    for (bi, chunk) in rows.iter().enumerate() {
        println!(
            "batch {bi}: actions [{} x {}]",
            chunk.len(),
            cfg.max_action_dim
        );
        for (j, act) in chunk.iter().enumerate() {
            let shown: Vec<String> = act.iter().take(8).map(|v| format!("{v:+.5}")).collect();
            println!("  a[{j:2}] = [{} …]", shown.join(", "));
        }
    }
    let peak = peak_rss_bytes();
    println!(
        "load {load_s:.3} s | peak RSS {}",
        peak.map(|b| format!("{:.2} GiB", b as f64 / (1u64 << 30) as f64))
            .unwrap_or_else(|| "n/a".into())
    );
    if let Some(path) = &a.report {
        let j = serde_json::json!({
            "checkpoint": a.checkpoint.display().to_string(),
            "dtype": format!("{:?}", a.dtype),
            "threads": std::env::var("RAYON_NUM_THREADS").ok(),
            "load_s": load_s,
            "runs": runs,
            "peak_rss_bytes": peak,
        });
        std::fs::write(path, serde_json::to_string_pretty(&j)?)?;
    }
    if let Some(out) = a.out {
        candle_core::safetensors::save(
            &std::collections::HashMap::from([("actions".to_string(), actions)]),
            &out,
        )?;
        println!("wrote {}", out.display());
    }
    Ok(())
}

/// Peak resident set size of this process (`VmHWM`), Linux only.
fn peak_rss_bytes() -> Option<u64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = s.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb * 1024)
}

fn init_random(
    preset: String,
    config: Option<PathBuf>,
    registers: Option<usize>,
    out: PathBuf,
    layout: LayoutArg,
    dtype: DType,
    seed: u64,
) -> Result<()> {
    let mut cfg = match config {
        Some(p) => Pi0Config::from_json_file(&p)?,
        None => Pi0Config::preset(&preset)?,
    };
    if let Some(n) = registers {
        cfg.vision.num_registers = n;
    }
    cfg.validate()?;
    std::fs::create_dir_all(&out)?;
    let t0 = Instant::now();
    let params = checkpoint::random_params(&cfg, seed, &Device::Cpu)?;
    let layout = match layout {
        LayoutArg::Lerobot => CheckpointLayout::LeRobot,
        LayoutArg::Openpi => CheckpointLayout::OpenPi,
    };
    checkpoint::save(&params, layout, dtype, &out.join("model.safetensors"))?;
    std::fs::write(out.join("atvla.json"), serde_json::to_string_pretty(&cfg)?)?;
    if let Some(lr) =
        cfg.to_lerobot_config(&["base_0_rgb", "left_wrist_0_rgb", "right_wrist_0_rgb"])
    {
        // LeRobot's `PI0Policy.from_pretrained` opens the same directory.
        std::fs::write(out.join("config.json"), serde_json::to_string_pretty(&lr)?)?;
    }
    let n: usize = params.values().map(|t| t.elem_count()).sum();
    println!(
        "wrote {} ({} tensors, {:.3} B parameters) in {:.1} s",
        out.display(),
        params.len(),
        n as f64 / 1e9,
        t0.elapsed().as_secs_f64()
    );
    // The directory must open again through the normal loader.
    let _ = load_config(&out)?;
    Ok(())
}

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
use atvla::Pi0Config;
use atvla_embodiment::{Embodiment, NormStats};

use crate::device::DeviceArg;

mod bench;
mod dataset;
mod demo;
mod demo_report;
mod demo_train;
mod device;
mod knobs;
mod look;
mod mode_arg;
mod offline;
mod policy_load;
mod serve;
mod train;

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

#[derive(Debug, Clone, Copy, ValueEnum)]
pub(crate) enum DTypeArg {
    F32,
    Bf16,
}

impl DTypeArg {
    pub(crate) fn dtype(self) -> DType {
        match self {
            DTypeArg::F32 => DType::F32,
            DTypeArg::Bf16 => DType::BF16,
        }
    }
}

#[derive(Debug, Clone, Copy, ValueEnum)]
enum LayoutArg {
    Lerobot,
    Openpi,
}

#[derive(Debug, Clone, Copy, ValueEnum)]
pub(crate) enum StyleArg {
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
    /// Fine-tune a π0 checkpoint on a LeRobot dataset (flow matching; LoRA / named groups), or
    /// run AtVLA's staged post-training (--curriculum).
    Train(train::TrainArgs),
    /// Calibrate the gate's τ on held-out episodes (eq. threshold-selection): every step runs
    /// the base and the forced-crop path; writes calibration.json, samples.jsonl,
    /// u_vs_delta_e.png, and τ* into the policy directory's embodiment.json (or --out-policy).
    Calibrate(offline::CalibrateArgs),
    /// Evaluate a policy: offline on held-out episodes of a dataset, or in closed loop on the
    /// embedded tabletop simulator.
    #[command(subcommand)]
    Eval(EvalCmd),
    /// Sample one action chunk per batch row from an inputs file and write the actions.
    Infer(InferArgs),
    /// Serve a policy to openpi clients over websockets (openpi's protocol; GET /healthz).
    ///
    /// Images of any size are accepted (HWC or CHW, u8 or float in [0, 1], up to the embodiment's
    /// image.max_image_pixels); the model resizes them with padding and refinement crops come from
    /// the original pixels. τ, D_tr, h and K come from --embodiment, each overridable by its flag.
    /// The reply's `box` is [x1, y1, x2, y2] as fractions of camera `box_camera`'s original image.
    Serve(serve::ServeArgs),
    /// Time base π0, AtVLA with a quiet gate and AtVLA refining every step on one model, and
    /// project the cost at a trigger rate (the paper's Q4).
    Bench(bench::BenchArgs),
    /// Show where the policy looks: saliency over each camera, the chosen crop, diagnostics.
    Look(look::LookArgs),
    /// LeRobot datasets: info, sample, show, boxes, stats.
    Dataset(dataset::DatasetArgs),
    /// The embedded tabletop task: the report of the committed models (no subcommand, or
    /// `report`), expert demonstrations (`record`), the whole training (`train`), probes.
    Demo(demo::DemoArgs),
    /// Developer tools: random checkpoints for tests and benchmarks.
    #[command(subcommand)]
    Dev(DevCmd),
    // The spellings before `eval`, `bench`, `dataset stats` and `dev`: kept for one release.
    #[command(hide = true)]
    BenchPolicy(bench::BenchArgs),
    #[command(hide = true)]
    Stats(dataset::StatsArgs),
    #[command(hide = true)]
    InitRandom(InitRandomArgs),
    #[command(hide = true)]
    EvalOffline(offline::EvalArgs),
}

#[derive(Subcommand)]
enum EvalCmd {
    /// Action error of a checkpoint on held-out episodes per variant (pi0, registers, atvla
    /// with its trigger rate): a table on stdout and eval.json.
    Offline(offline::EvalArgs),
    /// Closed loop on the embedded tabletop (seeds START..START+EPISODES, apart from the
    /// recorded ones): success with a 95 % interval, trigger rate, policy time per step;
    /// OUT/summary.json, OUT/episodes.jsonl and a filmstrip PNG per episode.
    Sim(demo::EvalArgs),
}

#[derive(Subcommand)]
enum DevCmd {
    /// Write a randomly initialised checkpoint (published names) for tests and benchmarks.
    InitRandom(InitRandomArgs),
}

/// Base π0 sampling on a prepared inputs file (no gate, no crop: τ, D_tr, h and K do not apply).
#[derive(clap::Args, Debug)]
struct InferArgs {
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

#[derive(clap::Args, Debug)]
struct InitRandomArgs {
    /// Size preset (e.g. pi0, tiny, tiny-atvla, atvla) unless --config is given.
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
    /// `test`: 1-D tensors drawn too (nothing hides behind zero biases or unit norms);
    /// `train`: as the published towers are initialised, for a model trained from scratch.
    #[arg(long, value_enum, default_value_t = InitArg::Test)]
    init: InitArg,
}

#[derive(clap::ValueEnum, Clone, Copy, Debug)]
enum InitArg {
    Test,
    Train,
}

fn main() -> Result<()> {
    atvla::alloc::keep_freed_pages();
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
    dispatch(cli.cmd)
}

/// Runs `atvla ARGS…` in this process (the thread count stays this process's): the steps of
/// `atvla demo train` are the commands a user would type, parsed and checked the same way.
pub(crate) fn run_argv(args: &[String]) -> Result<()> {
    let cli = Cli::try_parse_from(std::iter::once("atvla".to_string()).chain(args.iter().cloned()))
        .map_err(|e| anyhow::anyhow!("atvla {}: {e}", args.join(" ")))?;
    dispatch(cli.cmd)
}

fn dispatch(cmd: Cmd) -> Result<()> {
    match cmd {
        Cmd::Train(args) => train::run(args),
        Cmd::Calibrate(args) => offline::calibrate(args),
        Cmd::Eval(EvalCmd::Offline(args)) => offline::eval_offline(args),
        Cmd::Eval(EvalCmd::Sim(args)) => demo::run_eval(args),
        Cmd::Infer(args) => infer(args),
        Cmd::Serve(args) => serve::run(args),
        Cmd::Bench(args) => bench::run(args),
        Cmd::Look(args) => look::run(args),
        Cmd::Dataset(args) => dataset::run(args),
        Cmd::Demo(args) => demo::run(args),
        Cmd::Dev(DevCmd::InitRandom(args)) => init_random(args),
        Cmd::BenchPolicy(args) => {
            deprecated("bench-policy", "bench");
            bench::run(args)
        }
        Cmd::Stats(args) => {
            deprecated("stats", "dataset stats");
            dataset::run_stats(args)
        }
        Cmd::InitRandom(args) => {
            deprecated("init-random", "dev init-random");
            init_random(args)
        }
        Cmd::EvalOffline(args) => {
            deprecated("eval-offline", "eval offline");
            offline::eval_offline(args)
        }
    }
}

/// The deprecation line of an old spelling (they work for one release).
pub(crate) fn deprecated(old: &str, new: &str) {
    tracing::warn!("`atvla {old}` is deprecated and will be removed: use `atvla {new}`");
}

fn infer(a: InferArgs) -> Result<()> {
    let embodiment = match &a.embodiment {
        Some(name) => {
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
            Some(e)
        }
        None => None,
    };
    let repeat = a.repeat.max(1);
    let dtype = a.dtype.dtype();
    let style: PromptStyle = a.prompt_style.into();
    let dev = a.device.open()?;
    let t0 = Instant::now();
    let model = Pi0Model::from_dir(&a.checkpoint, dtype, &dev)
        .with_context(|| format!("loading {}", a.checkpoint.display()))?;
    let load_s = t0.elapsed().as_secs_f64();
    let cfg = model.cfg.clone();
    let tok = match (&a.tokenizer, &a.prompt) {
        (Some(p), Some(_)) => Some(PromptTokenizer::from_file(p, cfg.max_token_len, style)?),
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
    for run in 0..repeat {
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
        std::fs::write(path, serde_json::to_string_pretty(&j)?)?;
    }
    let mut tensors = std::collections::HashMap::new();
    if let Some(e) = &embodiment {
        let states = batch.state.to_dtype(DType::F32)?.to_vec2::<f32>()?;
        let mut robot = Vec::new();
        for (bi, (chunk, state)) in rows.iter().zip(&states).enumerate() {
            let flat: Vec<f32> = chunk.iter().flatten().copied().collect();
            let raw = e.unnormalize_state(state);
            let acts = e
                .actions(&flat, chunk.len(), cfg.max_action_dim, &raw)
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
        let shape = (rows.len(), cfg.action_horizon, e.spec().action_dim);
        tensors.insert(
            "robot_actions".to_string(),
            candle_core::Tensor::from_vec(robot, shape, &Device::Cpu)?,
        );
    }
    if let Some(out) = a.out {
        tensors.insert("actions".to_string(), actions.to_device(&Device::Cpu)?);
        candle_core::safetensors::save(&tensors, &out)?;
        println!("wrote {}", out.display());
    }
    Ok(())
}

fn init_random(a: InitRandomArgs) -> Result<()> {
    let InitRandomArgs {
        preset,
        config,
        registers,
        out,
        layout,
        dtype,
        seed,
        init,
    } = a;
    let dtype = dtype.dtype();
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
    let init = match init {
        InitArg::Test => checkpoint::Init::Test,
        InitArg::Train => checkpoint::Init::Train,
    };
    let params = checkpoint::random_params_with(&cfg, seed, &Device::Cpu, init)?;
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
        "wrote {} ({} tensors, {n} parameters) in {:.1} s",
        out.display(),
        params.len(),
        t0.elapsed().as_secs_f64()
    );
    // The directory must open again through the normal loader.
    let _ = load_config(&out)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::CommandFactory;

    fn serve(extra: &[&str]) -> Result<serve::ServeArgs, clap::Error> {
        let mut argv = vec!["atvla", "serve", "--checkpoint", "DIR"];
        argv.extend_from_slice(extra);
        match Cli::try_parse_from(argv)?.cmd {
            Cmd::Serve(a) => Ok(a),
            _ => unreachable!("parsed the serve subcommand"),
        }
    }

    #[test]
    fn cli_definition_is_consistent() {
        Cli::command().debug_assert();
    }

    /// The verbs, and the spellings they replaced (hidden, working for one release).
    #[test]
    fn new_verbs_and_old_spellings_parse_to_the_same_commands() {
        let parse = |argv: &[&str]| Cli::try_parse_from(argv).map(|c| c.cmd);
        let ok = |argv: &[&str]| parse(argv).unwrap_or_else(|e| panic!("{argv:?}: {e}"));
        assert!(matches!(
            ok(&[
                "atvla",
                "eval",
                "offline",
                "--checkpoint",
                "D",
                "--dataset",
                "S"
            ]),
            Cmd::Eval(EvalCmd::Offline(_))
        ));
        assert!(matches!(
            ok(&[
                "atvla",
                "eval-offline",
                "--checkpoint",
                "D",
                "--dataset",
                "S"
            ]),
            Cmd::EvalOffline(_)
        ));
        assert!(matches!(
            ok(&["atvla", "eval", "sim", "--checkpoint", "D", "--out", "O"]),
            Cmd::Eval(EvalCmd::Sim(_))
        ));
        assert!(matches!(
            ok(&["atvla", "bench", "--preset", "tiny"]),
            Cmd::Bench(_)
        ));
        assert!(matches!(
            ok(&["atvla", "bench-policy", "--preset", "tiny"]),
            Cmd::BenchPolicy(_)
        ));
        assert!(matches!(
            ok(&["atvla", "dev", "init-random", "--out", "O"]),
            Cmd::Dev(DevCmd::InitRandom(_))
        ));
        assert!(matches!(
            ok(&["atvla", "init-random", "--out", "O"]),
            Cmd::InitRandom(_)
        ));
        assert!(matches!(
            ok(&["atvla", "dataset", "stats", "D", "--format", "openpi"]),
            Cmd::Dataset(_)
        ));
        assert!(matches!(
            ok(&["atvla", "stats", "D", "--format", "openpi"]),
            Cmd::Stats(_)
        ));
        for argv in [
            &["atvla", "demo"][..],
            &["atvla", "demo", "report", "--episodes", "3"],
            &["atvla", "demo", "probe"],
            &["atvla", "demo", "probe", "--frames", "40"],
            &["atvla", "demo", "probe", "--episodes", "40"],
            &["atvla", "demo", "--probe-frames", "0"],
            &["atvla", "demo", "eval", "--checkpoint", "D", "--out", "O"],
        ] {
            assert!(matches!(ok(argv), Cmd::Demo(_)), "{argv:?}");
        }
        // The old spellings stay out of the help.
        let help = Cli::command().render_long_help().to_string();
        for old in ["bench-policy", "eval-offline", "init-random", "stats"] {
            let listed = help
                .lines()
                .any(|l| l.trim_start().starts_with(&format!("{old} ")));
            assert!(!listed, "{old} is listed:\n{help}");
        }
    }

    #[test]
    fn serve_takes_the_flags_the_python_tests_use() {
        let a = serve(&[
            "--tokenizer",
            "tok.json",
            "--embodiment",
            "libero",
            "--mode",
            "atvla",
            "--samples",
            "4",
            "--tau",
            "0",
            "--port",
            "9000",
            "--api-key",
            "KEY",
            "--debug-delay-ms",
            "250",
            "--device",
            "cpu",
        ])
        .unwrap();
        assert_eq!(a.policy.embodiment.as_deref(), Some("libero"));
        assert_eq!(a.mode, atvla_types::Mode::Atvla);
        assert_eq!(a.policy.knobs.samples, Some(4));
        assert_eq!(a.policy.knobs.tau, Some(0.0));
        assert_eq!((a.port, a.debug_delay_ms), (9000, 250));
        assert_eq!(a.api_key.as_deref(), Some("KEY"));
        assert_eq!(a.policy.device, DeviceArg::Cpu);
        // The old flag still works; modes the protocol cannot feed are not offered.
        assert_eq!(
            serve(&["--adapter", "aloha"])
                .unwrap()
                .policy
                .embodiment
                .as_deref(),
            Some("aloha")
        );
        assert!(serve(&["--mode", "external-crop"]).is_err());
        assert!(serve(&["--tau", "0.1", "--force-refine"]).is_err());
        assert!(serve(&["--tau", "0.1", "--no-refine"]).is_err());
        assert_eq!(
            serve(&["--device", "cuda:1"]).unwrap().policy.device,
            DeviceArg::Cuda(1)
        );
        // Nothing but the directory is needed; every other setting is an override.
        let bare = serve(&[]).unwrap();
        assert_eq!(bare.policy.embodiment, None);
        assert!(bare.policy.prompt_style.is_none());
        assert!(!bare.policy.allow_stats_mismatch);
    }
}

//! `atvla`: run, serve and benchmark AtVLA / π0 policies.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::Result;
use candle_core::{DType, Device};
use clap::{Parser, Subcommand, ValueEnum};

use atvla::data::tokenizer::PromptStyle;
use atvla::model::checkpoint::{self, CheckpointLayout};
use atvla::model::load_config;
use atvla::Pi0Config;

mod bench;
mod dataset;
mod demo;
mod demo_report;
mod demo_steps;
mod demo_train;
mod device;
mod infer;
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
    Infer(infer::InferArgs),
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

#[derive(clap::Args, Debug)]
pub(crate) struct InitRandomArgs {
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

impl InitRandomArgs {
    /// Size `preset` into `out`, initialised for training from scratch (`--init train`), every
    /// other flag at its default.
    pub(crate) fn train_init(preset: &str, out: PathBuf, seed: u64) -> Self {
        Self {
            preset: preset.into(),
            config: None,
            registers: None,
            out,
            layout: LayoutArg::Lerobot,
            dtype: DTypeArg::F32,
            seed,
            init: InitArg::Train,
        }
    }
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
    let trains = match &cli.cmd {
        Cmd::Train(_) => true,
        Cmd::Demo(d) => d.trains(),
        _ => false,
    };
    // Training's element-wise ops stay on rayon's threads (see `atvla::threads`); before any
    // candle op and before any other thread starts.
    if trains && atvla::threads::elementwise_on_calling_thread() {
        tracing::debug!("candle's element-wise ops on the calling thread (CANDLE_NUM_THREADS=1)");
    }
    dispatch(cli.cmd)
}

fn dispatch(cmd: Cmd) -> Result<()> {
    match cmd {
        Cmd::Train(args) => train::run(args),
        Cmd::Calibrate(args) => offline::calibrate(args),
        Cmd::Eval(EvalCmd::Offline(args)) => offline::eval_offline(args),
        Cmd::Eval(EvalCmd::Sim(args)) => demo::run_eval(args),
        Cmd::Infer(args) => infer::run(args),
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

pub(crate) fn init_random(a: InitRandomArgs) -> Result<()> {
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
    use crate::device::DeviceArg;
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

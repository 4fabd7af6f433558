//! A policy server backed by [`StubPolicy`]: for protocol tests, client smoke runs and load benchmarks.
//!
//! ```text
//! cargo run -p atvla-serve --example stub_server -- --port 8000 --embodiment libero --sleep-ms 0
//! ```
//!
//! Prints `listening on HOST:PORT` on stdout once bound (useful with `--port 0`).

use std::sync::Arc;
use std::time::Duration;

use anyhow::Context;
use atvla_serve::{Adapter, Embodiment, NormStats, Server, ServerConfig, StubFailure, StubPolicy};
use clap::Parser;

#[derive(Parser, Debug)]
#[command(about = "openpi-compatible websocket server with a stub policy")]
struct Args {
    /// Address to bind.
    #[arg(long, default_value = "127.0.0.1")]
    host: String,
    /// Port (0 picks a free one).
    #[arg(long, default_value_t = 8000)]
    port: u16,
    /// Embodiment preset (libero, aloha, droid, tabletop) or path to an embodiment JSON file.
    #[arg(long, default_value = "libero", alias = "adapter")]
    embodiment: String,
    /// openpi norm_stats.json to use instead of the embodiment's.
    #[arg(long)]
    norm_stats: Option<String>,
    /// Rows of the returned action chunk.
    #[arg(long, default_value_t = 50)]
    horizon: usize,
    /// Model action width (pi0 pads to 32).
    #[arg(long, default_value_t = 32)]
    action_dim: usize,
    /// Value of every normalised action element.
    #[arg(long, default_value_t = 0.0)]
    fill: f32,
    /// Simulated inference time in milliseconds.
    #[arg(long, default_value_t = 0)]
    sleep_ms: u64,
    /// Make every inference fail with this message.
    #[arg(long)]
    fail: Option<String>,
    /// Make every inference panic.
    #[arg(long)]
    panic: bool,
    /// JSON object added to every reply's diagnostics, e.g. '{"fired": true, "box": [0.2, 0.2, 0.6, 0.6]}'.
    #[arg(long)]
    diagnostics: Option<String>,
    /// Inferences at once across connections.
    #[arg(long, default_value_t = 1)]
    max_concurrency: usize,
    /// Largest accepted message in bytes.
    #[arg(long, default_value_t = 16 << 20)]
    max_message_bytes: usize,
    /// Per-request timeout in seconds (0: none).
    #[arg(long, default_value_t = 600.0)]
    timeout_s: f64,
    /// Require `Authorization: Api-Key <key>`.
    #[arg(long)]
    api_key: Option<String>,
}

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()),
        )
        .with_writer(std::io::stderr)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .init();
    let args = Args::parse();
    let mut embodiment = Embodiment::load(&args.embodiment)?;
    if let Some(path) = &args.norm_stats {
        embodiment = embodiment.with_norm_stats(NormStats::from_json_file(path)?)?;
    }
    let adapter = Adapter::new(embodiment);
    let mut policy = StubPolicy::new(args.horizon, args.action_dim)
        .with_fill(args.fill)
        .with_sleep(Duration::from_millis(args.sleep_ms));
    if let Some(msg) = args.fail {
        policy = policy.with_failure(StubFailure::Error(msg));
    }
    if args.panic {
        policy = policy.with_failure(StubFailure::Panic);
    }
    if let Some(d) = &args.diagnostics {
        let v: serde_json::Value = serde_json::from_str(d).context("--diagnostics must be JSON")?;
        let serde_json::Value::Object(m) = v else {
            anyhow::bail!("--diagnostics must be a JSON object")
        };
        policy = policy.with_diagnostics(m);
    }
    let config = ServerConfig {
        host: args.host,
        port: args.port,
        max_message_bytes: args.max_message_bytes,
        max_concurrent_inferences: args.max_concurrency,
        request_timeout: (args.timeout_s > 0.0).then(|| Duration::from_secs_f64(args.timeout_s)),
        api_key: args.api_key,
        ..ServerConfig::default()
    };
    let server = Server::bind(config, Arc::new(policy), adapter).await?;
    println!("listening on {}", server.local_addr());
    // No signal handler: SIGINT/SIGTERM end the process at once, open connections included.
    server.run().await?;
    Ok(())
}

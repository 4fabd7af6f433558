//! `atvla serve`: the AtVLA / π0 policy behind the openpi websocket protocol.

use std::sync::Arc;
use std::time::Duration;

use anyhow::Result;
use atvla::policy::atvla::AtvlaPolicy;
use atvla::policy::gate::Gate;
use atvla_serve::{Adapter, ModelOutput, PolicyError, Server, ServerConfig};
use atvla_types::{Mode, Observation};
use serde_json::{json, Map, Value};

use crate::policy_load::{self, PolicyArgs};

/// Flags of `atvla serve` (its help text is on `Cmd::Serve`).
#[derive(clap::Args, Debug)]
pub struct ServeArgs {
    #[command(flatten)]
    pub policy: PolicyArgs,
    /// Policy variant (external-crop is not offered: the openpi protocol carries no box).
    #[arg(long, value_parser = crate::mode_arg::OWN_CROP_MODES, default_value_t = Mode::Atvla)]
    pub mode: Mode,
    /// Seed of the sampler noise (advanced on every request).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    #[arg(long, default_value = "127.0.0.1")]
    pub host: String,
    #[arg(long, default_value_t = 8000)]
    pub port: u16,
    /// Inferences at once across all connections.
    #[arg(long, default_value_t = 1)]
    pub max_concurrency: usize,
    /// Largest accepted websocket message in bytes.
    #[arg(long, default_value_t = 16 << 20)]
    pub max_message_bytes: usize,
    /// Per-request timeout in seconds (0: none).
    #[arg(long, default_value_t = 600.0)]
    pub timeout_s: f64,
    /// Require `Authorization: Api-Key <key>`.
    #[arg(long, env = "ATVLA_API_KEY")]
    pub api_key: Option<String>,
    /// Test knob: sleep this many ms inside every inference (keepalive tests use it to make an
    /// inference outlast the client's ping timeout). Leave at 0 in deployments.
    #[arg(long, default_value_t = 0)]
    pub debug_delay_ms: u64,
}

/// Diagnostics fields not sent in the reply's `atvla` map: boxes in other frames than `box`, and the
/// camera (sent as `box_camera`).
const WIRE_OMITTED: &[&str] = &["box_original", "box_input", "box_normalized", "view"];

/// The library policy behind the server's interface: embodiment output in, model-space actions and
/// AtVLA diagnostics out.
struct ServedPolicy {
    inner: AtvlaPolicy,
    metadata: Value,
    delay: Duration,
}

impl atvla_serve::Policy for ServedPolicy {
    fn metadata(&self) -> Value {
        self.metadata.clone()
    }

    fn infer(&self, obs: Observation) -> Result<ModelOutput, PolicyError> {
        if !self.delay.is_zero() {
            std::thread::sleep(self.delay);
        }
        // The images were checked against their headers by the adapter; `infer` checks them
        // again (an image error is the client's fault, below).
        let out = self.inner.infer(&obs).map_err(|e| match e {
            // The observation itself was wrong: the client's fault.
            atvla::Error::Input(m) => PolicyError::InvalidInput(m),
            atvla::Error::Image(e) => PolicyError::InvalidInput(e.to_string()),
            // Model, configuration or numerical failures: the server's.
            other => PolicyError::inference(format!("{other:#}")),
        })?;
        let d = &out.diagnostics;
        let mut diagnostics = Map::new();
        diagnostics.insert("uncertainty".into(), json!(d.uncertainty));
        diagnostics.insert("fired".into(), json!(d.fired));
        diagnostics.insert("refined".into(), json!(d.refined));
        // The one box on the wire: [x1, y1, x2, y2] as fractions of the ORIGINAL image of camera
        // `box_camera` as the client sent it (LIBERO's overlay draws it when that is camera 0).
        diagnostics.insert("box".into(), json!(d.crop.map(|c| c.box_normalized)));
        diagnostics.insert("box_camera".into(), json!(d.crop.map(|c| c.camera)));
        let mut full =
            serde_json::to_value(d).map_err(|e| PolicyError::inference(e.to_string()))?;
        if let Value::Object(m) = &mut full {
            // One box type on the wire (`box` above): the pixel-frame copies stay in the server.
            for k in WIRE_OMITTED {
                m.remove(*k);
            }
            // Present on every reply, null when no crop was chosen.
            m.entry("window_score").or_insert(Value::Null);
        }
        diagnostics.insert("atvla".into(), full);
        Ok(ModelOutput {
            actions: out.actions,
            horizon: out.horizon,
            action_dim: out.action_dim,
            diagnostics,
        })
    }
}

pub fn run(a: ServeArgs) -> Result<()> {
    let opened = policy_load::open(&a.policy, "libero")?;
    opened.log();
    let policy_cfg = opened.knobs.policy_config(a.mode, a.seed);
    let embodiment = opened.embodiment;
    if policy_cfg.mode == Mode::Atvla && policy_cfg.gate == Gate::Never {
        tracing::warn!(
            embodiment = embodiment.name(),
            "no τ (none calibrated for this policy and no --tau given): the gate never fires, yet K = {} chunks are sampled per request (their mean is returned and U is reported); use --mode pi0 for the base policy",
            policy_cfg.samples
        );
    }
    let (model, tok) = (opened.model, opened.tokenizer);
    let metadata = json!({
        "policy": "atvla",
        "mode": policy_cfg.mode,
        "embodiment": embodiment.name(),
        "device": a.policy.device.to_string(),
        "action_horizon": model.cfg.action_horizon,
        "action_dim": embodiment.spec().action_dim,
        "num_registers": model.cfg.vision.num_registers,
        "samples": policy_cfg.samples,
        "executed_horizon": policy_cfg.horizon_executed,
        "translational_dims": policy_cfg.translational_dims,
        "gate": policy_cfg.gate,
        "tau": policy_cfg.gate.tau(),
        "norm_stats": opened.norm_stats.map(|p| p.display().to_string()),
    });
    let policy = AtvlaPolicy::new(model, Some(tok), policy_cfg)?;
    let served = Arc::new(ServedPolicy {
        inner: policy,
        metadata,
        delay: Duration::from_millis(a.debug_delay_ms),
    });
    let server = ServerConfig {
        host: a.host,
        port: a.port,
        max_message_bytes: a.max_message_bytes,
        max_concurrent_inferences: a.max_concurrency,
        request_timeout: timeout(a.timeout_s),
        api_key: a.api_key,
        ..ServerConfig::default()
    };
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()?;
    rt.block_on(async move {
        let server = Server::bind(server, served, Adapter::new(embodiment)).await?;
        println!("listening on {}", server.local_addr());
        server.run().await?;
        Ok::<_, anyhow::Error>(())
    })
}

pub fn timeout(s: f64) -> Option<Duration> {
    (s > 0.0 && s.is_finite()).then(|| Duration::from_secs_f64(s))
}

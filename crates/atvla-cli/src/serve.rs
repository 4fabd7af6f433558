//! `atvla serve`: the AtVLA / π0 policy behind the openpi websocket protocol.

use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use anyhow::{bail, Context, Result};
use atvla::data::image::ImageU8;
use atvla::data::tokenizer::{PromptStyle, PromptTokenizer};
use atvla::model::Pi0Model;
use atvla::policy::atvla::{AtvlaPolicy, Mode, Observation, PolicyConfig};
use atvla::policy::gate::Gate;
use atvla_serve::{Adapter, ModelInput, ModelOutput, NormStats, PolicyError, Server, ServerConfig};
use candle_core::{DType, Device};
use serde_json::{json, Map, Value};

pub struct ServeArgs {
    pub checkpoint: PathBuf,
    pub tokenizer: Option<PathBuf>,
    pub prompt_style: PromptStyle,
    pub adapter: String,
    pub norm_stats: Option<PathBuf>,
    pub dtype: DType,
    pub policy: PolicyConfig,
    pub server: ServerConfig,
}

/// The library policy behind the server's interface: adapter output in, model-space actions and
/// AtVLA diagnostics out.
struct ServedPolicy {
    inner: AtvlaPolicy,
    metadata: Value,
}

impl atvla_serve::Policy for ServedPolicy {
    fn metadata(&self) -> Value {
        self.metadata.clone()
    }

    fn infer(&self, input: ModelInput) -> Result<ModelOutput, PolicyError> {
        let images = input
            .images
            .into_iter()
            .map(|i| {
                i.map(|c| ImageU8::new(c.height, c.width, c.data))
                    .transpose()
                    .map_err(|e| PolicyError::InvalidInput(e.to_string()))
            })
            .collect::<Result<Vec<_>, _>>()?;
        let obs = Observation {
            images,
            state: input.state,
            prompt: input.prompt,
            external_box: None,
            crop_camera: 0,
        };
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
        // The crop box as fractions of the image of camera `box_camera` (LIBERO's overlay draws
        // it when that is the base camera, 0).
        diagnostics.insert("box".into(), json!(d.box_normalized));
        diagnostics.insert("box_camera".into(), json!(d.view));
        diagnostics.insert(
            "atvla".into(),
            serde_json::to_value(d).map_err(|e| PolicyError::inference(e.to_string()))?,
        );
        Ok(ModelOutput {
            actions: out.actions,
            horizon: out.horizon,
            action_dim: out.action_dim,
            diagnostics,
        })
    }
}

pub fn run(a: ServeArgs) -> Result<()> {
    if a.policy.mode == Mode::ExternalCrop {
        bail!("mode external-crop needs a box per request, which openpi's protocol does not carry");
    }
    if a.policy.mode == Mode::Atvla && a.policy.gate == Gate::Never {
        tracing::warn!(
            "no --tau: the gate never fires, yet K = {} chunks are sampled per request (their mean is returned and U is reported); use --mode pi0 for the base policy",
            a.policy.samples
        );
    }
    let dev = Device::Cpu;
    let model = Pi0Model::from_dir(&a.checkpoint, a.dtype, &dev)
        .with_context(|| format!("loading {}", a.checkpoint.display()))?;
    let tok_path = a
        .tokenizer
        .clone()
        .unwrap_or_else(|| a.checkpoint.join("tokenizer.json"));
    if !tok_path.exists() {
        bail!(
            "no tokenizer: {} does not exist (pass --tokenizer PATH/tokenizer.json)",
            tok_path.display()
        );
    }
    let tok = PromptTokenizer::from_file(&tok_path, model.cfg.max_token_len, a.prompt_style)?;
    let mut adapter = Adapter::load(&a.adapter)?;
    let stats = a
        .norm_stats
        .clone()
        .or_else(|| Some(a.checkpoint.join("norm_stats.json")).filter(|p| p.exists()));
    if let Some(p) = stats {
        adapter = adapter
            .with_norm_stats(NormStats::from_json_file(&p)?)
            .with_context(|| format!("norm stats {}", p.display()))?;
    } else if !adapter.has_norm_stats() {
        tracing::warn!("no norm_stats.json: states and actions pass through unnormalised");
    }
    let metadata = json!({
        "policy": "atvla",
        "mode": a.policy.mode,
        "action_horizon": model.cfg.action_horizon,
        "num_registers": model.cfg.vision.num_registers,
        "samples": a.policy.samples,
        "gate": a.policy.gate,
        "tau": a.policy.gate.tau(),
    });
    let policy = AtvlaPolicy::new(model, Some(tok), a.policy)?;
    let served = Arc::new(ServedPolicy {
        inner: policy,
        metadata,
    });
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()?;
    rt.block_on(async move {
        let server = Server::bind(a.server, served, adapter).await?;
        println!("listening on {}", server.local_addr());
        server.run().await?;
        Ok::<_, anyhow::Error>(())
    })
}

pub fn parse_mode(s: &str) -> Result<Mode> {
    Ok(match s {
        "pi0" => Mode::Pi0,
        "registers" => Mode::Registers,
        "external-crop" => Mode::ExternalCrop,
        "atvla" => Mode::Atvla,
        other => bail!("unknown mode `{other}` (pi0, registers, atvla)"),
    })
}

pub fn timeout(s: f64) -> Option<Duration> {
    (s > 0.0).then(|| Duration::from_secs_f64(s))
}

//! The policy interface the server drives, and a stub policy for tests and load benchmarks.
//!
//! The server owns everything embodiment-specific (request keys, image layout, normalisation, delta
//! actions; see [`crate::adapter`] and the `atvla-embodiment` crate); a [`Policy`] only sees model-space tensors: camera slots, a
//! normalised state and a prompt in, normalised actions out. That keeps this crate free of candle and
//! lets the CLI plug in the real pi0.

use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Duration;

use serde_json::{Map, Value};

pub use atvla_types::{ActionReply, Observation, RgbImage};

/// What the model returns for one request: the normalised model-space chunk (`action_dim` may be
/// the padded model width, 32 for π0; the adapter keeps the embodiment's leading dimensions) and
/// extra per-request information (uncertainty, whether refinement fired, crop box, per-phase
/// timing, …). Each diagnostics entry becomes a top-level key of the reply; keys that collide with
/// the protocol's own (`actions`, `server_timing`, `policy_timing`) are dropped with a warning.
pub type ModelOutput = ActionReply<Map<String, Value>>;

/// Why a policy could not answer.
#[derive(Debug, thiserror::Error)]
pub enum PolicyError {
    /// The input is acceptable on the wire but not for this model (e.g. a prompt too long for the
    /// tokenizer). Logged and reported like a request validation error.
    #[error("invalid model input: {0}")]
    InvalidInput(String),
    /// Inference failed.
    #[error("inference failed: {0}")]
    Inference(String),
}

impl PolicyError {
    /// An inference failure with a message (e.g. `format!("{err:#}")` of an `anyhow::Error`).
    pub fn inference(msg: impl std::fmt::Display) -> Self {
        PolicyError::Inference(msg.to_string())
    }
}

/// A model behind the server. `infer` is called on a blocking thread, possibly from several threads at
/// once when `ServerConfig::max_concurrent_inferences > 1`.
pub trait Policy: Send + Sync + 'static {
    /// Merged into the metadata message sent first on every connection (must be a JSON object or
    /// null). Read once, when the server starts.
    fn metadata(&self) -> Value {
        Value::Object(Map::new())
    }

    /// Runs the model on one observation.
    fn infer(&self, input: Observation) -> Result<ModelOutput, PolicyError>;
}

/// How a [`StubPolicy`] misbehaves, for failure tests.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum StubFailure {
    /// Return `PolicyError::Inference` with this message.
    Error(String),
    /// Panic inside `infer` (the server must survive it).
    Panic,
}

/// A policy that answers immediately (or after a configurable sleep) with a constant action chunk.
#[derive(Debug)]
pub struct StubPolicy {
    /// Rows of the returned chunk.
    pub horizon: usize,
    /// Columns of the returned chunk (model width; 32 like pi0 by default).
    pub action_dim: usize,
    /// Value of every returned element (normalised space).
    pub fill: f32,
    /// Simulated inference time.
    pub sleep: Duration,
    /// Forced failure, if any.
    pub failure: Option<StubFailure>,
    /// Added to every output's diagnostics.
    pub diagnostics: Map<String, Value>,
    /// Extra metadata.
    pub metadata: Map<String, Value>,
    calls: AtomicU64,
}

impl Default for StubPolicy {
    fn default() -> Self {
        StubPolicy::new(50, 32)
    }
}

impl StubPolicy {
    /// A stub returning zeros of `[horizon, action_dim]` with no delay.
    pub fn new(horizon: usize, action_dim: usize) -> Self {
        StubPolicy {
            horizon,
            action_dim,
            fill: 0.0,
            sleep: Duration::ZERO,
            failure: None,
            diagnostics: Map::new(),
            metadata: Map::new(),
            calls: AtomicU64::new(0),
        }
    }

    /// Sets the simulated inference time.
    pub fn with_sleep(mut self, sleep: Duration) -> Self {
        self.sleep = sleep;
        self
    }

    /// Sets a forced failure.
    pub fn with_failure(mut self, failure: StubFailure) -> Self {
        self.failure = Some(failure);
        self
    }

    /// Sets the value of every returned element.
    pub fn with_fill(mut self, fill: f32) -> Self {
        self.fill = fill;
        self
    }

    /// Adds constant diagnostics to every output.
    pub fn with_diagnostics(mut self, diagnostics: Map<String, Value>) -> Self {
        self.diagnostics = diagnostics;
        self
    }

    /// Number of `infer` calls so far (including failed ones).
    pub fn calls(&self) -> u64 {
        self.calls.load(Ordering::Relaxed)
    }
}

impl Policy for StubPolicy {
    fn metadata(&self) -> Value {
        let mut m = self.metadata.clone();
        m.insert("policy".into(), Value::from("stub"));
        m.insert("action_horizon".into(), Value::from(self.horizon));
        Value::Object(m)
    }

    fn infer(&self, input: Observation) -> Result<ModelOutput, PolicyError> {
        self.calls.fetch_add(1, Ordering::Relaxed);
        if !self.sleep.is_zero() {
            std::thread::sleep(self.sleep);
        }
        match &self.failure {
            Some(StubFailure::Error(msg)) => return Err(PolicyError::Inference(msg.clone())),
            Some(StubFailure::Panic) => panic!("StubPolicy was asked to panic"),
            None => {}
        }
        let mut diagnostics = self.diagnostics.clone();
        diagnostics.insert(
            "stub".into(),
            serde_json::json!({
                "cameras": input.images.iter().map(|i| i.is_some()).collect::<Vec<_>>(),
                "state_dim": input.state.len(),
                "prompt_chars": input.prompt.chars().count(),
            }),
        );
        Ok(ModelOutput {
            actions: vec![self.fill; self.horizon * self.action_dim],
            horizon: self.horizon,
            action_dim: self.action_dim,
            diagnostics,
        })
    }
}

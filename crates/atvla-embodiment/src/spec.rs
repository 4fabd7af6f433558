//! The serialisable description of an embodiment (what a preset JSON file holds).

use std::path::PathBuf;

use serde::{Deserialize, Serialize};
use serde_json::{Map, Value};

use crate::image::ImageSpec;
use crate::key::KeyPath;
use crate::norm::{NormMode, NormStats};

/// One request camera and the model slot it feeds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraSpec {
    /// Where the image is in the request.
    pub key: KeyPath,
    /// Model camera slot (pi0: 0 base, 1 left wrist, 2 right wrist).
    pub slot: usize,
    /// Whether a request without it is refused; otherwise the slot is left empty (masked).
    #[serde(default = "yes")]
    pub required: bool,
}

/// Where the state comes from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StateSpec {
    /// Keys concatenated in order (each a numeric array of ≤ 1 dimension, a list of numbers, or a number).
    pub keys: Vec<KeyPath>,
    /// Required total length.
    pub dim: usize,
}

/// Where the prompt comes from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PromptSpec {
    /// Request key of the prompt.
    #[serde(default = "prompt_key")]
    pub key: KeyPath,
    /// Used when the request has none (openpi `InjectDefaultPrompt`); with no default a prompt is required.
    #[serde(default)]
    pub default: Option<String>,
}

impl Default for PromptSpec {
    fn default() -> Self {
        PromptSpec {
            key: prompt_key(),
            default: None,
        }
    }
}

/// A fixed, embodiment-specific transform that is code rather than data.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EmbodimentTransform {
    /// openpi `aloha_policy.py` with `adapt_to_pi=True`: flip joints 1, 2, 8, 9 and map the grippers
    /// (dims 6, 13) between ALOHA's linear space and pi0's angular space. Needs 14-D state and actions.
    AlohaAdaptToPi,
}

/// Element type of the returned `actions`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum ActionDtype {
    /// `<f4` (compact; what AtVLA sends by default).
    #[default]
    F32,
    /// `<f8` (what openpi most likely sends: float64 norm stats promote the output).
    F64,
}

/// The AtVLA parameters that depend on the embodiment (paper §Uncertainty-Gated Refinement and
/// Appendix "Threshold Calibration").
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AtvlaParams {
    /// τ: refine when `U_t > τ` (eq. uncertainty). The scale of `U_t` depends on the embodiment's
    /// action normalisation, so τ is calibrated per embodiment (eq. threshold-selection). `null`:
    /// not calibrated, the gate never fires.
    #[serde(default)]
    pub tau: Option<f64>,
    /// `D_tr`: the action dims whose disagreement forms `U_t` (the end-effector translation on
    /// LIBERO; for joint-space robots the arm joints).
    pub translational_dims: Vec<usize>,
    /// `h`: actions executed before the next query; `U_t` and the saliency map cover them.
    pub executed_horizon: usize,
    /// `K`: action chunks sampled for the gate.
    #[serde(default = "four")]
    pub samples: usize,
    /// `K_r`: chunks drawn on the crop-extended prefix when refinement fires, their mean
    /// executed (the first `K_r` of the K noise rows). The paper draws one ("one additional
    /// action generation rather than repeating all K samples", Appendix "Threshold
    /// Calibration"), the default; `K_r = K` compares a mean with a mean, so the gate weighs
    /// the crop and not the averaging. Left out of the JSON at 1.
    #[serde(default = "one", skip_serializing_if = "is_one")]
    pub refine_samples: usize,
}

impl Default for AtvlaParams {
    fn default() -> Self {
        AtvlaParams {
            tau: None,
            translational_dims: vec![0, 1, 2],
            executed_horizon: 5,
            samples: 4,
            refine_samples: 1,
        }
    }
}

/// The serialisable description of an embodiment.
///
/// Normalisation statistics come from, in order: `norm_stats` (inline), `norm_stats_path` (a file,
/// relative to the spec file), or the first of `norm_stats_in_checkpoint` (paths relative to the
/// checkpoint directory, where openpi keeps `assets/<asset_id>/norm_stats.json`) that exists.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EmbodimentSpec {
    /// Name for logs and metadata.
    pub name: String,
    /// Number of model camera slots.
    #[serde(default = "three")]
    pub num_slots: usize,
    /// Request cameras.
    pub cameras: Vec<CameraSpec>,
    /// Image checks.
    #[serde(default)]
    pub image: ImageSpec,
    /// State source.
    pub state: StateSpec,
    /// Prompt source.
    #[serde(default)]
    pub prompt: PromptSpec,
    /// Action dimensions returned to the client (leading dims of the model output).
    pub action_dim: usize,
    /// Dims where the model predicts actions relative to the state (openpi `DeltaActions`); the
    /// unnormalised state is added back. Empty: absolute actions.
    #[serde(default)]
    pub delta_action_mask: Vec<bool>,
    /// Normalisation of state and actions.
    #[serde(default)]
    pub normalization: NormMode,
    /// openpi `norm_stats.json`, relative to the spec file.
    #[serde(default)]
    pub norm_stats_path: Option<PathBuf>,
    /// Inline stats.
    #[serde(default)]
    pub norm_stats: Option<NormStats>,
    /// Candidate `norm_stats.json` locations inside a checkpoint directory, first found wins.
    #[serde(default)]
    pub norm_stats_in_checkpoint: Vec<PathBuf>,
    /// Embodiment transform, if any.
    #[serde(default)]
    pub transform: Option<EmbodimentTransform>,
    /// dtype of the returned actions.
    #[serde(default)]
    pub action_dtype: ActionDtype,
    /// Merged into the connection's metadata message.
    #[serde(default)]
    pub metadata: Map<String, Value>,
    /// τ, D_tr, h and K for this embodiment.
    #[serde(default)]
    pub atvla: AtvlaParams,
}

fn yes() -> bool {
    true
}
fn three() -> usize {
    3
}
fn four() -> usize {
    4
}
fn one() -> usize {
    1
}
fn is_one(v: &usize) -> bool {
    *v == 1
}
fn prompt_key() -> KeyPath {
    KeyPath::key("prompt")
}

/// What is inconsistent in a spec, or `Ok`.
pub(crate) fn check(spec: &EmbodimentSpec) -> Result<(), String> {
    if spec.num_slots == 0 {
        return Err("num_slots must be at least 1".into());
    }
    if spec.cameras.is_empty() {
        return Err("at least one camera is needed".into());
    }
    let mut used = vec![false; spec.num_slots];
    for cam in &spec.cameras {
        if cam.key.0.is_empty() {
            return Err("empty camera key".into());
        }
        if cam.slot >= spec.num_slots {
            return Err(format!(
                "camera {} uses slot {} of {}",
                cam.key, cam.slot, spec.num_slots
            ));
        }
        if std::mem::replace(&mut used[cam.slot], true) {
            return Err(format!("slot {} is fed by two cameras", cam.slot));
        }
    }
    if spec.state.keys.is_empty()
        || spec.state.keys.iter().any(|k| k.0.is_empty())
        || spec.state.dim == 0
    {
        return Err("state needs at least one key and a positive dim".into());
    }
    if spec.prompt.key.0.is_empty() {
        return Err("empty prompt key".into());
    }
    if spec.action_dim == 0 {
        return Err("action_dim must be positive".into());
    }
    if spec.delta_action_mask.len() > spec.action_dim
        || spec.delta_action_mask.len() > spec.state.dim
    {
        return Err("delta_action_mask is longer than the actions or the state".into());
    }
    if matches!(spec.image.height_width, Some([0, _] | [_, 0])) {
        return Err("image.height_width must be positive".into());
    }
    if spec.image.max_image_pixels == 0 {
        return Err("image.max_image_pixels must be positive".into());
    }
    if spec.transform == Some(EmbodimentTransform::AlohaAdaptToPi)
        && (spec.state.dim != 14 || spec.action_dim != 14)
    {
        return Err("aloha_adapt_to_pi needs 14-D state and actions".into());
    }
    if spec.norm_stats.is_some() && spec.norm_stats_path.is_some() {
        return Err("set norm_stats or norm_stats_path, not both".into());
    }
    let a = &spec.atvla;
    if let Some(t) = a.tau {
        if !t.is_finite() || t < 0.0 {
            return Err(format!(
                "atvla.tau must be a finite U_t >= 0 (or null), got {t}"
            ));
        }
    }
    if a.translational_dims.is_empty() {
        return Err("atvla.translational_dims (D_tr) must not be empty".into());
    }
    if let Some(&d) = a.translational_dims.iter().find(|&&d| d >= spec.action_dim) {
        return Err(format!(
            "atvla.translational_dims has dim {d}, but there are {} action dims",
            spec.action_dim
        ));
    }
    if a.executed_horizon == 0 {
        return Err("atvla.executed_horizon (h) must be at least 1".into());
    }
    if a.samples == 0 {
        return Err("atvla.samples (K) must be at least 1".into());
    }
    if a.refine_samples == 0 || a.refine_samples > a.samples {
        return Err(format!(
            "atvla.refine_samples (K_r) must lie in 1..=K = {}, got {}",
            a.samples, a.refine_samples
        ));
    }
    Ok(())
}

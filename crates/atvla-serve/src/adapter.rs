//! Embodiment adapters as data: how a robot's request maps onto the model's inputs, and how the model's
//! output maps back onto the robot's actions.
//!
//! An [`AdapterSpec`] is plain serde data (loadable from JSON) that reproduces one openpi
//! `*Inputs`/`*Outputs` pair plus the surrounding transforms of openpi's policy pipeline
//! (`openpi: src/openpi/policies/policy_config.py`):
//!
//! ```text
//! request ─ cameras → slots, images → HWC u8 ─ state (concat keys) ─ embodiment transform ─ Normalize ─▶ model
//! model ─▶ keep action_dim ─ Unnormalize ─ AbsoluteActions (delta mask, unnormalised state) ─ embodiment transform ─ reply
//! ```
//!
//! Built-in presets (sources are openpi HEAD, `src/openpi/policies/*_policy.py` and
//! `src/openpi/training/config.py`):
//! - `libero` (`pi0_libero`): `observation/image` → slot 0 (base), `observation/wrist_image` → slot 1
//!   (left wrist), slot 2 missing; state `observation/state` (8 values); 7 actions; delta mask on the first 6
//!   (`extra_delta_transform=True`).
//! - `aloha` (`pi0_aloha`, `AlohaInputs(adapt_to_pi=True)`): `images.cam_high` → slot 0 (required),
//!   `images.cam_left_wrist` → 1, `images.cam_right_wrist` → 2 (optional, masked when absent;
//!   `cam_low` is accepted and ignored, as in openpi HEAD); state `state` (14 values); 14 actions; delta mask
//!   `make_bool_mask(6, -1, 6, -1)`; joint flips and gripper conversion of `adapt_to_pi`; metadata
//!   `reset_pose`.
//! - `droid` (`pi0_droid`): `observation/exterior_image_1_left` → 0, `observation/wrist_image_left` → 1,
//!   slot 2 missing; state = `observation/joint_position` (7) ‖ `observation/gripper_position` (1, or a
//!   scalar); 8 actions (joint velocities, no delta transform).
//!
//! All three use z-score normalisation (pi0). For pi0.5 / pi0-FAST checkpoints set
//! `"normalization": "quantile"` (and for `pi05_libero` an empty `delta_action_mask`).
//!
//! JSON schema (every field but `name`, `cameras`, `state` and `action_dim` has a default):
//!
//! ```json
//! {
//!   "name": "libero",
//!   "num_slots": 3,
//!   "cameras": [{"key": "observation/image", "slot": 0, "required": true},
//!               {"key": ["images", "cam_high"], "slot": 0}],
//!   "image": {"height_width": [224, 224], "layout": "auto", "allow_float": true},
//!   "state": {"keys": ["observation/state"], "dim": 8},
//!   "prompt": {"key": "prompt", "default": null},
//!   "action_dim": 7,
//!   "delta_action_mask": [true, true, true, true, true, true, false],
//!   "normalization": "zscore",
//!   "norm_stats_path": "norm_stats.json",
//!   "norm_stats": null,
//!   "transform": null,
//!   "action_dtype": "f32",
//!   "metadata": {}
//! }
//! ```
//!
//! A key is either a string (one top-level key, taken literally: `"observation/image"` is a single key)
//! or an array of strings (a path into nested maps: `["images", "cam_high"]`). `norm_stats_path` is
//! resolved relative to the adapter file and holds openpi's `norm_stats.json`; `transform` is `null` or
//! `"aloha_adapt_to_pi"`; `action_dtype` is `"f32"` or `"f64"`; `layout` is `"auto"`, `"hwc"` or `"chw"`.

use std::fmt;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use serde_json::{Map, Value};

use crate::msgpack_numpy::{ArrayData, CodecError, Dict, Item, NdArray};
use crate::norm::{NormError, NormMode, NormStats};
use crate::policy::{CameraImage, ModelInput, ModelOutput, PolicyError};

/// Names of the built-in presets.
pub const PRESETS: &[&str] = &["libero", "aloha", "droid"];

/// A request key: one literal top-level key, or a path into nested maps.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(from = "KeyRepr", into = "KeyRepr")]
pub struct KeyPath(pub Vec<String>);

#[derive(Serialize, Deserialize)]
#[serde(untagged)]
enum KeyRepr {
    One(String),
    Path(Vec<String>),
}

impl From<KeyRepr> for KeyPath {
    fn from(r: KeyRepr) -> Self {
        match r {
            KeyRepr::One(s) => KeyPath(vec![s]),
            KeyRepr::Path(p) => KeyPath(p),
        }
    }
}

impl From<KeyPath> for KeyRepr {
    fn from(k: KeyPath) -> Self {
        if k.0.len() == 1 {
            KeyRepr::One(k.0.into_iter().next().unwrap_or_default())
        } else {
            KeyRepr::Path(k.0)
        }
    }
}

impl KeyPath {
    /// A single top-level key.
    pub fn key(s: &str) -> Self {
        KeyPath(vec![s.to_string()])
    }

    /// A nested path.
    pub fn path(parts: &[&str]) -> Self {
        KeyPath(parts.iter().map(|s| s.to_string()).collect())
    }

    /// Looks the key up. `Ok(None)` when absent (or null); an error when an intermediate is not a map.
    fn lookup<'a>(&self, obs: &'a Dict) -> Result<Option<&'a Item>, RequestError> {
        let mut cur = obs;
        for (i, part) in self.0.iter().enumerate() {
            match cur.get(part) {
                None | Some(Item::Nil) => return Ok(None),
                Some(item) if i + 1 == self.0.len() => return Ok(Some(item)),
                Some(Item::Map(d)) => cur = d,
                Some(other) => {
                    return Err(RequestError::Invalid {
                        key: KeyPath(self.0[..=i].to_vec()).to_string(),
                        reason: format!("expected a map, got {}", other.type_name()),
                    })
                }
            }
        }
        Ok(None)
    }
}

impl fmt::Display for KeyPath {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let mut parts = self.0.iter();
        if let Some(first) = parts.next() {
            write!(f, "'{first}'")?;
        }
        for p in parts {
            write!(f, "['{p}']")?;
        }
        Ok(())
    }
}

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

/// Image memory layout of the request.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum ImageLayout {
    /// `[3, H, W]` when the first dim is 3 and the last is not, else `[H, W, 3]` (openpi's `_parse_image`
    /// checks `shape[0] == 3`).
    #[default]
    Auto,
    /// `[H, W, 3]` only.
    Hwc,
    /// `[3, H, W]` only.
    Chw,
}

/// Accepted image shapes and types.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ImageSpec {
    /// Required `[height, width]`; `null` accepts any size (then the policy must resize).
    #[serde(default)]
    pub height_width: Option<[usize; 2]>,
    /// Memory layout.
    #[serde(default)]
    pub layout: ImageLayout,
    /// Accept float images in [0, 1], converted like openpi: `(255 · x).astype(uint8)` (truncation;
    /// we clamp to [0, 255] first, where numpy's cast of out-of-range values is undefined).
    #[serde(default = "yes")]
    pub allow_float: bool,
}

impl Default for ImageSpec {
    fn default() -> Self {
        ImageSpec {
            height_width: None,
            layout: ImageLayout::Auto,
            allow_float: true,
        }
    }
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

/// The serialisable description of an embodiment.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AdapterSpec {
    /// Name for logs and metadata.
    pub name: String,
    /// Number of model camera slots (`ModelInput::images.len()`).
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
    /// openpi `norm_stats.json`, relative to the adapter file.
    #[serde(default)]
    pub norm_stats_path: Option<PathBuf>,
    /// Inline stats (instead of a path).
    #[serde(default)]
    pub norm_stats: Option<NormStats>,
    /// Embodiment transform, if any.
    #[serde(default)]
    pub transform: Option<EmbodimentTransform>,
    /// dtype of the returned actions.
    #[serde(default)]
    pub action_dtype: ActionDtype,
    /// Merged into the connection's metadata message.
    #[serde(default)]
    pub metadata: Map<String, Value>,
}

fn yes() -> bool {
    true
}
fn three() -> usize {
    3
}
fn prompt_key() -> KeyPath {
    KeyPath::key("prompt")
}

/// A problem with an adapter definition.
#[derive(Debug, thiserror::Error)]
pub enum AdapterError {
    /// Unknown preset name.
    #[error("unknown adapter preset {0:?} (known: libero, aloha, droid)")]
    UnknownPreset(String),
    /// The file could not be read.
    #[error("cannot read adapter {path}: {source}")]
    Io {
        /// File path.
        path: String,
        /// Cause.
        source: std::io::Error,
    },
    /// The JSON does not match the schema.
    #[error("invalid adapter JSON: {0}")]
    Json(#[from] serde_json::Error),
    /// Normalisation stats are invalid.
    #[error(transparent)]
    Norm(#[from] NormError),
    /// The spec is inconsistent.
    #[error("invalid adapter {name:?}: {reason}")]
    Invalid {
        /// Adapter name.
        name: String,
        /// What is wrong.
        reason: String,
    },
}

/// A request the server refuses (reported to the client; the server carries on).
#[derive(Debug, thiserror::Error)]
pub enum RequestError {
    /// The bytes are not valid msgpack-numpy.
    #[error(transparent)]
    Codec(#[from] CodecError),
    /// A required key is absent.
    #[error("missing key {key} (request has keys {present:?})")]
    MissingKey {
        /// The key.
        key: String,
        /// Keys of the map that was searched.
        present: Vec<String>,
    },
    /// A value has the wrong type, shape or content.
    #[error("{key}: {reason}")]
    Invalid {
        /// The key.
        key: String,
        /// What is wrong.
        reason: String,
    },
}

impl RequestError {
    fn invalid(key: &KeyPath, reason: impl Into<String>) -> Self {
        RequestError::Invalid {
            key: key.to_string(),
            reason: reason.into(),
        }
    }
}

/// The model input of one request plus what the output step needs.
#[derive(Debug, Clone, PartialEq)]
pub struct Prepared {
    /// What the policy gets.
    pub input: ModelInput,
    /// The state after the embodiment transform, before normalisation (for delta actions).
    pub state: Vec<f64>,
}

/// Robot-space actions, row-major `[horizon, dim]`.
#[derive(Debug, Clone, PartialEq)]
pub struct Actions {
    /// Rows.
    pub horizon: usize,
    /// Columns.
    pub dim: usize,
    /// Values.
    pub data: Vec<f64>,
}

/// A validated adapter with its normalisation stats loaded.
#[derive(Debug, Clone)]
pub struct Adapter {
    spec: AdapterSpec,
}

impl Adapter {
    /// A built-in preset (see the module docs).
    pub fn preset(name: &str) -> Result<Self, AdapterError> {
        Self::from_spec(preset_spec(name)?)
    }

    /// Validates a spec. `norm_stats_path`, if set, is read relative to the current directory.
    pub fn from_spec(spec: AdapterSpec) -> Result<Self, AdapterError> {
        Self::from_spec_in(spec, None)
    }

    /// Parses a JSON spec; `base_dir` resolves a relative `norm_stats_path`.
    pub fn from_json_str(json: &str, base_dir: Option<&Path>) -> Result<Self, AdapterError> {
        Self::from_spec_in(serde_json::from_str(json)?, base_dir)
    }

    /// Reads a JSON spec file.
    pub fn from_json_file(path: impl AsRef<Path>) -> Result<Self, AdapterError> {
        let path = path.as_ref();
        let s = std::fs::read_to_string(path).map_err(|source| AdapterError::Io {
            path: path.display().to_string(),
            source,
        })?;
        Self::from_json_str(&s, path.parent())
    }

    /// A preset name or a path to a JSON file.
    pub fn load(preset_or_path: &str) -> Result<Self, AdapterError> {
        if PRESETS.contains(&preset_or_path) {
            Self::preset(preset_or_path)
        } else {
            Self::from_json_file(preset_or_path)
        }
    }

    fn from_spec_in(mut spec: AdapterSpec, base_dir: Option<&Path>) -> Result<Self, AdapterError> {
        if let Some(p) = spec.norm_stats_path.take() {
            if spec.norm_stats.is_some() {
                return Err(invalid(
                    &spec,
                    "set norm_stats or norm_stats_path, not both",
                ));
            }
            let p = match base_dir {
                Some(dir) if p.is_relative() => dir.join(p),
                _ => p,
            };
            spec.norm_stats = Some(NormStats::from_json_file(&p)?);
            spec.norm_stats_path = Some(p);
        }
        validate(&spec)?;
        Ok(Adapter { spec })
    }

    /// Replaces the normalisation stats (e.g. with the checkpoint's `norm_stats.json`).
    pub fn with_norm_stats(mut self, stats: NormStats) -> Result<Self, AdapterError> {
        stats.validate(self.spec.normalization)?;
        self.spec.norm_stats = Some(stats);
        self.spec.norm_stats_path = None;
        Ok(self)
    }

    /// Switches the normalisation mode (pi0: z-score; pi0.5 / FAST: quantile).
    pub fn with_normalization(mut self, mode: NormMode) -> Result<Self, AdapterError> {
        self.spec.normalization = mode;
        validate(&self.spec)?;
        Ok(self)
    }

    /// The spec.
    pub fn spec(&self) -> &AdapterSpec {
        &self.spec
    }

    /// True when normalisation stats are loaded (without them state and actions pass through).
    pub fn has_norm_stats(&self) -> bool {
        self.spec.norm_stats.is_some()
    }

    /// Metadata entries contributed by the adapter.
    pub fn metadata(&self) -> Map<String, Value> {
        self.spec.metadata.clone()
    }

    /// Turns a decoded request into model input.
    pub fn prepare(&self, obs: &Dict) -> Result<Prepared, RequestError> {
        let spec = &self.spec;
        let mut images: Vec<Option<CameraImage>> = vec![None; spec.num_slots];
        for cam in &spec.cameras {
            match cam.key.lookup(obs)? {
                Some(item) => images[cam.slot] = Some(self.image(&cam.key, item)?),
                None if cam.required => return Err(missing(&cam.key, obs)),
                None => {}
            }
        }

        let mut state = Vec::with_capacity(spec.state.dim);
        for key in &spec.state.keys {
            let item = key.lookup(obs)?.ok_or_else(|| missing(key, obs))?;
            numbers(key, item, &mut state)?;
        }
        if state.len() != spec.state.dim {
            let key = spec
                .state
                .keys
                .iter()
                .map(|k| k.to_string())
                .collect::<Vec<_>>()
                .join(" + ");
            return Err(RequestError::Invalid {
                key,
                reason: format!(
                    "expected {} state values, got {}",
                    spec.state.dim,
                    state.len()
                ),
            });
        }
        if let Some(i) = state.iter().position(|x| !x.is_finite()) {
            return Err(RequestError::Invalid {
                key: spec
                    .state
                    .keys
                    .iter()
                    .map(|k| k.to_string())
                    .collect::<Vec<_>>()
                    .join(" + "),
                reason: format!("state value {i} is {} (must be finite)", state[i]),
            });
        }
        if spec.transform == Some(EmbodimentTransform::AlohaAdaptToPi) {
            aloha::decode_state(&mut state);
        }
        let mut normed = state.clone();
        if let Some(stats) = spec.norm_stats.as_ref().and_then(|s| s.state.as_ref()) {
            stats.normalize(spec.normalization, &mut normed);
        }

        let prompt = match spec.prompt.key.lookup(obs)? {
            Some(Item::Str(s)) => s.clone(),
            Some(Item::Bin(b)) => String::from_utf8(b.clone()).map_err(|_| {
                RequestError::invalid(&spec.prompt.key, "prompt bytes are not UTF-8")
            })?,
            Some(other) => {
                return Err(RequestError::invalid(
                    &spec.prompt.key,
                    format!("expected a str prompt, got {}", other.type_name()),
                ))
            }
            None => match &spec.prompt.default {
                Some(d) => d.clone(),
                None => return Err(missing(&spec.prompt.key, obs)),
            },
        };

        Ok(Prepared {
            input: ModelInput {
                images,
                state: normed.iter().map(|&x| x as f32).collect(),
                prompt,
            },
            state,
        })
    }

    /// Turns the model output into robot actions. Failures here are the policy's fault.
    pub fn finish(&self, out: &ModelOutput, state: &[f64]) -> Result<Actions, PolicyError> {
        let spec = &self.spec;
        if out.horizon == 0 || out.actions.len() != out.horizon.saturating_mul(out.action_dim) {
            return Err(PolicyError::inference(format!(
                "policy returned {} action values for shape [{}, {}]",
                out.actions.len(),
                out.horizon,
                out.action_dim
            )));
        }
        if out.action_dim < spec.action_dim {
            return Err(PolicyError::inference(format!(
                "policy returned {} action dims, adapter {:?} needs {}",
                out.action_dim, spec.name, spec.action_dim
            )));
        }
        let mut data = Vec::with_capacity(out.horizon * spec.action_dim);
        for row in out.actions.chunks_exact(out.action_dim) {
            let start = data.len();
            data.extend(row[..spec.action_dim].iter().map(|&x| x as f64));
            let row = &mut data[start..];
            if row.iter().any(|x| !x.is_finite()) {
                return Err(PolicyError::inference("policy returned non-finite actions"));
            }
            // Unnormalising before slicing (openpi's order) gives the same values: it is per-dim.
            if let Some(stats) = spec.norm_stats.as_ref().and_then(|s| s.actions.as_ref()) {
                stats.unnormalize(spec.normalization, row);
            }
            for (d, &on) in spec.delta_action_mask.iter().enumerate() {
                if on {
                    row[d] += state[d];
                }
            }
        }
        if spec.transform == Some(EmbodimentTransform::AlohaAdaptToPi) {
            for row in data.chunks_exact_mut(spec.action_dim) {
                aloha::encode_actions(row);
            }
        }
        Ok(Actions {
            horizon: out.horizon,
            dim: spec.action_dim,
            data,
        })
    }

    fn image(&self, key: &KeyPath, item: &Item) -> Result<CameraImage, RequestError> {
        let arr = match item {
            Item::Array(a) => a,
            Item::Map(d) if d.looks_like_str_keyed_ndarray() => {
                return Err(RequestError::invalid(
                    key,
                    "ndarray map has str keys; msgpack-numpy needs bin keys (b'__ndarray__', b'data', …)",
                ))
            }
            other => {
                return Err(RequestError::invalid(key, format!("expected an image ndarray, got {}", other.type_name())))
            }
        };
        let shape = arr.shape();
        if shape.len() != 3 {
            return Err(RequestError::invalid(
                key,
                format!("expected a [H, W, 3] or [3, H, W] image, got shape {shape:?}"),
            ));
        }
        let chw = match self.spec.image.layout {
            ImageLayout::Hwc => false,
            ImageLayout::Chw => true,
            ImageLayout::Auto => shape[0] == 3 && shape[2] != 3,
        };
        let (h, w, c) = if chw {
            (shape[1], shape[2], shape[0])
        } else {
            (shape[0], shape[1], shape[2])
        };
        if c != 3 {
            let want = if chw { "[3, H, W]" } else { "[H, W, 3]" };
            return Err(RequestError::invalid(
                key,
                format!("expected a {want} RGB image, got shape {shape:?}"),
            ));
        }
        if h == 0 || w == 0 {
            return Err(RequestError::invalid(
                key,
                format!("empty image, shape {shape:?}"),
            ));
        }
        if let Some([eh, ew]) = self.spec.image.height_width {
            if (h, w) != (eh, ew) {
                return Err(RequestError::invalid(
                    key,
                    format!("expected a {eh}x{ew} image, got {h}x{w} (shape {shape:?}); resize on the client (openpi image_tools.resize_with_pad)"),
                ));
            }
        }
        let bytes: Vec<u8> = match arr.data() {
            ArrayData::U8(v) => v.clone(),
            ArrayData::F32(_) | ArrayData::F64(_) if self.spec.image.allow_float => {
                float_image(key, arr)?
            }
            _ => {
                return Err(RequestError::invalid(
                    key,
                    format!(
                        "unsupported image dtype {} (send |u1{})",
                        arr.dtype(),
                        if self.spec.image.allow_float {
                            ", <f4 or <f8"
                        } else {
                            ""
                        }
                    ),
                ))
            }
        };
        let data = if chw {
            let mut out = vec![0u8; bytes.len()];
            let plane = h * w;
            for (ch, src) in bytes.chunks_exact(plane).enumerate() {
                for (p, &v) in src.iter().enumerate() {
                    out[p * 3 + ch] = v;
                }
            }
            out
        } else {
            bytes
        };
        Ok(CameraImage {
            height: h,
            width: w,
            data,
        })
    }
}

fn float_image(key: &KeyPath, arr: &NdArray) -> Result<Vec<u8>, RequestError> {
    let v = arr.to_f64_vec();
    if v.iter().any(|x| !x.is_finite()) {
        return Err(RequestError::invalid(
            key,
            "float image has non-finite values",
        ));
    }
    // openpi: (255 * image).astype(np.uint8), which truncates toward zero.
    Ok(v.iter()
        .map(|&x| (255.0 * x).clamp(0.0, 255.0) as u8)
        .collect())
}

fn numbers(key: &KeyPath, item: &Item, out: &mut Vec<f64>) -> Result<(), RequestError> {
    match item {
        Item::Array(a) => {
            if a.ndim() > 1 {
                return Err(RequestError::invalid(
                    key,
                    format!("expected a 1-D state array, got shape {:?}", a.shape()),
                ));
            }
            if a.dtype() == crate::msgpack_numpy::DType::Bool {
                return Err(RequestError::invalid(
                    key,
                    "state must be numeric, got a bool array",
                ));
            }
            out.extend(a.to_f64_vec());
        }
        Item::Float(x) => out.push(*x),
        Item::Int(i) => out.push(*i as f64),
        Item::List(items) => {
            for it in items {
                match it {
                    Item::Float(x) => out.push(*x),
                    Item::Int(i) => out.push(*i as f64),
                    other => {
                        return Err(RequestError::invalid(
                            key,
                            format!("state list holds a {}", other.type_name()),
                        ))
                    }
                }
            }
        }
        Item::Map(d) if d.looks_like_str_keyed_ndarray() => {
            return Err(RequestError::invalid(
                key,
                "ndarray map has str keys; msgpack-numpy needs bin keys",
            ))
        }
        other => {
            return Err(RequestError::invalid(
                key,
                format!("expected a numeric array, got {}", other.type_name()),
            ))
        }
    }
    Ok(())
}

fn missing(key: &KeyPath, obs: &Dict) -> RequestError {
    // Report the keys of the innermost map that exists, which is where the client went wrong.
    let mut cur = obs;
    for part in &key.0[..key.0.len().saturating_sub(1)] {
        match cur.get(part) {
            Some(Item::Map(d)) => cur = d,
            _ => break,
        }
    }
    RequestError::MissingKey {
        key: key.to_string(),
        present: cur.str_keys(),
    }
}

fn invalid(spec: &AdapterSpec, reason: impl Into<String>) -> AdapterError {
    AdapterError::Invalid {
        name: spec.name.clone(),
        reason: reason.into(),
    }
}

fn validate(spec: &AdapterSpec) -> Result<(), AdapterError> {
    if spec.num_slots == 0 {
        return Err(invalid(spec, "num_slots must be at least 1"));
    }
    if spec.cameras.is_empty() {
        return Err(invalid(spec, "at least one camera is needed"));
    }
    let mut used = vec![false; spec.num_slots];
    for cam in &spec.cameras {
        if cam.key.0.is_empty() {
            return Err(invalid(spec, "empty camera key"));
        }
        if cam.slot >= spec.num_slots {
            return Err(invalid(
                spec,
                format!(
                    "camera {} uses slot {} of {}",
                    cam.key, cam.slot, spec.num_slots
                ),
            ));
        }
        if std::mem::replace(&mut used[cam.slot], true) {
            return Err(invalid(
                spec,
                format!("slot {} is fed by two cameras", cam.slot),
            ));
        }
    }
    if spec.state.keys.is_empty()
        || spec.state.keys.iter().any(|k| k.0.is_empty())
        || spec.state.dim == 0
    {
        return Err(invalid(
            spec,
            "state needs at least one key and a positive dim",
        ));
    }
    if spec.prompt.key.0.is_empty() {
        return Err(invalid(spec, "empty prompt key"));
    }
    if spec.action_dim == 0 {
        return Err(invalid(spec, "action_dim must be positive"));
    }
    if spec.delta_action_mask.len() > spec.action_dim
        || spec.delta_action_mask.len() > spec.state.dim
    {
        return Err(invalid(
            spec,
            "delta_action_mask is longer than the actions or the state",
        ));
    }
    if matches!(spec.image.height_width, Some([0, _] | [_, 0])) {
        return Err(invalid(spec, "image.height_width must be positive"));
    }
    if spec.transform == Some(EmbodimentTransform::AlohaAdaptToPi)
        && (spec.state.dim != 14 || spec.action_dim != 14)
    {
        return Err(invalid(
            spec,
            "aloha_adapt_to_pi needs 14-D state and actions",
        ));
    }
    if let Some(stats) = &spec.norm_stats {
        stats.validate(spec.normalization)?;
    }
    Ok(())
}

/// The spec of a built-in preset.
pub fn preset_spec(name: &str) -> Result<AdapterSpec, AdapterError> {
    let cam = |key: KeyPath, slot, required| CameraSpec {
        key,
        slot,
        required,
    };
    let image = ImageSpec {
        height_width: Some([224, 224]),
        layout: ImageLayout::Auto,
        allow_float: true,
    };
    let base = |name: &str, cameras, state, action_dim, delta_action_mask| AdapterSpec {
        name: name.into(),
        num_slots: 3,
        cameras,
        image: image.clone(),
        state,
        prompt: PromptSpec::default(),
        action_dim,
        delta_action_mask,
        normalization: NormMode::Zscore,
        norm_stats_path: None,
        norm_stats: None,
        transform: None,
        action_dtype: ActionDtype::F32,
        metadata: Map::new(),
    };
    let mask = |dims: &[i32]| -> Vec<bool> {
        // openpi transforms.make_bool_mask: positive n → n × true, negative n → |n| × false.
        dims.iter()
            .flat_map(|&d| std::iter::repeat_n(d > 0, d.unsigned_abs() as usize))
            .collect()
    };
    Ok(match name {
        "libero" => base(
            "libero",
            vec![
                cam(KeyPath::key("observation/image"), 0, true),
                cam(KeyPath::key("observation/wrist_image"), 1, true),
            ],
            StateSpec {
                keys: vec![KeyPath::key("observation/state")],
                dim: 8,
            },
            7,
            mask(&[6, -1]),
        ),
        "aloha" => {
            let mut s = base(
                "aloha",
                vec![
                    cam(KeyPath::path(&["images", "cam_high"]), 0, true),
                    cam(KeyPath::path(&["images", "cam_left_wrist"]), 1, false),
                    cam(KeyPath::path(&["images", "cam_right_wrist"]), 2, false),
                ],
                StateSpec {
                    keys: vec![KeyPath::key("state")],
                    dim: 14,
                },
                14,
                mask(&[6, -1, 6, -1]),
            );
            s.transform = Some(EmbodimentTransform::AlohaAdaptToPi);
            s.metadata.insert(
                "reset_pose".into(),
                serde_json::json!([0, -1.5, 1.5, 0, 0, 0]),
            );
            s
        }
        "droid" => base(
            "droid",
            vec![
                cam(KeyPath::key("observation/exterior_image_1_left"), 0, true),
                cam(KeyPath::key("observation/wrist_image_left"), 1, true),
            ],
            StateSpec {
                keys: vec![
                    KeyPath::key("observation/joint_position"),
                    KeyPath::key("observation/gripper_position"),
                ],
                dim: 8,
            },
            8,
            vec![],
        ),
        other => return Err(AdapterError::UnknownPreset(other.to_string())),
    })
}

/// openpi `aloha_policy.py` (`adapt_to_pi=True`), numerics in f64 like numpy.
mod aloha {
    const FLIP: [f64; 14] = [1., -1., -1., 1., 1., 1., 1., 1., -1., -1., 1., 1., 1., 1.];

    fn normalize(x: f64, lo: f64, hi: f64) -> f64 {
        (x - lo) / (hi - lo)
    }

    fn unnormalize(x: f64, lo: f64, hi: f64) -> f64 {
        x * (hi - lo) + lo
    }

    /// `_gripper_to_angular`: ALOHA's linear gripper position → pi0's normalised angular space.
    pub(super) fn gripper_to_angular(value: f64) -> f64 {
        let v = unnormalize(value, 0.01844, 0.05800);
        let (arm_length, horn_radius) = (0.036f64, 0.022f64);
        let r = ((horn_radius.powi(2) + v.powi(2) - arm_length.powi(2)) / (2.0 * horn_radius * v))
            .clamp(-1.0, 1.0);
        normalize(r.asin(), 0.5476, 1.6296)
    }

    /// `_gripper_from_angular`: pi0 gripper → ALOHA gripper joint range.
    pub(super) fn gripper_from_angular(value: f64) -> f64 {
        normalize(value + 0.5476, -0.6213, 1.4910)
    }

    /// `_decode_state`.
    pub(super) fn decode_state(state: &mut [f64]) {
        for (x, f) in state.iter_mut().zip(FLIP) {
            *x *= f;
        }
        for i in [6, 13] {
            state[i] = gripper_to_angular(state[i]);
        }
    }

    /// `_encode_actions` on one row.
    pub(super) fn encode_actions(row: &mut [f64]) {
        for (x, f) in row.iter_mut().zip(FLIP) {
            *x *= f;
        }
        for i in [6, 13] {
            row[i] = gripper_from_angular(row[i]);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::msgpack_numpy::NdArray;

    fn arr(shape: &[usize], data: ArrayData) -> Item {
        Item::Array(NdArray::new(shape.to_vec(), data).unwrap())
    }

    fn dict(pairs: Vec<(&str, Item)>) -> Dict {
        Dict(
            pairs
                .into_iter()
                .map(|(k, v)| (Item::Str(k.into()), v))
                .collect(),
        )
    }

    fn libero_obs(state: Vec<f64>) -> Dict {
        let img: Vec<u8> = (0..224 * 224 * 3).map(|i| (i % 256) as u8).collect();
        dict(vec![
            (
                "observation/image",
                arr(&[224, 224, 3], ArrayData::U8(img.clone())),
            ),
            (
                "observation/wrist_image",
                arr(&[224, 224, 3], ArrayData::U8(img)),
            ),
            (
                "observation/state",
                arr(&[state.len()], ArrayData::F64(state)),
            ),
            ("prompt", Item::Str("put the bowl on the plate".into())),
        ])
    }

    fn output(horizon: usize, dim: usize, fill: f32) -> ModelOutput {
        ModelOutput {
            actions: vec![fill; horizon * dim],
            horizon,
            action_dim: dim,
            diagnostics: Map::new(),
        }
    }

    #[test]
    fn presets_validate_and_roundtrip_through_json() {
        for name in PRESETS {
            let a = Adapter::preset(name).unwrap();
            let json = serde_json::to_string_pretty(a.spec()).unwrap();
            let b = Adapter::from_json_str(&json, None).unwrap();
            assert_eq!(a.spec(), b.spec(), "{name}");
        }
        assert!(matches!(
            Adapter::preset("franka"),
            Err(AdapterError::UnknownPreset(_))
        ));
    }

    #[test]
    fn libero_maps_slots_state_and_prompt() {
        let a = Adapter::preset("libero").unwrap();
        let p = a
            .prepare(&libero_obs(vec![1., 2., 3., 4., 5., 6., 7., 8.]))
            .unwrap();
        assert!(
            p.input.images[0].is_some()
                && p.input.images[1].is_some()
                && p.input.images[2].is_none()
        );
        assert_eq!(p.input.state, vec![1., 2., 3., 4., 5., 6., 7., 8.]);
        assert_eq!(p.input.prompt, "put the bowl on the plate");
        assert_eq!(p.input.images[0].as_ref().unwrap().data[..3], [0, 1, 2]);
    }

    #[test]
    fn libero_delta_actions_add_unnormalised_state() {
        let stats = NormStats::from_json_str(
            r#"{"norm_stats": {"state": {"mean": [1,1,1,1,1,1,1,1], "std": [2,2,2,2,2,2,2,2]},
                              "actions": {"mean": [0.5,0,0,0,0,0,0], "std": [1,1,1,1,1,1,3]}}}"#,
        )
        .unwrap();
        let a = Adapter::preset("libero")
            .unwrap()
            .with_norm_stats(stats)
            .unwrap();
        let state = vec![3., 5., 1., 1., 1., 1., 9., 9.];
        let p = a.prepare(&libero_obs(state.clone())).unwrap();
        assert_eq!(p.input.state[0], ((3.0 - 1.0) / (2.0 + 1e-6)) as f32);
        let out = a.finish(&output(4, 32, 1.0), &p.state).unwrap();
        assert_eq!((out.horizon, out.dim, out.data.len()), (4, 7, 28));
        // dim 0: unnormalise 1·(1+1e-6)+0.5, then + raw state 3.
        assert!((out.data[0] - (1.0 * (1.0 + 1e-6) + 0.5 + 3.0)).abs() < 1e-12);
        assert!((out.data[1] - (1.0 + 1e-6 + 5.0)).abs() < 1e-12);
        // gripper (dim 6) is absolute: no state added.
        assert!((out.data[6] - (1.0 * (3.0 + 1e-6))).abs() < 1e-12);
    }

    #[test]
    fn libero_rejects_bad_requests_with_clear_messages() {
        let a = Adapter::preset("libero").unwrap();
        let mut obs = libero_obs(vec![0.; 8]);
        obs.0
            .retain(|(k, _)| k != &Item::Str("observation/wrist_image".into()));
        let e = a.prepare(&obs).unwrap_err().to_string();
        assert!(e.contains("missing key 'observation/wrist_image'"), "{e}");

        let e = a.prepare(&libero_obs(vec![0.; 7])).unwrap_err().to_string();
        assert!(e.contains("expected 8 state values, got 7"), "{e}");

        let e = a
            .prepare(&libero_obs(vec![0., f64::NAN, 0., 0., 0., 0., 0., 0.]))
            .unwrap_err()
            .to_string();
        assert!(e.contains("must be finite"), "{e}");

        let mut obs = libero_obs(vec![0.; 8]);
        obs.0[0].1 = arr(&[256, 256, 3], ArrayData::U8(vec![0; 256 * 256 * 3]));
        let e = a.prepare(&obs).unwrap_err().to_string();
        assert!(e.contains("expected a 224x224 image, got 256x256"), "{e}");

        let mut obs = libero_obs(vec![0.; 8]);
        obs.0[0].1 = arr(&[224, 224, 3], ArrayData::I32(vec![0; 224 * 224 * 3]));
        let e = a.prepare(&obs).unwrap_err().to_string();
        assert!(e.contains("unsupported image dtype <i4"), "{e}");

        let mut obs = libero_obs(vec![0.; 8]);
        obs.0[0].1 = arr(&[224, 224], ArrayData::U8(vec![0; 224 * 224]));
        assert!(a.prepare(&obs).is_err());

        let mut obs = libero_obs(vec![0.; 8]);
        obs.0[3].1 = Item::Int(3);
        assert!(a
            .prepare(&obs)
            .unwrap_err()
            .to_string()
            .contains("expected a str prompt"));

        let mut obs = libero_obs(vec![0.; 8]);
        obs.0.pop();
        assert!(a
            .prepare(&obs)
            .unwrap_err()
            .to_string()
            .contains("missing key 'prompt'"));
    }

    #[test]
    fn converts_chw_and_float_images() {
        let a = Adapter::preset("libero").unwrap();
        let (h, w) = (224, 224);
        // CHW u8 with channel c holding value c+1.
        let mut chw = vec![0u8; 3 * h * w];
        for c in 0..3 {
            chw[c * h * w..(c + 1) * h * w].fill(c as u8 + 1);
        }
        let mut obs = libero_obs(vec![0.; 8]);
        obs.0[0].1 = arr(&[3, h, w], ArrayData::U8(chw));
        // Float HWC in [0, 1]: 0.5 → 127 (truncation, as numpy astype).
        obs.0[1].1 = arr(&[h, w, 3], ArrayData::F32(vec![0.5; h * w * 3]));
        let p = a.prepare(&obs).unwrap();
        let base = p.input.images[0].as_ref().unwrap();
        assert_eq!((base.height, base.width), (h, w));
        assert_eq!(&base.data[..6], &[1, 2, 3, 1, 2, 3]);
        assert!(p.input.images[1]
            .as_ref()
            .unwrap()
            .data
            .iter()
            .all(|&v| v == 127));
    }

    #[test]
    fn finish_rejects_bad_policy_output() {
        let a = Adapter::preset("libero").unwrap();
        assert!(
            a.finish(&output(4, 6, 0.0), &[0.; 8]).is_err(),
            "too few dims"
        );
        let mut o = output(4, 7, 0.0);
        o.actions.pop();
        assert!(a.finish(&o, &[0.; 8]).is_err(), "length mismatch");
        assert!(a.finish(&output(4, 7, f32::NAN), &[0.; 8]).is_err(), "NaN");
        assert!(a.finish(&output(0, 7, 0.0), &[0.; 8]).is_err(), "empty");
    }

    #[test]
    fn aloha_nested_keys_optional_cameras_and_adapt_to_pi() {
        let a = Adapter::preset("aloha").unwrap();
        let img = arr(&[3, 224, 224], ArrayData::U8(vec![7; 3 * 224 * 224]));
        let images = Item::Map(dict(vec![
            ("cam_high", img.clone()),
            ("cam_low", img.clone()),
            ("cam_right_wrist", img),
        ]));
        let mut state = vec![0.1; 14];
        state[6] = 0.5;
        state[13] = 0.5;
        let obs = dict(vec![
            ("images", images),
            ("state", arr(&[14], ArrayData::F64(state.clone()))),
        ]);
        let e = a.prepare(&obs).unwrap_err().to_string();
        assert!(e.contains("missing key 'prompt'"), "{e}");
        let mut obs = obs;
        obs.0
            .push((Item::Str("prompt".into()), Item::Str("fold".into())));
        let p = a.prepare(&obs).unwrap();
        assert!(
            p.input.images[0].is_some()
                && p.input.images[1].is_none()
                && p.input.images[2].is_some()
        );
        // Joint flips on dims 1, 2, 8, 9.
        assert_eq!(p.state[1], -0.1);
        assert_eq!(p.state[3], 0.1);
        assert_eq!(p.state[9], -0.1);
        assert!((p.state[6] - aloha::gripper_to_angular(0.5)).abs() < 1e-15);
        // Reference value computed with numpy from openpi's _gripper_to_angular(0.5).
        assert!(
            (aloha::gripper_to_angular(0.5) - -0.1400559217021429).abs() < 1e-12,
            "{}",
            aloha::gripper_to_angular(0.5)
        );
        assert!((aloha::gripper_from_angular(0.0) - 0.5533778345878898).abs() < 1e-12);
        // Output: zeros + state on the joint dims (delta), then flip and gripper encode.
        let out = a.finish(&output(2, 32, 0.0), &p.state).unwrap();
        assert_eq!(out.dim, 14);
        assert!((out.data[1] - 0.1).abs() < 1e-6, "flip(-0.1 + 0) = 0.1");
        assert!(
            (out.data[6] - aloha::gripper_from_angular(0.0)).abs() < 1e-12,
            "gripper is absolute"
        );
        let missing_high = dict(vec![
            ("images", Item::Map(Dict::default())),
            ("state", arr(&[14], ArrayData::F64(state))),
            ("prompt", Item::Str("x".into())),
        ]);
        let e = a.prepare(&missing_high).unwrap_err().to_string();
        assert!(
            e.contains("'images']['cam_high']") || e.contains("['cam_high']"),
            "{e}"
        );
    }

    #[test]
    fn droid_concatenates_state_keys_and_accepts_scalar_gripper() {
        let a = Adapter::preset("droid").unwrap();
        let img = arr(&[224, 224, 3], ArrayData::U8(vec![0; 224 * 224 * 3]));
        let obs = dict(vec![
            ("observation/exterior_image_1_left", img.clone()),
            ("observation/wrist_image_left", img),
            (
                "observation/joint_position",
                arr(&[7], ArrayData::F64(vec![1., 2., 3., 4., 5., 6., 7.])),
            ),
            ("observation/gripper_position", Item::Float(0.25)),
            ("prompt", Item::Bin(b"wipe".to_vec())),
        ]);
        let p = a.prepare(&obs).unwrap();
        assert_eq!(p.state, vec![1., 2., 3., 4., 5., 6., 7., 0.25]);
        assert_eq!(p.input.prompt, "wipe");
        let out = a.finish(&output(10, 32, 0.5), &p.state).unwrap();
        assert_eq!(out.dim, 8);
        assert!(
            out.data.iter().all(|&x| x == 0.5),
            "no stats, no delta: pass-through"
        );
    }

    #[test]
    fn json_file_with_relative_norm_stats_and_default_prompt() {
        let dir = std::env::temp_dir().join(format!("atvla-serve-adapter-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::write(
            dir.join("norm_stats.json"),
            r#"{"norm_stats": {"state": {"mean": [0,0], "std": [1,1], "q01": [-1,-1], "q99": [1,1]},
                               "actions": {"mean": [0], "std": [1], "q01": [0], "q99": [2]}}}"#,
        )
        .unwrap();
        std::fs::write(
            dir.join("adapter.json"),
            r#"{"name": "toy", "num_slots": 1,
                "cameras": [{"key": ["obs", "rgb"], "slot": 0}],
                "image": {"height_width": null, "layout": "hwc"},
                "state": {"keys": ["obs/qpos"], "dim": 2},
                "prompt": {"default": "do the thing"},
                "action_dim": 1, "normalization": "quantile", "norm_stats_path": "norm_stats.json",
                "action_dtype": "f64"}"#,
        )
        .unwrap();
        let a = Adapter::from_json_file(dir.join("adapter.json")).unwrap();
        let obs = dict(vec![
            (
                "obs",
                Item::Map(dict(vec![(
                    "rgb",
                    arr(&[2, 5, 3], ArrayData::U8(vec![1; 30])),
                )])),
            ),
            ("obs/qpos", Item::List(vec![Item::Float(0.0), Item::Int(1)])),
        ]);
        let p = a.prepare(&obs).unwrap();
        assert_eq!(p.input.prompt, "do the thing");
        assert_eq!(p.input.images.len(), 1);
        assert!((p.input.state[1] - (2.0 / (2.0 + 1e-6) * 2.0 - 1.0) as f32).abs() < 1e-7);
        let out = a.finish(&output(1, 1, 0.0), &p.state).unwrap();
        assert!((out.data[0] - (0.5 * (2.0 + 1e-6))).abs() < 1e-12);
        std::fs::remove_dir_all(&dir).ok();

        let bad = r#"{"name": "x", "cameras": [{"key": "a", "slot": 5}], "state": {"keys": ["s"], "dim": 1}, "action_dim": 1}"#;
        assert!(matches!(
            Adapter::from_json_str(bad, None),
            Err(AdapterError::Invalid { .. })
        ));
        let unknown =
            r#"{"name": "x", "camras": [], "state": {"keys": ["s"], "dim": 1}, "action_dim": 1}"#;
        assert!(matches!(
            Adapter::from_json_str(unknown, None),
            Err(AdapterError::Json(_))
        ));
    }
}

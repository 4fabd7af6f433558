//! Embodiments as data: how one robot's observations map onto π0 / AtVLA inputs, how the model's
//! actions map back, and the AtVLA parameters calibrated for that robot. No candle and no wire
//! format: the server (`atvla-serve`) reads requests with it, the CLI reads τ, D_tr, h and K from it.
//!
//! An [`EmbodimentSpec`] reproduces one openpi `*Inputs`/`*Outputs` pair plus the surrounding
//! transforms of openpi's policy pipeline (`openpi: src/openpi/policies/policy_config.py`):
//!
//! ```text
//! request ─ cameras → slots, images → HWC u8 (original size) ─ state (concat keys) ─ embodiment transform ─ Normalize ─▶ model
//! model ─▶ keep action_dim ─ Unnormalize ─ AbsoluteActions (delta mask, unnormalised state) ─ embodiment transform ─ robot
//! ```
//!
//! Built-in presets, shipped as JSON in `presets/` (sources: openpi `src/openpi/policies/*_policy.py`,
//! `src/openpi/training/config.py` and `examples/*/main.py`):
//! - `libero` (`pi0_libero`): `observation/image` → slot 0, `observation/wrist_image` → slot 1; state
//!   `observation/state` (8); 7 actions, delta on the first 6. h = 5 (`replan_steps` of
//!   `examples/libero/main.py`), D_tr = the end-effector Δx, Δy, Δz (dims 0–2, as in the paper).
//! - `aloha` (`pi0_aloha`, `AlohaInputs(adapt_to_pi=True)`): `images.cam_high` → 0 (required),
//!   `images.cam_left_wrist` → 1, `images.cam_right_wrist` → 2 (optional); state `state` (14); 14
//!   actions, delta mask `make_bool_mask(6, -1, 6, -1)`; metadata `reset_pose`. h = 25
//!   (`action_horizon` of `examples/aloha_real/main.py`); the actions are joint positions, so D_tr is
//!   our choice: the twelve arm joints, grippers excluded.
//! - `droid` (`pi0_droid`): `observation/exterior_image_1_left` → 0, `observation/wrist_image_left` → 1;
//!   state = `observation/joint_position` (7) ‖ `observation/gripper_position` (1); 8 absolute joint
//!   velocity actions. h = 8 (`open_loop_horizon` of `examples/droid/main.py`); D_tr = the seven arm
//!   joint velocities (our choice, as for ALOHA).
//! - `tabletop` (the embedded demo task of `atvla-sim`): `observation/image` (448×448) → slot 0,
//!   the only camera (no wrist view); state `observation/state` (4: x, y, z, gripper);
//!   4 actions (Δx, Δy, Δz, gripper) that are already per-step deltas, so no delta mask. h = 5,
//!   D_tr = Δx, Δy, Δz (dims 0–2).
//!
//! No preset carries a τ: the paper calibrates one per embodiment on held-out data
//! (eq. threshold-selection, starting from the 70th percentile of `U_t`), so a preset's gate never
//! fires until a calibrated τ is set in a spec file or with `--tau`. K = 4 everywhere (the paper's
//! default). Images of any size are accepted (the model resizes with padding; crops are cut from the
//! original pixels), up to `image.max_image_pixels` (default 4096 × 4096). All presets use z-score
//! normalisation (pi0); for pi0.5 / pi0-FAST checkpoints set `"normalization": "quantile"`.
//!
//! A key is a string (one top-level key, taken literally: `"observation/image"` is a single key) or an
//! array of strings (a path into nested maps: `["images", "cam_high"]`). See `presets/libero.json` for
//! the full schema; every field but `name`, `cameras`, `state` and `action_dim` has a default.

pub mod aloha;
pub mod image;
pub mod key;
pub mod norm;
pub mod policy_dir;
pub mod spec;

use std::path::{Path, PathBuf};

pub use image::{
    ElementType, ImageError, ImageGeometry, ImageLayout, ImageSpec, PixelData, RgbImage,
    DEFAULT_MAX_IMAGE_PIXELS,
};
pub use key::KeyPath;
pub use norm::{NormError, NormMode, NormStats, Stats};
pub use spec::{
    ActionDtype, AtvlaParams, CameraSpec, EmbodimentSpec, EmbodimentTransform, PromptSpec,
    StateSpec,
};

/// Names of the built-in presets.
pub const PRESETS: &[&str] = &["libero", "aloha", "droid", "tabletop"];

/// The JSON text of a built-in preset.
pub fn preset_json(name: &str) -> Option<&'static str> {
    match name {
        "libero" => Some(include_str!("../presets/libero.json")),
        "aloha" => Some(include_str!("../presets/aloha.json")),
        "droid" => Some(include_str!("../presets/droid.json")),
        "tabletop" => Some(include_str!("../presets/tabletop.json")),
        _ => None,
    }
}

/// A problem with an embodiment definition.
#[derive(Debug, thiserror::Error)]
pub enum EmbodimentError {
    /// Not a preset name, and no such file.
    #[error(
        "unknown embodiment {0:?}: not a preset (libero, aloha, droid, tabletop) nor an existing JSON file"
    )]
    UnknownPreset(String),
    /// The file could not be read.
    #[error("cannot read embodiment {path}: {source}")]
    Io {
        /// File path.
        path: String,
        /// Cause.
        source: std::io::Error,
    },
    /// The JSON does not match the schema.
    #[error("invalid embodiment JSON: {0}")]
    Json(#[from] serde_json::Error),
    /// Normalisation stats are invalid or unreadable.
    #[error(transparent)]
    Norm(#[from] NormError),
    /// The spec is inconsistent.
    #[error("invalid embodiment {name:?}: {reason}")]
    Invalid {
        /// Embodiment name.
        name: String,
        /// What is wrong.
        reason: String,
    },
}

/// A state the embodiment refuses (the client's fault).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum StateError {
    /// Wrong total length.
    Length {
        /// The state keys, joined with ` + `.
        keys: String,
        /// `state.dim`.
        expected: usize,
        /// Values present.
        got: usize,
    },
    /// NaN or infinite.
    NonFinite {
        /// The state keys, joined with ` + `.
        keys: String,
        /// Position in the concatenated state.
        index: usize,
        /// The value.
        value: f64,
    },
}

impl StateError {
    /// The state keys, joined with ` + `.
    pub fn keys(&self) -> &str {
        match self {
            StateError::Length { keys, .. } | StateError::NonFinite { keys, .. } => keys,
        }
    }

    /// What is wrong, without the keys.
    pub fn reason(&self) -> String {
        match self {
            StateError::Length { expected, got, .. } => {
                format!("expected {expected} state values, got {got}")
            }
            StateError::NonFinite { index, value, .. } => {
                format!("state value {index} is {value} (must be finite)")
            }
        }
    }
}

impl std::fmt::Display for StateError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}: {}", self.keys(), self.reason())
    }
}

/// Model output the embodiment cannot turn into robot actions (the policy's fault).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ActionError {
    /// `values.len() != horizon × dim`, or an empty chunk.
    #[error("policy returned {len} action values for shape [{horizon}, {dim}]")]
    Shape {
        /// Values returned.
        len: usize,
        /// Rows claimed.
        horizon: usize,
        /// Columns claimed.
        dim: usize,
    },
    /// Fewer dims than the embodiment's actions.
    #[error("policy returned {got} action dims, embodiment {name:?} needs {needed}")]
    TooFewDims {
        /// Embodiment name.
        name: String,
        /// Dims returned.
        got: usize,
        /// `action_dim`.
        needed: usize,
    },
    /// NaN or infinite actions.
    #[error("policy returned non-finite actions")]
    NonFinite,
    /// The raw state does not match `state.dim`.
    #[error("delta actions need the {needed}-D state, got {got} values")]
    State {
        /// `state.dim`.
        needed: usize,
        /// Values given.
        got: usize,
    },
}

/// The state in both spaces: as the robot sent it (after the embodiment transform) and as the model
/// takes it.
#[derive(Debug, Clone, PartialEq)]
pub struct State {
    /// Unnormalised, after the embodiment transform (what delta actions are added to).
    pub raw: Vec<f64>,
    /// Normalised, for the model (not padded: the model pads).
    pub model: Vec<f32>,
}

/// Robot actions, row-major `[horizon, dim]`.
#[derive(Debug, Clone, PartialEq)]
pub struct Actions {
    /// Rows.
    pub horizon: usize,
    /// Columns (`action_dim` of the embodiment).
    pub dim: usize,
    /// Values.
    pub data: Vec<f64>,
}

/// A validated embodiment, norm stats loaded when the spec names them inline or by file.
#[derive(Debug, Clone)]
pub struct Embodiment {
    spec: EmbodimentSpec,
}

impl Embodiment {
    /// A built-in preset (`libero`, `aloha`, `droid`, `tabletop`).
    pub fn preset(name: &str) -> Result<Self, EmbodimentError> {
        let json =
            preset_json(name).ok_or_else(|| EmbodimentError::UnknownPreset(name.to_string()))?;
        Self::from_json_str(json, None)
    }

    /// A preset name or a path to a JSON spec file.
    pub fn load(name_or_path: &str) -> Result<Self, EmbodimentError> {
        if PRESETS.contains(&name_or_path) {
            return Self::preset(name_or_path);
        }
        let path = Path::new(name_or_path);
        if !path.exists() {
            return Err(EmbodimentError::UnknownPreset(name_or_path.to_string()));
        }
        Self::from_json_file(path)
    }

    /// A spec; a relative `norm_stats_path` is resolved against the working directory.
    pub fn from_spec(spec: EmbodimentSpec) -> Result<Self, EmbodimentError> {
        Self::from_spec_in(spec, None)
    }

    /// Parses a JSON spec; `base_dir` resolves a relative `norm_stats_path`.
    pub fn from_json_str(json: &str, base_dir: Option<&Path>) -> Result<Self, EmbodimentError> {
        Self::from_spec_in(serde_json::from_str(json)?, base_dir)
    }

    /// A spec stored in `dir` (a relative `norm_stats_path` is resolved against it).
    pub fn from_spec_in_dir(spec: EmbodimentSpec, dir: &Path) -> Result<Self, EmbodimentError> {
        Self::from_spec_in(spec, Some(dir))
    }

    /// Reads a JSON spec file.
    pub fn from_json_file(path: impl AsRef<Path>) -> Result<Self, EmbodimentError> {
        let path = path.as_ref();
        let s = std::fs::read_to_string(path).map_err(|source| EmbodimentError::Io {
            path: path.display().to_string(),
            source,
        })?;
        Self::from_json_str(&s, path.parent())
    }

    fn from_spec_in(
        mut spec: EmbodimentSpec,
        base_dir: Option<&Path>,
    ) -> Result<Self, EmbodimentError> {
        spec::check(&spec).map_err(|reason| invalid(&spec, reason))?;
        if let Some(p) = spec.norm_stats_path.take() {
            let p = match base_dir {
                Some(dir) if p.is_relative() => dir.join(p),
                _ => p,
            };
            spec.norm_stats = Some(NormStats::from_json_file(&p)?);
            spec.norm_stats_path = Some(p);
        }
        if let Some(stats) = &spec.norm_stats {
            stats.validate(spec.normalization)?;
        }
        Ok(Embodiment { spec })
    }

    /// Replaces the normalisation stats (e.g. with the checkpoint's `norm_stats.json`).
    pub fn with_norm_stats(mut self, stats: NormStats) -> Result<Self, EmbodimentError> {
        stats.validate(self.spec.normalization)?;
        self.spec.norm_stats = Some(stats);
        self.spec.norm_stats_path = None;
        Ok(self)
    }

    /// Switches the normalisation mode (pi0: z-score; pi0.5 / FAST: quantile).
    pub fn with_normalization(mut self, mode: NormMode) -> Result<Self, EmbodimentError> {
        self.spec.normalization = mode;
        if let Some(stats) = &self.spec.norm_stats {
            stats.validate(mode)?;
        }
        Ok(self)
    }

    /// Replaces τ, D_tr, h and K (validated against the spec).
    pub fn with_atvla(mut self, params: AtvlaParams) -> Result<Self, EmbodimentError> {
        self.spec.atvla = params;
        spec::check(&self.spec).map_err(|reason| invalid(&self.spec, reason))?;
        Ok(self)
    }

    /// The first of the spec's `norm_stats_in_checkpoint` that exists under `checkpoint`.
    pub fn norm_stats_in(&self, checkpoint: &Path) -> Option<PathBuf> {
        self.spec
            .norm_stats_in_checkpoint
            .iter()
            .map(|p| checkpoint.join(p))
            .find(|p| p.is_file())
    }

    /// The spec.
    pub fn spec(&self) -> &EmbodimentSpec {
        &self.spec
    }

    /// τ, D_tr, h and K.
    pub fn atvla(&self) -> &AtvlaParams {
        &self.spec.atvla
    }

    /// The spec's name.
    pub fn name(&self) -> &str {
        &self.spec.name
    }

    /// True when normalisation stats are loaded (without them state and actions pass through).
    pub fn has_norm_stats(&self) -> bool {
        self.spec.norm_stats.is_some()
    }

    /// The state keys as one label for error messages (`'a' + 'b'`).
    pub fn state_label(&self) -> String {
        self.spec
            .state
            .keys
            .iter()
            .map(|k| k.to_string())
            .collect::<Vec<_>>()
            .join(" + ")
    }

    /// The concatenated request state → the embodiment transform → openpi `Normalize`.
    pub fn state(&self, mut raw: Vec<f64>) -> Result<State, StateError> {
        let spec = &self.spec;
        if raw.len() != spec.state.dim {
            return Err(StateError::Length {
                keys: self.state_label(),
                expected: spec.state.dim,
                got: raw.len(),
            });
        }
        if let Some(index) = raw.iter().position(|x| !x.is_finite()) {
            return Err(StateError::NonFinite {
                keys: self.state_label(),
                index,
                value: raw[index],
            });
        }
        if spec.transform == Some(EmbodimentTransform::AlohaAdaptToPi) {
            aloha::decode_state(&mut raw);
        }
        let mut normed = raw.clone();
        if let Some(stats) = spec.norm_stats.as_ref().and_then(|s| s.state.as_ref()) {
            stats.normalize(spec.normalization, &mut normed);
        }
        Ok(State {
            model: normed.iter().map(|&x| x as f32).collect(),
            raw,
        })
    }

    /// Inverse of [`Embodiment::state`]'s normalisation: a model-space state (possibly padded) back to
    /// the raw state after the embodiment transform, `state.dim` values, for delta actions.
    pub fn unnormalize_state(&self, model: &[f32]) -> Vec<f64> {
        let spec = &self.spec;
        let mut x: Vec<f64> = model
            .iter()
            .take(spec.state.dim)
            .map(|&v| v as f64)
            .collect();
        if let Some(stats) = spec.norm_stats.as_ref().and_then(|s| s.state.as_ref()) {
            stats.unnormalize(spec.normalization, &mut x);
        }
        x
    }

    /// Model actions `[horizon, dim]` (normalised, possibly padded to the model's width) → keep
    /// `action_dim` → openpi `Unnormalize` → `AbsoluteActions` with `raw_state` → embodiment transform.
    pub fn actions(
        &self,
        values: &[f32],
        horizon: usize,
        dim: usize,
        raw_state: &[f64],
    ) -> Result<Actions, ActionError> {
        let spec = &self.spec;
        if horizon == 0 || dim == 0 || values.len() != horizon.saturating_mul(dim) {
            return Err(ActionError::Shape {
                len: values.len(),
                horizon,
                dim,
            });
        }
        if dim < spec.action_dim {
            return Err(ActionError::TooFewDims {
                name: spec.name.clone(),
                got: dim,
                needed: spec.action_dim,
            });
        }
        if raw_state.len() < spec.delta_action_mask.len() {
            return Err(ActionError::State {
                needed: spec.state.dim,
                got: raw_state.len(),
            });
        }
        let mut data = Vec::with_capacity(horizon * spec.action_dim);
        for row in values.chunks_exact(dim) {
            let start = data.len();
            data.extend(row[..spec.action_dim].iter().map(|&x| x as f64));
            let row = &mut data[start..];
            if row.iter().any(|x| !x.is_finite()) {
                return Err(ActionError::NonFinite);
            }
            // Unnormalising before slicing (openpi's order) gives the same values: it is per-dim.
            if let Some(stats) = spec.norm_stats.as_ref().and_then(|s| s.actions.as_ref()) {
                stats.unnormalize(spec.normalization, row);
            }
            for (d, &on) in spec.delta_action_mask.iter().enumerate() {
                if on {
                    row[d] += raw_state[d];
                }
            }
            if spec.transform == Some(EmbodimentTransform::AlohaAdaptToPi) {
                aloha::encode_actions(row);
            }
        }
        Ok(Actions {
            horizon,
            dim: spec.action_dim,
            data,
        })
    }
}

impl Embodiment {
    /// The training direction of [`Embodiment::actions`] before normalisation: recorded robot
    /// actions `[horizon, action_dim]` → inverse embodiment transform (openpi
    /// `_encode_actions_inv`) → `DeltaActions` against `raw_state` (the state after the
    /// embodiment transform, [`State::raw`]).
    pub fn delta_actions(
        &self,
        data: &[f64],
        horizon: usize,
        raw_state: &[f64],
    ) -> Result<Vec<f64>, ActionError> {
        let spec = &self.spec;
        let dim = spec.action_dim;
        if horizon == 0 || data.len() != horizon.saturating_mul(dim) {
            return Err(ActionError::Shape {
                len: data.len(),
                horizon,
                dim,
            });
        }
        if raw_state.len() < spec.delta_action_mask.len() {
            return Err(ActionError::State {
                needed: spec.state.dim,
                got: raw_state.len(),
            });
        }
        let mut out = data.to_vec();
        for row in out.chunks_exact_mut(dim) {
            if row.iter().any(|x| !x.is_finite()) {
                return Err(ActionError::NonFinite);
            }
            if spec.transform == Some(EmbodimentTransform::AlohaAdaptToPi) {
                aloha::encode_actions_inv(row);
            }
            for (d, &on) in spec.delta_action_mask.iter().enumerate() {
                if on {
                    row[d] -= raw_state[d];
                }
            }
        }
        Ok(out)
    }

    /// Recorded robot actions → model space (`action_dim` wide; the model pads): the exact
    /// inverse of [`Embodiment::actions`], as openpi's training transforms apply it
    /// (`DeltaActions`, then `Normalize`).
    pub fn actions_to_model(
        &self,
        data: &[f64],
        horizon: usize,
        raw_state: &[f64],
    ) -> Result<Vec<f32>, ActionError> {
        let spec = &self.spec;
        let mut out = self.delta_actions(data, horizon, raw_state)?;
        if let Some(stats) = spec.norm_stats.as_ref().and_then(|s| s.actions.as_ref()) {
            for row in out.chunks_exact_mut(spec.action_dim) {
                stats.normalize(spec.normalization, row);
            }
        }
        Ok(out.iter().map(|&x| x as f32).collect())
    }
}

fn invalid(spec: &EmbodimentSpec, reason: impl Into<String>) -> EmbodimentError {
    EmbodimentError::Invalid {
        name: spec.name.clone(),
        reason: reason.into(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn actions_to_model_inverts_actions() {
        for name in PRESETS {
            let e = Embodiment::preset(name).unwrap();
            let spec = e.spec().clone();
            let mean: Vec<f64> = (0..spec.action_dim).map(|i| 0.1 * i as f64).collect();
            let std: Vec<f64> = (0..spec.action_dim).map(|i| 0.5 + 0.1 * i as f64).collect();
            let e = e
                .with_norm_stats(NormStats {
                    state: None,
                    actions: Some(norm::Stats {
                        mean,
                        std,
                        q01: None,
                        q99: None,
                    }),
                })
                .unwrap();
            let state = e
                .state((0..spec.state.dim).map(|i| 0.3 - 0.05 * i as f64).collect())
                .unwrap();
            let h = 3;
            let robot: Vec<f64> = (0..h * spec.action_dim)
                .map(|i| 0.2 * (i as f64).sin())
                .collect();
            let model = e.actions_to_model(&robot, h, &state.raw).unwrap();
            let back = e.actions(&model, h, spec.action_dim, &state.raw).unwrap();
            for (a, b) in back.data.iter().zip(&robot) {
                assert!((a - b).abs() < 1e-5, "{name}: {a} vs {b}");
            }
        }
    }

    #[test]
    fn presets_load_validate_and_roundtrip_through_json() {
        for name in PRESETS {
            let a = Embodiment::preset(name).unwrap();
            assert_eq!(a.name(), *name);
            assert_eq!(a.spec().image.height_width, None, "{name}: any camera size");
            assert_eq!(a.atvla().samples, 4);
            assert_eq!(a.atvla().tau, None, "{name}: τ is calibrated, not shipped");
            let json = serde_json::to_string_pretty(a.spec()).unwrap();
            let b = Embodiment::from_json_str(&json, None).unwrap();
            assert_eq!(a.spec(), b.spec(), "{name}");
        }
        let libero = Embodiment::load("libero").unwrap();
        assert_eq!(libero.atvla().executed_horizon, 5);
        assert_eq!(libero.atvla().translational_dims, vec![0, 1, 2]);
        assert_eq!(
            Embodiment::preset("aloha")
                .unwrap()
                .atvla()
                .executed_horizon,
            25
        );
        assert_eq!(
            Embodiment::preset("droid")
                .unwrap()
                .atvla()
                .executed_horizon,
            8
        );
        let tabletop = Embodiment::preset("tabletop").unwrap();
        assert_eq!(
            (tabletop.spec().state.dim, tabletop.spec().action_dim),
            (4, 4)
        );
        assert!(tabletop.spec().delta_action_mask.iter().all(|d| !d));
        assert_eq!(tabletop.atvla().translational_dims, vec![0, 1, 2]);
        assert!(matches!(
            Embodiment::load("franka"),
            Err(EmbodimentError::UnknownPreset(_))
        ));
    }

    #[test]
    fn aloha_preset_mask_is_openpi_make_bool_mask() {
        // make_bool_mask(6, -1, 6, -1)
        let mut want = vec![true; 6];
        want.push(false);
        want.extend([true; 6]);
        want.push(false);
        assert_eq!(
            Embodiment::preset("aloha")
                .unwrap()
                .spec()
                .delta_action_mask,
            want
        );
    }

    fn spec_json(extra: &str) -> String {
        format!(
            r#"{{"name": "x", "cameras": [{{"key": "a", "slot": 0}}], "state": {{"keys": ["s"], "dim": 2}}, "action_dim": 3{extra}}}"#
        )
    }

    #[test]
    fn invalid_specs_are_named() {
        let bad = r#"{"name": "x", "cameras": [{"key": "a", "slot": 5}], "state": {"keys": ["s"], "dim": 1}, "action_dim": 1}"#;
        let e = Embodiment::from_json_str(bad, None).unwrap_err();
        assert!(matches!(e, EmbodimentError::Invalid { .. }), "{e}");
        assert!(e.to_string().contains("slot 5 of 3"), "{e}");
        let unknown =
            r#"{"name": "x", "camras": [], "state": {"keys": ["s"], "dim": 1}, "action_dim": 1}"#;
        assert!(matches!(
            Embodiment::from_json_str(unknown, None),
            Err(EmbodimentError::Json(_))
        ));
        for (extra, needle) in [
            (
                r#", "atvla": {"translational_dims": [3], "executed_horizon": 5}"#,
                "dim 3",
            ),
            (
                r#", "atvla": {"translational_dims": [], "executed_horizon": 5}"#,
                "D_tr",
            ),
            (
                r#", "atvla": {"translational_dims": [0], "executed_horizon": 0}"#,
                "(h)",
            ),
            (
                r#", "atvla": {"tau": -1, "translational_dims": [0], "executed_horizon": 1}"#,
                "tau",
            ),
            (
                r#", "atvla": {"translational_dims": [0], "executed_horizon": 1, "samples": 0}"#,
                "(K)",
            ),
            (
                r#", "atvla": {"translational_dims": [0], "executed_horizon": 1, "refine_samples": 5}"#,
                "(K_r) must lie in 1..=K = 4, got 5",
            ),
            (
                r#", "atvla": {"translational_dims": [0], "executed_horizon": 1, "refine_samples": 0}"#,
                "(K_r)",
            ),
            (r#", "image": {"max_image_pixels": 0}"#, "max_image_pixels"),
            (
                r#", "delta_action_mask": [true, true, true]"#,
                "delta_action_mask",
            ),
        ] {
            let e = Embodiment::from_json_str(&spec_json(extra), None).unwrap_err();
            assert!(e.to_string().contains(needle), "{extra}: {e}");
        }
        let ok = Embodiment::from_json_str(
            &spec_json(
                r#", "atvla": {"tau": 0.02, "translational_dims": [0, 2], "executed_horizon": 3}"#,
            ),
            None,
        )
        .unwrap();
        assert_eq!(
            ok.atvla(),
            &AtvlaParams {
                tau: Some(0.02),
                translational_dims: vec![0, 2],
                executed_horizon: 3,
                samples: 4,
                refine_samples: 1,
            }
        );
        assert!(ok
            .clone()
            .with_atvla(AtvlaParams {
                translational_dims: vec![9],
                ..AtvlaParams::default()
            })
            .is_err());
    }

    #[test]
    fn spec_file_with_relative_norm_stats_and_checkpoint_candidates() {
        let dir = std::env::temp_dir().join(format!("atvla-embodiment-{}", std::process::id()));
        std::fs::create_dir_all(dir.join("ckpt/assets/toy")).unwrap();
        let stats = r#"{"norm_stats": {"state": {"mean": [0,0], "std": [1,1], "q01": [-1,-1], "q99": [1,1]},
                               "actions": {"mean": [0], "std": [1], "q01": [0], "q99": [2]}}}"#;
        std::fs::write(dir.join("norm_stats.json"), stats).unwrap();
        std::fs::write(dir.join("ckpt/assets/toy/norm_stats.json"), stats).unwrap();
        std::fs::write(
            dir.join("toy.json"),
            r#"{"name": "toy", "num_slots": 1, "cameras": [{"key": ["obs", "rgb"], "slot": 0}],
                "state": {"keys": ["obs/qpos"], "dim": 2}, "action_dim": 1,
                "normalization": "quantile", "norm_stats_path": "norm_stats.json",
                "norm_stats_in_checkpoint": ["norm_stats.json", "assets/toy/norm_stats.json"],
                "atvla": {"translational_dims": [0], "executed_horizon": 1}}"#,
        )
        .unwrap();
        let e = Embodiment::load(dir.join("toy.json").to_str().unwrap()).unwrap();
        assert!(e.has_norm_stats());
        assert_eq!(
            e.norm_stats_in(&dir.join("ckpt")),
            Some(dir.join("ckpt/assets/toy/norm_stats.json"))
        );
        assert_eq!(e.norm_stats_in(&dir.join("nowhere")), None);
        let s = e.state(vec![0.0, 1.0]).unwrap();
        assert!((s.model[1] - (2.0 / (2.0 + 1e-6) * 2.0 - 1.0) as f32).abs() < 1e-7);
        let a = e.actions(&[0.0], 1, 1, &s.raw).unwrap();
        assert!((a.data[0] - (0.5 * (2.0 + 1e-6))).abs() < 1e-12);
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn libero_delta_actions_add_the_unnormalised_state() {
        let stats = NormStats::from_json_str(
            r#"{"norm_stats": {"state": {"mean": [1,1,1,1,1,1,1,1], "std": [2,2,2,2,2,2,2,2]},
                              "actions": {"mean": [0.5,0,0,0,0,0,0], "std": [1,1,1,1,1,1,3]}}}"#,
        )
        .unwrap();
        let e = Embodiment::preset("libero")
            .unwrap()
            .with_norm_stats(stats)
            .unwrap();
        let s = e.state(vec![3., 5., 1., 1., 1., 1., 9., 9.]).unwrap();
        assert_eq!(s.model[0], ((3.0 - 1.0) / (2.0 + 1e-6)) as f32);
        let mut padded = s.model.clone();
        padded.resize(32, 0.0);
        let back = e.unnormalize_state(&padded);
        assert_eq!(back.len(), 8);
        for (a, b) in back.iter().zip(&s.raw) {
            assert!((a - b).abs() < 1e-5, "{a} vs {b}");
        }
        let out = e.actions(&[1.0; 4 * 32], 4, 32, &s.raw).unwrap();
        assert_eq!((out.horizon, out.dim, out.data.len()), (4, 7, 28));
        // dim 0: unnormalise 1·(1+1e-6)+0.5, then + raw state 3.
        assert!((out.data[0] - (1.0 * (1.0 + 1e-6) + 0.5 + 3.0)).abs() < 1e-12);
        assert!((out.data[1] - (1.0 + 1e-6 + 5.0)).abs() < 1e-12);
        // The gripper (dim 6) is absolute: no state added.
        assert!((out.data[6] - (1.0 * (3.0 + 1e-6))).abs() < 1e-12);
    }

    #[test]
    fn state_and_action_errors_are_named() {
        let e = Embodiment::preset("libero").unwrap();
        let err = e.state(vec![0.0; 7]).unwrap_err();
        assert!(
            err.to_string()
                .contains("'observation/state': expected 8 state values, got 7"),
            "{err}"
        );
        let mut s = vec![0.0; 8];
        s[1] = f64::NAN;
        assert!(e
            .state(s)
            .unwrap_err()
            .to_string()
            .contains("must be finite"));
        let raw = [0.0; 8];
        assert!(matches!(
            e.actions(&[0.0; 24], 4, 6, &raw),
            Err(ActionError::TooFewDims { .. })
        ));
        assert!(matches!(
            e.actions(&[0.0; 27], 4, 7, &raw),
            Err(ActionError::Shape { .. })
        ));
        assert!(matches!(
            e.actions(&[f32::NAN; 28], 4, 7, &raw),
            Err(ActionError::NonFinite)
        ));
        assert!(matches!(
            e.actions(&[], 0, 7, &raw),
            Err(ActionError::Shape { .. })
        ));
        assert!(matches!(
            e.actions(&[0.0; 28], 4, 7, &raw[..3]),
            Err(ActionError::State { .. })
        ));
    }

    #[test]
    fn aloha_state_is_decoded_and_actions_encoded() {
        let e = Embodiment::preset("aloha").unwrap();
        let mut state = vec![0.1; 14];
        state[6] = 0.5;
        state[13] = 0.5;
        let s = e.state(state).unwrap();
        assert_eq!(s.raw[1], -0.1);
        assert!((s.raw[6] - aloha::gripper_to_angular(0.5)).abs() < 1e-15);
        // Zeros + state on the joint dims (delta), then flip and gripper encode.
        let out = e.actions(&[0.0; 2 * 32], 2, 32, &s.raw).unwrap();
        assert_eq!(out.dim, 14);
        assert!((out.data[1] - 0.1).abs() < 1e-6, "flip(-0.1 + 0) = 0.1");
        assert!((out.data[6] - aloha::gripper_from_angular(0.0)).abs() < 1e-12);
    }
}

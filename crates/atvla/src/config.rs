//! Typed model configuration with presets.
//!
//! `Pi0Config::pi0()` is the published π0 (SigLIP So400m/14 at 224, Gemma 2B, Gemma-300M expert,
//! action dim 32, horizon 50, 48 text tokens); `Pi0Config::tiny()` is a small random model for tests.
//! Any other size is described by an `atvla.json` file with the same schema as this struct
//! (see the README, "Describing a model size").

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};

/// SigLIP vision tower (Hugging Face `SiglipVisionConfig`), plus AtVLA's register tokens (eq. 1–2).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct VisionConfig {
    pub hidden_size: usize,
    pub intermediate_size: usize,
    pub num_layers: usize,
    pub num_heads: usize,
    pub patch_size: usize,
    pub image_size: usize,
    /// `N_r`: learnable register tokens inserted after the (absent) class token; 0 = plain π0.
    #[serde(default)]
    pub num_registers: usize,
    #[serde(default = "default_ln_eps")]
    pub layer_norm_eps: f64,
}

/// One Gemma stream (the VLM backbone or the action expert).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GemmaConfig {
    pub width: usize,
    pub depth: usize,
    pub mlp_dim: usize,
    pub num_heads: usize,
    pub num_kv_heads: usize,
    pub head_dim: usize,
    /// Only the backbone has an embedder; ignored for the expert.
    #[serde(default)]
    pub vocab_size: usize,
    #[serde(default = "default_rms_eps")]
    pub rms_norm_eps: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Pi0Config {
    pub vision: VisionConfig,
    pub llm: GemmaConfig,
    pub expert: GemmaConfig,
    pub max_state_dim: usize,
    pub max_action_dim: usize,
    /// `H`: actions per chunk.
    pub action_horizon: usize,
    pub max_token_len: usize,
    /// Euler steps of the flow-matching sampler.
    pub num_steps: usize,
    #[serde(default = "default_min_period")]
    pub min_period: f64,
    #[serde(default = "default_max_period")]
    pub max_period: f64,
    #[serde(default = "default_rope_theta")]
    pub rope_theta: f64,
    /// Hidden width of AtVLA's crop-position MLP `4 → h → d_LLM` (256 in the paper), if the
    /// model has one.
    #[serde(
        default,
        with = "optional_width",
        skip_serializing_if = "Option::is_none"
    )]
    pub crop_pos_hidden: Option<usize>,
    /// Hidden width of the box head `d_LLM → h → 4` that `L_cp` trains (`model::box_head`), if
    /// the model has one. Training only: inference never reads it.
    #[serde(
        default,
        with = "optional_width",
        skip_serializing_if = "Option::is_none"
    )]
    pub box_head_hidden: Option<usize>,
}

/// Serde for an optional module width: absent, `null` and `0` (how files written before the
/// field was an `Option` say "none") read as `None`; `None` is not written.
pub mod optional_width {
    use serde::{Deserialize, Deserializer, Serializer};

    pub fn serialize<S: Serializer>(v: &Option<usize>, s: S) -> Result<S::Ok, S::Error> {
        match v {
            Some(w) => s.serialize_some(w),
            None => s.serialize_none(),
        }
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Option<usize>, D::Error> {
        Ok(Option::<usize>::deserialize(d)?.filter(|&w| w > 0))
    }
}

fn default_ln_eps() -> f64 {
    1e-6
}
fn default_rms_eps() -> f64 {
    1e-6
}
fn default_min_period() -> f64 {
    4e-3
}
fn default_max_period() -> f64 {
    4.0
}
fn default_rope_theta() -> f64 {
    10_000.0
}

impl GemmaConfig {
    pub fn gemma_2b() -> Self {
        Self {
            width: 2048,
            depth: 18,
            mlp_dim: 16_384,
            num_heads: 8,
            num_kv_heads: 1,
            head_dim: 256,
            vocab_size: 257_152,
            rms_norm_eps: 1e-6,
        }
    }
    pub fn gemma_300m() -> Self {
        Self {
            width: 1024,
            depth: 18,
            mlp_dim: 4096,
            num_heads: 8,
            num_kv_heads: 1,
            head_dim: 256,
            vocab_size: 0,
            rms_norm_eps: 1e-6,
        }
    }
    /// openpi / LeRobot variant names.
    pub fn variant(name: &str) -> Result<Self> {
        match name {
            "gemma_2b" => Ok(Self::gemma_2b()),
            "gemma_300m" => Ok(Self::gemma_300m()),
            other => Err(Error::config(format!(
                "unknown Gemma variant `{other}` (known: gemma_2b, gemma_300m)"
            ))),
        }
    }
}

impl VisionConfig {
    pub fn so400m_14_224() -> Self {
        Self {
            hidden_size: 1152,
            intermediate_size: 4304,
            num_layers: 27,
            num_heads: 16,
            patch_size: 14,
            image_size: 224,
            num_registers: 0,
            layer_norm_eps: 1e-6,
        }
    }
    /// Patches per side (16 for 224/14).
    pub fn grid(&self) -> usize {
        self.image_size / self.patch_size
    }
    pub fn num_patches(&self) -> usize {
        self.grid() * self.grid()
    }
    /// Tokens each camera contributes to the prefix: `[Π(R); Π(P)]` (eq. 3).
    pub fn tokens_per_view(&self) -> usize {
        self.num_registers + self.num_patches()
    }
    pub fn head_dim(&self) -> usize {
        self.hidden_size / self.num_heads
    }
}

impl Pi0Config {
    /// The published π0 shape (≈3.3 B parameters in use).
    pub fn pi0() -> Self {
        Self {
            vision: VisionConfig::so400m_14_224(),
            llm: GemmaConfig::gemma_2b(),
            expert: GemmaConfig::gemma_300m(),
            max_state_dim: 32,
            max_action_dim: 32,
            action_horizon: 50,
            max_token_len: 48,
            num_steps: 10,
            min_period: 4e-3,
            max_period: 4.0,
            rope_theta: 10_000.0,
            crop_pos_hidden: None,
            box_head_hidden: None,
        }
    }

    /// AtVLA at the published size: π0 + 4 registers + the crop-position MLP (paper Table 5).
    pub fn atvla() -> Self {
        let mut c = Self::pi0().with_registers(4);
        c.crop_pos_hidden = Some(256);
        c
    }

    /// A small random model for tests (same structure, tiny widths).
    pub fn tiny() -> Self {
        Self {
            vision: VisionConfig {
                hidden_size: 32,
                intermediate_size: 64,
                num_layers: 2,
                num_heads: 2,
                patch_size: 14,
                image_size: 224,
                num_registers: 0,
                layer_norm_eps: 1e-6,
            },
            llm: GemmaConfig {
                width: 64,
                depth: 2,
                mlp_dim: 128,
                num_heads: 8,
                num_kv_heads: 1,
                head_dim: 8,
                vocab_size: 512,
                rms_norm_eps: 1e-6,
            },
            expert: GemmaConfig {
                width: 32,
                depth: 2,
                mlp_dim: 64,
                num_heads: 8,
                num_kv_heads: 1,
                head_dim: 8,
                vocab_size: 0,
                rms_norm_eps: 1e-6,
            },
            max_state_dim: 32,
            max_action_dim: 32,
            action_horizon: 4,
            max_token_len: 8,
            num_steps: 10,
            min_period: 4e-3,
            max_period: 4.0,
            rope_theta: 10_000.0,
            crop_pos_hidden: None,
            box_head_hidden: None,
        }
    }

    /// The embedded demo's base π0 (`atvla demo`): the published structure at a 224² input,
    /// small enough to train from scratch on two CPU cores (≈1.1 M parameters; 28-pixel
    /// patches, 64 tokens per camera), a 10-action chunk and room for the tabletop's
    /// instructions in the demo tokenizer.
    pub fn demo() -> Self {
        let tiny = Self::tiny();
        let gemma = |width, mlp_dim, vocab_size| GemmaConfig {
            width,
            depth: 4,
            mlp_dim,
            num_heads: 4,
            num_kv_heads: 1,
            head_dim: 32,
            vocab_size,
            rms_norm_eps: 1e-6,
        };
        Self {
            vision: VisionConfig {
                hidden_size: 64,
                intermediate_size: 128,
                num_layers: 4,
                num_heads: 4,
                patch_size: 28,
                ..tiny.vision
            },
            llm: gemma(128, 256, 512),
            expert: gemma(64, 128, 0),
            action_horizon: 10,
            max_token_len: 32,
            ..tiny
        }
    }

    pub fn with_registers(mut self, n: usize) -> Self {
        self.vision.num_registers = n;
        self
    }

    pub fn preset(name: &str) -> Result<Self> {
        match name {
            "pi0" => Ok(Self::pi0()),
            "atvla" => Ok(Self::atvla()),
            "tiny" => Ok(Self::tiny()),
            "demo" => Ok(Self::demo()),
            "tiny-atvla" => {
                let mut c = Self::tiny().with_registers(4);
                c.crop_pos_hidden = Some(16);
                c.action_horizon = 10;
                Ok(c)
            }
            other => Err(Error::config(format!(
                "unknown preset `{other}` (known: pi0, atvla, tiny, tiny-atvla, demo)"
            ))),
        }
    }

    /// Checks the structural constraints of joint two-stream attention.
    pub fn validate(&self) -> Result<()> {
        for (what, w) in [
            ("crop_pos_hidden", self.crop_pos_hidden),
            ("box_head_hidden", self.box_head_hidden),
        ] {
            if w == Some(0) {
                return Err(Error::config(format!(
                    "{what} is 0: leave it out (or null) for a model without that module"
                )));
            }
        }
        let (a, b) = (&self.llm, &self.expert);
        if a.depth != b.depth || a.num_heads != b.num_heads || a.num_kv_heads != b.num_kv_heads {
            return Err(Error::config(format!(
                "backbone and expert must share depth, heads and kv heads for joint attention \
                 (got depth {}/{}, heads {}/{}, kv heads {}/{})",
                a.depth, b.depth, a.num_heads, b.num_heads, a.num_kv_heads, b.num_kv_heads
            )));
        }
        if a.head_dim != b.head_dim {
            return Err(Error::config(format!(
                "backbone and expert must share head_dim ({} vs {})",
                a.head_dim, b.head_dim
            )));
        }
        if a.num_kv_heads == 0 || !a.num_heads.is_multiple_of(a.num_kv_heads) {
            return Err(Error::config(format!(
                "num_heads {} is not a multiple of num_kv_heads {}",
                a.num_heads, a.num_kv_heads
            )));
        }
        if !a.head_dim.is_multiple_of(2) {
            return Err(Error::config("head_dim must be even for RoPE"));
        }
        let v = &self.vision;
        if v.num_heads == 0 || !v.hidden_size.is_multiple_of(v.num_heads) {
            return Err(Error::config(format!(
                "vision hidden_size {} is not a multiple of its {} heads",
                v.hidden_size, v.num_heads
            )));
        }
        if v.patch_size == 0 || !v.image_size.is_multiple_of(v.patch_size) {
            return Err(Error::config(format!(
                "vision image_size {} is not a multiple of patch_size {}",
                v.image_size, v.patch_size
            )));
        }
        if !self.expert.width.is_multiple_of(2) {
            return Err(Error::config(
                "expert width must be even (sin-cos time embedding)",
            ));
        }
        if self.action_horizon == 0 || self.num_steps == 0 {
            return Err(Error::config(
                "action_horizon and num_steps must be positive",
            ));
        }
        if self.llm.vocab_size == 0 {
            return Err(Error::config("llm.vocab_size must be positive"));
        }
        Ok(())
    }

    pub fn from_json_file(path: &std::path::Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|source| Error::Io {
            path: path.display().to_string(),
            source,
        })?;
        let cfg: Self = serde_json::from_str(&text).map_err(|source| Error::Json {
            path: path.display().to_string(),
            source,
        })?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// Reads a LeRobot `config.json` (PI0Config): the Gemma variants, chunk size, state/action
    /// padding, inference steps, tokenizer length, image resolution and time-embedding periods.
    pub fn from_lerobot_config(json: &serde_json::Value) -> Result<Self> {
        let mut cfg = Self::pi0();
        let get_str = |k: &str| json.get(k).and_then(|v| v.as_str());
        let get_usize = |k: &str| json.get(k).and_then(|v| v.as_u64()).map(|v| v as usize);
        if let Some(t) = get_str("type") {
            if t != "pi0" {
                return Err(Error::config(format!(
                    "config.json has policy type `{t}`; only `pi0` is supported"
                )));
            }
        }
        if let Some(v) = get_str("paligemma_variant") {
            let vocab = cfg.llm.vocab_size;
            cfg.llm = GemmaConfig::variant(v)?;
            cfg.llm.vocab_size = vocab;
        }
        if let Some(v) = get_str("action_expert_variant") {
            cfg.expert = GemmaConfig::variant(v)?;
        }
        if let Some(v) = get_usize("chunk_size") {
            cfg.action_horizon = v;
        }
        if let Some(v) = get_usize("max_state_dim") {
            cfg.max_state_dim = v;
        }
        if let Some(v) = get_usize("max_action_dim") {
            cfg.max_action_dim = v;
        }
        if let Some(v) = get_usize("num_inference_steps") {
            cfg.num_steps = v;
        }
        if let Some(v) = get_usize("tokenizer_max_length") {
            cfg.max_token_len = v;
        }
        if let Some(v) = json.get("min_period").and_then(|v| v.as_f64()) {
            cfg.min_period = v;
        }
        if let Some(v) = json.get("max_period").and_then(|v| v.as_f64()) {
            cfg.max_period = v;
        }
        if let Some(res) = json.get("image_resolution").and_then(|v| v.as_array()) {
            let dims: Vec<usize> = res
                .iter()
                .filter_map(|v| v.as_u64().map(|x| x as usize))
                .collect();
            match dims.as_slice() {
                [h, w] if h == w => cfg.vision.image_size = *h,
                _ => {
                    return Err(Error::config(format!(
                        "image_resolution must be square, got {res:?}"
                    )))
                }
            }
        }
        cfg.validate()?;
        Ok(cfg)
    }
}

impl Pi0Config {
    /// LeRobot's `config.json` for this model, when it is a plain π0 of the published sizes
    /// (LeRobot can express neither other widths nor AtVLA's extra tensors). `cameras` are the
    /// image feature keys.
    pub fn to_lerobot_config(&self, cameras: &[&str]) -> Option<serde_json::Value> {
        let published = Self::pi0();
        if self.llm != published.llm
            || self.expert != published.expert
            || self.vision.hidden_size != published.vision.hidden_size
            || self.vision.num_layers != published.vision.num_layers
            || self.vision.num_registers != 0
            || self.crop_pos_hidden.is_some()
            || self.box_head_hidden.is_some()
        {
            return None;
        }
        let s = self.vision.image_size;
        let mut inputs = serde_json::Map::new();
        for c in cameras {
            inputs.insert(
                format!("observation.images.{c}"),
                serde_json::json!({"type": "VISUAL", "shape": [3, s, s]}),
            );
        }
        inputs.insert(
            "observation.state".into(),
            serde_json::json!({"type": "STATE", "shape": [self.max_state_dim]}),
        );
        Some(serde_json::json!({
            "type": "pi0",
            "n_obs_steps": 1,
            "input_features": inputs,
            "output_features": {"action": {"type": "ACTION", "shape": [self.max_action_dim]}},
            "device": "cpu",
            "paligemma_variant": "gemma_2b",
            "action_expert_variant": "gemma_300m",
            "dtype": "float32",
            "chunk_size": self.action_horizon,
            "n_action_steps": self.action_horizon,
            "max_state_dim": self.max_state_dim,
            "max_action_dim": self.max_action_dim,
            "num_inference_steps": self.num_steps,
            "min_period": self.min_period,
            "max_period": self.max_period,
            "image_resolution": [s, s],
            "tokenizer_max_length": self.max_token_len,
            "normalization_mapping": {"VISUAL": "IDENTITY", "STATE": "MEAN_STD", "ACTION": "MEAN_STD"}
        }))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Files that wrote `0` for "no module" (every atvla.json before the widths were options)
    /// read as `None`; `None` is left out of what is written, and a width round-trips.
    #[test]
    fn module_widths_read_zero_and_null_as_none() {
        let mut v = serde_json::to_value(Pi0Config::demo()).unwrap();
        assert!(v.get("crop_pos_hidden").is_none() && v.get("box_head_hidden").is_none());
        for none in [serde_json::json!(0), serde_json::Value::Null] {
            v["crop_pos_hidden"] = none.clone();
            v["box_head_hidden"] = none;
            let c: Pi0Config = serde_json::from_value(v.clone()).unwrap();
            assert_eq!((c.crop_pos_hidden, c.box_head_hidden), (None, None));
        }
        v["crop_pos_hidden"] = serde_json::json!(64);
        let c: Pi0Config = serde_json::from_value(v).unwrap();
        assert_eq!(c.crop_pos_hidden, Some(64));
        let back: Pi0Config = serde_json::from_value(serde_json::to_value(&c).unwrap()).unwrap();
        assert_eq!(back, c);
        let mut zero = Pi0Config::demo();
        zero.box_head_hidden = Some(0);
        assert!(zero.validate().is_err());
    }

    #[test]
    fn presets_validate() {
        Pi0Config::pi0().validate().unwrap();
        Pi0Config::tiny().validate().unwrap();
        assert_eq!(Pi0Config::pi0().vision.num_patches(), 256);
    }

    #[test]
    fn json_round_trip() {
        let c = Pi0Config::tiny().with_registers(4);
        let s = serde_json::to_string(&c).unwrap();
        let back: Pi0Config = serde_json::from_str(&s).unwrap();
        assert_eq!(c, back);
    }

    #[test]
    fn rejects_mismatched_streams() {
        let mut c = Pi0Config::tiny();
        c.expert.depth = 3;
        let err = c.validate().unwrap_err().to_string();
        assert!(err.contains("depth"), "{err}");
    }

    #[test]
    fn lerobot_config_round_trip() {
        let c = Pi0Config::pi0();
        let j = c.to_lerobot_config(&["base_0_rgb"]).unwrap();
        assert_eq!(Pi0Config::from_lerobot_config(&j).unwrap(), c);
        assert!(Pi0Config::tiny()
            .to_lerobot_config(&["base_0_rgb"])
            .is_none());
    }

    #[test]
    fn lerobot_config() {
        let j = serde_json::json!({"type": "pi0", "paligemma_variant": "gemma_2b",
            "action_expert_variant": "gemma_300m", "chunk_size": 10, "image_resolution": [224, 224]});
        let c = Pi0Config::from_lerobot_config(&j).unwrap();
        assert_eq!(c.action_horizon, 10);
        assert_eq!(c.llm.vocab_size, 257_152);
        let bad = serde_json::json!({"type": "pi05"});
        assert!(Pi0Config::from_lerobot_config(&bad).is_err());
    }
}

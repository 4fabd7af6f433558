//! The AtVLA policy: one call from an observation to an action chunk, with the paper's
//! uncertainty gate and attention-guided crop refinement (Method §Uncertainty-Gated Action
//! Prediction and §Attention-Guided Local Refinement; Appendix "Uncertainty-Gated Refinement",
//! "Attention Rollout and Crop Extraction").
//!
//! ```text
//! images → resize-with-pad 224 → vision(+registers) → Π → prefix → prefill (KV cache, once)
//!   → K chunks batched over the cache (attention captured at Q only if the gate can fire)
//!   → U_t (eq. uncertainty) ≤ τ → mean chunk
//!   → else rollout → 16×16 saliency per view → contrastive window → crop from the original image
//!        → vision again (crop registers dropped) → Π + e_b → prefill the crop segment on the cache
//!        → one more chunk (the refined actions)
//! ```
//!
//! Invalid rollouts (Appendix "Invalid Rollout Handling") return the base prediction.

use std::time::Instant;

use candle_core::{DType, Tensor};
use serde::Serialize;

use crate::data::image::{crop_and_resize, resize_with_pad, ImageU8, ResizePad};
use crate::data::tokenizer::PromptTokenizer;
use crate::error::{Error, Result};
use crate::model::Pi0Model;
use crate::model::{gaussian_noise, PrefillOptions, PrefixCache, PrefixInputs, SampleOptions};
use crate::policy::gate::Gate;
use crate::policy::rollout::{
    layer_matrix, rollout_rows, saliency, RolloutConfig, RolloutError, SaliencyMap, TokenLayout,
};
use crate::policy::uncertainty::{mean_chunk, uncertainty, ChunkShape, DEFAULT_TRANSLATIONAL_DIMS};
use crate::policy::window::{select_crop, CropError, WindowConfig};

/// The paper's variants (Tables 1–2) plus calibration.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Mode {
    /// Base π0: one chunk, no gate (the checkpoint decides whether registers exist).
    Pi0,
    /// π0 + Registers: as `Pi0`, but the model must carry register tokens.
    Registers,
    /// π0 + Cropping: refine with a box supplied by the caller (e.g. an external VLM).
    ExternalCrop,
    /// Full AtVLA: K samples, gate, rollout, window search, crop refinement.
    Atvla,
}

#[derive(Debug, Clone)]
pub struct PolicyConfig {
    pub mode: Mode,
    /// `K`, chunks sampled for the gate (default 4).
    pub samples: usize,
    /// `h`, actions executed before the next query (per embodiment; LIBERO replans every 5).
    pub horizon_executed: usize,
    /// When to refine: never, `U_t > τ` (τ calibrated per embodiment), or always.
    pub gate: Gate,
    /// `D_tr`, translational action dims (default the first three).
    pub translational_dims: Vec<usize>,
    pub rollout: RolloutConfig,
    pub window: WindowConfig,
    /// Return the saliency maps in the diagnostics.
    pub return_saliency: bool,
    /// Seed of the sampler noise; each call advances it.
    pub seed: u64,
}

impl Default for PolicyConfig {
    fn default() -> Self {
        Self {
            mode: Mode::Atvla,
            samples: 4,
            horizon_executed: 5,
            gate: Gate::Never,
            translational_dims: DEFAULT_TRANSLATIONAL_DIMS.to_vec(),
            rollout: RolloutConfig::default(),
            window: WindowConfig::default(),
            return_saliency: false,
            seed: 0,
        }
    }
}

/// One observation at native resolution.
#[derive(Debug, Clone)]
pub struct Observation {
    /// One slot per model camera; `None` = missing camera (masked).
    pub images: Vec<Option<ImageU8>>,
    /// Normalised proprioceptive state, unpadded.
    pub state: Vec<f32>,
    pub prompt: String,
    /// Box `[x1, y1, x2, y2]` in the original pixels of `crop_camera` (mode `ExternalCrop`).
    pub external_box: Option<[f64; 4]>,
    pub crop_camera: usize,
}

/// Seconds per phase of one call.
#[derive(Debug, Clone, Default, Serialize)]
pub struct PhaseTimes {
    pub preprocess: f64,
    pub vision: f64,
    pub prefill: f64,
    pub sampling: f64,
    pub rollout: f64,
    pub search: f64,
    pub crop_encode: f64,
    pub crop_prefill: f64,
    pub refine: f64,
    pub total: f64,
}

#[derive(Debug, Clone, Default, Serialize)]
pub struct Diagnostics {
    pub mode: Option<Mode>,
    /// `U_t` (eq. uncertainty), when K ≥ 2 samples were drawn.
    pub uncertainty: Option<f64>,
    pub tau: Option<f64>,
    /// Whether `U_t > τ` (or refinement was forced / an external box was given).
    pub fired: bool,
    /// Whether the returned chunk is the refined one.
    pub refined: bool,
    /// Why refinement was skipped after the gate fired (invalid rollout), if it was.
    pub invalid_reason: Option<String>,
    /// Camera of the crop.
    pub view: Option<usize>,
    /// Crop box in the original observation's pixels.
    pub box_original: Option<[f64; 4]>,
    /// Crop box in the 224 model-input frame of that camera.
    pub box_input: Option<[f64; 4]>,
    /// Normalised box fed to the crop-position MLP.
    pub box_normalized: Option<[f32; 4]>,
    pub window_score: Option<f64>,
    /// The base-path chunk when the refined one is returned (for threshold calibration).
    #[serde(skip)]
    pub base_actions: Option<Vec<f32>>,
    /// Per present camera: (camera, 16×16 map), on request.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub saliency: Option<Vec<(usize, SaliencyMap)>>,
    pub times: PhaseTimes,
}

pub struct PolicyOutput {
    /// `[H, A]` in the model's (normalised, padded) action space.
    pub actions: Vec<f32>,
    pub horizon: usize,
    pub action_dim: usize,
    pub diagnostics: Diagnostics,
}

pub struct AtvlaPolicy {
    pub model: Pi0Model,
    pub tokenizer: Option<PromptTokenizer>,
    pub cfg: PolicyConfig,
    calls: std::sync::atomic::AtomicU64,
}

/// The preprocessed base observation.
struct Prepared {
    inputs: PrefixInputs,
    state: Tensor,
    /// Per camera slot: geometry of its resize-with-pad, when present.
    geoms: Vec<Option<ResizePad>>,
}

impl AtvlaPolicy {
    pub fn new(
        model: Pi0Model,
        tokenizer: Option<PromptTokenizer>,
        cfg: PolicyConfig,
    ) -> Result<Self> {
        if cfg.mode == Mode::Registers && model.cfg.vision.num_registers == 0 {
            return Err(Error::config(
                "mode `registers` needs a checkpoint with register tokens",
            ));
        }
        if cfg.mode == Mode::Atvla && cfg.samples < 2 && cfg.gate.needs_uncertainty() {
            return Err(Error::config("the uncertainty gate needs K ≥ 2 samples"));
        }
        if cfg.horizon_executed == 0 || cfg.horizon_executed > model.cfg.action_horizon {
            return Err(Error::config(format!(
                "h = {} must be in 1..={} (the chunk length)",
                cfg.horizon_executed, model.cfg.action_horizon
            )));
        }
        cfg.gate.validate().map_err(Error::config)?;
        let mut cfg = cfg;
        // Q is numbered on the model's own Euler schedule.
        cfg.rollout.num_steps = model.cfg.num_steps;
        cfg.rollout
            .step_indices()
            .map_err(|e| Error::config(e.to_string()))?;
        if cfg.window.input_size != model.cfg.vision.image_size {
            return Err(Error::config(format!(
                "window search runs on the {} px model input, configured for {}",
                model.cfg.vision.image_size, cfg.window.input_size
            )));
        }
        if let Some(&d) = cfg
            .translational_dims
            .iter()
            .find(|&&d| d >= model.cfg.max_action_dim)
        {
            return Err(Error::config(format!(
                "translational dim {d} is outside the {} action dims",
                model.cfg.max_action_dim
            )));
        }
        if matches!(cfg.mode, Mode::Atvla | Mode::ExternalCrop) && model.crop_pos.is_none() {
            tracing::warn!(
                "the checkpoint has no crop-position MLP: crop tokens carry no box embedding e_b"
            );
        }
        Ok(Self {
            model,
            tokenizer,
            cfg,
            calls: std::sync::atomic::AtomicU64::new(0),
        })
    }

    /// Gives the model back (e.g. to run it under another configuration).
    pub fn into_model(self) -> Pi0Model {
        self.model
    }

    fn prepare(&self, obs: &Observation) -> Result<Prepared> {
        let m = &self.model;
        let s = m.cfg.vision.image_size;
        if obs.images.is_empty() {
            return Err(Error::input("no camera slots"));
        }
        let mut images = Vec::with_capacity(obs.images.len());
        let mut masks = Vec::with_capacity(obs.images.len());
        let mut geoms = Vec::with_capacity(obs.images.len());
        for img in &obs.images {
            match img {
                Some(img) => {
                    let (f, g) = resize_with_pad(img, s, s)
                        .map_err(|e| Error::input(format!("camera image: {e}")))?;
                    images.push(Tensor::from_vec(f.data, (1, 3, s, s), &m.device)?);
                    masks.push(true);
                    geoms.push(Some(g));
                }
                None => {
                    // A missing camera is a −1 image with its mask off (π0 notes §1).
                    images.push(Tensor::full(-1f32, (1, 3, s, s), &m.device)?);
                    masks.push(false);
                    geoms.push(None);
                }
            }
        }
        if !masks.iter().any(|&x| x) {
            return Err(Error::input("every camera is missing"));
        }
        let tok = self
            .tokenizer
            .as_ref()
            .ok_or_else(|| Error::config("the policy has no tokenizer (tokenizer.json)"))?;
        let p = tok.encode(&obs.prompt)?;
        let state = crate::data::batch::pad_state(&obs.state, m.cfg.max_state_dim)?;
        Ok(Prepared {
            inputs: PrefixInputs {
                images,
                image_masks: vec![masks],
                lang_tokens: vec![p.ids],
                lang_masks: vec![p.mask],
            },
            state: Tensor::from_vec(state, (1, m.cfg.max_state_dim), &m.device)?,
            geoms,
        })
    }

    /// Whether attention must be captured during the base pass.
    pub fn gate_can_fire(&self) -> bool {
        self.cfg.mode == Mode::Atvla && self.cfg.gate.can_fire()
    }

    pub fn infer(&self, obs: &Observation) -> Result<PolicyOutput> {
        let t_all = Instant::now();
        let m = &self.model;
        let (hz, a) = (m.cfg.action_horizon, m.cfg.max_action_dim);
        let mut d = Diagnostics {
            mode: Some(self.cfg.mode),
            ..Default::default()
        };
        let t = Instant::now();
        let prep = self.prepare(obs)?;
        d.times.preprocess = t.elapsed().as_secs_f64();

        let t = Instant::now();
        let prefix = m.embed_prefix(&prep.inputs)?;
        d.times.vision = prefix.vision_secs;
        let capture = self.gate_can_fire();
        let cache = m.prefill(
            &prefix,
            PrefillOptions {
                probs: capture,
                hidden: false,
            },
        )?;
        d.times.prefill = t.elapsed().as_secs_f64() - prefix.vision_secs;

        let k = match self.cfg.mode {
            Mode::Atvla => self.cfg.samples.max(1),
            _ => 1,
        };
        let call = self
            .calls
            .fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        let noise = gaussian_noise(&[k, hz, a], self.cfg.seed.wrapping_add(call), &m.device)?;
        let t = Instant::now();
        let steps = if capture {
            self.cfg
                .rollout
                .step_indices()
                .map_err(|e| Error::config(e.to_string()))?
        } else {
            Vec::new()
        };
        let out = m.sample(
            &cache,
            &prep.state,
            &noise,
            k,
            &SampleOptions {
                capture_steps: steps,
                trace: false,
            },
        )?;
        d.times.sampling = t.elapsed().as_secs_f64();
        let chunks = out.actions.flatten_all()?.to_vec1::<f32>()?;
        let base = if k >= 2 {
            let shape = ChunkShape {
                samples: k,
                horizon: hz,
                action_dim: a,
            };
            let u = uncertainty(
                &chunks,
                shape,
                self.cfg.horizon_executed,
                &self.cfg.translational_dims,
            )
            .map_err(|e| Error::internal(format!("uncertainty: {e}")))?;
            d.uncertainty = Some(u);
            mean_chunk(&chunks, shape).map_err(|e| Error::internal(e.to_string()))?
        } else {
            chunks.clone()
        };
        d.tau = self.cfg.gate.tau();
        d.fired = self.cfg.mode == Mode::Atvla && self.cfg.gate.fires(d.uncertainty);

        let selection = match self.cfg.mode {
            Mode::ExternalCrop => {
                let b = obs
                    .external_box
                    .ok_or_else(|| Error::input("mode external-crop needs a box"))?;
                d.fired = true;
                Some(self.external_selection(obs, &prep, b)?)
            }
            Mode::Atvla if d.fired => {
                let t = Instant::now();
                let maps = self.saliency_maps(&cache, &out.probs);
                d.times.rollout = t.elapsed().as_secs_f64();
                match maps {
                    // Non-finite or otherwise unusable attention is an invalid rollout
                    // (Appendix "Invalid Rollout Handling"): keep the base prediction.
                    Err(RolloutFailure::Invalid(reason)) => {
                        d.invalid_reason = Some(reason);
                        None
                    }
                    Err(RolloutFailure::Internal(e)) => return Err(e),
                    Ok(maps) => {
                        let t = Instant::now();
                        // One list of (camera, map, geometry) so indices cannot drift apart.
                        let views: Vec<(usize, SaliencyMap, ResizePad)> = maps
                            .iter()
                            .filter_map(|(c, m)| prep.geoms[*c].map(|g| (*c, m.clone(), g)))
                            .collect();
                        let only_maps: Vec<SaliencyMap> =
                            views.iter().map(|(_, m, _)| m.clone()).collect();
                        let geoms: Vec<ResizePad> = views.iter().map(|(_, _, g)| *g).collect();
                        let sel = select_crop(&only_maps, &geoms, &self.cfg.window);
                        d.times.search = t.elapsed().as_secs_f64();
                        if self.cfg.return_saliency {
                            d.saliency = Some(maps);
                        }
                        match sel {
                            Ok(s) => Some(Selection {
                                camera: views[s.view].0,
                                box_original: s.box_original,
                                box_input: s.box_input,
                                box_normalized: s.box_normalized,
                                score: Some(s.score),
                            }),
                            Err(CropError::Invalid(reason)) => {
                                d.invalid_reason = Some(reason.to_string());
                                None
                            }
                            Err(e) => return Err(Error::internal(format!("window search: {e}"))),
                        }
                    }
                }
            }
            _ => None,
        };

        let actions = match selection {
            None => base,
            Some(sel) => {
                let refined = self.refine(obs, &prep, &cache, &noise, &sel, &mut d)?;
                // Calibration (eq. threshold-selection) compares both paths on one sample.
                d.base_actions = Some(base);
                d.refined = true;
                d.view = Some(sel.camera);
                d.box_original = Some(sel.box_original);
                d.box_input = Some(sel.box_input);
                d.box_normalized = Some(sel.box_normalized);
                d.window_score = sel.score;
                refined
            }
        };
        d.times.total = t_all.elapsed().as_secs_f64();
        Ok(PolicyOutput {
            actions,
            horizon: hz,
            action_dim: a,
            diagnostics: d,
        })
    }

    /// Square per-layer matrices (prefix rows from the prefix pass, suffix rows from the captured
    /// steps averaged over heads and over the K samples) → rollout → per-view saliency.
    fn saliency_maps(
        &self,
        cache: &PrefixCache,
        step_probs: &[(usize, Vec<Tensor>)],
    ) -> std::result::Result<Vec<(usize, SaliencyMap)>, RolloutFailure> {
        let m = &self.model;
        let prefix_probs = cache.probs.as_ref().ok_or_else(|| {
            RolloutFailure::Internal(Error::internal("prefix attention was not captured"))
        })?;
        if step_probs.is_empty() {
            return Err(RolloutFailure::Internal(Error::internal(
                "no denoising step attention was captured",
            )));
        }
        let p = cache.len();
        let sx = 1 + m.cfg.action_horizon;
        let layout = TokenLayout {
            prefix_heads: 1,
            suffix_heads: 1,
            prefix_len: p,
            suffix_len: sx,
        };
        let mut valid = cache.valid[0].clone();
        valid.extend(std::iter::repeat_n(true, sx));
        let mut layers = Vec::with_capacity(prefix_probs.len());
        for (l, pp) in prefix_probs.iter().enumerate() {
            let pre = pp
                .narrow(0, 0, 1)?
                .flatten_all()?
                .to_dtype(DType::F32)?
                .to_vec1::<f32>()?;
            let mut steps = Vec::with_capacity(step_probs.len());
            for (_, per_layer) in step_probs {
                // Mean over the K samples of this cache row ([K, Sx, P + Sx] → [Sx, P + Sx]).
                let s = per_layer[l]
                    .mean(0)?
                    .flatten_all()?
                    .to_dtype(DType::F32)?
                    .to_vec1::<f32>()?;
                steps.push(s);
            }
            let refs: Vec<&[f32]> = steps.iter().map(|v| v.as_slice()).collect();
            layers.push(layer_matrix(&layout, &pre, &refs, &valid).map_err(RolloutFailure::from)?);
        }
        let h = self.cfg.horizon_executed;
        // Suffix = [state, a_1 … a_H]: the first h action tokens follow the state token.
        let rows: Vec<usize> = (0..h).map(|j| p + 1 + j).collect();
        let rr = rollout_rows(&layers, &rows).map_err(RolloutFailure::from)?;
        let cams: Vec<usize> = cache.layout.views.iter().map(|(c, _)| *c).collect();
        let cols: Vec<std::ops::Range<usize>> = cams
            .iter()
            .filter_map(|&c| cache.layout.patch_range(c))
            .collect();
        let grid = m.cfg.vision.grid();
        let maps = saliency(&rr, &rows, &cols, grid).map_err(RolloutFailure::from)?;
        Ok(cams.into_iter().zip(maps).collect())
    }

    fn external_selection(
        &self,
        obs: &Observation,
        prep: &Prepared,
        b: [f64; 4],
    ) -> Result<Selection> {
        let cam = obs.crop_camera;
        let img = obs
            .images
            .get(cam)
            .and_then(|i| i.as_ref())
            .ok_or_else(|| Error::input(format!("crop camera {cam} is missing")))?;
        let (w, h) = (img.w as f64, img.h as f64);
        let ok = b.iter().all(|v| v.is_finite())
            && b[0] >= 0.0
            && b[1] >= 0.0
            && b[2] <= w
            && b[3] <= h
            && b[2] > b[0]
            && b[3] > b[1];
        if !ok {
            return Err(Error::input(format!(
                "external box {b:?} is not inside the {w}x{h} image of camera {cam}"
            )));
        }
        let geom = prep.geoms[cam]
            .as_ref()
            .ok_or_else(|| Error::input(format!("crop camera {cam} is missing")))?;
        Ok(Selection {
            camera: cam,
            box_original: b,
            box_input: geom.box_to_input(b),
            box_normalized: [
                (b[0] / w) as f32,
                (b[1] / h) as f32,
                (b[2] / w) as f32,
                (b[3] / h) as f32,
            ],
            score: None,
        })
    }

    /// Eq. aug-prefix: crop from the original image, encode at 224, prefill only the crop
    /// segment onto the cached base prefix, and draw one chunk (not K) with the first sample's noise.
    fn refine(
        &self,
        obs: &Observation,
        _prep: &Prepared,
        cache: &PrefixCache,
        noise: &Tensor,
        sel: &Selection,
        d: &mut Diagnostics,
    ) -> Result<Vec<f32>> {
        let m = &self.model;
        let s = m.cfg.vision.image_size;
        let img = obs
            .images
            .get(sel.camera)
            .and_then(|i| i.as_ref())
            .ok_or_else(|| Error::input("crop camera is missing"))?;
        let t = Instant::now();
        let crop = crop_and_resize(img, sel.box_original, s)?;
        let crop = Tensor::from_vec(crop.data, (1, 3, s, s), &m.device)?;
        let embs = m.embed_crop(&crop, sel.box_normalized)?;
        d.times.crop_encode = t.elapsed().as_secs_f64();
        let t = Instant::now();
        let n = embs.dim(1)?;
        let ext = m.extend_cache(cache, &embs, &[vec![true; n]], sel.camera)?;
        d.times.crop_prefill = t.elapsed().as_secs_f64();
        let t = Instant::now();
        let state = Tensor::from_vec(
            crate::data::batch::pad_state(&obs.state, m.cfg.max_state_dim)?,
            (1, m.cfg.max_state_dim),
            &m.device,
        )?;
        let out = m.sample(
            &ext,
            &state,
            &noise.narrow(0, 0, 1)?,
            1,
            &SampleOptions::default(),
        )?;
        d.times.refine = t.elapsed().as_secs_f64();
        Ok(out.actions.flatten_all()?.to_vec1::<f32>()?)
    }
}

/// Why no saliency maps came out of the rollout.
enum RolloutFailure {
    /// Attention that the paper's rules call an invalid rollout (non-finite, negative): fall back.
    Invalid(String),
    /// A bug or a misconfiguration: report it.
    Internal(Error),
}

impl From<candle_core::Error> for RolloutFailure {
    fn from(e: candle_core::Error) -> Self {
        RolloutFailure::Internal(e.into())
    }
}

impl From<RolloutError> for RolloutFailure {
    fn from(e: RolloutError) -> Self {
        match e {
            RolloutError::BadProbability { .. } => RolloutFailure::Invalid(e.to_string()),
            other => RolloutFailure::Internal(Error::internal(format!("rollout: {other}"))),
        }
    }
}

struct Selection {
    camera: usize,
    box_original: [f64; 4],
    box_input: [f64; 4],
    box_normalized: [f32; 4],
    score: Option<f64>,
}

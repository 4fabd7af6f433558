//! Stage "locate": where the refinement crops (§"Attention-Guided Local Refinement"; Appendix
//! "Attention Rollout and Crop Extraction"). Glue between the model's captured attention and the
//! pure algorithms: square layer matrices → rollout ([`crate::policy::rollout`]) → per-view
//! saliency → contrastive window ([`crate::policy::window`]); or the caller's box in mode
//! `external-crop`.
//!
//! An invalid rollout (Appendix "Invalid Rollout Handling") is a value of this stage, not an
//! error: the policy then executes the base prediction.

use candle_core::{DType, Tensor};

use crate::data::image::{PixelBox, ResizePad};
use crate::error::{Error, Result};
use crate::model::PrefixCache;
use crate::policy::atvla::AtvlaPolicy;
use crate::policy::diagnostics::{Phase, PhaseTimer};
use crate::policy::invalid::InvalidRollout;
use crate::policy::observation::{camera, ExternalCrop, Observation, Prepared};
use crate::policy::rollout::{
    action_rows, layer_matrix, rollout_rows, saliency, LayerMatrix, RolloutError, SaliencyMap,
    TokenLayout,
};
use crate::policy::window::{select_crop, CropError};

/// Tokens before the actions in pi0's suffix `[state, a_1 … a_H]` (openpi `embed_suffix`).
pub const STATE_TOKENS: usize = 1;

/// The crop chosen for refinement (on the wire as `view`, `box_original`, `box_input`,
/// `box_normalized`, `window_score`).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct Selection {
    #[serde(rename = "view")]
    pub camera: usize,
    /// In the original observation's pixels: what is cropped.
    pub box_original: PixelBox,
    /// In the 224 model-input frame of `camera`.
    pub box_input: PixelBox,
    /// `b` of the crop-position MLP (eq. `eq:aug-prefix`).
    pub box_normalized: [f32; 4],
    /// Window score (eq. `eq:crop-window-app`); `None` for an external box.
    #[serde(rename = "window_score")]
    pub score: Option<f64>,
}

/// What stage "locate" found.
pub(crate) struct Located {
    /// The crop, or the rule of Appendix "Invalid Rollout Handling" that ruled it out.
    pub crop: std::result::Result<Selection, InvalidRollout>,
    /// Per present camera, its saliency map (when requested and the rollout was valid).
    pub saliency: Option<Vec<(usize, SaliencyMap)>>,
}

/// A stage failure: an invalid rollout (a fallback) or a bug / misconfiguration.
enum Failure {
    Invalid(InvalidRollout),
    Internal(Error),
}

impl From<RolloutError> for Failure {
    fn from(e: RolloutError) -> Self {
        match e {
            RolloutError::Invalid(r) => Failure::Invalid(r),
            other => Failure::Internal(Error::internal(format!("rollout: {other}"))),
        }
    }
}

impl From<CropError> for Failure {
    fn from(e: CropError) -> Self {
        match e {
            CropError::Invalid(r) => Failure::Invalid(r),
            other => Failure::Internal(Error::internal(format!("window search: {other}"))),
        }
    }
}

impl From<Error> for Failure {
    fn from(e: Error) -> Self {
        Failure::Internal(e)
    }
}

impl From<candle_core::Error> for Failure {
    fn from(e: candle_core::Error) -> Self {
        Failure::Internal(e.into())
    }
}

/// Keeps an invalid rollout as the value it is and propagates real errors.
fn triage<T>(r: std::result::Result<T, Failure>) -> Result<std::result::Result<T, InvalidRollout>> {
    match r {
        Ok(v) => Ok(Ok(v)),
        Err(Failure::Invalid(reason)) => Ok(Err(reason)),
        Err(Failure::Internal(e)) => Err(e),
    }
}

impl AtvlaPolicy {
    /// Rollout → saliency → window, from the attention captured by the base pass.
    pub(crate) fn locate_by_attention(
        &self,
        cache: &PrefixCache,
        step_probs: &[(usize, Vec<Tensor>)],
        geoms: &[Option<ResizePad>],
        timer: &mut PhaseTimer,
    ) -> Result<Located> {
        let maps = timer.time(Phase::Rollout, || self.saliency_maps(cache, step_probs));
        let maps = match triage(maps)? {
            Ok(maps) => maps,
            Err(reason) => {
                return Ok(Located {
                    crop: Err(reason),
                    saliency: None,
                })
            }
        };
        let crop = timer.time(Phase::Search, || self.search_window(&maps, geoms));
        Ok(Located {
            crop: triage(crop)?,
            saliency: self.cfg.return_saliency.then_some(maps),
        })
    }

    /// Square per-layer matrices (prefix rows from the prefix pass, suffix rows from the captured
    /// steps averaged over heads and over the K samples) → rollout rows of the first `h` action
    /// tokens → one saliency map per present camera.
    fn saliency_maps(
        &self,
        cache: &PrefixCache,
        step_probs: &[(usize, Vec<Tensor>)],
    ) -> std::result::Result<Vec<(usize, SaliencyMap)>, Failure> {
        let p = cache.len();
        let layers = self.layer_matrices(cache, step_probs)?;
        let rows: Vec<usize> = action_rows(p, STATE_TOKENS, self.cfg.horizon_executed).collect();
        let rr = rollout_rows(&layers, &rows)?;
        let cams: Vec<usize> = cache.layout.views.iter().map(|&(c, _)| c).collect();
        let cols = cams
            .iter()
            .map(|&c| {
                cache.layout.patch_range(c).ok_or_else(|| {
                    Error::internal(format!("camera {c} has no patch range in the prefix"))
                })
            })
            .collect::<Result<Vec<_>>>()?;
        let maps = saliency(&rr, &rows, &cols, self.model.cfg.vision.grid())?;
        Ok(cams.into_iter().zip(maps).collect())
    }

    /// `M̃_l` of eq. `eq:rollout-layer-app` for every layer, from the cache's head-mean prefix
    /// attention and the captured steps' suffix attention.
    fn layer_matrices(
        &self,
        cache: &PrefixCache,
        step_probs: &[(usize, Vec<Tensor>)],
    ) -> std::result::Result<Vec<LayerMatrix>, Failure> {
        let prefix_probs = cache
            .probs
            .as_ref()
            .ok_or_else(|| Error::internal("prefix attention was not captured"))?;
        if step_probs.is_empty() {
            return Err(Error::internal("no denoising step attention was captured").into());
        }
        let p = cache.len();
        let sx = STATE_TOKENS + self.model.cfg.action_horizon;
        // Both buffers are already head means (the model averages on the device).
        let layout = TokenLayout::new(1, p, sx);
        let mut valid = cache.valid[0].clone();
        valid.extend(std::iter::repeat_n(true, sx));
        let host = |t: &Tensor| t.flatten_all()?.to_dtype(DType::F32)?.to_vec1::<f32>();
        let mut layers = Vec::with_capacity(prefix_probs.len());
        for (l, pp) in prefix_probs.iter().enumerate() {
            let pre = host(&pp.narrow(0, 0, 1)?)?;
            // Mean over the K samples of this cache row ([K, Sx, P + Sx] → [Sx, P + Sx]).
            let steps = step_probs
                .iter()
                .map(|(step, per_layer)| {
                    let t = per_layer.get(l).ok_or_else(|| {
                        Error::internal(format!("step {step} has no attention for layer {l}"))
                    })?;
                    Ok(host(&t.mean(0)?)?)
                })
                .collect::<std::result::Result<Vec<_>, Failure>>()?;
            let refs: Vec<&[f32]> = steps.iter().map(Vec::as_slice).collect();
            layers.push(layer_matrix(&layout, &pre, &refs, &valid)?);
        }
        Ok(layers)
    }

    /// The contrastive window over all present cameras, as a [`Selection`] of a camera.
    fn search_window(
        &self,
        maps: &[(usize, SaliencyMap)],
        geoms: &[Option<ResizePad>],
    ) -> std::result::Result<Selection, Failure> {
        let view_geoms = maps
            .iter()
            .map(|&(c, _)| {
                geoms.get(c).copied().flatten().ok_or_else(|| {
                    Error::internal(format!("camera {c} has a saliency map but no image"))
                })
            })
            .collect::<Result<Vec<ResizePad>>>()?;
        let view_maps: Vec<SaliencyMap> = maps.iter().map(|(_, m)| m.clone()).collect();
        let s = select_crop(&view_maps, &view_geoms, &self.cfg.window)?;
        Ok(Selection {
            camera: maps[s.view].0,
            box_original: s.box_original,
            box_input: s.box_input,
            box_normalized: s.box_normalized,
            score: Some(s.score),
        })
    }

    /// Mode `external-crop`: the caller's box, which must lie inside the crop camera's image.
    pub(crate) fn external_selection(
        &self,
        obs: &Observation,
        prep: &Prepared,
    ) -> Result<Selection> {
        let ExternalCrop {
            camera: cam,
            bbox: b,
        } = obs
            .crop
            .ok_or_else(|| Error::input("mode external-crop needs a box (Observation::crop)"))?;
        let img = camera(obs, cam)?;
        if !(b.is_finite() && b.is_proper() && PixelBox::image(img.width, img.height).contains(&b))
        {
            return Err(Error::input(format!(
                "external box {b} is not a non-empty box inside the {}x{} (WxH) image of camera {cam}",
                img.width, img.height
            )));
        }
        let geom = prep.geoms[cam]
            .as_ref()
            .ok_or_else(|| Error::internal(format!("camera {cam} has an image but no geometry")))?;
        Ok(Selection {
            camera: cam,
            box_original: b,
            box_input: b.to_input(geom),
            box_normalized: b.normalized(img.width, img.height),
            score: None,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::image::RgbImage;
    use crate::data::tokenizer::{PromptStyle, PromptTokenizer};
    use crate::model::{gaussian_noise, Pi0Model, PrefillOptions, SampleOptions};
    use crate::policy::atvla::PolicyConfig;
    use crate::policy::gate::Gate;
    use crate::policy::invalid::AttentionPass;
    use crate::policy::observation::prepare;
    use crate::Pi0Config;
    use candle_core::{DType, Device};

    #[test]
    fn invalid_rollouts_are_values_and_caller_errors_are_internal() {
        let too_small = InvalidRollout::TooSmall {
            view: 0,
            side: 30.0,
            min_side: 56.0,
        };
        let r = triage::<()>(Err(CropError::Invalid(too_small.clone()).into()));
        assert_eq!(r.unwrap(), Err(too_small));
        let r = triage::<()>(Err(RolloutError::Invalid(
            InvalidRollout::NoFiniteCandidate,
        )
        .into()));
        assert_eq!(r.unwrap(), Err(InvalidRollout::NoFiniteCandidate));
        match triage::<()>(Err(RolloutError::NoLayers.into())) {
            Err(Error::Internal(m)) => assert!(m.contains("rollout: no layers"), "{m}"),
            other => panic!("{other:?}"),
        }
        match triage::<()>(Err(CropError::NoViews.into())) {
            Err(Error::Internal(m)) => assert!(m.contains("window search: no views"), "{m}"),
            other => panic!("{other:?}"),
        }
    }

    /// Attention that breaks the rules reaches the policy as the typed reason, whichever pass it
    /// came from; the same tensors without the poison give a crop.
    #[test]
    fn non_finite_or_negative_attention_is_an_invalid_rollout() {
        let cfg = Pi0Config::preset("tiny-atvla").unwrap();
        let dev = Device::Cpu;
        let model = Pi0Model::random(&cfg, 11, DType::F32, &dev).unwrap().0;
        let tok = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("tests/fixtures/tokenizer/tokenizer.json");
        let tok = PromptTokenizer::from_file(&tok, cfg.max_token_len, PromptStyle::OpenPi).unwrap();
        let pol = AtvlaPolicy::new(
            model,
            Some(tok),
            PolicyConfig {
                gate: Gate::Always,
                ..Default::default()
            },
        )
        .unwrap();
        let pixels = (0..240 * 320 * 3).map(|i| (i * 37 % 251) as u8).collect();
        let obs = Observation {
            images: vec![Some(RgbImage::new(240, 320, pixels).unwrap()), None, None],
            state: vec![0.1; 8],
            prompt: "open the drawer".into(),
            crop: None,
        };
        let m = &pol.model;
        let prep = prepare(m, pol.tokenizer.as_ref(), &obs).unwrap();
        let prefix = m.embed_prefix(&prep.inputs).unwrap();
        let probs = PrefillOptions {
            probs: true,
            hidden: false,
        };
        let mut cache = m.prefill(&prefix, probs).unwrap();
        let noise = gaussian_noise(&[2, cfg.action_horizon, cfg.max_action_dim], 1, &dev).unwrap();
        let opts = SampleOptions {
            capture_steps: pol.cfg.rollout.step_indices().unwrap(),
            trace: false,
        };
        let mut steps = m
            .sample(&cache, &prep.state, &noise, 2, &opts)
            .unwrap()
            .probs;
        let mut timer = PhaseTimer::start();
        let mut locate = |cache: &PrefixCache, steps: &[(usize, Vec<Tensor>)]| {
            pol.locate_by_attention(cache, steps, &prep.geoms, &mut timer)
                .unwrap()
                .crop
        };
        let sel = locate(&cache, &steps).expect("clean attention gives a crop");
        assert_eq!(sel.camera, 0);

        let clean = steps[1].1[0].clone();
        steps[1].1[0] = (clean.ones_like().unwrap() * f64::NAN).unwrap();
        assert!(matches!(
            locate(&cache, &steps),
            Err(InvalidRollout::NonFiniteAttention {
                pass: AttentionPass::Suffix,
                ..
            })
        ));
        steps[1].1[0] = clean;
        let layers = cache.probs.as_mut().unwrap();
        layers[1] = (layers[1].ones_like().unwrap() * -0.5).unwrap();
        assert!(matches!(
            locate(&cache, &steps),
            Err(InvalidRollout::NegativeAttention {
                pass: AttentionPass::Prefix,
                value: -0.5,
                ..
            })
        ));
    }
}

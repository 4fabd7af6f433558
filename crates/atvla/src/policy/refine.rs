//! Stage "refine" (eq. `eq:aug-prefix`): crop the selected region from the ORIGINAL observation
//! image (not the 224 model input, so detail that resize-with-pad averages away survives), resize
//! it to 224, encode it with the box embedding `e_b`, prefill only the crop segment onto the cached
//! base prefix, and draw one chunk with the first sample's noise (the paper's), or `K_r` chunks
//! with the first `K_r` noise rows and execute their mean (`PolicyConfig::refine_samples`).

use candle_core::Tensor;

use crate::data::image::{crop_and_resize, ImageF32};
use crate::error::Result;
use crate::model::{PrefixCache, SampleOptions};
use crate::policy::atvla::{mean_of, AtvlaPolicy};
use crate::policy::diagnostics::{Phase, PhaseTimer};
use crate::policy::locate::Selection;
use crate::policy::observation::{camera, Observation, Prepared};
use crate::policy::uncertainty::ChunkShape;

/// The refined prediction.
pub(crate) struct Refined {
    /// `[H, A]`, the chunk of the crop-extended cache (the mean of `K_r`).
    pub actions: Vec<f32>,
    /// The crop as it entered the vision tower, when `PolicyConfig::return_crop` asks for it.
    pub crop: Option<ImageF32>,
}

impl AtvlaPolicy {
    pub(crate) fn refine(
        &self,
        obs: &Observation,
        prep: &Prepared,
        cache: &PrefixCache,
        noise: &Tensor,
        sel: &Selection,
        timer: &mut PhaseTimer,
    ) -> Result<Refined> {
        let m = &self.model;
        let s = m.cfg.vision.image_size;
        let img = camera(obs, sel.camera)?;
        let (embs, crop) = timer.time(Phase::CropEncode, || -> Result<_> {
            let crop = crop_and_resize(img, sel.box_original, s)?;
            let kept = self.cfg.return_crop.then(|| crop.clone());
            let pixels = Tensor::from_vec(crop.data, (1, 3, s, s), &m.device)?;
            Ok((m.embed_crop(&pixels, sel.box_normalized)?, kept))
        })?;
        let ext = timer.time(Phase::CropPrefill, || -> Result<_> {
            let n = embs.dim(1)?;
            m.extend_cache(cache, &embs, &[vec![true; n]], sel.camera)
        })?;
        let actions = timer.time(Phase::Refine, || -> Result<_> {
            let r = self.cfg.refine_samples;
            let rows = noise.narrow(0, 0, r)?;
            let out = m.sample(&ext, &prep.state, &rows, r, &SampleOptions::default())?;
            let chunks = out.actions.flatten_all()?.to_vec1::<f32>()?;
            if r == 1 {
                return Ok(chunks);
            }
            let (_, horizon, action_dim) = noise.dims3()?;
            let shape = ChunkShape {
                samples: r,
                horizon,
                action_dim,
            };
            mean_of(&chunks, shape)
        })?;
        Ok(Refined { actions, crop })
    }
}

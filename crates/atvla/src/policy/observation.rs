//! The policy's input and its first stage, "prepare": every camera resized with padding to the
//! model input (the geometry kept for mapping boxes back), the prompt tokenised, the state padded.
//! The original images stay in the [`Observation`]; the crop of the refinement reads them at full
//! resolution.

use candle_core::Tensor;

use crate::data::image::{resize_with_pad, ResizePad, RgbImage};
use crate::data::tokenizer::PromptTokenizer;
use crate::error::{Error, Result};
use crate::model::{Pi0Model, PrefixInputs};

pub use atvla_types::{ExternalCrop, Observation};

/// The original image of camera `cam`, or an input error naming the camera.
pub(crate) fn camera(obs: &Observation, cam: usize) -> Result<&RgbImage> {
    obs.camera(cam).ok_or_else(|| {
        Error::input(format!(
            "camera {cam} is missing (the observation has {} camera slots)",
            obs.images.len()
        ))
    })
}

/// The preprocessed base observation.
pub(crate) struct Prepared {
    pub inputs: PrefixInputs,
    /// `[1, max_state_dim]`, zero-padded.
    pub state: Tensor,
    /// Per camera slot: geometry of its resize-with-pad, when present.
    pub geoms: Vec<Option<ResizePad>>,
}

/// Stage "prepare" (LeRobot pi0 `_preprocess_images`, `prepare_state`, `prepare_language`).
pub(crate) fn prepare(
    model: &Pi0Model,
    tokenizer: Option<&PromptTokenizer>,
    obs: &Observation,
) -> Result<Prepared> {
    let s = model.cfg.vision.image_size;
    let dev = &model.device;
    if obs.images.is_empty() {
        return Err(Error::input("the observation has no camera slots"));
    }
    if obs.images.iter().all(Option::is_none) {
        return Err(Error::input(format!(
            "every camera is missing (all {} camera slots are empty)",
            obs.images.len()
        )));
    }
    let mut images = Vec::with_capacity(obs.images.len());
    let mut masks = Vec::with_capacity(obs.images.len());
    let mut geoms = Vec::with_capacity(obs.images.len());
    for (cam, img) in obs.images.iter().enumerate() {
        match img {
            Some(img) => {
                let (f, g) = resize_with_pad(img, s, s)
                    .map_err(|e| Error::input(format!("camera {cam}: {e}")))?;
                images.push(Tensor::from_vec(f.data, (1, 3, s, s), dev)?);
                masks.push(true);
                geoms.push(Some(g));
            }
            None => {
                // A missing camera is a −1 image with its mask off (LeRobot pi0
                // `prepare_images`: `torch.ones_like(img) * -1`, mask zeros).
                images.push(Tensor::full(-1f32, (1, 3, s, s), dev)?);
                masks.push(false);
                geoms.push(None);
            }
        }
    }
    let tok =
        tokenizer.ok_or_else(|| Error::config("the policy has no tokenizer (tokenizer.json)"))?;
    let p = tok.encode(&obs.prompt)?;
    let state = crate::data::batch::pad_state(&obs.state, model.cfg.max_state_dim)?;
    Ok(Prepared {
        inputs: PrefixInputs {
            images,
            image_masks: vec![masks],
            lang_tokens: vec![p.ids],
            lang_masks: vec![p.mask],
        },
        state: Tensor::from_vec(state, (1, model.cfg.max_state_dim), dev)?,
        geoms,
    })
}

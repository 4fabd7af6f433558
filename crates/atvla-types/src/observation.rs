//! What a policy receives for one call and what it answers, in model space: the server's
//! adapter builds an [`Observation`] from a request (after the embodiment's normalisation), the
//! simulator's closed loop and offline evaluation build it from their frames, and every one of
//! them reads the same [`ActionReply`].

use crate::{PixelBox, RgbImage};

/// One observation at native resolution.
#[derive(Debug, Clone, PartialEq)]
pub struct Observation {
    /// One entry per model camera slot, in the model's order (π0: base, left wrist, right wrist);
    /// `None` is a missing camera (fed as zeros with its image mask off).
    pub images: Vec<Option<RgbImage>>,
    /// The normalised state, *not* padded to the model's state width (the model pads).
    pub state: Vec<f32>,
    /// The task prompt.
    pub prompt: String,
    /// A crop the caller chose: the box of every call in mode `external-crop`; in mode `atvla`
    /// it replaces the rollout's window on the calls the gate fires (the gate decides when, the
    /// caller where). The openpi protocol carries none.
    pub crop: Option<ExternalCrop>,
}

impl Observation {
    /// The original image of camera `cam`, if the observation has it.
    pub fn camera(&self, cam: usize) -> Option<&RgbImage> {
        self.images.get(cam).and_then(Option::as_ref)
    }
}

/// A box in the original pixels of one camera.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ExternalCrop {
    /// The camera slot the box is in.
    pub camera: usize,
    pub bbox: PixelBox,
}

/// A policy's answer: a normalised model-space action chunk, row-major `[horizon, action_dim]`
/// (`action_dim` may be the model's padded width, 32 for π0; the embodiment keeps its leading
/// dimensions), and what the policy reports about the call (`D`: the policy's typed diagnostics,
/// or the JSON map the server puts on the wire).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct ActionReply<D> {
    pub actions: Vec<f32>,
    /// Rows of `actions`.
    pub horizon: usize,
    /// Columns of `actions`.
    pub action_dim: usize,
    pub diagnostics: D,
}

//! The crop segment of eq. aug-prefix: `Π(P^c) + 1·e_bᵀ`, the projected patch tokens of the
//! re-encoded crop plus the crop-position embedding `e_b = MLP(x1/W, y1/H, x2/W, y2/H)`
//! (Appendix "Contrastive Window Search").

use candle_core::{DType, Tensor};

use crate::error::{Error, Result};
use crate::model::params::Params;
use crate::model::prefix::PrefixEncoder;
use crate::nn::remat::Recomputation;
use crate::nn::{act, Kernels, Linear};

/// Where AtVLA's crop-position MLP sits in the checkpoint (top level, like π0's projections);
/// `Pi0Model::from_dir` reads its hidden width from `fc1.weight`.
pub const CROP_POS_MLP: &str = "crop_pos_mlp";

/// `e_b = MLP(box)`, `4 → hidden → d_LLM` with tanh-GELU.
pub struct CropPositionMlp {
    pub fc1: Linear,
    pub fc2: Linear,
}

impl CropPositionMlp {
    /// Reads `fc1`, `fc2` under `p` (f32).
    pub fn load(p: &Params, hidden: usize, width: usize) -> Result<Self> {
        Ok(Self {
            fc1: p.pp("fc1").linear(hidden, 4, DType::F32)?,
            fc2: p.pp("fc2").linear(width, hidden, DType::F32)?,
        })
    }

    /// `[B, 4]` normalised boxes → `e_b`, `[B, d_LLM]`.
    pub fn forward(&self, boxes: &Tensor) -> Result<Tensor> {
        Ok(self
            .fc2
            .forward(&act::gelu_tanh(&self.fc1.forward(boxes)?)?)?)
    }
}

/// Eq. aug-prefix's crop tokens for a `[1, 3, S, S]` crop image: `Π(P^c) (+ 1·e_bᵀ)`, in `dtype`.
/// The crop's register outputs are dropped (the base registers already hold global context);
/// without an MLP (a plain π0 checkpoint) no position term is added.
pub fn embed_crop(
    encoder: &PrefixEncoder,
    mlp: Option<&CropPositionMlp>,
    crop: &Tensor,
    box_normalized: [f32; 4],
    dtype: DType,
    kernels: Kernels,
) -> Result<Tensor> {
    embed_crops(encoder, mlp, crop, &[box_normalized], dtype, kernels, None)
}

/// [`embed_crop`] for a batch: `[B, 3, S, S]` crops with one normalised box each, giving
/// `[B, N_c, D]`. Training passes the differentiable kernels (and SigLIP's recomputation).
pub fn embed_crops(
    encoder: &PrefixEncoder,
    mlp: Option<&CropPositionMlp>,
    crops: &Tensor,
    boxes_normalized: &[[f32; 4]],
    dtype: DType,
    kernels: Kernels,
    remat: Option<&Recomputation>,
) -> Result<Tensor> {
    let b = crops.dim(0)?;
    if boxes_normalized.len() != b {
        return Err(Error::input(format!(
            "{} crop boxes for {b} crop images",
            boxes_normalized.len()
        )));
    }
    if let Some(bad) = boxes_normalized
        .iter()
        .find(|bx| bx.iter().any(|v| !v.is_finite()))
    {
        return Err(Error::input(format!(
            "crop box {bad:?} has a non-finite coordinate"
        )));
    }
    let out = encoder.vision.forward_with(crops, kernels, remat)?;
    let nr = encoder.vision.cfg.num_registers;
    let np = encoder.vision.cfg.num_patches();
    let patches = out.tokens.narrow(1, nr, np)?;
    let mut toks = encoder.projector.forward(&patches)?;
    if let Some(mlp) = mlp {
        let flat: Vec<f32> = boxes_normalized.iter().flatten().copied().collect();
        let bx = Tensor::from_vec(flat, (b, 4), crops.device())?;
        toks = toks.broadcast_add(&mlp.forward(&bx)?.unsqueeze(1)?)?;
    }
    Ok(toks.to_dtype(dtype)?)
}

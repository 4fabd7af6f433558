//! The prefix encoder: vision tower with registers, projector `Π` and text embedding, giving
//! the base prefix `C_t^b` of eq. base-prefix (openpi `Pi0.embed_prefix` in
//! `src/openpi/models/pi0.py`; LeRobot `PI0Pytorch.embed_prefix`).

use candle_core::{DType, Tensor};

use crate::config::Pi0Config;
use crate::error::{Error, Result};
use crate::model::params::Params;
use crate::model::vision::VisionTower;
use crate::nn::gemm::input_dtype;
use crate::nn::{Kernels, Linear};

/// The token embedder under PaliGemma's `model` node (the checkpoint may store it only as the
/// tied `lm_head`; see `checkpoint::Weights`).
pub const EMBED_TOKENS: &str = "language_model.embed_tokens";
/// The SigLIP tower under PaliGemma's `model` node.
pub const VISION_TOWER: &str = "vision_tower.vision_model";

/// Observation-side model inputs, already preprocessed (see `data`).
#[derive(Debug, Clone)]
pub struct PrefixInputs {
    /// One `[B, 3, S, S]` f32 tensor in `[-1, 1]` per camera view.
    pub images: Vec<Tensor>,
    /// `[B][views]`: false for a missing camera.
    pub image_masks: Vec<Vec<bool>>,
    /// `[B][L]` token ids.
    pub lang_tokens: Vec<Vec<u32>>,
    /// `[B][L]`: false for padding.
    pub lang_masks: Vec<Vec<bool>>,
}

/// Where each piece of the prefix sits (token offsets along the sequence).
#[derive(Debug, Clone, PartialEq)]
pub struct PrefixLayout {
    /// Per camera present in the sequence: (camera index, start offset).
    pub views: Vec<(usize, usize)>,
    /// `N_r` register tokens at the start of each view, then `patches` patch tokens.
    pub registers: usize,
    pub patches: usize,
    pub text_start: usize,
    pub text_len: usize,
    /// Crop segments appended after the base prefix (paper eq. aug-prefix): (camera, start, len).
    pub crops: Vec<(usize, usize, usize)>,
}

impl PrefixLayout {
    /// Token range of camera `cam`'s patch tokens (registers excluded), if present.
    pub fn patch_range(&self, cam: usize) -> Option<std::ops::Range<usize>> {
        self.views
            .iter()
            .find(|(c, _)| *c == cam)
            .map(|&(_, s)| s + self.registers..s + self.registers + self.patches)
    }
    pub fn len(&self) -> usize {
        self.crops
            .last()
            .map(|&(_, s, l)| s + l)
            .unwrap_or(self.text_start + self.text_len)
    }
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// The embedded base prefix `C_t^b` (eq. base-prefix) before the backbone.
pub struct Prefix {
    /// `[B, S, D]`
    pub embs: Tensor,
    /// `[B][S]`
    pub valid: Vec<Vec<bool>>,
    /// `[S]` autoregressive flags: 0 over the base prefix; a crop segment opens its own block
    /// (1 on its first token, see [`Prefix::with_crop_segment`]).
    pub ar: Vec<u8>,
    pub layout: PrefixLayout,
    /// Per present view, the vision tower output `[B, N_r + N_b, d_v]` (post-LN).
    pub vision_features: Vec<Tensor>,
    /// Per present view, the residual stream before the tower's final LayerNorm.
    pub vision_pre_norm: Vec<Tensor>,
    /// Seconds spent in the vision tower + projector.
    pub vision_secs: f64,
    /// The kernels that embedded it: the loss needs `Differentiable` (fused ones return no
    /// gradient to the vision tower, registers or projector).
    pub kernels: Kernels,
}
impl Prefix {
    /// `C_t^+` of eq. aug-prefix: the crop segment `tokens` (`[B, N_c, D]`) appended after the
    /// base prefix as its own attention block, exactly as [`crate::model::Pi0Model::extend_cache`]
    /// appends it at inference (the crop sees the prefix and itself, the prefix never sees the
    /// crop, positions continue after the prefix's valid tokens). Rows with `present[b] = false`
    /// get invalid crop tokens: no query attends to them and positions skip them, so such a row
    /// is the base-only path (crop dropout, an invalid rollout).
    pub fn with_crop_segment(
        mut self,
        tokens: &Tensor,
        present: &[bool],
        camera: usize,
    ) -> Result<Self> {
        let (b, nc, d) = tokens.dims3()?;
        let (pb, _, pd) = self.embs.dims3()?;
        if b != pb || d != pd || present.len() != b {
            return Err(Error::input(format!(
                "crop segment {:?} with {} presence flags does not fit the prefix {:?}",
                tokens.dims(),
                present.len(),
                self.embs.dims()
            )));
        }
        let start = self.embs.dim(1)?;
        self.embs = Tensor::cat(&[&self.embs, &tokens.to_dtype(self.embs.dtype())?], 1)?;
        for (v, &p) in self.valid.iter_mut().zip(present) {
            v.extend(std::iter::repeat_n(p, nc));
        }
        self.ar.push(1);
        self.ar.extend(std::iter::repeat_n(0, nc.saturating_sub(1)));
        self.layout.crops.push((camera, start, nc));
        Ok(self)
    }
}

/// Vision tower `E_vis` (with registers), projector `Π` and the Gemma token embedder.
pub struct PrefixEncoder {
    pub vision: VisionTower,
    /// `Π`: `d_v → d_LLM` (PaliGemma's `multi_modal_projector.linear`).
    pub projector: Linear,
    /// `[vocab, d_LLM]` in the backbone's dtype (tied to PaliGemma's `lm_head`).
    pub embed: Tensor,
    width: usize,
    vocab_size: usize,
}

impl PrefixEncoder {
    /// Reads `vision_tower.vision_model`, `multi_modal_projector.linear` and
    /// `language_model.embed_tokens` under PaliGemma's `model` node `p`.
    pub fn load(p: &Params, cfg: &Pi0Config, dtype: DType) -> Result<Self> {
        let d = cfg.llm.width;
        Ok(Self {
            vision: VisionTower::load(&p.pp(VISION_TOWER), &cfg.vision)?,
            projector: p.pp("multi_modal_projector.linear").linear(
                d,
                cfg.vision.hidden_size,
                DType::F32,
            )?,
            embed: p
                .pp(EMBED_TOKENS)
                .get("weight", &[cfg.llm.vocab_size, d], dtype)?,
            width: d,
            vocab_size: cfg.llm.vocab_size,
        })
    }

    /// Eq. 3 / eq. base-prefix: `[Π(R_v); Π(P_v)]` per view, then the scaled text embeddings.
    ///
    /// Views masked in every batch row are left out of the sequence: their tokens would be
    /// invalid everywhere and positions skip invalid tokens, so valid outputs are unchanged
    /// (LIBERO's missing right-wrist camera costs nothing).
    pub fn embed_prefix(&self, inp: &PrefixInputs, kernels: Kernels) -> Result<Prefix> {
        self.embed_prefix_recomputed(inp, kernels, None)
    }

    /// [`Self::embed_prefix`] with SigLIP's blocks recomputed in the backward (training).
    pub fn embed_prefix_recomputed(
        &self,
        inp: &PrefixInputs,
        kernels: Kernels,
        remat: Option<&crate::nn::remat::Recomputation>,
    ) -> Result<Prefix> {
        let b = self.validate(inp)?;
        let d = self.width;
        let nr = self.vision.cfg.num_registers;
        let np = self.vision.cfg.num_patches();
        let per_view = nr + np;
        let present: Vec<usize> = (0..inp.images.len())
            .filter(|&c| inp.image_masks.iter().any(|m| m[c]))
            .collect();
        let mut embs = Vec::new();
        let mut vision_features = Vec::new();
        let mut vision_pre_norm = Vec::new();
        let mut views = Vec::new();
        let mut valid: Vec<Vec<bool>> = vec![Vec::new(); b];
        let t0 = std::time::Instant::now();
        if !present.is_empty() {
            // All present views in one batch: each is still encoded independently.
            let imgs: Vec<&Tensor> = present.iter().map(|&c| &inp.images[c]).collect();
            let stacked = Tensor::cat(&imgs, 0)?;
            let out = self.vision.forward_with(&stacked, kernels, remat)?;
            let proj = self
                .projector
                .forward(&out.tokens)?
                .to_dtype(input_dtype(&self.embed))?;
            for (i, &c) in present.iter().enumerate() {
                views.push((c, i * per_view));
                embs.push(proj.narrow(0, i * b, b)?);
                vision_features.push(out.tokens.narrow(0, i * b, b)?);
                vision_pre_norm.push(out.pre_norm.narrow(0, i * b, b)?);
                for (bi, row) in valid.iter_mut().enumerate() {
                    row.extend(std::iter::repeat_n(inp.image_masks[bi][c], per_view));
                }
            }
        }
        let vision_secs = t0.elapsed().as_secs_f64();
        let text_start = present.len() * per_view;
        let l = inp.lang_tokens[0].len();
        let ids: Vec<u32> = inp.lang_tokens.iter().flatten().copied().collect();
        let ids = Tensor::from_vec(ids, (b * l,), self.embed.device())?;
        // Only text embeddings are scaled, by √D (LeRobot `PI0Pytorch.embed_prefix`), in the
        // residual stream's dtype (`nn::gemm::activation_dtype`).
        let scale = (d as f64).sqrt() as f32;
        let rows = self.embed.index_select(&ids, 0)?.reshape((b, l, d))?;
        let text = (rows.to_dtype(input_dtype(&self.embed))? * scale as f64)?;
        embs.push(text);
        for (bi, row) in valid.iter_mut().enumerate() {
            row.extend(inp.lang_masks[bi].iter().copied());
        }
        let embs = Tensor::cat(&embs, 1)?;
        let s = embs.dim(1)?;
        Ok(Prefix {
            embs,
            valid,
            ar: vec![0; s],
            layout: PrefixLayout {
                views,
                registers: nr,
                patches: np,
                text_start,
                text_len: l,
                crops: Vec::new(),
            },
            vision_features,
            vision_pre_norm,
            vision_secs,
            kernels,
        })
    }

    fn validate(&self, inp: &PrefixInputs) -> Result<usize> {
        let s = self.vision.cfg.image_size;
        if inp.images.is_empty() {
            return Err(Error::input("at least one camera image is required"));
        }
        let b = inp.images[0].dim(0)?;
        for (c, img) in inp.images.iter().enumerate() {
            if img.dims() != [b, 3, s, s] {
                return Err(Error::input(format!(
                    "camera {c}: image tensor has shape {:?}, expected [{b}, 3, {s}, {s}] (resize with pad to {s} first)",
                    img.dims()
                )));
            }
        }
        if inp.image_masks.len() != b || inp.image_masks.iter().any(|m| m.len() != inp.images.len())
        {
            return Err(Error::input(format!(
                "image_masks must be [{b}][{}]",
                inp.images.len()
            )));
        }
        if inp.lang_tokens.len() != b || inp.lang_masks.len() != b {
            return Err(Error::input(format!(
                "lang_tokens and lang_masks must have {b} rows"
            )));
        }
        let l = inp.lang_tokens[0].len();
        for (i, (t, m)) in inp.lang_tokens.iter().zip(&inp.lang_masks).enumerate() {
            if t.len() != l || m.len() != l {
                return Err(Error::input(format!(
                    "row {i}: lang_tokens/lang_masks must all have length {l}"
                )));
            }
            if let Some(bad) = t.iter().find(|&&id| id as usize >= self.vocab_size) {
                return Err(Error::input(format!(
                    "row {i}: token id {bad} is outside the vocabulary ({})",
                    self.vocab_size
                )));
            }
        }
        if inp
            .image_masks
            .iter()
            .zip(&inp.lang_masks)
            .any(|(im, lm)| !im.iter().any(|&x| x) && !lm.iter().any(|&x| x))
        {
            return Err(Error::input(
                "a batch row has no valid image and no valid token",
            ));
        }
        Ok(b)
    }
}

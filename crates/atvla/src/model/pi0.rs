//! π0: prefix embedding, prefix prefill into a KV cache, suffix (state + action/time) embedding,
//! the velocity field `v_θ`, the 10-step Euler sampler and the flow-matching loss.
//!
//! Conventions follow openpi/LeRobot: **t = 1 is noise, t = 0 is data**;
//! `x_t = t·ε + (1 − t)·a`, `u_t = ε − a`; Euler with `dt = −1/N` from `t = 1`.

use std::collections::BTreeMap;
use std::path::Path;

use candle_core::{DType, Device, IndexOp, Tensor};

use crate::config::Pi0Config;
use crate::error::{Error, Result};
use crate::model::checkpoint::{self, TensorSource, Weights, E, EMBED, P};
use crate::model::gemma::{joint_layer, GemmaStream, StreamIn};
use crate::model::masks::{additive, block_after_cache, make_att_2d, positions};
use crate::model::time::posemb_sincos;
use crate::model::vision::VisionTower;
use crate::nn::rope::rope_tables;
use crate::nn::{act, KvBlock, Linear};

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
    /// `[S]` autoregressive flags (all 0 in the prefix).
    pub ar: Vec<u8>,
    pub layout: PrefixLayout,
    /// Per present view, the vision tower output `[B, N_r + N_b, d_v]` (post-LN).
    pub vision_features: Vec<Tensor>,
    /// Per present view, the residual stream before the tower's final LayerNorm.
    pub vision_pre_norm: Vec<Tensor>,
    /// Seconds spent in the vision tower + projector.
    pub vision_secs: f64,
}

/// Options of the prefix pass.
#[derive(Debug, Clone, Copy, Default)]
pub struct PrefillOptions {
    /// Keep each layer's attention probabilities, averaged over heads (the rollout's prefix rows).
    pub probs: bool,
    /// Keep each layer's output hidden states (parity tests, probes).
    pub hidden: bool,
}

/// The backbone's KV cache of a prefix, computed once per call and reused by every denoising step.
pub struct PrefixCache {
    pub kv: Vec<KvBlock>,
    pub valid: Vec<Vec<bool>>,
    pub layout: PrefixLayout,
    /// Per layer, the head-mean attention `[B, S, S]` (prefix rows of the rollout) when requested.
    pub probs: Option<Vec<Tensor>>,
    /// Per layer `[B, S, D]` when requested.
    pub hidden: Option<Vec<Tensor>>,
}

impl PrefixCache {
    pub fn batch(&self) -> usize {
        self.valid.len()
    }
    pub fn len(&self) -> usize {
        self.valid.first().map(|v| v.len()).unwrap_or(0)
    }
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
    fn n_valid(&self, b: usize) -> usize {
        self.valid[b].iter().filter(|&&v| v).count()
    }
}

/// Per-step trace of the sampler (for parity tests and diagnostics).
#[derive(Debug, Clone, Default)]
pub struct SampleTrace {
    pub x_t: Vec<Tensor>,
    pub t: Vec<f32>,
    pub v_t: Vec<Tensor>,
}

#[derive(Debug, Clone, Default)]
pub struct SampleOptions {
    /// 0-based Euler steps whose attention probabilities are captured.
    pub capture_steps: Vec<usize>,
    pub trace: bool,
}

pub struct SampleOutput {
    /// `[B·groups, H, A]`
    pub actions: Tensor,
    pub trace: Option<SampleTrace>,
    /// (step, per-layer head-mean `[Bq, S_suffix, S_prefix + S_suffix]`) for each captured step.
    pub probs: Vec<(usize, Vec<Tensor>)>,
}

pub struct Pi0Model {
    pub cfg: Pi0Config,
    pub device: Device,
    /// dtype of the Gemma matrices and embedder; the vision path, norms and the small
    /// projections stay f32 (as in LeRobot/openpi PyTorch).
    pub dtype: DType,
    pub vision: VisionTower,
    pub projector: Linear,
    pub embed: Tensor,
    pub llm: GemmaStream,
    pub expert: GemmaStream,
    pub state_proj: Linear,
    pub action_in_proj: Linear,
    pub action_out_proj: Linear,
    pub action_time_mlp_in: Linear,
    pub action_time_mlp_out: Linear,
    /// AtVLA's crop-position MLP (eq. aug-prefix), when the checkpoint has one.
    pub crop_pos: Option<CropPositionMlp>,
}

/// `e_b = MLP(x1/W, y1/H, x2/W, y2/H)`, `4 → hidden → d_LLM` with GELU (Appendix "Contrastive
/// Window Search"), added to every projected crop token (eq. aug-prefix).
pub struct CropPositionMlp {
    pub fc1: Linear,
    pub fc2: Linear,
}

impl CropPositionMlp {
    /// `[B, 4]` normalised boxes → `[B, d_LLM]`.
    pub fn forward(&self, boxes: &Tensor) -> Result<Tensor> {
        Ok(self
            .fc2
            .forward(&act::gelu_tanh(&self.fc1.forward(boxes)?)?)?)
    }
}

fn f32_linear(
    src: &dyn TensorSource,
    name: &str,
    out: usize,
    inp: usize,
    dev: &Device,
) -> Result<Linear> {
    Ok(Linear::new(
        src.tensor(&format!("{name}.weight"), &[out, inp], DType::F32, dev)?,
        Some(src.tensor(&format!("{name}.bias"), &[out], DType::F32, dev)?),
    ))
}

impl Pi0Model {
    pub fn load(
        src: &dyn TensorSource,
        cfg: &Pi0Config,
        dtype: DType,
        device: &Device,
    ) -> Result<Self> {
        cfg.validate()?;
        let dev = device;
        let vision = VisionTower::load(src, &cfg.vision, dev)?;
        let d = cfg.llm.width;
        let projector = f32_linear(
            src,
            &format!("{P}.multi_modal_projector.linear"),
            d,
            cfg.vision.hidden_size,
            dev,
        )?;
        let embed = src.tensor(EMBED, &[cfg.llm.vocab_size, d], dtype, dev)?;
        let llm = GemmaStream::load(src, &format!("{P}.language_model"), &cfg.llm, dtype, dev)?;
        let expert = GemmaStream::load(src, E, &cfg.expert, dtype, dev)?;
        let de = cfg.expert.width;
        let a = cfg.max_action_dim;
        Ok(Self {
            cfg: cfg.clone(),
            device: dev.clone(),
            dtype,
            vision,
            projector,
            embed,
            llm,
            expert,
            state_proj: f32_linear(src, "state_proj", de, cfg.max_state_dim, dev)?,
            action_in_proj: f32_linear(src, "action_in_proj", de, a, dev)?,
            action_out_proj: f32_linear(src, "action_out_proj", a, de, dev)?,
            action_time_mlp_in: f32_linear(src, "action_time_mlp_in", de, 2 * de, dev)?,
            action_time_mlp_out: f32_linear(src, "action_time_mlp_out", de, de, dev)?,
            crop_pos: if cfg.crop_pos_hidden > 0 {
                Some(CropPositionMlp {
                    fc1: f32_linear(
                        src,
                        &format!("{}.fc1", checkpoint::CROP_POS),
                        cfg.crop_pos_hidden,
                        4,
                        dev,
                    )?,
                    fc2: f32_linear(
                        src,
                        &format!("{}.fc2", checkpoint::CROP_POS),
                        d,
                        cfg.crop_pos_hidden,
                        dev,
                    )?,
                })
            } else {
                None
            },
        })
    }

    /// The crop segment of eq. aug-prefix: `Π(P^c) + 1·e_bᵀ` for a `[1, 3, S, S]` crop image.
    /// The crop's register outputs are dropped (the base registers already hold global context).
    pub fn embed_crop(&self, crop: &Tensor, box_normalized: [f32; 4]) -> Result<Tensor> {
        let out = self.vision.forward(crop, false)?;
        let nr = self.cfg.vision.num_registers;
        let np = self.cfg.vision.num_patches();
        let patches = out.tokens.narrow(1, nr, np)?;
        let mut toks = self.projector.forward(&patches)?;
        if let Some(mlp) = &self.crop_pos {
            let b = Tensor::from_vec(box_normalized.to_vec(), (1, 4), &self.device)?;
            toks = toks.broadcast_add(&mlp.forward(&b)?.unsqueeze(1)?)?;
        }
        Ok(toks.to_dtype(self.dtype)?)
    }

    /// Random weights (tests, demos, benchmarks at the real shape).
    pub fn random(
        cfg: &Pi0Config,
        seed: u64,
        dtype: DType,
        device: &Device,
    ) -> Result<(Self, BTreeMap<String, Tensor>)> {
        let params = checkpoint::random_params(cfg, seed, device)?;
        let m = Self::load(&params, cfg, dtype, device)?;
        Ok((m, params))
    }

    /// Opens a policy directory: `model.safetensors` plus `atvla.json` (our size description)
    /// or LeRobot's `config.json`. Register tokens found in the checkpoint set `N_r`.
    ///
    /// Keys π0 does not use are an error naming them (a pi0.5 checkpoint, a typo, a foreign
    /// model), unless `allow_unknown` is set.
    pub fn from_dir(dir: &Path, dtype: DType, device: &Device) -> Result<Self> {
        Self::from_dir_with(dir, dtype, device, false)
    }

    pub fn from_dir_with(
        dir: &Path,
        dtype: DType,
        device: &Device,
        allow_unknown: bool,
    ) -> Result<Self> {
        let cfg = load_config(dir)?;
        let weights = Weights::open(&dir.join("model.safetensors"))?;
        let mut cfg = cfg;
        if let Some(shape) = weights.shape(checkpoint::REGISTERS) {
            if shape.len() == 2 {
                cfg.vision.num_registers = shape[0];
            }
        }
        if let Some(shape) = weights.shape(&format!("{}.fc1.weight", checkpoint::CROP_POS)) {
            if shape.len() == 2 {
                cfg.crop_pos_hidden = shape[0];
            }
        }
        let unknown = weights.unknown_keys(&cfg);
        if !unknown.is_empty() && !allow_unknown {
            let hint = if unknown
                .iter()
                .any(|k| k.contains("time_mlp_in") || k.contains(".dense."))
            {
                " (adaptive-norm / time-MLP keys: this looks like a pi0.5 checkpoint, which is not supported)"
            } else {
                ""
            };
            return Err(Error::Checkpoint {
                path: weights.path().display().to_string(),
                msg: format!(
                    "{} unknown tensor(s), first `{}`{hint}",
                    unknown.len(),
                    unknown[0]
                ),
            });
        }
        Self::load(&weights, &cfg, dtype, device)
    }

    // ----- prefix ---------------------------------------------------------------------------

    /// Eq. 3 / eq. base-prefix: `[Π(R_v); Π(P_v)]` per view, then the scaled text embeddings.
    ///
    /// Views masked in every batch row are left out of the sequence: their tokens would be
    /// invalid everywhere and positions skip invalid tokens, so valid outputs are unchanged
    /// (LIBERO's missing right-wrist camera costs nothing).
    pub fn embed_prefix(&self, inp: &PrefixInputs) -> Result<Prefix> {
        let b = self.validate_prefix_inputs(inp)?;
        let d = self.cfg.llm.width;
        let nr = self.cfg.vision.num_registers;
        let np = self.cfg.vision.num_patches();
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
            let out = self.vision.forward(&stacked, false)?;
            let proj = self.projector.forward(&out.tokens)?.to_dtype(self.dtype)?;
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
        let ids = Tensor::from_vec(ids, (b * l,), &self.device)?;
        // Only text embeddings are scaled, by √D, in the embedder's dtype (π0 notes §3).
        let scale = (d as f64).sqrt() as f32;
        let text = (self.embed.index_select(&ids, 0)?.reshape((b, l, d))? * scale as f64)?;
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
        })
    }

    fn validate_prefix_inputs(&self, inp: &PrefixInputs) -> Result<usize> {
        let s = self.cfg.vision.image_size;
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
            if let Some(bad) = t.iter().find(|&&id| id as usize >= self.cfg.llm.vocab_size) {
                return Err(Error::input(format!(
                    "row {i}: token id {bad} is outside the vocabulary ({})",
                    self.cfg.llm.vocab_size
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

    /// Runs the backbone over the prefix once and returns its KV cache.
    pub fn prefill(&self, prefix: &Prefix, opts: PrefillOptions) -> Result<PrefixCache> {
        let pos: Vec<Vec<i64>> = prefix.valid.iter().map(|v| positions(v, 0)).collect();
        let masks: Vec<Vec<Vec<bool>>> = prefix
            .valid
            .iter()
            .map(|v| make_att_2d(v, &prefix.ar))
            .collect();
        let (mask, cos, sin) = self.mask_and_rope(&masks, &pos)?;
        let run = self.run_stream(
            Stream::Backbone,
            prefix.embs.clone(),
            (&cos, &sin),
            None,
            1,
            &mask,
            opts.probs,
            opts.hidden,
        )?;
        let (kv, probs, hidden) = (run.kv, run.probs, run.hidden);
        Ok(PrefixCache {
            kv,
            valid: prefix.valid.clone(),
            layout: prefix.layout.clone(),
            probs,
            hidden,
        })
    }

    /// Appends a segment (e.g. the crop tokens of eq. aug-prefix) to a cached prefix: only the
    /// new tokens run through the backbone; they see the cached valid tokens and each other,
    /// positions continue after the prefix, and cached tokens never see them.
    pub fn extend_cache(
        &self,
        cache: &PrefixCache,
        embs: &Tensor,
        valid: &[Vec<bool>],
        camera: usize,
    ) -> Result<PrefixCache> {
        let (b, sc, _) = embs.dims3()?;
        if b != cache.batch() || valid.len() != b || valid.iter().any(|v| v.len() != sc) {
            return Err(Error::input(
                "crop segment batch/length does not match the cache",
            ));
        }
        let mut ar = vec![0u8; sc];
        if let Some(a) = ar.first_mut() {
            *a = 1;
        }
        let pos: Vec<Vec<i64>> = (0..b)
            .map(|i| positions(&valid[i], cache.n_valid(i)))
            .collect();
        let masks: Vec<Vec<Vec<bool>>> = (0..b)
            .map(|i| block_after_cache(&cache.valid[i], &valid[i], &ar))
            .collect();
        let (mask, cos, sin) = self.mask_and_rope(&masks, &pos)?;
        let run = self.run_stream(
            Stream::Backbone,
            embs.to_dtype(self.dtype)?,
            (&cos, &sin),
            Some(&cache.kv),
            1,
            &mask,
            false,
            false,
        )?;
        let kv = cache
            .kv
            .iter()
            .zip(&run.kv)
            .map(|(past, new)| past.concat(new))
            .collect::<candle_core::Result<Vec<_>>>()?;
        let mut layout = cache.layout.clone();
        let start = cache.len();
        layout.crops.push((camera, start, sc));
        let valid: Vec<Vec<bool>> = cache
            .valid
            .iter()
            .zip(valid)
            .map(|(a, n)| a.iter().chain(n.iter()).copied().collect())
            .collect();
        Ok(PrefixCache {
            kv,
            valid,
            layout,
            probs: None,
            hidden: None,
        })
    }

    // ----- suffix ---------------------------------------------------------------------------

    /// Suffix tokens: `[state_proj(s); MLP([action_in_proj(x_t), posemb(t)])]`, `[Bq, 1 + H, De]`.
    /// `t` holds one time per batch row.
    pub fn embed_suffix(&self, state: &Tensor, x_t: &Tensor, t: &[f32]) -> Result<Tensor> {
        let (bq, h, _) = x_t.dims3()?;
        let de = self.cfg.expert.width;
        let st = self
            .state_proj
            .forward(&state.to_dtype(DType::F32)?)?
            .unsqueeze(1)?;
        let mut temb = Vec::with_capacity(bq * de);
        for &ti in t {
            temb.extend(posemb_sincos(
                ti,
                de,
                self.cfg.min_period,
                self.cfg.max_period,
            ));
        }
        let temb = Tensor::from_vec(temb, (bq, 1, de), &self.device)?.broadcast_as((bq, h, de))?;
        let a = self.action_in_proj.forward(&x_t.to_dtype(DType::F32)?)?;
        let at = Tensor::cat(&[&a, &temb.contiguous()?], 2)?;
        let at = self
            .action_time_mlp_out
            .forward(&act::silu(&self.action_time_mlp_in.forward(&at)?)?)?;
        Ok(Tensor::cat(&[&st, &at], 1)?.to_dtype(self.dtype)?)
    }

    fn suffix_ar(&self) -> Vec<u8> {
        let h = self.cfg.action_horizon;
        let mut ar = vec![0u8; 1 + h];
        ar[0] = 1;
        if h > 0 {
            ar[1] = 1;
        }
        ar
    }

    /// `v_θ(x_t, t | cache)`: the expert over the suffix, attending to the cached prefix.
    /// Query batch `b·groups + g` reads cache batch `b`. With `want_probs`, also each layer's
    /// head-mean attention `[Bq, S_suffix, S_prefix + S_suffix]`.
    pub fn velocity(
        &self,
        cache: &PrefixCache,
        state_q: &Tensor,
        x_t: &Tensor,
        t: f32,
        groups: usize,
        want_probs: bool,
    ) -> Result<(Tensor, Option<Vec<Tensor>>)> {
        let (bq, h, _) = x_t.dims3()?;
        if bq != cache.batch() * groups {
            return Err(Error::input(format!(
                "x_t batch {bq} is not cache batch {} × groups {groups}",
                cache.batch()
            )));
        }
        let suffix = self.embed_suffix(state_q, x_t, &vec![t; bq])?;
        let ss = 1 + h;
        let svalid = vec![true; ss];
        let sar = self.suffix_ar();
        let mut pos = Vec::with_capacity(bq);
        let mut masks = Vec::with_capacity(bq);
        for q in 0..bq {
            let b = q / groups;
            pos.push(positions(&svalid, cache.n_valid(b)));
            masks.push(block_after_cache(&cache.valid[b], &svalid, &sar));
        }
        let (mask, cos, sin) = self.mask_and_rope(&masks, &pos)?;
        let run = self.run_stream(
            Stream::Expert,
            suffix,
            (&cos, &sin),
            Some(&cache.kv),
            groups,
            &mask,
            want_probs,
            false,
        )?;
        let (x, probs) = (run.x, run.probs);
        let x = self.expert.final_norm(&x)?;
        let x = x.narrow(1, 1, h)?.to_dtype(DType::F32)?;
        Ok((self.action_out_proj.forward(&x)?, probs))
    }

    /// The additive attention mask and the RoPE tables of one call (both streams share
    /// head_dim, checked by `Pi0Config::validate`).
    fn mask_and_rope(
        &self,
        masks: &[Vec<Vec<bool>>],
        pos: &[Vec<i64>],
    ) -> Result<(Tensor, Tensor, Tensor)> {
        let mask = additive(masks, &self.device)?;
        let (cos, sin) = rope_tables(
            pos,
            self.cfg.llm.head_dim,
            self.cfg.rope_theta,
            &self.device,
        )?;
        Ok((mask, cos, sin))
    }

    /// Runs one stream through every layer, each attending to its cached block when given
    /// (`groups` query batches per cache batch), keeping K/V, head-mean attention and hidden
    /// states as asked.
    #[allow(clippy::too_many_arguments)]
    fn run_stream(
        &self,
        stream: Stream,
        mut x: Tensor,
        rope: (&Tensor, &Tensor),
        past: Option<&[KvBlock]>,
        groups: usize,
        mask: &Tensor,
        want_probs: bool,
        keep_hidden: bool,
    ) -> Result<StreamRun> {
        let (layers, cfg) = match stream {
            Stream::Backbone => (&self.llm.layers, &self.cfg.llm),
            Stream::Expert => (&self.expert.layers, &self.cfg.expert),
        };
        let mut kv = Vec::with_capacity(layers.len());
        let mut probs = want_probs.then(Vec::new);
        let mut hidden = keep_hidden.then(Vec::new);
        for (l, layer) in layers.iter().enumerate() {
            let out = joint_layer(
                &[StreamIn { layer, cfg, x: &x }],
                rope.0,
                rope.1,
                past.map(|p| &p[l]),
                groups,
                mask,
                want_probs,
            )?;
            x = out
                .xs
                .into_iter()
                .next()
                .ok_or_else(|| Error::internal("joint layer returned no stream"))?;
            kv.push(out.kv);
            if let (Some(p), Some(pr)) = (probs.as_mut(), out.probs) {
                // The rollout averages over heads (eq. rollout-layer-app): keep only the mean.
                p.push(pr.mean(1)?);
            }
            if let Some(h) = hidden.as_mut() {
                h.push(x.clone());
            }
        }
        Ok(StreamRun {
            x,
            kv,
            probs,
            hidden,
        })
    }

    /// Repeats each state row `groups` times (`[B, Ds]` → `[B·groups, Ds]`).
    fn repeat_rows(&self, t: &Tensor, groups: usize) -> Result<Tensor> {
        if groups == 1 {
            return Ok(t.clone());
        }
        let b = t.dim(0)?;
        let idx: Vec<u32> = (0..(b * groups) as u32)
            .map(|i| i / groups as u32)
            .collect();
        Ok(t.index_select(&Tensor::from_vec(idx, (b * groups,), &self.device)?, 0)?)
    }

    /// The Euler sampler from `x = noise` at `t = 1` to `t = 0`, `N` steps.
    /// `noise` is `[B·groups, H, A]`: `groups` chunks per cached prefix, batched (not K prefills).
    pub fn sample(
        &self,
        cache: &PrefixCache,
        state: &Tensor,
        noise: &Tensor,
        groups: usize,
        opts: &SampleOptions,
    ) -> Result<SampleOutput> {
        self.check_state(state, cache.batch())?;
        let (bq, h, a) = noise.dims3()?;
        if h != self.cfg.action_horizon
            || a != self.cfg.max_action_dim
            || bq != cache.batch() * groups
        {
            return Err(Error::input(format!(
                "noise must be [{}, {}, {}], got {:?}",
                cache.batch() * groups,
                self.cfg.action_horizon,
                self.cfg.max_action_dim,
                noise.dims()
            )));
        }
        let state_q = self.repeat_rows(state, groups)?;
        let n = self.cfg.num_steps;
        let dt = -1.0 / n as f64;
        let mut x = noise.to_dtype(DType::F32)?;
        let mut trace = opts.trace.then(SampleTrace::default);
        let mut probs = Vec::new();
        for step in 0..n {
            // LeRobot's `time = 1 + step·dt` in f64, then f32.
            let t = (1.0 + step as f64 * dt) as f32;
            let capture = opts.capture_steps.contains(&step);
            let (v, p) = self.velocity(cache, &state_q, &x, t, groups, capture)?;
            if let Some(tr) = trace.as_mut() {
                tr.x_t.push(x.clone());
                tr.t.push(t);
                tr.v_t.push(v.clone());
            }
            if let Some(p) = p {
                probs.push((step, p));
            }
            x = (x + (v * dt)?)?;
        }
        Ok(SampleOutput {
            actions: x,
            trace,
            probs,
        })
    }

    fn check_state(&self, state: &Tensor, b: usize) -> Result<()> {
        if state.dims() != [b, self.cfg.max_state_dim] {
            return Err(Error::input(format!(
                "state must be [{b}, {}] (padded), got {:?}",
                self.cfg.max_state_dim,
                state.dims()
            )));
        }
        let finite = state
            .to_dtype(DType::F32)?
            .flatten_all()?
            .to_vec1::<f32>()?
            .iter()
            .all(|v| v.is_finite());
        if !finite {
            return Err(Error::input("state contains NaN or infinite values"));
        }
        Ok(())
    }

    /// One uncached joint forward over `[prefix ; suffix]` (training and equivalence tests).
    /// Returns the velocity `[B, H, A]`.
    pub fn joint_velocity(
        &self,
        prefix: &Prefix,
        state: &Tensor,
        x_t: &Tensor,
        t: &[f32],
    ) -> Result<Tensor> {
        Ok(self.joint_forward(prefix, state, x_t, t, false)?.0)
    }

    /// As [`Self::joint_velocity`], also returning every layer's head-mean attention over the
    /// whole sequence, `[B, S_p + S_s, S_p + S_s]` (the square matrices a rollout multiplies).
    pub fn joint_velocity_with_probs(
        &self,
        prefix: &Prefix,
        state: &Tensor,
        x_t: &Tensor,
        t: &[f32],
    ) -> Result<(Tensor, Vec<Tensor>)> {
        let (v, p) = self.joint_forward(prefix, state, x_t, t, true)?;
        Ok((v, p.unwrap_or_default()))
    }

    fn joint_forward(
        &self,
        prefix: &Prefix,
        state: &Tensor,
        x_t: &Tensor,
        t: &[f32],
        want_probs: bool,
    ) -> Result<(Tensor, Option<Vec<Tensor>>)> {
        let b = prefix.valid.len();
        self.check_state(state, b)?;
        let (_, h, _) = x_t.dims3()?;
        let suffix = self.embed_suffix(state, x_t, t)?;
        let sar = self.suffix_ar();
        let ar: Vec<u8> = prefix.ar.iter().chain(sar.iter()).copied().collect();
        let mut pos = Vec::with_capacity(b);
        let mut masks = Vec::with_capacity(b);
        for v in &prefix.valid {
            let joint: Vec<bool> = v
                .iter()
                .copied()
                .chain(std::iter::repeat_n(true, 1 + h))
                .collect();
            pos.push(positions(&joint, 0));
            masks.push(make_att_2d(&joint, &ar));
        }
        let (mask, cos, sin) = self.mask_and_rope(&masks, &pos)?;
        let mut xp = prefix.embs.clone();
        let mut xs = suffix;
        let mut probs = want_probs.then(Vec::new);
        for (lp, le) in self.llm.layers.iter().zip(&self.expert.layers) {
            let out = joint_layer(
                &[
                    StreamIn {
                        layer: lp,
                        cfg: &self.cfg.llm,
                        x: &xp,
                    },
                    StreamIn {
                        layer: le,
                        cfg: &self.cfg.expert,
                        x: &xs,
                    },
                ],
                &cos,
                &sin,
                None,
                1,
                &mask,
                want_probs,
            )?;
            if let (Some(p), Some(pr)) = (probs.as_mut(), out.probs) {
                p.push(pr.mean(1)?);
            }
            let mut it = out.xs.into_iter();
            xp = it
                .next()
                .ok_or_else(|| Error::internal("joint layer lost the prefix stream"))?;
            xs = it
                .next()
                .ok_or_else(|| Error::internal("joint layer lost the suffix stream"))?;
        }
        let x = self
            .expert
            .final_norm(&xs)?
            .narrow(1, 1, h)?
            .to_dtype(DType::F32)?;
        Ok((self.action_out_proj.forward(&x)?, probs))
    }

    /// Flow-matching loss, element-wise `[B, H, A]`: `(u_t − v_θ(x_t, t))²` with
    /// `x_t = t·ε + (1 − t)·a`, `u_t = ε − a` (π0 notes §6; LeRobot returns it unreduced).
    pub fn loss(
        &self,
        prefix: &Prefix,
        state: &Tensor,
        actions: &Tensor,
        noise: &Tensor,
        time: &[f32],
    ) -> Result<Tensor> {
        let b = actions.dim(0)?;
        if time.len() != b || noise.dims() != actions.dims() {
            return Err(Error::input(
                "loss: time must have B entries and noise the actions' shape",
            ));
        }
        let t = Tensor::from_vec(time.to_vec(), (b, 1, 1), &self.device)?;
        let x_t = (t.broadcast_mul(noise)? + (1.0 - &t)?.broadcast_mul(actions)?)?;
        let u_t = (noise - actions)?;
        let v_t = self.joint_velocity(prefix, state, &x_t, time)?;
        Ok((u_t - v_t)?.sqr()?)
    }

    /// One action chunk per batch row from the observation inputs (no gate): the base π0 path.
    pub fn sample_actions(
        &self,
        inp: &PrefixInputs,
        state: &Tensor,
        noise: &Tensor,
    ) -> Result<Tensor> {
        let prefix = self.embed_prefix(inp)?;
        let cache = self.prefill(&prefix, PrefillOptions::default())?;
        Ok(self
            .sample(&cache, state, noise, 1, &SampleOptions::default())?
            .actions)
    }

    /// Helper for tests: row `b` of a `[B, …]` tensor.
    pub fn row(t: &Tensor, b: usize) -> Result<Tensor> {
        Ok(t.i(b)?)
    }
}

/// Standard-normal f32 noise of `shape` from a seeded generator (the sampler's `ε`).
pub fn gaussian_noise(shape: &[usize], seed: u64, device: &Device) -> Result<Tensor> {
    use rand::SeedableRng;
    use rand_distr::{Distribution, StandardNormal};
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    let n: usize = shape.iter().product();
    let v: Vec<f32> = (0..n).map(|_| StandardNormal.sample(&mut rng)).collect();
    Ok(Tensor::from_vec(v, shape, device)?)
}

#[derive(Clone, Copy)]
enum Stream {
    Backbone,
    Expert,
}

struct StreamRun {
    x: Tensor,
    kv: Vec<KvBlock>,
    probs: Option<Vec<Tensor>>,
    hidden: Option<Vec<Tensor>>,
}

/// Reads `atvla.json` if present, else LeRobot's `config.json`.
pub fn load_config(dir: &Path) -> Result<Pi0Config> {
    let ours = dir.join("atvla.json");
    if ours.exists() {
        return Pi0Config::from_json_file(&ours);
    }
    let lr = dir.join("config.json");
    if lr.exists() {
        let text = std::fs::read_to_string(&lr).map_err(|source| Error::Io {
            path: lr.display().to_string(),
            source,
        })?;
        let json: serde_json::Value =
            serde_json::from_str(&text).map_err(|source| Error::Json {
                path: lr.display().to_string(),
                source,
            })?;
        return Pi0Config::from_lerobot_config(&json);
    }
    Err(Error::config(format!(
        "{}: neither atvla.json nor config.json found",
        dir.display()
    )))
}

//! SigLIP vision tower (Hugging Face `transformers/models/siglip/modeling_siglip.py`,
//! `SiglipVisionTransformer`; π0 uses So400m/14 at 224², no pooling head) with AtVLA's register
//! tokens (paper eq. 1–2).
//!
//! `X = [r_1..r_Nr ; p_1..p_Nb]`: SigLIP in π0 has no class token, so the registers lead.
//! They get no position embedding (as in DINOv2 / timm `no_embed_class`), and their outputs
//! `R_t` are kept (eq. 3) rather than discarded.

use candle_core::{DType, Result as CResult, Tensor};

use crate::config::VisionConfig;
use crate::error::Result;
use crate::model::params::Params;
use crate::nn::remat::{Block, Recomputation};
use crate::nn::{act, attention, AttentionOptions, Kernels, KvBlock, Linear};
use std::sync::Arc;

/// Where the register tokens `r_1..r_Nr` sit under the tower (next to the other embeddings);
/// `Pi0Model::from_dir` reads `N_r` from this tensor's shape.
pub const REGISTER_TOKENS: &str = "embeddings.register_tokens";

#[derive(Clone)]
pub struct SiglipLayer {
    ln1: (Tensor, Tensor),
    ln2: (Tensor, Tensor),
    q: Linear,
    k: Linear,
    v: Linear,
    o: Linear,
    fc1: Linear,
    fc2: Linear,
}

pub struct VisionTower {
    pub cfg: VisionConfig,
    /// Patch embedding as a linear map over flattened `(c, ky, kx)` patches (= the 14×14 stride-14 conv).
    patch: Linear,
    pos: Tensor,
    /// `[N_r, d_v]` when `N_r > 0`.
    pub registers: Option<Tensor>,
    layers: Vec<SiglipLayer>,
    post_ln: (Tensor, Tensor),
}

/// What one forward of the tower returns.
pub struct VisionOutput {
    /// `[B, N_r + N_b, d_v]` after `post_layernorm`: registers first, then patches (eq. 2).
    pub tokens: Tensor,
    /// Residual stream before the final LayerNorm (the high-norm artifacts live here).
    pub pre_norm: Tensor,
}

/// `weight`, `bias` of a LayerNorm of width `d`.
fn ln(p: &Params, d: usize) -> Result<(Tensor, Tensor)> {
    Ok((
        p.get("weight", &[d], DType::F32)?,
        p.get("bias", &[d], DType::F32)?,
    ))
}

impl SiglipLayer {
    fn load(p: &Params, cfg: &VisionConfig) -> Result<Self> {
        let (dv, f32) = (cfg.hidden_size, DType::F32);
        let attn = p.pp("self_attn");
        Ok(Self {
            ln1: ln(&p.pp("layer_norm1"), dv)?,
            ln2: ln(&p.pp("layer_norm2"), dv)?,
            q: attn.pp("q_proj").linear(dv, dv, f32)?,
            k: attn.pp("k_proj").linear(dv, dv, f32)?,
            v: attn.pp("v_proj").linear(dv, dv, f32)?,
            o: attn.pp("out_proj").linear(dv, dv, f32)?,
            fc1: p.pp("mlp.fc1").linear(cfg.intermediate_size, dv, f32)?,
            fc2: p.pp("mlp.fc2").linear(dv, cfg.intermediate_size, f32)?,
        })
    }
}

impl SiglipLayer {
    /// One pre-norm encoder block: `x + attn(LN₁ x)`, then `+ mlp(LN₂ ·)`.
    fn forward(&self, x: &Tensor, cfg: &VisionConfig, kernels: Kernels) -> CResult<Tensor> {
        Ok(self.forward_probs(x, cfg, kernels, false)?.0)
    }

    /// [`Self::forward`], with the block's attention probabilities `[B, heads, T, T]` when
    /// `probs`.
    fn forward_probs(
        &self,
        x: &Tensor,
        cfg: &VisionConfig,
        kernels: Kernels,
        probs: bool,
    ) -> CResult<(Tensor, Option<Tensor>)> {
        let b = x.dim(0)?;
        let heads = cfg.num_heads;
        let hd = cfg.head_dim();
        let eps = cfg.layer_norm_eps;
        let hdn = kernels.layer_norm(x, &self.ln1.0, &self.ln1.1, eps)?;
        let t = hdn.dim(1)?;
        let split = |lin: &Linear| -> CResult<Tensor> {
            lin.forward(&hdn)?
                .reshape((b, t, heads, hd))?
                .transpose(1, 2)?
                .contiguous()
        };
        let q = split(&self.q)?;
        let kv = KvBlock {
            k: split(&self.k)?,
            v: split(&self.v)?,
        };
        let opts = AttentionOptions {
            groups: 1,
            scale: (hd as f64).powf(-0.5),
            probs,
            kernels,
        };
        let a = attention(&q, &kv, None, None, &opts)?;
        let x = (x + self.o.forward(&a.out)?)?;
        let hdn = kernels.layer_norm(&x, &self.ln2.0, &self.ln2.1, eps)?;
        let m = self
            .fc2
            .forward(&act::gelu_tanh(&self.fc1.forward(&hdn)?)?)?;
        Ok(((x + m)?, a.probs))
    }
}

impl VisionTower {
    /// Reads a `SiglipVisionTransformer` under `p` (+ the registers). LeRobot keeps the vision
    /// path in f32 in every precision, so do we.
    pub fn load(p: &Params, cfg: &VisionConfig) -> Result<Self> {
        let (dv, ps, f32) = (cfg.hidden_size, cfg.patch_size, DType::F32);
        let emb = p.pp("embeddings");
        let pe = emb.pp("patch_embedding");
        let w = pe.get("weight", &[dv, 3, ps, ps], f32)?;
        let b = pe.get("bias", &[dv], f32)?;
        let patch = Linear::new(w.reshape((dv, 3 * ps * ps))?, Some(b));
        let pos = emb
            .pp("position_embedding")
            .get("weight", &[cfg.num_patches(), dv], f32)?;
        let registers = if cfg.num_registers > 0 {
            Some(p.get(REGISTER_TOKENS, &[cfg.num_registers, dv], f32)?)
        } else {
            None
        };
        let layers = (0..cfg.num_layers)
            .map(|i| SiglipLayer::load(&p.pp("encoder.layers").pp(i), cfg))
            .collect::<Result<Vec<_>>>()?;
        let post_ln = ln(&p.pp("post_layernorm"), dv)?;
        Ok(Self {
            cfg: cfg.clone(),
            patch,
            pos,
            registers,
            layers,
            post_ln,
        })
    }

    /// `[B, 3, H, W]` → `[B, G², 3·p·p]`, flattening each patch in `(c, ky, kx)` order (the conv kernel's).
    fn patchify(&self, images: &Tensor) -> CResult<Tensor> {
        let (b, c, h, w) = images.dims4()?;
        let p = self.cfg.patch_size;
        let (gh, gw) = (h / p, w / p);
        images
            .reshape((b, c, gh, p, gw, p))?
            .permute([0, 2, 4, 1, 3, 5])?
            .contiguous()?
            .reshape((b, gh * gw, c * p * p))
    }

    /// Eq. 1–2: `[R_t, P_t] = E_vis([r; p + pos])`.
    pub fn forward(&self, images: &Tensor, kernels: Kernels) -> Result<VisionOutput> {
        self.forward_with(images, kernels, None)
    }

    /// `[r; p + pos]`: the registers, then the patch embeddings with their positions.
    fn embed(&self, images: &Tensor) -> Result<Tensor> {
        let (b, c, h, w) = images.dims4()?;
        let s = self.cfg.image_size;
        if c != 3 || h != s || w != s {
            return Err(crate::error::Error::input(format!(
                "vision tower expects [B, 3, {s}, {s}] images, got {:?}",
                images.dims()
            )));
        }
        let patches = self.patchify(&images.to_dtype(DType::F32)?)?;
        let mut x = self.patch.forward(&patches)?.broadcast_add(&self.pos)?;
        if let Some(r) = &self.registers {
            let dv = self.cfg.hidden_size;
            let r = r
                .unsqueeze(0)?
                .broadcast_as((b, self.cfg.num_registers, dv))?;
            x = Tensor::cat(&[&r.contiguous()?, &x], 1)?;
        }
        Ok(x)
    }

    /// `p + pos` for the patches, `[B, N_b, d_v]`: the tokens as they enter the encoder (what
    /// the patch embedding keeps of each patch; the registers left out).
    pub fn patch_embeddings(&self, images: &Tensor) -> Result<Tensor> {
        let x = self.embed(images)?;
        let nr = self.cfg.num_registers;
        let t = x.dim(1)?;
        Ok(x.narrow(1, nr, t - nr)?)
    }

    /// What each register attends to in the last encoder block: `[B, N_r, N_b]`, the
    /// head-averaged attention of the register queries over the patch keys (each row sums to
    /// the share the register gives the patches; the rest goes to the registers). Inference
    /// only (the analysis of Appendix "Register tokens": where the global information is read).
    pub fn register_attention(&self, images: &Tensor, kernels: Kernels) -> Result<Tensor> {
        let nr = self.cfg.num_registers;
        if nr == 0 {
            return Err(crate::error::Error::config(
                "register attention of a tower without registers",
            ));
        }
        let mut x = self.embed(images)?;
        let Some((last, before)) = self.layers.split_last() else {
            return Err(crate::error::Error::config("vision tower without layers"));
        };
        for l in before {
            x = l.forward(&x, &self.cfg, kernels)?;
        }
        let (_, probs) = last.forward_probs(&x, &self.cfg, kernels, true)?;
        let probs = probs.ok_or_else(|| crate::error::Error::internal("no attention probs"))?;
        let t = probs.dim(3)?;
        Ok(crate::nn::onepass::head_mean(&probs)?
            .narrow(1, 0, nr)?
            .narrow(2, nr, t - nr)?)
    }

    /// [`Self::forward`], each encoder block recomputed in the backward when `remat` is given
    /// (training: only each block's input is kept, as openpi's `nn.remat` over SigLIP's
    /// `Encoder1DBlock`).
    pub fn forward_with(
        &self,
        images: &Tensor,
        kernels: Kernels,
        remat: Option<&Recomputation>,
    ) -> Result<VisionOutput> {
        let mut x = self.embed(images)?;
        for l in &self.layers {
            x = match remat {
                Some(r) => {
                    let (l, cfg) = (l.clone(), self.cfg.clone());
                    let block: Block = Arc::new(move |x: &Tensor| l.forward(x, &cfg, kernels));
                    r.checkpoint(block, &x)?
                }
                None => l.forward(&x, &self.cfg, kernels)?,
            };
        }
        let eps = self.cfg.layer_norm_eps;
        let tokens = kernels.layer_norm(&x, &self.post_ln.0, &self.post_ln.1, eps)?;
        Ok(VisionOutput {
            tokens,
            pre_norm: x,
        })
    }
}

#[cfg(test)]
mod tests {
    use candle_core::{DType, Device, Tensor};

    use crate::model::Pi0Model;
    use crate::nn::Kernels;
    use crate::Pi0Config;

    /// Register attention is the last block's head-mean softmax restricted to register queries
    /// and patch keys: `[B, N_r, N_b]`, non-negative, each row at most 1 (the rest of the row
    /// goes to the registers themselves); the same with either kernel set; refused without
    /// registers.
    #[test]
    fn register_attention_is_the_last_blocks_register_rows() {
        let cfg = Pi0Config::tiny().with_registers(3);
        let (model, _) = Pi0Model::random(&cfg, 5, DType::F32, &Device::Cpu).unwrap();
        let s = cfg.vision.image_size;
        let img = Tensor::randn(0f32, 1.0, (2, 3, s, s), &Device::Cpu).unwrap();
        let v = &model.encoder.vision;
        let a = v.register_attention(&img, Kernels::Fused).unwrap();
        assert_eq!(a.dims(), [2, 3, cfg.vision.num_patches()]);
        let rows: Vec<Vec<f32>> = a.sum(2).unwrap().to_vec2().unwrap();
        for r in rows.iter().flatten() {
            assert!(*r > 0.0 && *r <= 1.0 + 1e-5, "{r}");
        }
        let d = v.register_attention(&img, Kernels::Differentiable).unwrap();
        let diff: f32 = (a - d)
            .unwrap()
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar()
            .unwrap();
        assert!(diff < 1e-6, "{diff}");
        let (plain, _) = Pi0Model::random(&Pi0Config::tiny(), 5, DType::F32, &Device::Cpu).unwrap();
        assert!(plain
            .encoder
            .vision
            .register_attention(&img, Kernels::Fused)
            .is_err());
    }
}

//! SigLIP vision tower (π0 notes §2) with AtVLA's register tokens (paper eq. 1–2).
//!
//! `X = [r_1..r_Nr ; p_1..p_Nb]`: SigLIP in π0 has no class token, so the registers lead.
//! They get no position embedding (as in DINOv2 / timm `no_embed_class`), and their outputs
//! `R_t` are kept (eq. 3) rather than discarded.

use candle_core::{DType, Device, Result as CResult, Tensor};

use crate::config::VisionConfig;
use crate::error::Result;
use crate::model::checkpoint::{TensorSource, REGISTERS, VISION};
use crate::nn::norm::layer_norm;
use crate::nn::{act, attention, KvBlock, Linear};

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
    /// `[B, N_r + N_b, d_v]` after `post_layernorm`: registers first, then patches.
    pub tokens: Tensor,
    /// Residual stream before the final LayerNorm (the high-norm artifacts live here).
    pub pre_norm: Tensor,
    /// Per layer `[B, heads, T, T]` when requested.
    pub probs: Option<Vec<Tensor>>,
}

fn lin(src: &dyn TensorSource, name: &str, out: usize, inp: usize, dev: &Device) -> Result<Linear> {
    let w = src.tensor(&format!("{name}.weight"), &[out, inp], DType::F32, dev)?;
    let b = src.tensor(&format!("{name}.bias"), &[out], DType::F32, dev)?;
    Ok(Linear::new(w, Some(b)))
}

fn ln(src: &dyn TensorSource, name: &str, d: usize, dev: &Device) -> Result<(Tensor, Tensor)> {
    Ok((
        src.tensor(&format!("{name}.weight"), &[d], DType::F32, dev)?,
        src.tensor(&format!("{name}.bias"), &[d], DType::F32, dev)?,
    ))
}

impl VisionTower {
    /// Loads the tower. LeRobot keeps the vision path in f32 in every precision, so do we.
    pub fn load(src: &dyn TensorSource, cfg: &VisionConfig, dev: &Device) -> Result<Self> {
        let dv = cfg.hidden_size;
        let p = cfg.patch_size;
        let w = src.tensor(
            &format!("{VISION}.embeddings.patch_embedding.weight"),
            &[dv, 3, p, p],
            DType::F32,
            dev,
        )?;
        let b = src.tensor(
            &format!("{VISION}.embeddings.patch_embedding.bias"),
            &[dv],
            DType::F32,
            dev,
        )?;
        let patch = Linear::new(w.reshape((dv, 3 * p * p))?, Some(b));
        let pos = src.tensor(
            &format!("{VISION}.embeddings.position_embedding.weight"),
            &[cfg.num_patches(), dv],
            DType::F32,
            dev,
        )?;
        let registers = if cfg.num_registers > 0 {
            Some(src.tensor(REGISTERS, &[cfg.num_registers, dv], DType::F32, dev)?)
        } else {
            None
        };
        let mut layers = Vec::with_capacity(cfg.num_layers);
        for i in 0..cfg.num_layers {
            let l = format!("{VISION}.encoder.layers.{i}");
            layers.push(SiglipLayer {
                ln1: ln(src, &format!("{l}.layer_norm1"), dv, dev)?,
                ln2: ln(src, &format!("{l}.layer_norm2"), dv, dev)?,
                q: lin(src, &format!("{l}.self_attn.q_proj"), dv, dv, dev)?,
                k: lin(src, &format!("{l}.self_attn.k_proj"), dv, dv, dev)?,
                v: lin(src, &format!("{l}.self_attn.v_proj"), dv, dv, dev)?,
                o: lin(src, &format!("{l}.self_attn.out_proj"), dv, dv, dev)?,
                fc1: lin(src, &format!("{l}.mlp.fc1"), cfg.intermediate_size, dv, dev)?,
                fc2: lin(src, &format!("{l}.mlp.fc2"), dv, cfg.intermediate_size, dev)?,
            });
        }
        let post_ln = ln(src, &format!("{VISION}.post_layernorm"), dv, dev)?;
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
    pub fn forward(&self, images: &Tensor, want_probs: bool) -> Result<VisionOutput> {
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
        let heads = self.cfg.num_heads;
        let hd = self.cfg.head_dim();
        let scale = (hd as f64).powf(-0.5);
        let eps = self.cfg.layer_norm_eps;
        let mut probs = want_probs.then(Vec::new);
        for l in &self.layers {
            let hdn = layer_norm(&x, &l.ln1.0, &l.ln1.1, eps)?;
            let t = hdn.dim(1)?;
            let split = |lin: &Linear| -> CResult<Tensor> {
                lin.forward(&hdn)?
                    .reshape((b, t, heads, hd))?
                    .transpose(1, 2)?
                    .contiguous()
            };
            let q = split(&l.q)?;
            let kv = KvBlock {
                k: split(&l.k)?,
                v: split(&l.v)?,
            };
            let a = attention(&q, &kv, None, 1, None, scale, want_probs)?;
            if let (Some(ps), Some(p)) = (probs.as_mut(), a.probs) {
                ps.push(p);
            }
            x = (x + l.o.forward(&a.out)?)?;
            let hdn = layer_norm(&x, &l.ln2.0, &l.ln2.1, eps)?;
            let m = l.fc2.forward(&act::gelu_tanh(&l.fc1.forward(&hdn)?)?)?;
            x = (x + m)?;
        }
        let tokens = layer_norm(&x, &self.post_ln.0, &self.post_ln.1, eps)?;
        Ok(VisionOutput {
            tokens,
            pre_norm: x,
            probs,
        })
    }
}

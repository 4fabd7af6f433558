//! Scaled dot-product attention from primitives, returning the probabilities on request,
//! with grouped (multi-/grouped-query) heads and an optional shared cached block.
//!
//! The cached block is what makes K samples cheap (paper §Uncertainty-Gated Action Prediction):
//! `groups` query batches share one cache batch, so the K action-expert samples read the same
//! prefix keys without copying them. Logits of the cached part and of the new part are
//! computed separately and joined before one softmax over all keys.

use candle_core::{Result, Tensor};

use super::gemm::bmm;
use super::kernels::Kernels;
use super::mkl::BLayout::{Kn, Nk};
use super::norm::compute_dtype;

/// Keys and values of a block of tokens, `[B, kv_heads, S, head_dim]`, post-RoPE.
#[derive(Debug, Clone)]
pub struct KvBlock {
    pub k: Tensor,
    pub v: Tensor,
}

impl KvBlock {
    pub fn len(&self) -> usize {
        self.k.dims()[2]
    }
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
    /// Appends `other` along the sequence axis (same batch).
    pub fn concat(&self, other: &KvBlock) -> Result<KvBlock> {
        Ok(KvBlock {
            k: Tensor::cat(&[&self.k, &other.k], 2)?,
            v: Tensor::cat(&[&self.v, &other.v], 2)?,
        })
    }
}

/// How one attention call runs.
#[derive(Debug, Clone, Copy)]
pub struct AttentionOptions {
    /// Query batches per cache batch (the K samples sharing one prefix).
    pub groups: usize,
    /// Logit scale, `head_dim^-½`.
    pub scale: f64,
    /// Return the probabilities.
    pub probs: bool,
    pub kernels: Kernels,
}

pub struct AttentionOutput {
    /// `[Bq, Sq, heads·head_dim]`.
    pub out: Tensor,
    /// `[Bq, heads, Sq, S_past + Sq]` when requested.
    pub probs: Option<Tensor>,
}

/// `softmax(q·kᵀ·scale + mask)·v` over `[past ; new]` keys.
///
/// - `q`: `[Bq, H, Sq, d]` with `Bq = Bc·groups`; query batch `b·groups + g` reads cache batch `b`;
/// - `new`: keys/values of the query tokens themselves, `[Bq, Hkv, Sq, d]`;
/// - `past`: optional cached block `[Bc, Hkv, Sp, d]`;
/// - `mask`: additive `[Bq, 1, Sq, Sp + Sq]` (0 or the reference's finite `big_neg`).
///
/// Head `n` uses kv head `n / (H / Hkv)`, as `repeat_kv` does.
pub fn attention(
    q: &Tensor,
    new: &KvBlock,
    past: Option<&KvBlock>,
    mask: Option<&Tensor>,
    opts: &AttentionOptions,
) -> Result<AttentionOutput> {
    let AttentionOptions {
        groups,
        scale,
        probs: want_probs,
        kernels,
    } = *opts;
    let (bq, h, sq, d) = q.dims4()?;
    let hkv = new.k.dim(1)?;
    let g = h / hkv;
    let sn = new.k.dim(2)?;
    let qg = q.reshape((bq, hkv, g * sq, d))?;
    let logits_new = bmm(&qg, &new.k, Nk)?.reshape((bq, h, sq, sn))?;
    let logits = match past {
        None => logits_new,
        Some(p) => {
            let bc = bq / groups;
            let sp = p.k.dim(2)?;
            // [Bc, groups, Hkv, g·Sq, d] → [Bc, Hkv, groups·g·Sq, d]: all samples of one cache
            // batch become rows of one product against the shared keys.
            let qp = q
                .reshape((bc, groups, hkv, g * sq, d))?
                .transpose(1, 2)?
                .contiguous()?
                .reshape((bc, hkv, groups * g * sq, d))?;
            let lp = bmm(&qp, &p.k, Nk)?
                .reshape((bc, hkv, groups, g * sq, sp))?
                .transpose(1, 2)?
                .contiguous()?
                .reshape((bq, h, sq, sp))?;
            Tensor::cat(&[&lp, &logits_new], 3)?
        }
    };
    // Logits, mask and softmax in f32 whatever the weights' dtype (as the references do).
    let mut logits = (logits.to_dtype(compute_dtype(q.dtype()))? * scale)?;
    if let Some(m) = mask {
        logits = logits.broadcast_add(&m.to_dtype(logits.dtype())?)?;
    }
    let probs_f32 = kernels.softmax_last(&logits)?;
    let probs = probs_f32.to_dtype(new.v.dtype())?;
    let out = match past {
        None => bmm(&probs.reshape((bq, hkv, g * sq, sn))?, &new.v, Kn)?,
        Some(p) => {
            let bc = bq / groups;
            let sp = p.k.dim(2)?;
            let pp = probs
                .narrow(3, 0, sp)?
                .reshape((bc, groups, hkv, g * sq, sp))?
                .transpose(1, 2)?
                .contiguous()?
                .reshape((bc, hkv, groups * g * sq, sp))?;
            let op = bmm(&pp, &p.v, Kn)?
                .reshape((bc, hkv, groups, g * sq, d))?
                .transpose(1, 2)?
                .contiguous()?
                .reshape((bq, hkv, g * sq, d))?;
            let pn = probs
                .narrow(3, sp, sn)?
                .contiguous()?
                .reshape((bq, hkv, g * sq, sn))?;
            (op + bmm(&pn, &new.v, Kn)?)?
        }
    };
    let out = out
        .reshape((bq, h, sq, d))?
        .transpose(1, 2)?
        .contiguous()?
        .reshape((bq, sq, h * d))?;
    Ok(AttentionOutput {
        out,
        probs: if want_probs { Some(probs_f32) } else { None },
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::norm::softmax_last;
    use candle_core::{DType, Device};

    fn opts(groups: usize, scale: f64, probs: bool) -> AttentionOptions {
        AttentionOptions {
            groups,
            scale,
            probs,
            kernels: Kernels::Differentiable,
        }
    }

    fn rand(shape: &[usize], seed: u64) -> Tensor {
        let n: usize = shape.iter().product();
        let mut s = seed
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        let v: Vec<f32> = (0..n)
            .map(|_| {
                s = s
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                ((s >> 33) as f32 / (1u64 << 31) as f32) - 0.5
            })
            .collect();
        Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
    }

    /// Plain attention over explicitly concatenated, explicitly repeated keys.
    fn reference(q: &Tensor, k: &Tensor, v: &Tensor, mask: &Tensor, scale: f64) -> Tensor {
        let h = q.dim(1).unwrap();
        let hkv = k.dim(1).unwrap();
        let rep = h / hkv;
        let k = Tensor::cat(&vec![k.unsqueeze(2).unwrap(); rep], 2)
            .unwrap()
            .reshape((k.dim(0).unwrap(), h, k.dim(2).unwrap(), k.dim(3).unwrap()))
            .unwrap();
        let v = Tensor::cat(&vec![v.unsqueeze(2).unwrap(); rep], 2)
            .unwrap()
            .reshape((v.dim(0).unwrap(), h, v.dim(2).unwrap(), v.dim(3).unwrap()))
            .unwrap();
        let l = (q.matmul(&k.t().unwrap()).unwrap() * scale)
            .unwrap()
            .broadcast_add(mask)
            .unwrap();
        let p = softmax_last(&l).unwrap();
        let (b, _, s, d) = q.dims4().unwrap();
        p.matmul(&v)
            .unwrap()
            .transpose(1, 2)
            .unwrap()
            .reshape((b, s, h * d))
            .unwrap()
    }

    fn max_diff(a: &Tensor, b: &Tensor) -> f32 {
        (a - b)
            .unwrap()
            .abs()
            .unwrap()
            .flatten_all()
            .unwrap()
            .max(0)
            .unwrap()
            .to_scalar::<f32>()
            .unwrap()
    }

    #[test]
    fn grouped_cached_attention_equals_explicit_concat() {
        let (bc, groups, h, hkv, sq, sp, d) = (2, 3, 4, 2, 5, 7, 8);
        let bq = bc * groups;
        let q = rand(&[bq, h, sq, d], 1);
        let new = KvBlock {
            k: rand(&[bq, hkv, sq, d], 2),
            v: rand(&[bq, hkv, sq, d], 3),
        };
        let past = KvBlock {
            k: rand(&[bc, hkv, sp, d], 4),
            v: rand(&[bc, hkv, sp, d], 5),
        };
        // Random 0 / big_neg mask with at least one open key per row.
        let m = rand(&[bq, 1, sq, sp + sq], 6);
        let m = m.ge(-0.3).unwrap().to_dtype(DType::F32).unwrap();
        let m = ((m - 1.0).unwrap() * 2.381_976_3e38).unwrap();
        let got = attention(&q, &new, Some(&past), Some(&m), &opts(groups, 0.3, true)).unwrap();
        // Reference: copy the cache per sample and concatenate.
        let idx: Vec<u32> = (0..bq as u32).map(|i| i / groups as u32).collect();
        let idx = Tensor::new(idx.as_slice(), &Device::Cpu).unwrap();
        let pk = past.k.index_select(&idx, 0).unwrap();
        let pv = past.v.index_select(&idx, 0).unwrap();
        let k = Tensor::cat(&[&pk, &new.k], 2).unwrap();
        let v = Tensor::cat(&[&pv, &new.v], 2).unwrap();
        let want = reference(&q, &k, &v, &m, 0.3);
        assert!(max_diff(&got.out, &want) < 1e-6);
        let probs = got.probs.unwrap();
        let sums = probs
            .sum(3)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        assert!(sums.iter().all(|s| (s - 1.0).abs() < 1e-5));
    }

    #[test]
    fn uncached_attention_equals_reference() {
        let (b, h, hkv, s, d) = (2, 8, 1, 6, 4);
        let q = rand(&[b, h, s, d], 11);
        let new = KvBlock {
            k: rand(&[b, hkv, s, d], 12),
            v: rand(&[b, hkv, s, d], 13),
        };
        let m = Tensor::zeros((b, 1, s, s), DType::F32, &Device::Cpu).unwrap();
        let got = attention(&q, &new, None, Some(&m), &opts(1, 0.5, false)).unwrap();
        let want = reference(&q, &new.k, &new.v, &m, 0.5);
        assert!(max_diff(&got.out, &want) < 1e-6);
    }
}

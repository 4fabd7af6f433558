//! Scaled dot-product attention from primitives, returning the probabilities on request,
//! with grouped (multi-/grouped-query) heads and an optional shared cached block.
//!
//! The cached block is what makes K samples cheap (paper §Uncertainty-Gated Action Prediction):
//! `groups` query batches share one cache batch, so the K action-expert samples read the same
//! prefix keys without copying them. Logits of the cached part and of the new part are
//! computed separately and joined before one softmax over all keys.

use candle_core::{CpuStorage, DType, Layout, Result, Storage, Tensor};
use rayon::prelude::*;

use super::gemm::{bmm, sgemm_into};
use super::kernels::Kernels;
use super::mkl::BLayout::{Kn, Nk};
use super::mkl::Strided;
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
    if kernels == Kernels::Fused
        && fused_enabled()
        && fused_applies(q, new, past, mask, opts.groups)
    {
        return fused_cpu(q, new, past, mask, opts);
    }
    let (bq, h, sq, d) = q.dims4()?;
    let logits = primitive_logits(q, new, past, groups)?;
    // Logits, mask and softmax in f32 whatever the weights' dtype (as the references do).
    let mut logits = (logits.to_dtype(compute_dtype(q.dtype()))? * scale)?;
    if let Some(m) = mask {
        logits = logits.broadcast_add(&m.to_dtype(logits.dtype())?)?;
    }
    let probs_f32 = kernels.softmax_last(&logits)?;
    let probs = probs_f32.to_dtype(new.v.dtype())?;
    let out = primitive_values(&probs, new, past, groups, (bq, h, sq, d))?;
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

/// The unscaled logits `q·kᵀ` of [`attention`]'s primitive path, `[Bq, H, Sq, Sp + Sq]`: the
/// cached keys' columns first, then the query tokens' own.
fn primitive_logits(
    q: &Tensor,
    new: &KvBlock,
    past: Option<&KvBlock>,
    groups: usize,
) -> Result<Tensor> {
    let (bq, h, sq, d) = q.dims4()?;
    let hkv = new.k.dim(1)?;
    let g = h / hkv;
    let sn = new.k.dim(2)?;
    let qg = q.reshape((bq, hkv, g * sq, d))?;
    let logits_new = bmm(&qg, &new.k, Nk)?.reshape((bq, h, sq, sn))?;
    let Some(p) = past else {
        return Ok(logits_new);
    };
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
    Tensor::cat(&[&lp, &logits_new], 3)
}

/// `probs·v` of [`attention`]'s primitive path, `[Bq, Hkv, g·Sq, d]` (heads grouped by kv
/// head): the cached values' part, shared by the `groups` query batches of a cache batch, plus
/// the query tokens' own. `(bq, h, sq, d)` are the queries' dimensions.
fn primitive_values(
    probs: &Tensor,
    new: &KvBlock,
    past: Option<&KvBlock>,
    groups: usize,
    (bq, h, sq, d): (usize, usize, usize, usize),
) -> Result<Tensor> {
    let hkv = new.k.dim(1)?;
    let g = h / hkv;
    let sn = new.k.dim(2)?;
    let Some(p) = past else {
        return bmm(&probs.reshape((bq, hkv, g * sq, sn))?, &new.v, Kn);
    };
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
    op + bmm(&pn, &new.v, Kn)?
}

/// `ATVLA_ATTENTION=primitive` keeps inference on the primitive path (A/B comparisons).
fn fused_enabled() -> bool {
    static ON: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *ON.get_or_init(|| std::env::var("ATVLA_ATTENTION").map_or(true, |v| v != "primitive"))
}

/// Whether [`fused_cpu`] can run this call: every operand f32 on the CPU, in the shapes
/// [`attention`] documents (a mask broadcast otherwise takes the primitive path).
fn fused_applies(
    q: &Tensor,
    new: &KvBlock,
    past: Option<&KvBlock>,
    mask: Option<&Tensor>,
    groups: usize,
) -> bool {
    let mut ts = vec![q, &new.k, &new.v];
    if let Some(p) = past {
        ts.extend([&p.k, &p.v]);
    }
    ts.extend(mask);
    let f32_cpu = ts
        .iter()
        .all(|t| super::paths::fast_cpu(t.device()) && t.dtype() == DType::F32 && t.rank() == 4);
    if !f32_cpu {
        return false;
    }
    let (qd, kd) = (q.dims(), new.k.dims());
    let (bq, h, sq, d) = (qd[0], qd[1], qd[2], qd[3]);
    let hkv = kd[1];
    let heads_ok = hkv > 0 && h % hkv == 0 && kd == [bq, hkv, sq, d] && new.v.dims() == kd;
    let sp = past.map_or(0, |p| p.k.dims()[2]);
    let past_ok = past.is_none_or(|p| {
        groups > 0
            && bq % groups == 0
            && p.k.dims() == [bq / groups, hkv, sp, d]
            && p.v.dims() == p.k.dims()
    });
    let mask_ok = mask.is_none_or(|m| m.dims() == [bq, 1, sq, sp + sq]);
    heads_ok && past_ok && mask_ok
}

/// The f32 values of a contiguous CPU tensor.
fn f32_values<'a>(storage: &'a Storage, layout: &Layout) -> Result<&'a [f32]> {
    match (storage, layout.contiguous_offsets()) {
        (Storage::Cpu(CpuStorage::F32(v)), Some((s, e))) => Ok(&v[s..e]),
        _ => Err(candle_core::Error::Msg(
            "fused attention: contiguous f32 CPU operand expected".into(),
        )),
    }
}

/// The sizes of one [`fused_cpu`] call, as [`fused_applies`] checked them, and where its
/// blocks lie in the row-major buffers.
#[derive(Debug, Clone, Copy)]
struct FusedDims {
    bq: usize,
    h: usize,
    sq: usize,
    d: usize,
    /// Kv heads, and the query heads sharing each.
    hkv: usize,
    g: usize,
    /// Query batches per cache batch, and cache batches (`bq` without a cache).
    groups: usize,
    bc: usize,
    /// Cached keys, the query tokens' own keys, and both (`sp + sn`, a logits row).
    sp: usize,
    sn: usize,
    st: usize,
}

impl FusedDims {
    fn of(q: &Tensor, new: &KvBlock, past: Option<&KvBlock>, groups: usize) -> Result<Self> {
        let (bq, h, sq, d) = q.dims4()?;
        let (hkv, sn) = (new.k.dim(1)?, new.k.dim(2)?);
        let groups = groups.max(1);
        let (sp, bc) = match past {
            Some(p) => (p.k.dim(2)?, p.k.dim(0)?),
            None => (0, bq),
        };
        Ok(Self {
            bq,
            h,
            sq,
            d,
            hkv,
            g: h / hkv,
            groups,
            bc,
            sp,
            sn,
            st: sp + sn,
        })
    }

    /// Rows of one query block: the `g` heads of one kv head over every query.
    #[inline]
    fn rows(&self) -> usize {
        self.g * self.sq
    }

    /// The first row of query block (query batch `qb`, kv head `j`) in a `[Bq, H, Sq, ·]`
    /// buffer.
    #[inline]
    fn block_row(&self, qb: usize, j: usize) -> usize {
        (qb * self.h + j * self.g) * self.sq
    }

    /// The products against the cache, each (first query batch, kv head or cache batch,
    /// rows). With one kv head (π0), the query blocks of all samples of a cache batch are
    /// adjacent rows (`[groups, H, Sq]`): one product against the shared keys serves them all.
    fn past_blocks(&self) -> Vec<(usize, usize, usize)> {
        let (groups, rows, hkv) = (self.groups, self.rows(), self.hkv);
        if hkv == 1 {
            (0..self.bc)
                .map(|b| (b * groups, b, groups * rows))
                .collect()
        } else {
            (0..self.bq)
                .flat_map(|qb| (0..hkv).map(move |j| (qb, j, rows)))
                .collect()
        }
    }

    /// A cache product's offsets: of its query rows (and output rows), of its cache
    /// keys/values, of its logits rows.
    #[inline]
    fn past_at(&self, &(qb, x, _): &(usize, usize, usize)) -> (usize, usize, usize) {
        let (j, b) = if self.hkv == 1 {
            (0, x)
        } else {
            (x, qb / self.groups)
        };
        let row0 = self.block_row(qb, j);
        (
            row0 * self.d,
            (b * self.hkv + j) * self.sp * self.d,
            row0 * self.st,
        )
    }
}

/// A row-major operand with leading dimension `ld`.
#[inline]
fn plain(data: &[f32], ld: usize) -> Strided<'_> {
    Strided {
        data,
        ld,
        trans: false,
    }
}

/// A row-major operand with leading dimension `ld`, read transposed.
#[inline]
fn transposed(data: &[f32], ld: usize) -> Strided<'_> {
    Strided {
        data,
        ld,
        trans: true,
    }
}

/// An MKL failure as candle's error.
fn mkl_err(e: super::mkl::MklError) -> candle_core::Error {
    candle_core::Error::Msg(e.to_string())
}

/// `q·kᵀ` straight into `logits` `[Bq, H, Sq, St]`: the cache's columns (`pk`, one product
/// per entry of `blocks`), then each query block's own keys (`nk`) beside them.
fn fused_logits(
    dm: &FusedDims,
    blocks: &[(usize, usize, usize)],
    qv: &[f32],
    pk: Option<&[f32]>,
    nk: &[f32],
    logits: &mut [f32],
) -> Result<()> {
    let (d, sp, sn, st) = (dm.d, dm.sp, dm.sn, dm.st);
    if let Some(pk) = pk {
        for blk in blocks {
            let (q0, c0, l0) = dm.past_at(blk);
            let (q_blk, k_blk) = (plain(&qv[q0..], d), transposed(&pk[c0..], d));
            sgemm_into((blk.2, sp, d), q_blk, k_blk, 0.0, &mut logits[l0..], st)
                .map_err(mkl_err)?;
        }
    }
    for qb in 0..dm.bq {
        for j in 0..dm.hkv {
            let row0 = dm.block_row(qb, j);
            let q_blk = plain(&qv[row0 * d..], d);
            let l0 = row0 * st;
            let k_blk = transposed(&nk[(qb * dm.hkv + j) * sn * d..], d);
            sgemm_into(
                (dm.rows(), sn, d),
                q_blk,
                k_blk,
                0.0,
                &mut logits[l0 + sp..],
                st,
            )
            .map_err(mkl_err)?;
        }
    }
    Ok(())
}

/// One logits row scaled, its mask row added, then replaced by its softmax (max-subtracted),
/// in place.
#[inline]
fn softmax_row(row: &mut [f32], mask: Option<&[f32]>, scale: f32) {
    let mut max = f32::NEG_INFINITY;
    for (i, x) in row.iter_mut().enumerate() {
        *x = *x * scale + mask.map_or(0.0, |m| m[i]);
        max = max.max(*x);
    }
    let mut sum = 0f32;
    for x in row.iter_mut() {
        *x = (*x - max).exp();
        sum += *x;
    }
    let inv = 1.0 / sum;
    for x in row.iter_mut() {
        *x *= inv;
    }
}

/// `P_past·V_past + P_new·V_new` per query block into `o` `[Bq, H, Sq, d]`, the
/// probabilities read from `probs` where the two key blocks' logits were (strided, no
/// concatenation).
fn fused_values(
    dm: &FusedDims,
    blocks: &[(usize, usize, usize)],
    probs: &[f32],
    pv: Option<&[f32]>,
    nv: &[f32],
    o: &mut [f32],
) -> Result<()> {
    let (d, sp, sn, st) = (dm.d, dm.sp, dm.sn, dm.st);
    if let Some(pv) = pv {
        for blk in blocks {
            let (o0, c0, l0) = dm.past_at(blk);
            let (p_blk, v_blk) = (plain(&probs[l0..], st), plain(&pv[c0..], d));
            sgemm_into((blk.2, d, sp), p_blk, v_blk, 0.0, &mut o[o0..], d).map_err(mkl_err)?;
        }
    }
    // The new keys' part adds to the cache's, or is the whole output without a cache.
    let beta = if pv.is_some() { 1.0 } else { 0.0 };
    for qb in 0..dm.bq {
        for j in 0..dm.hkv {
            let row0 = dm.block_row(qb, j);
            let (l0, o0) = (row0 * st, row0 * d);
            let v_blk = plain(&nv[(qb * dm.hkv + j) * sn * d..], d);
            let p_blk = plain(&probs[l0 + sp..], st);
            sgemm_into((dm.rows(), d, sn), p_blk, v_blk, beta, &mut o[o0..], d).map_err(mkl_err)?;
        }
    }
    Ok(())
}

/// One output row `[H·d]` (query batch `qb`, query `s`) gathered from `o` `[Bq, H, Sq, d]`.
#[inline]
fn heads_last_row(dm: &FusedDims, row: &mut [f32], o: &[f32], qb: usize, s: usize) {
    let (h, sq, d) = (dm.h, dm.sq, dm.d);
    for (hh, dst) in row.chunks_mut(d).enumerate() {
        let src = ((qb * h + hh) * sq + s) * d;
        dst.copy_from_slice(&o[src..src + d]);
    }
}

/// [`attention`] for inference on the CPU in f32, with no intermediate tensors. Each query
/// block (one query batch, the `g` heads of one kv head) multiplies the shared cache's keys
/// and its own keys straight into one logits buffer `[Bq, H, Sq, Sp + Sq]`; scale, mask and
/// softmax run in one pass per row; the probabilities multiply the values in place of the
/// two key blocks (strided GEMMs, no concatenation); one copy puts heads last. The
/// primitive path does the same in ~15 candle ops per layer, each a full pass and a fresh
/// buffer; this saves 5–10 % of an action-expert step at K = 1 and 1–3 % at K = 4 on 2 AVX2
/// cores (`examples/expert_step.rs` with and without `ATVLA_ATTENTION=primitive`), where the
/// products dominate. No gradient: reached through [`Kernels::Fused`] only.
fn fused_cpu(
    q: &Tensor,
    new: &KvBlock,
    past: Option<&KvBlock>,
    mask: Option<&Tensor>,
    opts: &AttentionOptions,
) -> Result<AttentionOutput> {
    // Shapes as `fused_applies` checked them.
    let dm = FusedDims::of(q, new, past, opts.groups)?;
    let (bq, h, sq, d, st) = (dm.bq, dm.h, dm.sq, dm.d, dm.st);
    // `contiguous` is a cheap clone for the (usual) contiguous operand.
    let (q, nk, nv) = (q.contiguous()?, new.k.contiguous()?, new.v.contiguous()?);
    let (pk, pv) = match past {
        Some(p) => (Some(p.k.contiguous()?), Some(p.v.contiguous()?)),
        None => (None, None),
    };
    let mask = mask.map(Tensor::contiguous).transpose()?;
    let (qs, ql) = q.storage_and_layout();
    let (nks, nkl) = nk.storage_and_layout();
    let (nvs, nvl) = nv.storage_and_layout();
    let (qv, nkv, nvv) = (
        f32_values(&qs, ql)?,
        f32_values(&nks, nkl)?,
        f32_values(&nvs, nvl)?,
    );
    let pk_g = pk.as_ref().map(|t| t.storage_and_layout());
    let pv_g = pv.as_ref().map(|t| t.storage_and_layout());
    let pkv = pk_g.as_ref().map(|(s, l)| f32_values(s, l)).transpose()?;
    let pvv = pv_g.as_ref().map(|(s, l)| f32_values(s, l)).transpose()?;
    let mask_g = mask.as_ref().map(|t| t.storage_and_layout());
    let maskv = mask_g.as_ref().map(|(s, l)| f32_values(s, l)).transpose()?;

    let mut logits = vec![0f32; bq * h * sq * st];
    let mut o = vec![0f32; bq * h * sq * d];
    let past_blocks = dm.past_blocks();
    // Logits: the cache's columns, then each query block's own keys.
    fused_logits(&dm, &past_blocks, qv, pkv, nkv, &mut logits)?;
    // Scale, mask and softmax in one pass per row; row r is (query batch, head, query).
    let scale = opts.scale as f32;
    logits.par_chunks_mut(st).enumerate().for_each(|(r, row)| {
        let (qb, s) = (r / (h * sq), r % sq);
        let m = maskv.map(|m| &m[(qb * sq + s) * st..(qb * sq + s + 1) * st]);
        softmax_row(row, m, scale);
    });
    // Outputs: P_past·V_past + P_new·V_new per query block, `[Bq, H, Sq, d]`.
    fused_values(&dm, &past_blocks, &logits, pvv, nvv, &mut o)?;
    // Heads last: `[Bq, H, Sq, d]` → `[Bq, Sq, H·d]`.
    let mut out = vec![0f32; bq * sq * h * d];
    out.par_chunks_mut(h * d).enumerate().for_each(|(r, row)| {
        heads_last_row(&dm, row, &o, r / sq, r % sq);
    });
    let dev = q.device();
    let out = Tensor::from_vec(out, (bq, sq, h * d), dev)?;
    let probs = if opts.probs {
        Some(Tensor::from_vec(logits, (bq, h, sq, st), dev)?)
    } else {
        None
    };
    Ok(AttentionOutput { out, probs })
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

    /// The fused inference kernel against the primitive path: grouped heads (2 kv heads) and
    /// one kv head (the merged-samples route), with and without a cache, probabilities too.
    /// Tolerance 1e-6 absolute: the two differ only in summation order.
    #[test]
    fn fused_kernel_equals_primitives() {
        let fused = |g: usize, p: bool| AttentionOptions {
            kernels: Kernels::Fused,
            ..opts(g, 0.3, p)
        };
        for (bc, groups, h, hkv, sq, sp, d) in [(2, 3, 4, 2, 5, 7, 8), (1, 4, 8, 1, 6, 9, 16)] {
            let bq = bc * groups;
            let q = rand(&[bq, h, sq, d], 21);
            let new = KvBlock {
                k: rand(&[bq, hkv, sq, d], 22),
                v: rand(&[bq, hkv, sq, d], 23),
            };
            let past = KvBlock {
                k: rand(&[bc, hkv, sp, d], 24),
                v: rand(&[bc, hkv, sp, d], 25),
            };
            let m = rand(&[bq, 1, sq, sp + sq], 26).ge(-0.3).unwrap();
            let m = ((m.to_dtype(DType::F32).unwrap() - 1.0).unwrap() * 2.381_976_3e38).unwrap();
            // The fused kernel really runs (else this compares the primitive path with itself).
            assert!(fused_applies(&q, &new, Some(&past), Some(&m), groups));
            assert!(fused_applies(&q, &new, None, None, 1));
            let want =
                attention(&q, &new, Some(&past), Some(&m), &opts(groups, 0.3, true)).unwrap();
            let got = attention(&q, &new, Some(&past), Some(&m), &fused(groups, true)).unwrap();
            assert!(max_diff(&got.out, &want.out) < 1e-6, "cached, hkv {hkv}");
            let (gp, wp) = (got.probs.unwrap(), want.probs.unwrap());
            assert!(max_diff(&gp, &wp) < 1e-6, "cached probs, hkv {hkv}");
            // Uncached (a prefill): one query batch per key batch, no mask.
            let want = attention(&q, &new, None, None, &opts(1, 0.3, false)).unwrap();
            let got = attention(&q, &new, None, None, &fused(1, false)).unwrap();
            assert!(max_diff(&got.out, &want.out) < 1e-6, "uncached, hkv {hkv}");
            assert!(got.probs.is_none());
        }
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

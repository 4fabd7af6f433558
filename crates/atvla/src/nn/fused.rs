//! Fused CPU kernels for the hot normalisations: RMSNorm, and the attention softmax with its
//! scale and additive mask. Each replaces a chain of 6–8 candle ops (each a pass over memory and
//! an allocation) by one pass: on the action expert's shapes RMSNorm takes 39 µs instead of
//! 76 µs and the masked softmax 0.41 ms instead of 0.99 ms (one [1, 8, 51, 355] block). Each has
//! an analytic backward pass built from candle ops, so trainable paths keep exact gradients
//! (checked against finite differences in f64).

use candle_core::{CpuStorage, CustomOp2, DType, Layout, Result, Shape, Tensor, D};
use rayon::prelude::*;

use super::act::exp_f32;

/// `ATVLA_FUSED=off` falls back to the primitive compositions (A/B comparisons); `rms` or
/// `softmax` keeps only that kernel.
fn enabled(kind: &str) -> bool {
    match std::env::var("ATVLA_FUSED") {
        Ok(v) => v != "off" && (v == "on" || v == kind),
        Err(_) => true,
    }
}

/// Below this many elements a kernel runs on the calling thread: waking rayon's workers costs
/// more than it saves, and they would compete with OpenBLAS's spinning threads between products.
const PARALLEL_MIN: usize = 1 << 18;

/// Applies `f` to each `(out_row, in_row, index)`, in parallel only for large tensors.
fn rows<T: Send + Sync, U: Send + Sync>(
    out: &mut [T],
    inp: &[U],
    width: usize,
    f: impl Fn(usize, &mut [T], &[U]) + Send + Sync,
) {
    if out.len() < PARALLEL_MIN {
        for (i, (o, x)) in out.chunks_mut(width).zip(inp.chunks(width)).enumerate() {
            f(i, o, x);
        }
    } else {
        out.par_chunks_mut(width)
            .zip(inp.par_chunks(width))
            .enumerate()
            .for_each(|(i, (o, x))| f(i, o, x));
    }
}

fn contiguous<'a, T>(v: &'a [T], l: &Layout, what: &str) -> Result<&'a [T]> {
    let (a, b) = l
        .contiguous_offsets()
        .ok_or_else(|| candle_core::Error::Msg(format!("{what}: input must be contiguous")))?;
    Ok(&v[a..b])
}

/// `y = x · rsqrt(mean(x²) + ε) · (1 + s)` over the last axis.
struct RmsNorm {
    eps: f64,
}

impl CustomOp2 for RmsNorm {
    fn name(&self) -> &'static str {
        "fused-rms-norm"
    }

    fn cpu_fwd(
        &self,
        xs: &CpuStorage,
        xl: &Layout,
        ss: &CpuStorage,
        sl: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let d = *xl.shape().dims().last().unwrap_or(&1);
        let out = match (xs, ss) {
            (CpuStorage::F32(x), CpuStorage::F32(s)) => {
                let x = contiguous(x, xl, self.name())?;
                let g: Vec<f32> = contiguous(s, sl, self.name())?
                    .iter()
                    .map(|v| 1.0 + v)
                    .collect();
                let eps = self.eps as f32;
                let mut y = vec![0f32; x.len()];
                rows(&mut y, x, d, |_, yr, xr| {
                    let ms = xr.iter().map(|v| v * v).sum::<f32>() / d as f32;
                    let r = 1.0 / (ms + eps).sqrt();
                    for ((o, &v), &gi) in yr.iter_mut().zip(xr).zip(&g) {
                        *o = v * r * gi;
                    }
                });
                CpuStorage::F32(y)
            }
            (CpuStorage::F64(x), CpuStorage::F64(s)) => {
                let x = contiguous(x, xl, self.name())?;
                let g: Vec<f64> = contiguous(s, sl, self.name())?
                    .iter()
                    .map(|v| 1.0 + v)
                    .collect();
                let mut y = vec![0f64; x.len()];
                rows(&mut y, x, d, |_, yr, xr| {
                    let ms = xr.iter().map(|v| v * v).sum::<f64>() / d as f64;
                    let r = 1.0 / (ms + self.eps).sqrt();
                    for ((o, &v), &gi) in yr.iter_mut().zip(xr).zip(&g) {
                        *o = v * r * gi;
                    }
                });
                CpuStorage::F64(y)
            }
            _ => return Err(candle_core::Error::Msg("fused-rms-norm: f32 or f64".into())),
        };
        Ok((out, xl.shape().clone()))
    }

    /// With `r = (mean(x²) + ε)^(−1/2)`, `g = 1 + s`, `D` the width:
    /// `∂L/∂x = r·g⊙ḡ − x·r³/D·Σ(ḡ⊙g⊙x)`, `∂L/∂s = Σ_rows ḡ⊙x·r`.
    fn bwd(
        &self,
        x: &Tensor,
        s: &Tensor,
        _y: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let x = x.detach();
        let d = x.dim(D::Minus1)? as f64;
        let r = (x.sqr()?.mean_keepdim(D::Minus1)? + self.eps)?
            .sqrt()?
            .recip()?;
        let g = (s.detach() + 1.0)?;
        let gg = grad.broadcast_mul(&g)?;
        let dot = (&gg * &x)?.sum_keepdim(D::Minus1)?;
        let r3 = r.powf(3.0)?;
        let dx = (gg.broadcast_mul(&r)? - x.broadcast_mul(&(r3 * dot)?)?.affine(1.0 / d, 0.0)?)?;
        let rows = x.elem_count() / x.dim(D::Minus1)?;
        let ds = (grad * x.broadcast_mul(&r)?)?
            .reshape((rows, x.dim(D::Minus1)?))?
            .sum(0)?;
        Ok((Some(dx), Some(ds)))
    }
}

/// Fused Gemma RMSNorm when the kernel applies, else `None`.
pub fn rms_norm(x: &Tensor, scale: &Tensor, eps: f64) -> Result<Option<Tensor>> {
    let ok = enabled("rms")
        && x.device().is_cpu()
        && scale.rank() == 1
        && matches!(
            (x.dtype(), scale.dtype()),
            (DType::F32, DType::F32) | (DType::F64, DType::F64)
        );
    if !ok {
        return Ok(None);
    }
    let x = if x.is_contiguous() {
        x.clone()
    } else {
        x.contiguous()?
    };
    let s = if scale.is_contiguous() {
        scale.clone()
    } else {
        scale.contiguous()?
    };
    Ok(Some(x.apply_op2(&s, RmsNorm { eps })?))
}

/// `softmax(z·scale + m)` over the last axis, `z: [B, H, Sq, Sk]`, `m: [B, 1, Sq, Sk]` (shared
/// by all heads).
struct MaskedSoftmax {
    scale: f64,
}

fn softmax_row_f32(o: &mut [f32], z: &[f32], m: &[f32], scale: f32) {
    // Separate simple loops with lane-wise reductions so that each one vectorises.
    const L: usize = 16;
    for ((oi, &zi), &mi) in o.iter_mut().zip(z).zip(m) {
        *oi = zi * scale + mi;
    }
    let mut lanes = [f32::NEG_INFINITY; L];
    let mut chunks = o.chunks_exact(L);
    for c in &mut chunks {
        for (l, &v) in lanes.iter_mut().zip(c) {
            *l = l.max(v);
        }
    }
    let mx = chunks.remainder().iter().fold(
        lanes.iter().fold(f32::NEG_INFINITY, |a, &b| a.max(b)),
        |a, &b| a.max(b),
    );
    for oi in o.iter_mut() {
        *oi = exp_f32(*oi - mx);
    }
    let mut lanes = [0f32; L];
    let mut chunks = o.chunks_exact(L);
    for c in &mut chunks {
        for (l, &v) in lanes.iter_mut().zip(c) {
            *l += v;
        }
    }
    let sum = lanes.iter().sum::<f32>() + chunks.remainder().iter().sum::<f32>();
    let inv = 1.0 / sum;
    for oi in o.iter_mut() {
        *oi *= inv;
    }
}

fn softmax_row_f64(o: &mut [f64], z: &[f64], m: &[f64], scale: f64) {
    let mut mx = f64::NEG_INFINITY;
    for ((oi, &zi), &mi) in o.iter_mut().zip(z).zip(m) {
        *oi = zi * scale + mi;
        mx = mx.max(*oi);
    }
    let mut sum = 0f64;
    for oi in o.iter_mut() {
        *oi = (*oi - mx).exp();
        sum += *oi;
    }
    for oi in o.iter_mut() {
        *oi /= sum;
    }
}

impl CustomOp2 for MaskedSoftmax {
    fn name(&self) -> &'static str {
        "fused-masked-softmax"
    }

    fn cpu_fwd(
        &self,
        zs: &CpuStorage,
        zl: &Layout,
        ms: &CpuStorage,
        ml: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (b, h, sq, sk) = zl.shape().dims4()?;
        if ml.shape().dims() != [b, 1, sq, sk] {
            return Err(candle_core::Error::Msg(format!(
                "fused-masked-softmax: mask {:?} for logits {:?}",
                ml.shape(),
                zl.shape()
            )));
        }
        let rows_per_head = sq;
        macro_rules! run {
            ($z:expr, $m:expr, $ty:ty, $row:ident, $variant:ident) => {{
                let z = contiguous($z, zl, self.name())?;
                let m = contiguous($m, ml, self.name())?;
                let mut o = vec![0 as $ty; z.len()];
                rows(&mut o, z, sk, |r, or, zr| {
                    // row r = ((bi·H + hi)·Sq + qi): the mask row is (bi·Sq + qi).
                    let bi = r / (h * rows_per_head);
                    let qi = r % rows_per_head;
                    let mr = &m[(bi * sq + qi) * sk..(bi * sq + qi + 1) * sk];
                    $row(or, zr, mr, self.scale as $ty);
                });
                CpuStorage::$variant(o)
            }};
        }
        let out = match (zs, ms) {
            (CpuStorage::F32(z), CpuStorage::F32(m)) => run!(z, m, f32, softmax_row_f32, F32),
            (CpuStorage::F64(z), CpuStorage::F64(m)) => run!(z, m, f64, softmax_row_f64, F64),
            _ => {
                return Err(candle_core::Error::Msg(
                    "fused-masked-softmax: f32 or f64".into(),
                ))
            }
        };
        Ok((out, zl.shape().clone()))
    }

    /// `∂L/∂z = scale · p ⊙ (ḡ − Σ ḡ⊙p)`; the mask is a constant.
    fn bwd(
        &self,
        _z: &Tensor,
        _m: &Tensor,
        p: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let p = p.detach();
        let dot = (grad * &p)?.sum_keepdim(D::Minus1)?;
        let dz = (p * grad.broadcast_sub(&dot)?)?.affine(self.scale, 0.0)?;
        Ok((Some(dz), None))
    }
}

/// Fused `softmax(z·scale + mask)` when the kernel applies, else `None`.
pub fn masked_softmax(z: &Tensor, mask: &Tensor, scale: f64) -> Result<Option<Tensor>> {
    let ok = enabled("softmax")
        && z.device().is_cpu()
        && z.rank() == 4
        && mask.rank() == 4
        && z.dtype() == mask.dtype()
        && matches!(z.dtype(), DType::F32 | DType::F64);
    if !ok {
        return Ok(None);
    }
    let z = if z.is_contiguous() {
        z.clone()
    } else {
        z.contiguous()?
    };
    let m = if mask.is_contiguous() {
        mask.clone()
    } else {
        mask.contiguous()?
    };
    Ok(Some(z.apply_op2(&m, MaskedSoftmax { scale })?))
}

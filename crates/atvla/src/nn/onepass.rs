//! One-pass CPU kernels, with their exact backward passes, for the differentiable path's
//! softmax, Gemma RMSNorm and LayerNorm.
//!
//! Built from candle primitives, a softmax is five ops forward (max, subtract, exp, sum,
//! divide) and about ten backward, each allocating a full-size result and each, at the demo's
//! sizes, costing more in dispatch than in arithmetic; RMSNorm is nine forward, LayerNorm ten.
//! These run one pass over each row forward and one backward (f32 and f64 contiguous inputs on
//! the CPU; the callers in [`super::norm`] fall back to the primitives elsewhere). f64 keeps the
//! finite-difference gradient checks meaningful; the equality tests below hold them to the
//! primitive forms.

use candle_core::{CpuStorage, CustomOp1, CustomOp2, CustomOp3, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

use super::act::exp_f32;
use super::wide;

/// Rows handed to one thread at a time (enough work to amortise the split).
const ROW_CHUNK_ELEMS: usize = 8192;

fn err(op: &str, m: &str) -> candle_core::Error {
    candle_core::Error::Msg(format!("{op}: {m}"))
}

pub(crate) fn contiguous<'a, T>(v: &'a [T], l: &Layout, op: &str) -> Result<&'a [T]> {
    let (s, e) = l
        .contiguous_offsets()
        .ok_or_else(|| err(op, "operands must be contiguous"))?;
    Ok(&v[s..e])
}

/// Runs `f32s` or `f64s` on the contiguous slices of operands of one dtype (f32 or f64).
pub(crate) fn map2(
    op: &str,
    (a, la): (&CpuStorage, &Layout),
    (b, lb): (&CpuStorage, &Layout),
    f32s: impl FnOnce(&[f32], &[f32]) -> Vec<f32>,
    f64s: impl FnOnce(&[f64], &[f64]) -> Vec<f64>,
) -> Result<CpuStorage> {
    Ok(match (a, b) {
        (CpuStorage::F32(a), CpuStorage::F32(b)) => {
            CpuStorage::F32(f32s(contiguous(a, la, op)?, contiguous(b, lb, op)?))
        }
        (CpuStorage::F64(a), CpuStorage::F64(b)) => {
            CpuStorage::F64(f64s(contiguous(a, la, op)?, contiguous(b, lb, op)?))
        }
        _ => return Err(err(op, "f32 or f64 operands of one dtype expected")),
    })
}

/// [`map2`] for three operands.
fn map3(
    op: &str,
    (a, la): (&CpuStorage, &Layout),
    (b, lb): (&CpuStorage, &Layout),
    (c, lc): (&CpuStorage, &Layout),
    f32s: impl FnOnce(&[f32], &[f32], &[f32]) -> Vec<f32>,
    f64s: impl FnOnce(&[f64], &[f64], &[f64]) -> Vec<f64>,
) -> Result<CpuStorage> {
    Ok(match (a, b, c) {
        (CpuStorage::F32(a), CpuStorage::F32(b), CpuStorage::F32(c)) => CpuStorage::F32(f32s(
            contiguous(a, la, op)?,
            contiguous(b, lb, op)?,
            contiguous(c, lc, op)?,
        )),
        (CpuStorage::F64(a), CpuStorage::F64(b), CpuStorage::F64(c)) => CpuStorage::F64(f64s(
            contiguous(a, la, op)?,
            contiguous(b, lb, op)?,
            contiguous(c, lc, op)?,
        )),
        _ => return Err(err(op, "f32 or f64 operands of one dtype expected")),
    })
}

fn last_dim(l: &Layout) -> usize {
    *l.shape().dims().last().unwrap_or(&1)
}

/// Rows per parallel chunk for rows of `n` elements.
fn rows_per_chunk(n: usize) -> usize {
    (ROW_CHUNK_ELEMS / n.max(1)).max(1)
}

/// The float arithmetic the kernels need, for f32 and f64.
trait Float:
    Copy
    + Send
    + Sync
    + PartialOrd
    + std::ops::Add<Output = Self>
    + std::ops::Sub<Output = Self>
    + std::ops::Mul<Output = Self>
    + std::ops::Div<Output = Self>
    + std::iter::Sum
{
    const ZERO: Self;
    const ONE: Self;
    fn exp(self) -> Self;
    fn sqrt(self) -> Self;
    fn from_f64(v: f64) -> Self;
    /// The row reductions: f32 over eight interleaved lanes ([`super::wide`]), f64 in order.
    fn row_max(x: &[Self]) -> Self;
    fn row_sum(x: &[Self]) -> Self;
    fn row_dot(a: &[Self], b: &[Self]) -> Self;
}

impl Float for f32 {
    const ZERO: Self = 0.0;
    const ONE: Self = 1.0;
    fn exp(self) -> Self {
        exp_f32(self)
    }
    fn sqrt(self) -> Self {
        f32::sqrt(self)
    }
    fn from_f64(v: f64) -> Self {
        v as f32
    }
    #[inline(always)]
    fn row_max(x: &[Self]) -> Self {
        wide::max_f32(x)
    }
    #[inline(always)]
    fn row_sum(x: &[Self]) -> Self {
        wide::sum_f32(x)
    }
    #[inline(always)]
    fn row_dot(a: &[Self], b: &[Self]) -> Self {
        wide::dot_f32(a, b)
    }
}

impl Float for f64 {
    const ZERO: Self = 0.0;
    const ONE: Self = 1.0;
    fn exp(self) -> Self {
        f64::exp(self)
    }
    fn sqrt(self) -> Self {
        f64::sqrt(self)
    }
    fn from_f64(v: f64) -> Self {
        v
    }
    fn row_max(x: &[Self]) -> Self {
        x.iter()
            .copied()
            .fold(x[0], |a, b| if b > a { b } else { a })
    }
    fn row_sum(x: &[Self]) -> Self {
        x.iter().copied().sum()
    }
    fn row_dot(a: &[Self], b: &[Self]) -> Self {
        a.iter().zip(b).map(|(&u, &v)| u * v).sum()
    }
}

// ---------------------------------------------------------------------------------------------
// Softmax over the last axis.

/// `y = exp(x − max x) / Σ exp(x − max x)` per row. The max is a constant of the backward (as
/// in the primitive form, which detaches it): the result is shift-invariant, so the gradient is
/// the softmax Jacobian's, `dx = y ⊙ (g − Σ g ⊙ y)`.
struct Softmax;

fn softmax_rows<T: Float>(x: &[T], n: usize) -> Vec<T> {
    let mut y = vec![T::ZERO; x.len()];
    if n == 0 || x.is_empty() {
        return y;
    }
    let rows = rows_per_chunk(n);
    y.par_chunks_mut(rows * n)
        .zip(x.par_chunks(rows * n))
        .for_each(|(yc, xc)| softmax_chunk_wide(yc, xc, n));
    y
}

/// [`softmax_chunk`] compiled with AVX2 where the CPU has it ([`super::wide`]; a closure
/// handed to `wide` was not inlined into it here, so the body is instantiated there by name).
fn softmax_chunk_wide<T: Float>(yc: &mut [T], xc: &[T], n: usize) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        #[target_feature(enable = "avx2")]
        unsafe fn avx2<T: Float>(yc: &mut [T], xc: &[T], n: usize) {
            softmax_chunk(yc, xc, n)
        }
        // SAFETY: the CPU has AVX2 (checked just above).
        return unsafe { avx2(yc, xc, n) };
    }
    softmax_chunk(yc, xc, n)
}

#[inline(always)]
fn softmax_chunk<T: Float>(yc: &mut [T], xc: &[T], n: usize) {
    for (yr, xr) in yc.chunks_exact_mut(n).zip(xc.chunks_exact(n)) {
        let m = T::row_max(xr);
        for (o, &v) in yr.iter_mut().zip(xr) {
            *o = (v - m).exp();
        }
        let s = T::row_sum(yr);
        for o in yr.iter_mut() {
            *o = *o / s;
        }
    }
}

impl CustomOp1 for Softmax {
    fn name(&self) -> &'static str {
        "softmax-last-onepass"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let n = last_dim(l);
        let out = match s {
            CpuStorage::F32(v) => CpuStorage::F32(softmax_rows(contiguous(v, l, self.name())?, n)),
            CpuStorage::F64(v) => CpuStorage::F64(softmax_rows(contiguous(v, l, self.name())?, n)),
            _ => return Err(err(self.name(), "f32 or f64 input expected")),
        };
        Ok((out, l.shape().clone()))
    }

    fn bwd(&self, _arg: &Tensor, res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        Ok(Some(
            res.detach()
                .apply_op2_no_bwd(&grad.contiguous()?, &SoftmaxBwd)?,
        ))
    }
}

/// `dx = y ⊙ (g − Σ g ⊙ y)` per row.
struct SoftmaxBwd;

fn softmax_bwd_rows<T: Float>(y: &[T], g: &[T], n: usize) -> Vec<T> {
    let mut dx = vec![T::ZERO; y.len()];
    if n == 0 || y.is_empty() {
        return dx;
    }
    let rows = rows_per_chunk(n);
    dx.par_chunks_mut(rows * n)
        .zip(y.par_chunks(rows * n).zip(g.par_chunks(rows * n)))
        .for_each(|(dc, (yc, gc))| softmax_bwd_chunk_wide(dc, yc, gc, n));
    dx
}

/// [`softmax_bwd_chunk`] compiled with AVX2 where the CPU has it, as [`softmax_chunk_wide`].
fn softmax_bwd_chunk_wide<T: Float>(dc: &mut [T], yc: &[T], gc: &[T], n: usize) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        #[target_feature(enable = "avx2")]
        unsafe fn avx2<T: Float>(dc: &mut [T], yc: &[T], gc: &[T], n: usize) {
            softmax_bwd_chunk(dc, yc, gc, n)
        }
        // SAFETY: the CPU has AVX2 (checked just above).
        return unsafe { avx2(dc, yc, gc, n) };
    }
    softmax_bwd_chunk(dc, yc, gc, n)
}

#[inline(always)]
fn softmax_bwd_chunk<T: Float>(dc: &mut [T], yc: &[T], gc: &[T], n: usize) {
    for ((dr, yr), gr) in dc
        .chunks_exact_mut(n)
        .zip(yc.chunks_exact(n))
        .zip(gc.chunks_exact(n))
    {
        let dot = T::row_dot(yr, gr);
        for ((o, &yv), &gv) in dr.iter_mut().zip(yr).zip(gr) {
            *o = yv * (gv - dot);
        }
    }
}

impl CustomOp2 for SoftmaxBwd {
    fn name(&self) -> &'static str {
        "softmax-last-onepass-bwd"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        if l1.shape() != l2.shape() {
            return Err(err(
                self.name(),
                "the gradient's shape differs from the output's",
            ));
        }
        let n = last_dim(l1);
        let op = self.name();
        let out = map2(
            op,
            (s1, l1),
            (s2, l2),
            |y, g| softmax_bwd_rows(y, g, n),
            |y, g| softmax_bwd_rows(y, g, n),
        )?;
        Ok((out, l1.shape().clone()))
    }
}

/// Softmax over the last axis of a contiguous f32 / f64 CPU tensor, with its backward pass.
pub fn softmax_last(x: &Tensor) -> Result<Tensor> {
    x.contiguous()?.apply_op1(Softmax)
}

// ---------------------------------------------------------------------------------------------
// The mean over attention heads.

/// `[B, H, N, M]` → `[B, N, M]`, the mean over axis 1 as candle's `mean(1)` computes it (the
/// heads summed in order, then scaled by `1/H`), in one pass: candle's strided reduction over a
/// middle axis was 6.6 % of a demo-size training step with `L_ag` on (`perf`, 2 shards).
struct HeadMean;

fn head_mean_of<T: Float>(x: &[T], h: usize, inner: usize, scale: T) -> Vec<T> {
    let b = x.len() / (h * inner).max(1);
    let mut y = vec![T::ZERO; b * inner];
    for (yb, xb) in y.chunks_exact_mut(inner).zip(x.chunks_exact(h * inner)) {
        for xh in xb.chunks_exact(inner) {
            for (o, &v) in yb.iter_mut().zip(xh) {
                *o = *o + v;
            }
        }
        for o in yb.iter_mut() {
            *o = *o * scale;
        }
    }
    y
}

impl CustomOp1 for HeadMean {
    fn name(&self) -> &'static str {
        "head-mean-onepass"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let d = l.shape().dims();
        let &[b, h, n, m] = d else {
            return Err(err(self.name(), "a [B, H, N, M] input expected"));
        };
        let scale = 1f64 / h as f64;
        let out = match s {
            CpuStorage::F32(v) => CpuStorage::F32(head_mean_of(
                contiguous(v, l, self.name())?,
                h,
                n * m,
                scale as f32,
            )),
            CpuStorage::F64(v) => CpuStorage::F64(head_mean_of(
                contiguous(v, l, self.name())?,
                h,
                n * m,
                scale,
            )),
            _ => return Err(err(self.name(), "f32 or f64 input expected")),
        };
        Ok((out, Shape::from((b, n, m))))
    }

    /// `dx = broadcast(g / H)`, as candle's `mean` differentiates (`affine` by `1/H`, then the
    /// sum's broadcast).
    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        let h = arg.dim(1)?;
        Ok(Some(
            grad.affine(1f64 / h as f64, 0.0)?
                .unsqueeze(1)?
                .broadcast_as(arg.shape())?,
        ))
    }
}

/// The mean over axis 1 (the heads) of a `[B, H, N, M]` tensor, with its backward pass: one
/// pass for f32 / f64 on this CPU, candle's `mean(1)` elsewhere. The same values as `mean(1)`.
pub fn head_mean(x: &Tensor) -> Result<Tensor> {
    if x.rank() == 4
        && super::paths::fast_cpu(x.device())
        && matches!(x.dtype(), candle_core::DType::F32 | candle_core::DType::F64)
    {
        return x.contiguous()?.apply_op1(HeadMean);
    }
    x.mean(1)
}

/// Sums the row chunks' parameter gradients into `dst`.
fn add_partials<T: Float>(dst: &mut [T], partial: Vec<Vec<T>>) {
    for p in partial {
        for (d, v) in dst.iter_mut().zip(p) {
            *d = *d + v;
        }
    }
}

/// A norm's backward over rows: `(x, the per-feature parameter, grad, ε)` → the output below.
type RowsBwd<T> = fn(&[T], &[T], &[T], f64) -> Vec<T>;

/// The backward kernel of a norm over `(x, a per-feature parameter, grad)`: one output of
/// `[rows + extra, n]`, dx's rows and then the parameter gradients' `extra` rows.
struct NormBwd {
    name: &'static str,
    eps: f64,
    extra: usize,
    f32s: RowsBwd<f32>,
    f64s: RowsBwd<f64>,
}

impl CustomOp3 for NormBwd {
    fn name(&self) -> &'static str {
        self.name
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        if l1.shape() != l3.shape() {
            return Err(err(
                self.name,
                "the gradient's shape differs from the input's",
            ));
        }
        let n = l2.shape().elem_count();
        let rows = l1.shape().elem_count() / n.max(1);
        let eps = self.eps;
        let out = map3(
            self.name,
            (s1, l1),
            (s2, l2),
            (s3, l3),
            |x, p, g| (self.f32s)(x, p, g, eps),
            |x, p, g| (self.f64s)(x, p, g, eps),
        )?;
        Ok((out, Shape::from((rows + self.extra, n))))
    }
}

// ---------------------------------------------------------------------------------------------
// Gemma RMSNorm.

/// `y = x · r · (1 + s)`, `r = 1 / √(mean(x²) + ε)` per row, `s` the learned scale.
struct RmsNorm {
    eps: f64,
}

fn inv_rms<T: Float>(xr: &[T], eps: T) -> T {
    let ms: T = xr.iter().map(|&v| v * v).sum::<T>() / T::from_f64(xr.len() as f64);
    T::ONE / (ms + eps).sqrt()
}

fn rms_rows<T: Float>(x: &[T], s: &[T], eps: f64) -> Vec<T> {
    let n = s.len();
    let eps = T::from_f64(eps);
    let w: Vec<T> = s.iter().map(|&v| v + T::ONE).collect();
    let mut y = vec![T::ZERO; x.len()];
    if n == 0 || x.is_empty() {
        return y;
    }
    let rows = rows_per_chunk(n);
    y.par_chunks_mut(rows * n)
        .zip(x.par_chunks(rows * n))
        .for_each(|(yc, xc)| {
            for (yr, xr) in yc.chunks_exact_mut(n).zip(xc.chunks_exact(n)) {
                let r = inv_rms(xr, eps);
                for ((o, &v), &wv) in yr.iter_mut().zip(xr).zip(&w) {
                    *o = v * r * wv;
                }
            }
        });
    y
}

impl CustomOp2 for RmsNorm {
    fn name(&self) -> &'static str {
        "gemma-rms-norm-onepass"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let op = self.name();
        if l2.shape().dims() != [last_dim(l1)] {
            return Err(err(op, "the scale must be one value per feature"));
        }
        let eps = self.eps;
        let out = map2(
            op,
            (s1, l1),
            (s2, l2),
            |x, s| rms_rows(x, s, eps),
            |x, s| rms_rows(x, s, eps),
        )?;
        Ok((out, l1.shape().clone()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        scale: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        // A frozen operand gets no gradient (candle would store one for it, and a frozen
        // scale with a gradient is what the trainable-set tests forbid).
        if !x.track_op() && !scale.track_op() {
            return Ok((None, None));
        }
        let n = scale.elem_count();
        let rows = x.elem_count() / n.max(1);
        // One output holds both gradients: rows `0..rows` are dx, row `rows` is ds.
        let both = x.detach().apply_op3_no_bwd(
            &scale.detach(),
            &grad.contiguous()?,
            &NormBwd {
                name: "gemma-rms-norm-onepass-bwd",
                eps: self.eps,
                extra: 1,
                f32s: rms_bwd_rows::<f32>,
                f64s: rms_bwd_rows::<f64>,
            },
        )?;
        let dx = x
            .track_op()
            .then(|| both.narrow(0, 0, rows)?.reshape(x.shape()))
            .transpose()?;
        let ds = scale
            .track_op()
            .then(|| both.narrow(0, rows, 1)?.reshape(scale.shape()))
            .transpose()?;
        Ok((dx, ds))
    }
}

/// RMSNorm's backward: `dx = r·w⊙g − x·r³·mean(g⊙w⊙x)` per row and `ds = Σ_rows g⊙x·r`,
/// `w = 1 + s`, as dx's rows then ds.
fn rms_bwd_rows<T: Float>(x: &[T], s: &[T], g: &[T], eps: f64) -> Vec<T> {
    let n = s.len();
    let eps = T::from_f64(eps);
    let inv_n = T::ONE / T::from_f64(n as f64);
    let w: Vec<T> = s.iter().map(|&v| v + T::ONE).collect();
    let mut out = vec![T::ZERO; x.len() + n];
    if n == 0 || x.is_empty() {
        return out;
    }
    let (dx, _) = out.split_at_mut(x.len());
    let rows = rows_per_chunk(n);
    // Each chunk returns its part of ds; summed after.
    let partial: Vec<Vec<T>> = dx
        .par_chunks_mut(rows * n)
        .zip(x.par_chunks(rows * n).zip(g.par_chunks(rows * n)))
        .map(|(dc, (xc, gc))| {
            let mut ds = vec![T::ZERO; n];
            for ((dr, xr), gr) in dc
                .chunks_exact_mut(n)
                .zip(xc.chunks_exact(n))
                .zip(gc.chunks_exact(n))
            {
                let r = inv_rms(xr, eps);
                let dot: T = xr
                    .iter()
                    .zip(gr)
                    .zip(&w)
                    .map(|((&xv, &gv), &wv)| gv * wv * xv)
                    .sum();
                let c = r * r * r * dot * inv_n;
                for (((o, &xv), &gv), (&wv, d)) in
                    dr.iter_mut().zip(xr).zip(gr).zip(w.iter().zip(&mut ds))
                {
                    *o = r * wv * gv - xv * c;
                    *d = *d + gv * xv * r;
                }
            }
            ds
        })
        .collect();
    add_partials(&mut out[x.len()..], partial);
    out
}

/// Gemma RMSNorm of a contiguous f32 / f64 CPU tensor (`scale` of the same dtype, one value
/// per feature), with its backward pass to both.
pub fn gemma_rms_norm(x: &Tensor, scale: &Tensor, eps: f64) -> Result<Tensor> {
    x.contiguous()?
        .apply_op2(&scale.contiguous()?, RmsNorm { eps })
}

// ---------------------------------------------------------------------------------------------
// LayerNorm.

/// `y = (x − μ)·r·w + b`, `r = 1 / √(mean((x − μ)²) + ε)` per row (the biased variance, as
/// SigLIP's `nn.LayerNorm`).
struct LayerNorm {
    eps: f64,
}

/// `(μ, r)` of one row.
fn moments<T: Float>(xr: &[T], eps: T) -> (T, T) {
    let n = T::from_f64(xr.len() as f64);
    let mu = xr.iter().copied().sum::<T>() / n;
    let var = xr.iter().map(|&v| (v - mu) * (v - mu)).sum::<T>() / n;
    (mu, T::ONE / (var + eps).sqrt())
}

fn ln_rows<T: Float>(x: &[T], w: &[T], b: &[T], eps: f64) -> Vec<T> {
    let n = w.len();
    let eps = T::from_f64(eps);
    let mut y = vec![T::ZERO; x.len()];
    if n == 0 || x.is_empty() {
        return y;
    }
    let rows = rows_per_chunk(n);
    y.par_chunks_mut(rows * n)
        .zip(x.par_chunks(rows * n))
        .for_each(|(yc, xc)| {
            for (yr, xr) in yc.chunks_exact_mut(n).zip(xc.chunks_exact(n)) {
                let (mu, r) = moments(xr, eps);
                for (((o, &v), &wv), &bv) in yr.iter_mut().zip(xr).zip(w).zip(b) {
                    *o = (v - mu) * r * wv + bv;
                }
            }
        });
    y
}

impl CustomOp3 for LayerNorm {
    fn name(&self) -> &'static str {
        "layer-norm-onepass"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let op = self.name();
        let n = last_dim(l1);
        if l2.shape().dims() != [n] || l3.shape().dims() != [n] {
            return Err(err(op, "the weight and bias must be one value per feature"));
        }
        let eps = self.eps;
        let out = map3(
            op,
            (s1, l1),
            (s2, l2),
            (s3, l3),
            |x, w, b| ln_rows(x, w, b, eps),
            |x, w, b| ln_rows(x, w, b, eps),
        )?;
        Ok((out, l1.shape().clone()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        b: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        if !x.track_op() && !w.track_op() && !b.track_op() {
            return Ok((None, None, None));
        }
        let rows = x.elem_count() / w.elem_count().max(1);
        // One output: rows `0..rows` are dx, then dw, then db.
        let all = x.detach().apply_op3_no_bwd(
            &w.detach(),
            &grad.contiguous()?,
            &NormBwd {
                name: "layer-norm-onepass-bwd",
                eps: self.eps,
                extra: 2,
                f32s: ln_bwd_rows::<f32>,
                f64s: ln_bwd_rows::<f64>,
            },
        )?;
        let part = |t: &Tensor, at: usize, len: usize| -> Result<Option<Tensor>> {
            t.track_op()
                .then(|| all.narrow(0, at, len)?.reshape(t.shape()))
                .transpose()
        };
        Ok((part(x, 0, rows)?, part(w, rows, 1)?, part(b, rows + 1, 1)?))
    }
}

/// LayerNorm's backward, with `x̂ = (x − μ)·r`, `gy = g ⊙ w`: `dx = r·(gy − mean(gy) −
/// x̂·mean(gy ⊙ x̂))` per row, `dw = Σ_rows g ⊙ x̂`, `db = Σ_rows g`, as dx's rows then dw, db.
fn ln_bwd_rows<T: Float>(x: &[T], w: &[T], g: &[T], eps: f64) -> Vec<T> {
    let n = w.len();
    let eps = T::from_f64(eps);
    let inv_n = T::ONE / T::from_f64(n as f64);
    let mut out = vec![T::ZERO; x.len() + 2 * n];
    if n == 0 || x.is_empty() {
        return out;
    }
    let (dx, _) = out.split_at_mut(x.len());
    let rows = rows_per_chunk(n);
    let partial: Vec<Vec<T>> = dx
        .par_chunks_mut(rows * n)
        .zip(x.par_chunks(rows * n).zip(g.par_chunks(rows * n)))
        .map(|(dc, (xc, gc))| {
            // dw then db of this chunk's rows.
            let mut acc = vec![T::ZERO; 2 * n];
            for ((dr, xr), gr) in dc
                .chunks_exact_mut(n)
                .zip(xc.chunks_exact(n))
                .zip(gc.chunks_exact(n))
            {
                let (mu, r) = moments(xr, eps);
                let (mut s1, mut s2) = (T::ZERO, T::ZERO);
                for ((&xv, &gv), &wv) in xr.iter().zip(gr).zip(w) {
                    let gy = gv * wv;
                    s1 = s1 + gy;
                    s2 = s2 + gy * (xv - mu) * r;
                }
                let (m1, m2) = (s1 * inv_n, s2 * inv_n);
                let (dw, db) = acc.split_at_mut(n);
                for (i, ((o, &xv), &gv)) in dr.iter_mut().zip(xr).zip(gr).enumerate() {
                    let xh = (xv - mu) * r;
                    *o = r * (gv * w[i] - m1 - xh * m2);
                    dw[i] = dw[i] + gv * xh;
                    db[i] = db[i] + gv;
                }
            }
            acc
        })
        .collect();
    add_partials(&mut out[x.len()..], partial);
    out
}

/// LayerNorm of a contiguous f32 / f64 CPU tensor over its last axis (`weight`, `bias` of the
/// same dtype, one value per feature), with its backward pass to all three.
pub fn layer_norm(x: &Tensor, weight: &Tensor, bias: &Tensor, eps: f64) -> Result<Tensor> {
    x.contiguous()?.apply_op3(
        &weight.contiguous()?,
        &bias.contiguous()?,
        LayerNorm { eps },
    )
}

#[cfg(test)]
mod tests {
    //! Each kernel against the primitive form it replaces, forward and backward: f64 to
    //! 1e-12 relative, f32 to 2e-6 of the output's scale (`exp_f32` and summation order).
    use super::*;
    use crate::nn::gradcheck::det_tensor;
    use crate::nn::norm::primitive;
    use candle_core::{DType, Device, Var};

    fn rel(a: &Tensor, b: &Tensor) -> Result<f64> {
        let (a, b) = (a.to_dtype(DType::F64)?, b.to_dtype(DType::F64)?);
        let d = (&a - &b)?
            .abs()?
            .flatten_all()?
            .max(0)?
            .to_scalar::<f64>()?;
        let s = b.abs()?.flatten_all()?.max(0)?.to_scalar::<f64>()?;
        Ok(d / s.max(1e-30))
    }

    /// Forward values and the gradients of a weighted sum w.r.t. every input.
    fn value_and_grads(
        inputs: &[Tensor],
        f: &dyn Fn(&[Tensor]) -> Result<Tensor>,
    ) -> Result<(Tensor, Vec<Tensor>)> {
        let vars = inputs
            .iter()
            .map(Var::from_tensor)
            .collect::<Result<Vec<_>>>()?;
        let ts: Vec<Tensor> = vars.iter().map(|v| v.as_tensor().clone()).collect();
        let y = f(&ts)?;
        let w = det_tensor(y.dims(), 99)?.to_dtype(y.dtype())?;
        let grads = (&y * w)?.sum_all()?.backward()?;
        let g = ts
            .iter()
            .map(|t| {
                grads
                    .get(t)
                    .cloned()
                    .ok_or_else(|| candle_core::Error::Msg("no gradient".into()))
            })
            .collect::<Result<Vec<_>>>()?;
        Ok((y, g))
    }

    fn compare(
        inputs: &[Tensor],
        fused: &dyn Fn(&[Tensor]) -> Result<Tensor>,
        reference: &dyn Fn(&[Tensor]) -> Result<Tensor>,
        tol: f64,
    ) -> Result<()> {
        let (ya, ga) = value_and_grads(inputs, fused)?;
        let (yb, gb) = value_and_grads(inputs, reference)?;
        let e = rel(&ya, &yb)?;
        assert!(e <= tol, "forward {e}");
        for (i, (a, b)) in ga.iter().zip(&gb).enumerate() {
            assert_eq!(a.dims(), b.dims());
            let e = rel(a, b)?;
            assert!(e <= tol, "gradient {i}: {e}");
        }
        Ok(())
    }

    #[test]
    fn softmax_equals_primitive_form() -> Result<()> {
        let big_neg = -2.381_976_3e38f64;
        let mut x = (det_tensor(&[3, 5, 17], 1)? * 6.0)?.to_vec3::<f64>()?;
        // A masked column and a fully masked row, as attention produces them.
        x[0][1][3] = big_neg;
        x[1][2].iter_mut().for_each(|v| *v = big_neg);
        let x = Tensor::new(x, &Device::Cpu)?;
        for (dt, tol) in [(DType::F64, 1e-12), (DType::F32, 2e-6)] {
            compare(
                &[x.to_dtype(dt)?],
                &|t| softmax_last(&t[0]),
                &|t| primitive::softmax_last(&t[0]),
                tol,
            )?;
        }
        Ok(())
    }

    /// The head mean is candle's `mean(1)` bit for bit, forward and backward.
    #[test]
    fn head_mean_equals_candle_mean() -> Result<()> {
        let x = (det_tensor(&[2, 5, 7, 9], 11)? * 3.0)?;
        for dt in [DType::F64, DType::F32] {
            compare(
                &[x.to_dtype(dt)?],
                &|t| head_mean(&t[0]),
                &|t| t[0].mean(1),
                0.0,
            )?;
        }
        Ok(())
    }

    #[test]
    fn rms_norm_equals_primitive_form() -> Result<()> {
        let x = (det_tensor(&[2, 7, 33], 2)? * 3.0)?;
        let s = det_tensor(&[33], 3)?;
        for (dt, tol) in [(DType::F64, 1e-12), (DType::F32, 2e-6)] {
            compare(
                &[x.to_dtype(dt)?, s.to_dtype(dt)?],
                &|t| gemma_rms_norm(&t[0], &t[1], 1e-6),
                &|t| primitive::gemma_rms_norm(&t[0], &t[1], 1e-6),
                tol,
            )?;
        }
        Ok(())
    }

    /// A frozen scale (a constant, not a variable) gets no gradient; the input still does.
    #[test]
    fn layer_norm_equals_primitive_form() -> Result<()> {
        // An offset mean, as activations have, so the centring matters.
        let x = det_tensor(&[2, 5, 19], 6)?.affine(3.0, 0.7)?;
        let w = det_tensor(&[19], 7)?.affine(1.0, 1.0)?;
        let b = det_tensor(&[19], 8)?;
        for (dt, tol) in [(DType::F64, 1e-12), (DType::F32, 2e-6)] {
            compare(
                &[x.to_dtype(dt)?, w.to_dtype(dt)?, b.to_dtype(dt)?],
                &|t| layer_norm(&t[0], &t[1], &t[2], 1e-6),
                &|t| primitive::layer_norm(&t[0], &t[1], &t[2], 1e-6),
                tol,
            )?;
        }
        Ok(())
    }

    #[test]
    fn frozen_scale_gets_no_gradient() -> Result<()> {
        let x = Var::from_tensor(&det_tensor(&[3, 8], 4)?)?;
        let s = det_tensor(&[8], 5)?;
        let grads = gemma_rms_norm(x.as_tensor(), &s, 1e-6)?
            .sum_all()?
            .backward()?;
        assert!(grads.get(x.as_tensor()).is_some());
        assert!(grads.get(&s).is_none());
        // LayerNorm: frozen weight and bias, a trained input.
        let (w, b) = (det_tensor(&[8], 6)?, det_tensor(&[8], 7)?);
        let grads = layer_norm(x.as_tensor(), &w, &b, 1e-6)?
            .sum_all()?
            .backward()?;
        assert!(grads.get(x.as_tensor()).is_some());
        assert!(grads.get(&w).is_none() && grads.get(&b).is_none());
        Ok(())
    }

    #[test]
    fn bad_operands_are_named() -> Result<()> {
        let d = Device::Cpu;
        let x = Tensor::zeros((2, 4), DType::F32, &d)?;
        let e = gemma_rms_norm(&x, &Tensor::zeros(3, DType::F32, &d)?, 1e-6).unwrap_err();
        assert!(e.to_string().contains("one value per feature"), "{e}");
        let e = softmax_last(&x.to_dtype(DType::BF16)?).unwrap_err();
        assert!(e.to_string().contains("f32 or f64"), "{e}");
        Ok(())
    }
}

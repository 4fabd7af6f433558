//! Activations.
//!
//! `gelu_tanh` is a custom op: candle's built-in `gelu` evaluates `tanh` one element at a time
//! on one thread (49 ms for one Gemma-2B MLP activation of 304 × 16384 values, against 9.5 ms
//! here; `cargo run --release -p atvla --example kernels`) and its backward
//! pass uses 6-digit constants. Ours runs a vectorisable `exp`-based form across the thread pool
//! and has the exact derivative as its backward pass.

use candle_core::{CpuStorage, CustomOp1, DType, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

use super::onepass::contiguous;
use super::wide::wide;

const SQRT_2_OVER_PI: f64 = 0.797_884_560_802_865_4;
const KAPPA: f64 = 0.044_715;

/// `e^x` in f32 (Cephes `expf`: range reduction by ln 2, degree-5 minimax; ≈1 ulp). Written
/// branch-free so LLVM vectorises it.
#[inline(always)]
pub(crate) fn exp_f32(x: f32) -> f32 {
    let tiny = x < -87.0;
    let x = x.clamp(-87.0, 88.0);
    // Round to nearest with the 1.5·2²³ trick: plain SSE arithmetic, no `floorf` call, so the
    // loop vectorises on the baseline x86-64 target.
    const MAGIC: f32 = 12_582_912.0;
    let t = x * std::f32::consts::LOG2_E + MAGIC;
    let n = t - MAGIC;
    // The same integer read from `t`'s low mantissa bits: `n as i32` is a saturating cast,
    // which compiles to a scalar convert and two conditional moves per lane.
    let k = (t.to_bits() as i32).wrapping_sub(MAGIC.to_bits() as i32);
    let r = x - n * 0.693_359_4 - n * -2.121_944_4e-4;
    let mut p = 1.987_569_1e-4f32;
    p = p * r + 1.398_199_9e-3;
    p = p * r + 8.333_452e-3;
    p = p * r + 4.166_579_6e-2;
    p = p * r + 1.666_666_5e-1;
    p = p * r + 0.5;
    let e = p * r * r + r + 1.0;
    let y = e * f32::from_bits(((k + 127) as u32) << 23);
    // Below e^-87 the result would be subnormal, and subnormal arithmetic is ~100x slower on
    // x86: flush to 0 (a select, still vectorised). Masked attention logits land here.
    if tiny {
        0.0
    } else {
        y
    }
}

/// `0.5·x·(1 + tanh(u))`, `u = √(2/π)·(x + 0.044715·x³)`, evaluated as `x·σ(2u)` (the same
/// function, without the cancellation of `1 + tanh(u)` for negative `x`).
#[inline(always)]
fn gelu_f32(x: f32) -> f32 {
    let u = SQRT_2_OVER_PI as f32 * (x + KAPPA as f32 * x * x * x);
    x / (1.0 + exp_f32(-2.0 * u))
}

fn gelu_f64(x: f64) -> f64 {
    0.5 * x * (1.0 + (SQRT_2_OVER_PI * (x + KAPPA * x * x * x)).tanh())
}

/// `d gelu / dx = s + 2x·s(1 − s)·u'`, `s = σ(2u)`, `u' = √(2/π)(1 + 3κx²)`: the derivative of
/// the form [`gelu_f32`] evaluates (with `σ(2u) = (1 + tanh u)/2` it is the tanh form's).
/// `s(1 − s)` is taken as `e·s²`, `e = exp(−2u)`: `1 − s` cancels for large `x`, where
/// `2x·u'` reaches 30 and the cancelled ulp of `s` became a 2e-6 error in the derivative.
#[inline(always)]
fn gelu_grad_f32(x: f32) -> f32 {
    let x2 = x * x;
    let u = SQRT_2_OVER_PI as f32 * (x + KAPPA as f32 * x2 * x);
    let du = SQRT_2_OVER_PI as f32 * (1.0 + 3.0 * KAPPA as f32 * x2);
    let e = exp_f32(-2.0 * u);
    let s = 1.0 / (1.0 + e);
    s + 2.0 * x * (e * s * s) * du
}

/// `0.5(1 + t) + 0.5·x·(1 − t²)·u'`, `t = tanh u`, in f64 (the gradient checks' precision).
fn gelu_grad_f64(x: f64) -> f64 {
    let t = (SQRT_2_OVER_PI * (x + KAPPA * x * x * x)).tanh();
    0.5 * (1.0 + t) + 0.5 * x * (1.0 - t * t) * SQRT_2_OVER_PI * (1.0 + 3.0 * KAPPA * x * x)
}

/// `grad ⊙ gelu'(x)` in one pass (the backward of [`GeluTanh`]): the primitive form launches
/// ten element-wise ops, each allocating its result.
struct GeluTanhBwd;

impl candle_core::CustomOp2 for GeluTanhBwd {
    fn name(&self) -> &'static str {
        "gelu-tanh-bwd"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        if l1.shape() != l2.shape() {
            return Err(candle_core::Error::Msg(
                "gelu-tanh-bwd: the gradient's shape differs from the input's".into(),
            ));
        }
        let out = super::onepass::map2(
            self.name(),
            (s1, l1),
            (s2, l2),
            |x, g| {
                let mut dst = vec![0f32; x.len()];
                dst.par_chunks_mut(8192)
                    .zip(x.par_chunks(8192).zip(g.par_chunks(8192)))
                    .for_each(|(d, (x, g))| {
                        wide(|| {
                            for ((o, &x), &g) in d.iter_mut().zip(x).zip(g) {
                                *o = g * gelu_grad_f32(x);
                            }
                        })
                    });
                dst
            },
            |x, g| {
                x.iter()
                    .zip(g)
                    .map(|(&x, &g)| g * gelu_grad_f64(x))
                    .collect()
            },
        )?;
        Ok((out, l1.shape().clone()))
    }
}

/// `[grad ⊙ u ⊙ gelu'(g), grad ⊙ gelu(g)]` for `y = [g, u]` in one pass (the backward of
/// [`GeluGated`]), instead of narrowing, ten element-wise ops and a concatenation.
struct GeluGatedBwd;

impl candle_core::CustomOp2 for GeluGatedBwd {
    fn name(&self) -> &'static str {
        "gelu-gated-bwd"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let two_f = *l1.shape().dims().last().unwrap_or(&0);
        let f = two_f / 2;
        if f == 0 || l2.shape().elem_count() * 2 != l1.shape().elem_count() {
            return Err(candle_core::Error::Msg(
                "gelu-gated-bwd: the gradient must have half the input's last dimension".into(),
            ));
        }
        let op = self.name();
        let out = match (s1, s2) {
            (CpuStorage::F32(y), CpuStorage::F32(g)) => {
                let (y, g) = (contiguous(y, l1, op)?, contiguous(g, l2, op)?);
                let mut dst = vec![0f32; y.len()];
                dst.par_chunks_mut(two_f)
                    .zip(y.par_chunks(two_f).zip(g.par_chunks(f)))
                    .for_each(|(d, (y, g))| {
                        let (dg, du) = d.split_at_mut(f);
                        let (yg, yu) = y.split_at(f);
                        wide(|| {
                            for i in 0..f {
                                dg[i] = g[i] * yu[i] * gelu_grad_f32(yg[i]);
                                du[i] = g[i] * gelu_f32(yg[i]);
                            }
                        })
                    });
                CpuStorage::F32(dst)
            }
            _ => {
                return Err(candle_core::Error::Msg(
                    "gelu-gated-bwd: f32 operands expected".into(),
                ))
            }
        };
        Ok((out, l1.shape().clone()))
    }
}

struct GeluTanh;

impl CustomOp1 for GeluTanh {
    fn name(&self) -> &'static str {
        "gelu-tanh"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let (start, end) = layout
            .contiguous_offsets()
            .ok_or_else(|| candle_core::Error::Msg("gelu-tanh: input must be contiguous".into()))?;
        let out = match storage {
            CpuStorage::F32(v) => {
                let src = &v[start..end];
                let mut dst = vec![0f32; src.len()];
                dst.par_chunks_mut(8192)
                    .zip(src.par_chunks(8192))
                    .for_each(|(d, s)| {
                        wide(|| {
                            for (o, &x) in d.iter_mut().zip(s) {
                                *o = gelu_f32(x);
                            }
                        })
                    });
                CpuStorage::F32(dst)
            }
            CpuStorage::F64(v) => {
                CpuStorage::F64(v[start..end].iter().map(|&x| gelu_f64(x)).collect())
            }
            CpuStorage::BF16(v) => CpuStorage::BF16(
                v[start..end]
                    .par_iter()
                    .map(|&x| half::bf16::from_f32(gelu_f32(x.to_f32())))
                    .collect(),
            ),
            CpuStorage::F16(v) => CpuStorage::F16(
                v[start..end]
                    .par_iter()
                    .map(|&x| half::f16::from_f32(gelu_f32(x.to_f32())))
                    .collect(),
            ),
            _ => {
                return Err(candle_core::Error::Msg(
                    "gelu-tanh: float input expected".into(),
                ))
            }
        };
        Ok((out, layout.shape().clone()))
    }

    /// `d/dx = 0.5(1 + t) + 0.5·x·(1 − t²)·√(2/π)·(1 + 3κx²)`, `t = tanh(√(2/π)(x + κx³))`.
    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        let x = arg.detach();
        if matches!(x.dtype(), DType::F32 | DType::F64) && grad.dtype() == x.dtype() {
            return Ok(Some(x.apply_op2_no_bwd(&grad.contiguous()?, &GeluTanhBwd)?));
        }
        Ok(Some(grad.mul(&gelu_tanh_grad(&x)?)?))
    }
}

/// `gelu_pytorch_tanh` (SigLIP MLP, Gemma FFN).
pub fn gelu_tanh(x: &Tensor) -> Result<Tensor> {
    if !super::paths::fast_cpu(x.device()) {
        // Other devices (and forced generic paths) use candle's kernel.
        return x.gelu();
    }
    let x = if x.is_contiguous() {
        x.clone()
    } else {
        x.contiguous()?
    };
    if !matches!(
        x.dtype(),
        DType::F32 | DType::F64 | DType::BF16 | DType::F16
    ) {
        return x.gelu();
    }
    x.apply_op1(GeluTanh)
}

/// `d gelu_tanh / dx` from primitives (the backward passes).
fn gelu_tanh_grad(x: &Tensor) -> Result<Tensor> {
    let x2 = x.sqr()?;
    let inner = ((x + (&x2 * x)?.affine(KAPPA, 0.0)?)? * SQRT_2_OVER_PI)?;
    let t = inner.tanh()?;
    let dinner = (x2.affine(3.0 * KAPPA, 1.0)? * SQRT_2_OVER_PI)?;
    let sech2 = t.sqr()?.affine(-1.0, 1.0)?;
    (t.affine(0.5, 0.5))? + ((x * 0.5)? * sech2)?.mul(&dinner)?
}

/// `gelu(g) ⊙ u` for `y = [g, u]` split in halves along the last axis (Gemma's gated MLP over the
/// stacked gate/up product): one pass over `y`, instead of copying the strided halves, running
/// GELU and multiplying.
struct GeluGated;

impl CustomOp1 for GeluGated {
    fn name(&self) -> &'static str {
        "gelu-tanh-gated"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let (start, end) = layout.contiguous_offsets().ok_or_else(|| {
            candle_core::Error::Msg("gelu-gated: input must be contiguous".into())
        })?;
        let dims = layout.shape().dims();
        let two_f = *dims.last().unwrap_or(&0);
        let f = two_f / 2;
        let mut out_dims = dims.to_vec();
        if let Some(l) = out_dims.last_mut() {
            *l = f;
        }
        let out = match storage {
            CpuStorage::F32(v) => {
                let src = &v[start..end];
                let mut dst = vec![0f32; src.len() / 2];
                if f > 0 {
                    dst.par_chunks_mut(f)
                        .zip(src.par_chunks(two_f))
                        .for_each(|(d, row)| {
                            let (g, u) = row.split_at(f);
                            wide(|| {
                                for ((o, &gv), &uv) in d.iter_mut().zip(g).zip(u) {
                                    *o = gelu_f32(gv) * uv;
                                }
                            })
                        });
                }
                CpuStorage::F32(dst)
            }
            _ => {
                return Err(candle_core::Error::Msg(
                    "gelu-gated: f32 input expected".into(),
                ))
            }
        };
        Ok((out, Shape::from(out_dims)))
    }

    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        if grad.dtype() == DType::F32 {
            return Ok(Some(
                arg.detach()
                    .apply_op2_no_bwd(&grad.contiguous()?, &GeluGatedBwd)?,
            ));
        }
        let last = arg.rank() - 1;
        let f = arg.dim(last)? / 2;
        let x = arg.detach();
        let (g, u) = (x.narrow(last, 0, f)?, x.narrow(last, f, f)?);
        let dg = (grad * &u)?.mul(&gelu_tanh_grad(&g)?)?;
        let du = (grad * gelu_tanh(&g)?)?;
        Ok(Some(Tensor::cat(&[&dg, &du], last)?))
    }
}

/// `gelu_tanh(y[…, :f]) ⊙ y[…, f:]` for `y` of last dimension `2f`.
pub fn gelu_tanh_gated(y: &Tensor) -> Result<Tensor> {
    let last = y.rank().saturating_sub(1);
    let two_f = y.dim(last)?;
    if two_f % 2 != 0 {
        return Err(candle_core::Error::Msg(format!(
            "gelu-gated: last dimension {two_f} is odd"
        )));
    }
    if !super::paths::fast_cpu(y.device()) || y.dtype() != DType::F32 {
        let f = two_f / 2;
        return gelu_tanh(&y.narrow(last, 0, f)?)? * y.narrow(last, f, f)?;
    }
    let y = if y.is_contiguous() {
        y.clone()
    } else {
        y.contiguous()?
    };
    y.apply_op1(GeluGated)
}

/// `silu(x) = x·σ(x)` (π0's action–time MLP).
pub fn silu(x: &Tensor) -> Result<Tensor> {
    x.silu()
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn exp_flushes_instead_of_going_subnormal() {
        assert_eq!(exp_f32(-88.0), 0.0);
        assert_eq!(exp_f32(-2.4e38), 0.0);
        assert!(exp_f32(-86.9).is_normal());
    }

    /// `exp_f32` gives the bits of its previous form, which took the exponent's integer with a
    /// saturating `n as i32` cast, over the whole clamped range (every 2⁻¹⁰ from −90 to 90, and
    /// the clamp edges).
    #[test]
    fn exp_reads_the_same_exponent_as_the_cast() {
        let cast_form = |x: f32| -> f32 {
            let tiny = x < -87.0;
            let x = x.clamp(-87.0, 88.0);
            const MAGIC: f32 = 12_582_912.0;
            let n = (x * std::f32::consts::LOG2_E + MAGIC) - MAGIC;
            let r = x - n * 0.693_359_4 - n * -2.121_944_4e-4;
            let mut p = 1.987_569_1e-4f32;
            p = p * r + 1.398_199_9e-3;
            p = p * r + 8.333_452e-3;
            p = p * r + 4.166_579_6e-2;
            p = p * r + 1.666_666_5e-1;
            p = p * r + 0.5;
            let e = p * r * r + r + 1.0;
            let y = e * f32::from_bits(((n as i32 + 127) as u32) << 23);
            if tiny {
                0.0
            } else {
                y
            }
        };
        let edges = [-87.0f32, 88.0, -86.999_99, 87.999_99];
        for x in (-92_160..=92_160).map(|i| i as f32 / 1024.0).chain(edges) {
            assert_eq!(exp_f32(x).to_bits(), cast_form(x).to_bits(), "x {x}");
        }
    }

    #[test]
    fn exp_is_accurate() {
        let mut worst = 0f64;
        for i in -8690..8000 {
            let x = i as f32 * 0.01;
            let rel = ((exp_f32(x) as f64) - (x as f64).exp()).abs() / (x as f64).exp();
            worst = worst.max(rel);
        }
        assert!(worst < 3e-7, "{worst}");
    }

    /// The fused gated form equals GELU of the first half times the second, forward and backward.
    #[test]
    fn gated_gelu_equals_split_form() -> Result<()> {
        let d = Device::Cpu;
        let y = (Tensor::randn(0f32, 1.0, (2, 3, 14), &d)? * 2.0)?;
        let want = (gelu_tanh(&y.narrow(2, 0, 7)?)? * y.narrow(2, 7, 7)?)?;
        let got = gelu_tanh_gated(&y)?;
        let diff = (&got - &want)?
            .abs()?
            .flatten_all()?
            .max(0)?
            .to_scalar::<f32>()?;
        assert_eq!(diff, 0.0);
        let yv = candle_core::Var::from_tensor(&y)?;
        let w = Tensor::randn(0f32, 1.0, (2, 3, 7), &d)?;
        let g1 = (gelu_tanh_gated(yv.as_tensor())? * &w)?
            .sum_all()?
            .backward()?;
        let split =
            |t: &Tensor| -> Result<Tensor> { gelu_tanh(&t.narrow(2, 0, 7)?)? * t.narrow(2, 7, 7)? };
        let g2 = (split(yv.as_tensor())? * &w)?.sum_all()?.backward()?;
        let (a, b) = (
            g1.get(yv.as_tensor()).expect("grad"),
            g2.get(yv.as_tensor()).expect("grad"),
        );
        let diff = (a - b)?.abs()?.flatten_all()?.max(0)?.to_scalar::<f32>()?;
        assert!(diff < 1e-5, "{diff}");
        assert!(gelu_tanh_gated(&Tensor::zeros((2, 3), DType::F32, &d)?).is_err());
        Ok(())
    }

    /// The one-pass backward kernels equal the primitive derivative: exactly the same formula
    /// in f64, and the `σ(2u)` form in f32 within a few ulps; and the f64 one matches central
    /// differences of the forward.
    #[test]
    fn fused_backward_equals_primitive_derivative() -> Result<()> {
        let d = Device::Cpu;
        let xs: Vec<f64> = (-1200..1200).map(|i| i as f64 * 0.01).collect();
        let x = Tensor::from_vec(xs.clone(), xs.len(), &d)?;
        // A fixed upstream gradient (random ones made the f32 bound below a draw).
        let gs: Vec<f64> = (0..xs.len()).map(|i| (i as f64 * 0.37).sin()).collect();
        let g = Tensor::from_vec(gs, xs.len(), &d)?;
        let want = (&g * gelu_tanh_grad(&x)?)?.to_vec1::<f64>()?;
        let got = x.apply_op2_no_bwd(&g, &GeluTanhBwd)?.to_vec1::<f64>()?;
        for (a, b) in got.iter().zip(&want) {
            assert!((a - b).abs() <= 1e-14 * b.abs().max(1.0), "{a} vs {b}");
        }
        for &x0 in &xs {
            let h = 1e-5;
            let fd = (gelu_f64(x0 + h) - gelu_f64(x0 - h)) / (2.0 * h);
            assert!((gelu_grad_f64(x0) - fd).abs() < 1e-8, "{x0}");
        }
        // f32 against the f64 derivative at the same (f32-rounded) inputs: within 4e-7·|g| (a
        // few ulps of the O(1) terms that cancel into gelu').
        let (x32, g32) = (x.to_dtype(DType::F32)?, g.to_dtype(DType::F32)?);
        let got = x32.apply_op2_no_bwd(&g32, &GeluTanhBwd)?.to_vec1::<f32>()?;
        let (xr, gr) = (x32.to_vec1::<f32>()?, g32.to_vec1::<f32>()?);
        let mut worst = 0f64;
        for ((a, x0), gv) in got.iter().zip(&xr).zip(&gr) {
            let b = *gv as f64 * gelu_grad_f64(*x0 as f64);
            let err = (*a as f64 - b).abs() / (*gv as f64).abs().max(1e-30);
            worst = worst.max(err);
        }
        println!("f32 gelu' worst error {worst:e}·|g|");
        assert!(worst <= 4e-7, "f32 gelu' error {worst:e}·|g|");
        // The gated kernel: [g·u·gelu'(a), g·gelu(a)] for y = [a, u].
        let y = (Tensor::randn(0f32, 1.0, (3, 10), &d)? * 2.0)?;
        let gr = Tensor::randn(0f32, 1.0, (3, 5), &d)?;
        let got = y.apply_op2_no_bwd(&gr, &GeluGatedBwd)?;
        let (a, u) = (y.narrow(1, 0, 5)?, y.narrow(1, 5, 5)?);
        let want = Tensor::cat(
            &[
                &(&gr * &u)?.mul(&gelu_tanh_grad(&a)?)?,
                &(&gr * gelu_tanh(&a)?)?,
            ],
            1,
        )?;
        let diff = (got - want)?
            .abs()?
            .flatten_all()?
            .max(0)?
            .to_scalar::<f32>()?;
        assert!(diff < 1e-5, "{diff}");
        assert!(y.apply_op2_no_bwd(&y, &GeluGatedBwd).is_err());
        assert!(y.apply_op2_no_bwd(&gr, &GeluTanhBwd).is_err());
        Ok(())
    }

    #[test]
    fn gelu_matches_f64_formula() -> Result<()> {
        let xs: Vec<f32> = (-3000..3000).map(|i| i as f32 * 0.005).collect();
        let t = Tensor::from_vec(xs.clone(), xs.len(), &Device::Cpu)?;
        let y = gelu_tanh(&t)?.to_vec1::<f32>()?;
        for (x, y) in xs.iter().zip(&y) {
            let r = gelu_f64(*x as f64);
            assert!(
                (*y as f64 - r).abs() <= 3e-6 * r.abs() + 1e-12,
                "{x}: {y} vs {r}"
            );
        }
        Ok(())
    }
}

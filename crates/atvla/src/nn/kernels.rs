//! The kernel set a forward pass runs on: differentiable primitives, or candle-nn's fused
//! single-pass ops for inference.
//!
//! candle-nn's `rms_norm`, `layer_norm` and `softmax_last_dim` are built with `apply_op*_no_bwd`
//! (`candle-nn/src/ops.rs`): they return no gradient, silently. They are therefore reachable only
//! through [`Kernels::Fused`], which inference paths may pick; the training forward (the loss)
//! always runs [`Kernels::Differentiable`]. This is the only file that may name those ops (the
//! source guard in `nn/gradcheck.rs` enforces it).

use candle_core::{Result, Tensor};

use super::norm::{self, compute_dtype};

/// Which implementation of the normalisations and the attention softmax a forward uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kernels {
    /// Built from candle primitives that carry gradients (training, gradient checks).
    Differentiable,
    /// candle-nn's fused, gradient-free ops (inference only).
    Fused,
}

impl Kernels {
    /// The kernel set inference uses unless told otherwise: the faster one on a 2-core CPU,
    /// measured by `cargo run --release -p atvla --example kernels`.
    pub const INFERENCE: Kernels = Kernels::Fused;

    /// Gemma RMSNorm `x · rsqrt(mean(x²) + ε) · (1 + scale)`, in f32 (f64 for f64 inputs).
    pub fn gemma_rms_norm(self, x: &Tensor, scale: &Tensor, eps: f64) -> Result<Tensor> {
        match self {
            Kernels::Differentiable => norm::gemma_rms_norm(x, scale, eps),
            Kernels::Fused => {
                let cd = compute_dtype(x.dtype());
                let gain = (scale.to_dtype(cd)? + 1.0)?;
                let xf = x.to_dtype(cd)?.contiguous()?;
                candle_nn::ops::rms_norm(&xf, &gain, eps as f32)?.to_dtype(x.dtype())
            }
        }
    }

    /// LayerNorm over the last axis with the biased variance (SigLIP).
    pub fn layer_norm(
        self,
        x: &Tensor,
        weight: &Tensor,
        bias: &Tensor,
        eps: f64,
    ) -> Result<Tensor> {
        match self {
            Kernels::Differentiable => norm::layer_norm(x, weight, bias, eps),
            Kernels::Fused => {
                let cd = compute_dtype(x.dtype());
                let xf = x.to_dtype(cd)?.contiguous()?;
                let (w, b) = (weight.to_dtype(cd)?, bias.to_dtype(cd)?);
                candle_nn::ops::layer_norm(&xf, &w, &b, eps as f32)?.to_dtype(x.dtype())
            }
        }
    }

    /// Softmax over the last axis (the caller picks the dtype; attention uses f32).
    pub fn softmax_last(self, x: &Tensor) -> Result<Tensor> {
        match self {
            Kernels::Differentiable => norm::softmax_last(x),
            Kernels::Fused => candle_nn::ops::softmax_last_dim(&x.contiguous()?),
        }
    }
}

#[cfg(test)]
mod tests {
    //! Each fused op against its differentiable twin. Tolerance: 1e-6 relative to the output's
    //! scale in f32 (the two differ only in summation order and `1/√` vs `√` then divide).
    use super::*;
    use candle_core::{DType, Device};

    const REL: f32 = 1e-6;

    fn rel_diff(a: &Tensor, b: &Tensor) -> Result<f32> {
        let d = (a - b)?.abs()?.flatten_all()?.max(0)?.to_scalar::<f32>()?;
        let s = b.abs()?.flatten_all()?.max(0)?.to_scalar::<f32>()?;
        Ok(d / s.max(1e-30))
    }

    fn input(shape: &[usize], seed: u64) -> Result<Tensor> {
        let x = crate::nn::gradcheck::det_tensor(shape, seed)?;
        (x * 3.0)?.to_dtype(DType::F32)
    }

    #[test]
    fn fused_gemma_rms_norm_equals_differentiable() -> Result<()> {
        let x = input(&[2, 7, 64], 1)?;
        let s = input(&[64], 2)?;
        let a = Kernels::Fused.gemma_rms_norm(&x, &s, 1e-6)?;
        let b = Kernels::Differentiable.gemma_rms_norm(&x, &s, 1e-6)?;
        let e = rel_diff(&a, &b)?;
        assert!(e <= REL, "{e}");
        Ok(())
    }

    #[test]
    fn fused_layer_norm_equals_differentiable() -> Result<()> {
        let x = (input(&[2, 9, 48], 3)? + 0.7)?;
        let (w, bias) = (input(&[48], 4)?, input(&[48], 5)?);
        let a = Kernels::Fused.layer_norm(&x, &w, &bias, 1e-6)?;
        let b = Kernels::Differentiable.layer_norm(&x, &w, &bias, 1e-6)?;
        let e = rel_diff(&a, &b)?;
        assert!(e <= REL, "{e}");
        Ok(())
    }

    #[test]
    fn fused_softmax_equals_differentiable_with_masked_rows() -> Result<()> {
        let x = input(&[2, 3, 5, 11], 6)?;
        // Mask some keys with the reference's finite minus infinity, and one row entirely.
        let m: Vec<f32> = (0..2 * 3 * 5 * 11)
            .map(|i| {
                if i % 7 == 0 || i < 11 {
                    -2.381_976_3e38
                } else {
                    0.0
                }
            })
            .collect();
        let x = (x + Tensor::from_vec(m, (2, 3, 5, 11), &Device::Cpu)?)?;
        let a = Kernels::Fused.softmax_last(&x)?;
        let b = Kernels::Differentiable.softmax_last(&x)?;
        let e = rel_diff(&a, &b)?;
        assert!(e <= REL, "{e}");
        Ok(())
    }

    #[test]
    fn fused_ops_run_on_half_precision_inputs() -> Result<()> {
        // bf16 activations are normalised in f32 and rounded back, like the primitives.
        let x = input(&[3, 32], 7)?.to_dtype(DType::BF16)?;
        let s = input(&[32], 8)?;
        let a = Kernels::Fused.gemma_rms_norm(&x, &s, 1e-6)?;
        let b = Kernels::Differentiable.gemma_rms_norm(&x, &s, 1e-6)?;
        assert_eq!(a.dtype(), DType::BF16);
        let e = rel_diff(&a.to_dtype(DType::F32)?, &b.to_dtype(DType::F32)?)?;
        // One bf16 rounding step (2⁻⁸) at most.
        assert!(e <= 2f32.powi(-8), "{e}");
        Ok(())
    }
}

//! Normalisation layers and the softmax, with backward passes (one-pass kernels on this CPU,
//! differentiable primitives elsewhere).

use candle_core::{DType, Result, Tensor};

use super::onepass;
use super::paths::fast_cpu;

/// Norms and softmax run in f32 for half-precision inputs, and in f64 for f64 inputs
/// (gradient checks against finite differences need the full precision).
pub fn compute_dtype(d: DType) -> DType {
    if d == DType::F64 {
        DType::F64
    } else {
        DType::F32
    }
}

/// Gemma RMSNorm: `y = x · rsqrt(mean(x²) + ε) · (1 + scale)`, computed in f32
/// (`GemmaRMSNorm` in Hugging Face `transformers/models/gemma/modeling_gemma.py`). On this CPU
/// one pass each way ([`super::onepass`]); elsewhere from primitives.
pub fn gemma_rms_norm(x: &Tensor, scale: &Tensor, eps: f64) -> Result<Tensor> {
    if !fast_cpu(x.device()) {
        return primitive::gemma_rms_norm(x, scale, eps);
    }
    let dtype = x.dtype();
    let cd = compute_dtype(dtype);
    onepass::gemma_rms_norm(&x.to_dtype(cd)?, &scale.to_dtype(cd)?, eps)?.to_dtype(dtype)
}

/// LayerNorm over the last axis: `(x − μ) / √(σ² + ε) · w + b` with the biased variance (SigLIP).
/// On this CPU one pass each way ([`super::onepass`]); elsewhere from primitives.
pub fn layer_norm(x: &Tensor, weight: &Tensor, bias: &Tensor, eps: f64) -> Result<Tensor> {
    if !fast_cpu(x.device()) {
        return primitive::layer_norm(x, weight, bias, eps);
    }
    let dtype = x.dtype();
    let cd = compute_dtype(dtype);
    let (w, b) = (weight.to_dtype(cd)?, bias.to_dtype(cd)?);
    onepass::layer_norm(&x.to_dtype(cd)?, &w, &b, eps)?.to_dtype(dtype)
}

/// Softmax over the last axis with a backward pass (`candle_nn::ops::softmax_last_dim` has
/// none): one pass each way on this CPU for f32 / f64, from primitives elsewhere.
pub fn softmax_last(x: &Tensor) -> Result<Tensor> {
    if fast_cpu(x.device()) && matches!(x.dtype(), DType::F32 | DType::F64) {
        return onepass::softmax_last(x);
    }
    primitive::softmax_last(x)
}

/// The same layers from differentiable candle primitives: what other devices (and
/// `ATVLA_GENERIC_PATHS=1`) run, and the reference the one-pass kernels are tested against.
pub mod primitive {
    use super::compute_dtype;
    use candle_core::{Result, Tensor, D};

    /// Gemma RMSNorm: `y = x · rsqrt(mean(x²) + ε) · (1 + scale)`, computed in f32
    /// (`GemmaRMSNorm` in Hugging Face `transformers/models/gemma/modeling_gemma.py`).
    pub fn gemma_rms_norm(x: &Tensor, scale: &Tensor, eps: f64) -> Result<Tensor> {
        let dtype = x.dtype();
        let cd = compute_dtype(dtype);
        let xf = x.to_dtype(cd)?;
        let var = xf.sqr()?.mean_keepdim(D::Minus1)?;
        let inv = (var + eps)?.sqrt()?.recip()?;
        let normed = xf.broadcast_mul(&inv)?;
        let gain = (scale.to_dtype(cd)? + 1.0)?;
        normed.broadcast_mul(&gain)?.to_dtype(dtype)
    }

    /// LayerNorm over the last axis: `(x − μ) / √(σ² + ε) · w + b` with the biased variance (SigLIP).
    pub fn layer_norm(x: &Tensor, weight: &Tensor, bias: &Tensor, eps: f64) -> Result<Tensor> {
        let dtype = x.dtype();
        let cd = compute_dtype(dtype);
        let xf = x.to_dtype(cd)?;
        let mean = xf.mean_keepdim(D::Minus1)?;
        let xc = xf.broadcast_sub(&mean)?;
        let var = xc.sqr()?.mean_keepdim(D::Minus1)?;
        let inv = (var + eps)?.sqrt()?.recip()?;
        xc.broadcast_mul(&inv)?
            .broadcast_mul(&weight.to_dtype(cd)?)?
            .broadcast_add(&bias.to_dtype(cd)?)?
            .to_dtype(dtype)
    }

    /// Softmax over the last axis from primitives (`candle_nn::ops::softmax_last_dim` has no backward).
    pub fn softmax_last(x: &Tensor) -> Result<Tensor> {
        let max = x.max_keepdim(D::Minus1)?.detach();
        let e = x.broadcast_sub(&max)?.exp()?;
        let s = e.sum_keepdim(D::Minus1)?;
        e.broadcast_div(&s)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn rms_norm_values() -> Result<()> {
        let d = Device::Cpu;
        let x = Tensor::new(&[[3f32, 4.0]], &d)?;
        let s = Tensor::new(&[0f32, 1.0], &d)?;
        let y = gemma_rms_norm(&x, &s, 0.0)?.to_vec2::<f32>()?;
        let r = (12.5f32).sqrt();
        assert!((y[0][0] - 3.0 / r).abs() < 1e-6);
        assert!((y[0][1] - 2.0 * 4.0 / r).abs() < 1e-6);
        Ok(())
    }

    #[test]
    fn layer_norm_values() -> Result<()> {
        let d = Device::Cpu;
        let x = Tensor::new(&[[1f32, 3.0]], &d)?;
        let w = Tensor::new(&[2f32, 2.0], &d)?;
        let b = Tensor::new(&[1f32, 0.0], &d)?;
        let y = layer_norm(&x, &w, &b, 0.0)?.to_vec2::<f32>()?;
        assert!((y[0][0] - (-2.0 + 1.0)).abs() < 1e-6);
        assert!((y[0][1] - 2.0).abs() < 1e-6);
        Ok(())
    }

    #[test]
    fn softmax_rows_sum_to_one_and_mask() -> Result<()> {
        let d = Device::Cpu;
        let big_neg = -2.381_976_3e38f32;
        let x = Tensor::new(&[[1f32, 2.0, big_neg], [big_neg, big_neg, big_neg]], &d)?;
        let y = softmax_last(&x)?.to_vec2::<f32>()?;
        assert!((y[0][0] + y[0][1] - 1.0).abs() < 1e-6 && y[0][2] == 0.0);
        // A fully masked row is uniform, as in the reference (finite big_neg).
        assert!((y[1][0] - 1.0 / 3.0).abs() < 1e-6);
        Ok(())
    }
}

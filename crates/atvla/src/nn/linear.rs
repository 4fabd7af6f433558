//! Affine layer `y = x·Wᵀ + b`, with an optional LoRA branch `+ (α/r)·(x·Aᵀ)·Bᵀ`.

use candle_core::{Result, Tensor};

/// Low-rank adapter: `A` is `[r, in]`, `B` is `[out, r]`, `scale = α / r`.
#[derive(Debug, Clone)]
pub struct Lora {
    pub a: Tensor,
    pub b: Tensor,
    pub scale: f64,
}

#[derive(Debug, Clone)]
pub struct Linear {
    /// `[out, in]`, the PyTorch layout of the checkpoints.
    pub weight: Tensor,
    pub bias: Option<Tensor>,
    pub lora: Option<Lora>,
}

impl Linear {
    pub fn new(weight: Tensor, bias: Option<Tensor>) -> Self {
        Self {
            weight,
            bias,
            lora: None,
        }
    }

    pub fn out_dim(&self) -> usize {
        self.weight.dims()[0]
    }

    pub fn in_dim(&self) -> usize {
        self.weight.dims()[1]
    }

    /// Applies the layer to the last axis of `x` (any rank ≥ 1).
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let dims = x.dims().to_vec();
        let last = *dims.last().unwrap_or(&0);
        let rows = x.elem_count() / last.max(1);
        // Flatten to one GEMM: candle's CPU matmul is fastest on a single 2-D product.
        let x2 = x.reshape((rows, last))?;
        let mut y = super::blas::x_wt(&x2, &self.weight)?;
        if let Some(lora) = &self.lora {
            let low = x2.matmul(&lora.a.t()?)?.matmul(&lora.b.t()?)?;
            y = (y + (low * lora.scale)?)?;
        }
        if let Some(b) = &self.bias {
            y = y.broadcast_add(b)?;
        }
        let mut out_dims = dims;
        if let Some(l) = out_dims.last_mut() {
            *l = self.out_dim();
        }
        y.reshape(out_dims)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device};

    #[test]
    fn matches_manual() -> Result<()> {
        let d = Device::Cpu;
        let w = Tensor::new(&[[1f32, 2., 3.], [4., 5., 6.]], &d)?;
        let b = Tensor::new(&[0.5f32, -1.0], &d)?;
        let l = Linear::new(w, Some(b));
        let x = Tensor::new(&[[[1f32, 0., -1.]]], &d)?;
        let y = l.forward(&x)?.flatten_all()?.to_vec1::<f32>()?;
        assert_eq!(y, vec![1.0 - 3.0 + 0.5, 4.0 - 6.0 - 1.0]);
        assert_eq!(l.forward(&x)?.dims(), &[1, 1, 2]);
        let _ = DType::F32;
        Ok(())
    }

    #[test]
    fn lora_adds_low_rank_term() -> Result<()> {
        let d = Device::Cpu;
        let w = Tensor::zeros((2, 3), DType::F32, &d)?;
        let mut l = Linear::new(w, None);
        l.lora = Some(Lora {
            a: Tensor::new(&[[1f32, 1., 1.]], &d)?,
            b: Tensor::new(&[[2f32], [3.]], &d)?,
            scale: 0.5,
        });
        let x = Tensor::new(&[[1f32, 2., 3.]], &d)?;
        let y = l.forward(&x)?.to_vec2::<f32>()?;
        assert_eq!(y, vec![vec![6.0, 9.0]]);
        Ok(())
    }
}

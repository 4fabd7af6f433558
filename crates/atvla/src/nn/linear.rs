//! Affine layer `y = x·Wᵀ + b`, with an optional LoRA branch `+ (α/r)·(x·Aᵀ)·Bᵀ`.

use std::sync::Arc;

use candle_core::{Result, Tensor};

use super::gemm;
use super::mkl::PackedBf16;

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
    /// `weight` in MKL's packed bf16 format ([`Linear::pack`]), serving the forward product.
    packed: Option<Arc<PackedBf16>>,
}

impl Linear {
    pub fn new(weight: Tensor, bias: Option<Tensor>) -> Self {
        Self {
            weight,
            bias,
            lora: None,
            packed: None,
        }
    }

    /// Packs a frozen bf16 weight once for the CPU's bf16 GEMM (inference), where that path
    /// runs ([`gemm::pack`]); a no-op otherwise. Call it after `weight` is final: the pack is
    /// a copy (about the weight's size) and does not follow later changes of `weight`.
    pub fn pack(&mut self) -> Result<()> {
        self.packed = gemm::pack(&self.weight)?;
        Ok(())
    }

    /// Whether [`Linear::pack`] made a packed copy.
    pub fn is_packed(&self) -> bool {
        self.packed.is_some()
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
        let mut y = gemm::x_wt_packed(&x2, &self.weight, self.packed.as_ref())?;
        if let Some(lora) = &self.lora {
            // Through `x_wt` too: a frozen input then costs no gradient of its own here. The
            // f32 factors run in the base's dtype (a differentiable cast), so an adapter sits
            // over a bf16 base unchanged.
            let (a, b) = (lora.a.to_dtype(x2.dtype())?, lora.b.to_dtype(x2.dtype())?);
            let low = gemm::x_wt(&gemm::x_wt(&x2, &a)?, &b)?;
            y = (y + (low * lora.scale)?)?;
        }
        if let Some(b) = &self.bias {
            y = y.broadcast_add(&b.to_dtype(y.dtype())?)?;
        }
        let mut out_dims = dims;
        if let Some(l) = out_dims.last_mut() {
            *l = self.out_dim();
        }
        y.reshape(out_dims)
    }
}

impl Lora {
    /// `(α/r)·B·A`, the adapter's update of the weight, in f32.
    pub fn delta(&self) -> Result<Tensor> {
        let a = self.a.to_dtype(candle_core::DType::F32)?;
        let b = self.b.to_dtype(candle_core::DType::F32)?;
        b.matmul(&a)? * self.scale
    }
}

impl Linear {
    /// The plain layer equal to this one with its adapter folded in, `W + (α/r)·B·A`, in the
    /// weight's dtype (the merge-and-export of a LoRA fine-tune).
    pub fn merged(&self) -> Result<Linear> {
        let weight = match &self.lora {
            None => self.weight.clone(),
            Some(l) => {
                let dt = self.weight.dtype();
                (self.weight.to_dtype(candle_core::DType::F32)? + l.delta()?)?.to_dtype(dt)?
            }
        };
        Ok(Linear::new(weight, self.bias.clone()))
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

    /// A frozen base under trainable LoRA factors: the `GradStore` holds entries for `A` and
    /// `B` and none for the base weight, the bias or the (frozen) input.
    #[test]
    fn frozen_base_gets_no_gradient_under_lora() -> Result<()> {
        let d = Device::Cpu;
        for dtype in [DType::F32, DType::F64] {
            let w = Tensor::randn(0f32, 1.0, (5, 4), &d)?.to_dtype(dtype)?;
            let bias = Tensor::randn(0f32, 1.0, 5, &d)?.to_dtype(dtype)?;
            let a = candle_core::Var::from_tensor(
                &Tensor::randn(0f32, 1.0, (2, 4), &d)?.to_dtype(dtype)?,
            )?;
            let b = candle_core::Var::from_tensor(
                &Tensor::randn(0f32, 1.0, (5, 2), &d)?.to_dtype(dtype)?,
            )?;
            let mut l = Linear::new(w.clone(), Some(bias.clone()));
            l.lora = Some(Lora {
                a: a.as_tensor().clone(),
                b: b.as_tensor().clone(),
                scale: 2.0,
            });
            let x = Tensor::randn(0f32, 1.0, (2, 3, 4), &d)?.to_dtype(dtype)?;
            let grads = l.forward(&x)?.sqr()?.sum_all()?.backward()?;
            assert!(
                grads.get(a.as_tensor()).is_some(),
                "{dtype:?}: A has a gradient"
            );
            assert!(
                grads.get(b.as_tensor()).is_some(),
                "{dtype:?}: B has a gradient"
            );
            assert!(
                grads.get(&w).is_none(),
                "{dtype:?}: frozen weight got a gradient"
            );
            assert!(
                grads.get(&bias).is_none(),
                "{dtype:?}: frozen bias got a gradient"
            );
            assert!(
                grads.get(&x).is_none(),
                "{dtype:?}: frozen input got a gradient"
            );
        }
        Ok(())
    }

    /// Folding the adapter into the weight gives the unmerged layer's outputs.
    #[test]
    fn merged_lora_gives_unmerged_outputs() -> Result<()> {
        let d = Device::Cpu;
        let mut l = Linear::new(
            Tensor::randn(0f32, 1.0, (6, 5), &d)?,
            Some(Tensor::randn(0f32, 1.0, 6, &d)?),
        );
        l.lora = Some(Lora {
            a: Tensor::randn(0f32, 1.0, (3, 5), &d)?,
            b: Tensor::randn(0f32, 1.0, (6, 3), &d)?,
            scale: 0.75,
        });
        let x = Tensor::randn(0f32, 1.0, (4, 5), &d)?;
        let m = l.merged()?;
        assert!(m.lora.is_none());
        let diff = (l.forward(&x)? - m.forward(&x)?)?
            .abs()?
            .flatten_all()?
            .max(0)?;
        // Two f32 summation orders of O(10) terms of O(1).
        assert!(diff.to_scalar::<f32>()? < 1e-4);
        Ok(())
    }

    /// f32 factors over a bf16 base: the forward runs, and the gradients reach the f32 `Var`s
    /// in f32 while the bf16 weight gets none.
    #[test]
    fn f32_lora_over_bf16_base() -> Result<()> {
        let d = Device::Cpu;
        let w = Tensor::randn(0f32, 1.0, (5, 4), &d)?.to_dtype(DType::BF16)?;
        let a = candle_core::Var::from_tensor(&Tensor::randn(0f32, 1.0, (2, 4), &d)?)?;
        let b = candle_core::Var::from_tensor(&Tensor::randn(0f32, 1.0, (5, 2), &d)?)?;
        let mut l = Linear::new(w.clone(), None);
        l.lora = Some(Lora {
            a: a.as_tensor().clone(),
            b: b.as_tensor().clone(),
            scale: 1.0,
        });
        let x = Tensor::randn(0f32, 1.0, (3, 4), &d)?.to_dtype(DType::BF16)?;
        let y = l.forward(&x)?;
        assert_eq!(y.dtype(), DType::BF16);
        let grads = y.to_dtype(DType::F32)?.sqr()?.sum_all()?.backward()?;
        assert!(grads.get(&w).is_none());
        for v in [&a, &b] {
            let g = grads.get(v.as_tensor()).expect("factor gradient");
            assert_eq!(g.dtype(), DType::F32);
        }
        Ok(())
    }
}

//! The bounding-box predictor of §Training Objective and Paradigm, supervised by `L_cp`
//! (eq. training-objective: "`L_cp` supervises the predicted crop coordinates").
//!
//! The paper names the head but not its input or loss; ours:
//!
//! - **reads** the mean of Gemma's final-normed outputs over the valid tokens of the *base*
//!   prefix (image patches, registers, text). The crop segment is left out: it carries the
//!   crop-position embedding of the very box to predict. The base prefix never attends to the
//!   crop (prefix-LM mask), so its outputs cannot see the box either;
//! - **predicts** `(c_x, c_y, w, h) = σ(MLP(·))`, `d_LLM → hidden → 4` with tanh-GELU, turned into
//!   `b̂ = (c_x − w/2, c_y − h/2, c_x + w/2, c_y + h/2)`: the box normalised by the crop camera's
//!   original frame, the frame of the crop-position MLP's input `e_b` (eq. aug-prefix);
//! - **loss** `L_cp = mean|b̂ − b_gt|₁ + (1 − GIoU(b̂, b_gt))` per sample (DETR's box loss, with
//!   unit weights; Carion et al. 2020, Rezatofighi et al. 2019).

use candle_core::{DType, Tensor};

use crate::error::{Error, Result};
use crate::model::params::Params;
use crate::nn::{act, Linear};

/// Where the box head sits in the checkpoint (top level, beside `crop_pos_mlp`).
pub const BOX_HEAD: &str = "box_head";

/// `b̂ = box(σ(MLP(pooled)))`, `d_LLM → hidden → 4`.
pub struct BoxHead {
    pub fc1: Linear,
    pub fc2: Linear,
}

impl BoxHead {
    /// Reads `fc1`, `fc2` under `p` (f32).
    pub fn load(p: &Params, hidden: usize, width: usize) -> Result<Self> {
        Ok(Self {
            fc1: p.pp("fc1").linear(hidden, width, DType::F32)?,
            fc2: p.pp("fc2").linear(4, hidden, DType::F32)?,
        })
    }

    /// `[B, d_LLM]` pooled prefix → `[B, 4]` normalised `(x1, y1, x2, y2)`.
    pub fn forward(&self, pooled: &Tensor) -> Result<Tensor> {
        let x = pooled.to_dtype(DType::F32)?;
        let raw = self.fc2.forward(&act::gelu_tanh(&self.fc1.forward(&x)?)?)?;
        // σ from primitives: candle-nn's fused sigmoid is not on the differentiable path.
        let s = (raw.neg()?.exp()? + 1.0)?.recip()?;
        let c = s.narrow(1, 0, 2)?;
        let half = (s.narrow(1, 2, 2)? * 0.5)?;
        Ok(Tensor::cat(&[(&c - &half)?, (&c + &half)?], 1)?)
    }
}

/// The mean over valid tokens of `hidden` (`[B, S, D]`) among the first `len` tokens.
pub fn masked_mean(hidden: &Tensor, valid: &[Vec<bool>], len: usize) -> Result<Tensor> {
    let (b, s, _) = hidden.dims3()?;
    if valid.len() != b || len > s || valid.iter().any(|v| v.len() < len) {
        return Err(Error::input(format!(
            "box head: validity {}×… does not cover {len} of the {s} tokens of {b} rows",
            valid.len()
        )));
    }
    let mut w = vec![0f32; b * len];
    for (i, v) in valid.iter().enumerate() {
        let n = v[..len].iter().filter(|&&x| x).count().max(1) as f32;
        for (j, &ok) in v[..len].iter().enumerate() {
            if ok {
                w[i * len + j] = 1.0 / n;
            }
        }
    }
    let w = Tensor::from_vec(w, (b, 1, len), hidden.device())?.to_dtype(hidden.dtype())?;
    Ok(w.matmul(&hidden.narrow(1, 0, len)?.contiguous()?)?
        .squeeze(1)?)
}

/// `L_cp` per row: `mean|b̂ − b|₁ + 1 − GIoU(b̂, b)` for `[B, 4]` boxes `(x1, y1, x2, y2)`.
pub fn box_loss(pred: &Tensor, target: &Tensor) -> Result<Tensor> {
    let l1 = (pred - target)?.abs()?.mean(1)?;
    Ok((l1 + (1.0 - giou(pred, target)?)?)?)
}

/// Generalised IoU of row-aligned boxes (`[B, 4]` → `[B]`): `IoU − |C \ (A ∪ B)| / |C|`, `C`
/// the smallest box enclosing both. Differentiable in both arguments (for proper boxes).
pub fn giou(a: &Tensor, b: &Tensor) -> Result<Tensor> {
    let col = |t: &Tensor, i: usize| t.narrow(1, i, 1).and_then(|x| x.squeeze(1));
    let (ax1, ay1, ax2, ay2) = (col(a, 0)?, col(a, 1)?, col(a, 2)?, col(a, 3)?);
    let (bx1, by1, bx2, by2) = (col(b, 0)?, col(b, 1)?, col(b, 2)?, col(b, 3)?);
    let area = |x1: &Tensor, y1: &Tensor, x2: &Tensor, y2: &Tensor| -> Result<Tensor> {
        Ok(((x2 - x1)?.relu()? * (y2 - y1)?.relu()?)?)
    };
    let inter = area(
        &ax1.maximum(&bx1)?,
        &ay1.maximum(&by1)?,
        &ax2.minimum(&bx2)?,
        &ay2.minimum(&by2)?,
    )?;
    let union = ((area(&ax1, &ay1, &ax2, &ay2)? + area(&bx1, &by1, &bx2, &by2)?)? - &inter)?;
    let hull = area(
        &ax1.minimum(&bx1)?,
        &ay1.minimum(&by1)?,
        &ax2.maximum(&bx2)?,
        &ay2.maximum(&by2)?,
    )?;
    let eps = 1e-7;
    let iou = (&inter / (&union + eps)?)?;
    Ok((iou - ((&hull - &union)? / (&hull + eps)?)?)?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::gradcheck;
    use candle_core::Device;

    fn giou64(a: [f64; 4], b: [f64; 4]) -> f64 {
        let area = |x: [f64; 4]| (x[2] - x[0]).max(0.0) * (x[3] - x[1]).max(0.0);
        let inter = area([
            a[0].max(b[0]),
            a[1].max(b[1]),
            a[2].min(b[2]),
            a[3].min(b[3]),
        ]);
        let union = area(a) + area(b) - inter;
        let hull = area([
            a[0].min(b[0]),
            a[1].min(b[1]),
            a[2].max(b[2]),
            a[3].max(b[3]),
        ]);
        inter / (union + 1e-7) - (hull - union) / (hull + 1e-7)
    }

    #[test]
    fn giou_matches_float64_and_its_known_values() -> Result<()> {
        let d = Device::Cpu;
        let boxes = [
            ([0.1, 0.1, 0.5, 0.5], [0.1, 0.1, 0.5, 0.5]), // identical: 1
            ([0.0, 0.0, 0.2, 0.2], [0.8, 0.8, 1.0, 1.0]), // far apart: → −1 + 0.08
            ([0.0, 0.0, 0.4, 0.4], [0.2, 0.2, 0.6, 0.6]),
        ];
        let n = boxes.len();
        let a = Tensor::from_vec(boxes.iter().flat_map(|x| x.0).collect(), (n, 4), &d)?;
        let b = Tensor::from_vec(boxes.iter().flat_map(|x| x.1).collect(), (n, 4), &d)?;
        let got = giou(&a, &b)?.to_vec1::<f64>()?;
        for (g, (x, y)) in got.iter().zip(&boxes) {
            assert!((g - giou64(*x, *y)).abs() < 1e-12);
        }
        assert!((got[0] - 1.0).abs() < 1e-6);
        assert!((got[1] - (-1.0 + 0.08)).abs() < 1e-6, "{}", got[1]);
        // A perfect prediction costs nothing, up to the 1e-7 guards (relative to areas ≥ 0.04).
        let l = box_loss(&a, &a)?.to_vec1::<f64>()?;
        assert!(l.iter().all(|v| v.abs() < 1e-5), "{l:?}");
        Ok(())
    }

    #[test]
    fn box_loss_passes_finite_differences() -> Result<()> {
        // Overlapping, proper boxes (GIoU is smooth there).
        let p = candle_core::Var::from_tensor(&Tensor::new(
            &[[0.12f64, 0.2, 0.55, 0.61], [0.3, 0.05, 0.7, 0.4]],
            &Device::Cpu,
        )?)?;
        let t = Tensor::new(
            &[[0.1f64, 0.25, 0.5, 0.6], [0.35, 0.1, 0.8, 0.5]],
            &Device::Cpu,
        )?;
        let f = || -> candle_core::Result<Tensor> {
            box_loss(p.as_tensor(), &t)
                .map_err(|e| candle_core::Error::Msg(e.to_string()))?
                .sum_all()
        };
        let worst = gradcheck::check(std::slice::from_ref(&p), f, 8)?;
        assert!(worst < 1e-6, "{worst}");
        Ok(())
    }

    #[test]
    fn masked_mean_skips_padding_and_the_crop() -> Result<()> {
        let h = Tensor::new(
            &[[[1f32, 0.0], [3.0, 2.0], [100.0, 100.0], [50.0, 50.0]]],
            &Device::Cpu,
        )?;
        // Token 2 is padding, token 3 lies past `len` (a crop token).
        let m = masked_mean(&h, &[vec![true, true, false, true]], 3)?.to_vec2::<f32>()?;
        assert_eq!(m, vec![vec![2.0, 1.0]]);
        Ok(())
    }
}

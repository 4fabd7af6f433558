//! Rotary position embedding, half-split (`rotate_half`) as in Gemma (`apply_rotary_pos_emb` in
//! Hugging Face `transformers/models/gemma/modeling_gemma.py`).

use candle_core::{Device, Result, Tensor};

/// `cos`, `sin` of shape `[B, S, head_dim]` for integer positions `[B][S]`, computed in f32 like
/// the reference: `inv_freq_i = 1 / θ^(2i/d)`, `emb = [pos·inv_freq, pos·inv_freq]`.
pub fn rope_tables(
    positions: &[Vec<i64>],
    head_dim: usize,
    theta: f64,
    device: &Device,
) -> Result<(Tensor, Tensor)> {
    let half = head_dim / 2;
    let theta = theta as f32;
    let inv_freq: Vec<f32> = (0..half)
        .map(|i| 1.0f32 / theta.powf((2 * i) as f32 / head_dim as f32))
        .collect();
    let b = positions.len();
    let s = positions.first().map(|p| p.len()).unwrap_or(0);
    let mut cos = Vec::with_capacity(b * s * head_dim);
    let mut sin = Vec::with_capacity(b * s * head_dim);
    for row in positions {
        for &p in row {
            let p = p as f32;
            for _half in 0..2 {
                for f in &inv_freq {
                    let a = f * p;
                    cos.push(a.cos());
                    sin.push(a.sin());
                }
            }
        }
    }
    let cos = Tensor::from_vec(cos, (b, s, head_dim), device)?;
    let sin = Tensor::from_vec(sin, (b, s, head_dim), device)?;
    Ok((cos, sin))
}

/// Applies RoPE to `x: [B, heads, S, head_dim]` with tables `[B, S, head_dim]`:
/// `x·cos + rotate_half(x)·sin`, `rotate_half([x1, x2]) = [−x2, x1]`.
pub fn apply_rope(x: &Tensor, cos: &Tensor, sin: &Tensor) -> Result<Tensor> {
    let dtype = x.dtype();
    let hd = x.dim(3)?;
    let half = hd / 2;
    let x1 = x.narrow(3, 0, half)?;
    let x2 = x.narrow(3, half, half)?;
    let rot = Tensor::cat(&[&x2.neg()?, &x1], 3)?;
    let cos = cos.unsqueeze(1)?.to_dtype(dtype)?;
    let sin = sin.unsqueeze(1)?.to_dtype(dtype)?;
    x.broadcast_mul(&cos)? + rot.broadcast_mul(&sin)?
}

/// Convenience for tests: rotary tables in f64 for a reference computation.
pub fn rope_reference(x: &[f64], pos: f64, theta: f64) -> Vec<f64> {
    let hd = x.len();
    let half = hd / 2;
    let mut out = vec![0.0; hd];
    for i in 0..half {
        let f = 1.0 / theta.powf((2 * i) as f64 / hd as f64);
        let (s, c) = (pos * f).sin_cos();
        out[i] = x[i] * c - x[i + half] * s;
        out[i + half] = x[i + half] * c + x[i] * s;
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn matches_f64_reference() -> Result<()> {
        let d = Device::Cpu;
        let hd = 8;
        let xs: Vec<f32> = (0..hd).map(|i| (i as f32 * 0.37).sin()).collect();
        let x = Tensor::from_vec(xs.clone(), (1, 1, 1, hd), &d)?;
        for pos in [0i64, 1, 7, 300] {
            let (c, s) = rope_tables(&[vec![pos]], hd, 10_000.0, &d)?;
            let y = apply_rope(&x, &c, &s)?.flatten_all()?.to_vec1::<f32>()?;
            let xd: Vec<f64> = xs.iter().map(|&v| v as f64).collect();
            let r = rope_reference(&xd, pos as f64, 10_000.0);
            for (a, b) in y.iter().zip(r.iter()) {
                assert!((*a as f64 - b).abs() < 1e-4, "pos {pos}: {a} vs {b}");
            }
        }
        Ok(())
    }
}

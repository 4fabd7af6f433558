//! Finite-difference gradient checks in f64, one per layer, and a guard against fused candle ops
//! that silently drop gradients (built with `apply_op*_no_bwd` in `candle-nn/src/ops.rs`) anywhere
//! but behind `Kernels::Fused`.

use candle_core::{DType, Device, Result, Tensor, Var};

/// Pseudo-random f64 tensor in [-1, 1) (deterministic, no RNG dependency in tests).
pub fn det_tensor(shape: &[usize], seed: u64) -> Result<Tensor> {
    let n: usize = shape.iter().product();
    let mut s = seed
        .wrapping_mul(0x9E37_79B9_7F4A_7C15)
        .wrapping_add(0xD1B5_4A32_D192_ED03);
    let v: Vec<f64> = (0..n)
        .map(|_| {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            (s >> 11) as f64 / (1u64 << 53) as f64 * 2.0 - 1.0
        })
        .collect();
    Tensor::from_vec(v, shape, &Device::Cpu)
}

/// Compares autograd's gradient of `f` w.r.t. every var with central differences
/// (step 1e-5, in f64) on up to `probes` coordinates each; returns the worst relative error.
pub fn check<F>(vars: &[Var], f: F, probes: usize) -> Result<f64>
where
    F: Fn() -> Result<Tensor>,
{
    let loss = f()?;
    let grads = loss.backward()?;
    let mut worst = 0f64;
    for var in vars {
        let g = grads
            .get(var.as_tensor())
            .ok_or_else(|| candle_core::Error::Msg("no gradient reached a variable".into()))?
            .flatten_all()?
            .to_vec1::<f64>()?;
        let base = var.as_tensor().flatten_all()?.to_vec1::<f64>()?;
        let n = base.len();
        let step = (n / probes.max(1)).max(1);
        for i in (0..n).step_by(step).take(probes) {
            let h = 1e-5;
            let mut plus = base.clone();
            plus[i] += h;
            var.set(&Tensor::from_vec(plus, var.shape(), &Device::Cpu)?)?;
            let fp = f()?.to_scalar::<f64>()?;
            let mut minus = base.clone();
            minus[i] -= h;
            var.set(&Tensor::from_vec(minus, var.shape(), &Device::Cpu)?)?;
            let fm = f()?.to_scalar::<f64>()?;
            var.set(&Tensor::from_vec(base.clone(), var.shape(), &Device::Cpu)?)?;
            let fd = (fp - fm) / (2.0 * h);
            let err = (fd - g[i]).abs() / (1e-6 + fd.abs().max(g[i].abs()));
            worst = worst.max(err);
        }
    }
    Ok(worst)
}

/// A scalar that depends on every output element non-uniformly.
pub fn weighted_sum(t: &Tensor, seed: u64) -> Result<Tensor> {
    let w = det_tensor(t.dims(), seed)?.to_dtype(t.dtype())?;
    (t * w)?.sum_all()
}

pub fn var(shape: &[usize], seed: u64) -> Result<Var> {
    Var::from_tensor(&det_tensor(shape, seed)?.to_dtype(DType::F64)?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::GemmaConfig;
    use crate::model::gemma::{joint_layer, GemmaLayer, LayerContext, StreamIn};
    use crate::model::masks::{additive, block_after_cache, make_att_2d};
    use crate::nn::norm::{gemma_rms_norm, layer_norm, softmax_last};
    use crate::nn::rope::{apply_rope, rope_tables};
    use crate::nn::{attention, AttentionOptions, Kernels, KvBlock, Linear, Lora};

    const TOL: f64 = 1e-6;

    #[test]
    fn linear_with_lora() -> Result<()> {
        let (w, b, a, bb, x) = (
            var(&[5, 4], 1)?,
            var(&[5], 2)?,
            var(&[2, 4], 3)?,
            var(&[5, 2], 4)?,
            var(&[3, 4], 5)?,
        );
        let f = || {
            let mut l = Linear::new(w.as_tensor().clone(), Some(b.as_tensor().clone()));
            l.lora = Some(Lora {
                a: a.as_tensor().clone(),
                b: bb.as_tensor().clone(),
                scale: 0.5,
            });
            weighted_sum(&l.forward(x.as_tensor())?, 9)
        };
        let e = check(
            &[w.clone(), b.clone(), a.clone(), bb.clone(), x.clone()],
            f,
            12,
        )?;
        assert!(e < TOL, "{e}");
        Ok(())
    }

    #[test]
    fn rms_norm() -> Result<()> {
        let (x, s) = (var(&[3, 6], 11)?, var(&[6], 12)?);
        let f = || weighted_sum(&gemma_rms_norm(x.as_tensor(), s.as_tensor(), 1e-6)?, 13);
        let e = check(&[x.clone(), s.clone()], f, 18)?;
        assert!(e < TOL, "{e}");
        Ok(())
    }

    #[test]
    fn layer_norm_grad() -> Result<()> {
        let (x, w, b) = (var(&[3, 6], 21)?, var(&[6], 22)?, var(&[6], 23)?);
        let f = || {
            weighted_sum(
                &layer_norm(x.as_tensor(), w.as_tensor(), b.as_tensor(), 1e-6)?,
                24,
            )
        };
        let e = check(&[x.clone(), w.clone(), b.clone()], f, 18)?;
        assert!(e < TOL, "{e}");
        Ok(())
    }

    #[test]
    fn softmax_grad() -> Result<()> {
        let x = var(&[4, 5], 31)?;
        let f = || weighted_sum(&softmax_last(x.as_tensor())?, 32);
        let e = check(std::slice::from_ref(&x), f, 20)?;
        assert!(e < TOL, "{e}");
        Ok(())
    }

    #[test]
    fn rope_grad() -> Result<()> {
        let x = var(&[2, 3, 4, 8], 41)?;
        let pos = vec![vec![0i64, 3, 5, 9], vec![1, 2, 3, 4]];
        let (c, s) = rope_tables(&pos, 8, 10_000.0, &Device::Cpu)?;
        let f = || weighted_sum(&apply_rope(x.as_tensor(), &c, &s)?, 42);
        let e = check(std::slice::from_ref(&x), f, 30)?;
        assert!(e < TOL, "{e}");
        Ok(())
    }

    #[test]
    fn activation_grads() -> Result<()> {
        let x = var(&[3, 7], 43)?;
        let silu = || weighted_sum(&x.as_tensor().silu()?, 44);
        let e = check(std::slice::from_ref(&x), silu, 21)?;
        assert!(e < TOL, "silu {e}");
        // Our tanh-GELU op carries the exact derivative (candle's own uses 6-digit constants).
        let gelu = || weighted_sum(&crate::nn::act::gelu_tanh(x.as_tensor())?, 45);
        let e = check(std::slice::from_ref(&x), gelu, 21)?;
        assert!(e < TOL, "gelu {e}");
        Ok(())
    }

    #[test]
    fn grouped_attention_with_cache() -> Result<()> {
        let (bc, groups, h, hkv, sq, sp, d) = (1, 2, 4, 2, 3, 4, 4);
        let q = var(&[bc * groups, h, sq, d], 51)?;
        let kn = var(&[bc * groups, hkv, sq, d], 52)?;
        let vn = var(&[bc * groups, hkv, sq, d], 53)?;
        let kp = var(&[bc, hkv, sp, d], 54)?;
        let vp = var(&[bc, hkv, sp, d], 55)?;
        let rows: Vec<Vec<Vec<bool>>> = (0..bc * groups)
            .map(|_| block_after_cache(&[true, false, true, true], &[true; 3], &[1, 1, 0]))
            .collect();
        let mask = additive(&rows, &Device::Cpu)?.to_dtype(DType::F64)?;
        let f = || {
            let a = attention(
                q.as_tensor(),
                &KvBlock {
                    k: kn.as_tensor().clone(),
                    v: vn.as_tensor().clone(),
                },
                Some(&KvBlock {
                    k: kp.as_tensor().clone(),
                    v: vp.as_tensor().clone(),
                }),
                Some(&mask),
                &AttentionOptions {
                    groups,
                    scale: 0.5,
                    probs: false,
                    kernels: Kernels::Differentiable,
                },
            )?;
            weighted_sum(&a.out, 56)
        };
        let e = check(
            &[q.clone(), kn.clone(), vn.clone(), kp.clone(), vp.clone()],
            f,
            16,
        )?;
        assert!(e < TOL, "{e}");
        Ok(())
    }

    fn gemma_layer(width: usize, cfg: &GemmaConfig, seed: u64) -> Result<(GemmaLayer, Vec<Var>)> {
        let qd = cfg.num_heads * cfg.head_dim;
        let kvd = cfg.num_kv_heads * cfg.head_dim;
        let shapes: [&[usize]; 9] = [
            &[width],
            &[width],
            &[qd, width],
            &[kvd, width],
            &[kvd, width],
            &[width, qd],
            &[cfg.mlp_dim, width],
            &[cfg.mlp_dim, width],
            &[width, cfg.mlp_dim],
        ];
        let vars: Vec<Var> = shapes
            .iter()
            .enumerate()
            .map(|(i, s)| {
                let v = det_tensor(s, seed + i as u64)?;
                Var::from_tensor(&(v * 0.5)?)
            })
            .collect::<Result<_>>()?;
        let t = |i: usize| vars[i].as_tensor().clone();
        let l = GemmaLayer {
            qkv: None,
            gate_up: None,
            input_norm: t(0),
            post_attn_norm: t(1),
            q: Linear::new(t(2), None),
            k: Linear::new(t(3), None),
            v: Linear::new(t(4), None),
            o: Linear::new(t(5), None),
            gate: Linear::new(t(6), None),
            up: Linear::new(t(7), None),
            down: Linear::new(t(8), None),
        };
        Ok((l, vars))
    }

    /// Both streams, their own weights, one softmax: the training path of π0.
    #[test]
    fn joint_two_stream_layer() -> Result<()> {
        let c0 = GemmaConfig {
            width: 8,
            depth: 1,
            mlp_dim: 12,
            num_heads: 2,
            num_kv_heads: 1,
            head_dim: 4,
            vocab_size: 0,
            rms_norm_eps: 1e-6,
        };
        let c1 = GemmaConfig {
            width: 6,
            mlp_dim: 10,
            ..c0.clone()
        };
        let (l0, mut v0) = gemma_layer(8, &c0, 100)?;
        let (l1, v1) = gemma_layer(6, &c1, 200)?;
        let x0 = var(&[1, 3, 8], 61)?;
        let x1 = var(&[1, 2, 6], 62)?;
        let valid = [true, true, false, true, true];
        let ar = [0, 0, 0, 1, 1];
        let mask = additive(&[make_att_2d(&valid, &ar)], &Device::Cpu)?.to_dtype(DType::F64)?;
        let (c, s) = rope_tables(&[vec![0, 1, 1, 2, 3]], 4, 10_000.0, &Device::Cpu)?;
        let f = || {
            let out = joint_layer(
                &[
                    StreamIn {
                        layer: &l0,
                        cfg: &c0,
                        x: x0.as_tensor(),
                    },
                    StreamIn {
                        layer: &l1,
                        cfg: &c1,
                        x: x1.as_tensor(),
                    },
                ],
                &LayerContext {
                    cos: &c,
                    sin: &s,
                    mask: &mask,
                    groups: 1,
                    probs: false,
                    kernels: Kernels::Differentiable,
                },
                None,
            )
            .map_err(|e| candle_core::Error::Msg(e.to_string()))?;
            // The invalid query (token 2) is left out: its fully masked row is numerically flat
            // (logits vanish next to big_neg) while autograd still sees softmax's slope. The
            // loss never depends on invalid rows, since no valid token attends to them.
            let keep = Tensor::from_vec(vec![1f64, 1.0, 0.0], (1, 3, 1), &Device::Cpu)?;
            weighted_sum(&out.xs[0].broadcast_mul(&keep)?, 63)? + weighted_sum(&out.xs[1], 64)?
        };
        v0.extend(v1);
        v0.push(x0.clone());
        v0.push(x1.clone());
        let e = check(&v0, f, 6)?;
        assert!(e < TOL, "{e}");
        Ok(())
    }

    /// Trainable code must not call candle's fused ops that have no backward pass: they may be
    /// named only in `nn/kernels.rs`, inside `Kernels::Fused`, which the loss never selects
    /// (`tests/model_equivalence.rs` checks the loss's gradients with `Fused` inference kernels).
    #[test]
    fn no_gradient_dropping_ops_in_sources() {
        let banned = [
            "softmax_last_dim",
            "ops::rms_norm",
            "ops::layer_norm",
            "candle_nn::RmsNorm",
            "candle_nn::LayerNorm",
            "rotary_emb::rope",
            "ops::sdpa",
            "flash_attn",
        ];
        let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
        let mut stack = vec![root];
        let mut hits = Vec::new();
        while let Some(dir) = stack.pop() {
            for entry in std::fs::read_dir(&dir).unwrap() {
                let p = entry.unwrap().path();
                if p.is_dir() {
                    stack.push(p);
                } else if p.extension().is_some_and(|e| e == "rs")
                    && !p.ends_with("nn/gradcheck.rs")
                    && !p.ends_with("nn/kernels.rs")
                {
                    let text = std::fs::read_to_string(&p).unwrap();
                    // Comments may name the banned ops; code may not.
                    for line in text.lines().filter(|l| !l.trim_start().starts_with("//")) {
                        for b in banned {
                            if line.contains(b) {
                                hits.push(format!("{}: {b}", p.display()));
                            }
                        }
                    }
                }
            }
        }
        assert!(hits.is_empty(), "gradient-dropping ops found: {hits:?}");
    }

    /// Inside `nn/kernels.rs`, each fused op sits in a `Kernels::Fused` arm.
    #[test]
    fn fused_ops_only_in_fused_arms() {
        let text = include_str!("kernels.rs");
        let code = &text[..text.find("#[cfg(test)]").unwrap_or(text.len())];
        let mut arm = "";
        for line in code.lines().filter(|l| !l.trim_start().starts_with("//")) {
            if let Some(a) = ["Kernels::Fused =>", "Kernels::Differentiable =>"]
                .into_iter()
                .find(|a| line.contains(a))
            {
                arm = a;
            }
            if line.contains("candle_nn::ops::") {
                assert_eq!(arm, "Kernels::Fused =>", "fused op outside its arm: {line}");
            }
        }
    }
}

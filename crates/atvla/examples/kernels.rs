//! Micro-benchmark of the kernels whose speed-ups the source comments quote (not a test):
//! `cargo run --release -p atvla --example kernels` (prefix with `RAYON_NUM_THREADS=2` to match).
//! The last block times `Kernels::Fused` against `Kernels::Differentiable`, per op at π0's real
//! shapes and end to end (prefill + 10-step sampling on a small random π0); `Kernels::INFERENCE`
//! is set from it.

use std::time::Instant;

use atvla::model::{Kernels, Pi0Model, PrefillOptions, PrefixInputs, SampleOptions};
use candle_core::{DType, Device, Result, Tensor};

fn time<F: FnMut() -> Result<Tensor>>(name: &str, reps: usize, mut f: F) -> Result<f64> {
    f()?;
    let t = Instant::now();
    for _ in 0..reps {
        f()?;
    }
    let us = t.elapsed().as_secs_f64() * 1e6 / reps as f64;
    println!("{name:<52} {us:>10.1} µs");
    Ok(us)
}

fn main() -> anyhow::Result<()> {
    let d = Device::Cpu;
    println!("BLAS backend: {:?}", atvla::nn::blas::backend());
    let g = Tensor::randn(0f32, 1., (304, 16384), &d)?;
    time("candle gelu, Gemma-2B MLP activation 304×16384", 5, || {
        g.gelu()
    })?;
    time("atvla gelu_tanh, same", 5, || atvla::nn::act::gelu_tanh(&g))?;
    let a = Tensor::randn(0f32, 1., (51, 1024), &d)?;
    let b = Tensor::randn(0f32, 1., (4096, 1024), &d)?;
    let flop = 2.0 * 51.0 * 1024.0 * 4096.0;
    let us = time("candle matmul x·Wᵀ 51×1024×4096", 50, || {
        a.matmul(&b.t()?)
    })?;
    println!("{:>63.1} GFLOP/s", flop / us / 1e3);
    let us = time("atvla x_wt (BLAS when present), same", 50, || {
        atvla::nn::blas::x_wt(&a, &b)
    })?;
    println!("{:>63.1} GFLOP/s", flop / us / 1e3);

    println!("\nKernels::Fused vs Kernels::Differentiable");
    let x = Tensor::randn(0f32, 1., (1, 816, 2048), &d)?;
    let s = Tensor::randn(0f32, 0.1, 2048, &d)?;
    let xe = Tensor::randn(0f32, 1., (5, 51, 1024), &d)?;
    let se = Tensor::randn(0f32, 0.1, 1024, &d)?;
    let xv = Tensor::randn(0f32, 1., (2, 260, 1152), &d)?;
    let (w, bias) = (
        Tensor::randn(0f32, 0.1, 1152, &d)?,
        Tensor::randn(0f32, 0.1, 1152, &d)?,
    );
    let logits = Tensor::randn(0f32, 1., (1, 8, 816, 816), &d)?;
    let logits_e = Tensor::randn(0f32, 1., (5, 8, 51, 867), &d)?;
    for k in [Kernels::Differentiable, Kernels::Fused] {
        time(&format!("{k:?} RMSNorm prefix 816×2048"), 50, || {
            k.gemma_rms_norm(&x, &s, 1e-6)
        })?;
        time(&format!("{k:?} RMSNorm suffix 5×51×1024"), 200, || {
            k.gemma_rms_norm(&xe, &se, 1e-6)
        })?;
        time(&format!("{k:?} LayerNorm SigLIP 2×260×1152"), 50, || {
            k.layer_norm(&xv, &w, &bias, 1e-6)
        })?;
        time(&format!("{k:?} softmax prefix 8×816×816"), 10, || {
            k.softmax_last(&logits)
        })?;
        time(&format!("{k:?} softmax suffix 5×8×51×867"), 50, || {
            k.softmax_last(&logits_e)
        })?;
    }

    // End to end on a small random π0: real SigLIP/Gemma structure, reduced widths and depth.
    let mut cfg = atvla::Pi0Config::tiny().with_registers(4);
    cfg.llm.width = 512;
    cfg.llm.mlp_dim = 2048;
    cfg.expert.width = 256;
    cfg.expert.mlp_dim = 1024;
    cfg.vision.hidden_size = 256;
    cfg.vision.intermediate_size = 1024;
    let (mut m, _) = Pi0Model::random(&cfg, 1, DType::F32, &d)?;
    let sz = cfg.vision.image_size;
    let inp = PrefixInputs {
        images: vec![Tensor::randn(0f32, 0.5, (1, 3, sz, sz), &d)?; 2],
        image_masks: vec![vec![true, true]],
        lang_tokens: vec![(0..cfg.max_token_len as u32).collect()],
        lang_masks: vec![vec![true; cfg.max_token_len]],
    };
    let state = Tensor::zeros((1, cfg.max_state_dim), DType::F32, &d)?;
    let noise = atvla::model::gaussian_noise(&[5, cfg.action_horizon, cfg.max_action_dim], 0, &d)?;
    for k in [
        Kernels::Differentiable,
        Kernels::Fused,
        Kernels::Differentiable,
        Kernels::Fused,
    ] {
        m.kernels = k;
        time(&format!("{k:?} end to end, small π0, K = 5"), 10, || {
            let prefix = m.embed_prefix(&inp).map_err(candle_core::Error::wrap)?;
            let cache = m
                .prefill(&prefix, PrefillOptions::default())
                .map_err(candle_core::Error::wrap)?;
            Ok(
                m.sample(&cache, &state, &noise, 5, &SampleOptions::default())
                    .map_err(candle_core::Error::wrap)?
                    .actions,
            )
        })?;
    }
    Ok(())
}

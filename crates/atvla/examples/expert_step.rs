//! One denoising step of the real-size action expert over a cached prefix, K chunks at a time
//! (not a test): `cargo run --release -p atvla --example expert_step [-- f32|bf16 [reps]]`.
//!
//! The model is a proxy that fits beside other work: the real Gemma-300M expert (18 layers,
//! width 1024, MLP 4096, 8 × 256 heads, 1 kv head), the real prefix length (2 cameras × (256
//! patches + 4 registers) + 48 tokens = 568 cached keys), but a 256-wide language model and a
//! 1-layer vision tower, which only shape the cache. A step reads nothing else, so its K-scaling
//! is the real model's. For each K it prints the step time, the same step with the attention
//! probabilities kept (what the gate's capture step costs), and the time of the step's linear
//! layers alone (the same 72 products on the same path, back to back): the rest is attention
//! (itself mostly two products per layer), norms, RoPE, activations and candle's per-op
//! overhead. `ATVLA_ATTENTION=primitive` runs the attention from candle primitives instead of
//! the fused kernel, for comparison.

use std::time::Instant;

use atvla::model::{Pi0Model, PrefillOptions, PrefixInputs, VelocityOptions};
use atvla::nn::Linear;
use candle_core::{DType, Device, Tensor};

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

fn time(reps: usize, mut f: impl FnMut() -> anyhow::Result<()>) -> anyhow::Result<f64> {
    f()?;
    let mut ts = Vec::with_capacity(reps);
    for _ in 0..reps {
        let t = Instant::now();
        f()?;
        ts.push(t.elapsed().as_secs_f64());
    }
    Ok(median(ts))
}

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let dtype = match args.get(1).map(String::as_str) {
        None | Some("f32") => DType::F32,
        Some("bf16") => DType::BF16,
        Some(o) => anyhow::bail!("dtype {o}: f32 or bf16"),
    };
    let reps: usize = args.get(2).map(|s| s.parse()).transpose()?.unwrap_or(5);
    let d = Device::Cpu;
    println!("gemm path: {}", atvla::nn::gemm::path().description);
    println!("threads: {}", rayon::current_num_threads());

    let mut cfg = atvla::Pi0Config::pi0().with_registers(4);
    cfg.llm.width = 256;
    cfg.llm.mlp_dim = 512;
    cfg.llm.vocab_size = 512;
    cfg.vision.hidden_size = 64;
    cfg.vision.intermediate_size = 128;
    cfg.vision.num_layers = 1;
    cfg.vision.num_heads = 2;
    let (model, _) = Pi0Model::random(&cfg, 0, dtype, &d)?;
    let sz = cfg.vision.image_size;
    let inp = PrefixInputs {
        images: vec![Tensor::randn(0f32, 0.5, (1, 3, sz, sz), &d)?; 2],
        image_masks: vec![vec![true, true]],
        lang_tokens: vec![(0..cfg.max_token_len as u32).collect()],
        lang_masks: vec![vec![true; cfg.max_token_len]],
    };
    let prefix = model.embed_prefix(&inp)?;
    let cache = model.prefill(&prefix, PrefillOptions::default())?;
    let (h, a) = (cfg.action_horizon, cfg.max_action_dim);
    let rows = 1 + h;
    println!(
        "cached keys {}, suffix rows {rows} per chunk, weights {dtype:?}",
        cache.len()
    );

    // The expert's linear layers of one step as the forward calls them (stacked when
    // unadapted), every layer's own weights: reusing one layer's would keep them in cache.
    let linears: Vec<&Linear> = model
        .backbone
        .expert
        .layers
        .iter()
        .flat_map(|l| {
            [
                l.qkv.as_ref().unwrap_or(&l.q),
                &l.o,
                l.gate_up.as_ref().unwrap_or(&l.gate),
                &l.down,
            ]
        })
        .collect();

    println!(
        "{:>3} {:>10} {:>12} {:>11} {:>8} {:>10}",
        "K", "step (ms)", "+probs (ms)", "linear (ms)", "rest", "per chunk"
    );
    let mut one = None;
    for k in [1usize, 2, 4] {
        let state = Tensor::zeros((k, cfg.max_state_dim), DType::F32, &d)?;
        let x = Tensor::randn(0f32, 1., (k, h, a), &d)?;
        let step = |probs: bool| {
            let opts = VelocityOptions { groups: k, probs };
            model.velocity(&cache, &state, &x, 0.5, opts).map(|_| ())
        };
        let plain = time(reps, || Ok(step(false)?))?;

        let probs = time(reps, || Ok(step(true)?))?;
        let inputs: Vec<Tensor> = linears[..4]
            .iter()
            .map(|l| Tensor::randn(0f32, 1., (k * rows, l.in_dim()), &d))
            .collect::<candle_core::Result<_>>()?;
        let gemms = time(reps, || {
            for (l, x) in linears.iter().zip(inputs.iter().cycle()) {
                l.forward(x)?;
            }
            Ok(())
        })?;
        let base = *one.get_or_insert(plain);
        println!(
            "{k:>3} {:>10.1} {:>12.1} {:>11.1} {:>7.0}% {:>9.2}x",
            plain * 1e3,
            probs * 1e3,
            gemms * 1e3,
            100.0 * (plain - gemms) / plain,
            plain / base
        );
    }
    Ok(())
}

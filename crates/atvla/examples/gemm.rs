//! Per-GEMM throughput on π0's linear-layer shapes (not a test):
//! `RAYON_NUM_THREADS=2 cargo run --release -p atvla --example gemm [-- --quick]`.
//!
//! For each shape `x[M, K] · W[N, K]ᵀ` it prints GFLOP/s (2·M·N·K / t, median of repeats) of:
//! - `lib`: the library's own call on bf16 operands already in place (`PackedBf16::matmul`),
//!   the peak the layer can reach;
//! - `bf16 layer`: `atvla::nn::Linear::forward` on an f32 input over the packed bf16 weight
//!   (f32 → bf16 cast of the input, the GEMM, the f32 output tensor), what the model runs;
//! - `f32 layer`: the same layer with f32 weights (MKL sgemm when linked);
//! - `candle f32`: candle's own matmul on f32 (`x.matmul(&w.t())`), the pre-MKL baseline.

use std::time::Instant;

use atvla::nn::gemm;
use atvla::nn::mkl::PackedBf16;
use atvla::nn::Linear;
use candle_core::{DType, Device, Tensor};

fn median_secs(mut f: impl FnMut() -> anyhow::Result<()>, budget: f64) -> anyhow::Result<f64> {
    f()?;
    let mut v = Vec::new();
    let start = Instant::now();
    while v.len() < 3 || (start.elapsed().as_secs_f64() < budget && v.len() < 200) {
        let t = Instant::now();
        f()?;
        v.push(t.elapsed().as_secs_f64());
    }
    v.sort_by(f64::total_cmp);
    Ok(v[v.len() / 2])
}

fn main() -> anyhow::Result<()> {
    let quick = std::env::args().any(|a| a == "--quick");
    let budget = if quick { 0.2 } else { 1.0 };
    let d = Device::Cpu;
    println!("gemm path: {}", gemm::path().description);
    println!("threads: {}", rayon::current_num_threads());
    // (name, M, K, N): one camera (256 patches + 4 registers + 48 tokens), expert 51 rows per
    // chunk, K = 4 chunks batched = 204 rows.
    let shapes: [(&str, usize, usize, usize); 14] = [
        ("siglip qkv", 260, 1152, 3456),
        ("siglip fc1", 260, 1152, 4304),
        ("siglip fc2", 260, 4304, 1152),
        ("gemma qkv", 308, 2048, 2560),
        ("gemma o", 308, 2048, 2048),
        ("gemma gate_up", 308, 2048, 32768),
        ("gemma down", 308, 16384, 2048),
        ("expert qkv", 51, 1024, 2560),
        ("expert o", 51, 2048, 1024),
        ("expert gate_up", 51, 1024, 8192),
        ("expert down", 51, 4096, 1024),
        ("expert gate_up K=4", 204, 1024, 8192),
        ("expert down K=4", 204, 4096, 1024),
        ("expert qkv K=4", 204, 1024, 2560),
    ];
    println!(
        "{:<20} {:>5} {:>6} {:>6} {:>9} {:>11} {:>10} {:>11}",
        "shape", "M", "K", "N", "lib", "bf16 layer", "f32 layer", "candle f32"
    );
    for (name, m, k, n) in shapes {
        let flop = 2.0 * (m * n * k) as f64;
        let gf = |s: f64| flop / s / 1e9;
        let x = Tensor::randn(0f32, 1.0, (m, k), &d)?;
        let w32 = (Tensor::randn(0f32, 1.0, (n, k), &d)? * (k as f64).powf(-0.5))?;
        let w16 = w32.to_dtype(DType::BF16)?;
        let mut l16 = Linear::new(w16.clone(), None);
        l16.pack()?;
        let l32 = Linear::new(w32.clone(), None);
        let lib = if l16.is_packed() {
            let wb = gemm::to_bf16_bits(&w16.to_dtype(DType::F32)?.flatten_all()?.to_vec1()?);
            let p = PackedBf16::new(&wb, n, k, gemm::path().bf16_split())?;
            let xb = gemm::to_bf16_bits(&x.flatten_all()?.to_vec1()?);
            let mut c = vec![0f32; m * n];
            format!(
                "{:9.0}",
                gf(median_secs(
                    || {
                        p.matmul(&xb, m, &mut c)?;
                        Ok(())
                    },
                    budget
                )?)
            )
        } else {
            format!("{:>9}", "-")
        };
        let run = |f: &dyn Fn() -> candle_core::Result<Tensor>| -> anyhow::Result<f64> {
            Ok(gf(median_secs(
                || {
                    f()?;
                    Ok(())
                },
                budget,
            )?))
        };
        let b16 = run(&|| l16.forward(&x))?;
        let b32 = run(&|| l32.forward(&x))?;
        let cf = run(&|| x.matmul(&w32.t()?))?;
        println!("{name:<20} {m:>5} {k:>6} {n:>6} {lib} {b16:>11.0} {b32:>10.0} {cf:>11.0}");
    }
    Ok(())
}

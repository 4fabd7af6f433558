//! Micro-benchmark of the kernels whose speed-ups the source comments quote (not a test):
//! `cargo run --release -p atvla --example kernels` (prefix with `RAYON_NUM_THREADS=2` to match).

use std::time::Instant;

use candle_core::{Device, Result, Tensor};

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

fn main() -> Result<()> {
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
    Ok(())
}

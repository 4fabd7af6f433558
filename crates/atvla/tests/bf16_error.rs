//! The bf16 path's error against f32 on the golden fixtures (`tests/fixtures/pi0`).
//!
//! The same checkpoint is loaded twice, with f32 and with bf16 Gemma matrices (the dtype π0's
//! checkpoints ship in), and `sample_actions` runs on the fixture's inputs and noise. On the CPU
//! the bf16 model keeps its activations in f32 and rounds only the GEMM inputs to bf16
//! (`nn::gemm`), so the error is that of bf16 weights and bf16-rounded GEMM inputs, compounded
//! over the prefix, 10 Euler steps and both Gemma stacks.
//!
//! Measured (2026-12, both paths): max-abs error 2.9–5.1e-3 of the f32 actions' RMS on the MKL
//! AMX path, 2.9–5.2e-3 on candle's fallback (which also rounds every GEMM output to bf16);
//! cosine similarity ≥ 0.999998 on both. Bounds, about 2× and 5× those: max-abs ≤ 1e-2 of the
//! RMS, 1 − cosine ≤ 1e-5, on every fixture.

use std::path::{Path, PathBuf};

use atvla::model::{Pi0Model, PrefixInputs};
use candle_core::{DType, Device, IndexOp, Tensor};

fn fixtures() -> Vec<PathBuf> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/pi0");
    let mut dirs: Vec<PathBuf> = std::fs::read_dir(&root)
        .expect("fixtures directory")
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.join("golden.safetensors").exists())
        .collect();
    dirs.sort();
    assert!(dirs.len() >= 3, "expected the golden fixtures");
    dirs
}

fn masks(t: &Tensor) -> Vec<Vec<bool>> {
    t.to_vec2::<u8>()
        .unwrap()
        .into_iter()
        .map(|r| r.into_iter().map(|x| x != 0).collect())
        .collect()
}

fn inputs(g: &std::collections::HashMap<String, Tensor>) -> PrefixInputs {
    let images = &g["inputs.images"];
    let (_, c, _, _, _) = images.dims5().unwrap();
    let images = (0..c)
        .map(|ci| {
            let x = images.i((.., ci)).unwrap().to_dtype(DType::F32).unwrap();
            (((x / 255.0).unwrap() * 2.0).unwrap() - 1.0)
                .unwrap()
                .permute((0, 3, 1, 2))
                .unwrap()
                .contiguous()
                .unwrap()
        })
        .collect();
    PrefixInputs {
        images,
        image_masks: masks(&g["inputs.image_masks"]),
        lang_tokens: g["inputs.lang_tokens"]
            .to_vec2::<i64>()
            .unwrap()
            .into_iter()
            .map(|r| r.into_iter().map(|x| x as u32).collect())
            .collect(),
        lang_masks: masks(&g["inputs.lang_masks"]),
    }
}

/// (max |a − b| / RMS(b), cosine(a, b)) over all elements.
fn errors(a: &Tensor, b: &Tensor) -> (f64, f64) {
    let a = a.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    let b = b.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    let (mut max, mut dot, mut na, mut nb) = (0f64, 0f64, 0f64, 0f64);
    for (&x, &y) in a.iter().zip(&b) {
        let (x, y) = (x as f64, y as f64);
        max = max.max((x - y).abs());
        dot += x * y;
        na += x * x;
        nb += y * y;
    }
    let rms = (nb / b.len() as f64).sqrt();
    (max / rms, dot / (na.sqrt() * nb.sqrt()))
}

#[test]
fn bf16_actions_stay_close_to_f32() {
    println!("gemm path: {}", atvla::nn::gemm::path().description);
    for dir in fixtures() {
        let g = candle_core::safetensors::load(dir.join("golden.safetensors"), &Device::Cpu)
            .expect("golden.safetensors");
        let inp = inputs(&g);
        let (state, noise) = (&g["inputs.state"], &g["inputs.noise"]);
        let run = |dtype| {
            let m = Pi0Model::from_dir(&dir, dtype, &Device::Cpu).unwrap();
            m.sample_actions(&inp, state, noise).unwrap()
        };
        let a32 = run(DType::F32);
        let a16 = run(DType::BF16);
        assert_eq!(a16.dtype(), DType::F32);
        let (max_rel, cos) = errors(&a16, &a32);
        println!(
            "{}: bf16 vs f32 actions: max|Δ| / RMS = {max_rel:.3e}, cosine = {cos:.6}",
            dir.display()
        );
        assert!(max_rel <= 1e-2, "max|Δ| / RMS {max_rel}");
        assert!(1.0 - cos <= 1e-5, "cosine {cos}");
    }
}

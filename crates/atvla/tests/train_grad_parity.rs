//! Gradient parity with LeRobot 0.6.1's `loss.backward()`.
//!
//! Fixtures come from `scripts/golden/gen_pi0_grads.py`: on a committed golden model
//! (`tests/fixtures/pi0/<name>`), LeRobot's `PI0Pytorch.forward` with fixed noise and time,
//! truncated to a real action dimension below `max_action_dim` and averaged as
//! `PI0Policy.forward` does, then `loss.backward()` (f32, train mode). Here the same checkpoint
//! is loaded with every parameter that has a reference gradient made a `Var` (the action
//! projections, the time MLP, the state projection, one expert layer and the expert's final
//! norm, one Gemma layer, one SigLIP layer and its `post_layernorm`, the projector), the loss
//! is [`flow_matching_loss`] and every gradient is compared, relative to the reference
//! tensor's max-abs, in the plain graph and with per-layer recomputation.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use atvla::model::checkpoint::{canonical_name, TensorSource};
use atvla::model::{load_config, param_shapes, Pi0Model, Weights};
use atvla::nn::remat::Recomputation;
use atvla::objective::{flow_matching_loss, Batch};
use candle_core::{DType, Device, IndexOp, Tensor, Var};

/// Gradients agree to this fraction of each reference tensor's max-abs (f32 on both sides).
const GRAD_REL: f32 = 1e-5;
/// The scalar loss agrees to this relative error.
const LOSS_REL: f64 = 1e-6;

fn fixtures() -> Vec<PathBuf> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/grads");
    let mut dirs: Vec<PathBuf> = std::fs::read_dir(&root)
        .expect("gradient fixtures directory")
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.join("grads.safetensors").exists())
        .collect();
    dirs.sort();
    assert!(
        dirs.len() >= 2,
        "expected at least 2 gradient fixtures in {}",
        root.display()
    );
    dirs
}

/// The model directory a gradient fixture was computed on (`source.json`).
fn model_dir(fixture: &Path) -> PathBuf {
    let text = std::fs::read_to_string(fixture.join("source.json")).expect("source.json");
    let j: serde_json::Value = serde_json::from_str(&text).expect("source.json is JSON");
    let rel = j["model"].as_str().expect("source.json: `model` string");
    fixture.join(rel)
}

fn bools(t: &Tensor) -> Vec<Vec<bool>> {
    t.to_vec2::<u8>()
        .unwrap()
        .into_iter()
        .map(|r| r.into_iter().map(|x| x != 0).collect())
        .collect()
}

/// The fixture's batch: u8 HWC images to `(x/255)·2 − 1` f32 `[B, C, 3, S, S]` (the
/// generator's conversion), padded actions, fixed noise and time.
fn batch(g: &HashMap<String, Tensor>) -> Batch {
    let images = g["inputs.images"].to_dtype(DType::F32).unwrap();
    let images = ((images / 255.0).unwrap() * 2.0).unwrap();
    let images = (images - 1.0)
        .unwrap()
        .permute((0, 1, 4, 2, 3))
        .unwrap()
        .contiguous()
        .unwrap();
    let actions = g["actions"].clone();
    let (b, h, _) = actions.dims3().unwrap();
    Batch {
        images,
        image_masks: bools(&g["inputs.image_masks"]),
        lang_tokens: g["inputs.lang_tokens"]
            .to_vec2::<i64>()
            .unwrap()
            .into_iter()
            .map(|r| r.into_iter().map(|x| x as u32).collect())
            .collect(),
        lang_masks: bools(&g["inputs.lang_masks"]),
        state: g["inputs.state"].clone(),
        actions,
        action_is_pad: vec![vec![false; h]; b],
        action_dim: g["action_dim"].to_vec1::<i64>().unwrap()[0] as usize,
        noise: Some(g["noise"].clone()),
        time: Some(g["time"].to_vec1::<f32>().unwrap()),
        crop: None,
        grounding: Vec::new(),
    }
}

/// Whether `key`'s gradient is exactly zero in exact arithmetic, so only rounding is left to
/// compare: SigLIP's key bias adds the same `q·b_k` to every logit of a query row, which the
/// softmax cancels.
fn analytically_zero(key: &str) -> bool {
    key.contains("vision_model.encoder.layers.") && key.ends_with("self_attn.k_proj.bias")
}

fn max_abs(t: &Tensor) -> f32 {
    t.abs()
        .unwrap()
        .flatten_all()
        .unwrap()
        .max(0)
        .unwrap()
        .to_scalar::<f32>()
        .unwrap()
}

/// Max-abs difference and the reference's max-abs.
fn diff(ours: &Tensor, reference: &Tensor) -> (f32, f32) {
    assert_eq!(ours.dims(), reference.dims(), "shape mismatch");
    (max_abs(&(ours - reference).unwrap()), max_abs(reference))
}

/// Checks one fixture; returns the report (printed whole, so parallel tests do not interleave).
fn parity(fixture: &Path, recompute: bool) -> String {
    use std::fmt::Write;
    let mut log = String::new();
    let dev = Device::Cpu;
    let dir = model_dir(fixture);
    let _ = writeln!(
        log,
        "fixture {} (recompute {recompute})",
        fixture.file_name().unwrap_or_default().to_string_lossy()
    );
    let g: HashMap<String, Tensor> =
        candle_core::safetensors::load(fixture.join("grads.safetensors"), &dev).unwrap();
    let cfg = load_config(&dir).unwrap();
    let weights = Weights::open(&dir.join("model.safetensors")).unwrap();
    let mut tensors = BTreeMap::new();
    for (k, shape) in param_shapes(&cfg, &dev).unwrap() {
        let t = weights.tensor(&k, &shape, DType::F32, &dev).unwrap();
        tensors.insert(k, t);
    }
    // Every key with a reference gradient trains, under its canonical name.
    let mut vars: BTreeMap<String, (String, Var)> = BTreeMap::new();
    for name in g.keys().filter_map(|k| k.strip_prefix("grad.")) {
        let key = canonical_name(name).unwrap_or_else(|| panic!("{name}: not a π0 key"));
        let t = tensors
            .get(&key)
            .unwrap_or_else(|| panic!("{key}: not read by the model"));
        let v = Var::from_tensor(t).unwrap();
        tensors.insert(key.clone(), v.as_tensor().clone());
        vars.insert(key, (name.to_string(), v));
    }
    assert!(
        vars.len() >= 40,
        "only {} gradients in the fixture",
        vars.len()
    );
    let mut model = Pi0Model::load_unstacked(&tensors, &cfg, DType::F32, &dev).unwrap();
    let remat = recompute.then(|| Recomputation {
        vars: vars.values().map(|(_, v)| v.clone()).collect(),
        ..Default::default()
    });
    model.recompute = remat.clone();

    let b = batch(&g);
    assert!(
        b.action_dim < cfg.max_action_dim,
        "the fixture must exercise the truncation"
    );
    let mut rng = <rand::rngs::StdRng as rand::SeedableRng>::seed_from_u64(0);
    let loss = flow_matching_loss(&model, &b, &mut rng).unwrap();
    let ours = loss
        .to_dtype(DType::F64)
        .unwrap()
        .to_scalar::<f64>()
        .unwrap();
    let reference = g["loss"].i(0).unwrap().to_scalar::<f32>().unwrap() as f64;
    let rel = (ours - reference).abs() / reference.abs();
    let _ = writeln!(
        log,
        "  loss {ours:.9} (LeRobot {reference:.9}), rel {rel:.2e} (bound {LOSS_REL:.0e})"
    );
    assert!(rel <= LOSS_REL, "loss {ours} vs LeRobot {reference}");

    let mut store = loss.backward().unwrap();
    if let Some(r) = &remat {
        r.sink.drain_into(&mut store).unwrap();
    }
    let mut worst = (0f32, String::new());
    for (key, (name, v)) in &vars {
        let reference = &g[&format!("grad.{name}")];
        let ours = store
            .get(v.as_tensor())
            .unwrap_or_else(|| panic!("{key}: no gradient"));
        let (d, s) = diff(ours, reference);
        if analytically_zero(key) {
            // Rounding only (≈ 6e-8 of this layer's weight gradient on both sides; bound 1e-6).
            let ws = max_abs(&g[&format!("grad.{}", name.replace(".bias", ".weight"))]);
            let o = max_abs(ours);
            let _ = writeln!(
                log,
                "  {key:<100} |ours| {o:.1e} |ref| {s:.1e} (zero in exact arithmetic)"
            );
            assert!(o <= 1e-6 * ws && s <= 1e-6 * ws, "{key}: {o}, {s} vs {ws}");
            continue;
        }
        let r = d / s;
        let _ = writeln!(
            log,
            "  {key:<100} max|Δ| {d:.2e}  max|g| {s:.2e}  rel {r:.2e}"
        );
        assert!(s > 0.0, "{key}: LeRobot's gradient is zero");
        assert!(r <= GRAD_REL, "{key}: max|Δ| {d} > {GRAD_REL} × {s}");
        if r > worst.0 {
            worst = (r, key.clone());
        }
    }
    let _ = writeln!(log, "  worst rel {:.2e} ({})", worst.0, worst.1);
    log
}

#[test]
fn gradients_match_lerobot_backward() {
    for f in fixtures() {
        println!("{}", parity(&f, false));
    }
}

#[test]
fn gradients_match_lerobot_backward_with_recomputation() {
    for f in fixtures() {
        println!("{}", parity(&f, true));
    }
}

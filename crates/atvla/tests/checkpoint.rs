//! Checkpoint loading: LeRobot and openpi key layouts, tied embeddings, bf16 on disk, our own
//! saved layout, and clear errors for missing, mis-shaped, unknown and corrupt tensors.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use atvla::model::checkpoint::{self, CheckpointLayout, Weights};
use atvla::model::Pi0Model;
use atvla::model::{PrefixInputs, SampleOptions};
use candle_core::{DType, Device, Tensor};

mod common;
use common::max_abs;

fn fixture() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/pi0/cam1_h4")
}

fn scratch(name: &str) -> PathBuf {
    let d = Path::new(env!("CARGO_TARGET_TMPDIR")).join(format!("ckpt-{name}"));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    std::fs::copy(fixture().join("atvla.json"), d.join("atvla.json")).unwrap();
    d
}

fn tensors() -> HashMap<String, Tensor> {
    candle_core::safetensors::load(fixture().join("model.safetensors"), &Device::Cpu).unwrap()
}

fn write(dir: &Path, t: &HashMap<String, Tensor>) {
    candle_core::safetensors::save(t, dir.join("model.safetensors")).unwrap();
}

/// Actions of `model` on fixed inputs derived from the golden fixture.
fn actions(model: &Pi0Model) -> Tensor {
    let cfg = &model.cfg;
    let s = cfg.vision.image_size;
    let img = Tensor::arange(0f32, (3 * s * s) as f32, &Device::Cpu)
        .unwrap()
        .affine(1.0 / (3 * s * s) as f64, -0.5)
        .unwrap()
        .reshape((1, 3, s, s))
        .unwrap();
    let inp = PrefixInputs {
        images: vec![img],
        image_masks: vec![vec![true]],
        lang_tokens: vec![(0..cfg.max_token_len as u32).map(|i| i * 3 + 2).collect()],
        lang_masks: vec![vec![true; cfg.max_token_len]],
    };
    let state = Tensor::ones((1, cfg.max_state_dim), DType::F32, &Device::Cpu).unwrap();
    let noise = atvla::model::gaussian_noise(
        &[1, cfg.action_horizon, cfg.max_action_dim],
        5,
        &Device::Cpu,
    )
    .unwrap();
    let prefix = model.embed_prefix(&inp).unwrap();
    let cache = model.prefill(&prefix, Default::default()).unwrap();
    model
        .sample(&cache, &state, &noise, 1, &SampleOptions::default())
        .unwrap()
        .actions
}

fn err_of(dir: &Path) -> String {
    match Pi0Model::from_dir(dir, DType::F32, &Device::Cpu) {
        Ok(_) => panic!("expected an error loading {}", dir.display()),
        Err(e) => e.to_string(),
    }
}

#[test]
fn lerobot_layout_is_detected() {
    let w = Weights::open(&fixture().join("model.safetensors")).unwrap();
    assert_eq!(w.layout(), CheckpointLayout::LeRobot);
}

#[test]
fn openpi_layout_with_only_tied_lm_head_gives_identical_actions() {
    let base = actions(&Pi0Model::from_dir(&fixture(), DType::F32, &Device::Cpu).unwrap());
    let dir = scratch("openpi");
    let mut t: HashMap<String, Tensor> = tensors()
        .into_iter()
        .map(|(k, v)| (k.strip_prefix("model.").unwrap().to_string(), v))
        .collect();
    // Released files keep only `lm_head.weight` for the tied embedding.
    let embed = t
        .remove("paligemma_with_expert.paligemma.model.language_model.embed_tokens.weight")
        .unwrap();
    t.insert(
        "paligemma_with_expert.paligemma.lm_head.weight".into(),
        embed,
    );
    write(&dir, &t);
    assert_eq!(
        Weights::open(&dir.join("model.safetensors"))
            .unwrap()
            .layout(),
        CheckpointLayout::OpenPi
    );
    let m = Pi0Model::from_dir(&dir, DType::F32, &Device::Cpu).unwrap();
    assert_eq!(max_abs(&actions(&m), &base), 0.0);
}

#[test]
fn bf16_on_disk_loads() {
    let base = actions(&Pi0Model::from_dir(&fixture(), DType::F32, &Device::Cpu).unwrap());
    let dir = scratch("bf16");
    let t: HashMap<String, Tensor> = tensors()
        .into_iter()
        .map(|(k, v)| (k, v.to_dtype(DType::BF16).unwrap()))
        .collect();
    write(&dir, &t);
    let m = Pi0Model::from_dir(&dir, DType::F32, &Device::Cpu).unwrap();
    let d = max_abs(&actions(&m), &base);
    // Only the weights' bf16 rounding (8 mantissa bits) separates the two.
    assert!(d > 0.0 && d < 0.05, "{d}");
}

#[test]
fn saved_layouts_round_trip_and_keep_the_full_key_set() {
    let base_model = Pi0Model::from_dir(&fixture(), DType::F32, &Device::Cpu).unwrap();
    let base = actions(&base_model);
    let w = Weights::open(&fixture().join("model.safetensors")).unwrap();
    let cfg = base_model.cfg.clone();
    let mut params = std::collections::BTreeMap::new();
    for (name, shape) in atvla::model::param_shapes(&cfg, &Device::Cpu).unwrap() {
        let t = atvla::model::checkpoint::TensorSource::tensor(
            &w,
            &name,
            &shape,
            DType::F32,
            &Device::Cpu,
        )
        .unwrap();
        params.insert(name, t);
    }
    for (layout, name) in [
        (CheckpointLayout::LeRobot, "save-lerobot"),
        (CheckpointLayout::OpenPi, "save-openpi"),
    ] {
        let dir = scratch(name);
        checkpoint::save(&params, layout, DType::F32, &dir.join("model.safetensors")).unwrap();
        let m = Pi0Model::from_dir(&dir, DType::F32, &Device::Cpu).unwrap();
        assert_eq!(max_abs(&actions(&m), &base), 0.0, "{name}");
        if layout == CheckpointLayout::LeRobot {
            // Same key set as LeRobot's own save_pretrained (its strict loader needs all of them).
            let ours: std::collections::BTreeSet<String> =
                candle_core::safetensors::load(dir.join("model.safetensors"), &Device::Cpu)
                    .unwrap()
                    .into_keys()
                    .collect();
            let theirs: std::collections::BTreeSet<String> = tensors().into_keys().collect();
            assert_eq!(ours, theirs);
        }
    }
}

/// The keys the layers read (the shape walk) are exactly LeRobot's state dict, less the two
/// `lm_head`s π0 never reads (the tied one and the expert's).
#[test]
fn walked_keys_equal_lerobots_state_dict() {
    let cfg = atvla::model::load_config(&fixture()).unwrap();
    let walked: std::collections::BTreeSet<String> = atvla::model::param_shapes(&cfg, &Device::Cpu)
        .unwrap()
        .into_iter()
        .map(|(n, _)| format!("model.{n}"))
        .collect();
    let mut theirs: std::collections::BTreeSet<String> = tensors().into_keys().collect();
    for k in [checkpoint::LM_HEAD, checkpoint::EXPERT_LM_HEAD] {
        assert!(theirs.remove(&format!("model.{k}")), "{k}");
    }
    assert_eq!(walked, theirs);
}

#[test]
fn random_init_is_reproducible_from_the_seed() {
    let cfg = atvla::Pi0Config::tiny().with_registers(2);
    let a = checkpoint::random_params(&cfg, 9, &Device::Cpu).unwrap();
    let b = checkpoint::random_params(&cfg, 9, &Device::Cpu).unwrap();
    let c = checkpoint::random_params(&cfg, 10, &Device::Cpu).unwrap();
    let shapes = atvla::model::param_shapes(&cfg, &Device::Cpu).unwrap();
    assert_eq!(a.len(), shapes.len());
    for (name, shape) in &shapes {
        assert_eq!(a[name].dims(), shape.as_slice(), "{name}");
        assert_eq!(max_abs(&a[name], &b[name]), 0.0, "{name}");
    }
    let name = &shapes[0].0;
    assert!(
        max_abs(&a[name], &c[name]) > 0.0,
        "another seed draws other weights"
    );
}

#[test]
fn missing_tensor_is_named() {
    let dir = scratch("missing");
    let mut t = tensors();
    t.remove("model.paligemma_with_expert.gemma_expert.model.layers.1.mlp.down_proj.weight");
    write(&dir, &t);
    let e = err_of(&dir);
    assert!(
        e.contains("missing tensor")
            && e.contains("gemma_expert.model.layers.1.mlp.down_proj.weight"),
        "{e}"
    );
}

#[test]
fn misshaped_tensor_is_named_with_shapes() {
    let dir = scratch("shape");
    let mut t = tensors();
    t.insert(
        "model.state_proj.weight".into(),
        Tensor::zeros((32, 31), DType::F32, &Device::Cpu).unwrap(),
    );
    write(&dir, &t);
    let e = err_of(&dir);
    assert!(
        e.contains("model.state_proj.weight") && e.contains("[32, 31]") && e.contains("[32, 32]"),
        "{e}"
    );
}

#[test]
fn unknown_tensor_is_named() {
    let dir = scratch("unknown");
    let mut t = tensors();
    t.insert(
        "model.paligemma_with_expert.gemma_expert.model.layers.0.input_layernorm.dense.weight"
            .into(),
        Tensor::zeros((3, 3), DType::F32, &Device::Cpu).unwrap(),
    );
    write(&dir, &t);
    let e = err_of(&dir);
    assert!(
        e.contains("unknown tensor")
            && e.contains("input_layernorm.dense.weight")
            && e.contains("pi0.5"),
        "{e}"
    );
    assert!(Pi0Model::from_dir_with(
        &dir,
        DType::F32,
        &Device::Cpu,
        atvla::model::LoadOptions {
            allow_unknown_keys: true
        }
    )
    .is_ok());
}

#[test]
fn corrupt_or_truncated_file_is_reported() {
    let dir = scratch("corrupt");
    let bytes = std::fs::read(fixture().join("model.safetensors")).unwrap();
    std::fs::write(dir.join("model.safetensors"), &bytes[..bytes.len() / 2]).unwrap();
    let e = err_of(&dir);
    assert!(e.contains("not a valid safetensors file"), "{e}");
    std::fs::write(dir.join("model.safetensors"), b"garbage").unwrap();
    assert!(err_of(&dir).contains("not a valid safetensors file"));
    std::fs::remove_file(dir.join("model.safetensors")).unwrap();
    assert!(err_of(&dir).contains("does not exist"));
}

#[test]
fn lerobot_config_json_alone_opens_a_directory() {
    // A LeRobot directory without atvla.json: sizes come from config.json's Gemma variants.
    let dir = scratch("configjson");
    std::fs::remove_file(dir.join("atvla.json")).unwrap();
    std::fs::copy(fixture().join("config.json"), dir.join("config.json")).unwrap();
    let cfg = atvla::model::load_config(&dir).unwrap();
    assert_eq!(cfg.llm.width, 2048, "config.json names gemma_2b");
    assert_eq!(cfg.action_horizon, 4, "chunk_size from config.json");
}

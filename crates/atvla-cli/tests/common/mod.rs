//! Helpers shared by the CLI's integration tests.
#![allow(dead_code)]

use std::path::{Path, PathBuf};

use atvla::model::checkpoint::{self, CheckpointLayout};
use atvla::Pi0Config;
use candle_core::{DType, Device};

pub fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../..")
}

/// A policy directory of `cfg` with random weights from `seed`: LeRobot-layout
/// `model.safetensors`, `atvla.json` and the test tokenizer.
pub fn write_policy(dir: &Path, cfg: &Pi0Config, seed: u64) -> PathBuf {
    std::fs::create_dir_all(dir).unwrap();
    let params = checkpoint::random_params(cfg, seed, &Device::Cpu).unwrap();
    checkpoint::save(
        &params,
        CheckpointLayout::LeRobot,
        DType::F32,
        &dir.join("model.safetensors"),
    )
    .unwrap();
    std::fs::write(dir.join("atvla.json"), serde_json::to_string(cfg).unwrap()).unwrap();
    std::fs::copy(
        root().join("crates/atvla/tests/fixtures/tokenizer/tokenizer.json"),
        dir.join("tokenizer.json"),
    )
    .unwrap();
    dir.to_path_buf()
}

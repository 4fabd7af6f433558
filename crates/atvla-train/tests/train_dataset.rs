//! `atvla-train` on a LeRobot dataset written by lerobot 0.6.1 (the `atvla-dataset` fixture,
//! LIBERO keys): the loss falls, a checkpoint's export is servable and equals the trained
//! model, and mismatches between dataset, embodiment and model are refused by name.

use std::path::{Path, PathBuf};

use atvla::model::checkpoint::{self, CheckpointLayout};
use atvla::model::Pi0Model;
use atvla::Pi0Config;
use atvla_train::config::{LoraConfig, ScheduleConfig};
use atvla_train::{TrainConfig, Trainer, TrainerPaths};
use candle_core::{DType, Device};

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../..")
}

fn dataset() -> PathBuf {
    root().join("crates/atvla-dataset/tests/fixtures/v30_images")
}

fn tokenizer() -> PathBuf {
    root().join("crates/atvla/tests/fixtures/tokenizer/tokenizer.json")
}

/// The tiny π0 at 56² images (16 patches): the same structure, fast enough for CI.
fn small_checkpoint(dir: &Path) {
    let mut cfg = Pi0Config::tiny();
    cfg.vision.image_size = 56;
    cfg.action_horizon = 4;
    let params = checkpoint::random_params(&cfg, 0, &Device::Cpu).unwrap();
    std::fs::create_dir_all(dir).unwrap();
    checkpoint::save(
        &params,
        CheckpointLayout::LeRobot,
        DType::F32,
        &dir.join("model.safetensors"),
    )
    .unwrap();
    std::fs::write(
        dir.join("atvla.json"),
        serde_json::to_string_pretty(&cfg).unwrap(),
    )
    .unwrap();
}

fn config(steps: u64) -> TrainConfig {
    let mut c = TrainConfig::preset("paper-lora").unwrap();
    c.steps = steps;
    c.batch_size = 4;
    c.save_every = steps;
    c.log_every = 1;
    c.seed = 1;
    c.trainable.lora = Some(LoraConfig {
        rank: 4,
        alpha: 8.0,
        siglip: true,
        gemma: true,
        expert: true,
    });
    c.schedule = ScheduleConfig::Constant { lr: 3e-3 };
    c
}

fn paths(tmp: &Path) -> TrainerPaths {
    TrainerPaths {
        dataset: dataset(),
        checkpoint: tmp.join("base"),
        out: tmp.join("run"),
        tokenizer: Some(tokenizer()),
        norm_stats: None,
    }
}

#[test]
fn loss_falls_and_the_export_is_the_trained_model() {
    let tmp = tempfile::tempdir().unwrap();
    small_checkpoint(&tmp.path().join("base"));
    let mut t = Trainer::new(config(40), paths(tmp.path()), false, Device::Cpu).unwrap();
    // A fixed evaluation batch: 8 frames across the three episodes, fixed noise and time.
    let eval: Vec<usize> = (0..8).map(|i| i * 4).collect();
    let before = t.loss_on(&eval, 11).unwrap();
    let mut losses = Vec::new();
    t.run(&mut |p| losses.push(p.record.loss)).unwrap();
    assert_eq!(losses.len(), 40);
    let after = t.loss_on(&eval, 11).unwrap();
    println!("evaluation loss: {before:.4} before, {after:.4} after 40 steps");
    // Deterministic (seeded data order, noise and time): 1.823 → 1.393 when written.
    assert!(
        after < 0.85 * before,
        "the loss did not fall: {before} → {after}"
    );

    // The export is a plain, servable checkpoint: it opens with the published key check, carries
    // the stats and the tokenizer, and gives the trained (unmerged) model's loss.
    let export = tmp.path().join("run/checkpoints/last/pretrained_model");
    for f in [
        "model.safetensors",
        "atvla.json",
        "norm_stats.json",
        "tokenizer.json",
    ] {
        assert!(export.join(f).is_file(), "{f} missing from the export");
    }
    let stats =
        atvla_embodiment::NormStats::from_json_file(export.join("norm_stats.json")).unwrap();
    assert_eq!(stats.actions.unwrap().mean.len(), 7);
    let merged = Pi0Model::from_dir(&export, DType::F32, &Device::Cpu).unwrap();
    let batch = t.batch_of(&eval).unwrap();
    let mut rng = <rand::rngs::StdRng as rand::SeedableRng>::seed_from_u64(11);
    let exported = atvla::objective::flow_matching_loss(&merged, &batch, &mut rng)
        .unwrap()
        .to_scalar::<f32>()
        .unwrap() as f64;
    println!("merged export: {exported:.7}, trained: {after:.7}");
    assert!(
        (exported - after).abs() <= 1e-5 * after.abs(),
        "{exported} vs {after}"
    );

    let metrics = atvla_train::metrics::read(&tmp.path().join("run/metrics.jsonl")).unwrap();
    assert_eq!(metrics.len(), 40);
    assert_eq!(metrics[39].loss, losses[39]);
    if cfg!(target_os = "linux") {
        // Every line carries the resident set after its update and the peak (one read each).
        for r in &metrics {
            let (now, peak) = (r.rss_bytes.unwrap(), r.peak_rss_bytes.unwrap());
            assert!(now > 0 && peak >= now, "step {}: {now} > {peak}", r.step);
        }
    }
    assert!(tmp.path().join("run/loss.png").is_file());
}

#[test]
fn mismatches_are_refused_by_name() {
    let tmp = tempfile::tempdir().unwrap();
    small_checkpoint(&tmp.path().join("base"));
    let err = |cfg: TrainConfig, p: TrainerPaths| {
        Trainer::new(cfg, p, false, Device::Cpu)
            .err()
            .map(|e| e.to_string())
            .unwrap_or_default()
    };
    // ALOHA's cameras are not in a LIBERO dataset.
    let mut c = config(2);
    c.data.embodiment = "aloha".into();
    let e = err(c, paths(tmp.path()));
    assert!(
        e.contains("key map") || e.contains("requires camera"),
        "{e}"
    );
    // A key map naming a feature the dataset lacks.
    let mut c = config(2);
    c.data.key_map = Some(atvla_train::config::KeyMapConfig::Preset(
        "openpi-libero".into(),
    ));
    let e = err(c, paths(tmp.path()));
    assert!(e.contains("no feature `actions`"), "{e}");
    // A model narrower than the dataset's actions.
    let mut cfg = Pi0Config::tiny();
    cfg.vision.image_size = 56;
    cfg.max_action_dim = 6;
    let narrow = tmp.path().join("narrow");
    std::fs::create_dir_all(&narrow).unwrap();
    let params = checkpoint::random_params(&cfg, 0, &Device::Cpu).unwrap();
    checkpoint::save(
        &params,
        CheckpointLayout::LeRobot,
        DType::F32,
        &narrow.join("model.safetensors"),
    )
    .unwrap();
    std::fs::write(
        narrow.join("atvla.json"),
        serde_json::to_string(&cfg).unwrap(),
    )
    .unwrap();
    let mut p = paths(tmp.path());
    p.checkpoint = narrow;
    let e = err(config(2), p);
    assert!(e.contains("7 dims, the model takes at most 6"), "{e}");
    // No tokenizer anywhere.
    let mut p = paths(tmp.path());
    p.tokenizer = None;
    let e = err(config(2), p);
    assert!(e.contains("no tokenizer"), "{e}");
    // An existing run is not overwritten.
    let mut t = Trainer::new(config(1), paths(tmp.path()), false, Device::Cpu).unwrap();
    t.run(&mut |_| {}).unwrap();
    let e = err(config(1), paths(tmp.path()));
    assert!(e.contains("already holds a run"), "{e}");
    // A resume under another configuration is refused.
    let mut c = config(1);
    c.seed = 99;
    let e = Trainer::new(c, paths(tmp.path()), true, Device::Cpu)
        .err()
        .map(|e| e.to_string())
        .unwrap_or_default();
    assert!(e.contains("configuration differs"), "{e}");
}

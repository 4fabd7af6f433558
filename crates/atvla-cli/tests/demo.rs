//! `atvla demo record` writes expert demonstrations our reader and box check accept; `atvla train`
//! runs AtVLA's three stages on them with the tabletop's embodiment and boxes; `atvla demo eval`
//! runs the result in the tabletop's closed loop and writes its summary, episodes and filmstrips.

use std::path::{Path, PathBuf};
use std::process::Command;

use atvla::Pi0Config;

mod common;

const BIN: &str = env!("CARGO_BIN_EXE_atvla");

fn atvla(args: &[&str]) -> String {
    let out = Command::new(BIN)
        .args(["--threads", "2"])
        .args(args)
        .env("RUST_LOG", "error")
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout).unwrap()
}

/// A tiny random AtVLA (registers, crop MLP) at 56² with horizon 10, unit norm stats for the
/// tabletop's 4-d state and actions.
fn policy_dir(tmp: &Path) -> PathBuf {
    let mut cfg = Pi0Config::preset("tiny-atvla").unwrap();
    cfg.vision.image_size = 56;
    let dir = common::write_policy(&tmp.join("policy"), &cfg, 1);
    let unit = serde_json::json!({"mean": [0, 0, 0, 0], "std": [1, 1, 1, 1]});
    std::fs::write(
        dir.join("norm_stats.json"),
        serde_json::json!({"norm_stats": {"state": unit, "actions": unit}}).to_string(),
    )
    .unwrap();
    dir
}

#[test]
fn record_then_evaluate_in_closed_loop() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("demos");
    let d = data.display().to_string();
    let said = atvla(&[
        "demo",
        "record",
        "--out",
        &d,
        "--episodes",
        "3",
        "--seed-start",
        "5",
    ]);
    assert!(said.starts_with("3 episodes"), "{said}");
    let ds = atvla_dataset::LeRobotDataset::open(&data).unwrap();
    assert_eq!(ds.episodes.len(), 3);
    let boxes = atvla_dataset::boxes::Boxes::read(&data.join("boxes.jsonl"), &ds).unwrap();
    assert_eq!(boxes.boxes.len(), ds.len(), "one box per frame");

    // The three AtVLA stages on the demonstrations, the tabletop's embodiment, its boxes.
    let base = policy_dir(tmp.path());
    let run = tmp.path().join("run");
    atvla(&[
        "train",
        "--no-progress",
        "--curriculum",
        "atvla-tiny",
        "--stage",
        "all",
        "--embodiment",
        "tabletop",
        "--dataset",
        &d,
        "--boxes",
        &data.join("boxes.jsonl").display().to_string(),
        "--checkpoint",
        &base.display().to_string(),
        "--out",
        &run.display().to_string(),
    ]);
    let policy = run.join("stage2/phase-a/checkpoints/last/pretrained_model");
    let saved: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(run.join("stage2/phase-a/train_config.json")).unwrap(),
    )
    .unwrap();
    assert_eq!(saved["data"]["embodiment"], "tabletop");
    let out = tmp.path().join("eval");
    let table = atvla(&[
        "demo",
        "eval",
        "--checkpoint",
        &policy.display().to_string(),
        "--out",
        &out.display().to_string(),
        "--episodes",
        "1",
        "--force-refine",
        "--no-progress",
    ]);
    assert!(table.contains("| Atvla | 1 |"), "{table}");
    let s: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap()).unwrap();
    assert_eq!(s["episodes"], 1);
    assert_eq!(s["trigger_rate"], 1.0);
    let steps = s["steps"].as_u64().unwrap();
    // h = 5 actions per call (the tabletop preset).
    assert_eq!(s["calls"].as_u64().unwrap(), steps.div_ceil(5));
    let ep = std::fs::read_to_string(out.join("episodes.jsonl")).unwrap();
    assert_eq!(ep.lines().count(), 1);
    let png = std::fs::read(out.join("filmstrips/seed100000.png")).unwrap();
    assert_eq!(&png[1..4], b"PNG");
}

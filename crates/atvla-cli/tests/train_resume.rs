//! `atvla train` killed with SIGKILL mid-run and resumed retraces the uninterrupted run bit for
//! bit: the same losses, gradient norms and rates in `metrics.jsonl`, the same trained tensors.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

use atvla::model::checkpoint::{self, CheckpointLayout};
use atvla::Pi0Config;
use candle_core::{DType, Device};

const BIN: &str = env!("CARGO_BIN_EXE_atvla");

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../..")
}

fn setup(tmp: &Path) -> PathBuf {
    let mut cfg = Pi0Config::tiny();
    cfg.vision.image_size = 56;
    cfg.action_horizon = 4;
    let base = tmp.join("base");
    std::fs::create_dir_all(&base).unwrap();
    let params = checkpoint::random_params(&cfg, 0, &Device::Cpu).unwrap();
    checkpoint::save(
        &params,
        CheckpointLayout::LeRobot,
        DType::F32,
        &base.join("model.safetensors"),
    )
    .unwrap();
    std::fs::write(
        base.join("atvla.json"),
        serde_json::to_string(&cfg).unwrap(),
    )
    .unwrap();
    std::fs::copy(
        root().join("crates/atvla/tests/fixtures/tokenizer/tokenizer.json"),
        base.join("tokenizer.json"),
    )
    .unwrap();
    let config = tmp.join("train.json");
    std::fs::write(
        &config,
        r#"{"steps": 14, "batch_size": 3, "accumulation": 2, "seed": 5, "base_dtype": "f32",
            "recompute": true, "save_every": 3, "log_every": 1,
            "trainable": {"action_head": true, "projector": true,
                          "lora": {"rank": 4, "alpha": 8}},
            "optimizer": {"betas": [0.9, 0.95], "eps": 1e-8, "weight_decay": 0.01,
                          "max_grad_norm": 1.0},
            "schedule": {"kind": "warmup_cosine", "peak_lr": 3e-3, "decay_lr": 3e-4,
                         "warmup_steps": 4, "decay_steps": 14},
            "data": {"embodiment": "libero", "workers": 3, "queue": 5}}"#,
    )
    .unwrap();
    config
}

fn train(tmp: &Path, out: &str, resume: bool) -> Command {
    let mut c = Command::new(BIN);
    c.args(["--threads", "2", "train", "--no-progress", "--checkpoint"])
        .arg(tmp.join("base"))
        .arg("--dataset")
        .arg(root().join("crates/atvla-dataset/tests/fixtures/v30_images"))
        .arg("--out")
        .arg(tmp.join(out));
    if resume {
        c.arg("--resume");
    } else {
        c.arg("--config").arg(tmp.join("train.json"));
    }
    c.env("RUST_LOG", "warn");
    c
}

/// `(step, loss, grad_norm, lr, samples)` of every line, as the exact text of each number.
fn trajectory(out: &Path) -> Vec<(u64, String, String, String, u64)> {
    std::fs::read_to_string(out.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .map(|l| {
            let v: serde_json::Value = serde_json::from_str(l).unwrap();
            (
                v["step"].as_u64().unwrap(),
                v["loss"].to_string(),
                v["grad_norm"].to_string(),
                v["lr"].to_string(),
                v["samples"].as_u64().unwrap(),
            )
        })
        .collect()
}

fn lines(p: &Path) -> usize {
    std::fs::read_to_string(p)
        .map(|s| s.lines().count())
        .unwrap_or(0)
}

#[test]
fn sigkill_then_resume_retraces_the_uninterrupted_run_bit_for_bit() {
    let tmp = tempfile::tempdir().unwrap();
    setup(tmp.path());

    let st = train(tmp.path(), "whole", false).status().unwrap();
    assert!(st.success());
    let whole = trajectory(&tmp.path().join("whole"));
    assert_eq!(whole.len(), 14);

    // Kill after step 7 is logged: the last checkpoint is step 6, so step 7's line must go.
    let mut child = train(tmp.path(), "killed", false).spawn().unwrap();
    let metrics = tmp.path().join("killed/metrics.jsonl");
    let t0 = Instant::now();
    while lines(&metrics) < 7 {
        assert!(
            child.try_wait().unwrap().is_none(),
            "the run ended before it could be killed"
        );
        assert!(t0.elapsed() < Duration::from_secs(300), "the run is stuck");
        std::thread::sleep(Duration::from_millis(5));
    }
    child.kill().unwrap(); // SIGKILL on Unix
    let _ = child.wait();
    let partial = trajectory(&tmp.path().join("killed"));
    assert!(
        partial.len() >= 7 && partial.len() < 14,
        "{}",
        partial.len()
    );
    assert_eq!(partial[..7], whole[..7]);

    let st = train(tmp.path(), "killed", true).status().unwrap();
    assert!(st.success());
    let resumed = trajectory(&tmp.path().join("killed"));
    assert_eq!(resumed, whole, "the resumed run's trajectory differs");
    // The trained tensors and AdamW's moments are the same bytes.
    for f in ["trainable.safetensors", "optimizer.safetensors"] {
        let a = std::fs::read(
            tmp.path()
                .join("whole/checkpoints/last/training_state")
                .join(f),
        )
        .unwrap();
        let b = std::fs::read(
            tmp.path()
                .join("killed/checkpoints/last/training_state")
                .join(f),
        )
        .unwrap();
        assert!(a == b, "{f} differs after resume");
    }
}

#[test]
fn resume_without_a_run_is_refused() {
    let tmp = tempfile::tempdir().unwrap();
    setup(tmp.path());
    let out = train(tmp.path(), "none", true).output().unwrap();
    assert!(!out.status.success());
    let msg = String::from_utf8_lossy(&out.stderr);
    assert!(msg.contains("holds no run"), "{msg}");
}

/// A kill at any point of a checkpoint's write leaves `last` naming the previous, complete
/// checkpoint, and `--resume` from there retraces the uninterrupted run.
#[test]
fn a_kill_during_a_checkpoint_write_leaves_last_complete() {
    let tmp = tempfile::tempdir().unwrap();
    setup(tmp.path());
    let st = train(tmp.path(), "whole", false).status().unwrap();
    assert!(st.success());
    let whole = trajectory(&tmp.path().join("whole"));
    // Checkpoints at 3, 6, 9, 12 (save_every 3) and 14; crash while writing step 6's.
    for point in [
        "trainable",
        "training_state",
        "pretrained",
        "renamed",
        "linked",
    ] {
        let out = format!("crash-{point}");
        let st = train(tmp.path(), &out, false)
            .env("ATVLA_FAILPOINT", format!("checkpoint:{point}@6"))
            .status()
            .unwrap();
        assert!(!st.success(), "{point}: the failpoint did not fire");
        let last = tmp.path().join(&out).join("checkpoints/last");
        let dir = std::fs::canonicalize(&last).unwrap();
        let state: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(dir.join("training_state/state.json")).unwrap(),
        )
        .unwrap();
        // `last` switches only after step 6's directory is complete and in place.
        assert_eq!(state["step"], 3, "{point}: last names {}", dir.display());
        for f in [
            "training_state/trainable.safetensors",
            "training_state/optimizer.safetensors",
            "pretrained_model/model.safetensors",
            "pretrained_model/policy.json",
        ] {
            assert!(
                dir.join(f).is_file(),
                "{point}: {} lacks {f}",
                dir.display()
            );
        }
        let st = train(tmp.path(), &out, true).status().unwrap();
        assert!(st.success(), "{point}: resume failed");
        assert_eq!(
            trajectory(&tmp.path().join(&out)),
            whole,
            "{point}: the resumed run differs"
        );
        let left: Vec<_> = std::fs::read_dir(tmp.path().join(&out).join("checkpoints"))
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().to_string())
            .filter(|n| n.starts_with('.'))
            .collect();
        assert!(left.is_empty(), "{point}: temporary entries left: {left:?}");
    }
}

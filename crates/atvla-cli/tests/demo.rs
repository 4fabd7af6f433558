//! `atvla demo record` writes expert demonstrations our reader and box check accept; `atvla train`
//! runs AtVLA's three stages on them with the tabletop's embodiment and boxes; `atvla eval sim`
//! runs the result in the tabletop's closed loop and writes its summary, episodes and filmstrips.

use std::path::{Path, PathBuf};
use std::process::Command;

use atvla::Pi0Config;

mod common;

const BIN: &str = env!("CARGO_BIN_EXE_atvla");

/// `atvla ARGS` on 2 threads.
fn run(args: &[&str]) -> std::process::Output {
    Command::new(BIN)
        .args(["--threads", "2"])
        .args(args)
        .env("RUST_LOG", "error")
        .output()
        .unwrap()
}

/// `atvla ARGS`, which must succeed: (stdout, stderr).
fn atvla_both(args: &[&str]) -> (String, String) {
    let out = run(args);
    let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(out.status.success(), "{stderr}");
    (String::from_utf8(out.stdout).unwrap(), stderr)
}

fn atvla(args: &[&str]) -> String {
    atvla_both(args).0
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
    // The controls of the report run from the command line too: the random gate and the
    // crop moved onto a grey plate.
    for extra in [
        &["--random-gate", "0.5"][..],
        &["--force-refine", "--crop", "distractor"][..],
    ] {
        let o = tmp.path().join("eval-control");
        let mut args = vec![
            "demo",
            "eval",
            "--checkpoint",
            policy.to_str().unwrap(),
            "--out",
            o.to_str().unwrap(),
            "--episodes",
            "1",
            "--seed-start",
            "7",
            "--no-filmstrips",
            "--no-progress",
        ];
        args.extend_from_slice(extra);
        let t = atvla(&args);
        assert!(t.contains("| Atvla | 1 |"), "{t}");
    }
    let s: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(tmp.path().join("eval-control/summary.json")).unwrap(),
    )
    .unwrap();
    // The crop is the b^gt window moved onto the grey plate farthest from the red one (padded
    // by 10 % a side, as ground-truth crops are): it holds the button only if that plate is near.
    let scene = atvla_sim::scene::Scene::generate(7);
    let grey = atvla_eval::closed_loop::farthest_distractor(&scene).unwrap();
    let b = scene.window_on(grey).to_f32();
    let pad = 0.1 * (b[2] - b[0]);
    let padded = [b[0] - pad, b[1] - pad, b[2] + pad, b[3] + pad].map(|v| v / 448.0);
    let hit = atvla_eval::closed_loop::box_contains(padded, scene.detail_point());
    assert_eq!(s["refine_rate"], 1.0);
    assert_eq!(s["crop_hit_rate"], if hit { 1.0 } else { 0.0 });
    // The summary says what produced it.
    assert_eq!(s["setting"]["crop"], "distractor");
    assert_eq!(s["setting"]["seed_start"], 7);
    assert_eq!(s["setting"]["episodes"], 1);
    assert_eq!(s["setting"]["start"], "anywhere");
    assert_eq!(s["setting"]["privileged_state"], false);
    assert_eq!(s["setting"]["gate"], "always");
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

/// The tabletop's instruction fits the demo model's prompt without truncation.
#[test]
fn the_demo_tokenizer_holds_the_instruction() {
    use atvla::data::tokenizer::{PromptStyle, PromptTokenizer};
    let max = Pi0Config::demo().max_token_len;
    let tok =
        PromptTokenizer::from_bytes(atvla_sim::TOKENIZER_JSON, max, PromptStyle::OpenPi).unwrap();
    let text = atvla_sim::scene::INSTRUCTION;
    let p = tok.encode(text).unwrap();
    assert!(!p.truncated, "`{text}` needs more than {max} tokens");
}

fn atvla_err(args: &[&str]) -> String {
    let out = run(args);
    assert!(!out.status.success(), "expected a failure: {args:?}");
    String::from_utf8_lossy(&out.stderr).into_owned()
}

/// The paper's summary numbers of each row of a report, timings left out (they differ run to run).
fn outcomes(summary: &Path) -> Vec<(String, u64, f64, f64)> {
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(summary).unwrap()).unwrap();
    v["rows"]
        .as_object()
        .unwrap()
        .iter()
        .map(|(k, s)| {
            (
                k.clone(),
                s["successes"].as_u64().unwrap(),
                s["median_final_distance_px"].as_f64().unwrap(),
                s["trigger_rate"].as_f64().unwrap(),
            )
        })
        .collect()
}

/// `atvla demo train` at toy length: every step runs, writes its part of the run and the
/// report; run again it skips what is done; `atvla demo` on its models reproduces the report's
/// outcomes; another setting on the same directory is refused.
#[test]
fn demo_train_runs_every_step_resumes_and_its_report_reproduces() {
    let tmp = tempfile::tempdir().unwrap();
    let run = tmp.path().join("run");
    let r = run.display().to_string();
    let toy = [
        "--demos",
        "6",
        "--pretrain-steps",
        "2",
        "--steps-per-1k",
        "0.25",
        "--eval-episodes",
        "2",
        "--probe-frames",
        "20",
        "--crop-lambda-ag",
        "1",
        "--no-progress",
    ];
    let mut args = vec!["demo", "train", "--out", r.as_str()];
    args.extend(toy);
    let (table, _) = atvla_both(&args);
    for row in [
        "| π0 (1 sample) |",
        "| π0, mean of K = 4 |",
        "| + registers |",
        "| AtVLA, gate never fires",
        "| π0 + cropping at the oracle box",
        "| AtVLA forced",
        "| **AtVLA at τ\\*** |",
        "| AtVLA, random gate",
        "| AtVLA at τ\\*, crop moved",
        "| scripted expert",
    ] {
        assert!(table.contains(row), "{row} missing from\n{table}");
    }
    let report = run.join("report");
    let md = std::fs::read_to_string(report.join("report.md")).unwrap();
    assert!(md.contains("--demos 6 --pretrain-steps 2"), "{md}");
    assert!(md.contains("--crop-lambda-ag 1"), "{md}");
    assert!(md.contains("exact McNemar p"), "{md}");
    assert!(md.contains("of 70 % of 20 held-out seeds"), "{md}");
    assert!(md.contains("| R² button offset |"), "{md}");
    for png in [
        "success",
        "uncertainty",
        "u_vs_distance",
        "look_seed100000",
        "artifacts",
        "registers",
        "calibration_u_vs_delta_e",
    ] {
        let b = std::fs::read(report.join(format!("{png}.png"))).unwrap();
        assert_eq!(&b[1..4], b"PNG", "{png}");
    }
    let manifest: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("models/manifest.json")).unwrap())
            .unwrap();
    let models = manifest["models"].as_array().unwrap();
    assert_eq!(models.len(), 4);
    for m in models {
        let dir = run.join("models").join(m["dir"].as_str().unwrap());
        assert!(dir.join("model.safetensors").is_file(), "{}", dir.display());
        assert!(dir.join("tokenizer.json").is_file());
        assert!(dir.join("norm_stats.json").is_file());
        assert_eq!(m["tau"].is_number(), m["variant"] == "atvla");
        // Each model directory describes itself; the AtVLA one carries its calibrated τ*.
        assert!(dir.join("policy.json").is_file(), "{}", dir.display());
        let spec =
            atvla_embodiment::Embodiment::load(&dir.join("embodiment.json").display().to_string())
                .unwrap();
        assert_eq!(spec.name(), "tabletop");
        assert_eq!(spec.atvla().tau, m["tau"].as_f64(), "{}", dir.display());
        let logs = run.join("models/training").join(m["dir"].as_str().unwrap());
        assert!(
            std::fs::read_dir(&logs).unwrap().count() >= 1,
            "{}",
            logs.display()
        );
    }
    assert!(run.join("models/training/pretrain/metrics.jsonl").is_file());
    // The crop-grounding term trains in the crop variants' crop phases (the sidecar's
    // detail_box reaches the loss), and nowhere else.
    let logged = |v: &str, phase: &str| {
        std::fs::read_to_string(
            run.join("variants")
                .join(v)
                .join(phase)
                .join("metrics.jsonl"),
        )
        .unwrap()
        .contains("\"ag_crop_loss\"")
    };
    assert!(logged("external-crop", "stage2/phase-a"));
    assert!(logged("atvla", "stage1/phase-a"));
    assert!(!logged("pi0", "stage2/phase-a"));
    assert!(run.join("models/training/pretrain/loss.png").is_file());
    let cal: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(run.join("models/calibration/calibration.json")).unwrap(),
    )
    .unwrap();
    assert!(cal["gate_evidence"]["deciles"].is_array(), "{cal}");
    let script = std::fs::read_to_string(run.join("commands.sh")).unwrap();
    assert_eq!(
        script.lines().filter(|l| l.starts_with("atvla ")).count(),
        9,
        "{script}"
    );

    // Again: nothing retrains, the report is rewritten.
    let (_, again) = atvla_both(&args);
    assert!(
        again.contains("demonstrations: already recorded"),
        "{again}"
    );
    assert_eq!(again.matches(": finished").count(), 5, "{again}");

    // The report of `atvla demo` on the same models: the same outcomes.
    let re = tmp.path().join("re");
    atvla(&[
        "demo",
        "--models",
        &run.join("models").display().to_string(),
        "--out",
        &re.display().to_string(),
        "--probe-frames",
        "0",
        "--no-progress",
    ]);
    let md = std::fs::read_to_string(re.join("report.md")).unwrap();
    assert!(md.contains("Not run: 0 probe frames"), "{md}");
    assert_eq!(
        outcomes(&re.join("summary.json")),
        outcomes(&report.join("summary.json"))
    );

    let mut other = vec!["demo", "train", "--out", r.as_str(), "--seed", "1"];
    other.extend(toy);
    let e = atvla_err(&other);
    assert!(e.contains("another setting or seed"), "{e}");
}

/// The report of the models `atvla demo train --seed 0` wrote (`demo/models`; one episode per
/// variant here).
#[test]
fn the_committed_demo_models_report() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("report");
    let table = one_episode_report(&common::root().join("demo/models"), &out);
    assert!(table.contains("| **AtVLA at τ\\*** |"), "{table}");
    assert!(table.contains("exact McNemar p"), "{table}");
    assert!(out.join("report.md").is_file());
    // The closed-loop τ sweep: one U-gated row and its random twin per share.
    assert!(table.contains("τ sweep (closed loop)"), "{table}");
    assert!(out.join("tau_sweep.png").is_file());
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap()).unwrap();
    let points = summary["tau_sweep"].as_array().unwrap();
    assert_eq!(points.len(), 3, "{summary}");
    for p in points {
        assert_eq!(p["gate"]["episodes"], 1, "{p}");
        assert_eq!(p["random"]["episodes"], 1, "{p}");
    }
    let e = atvla_err(&["demo", "--models", &tmp.path().display().to_string()]);
    assert!(e.contains("has no manifest.json"), "{e}");
}

/// `atvla demo --models demo/models-50k` (the paper-length crop models of
/// scripts/demo/over-target/refine_50k.sh, one episode per row here): every row runs on a models
/// directory whose AtVLA model has no registers (the register maps draw the one model that has
/// them), the manifest's note heads the report, and AtVLA carries its τ*.
#[test]
fn the_paper_length_demo_models_report() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("report");
    let models = common::root().join("demo/models-50k");
    let table = one_episode_report(&models, &out);
    assert!(table.contains("| **AtVLA at τ\\*** |"), "{table}");
    let md = std::fs::read_to_string(out.join("report.md")).unwrap();
    assert!(md.contains("**These models:**"), "{md}");
    assert!(md.contains("(top to bottom: registers)"), "{md}");
    assert!(out.join("registers.png").is_file());
    let e: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(models.join("atvla/embodiment.json")).unwrap(),
    )
    .unwrap();
    assert!(e["atvla"]["tau"].as_f64().is_some(), "{e}");
}

/// `atvla demo --models MODELS --out OUT` at one episode per row and the probes' minimum of 20
/// frames; returns the printed tables.
fn one_episode_report(models: &std::path::Path, out: &std::path::Path) -> String {
    atvla(&[
        "demo",
        "--models",
        &models.display().to_string(),
        "--out",
        &out.display().to_string(),
        "--episodes",
        "1",
        "--probe-frames",
        "20",
        "--no-progress",
    ])
}

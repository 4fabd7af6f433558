//! `atvla calibrate` and `atvla eval offline` end to end: a tiny random AtVLA (registers + crop
//! MLP) on the lerobot-written fixture dataset, a few strided frames of the held-out episodes.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use atvla::Pi0Config;
use atvla_dataset::loader::episode_split;
use atvla_dataset::LeRobotDataset;
use atvla_embodiment::Embodiment;
use serde_json::Value;

mod common;
use common::root;

const BIN: &str = env!("CARGO_BIN_EXE_atvla");

fn fixture() -> PathBuf {
    root().join("crates/atvla-dataset/tests/fixtures/v30_images")
}

/// A random `tiny-atvla` policy directory with the test tokenizer.
fn tiny_policy(dir: &Path) -> PathBuf {
    common::write_policy(dir, &Pi0Config::preset("tiny-atvla").unwrap(), 0)
}

fn atvla(args: &[&str], paths: &[(&str, &Path)]) -> Output {
    let mut c = Command::new(BIN);
    c.args(["--threads", "2"]).args(args);
    for (flag, p) in paths {
        c.arg(flag).arg(p);
    }
    c.env("RUST_LOG", "warn");
    c.output().unwrap()
}

fn ok(o: &Output) -> String {
    let out = String::from_utf8_lossy(&o.stdout).to_string();
    assert!(
        o.status.success(),
        "stdout:\n{out}\nstderr:\n{}",
        String::from_utf8_lossy(&o.stderr)
    );
    out
}

fn read_json(p: &Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(p).unwrap()).unwrap()
}

#[test]
fn calibrate_then_eval_offline_on_held_out_episodes() {
    let tmp = tempfile::tempdir().unwrap();
    let ckpt = tiny_policy(&tmp.path().join("policy"));
    let out = tmp.path().join("cal");
    let o = atvla(
        &[
            "calibrate",
            "--no-progress",
            "--embodiment",
            "libero",
            "--calibration-fraction",
            "0.34",
            "--split-seed",
            "3",
            "--stride",
            "2",
            "--budget",
            "0.3",
        ],
        &[
            ("--checkpoint", &ckpt),
            ("--dataset", &fixture()),
            ("--out", &out),
        ],
    );
    let stdout = ok(&o);
    assert!(stdout.contains("tau* ="), "{stdout}");
    // Deterministic under the seed: a second run scores every sample identically.
    let again = tmp.path().join("cal-again");
    ok(&atvla(
        &[
            "calibrate",
            "--no-progress",
            "--calibration-fraction",
            "0.34",
            "--split-seed",
            "3",
            "--stride",
            "2",
        ],
        &[
            ("--checkpoint", &ckpt),
            ("--dataset", &fixture()),
            ("--out", &again),
        ],
    ));
    assert_eq!(
        std::fs::read(out.join("samples.jsonl")).unwrap(),
        std::fs::read(again.join("samples.jsonl")).unwrap()
    );

    // The held-out episodes are the trainer's split for that fraction and seed.
    let ds = LeRobotDataset::open(fixture()).unwrap();
    let split = episode_split(&ds, 0.34, 3).unwrap();
    let cal = read_json(&out.join("calibration.json"));
    let episodes: Vec<i64> = cal["episodes"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_i64().unwrap())
        .collect();
    assert_eq!(episodes, split.calibration_episodes);
    let expected_n = split
        .calibration
        .iter()
        .filter(|&&r| ds.frame_index[r] % 2 == 0)
        .count();
    assert_eq!(cal["samples"].as_u64().unwrap() as usize, expected_n);

    // Every sample line parses, belongs to a held-out episode, and Δe = 0 on invalid rollouts.
    let lines: Vec<Value> = std::fs::read_to_string(out.join("samples.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(lines.len(), expected_n);
    for l in &lines {
        assert!(episodes.contains(&l["episode"].as_i64().unwrap()));
        assert_eq!(l["frame"].as_i64().unwrap() % 2, 0);
        let (u, eb, ec) = (
            l["u"].as_f64().unwrap(),
            l["e_base"].as_f64().unwrap(),
            l["e_crop"].as_f64().unwrap(),
        );
        assert!(u.is_finite() && u >= 0.0 && eb >= 0.0 && ec >= 0.0, "{l}");
        if !l["refined"].as_bool().unwrap() {
            assert_eq!(eb, ec);
        }
    }
    let invalid = lines
        .iter()
        .filter(|l| !l["refined"].as_bool().unwrap())
        .count();
    assert_eq!(cal["invalid_rollouts"].as_u64().unwrap() as usize, invalid);

    // τ* is one of the observed U, and the budget holds.
    let tau = cal["tau"].as_f64().unwrap();
    let rate = cal["trigger_rate"].as_f64().unwrap();
    assert!(rate <= 0.3, "{cal}");
    let fired = lines
        .iter()
        .filter(|l| l["u"].as_f64().unwrap() > tau)
        .count();
    assert_eq!(fired as f64 / lines.len() as f64, rate);
    assert!(lines.iter().any(|l| l["u"].as_f64().unwrap() == tau));
    assert!(cal["initial_tau"].as_f64().unwrap().is_finite());

    // The scatter decodes.
    let png = image::open(out.join("u_vs_delta_e.png")).unwrap();
    assert!(png.width() > 100 && png.height() > 100);

    // The spec carries τ* and reads back through the embodiment loader.
    let spec_path = out.join("libero.json");
    let emb = Embodiment::load(&spec_path.display().to_string()).unwrap();
    assert_eq!(emb.atvla().tau, Some(tau));
    assert_eq!(emb.atvla().executed_horizon, 5);

    // eval offline with the calibrated spec: the same frames, seed and τ, so the atvla gate fires
    // on exactly the calibrated fraction.
    let eval_out = tmp.path().join("eval");
    let o = atvla(
        &[
            "eval",
            "offline",
            "--no-progress",
            "--calibration-fraction",
            "0.34",
            "--split-seed",
            "3",
            "--stride",
            "2",
        ],
        &[
            ("--checkpoint", &ckpt),
            ("--dataset", &fixture()),
            ("--embodiment", &spec_path),
            ("--out", &eval_out),
        ],
    );
    let stdout = ok(&o);
    assert!(
        stdout.contains("| mode |") && stdout.contains("| atvla |"),
        "{stdout}"
    );
    let ev = read_json(&eval_out.join("eval.json"));
    let modes = ev["modes"].as_array().unwrap();
    let names: Vec<&str> = modes.iter().map(|m| m["mode"].as_str().unwrap()).collect();
    assert_eq!(names, ["pi0", "registers", "atvla"]);
    for m in modes {
        assert_eq!(m["samples"].as_u64().unwrap() as usize, expected_n);
        assert!(m["near_term_error"].as_f64().unwrap() >= 0.0);
        assert!(m["full_chunk_error"].as_f64().unwrap() >= 0.0);
    }
    assert!(modes[0]["trigger_rate"].is_null());
    assert_eq!(modes[2]["tau"].as_f64().unwrap(), tau);
    assert_eq!(modes[2]["trigger_rate"].as_f64().unwrap(), rate);
    let eval_lines = std::fs::read_to_string(eval_out.join("eval_samples.jsonl")).unwrap();
    assert_eq!(eval_lines.lines().count(), 3 * expected_n);
}

/// A one-update `atvla train` run (seed `seed`, 34 % of the episodes held out) from a random
/// tiny policy in `tmp`: (the base, the run directory).
fn one_update_run(tmp: &Path, seed: u64) -> (PathBuf, PathBuf) {
    let base = tiny_policy(&tmp.join("base"));
    let config = tmp.join("train.json");
    let text = r#"{"steps": 1, "batch_size": 1, "accumulation": 1, "seed": SEED,
        "base_dtype": "f32", "recompute": false, "save_every": 1, "log_every": 1,
        "trainable": {"action_head": true},
        "optimizer": {"betas": [0.9, 0.95], "eps": 1e-8, "weight_decay": 0.0,
                      "max_grad_norm": 1.0},
        "schedule": {"kind": "constant", "lr": 1e-3},
        "data": {"embodiment": "libero", "workers": 1, "queue": 2,
                 "calibration_fraction": 0.34}}"#;
    std::fs::write(&config, text.replace("SEED", &seed.to_string())).unwrap();
    let run = tmp.join("run");
    ok(&atvla(
        &["train", "--no-progress"],
        &[
            ("--config", &config),
            ("--checkpoint", &base),
            ("--dataset", &fixture()),
            ("--out", &run),
        ],
    ));
    (base, run)
}

#[test]
fn calibrate_reads_the_split_of_the_training_run() {
    let tmp = tempfile::tempdir().unwrap();
    let (base, run) = one_update_run(tmp.path(), 4);
    let export = run.join("checkpoints/last/pretrained_model");
    let out = tmp.path().join("cal");
    ok(&atvla(
        &["calibrate", "--no-progress", "--stride", "5"],
        &[
            ("--checkpoint", &export),
            ("--dataset", &fixture()),
            ("--out", &out),
        ],
    ));
    let cal = read_json(&out.join("calibration.json"));
    let ds = LeRobotDataset::open(fixture()).unwrap();
    let split = episode_split(&ds, 0.34, 4).unwrap();
    let episodes: Vec<i64> = cal["episodes"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_i64().unwrap())
        .collect();
    assert_eq!(episodes, split.calibration_episodes);
    assert!(cal["split"]
        .as_str()
        .unwrap()
        .contains("held out by the run"));
    // Training saw exactly the other episodes' frames.
    let state = read_json(&run.join("checkpoints/last/training_state/state.json"));
    assert_eq!(
        state["dataset"]["train_samples"].as_u64().unwrap() as usize,
        ds.len() - split.calibration.len()
    );
    assert!(cal["trigger_rate"].as_f64().unwrap() <= 0.3);
    // An episode the run trained on is refused, named, unless asked for.
    let trained = split.train_episodes[0].to_string();
    let on_train = |extra: &[&str], out: &str| {
        let mut args = vec!["calibrate", "--no-progress", "--stride", "5", "--episodes"];
        args.push(&trained);
        args.extend_from_slice(extra);
        atvla(
            &args,
            &[
                ("--checkpoint", &export),
                ("--dataset", &fixture()),
                ("--out", &tmp.path().join(out)),
                ("--out-policy", &tmp.path().join(format!("{out}-policy"))),
            ],
        )
    };
    let o = on_train(&[], "on-train");
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains(&format!("episodes [{trained}] were trained on")),
        "{err}"
    );
    assert!(err.contains("--allow-training-episodes"), "{err}");
    ok(&on_train(
        &["--allow-training-episodes"],
        "on-train-allowed",
    ));
    // The export describes itself, and calibration recorded τ* in it.
    let tau = cal["tau"].as_f64().unwrap();
    assert_eq!(
        cal["policy"].as_str().unwrap(),
        export.display().to_string()
    );
    let described = Embodiment::load(&export.join("embodiment.json").display().to_string());
    assert_eq!(described.unwrap().atvla().tau, Some(tau));
    let manifest = read_json(&export.join("policy.json"));
    assert_eq!(manifest["prompt_style"], "openpi");
    assert_eq!(manifest["normalization"], "zscore");

    // A checkpoint that is no run export needs the episodes spelled out.
    let o = atvla(
        &["calibrate", "--no-progress"],
        &[
            ("--checkpoint", &base),
            ("--dataset", &fixture()),
            ("--out", &tmp.path().join("none")),
        ],
    );
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("--calibration-fraction"), "{err}");
    // eval offline's atvla mode needs a τ.
    let o = atvla(
        &[
            "eval",
            "offline",
            "--no-progress",
            "--episodes",
            "0",
            "--modes",
            "atvla",
        ],
        &[
            ("--checkpoint", &base),
            ("--dataset", &fixture()),
            ("--out", &tmp.path().join("eval")),
        ],
    );
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("needs τ"), "{err}");
}

/// Runs `atvla serve ARGS --port 0` until it prints `listening on` (then kills it) or exits;
/// returns (listened, stderr).
fn serve_start(args: &[&str], dir: &Path) -> (bool, String) {
    use std::io::{BufRead, BufReader, Read};
    let mut child = Command::new(BIN)
        .args(["--threads", "1", "serve", "--port", "0", "--checkpoint"])
        .arg(dir)
        .args(args)
        .env("RUST_LOG", "info")
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let mut line = String::new();
    let listened = BufReader::new(child.stdout.take().unwrap())
        .read_line(&mut line)
        .is_ok_and(|n| n > 0 && line.starts_with("listening on"));
    let _ = child.kill();
    let mut err = String::new();
    child
        .stderr
        .take()
        .unwrap()
        .read_to_string(&mut err)
        .unwrap();
    let _ = child.wait();
    (listened, err)
}

#[test]
fn a_trained_and_calibrated_directory_is_served_with_no_other_flag() {
    let tmp = tempfile::tempdir().unwrap();
    let (_, run) = one_update_run(tmp.path(), 2);
    let export = run.join("checkpoints/last/pretrained_model");
    // Before calibration the gate has no τ, and says where that came from.
    let (listened, err) = serve_start(&[], &export);
    assert!(listened, "{err}");
    assert!(err.contains("never refine (no τ)"), "{err}");
    assert!(err.contains("embodiment: libero (from"), "{err}");
    // Calibration into a copy leaves the export as it was.
    let copy = tmp.path().join("calibrated");
    ok(&atvla(
        &["calibrate", "--no-progress", "--stride", "5"],
        &[
            ("--checkpoint", &export),
            ("--dataset", &fixture()),
            ("--out", &tmp.path().join("cal")),
            ("--out-policy", &copy),
        ],
    ));
    let tau = read_json(&tmp.path().join("cal/calibration.json"))["tau"]
        .as_f64()
        .unwrap();
    let spec = |d: &Path| Embodiment::load(&d.join("embodiment.json").display().to_string());
    assert_eq!(spec(&export).unwrap().atvla().tau, None);
    assert_eq!(spec(&copy).unwrap().atvla().tau, Some(tau));
    let (listened, err) = serve_start(&[], &copy);
    assert!(listened, "{err}");
    let from = format!(
        "gate: τ {tau} (from {}",
        copy.join("embodiment.json").display()
    );
    assert!(err.contains(&from), "want `{from}` in:\n{err}");
    let (_, err) = serve_start(&["--tau", "0.5"], &copy);
    assert!(err.contains("gate: τ 0.5 (override)"), "{err}");
    // Stats edited after training: refused at start-up, both hashes named.
    let stats_path = copy.join("norm_stats.json");
    let text = std::fs::read_to_string(&stats_path).unwrap();
    let mut v: Value = serde_json::from_str(&text).unwrap();
    let mean = &mut v["norm_stats"]["state"]["mean"][0];
    *mean = serde_json::json!(mean.as_f64().unwrap() + 0.5);
    std::fs::write(&stats_path, serde_json::to_string(&v).unwrap()).unwrap();
    let recorded = read_json(&copy.join("policy.json"))["norm_stats_sha256"]
        .as_str()
        .unwrap()
        .to_string();
    let (listened, err) = serve_start(&[], &copy);
    assert!(!listened, "served with edited stats:\n{err}");
    assert!(err.contains(&recorded), "{err}");
    assert!(err.contains("normalisation stats differ"), "{err}");
    let edited = atvla_embodiment::NormStats::from_json_str(&serde_json::to_string(&v).unwrap());
    let given = atvla_embodiment::policy_dir::stats_sha256(&edited.unwrap());
    assert!(err.contains(&given), "{err}");
    // Unless asked for.
    let (listened, err) = serve_start(&["--allow-stats-mismatch"], &copy);
    assert!(listened, "{err}");
    // A normalisation mode other than training's is refused too.
    let quantile = tmp.path().join("quantile.json");
    let mut q: Value = read_json(&export.join("embodiment.json"));
    q["normalization"] = "quantile".into();
    std::fs::write(&quantile, q.to_string()).unwrap();
    let (listened, err) = serve_start(&["--embodiment", quantile.to_str().unwrap()], &export);
    assert!(!listened && err.contains("normalisation mode"), "{err}");
}

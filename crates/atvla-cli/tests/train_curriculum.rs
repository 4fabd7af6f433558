//! `atvla train --curriculum`: the printed plan carries the paper's numbers; a run that cannot
//! start is refused before any work; stage 0 runs on a plain tiny π0 (registers added), its
//! phase b starting from phase a's exported model; all three stages run from a plain π0 and the
//! final model refines.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use atvla::Pi0Config;
use candle_core::{DType, Device, Tensor};

mod common;
use common::root;

const BIN: &str = env!("CARGO_BIN_EXE_atvla");

fn atvla(args: &[&str]) -> Output {
    Command::new(BIN)
        .args(["--threads", "2"])
        .args(args)
        .env("RUST_LOG", "warn")
        .output()
        .unwrap()
}

fn stdout_of(out: &Output) -> String {
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout.clone()).unwrap()
}

/// The words of the table row of `stage`/`phase`.
fn row<'t>(text: &'t str, stage: &str, phase: &str) -> Vec<&'t str> {
    text.lines()
        .map(|l| l.split_whitespace().collect::<Vec<_>>())
        .find(|w| w.len() > 2 && w[0] == stage && w[1] == phase)
        .unwrap_or_else(|| panic!("no row {stage} {phase} in\n{text}"))
}

#[test]
fn paper_plan_prints_the_papers_numbers() {
    let text = stdout_of(&atvla(&[
        "train",
        "--curriculum",
        "atvla-paper",
        "--print-schedule",
    ]));
    // Phase boundaries 4K / 20K / 30K / 70K, each phase's steps, batch 4 and rate.
    for (stage, phase, range, steps, lr) in [
        ("stage0", "a", "0–4000", "4000", "1e-4"),
        ("stage0", "b", "4000–20000", "16000", "2e-5"),
        ("stage1", "a", "20000–30000", "10000", "1e-4"),
        ("stage2", "a", "30000–70000", "40000", "1e-4"),
    ] {
        let w = row(&text, stage, phase);
        assert_eq!(w[2..7], [range, steps, "4", "constant", lr], "{text}");
    }
    let line = |stage: &str, phase: &str| row(&text, stage, phase).join(" ");
    assert!(line("stage0", "a").contains("registers L_π0 none (base view only)"));
    assert!(line("stage0", "b").contains("registers + siglip_blocks(last 4)"));
    assert!(line("stage1", "a").contains("L_π0 + 0.1·L_cp ground truth, no dropout"));
    assert!(line("stage2", "a").contains("L_π0 + 0.1·L_cp + 1·L_ag"));
    assert!(text.contains("total: 70000 steps in 4 phase(s)"), "{text}");

    // α and p_drop at 0, 40, 65, 90 and 100 % of stage 2.
    let block: Vec<Vec<&str>> = text
        .lines()
        .skip_while(|l| !l.starts_with("stage2.a crop curriculum"))
        .skip(2)
        .take(5)
        .map(|l| l.split_whitespace().collect())
        .collect();
    assert_eq!(
        block,
        [
            ["0", "%", "30000", "0", "0"],
            ["40", "%", "46000", "0", "0"],
            ["65", "%", "56000", "0.5", "0.15"],
            ["90", "%", "66000", "1", "0.3"],
            ["100", "%", "70000", "1", "0.3"],
        ],
        "{text}"
    );
}

#[test]
fn overrides_and_single_runs_print_too() {
    let text = stdout_of(&atvla(&[
        "train",
        "--curriculum",
        "atvla-paper",
        "--print-schedule",
        "--stage",
        "0",
        "--step-scale",
        "0.01",
        "--phase-lr",
        "stage0.b=1e-5",
        "--batch-size",
        "2",
    ]));
    assert_eq!(
        row(&text, "stage0", "b")[2..7],
        ["40–200", "160", "2", "constant", "1e-5"]
    );
    assert!(!text.contains("stage1"), "{text}");
    assert!(text.contains("total: 200 steps in 2 phase(s)"), "{text}");

    let text = stdout_of(&atvla(&[
        "train",
        "--config",
        "paper-lora",
        "--print-schedule",
        "--steps",
        "500",
    ]));
    assert_eq!(
        row(&text, "run", "-")[2..7],
        ["0–500", "500", "4", "constant", "1e-4"]
    );

    let out = atvla(&[
        "train",
        "--curriculum",
        "atvla-paper",
        "--print-schedule",
        "--phase-steps",
        "stage9=3",
    ]);
    assert!(!out.status.success());
    let msg = String::from_utf8_lossy(&out.stderr);
    assert!(msg.contains("no phase `stage9`"), "{msg}");
    let out = atvla(&[
        "train",
        "--curriculum",
        "atvla-paper",
        "--print-schedule",
        "--stage",
        "3",
    ]);
    assert!(!out.status.success());
    let msg = String::from_utf8_lossy(&out.stderr);
    assert!(msg.contains("--stage 3: no such stage"), "{msg}");
}

/// A tiny random checkpoint with `registers` register tokens, at 56² (16 patches) with horizon
/// 10 (LIBERO executes 5 actions per query).
fn base(tmp: &Path, registers: usize) -> PathBuf {
    let mut cfg = Pi0Config::tiny().with_registers(registers);
    cfg.vision.image_size = 56;
    cfg.action_horizon = 10;
    common::write_policy(&tmp.join(format!("base-r{registers}")), &cfg, 0)
}

fn run_stage(tmp: &Path, base: &Path, stage: &str, out: &str) -> Output {
    run_stage_with(tmp, base, stage, out, &[])
}

fn run_stage_with(tmp: &Path, base: &Path, stage: &str, out: &str, extra: &[&str]) -> Output {
    let dataset = root().join("crates/atvla-dataset/tests/fixtures/v30_images");
    let (base, dataset, out) = (
        base.display().to_string(),
        dataset.display().to_string(),
        tmp.join(out).display().to_string(),
    );
    let mut args = vec![
        "train",
        "--no-progress",
        "--curriculum",
        "atvla-tiny",
        "--stage",
        stage,
        "--checkpoint",
        &base,
        "--dataset",
        &dataset,
        "--out",
        &out,
    ];
    args.extend_from_slice(extra);
    atvla(&args)
}

fn stderr_of(out: &Output) -> String {
    assert!(!out.status.success(), "expected a refusal");
    String::from_utf8_lossy(&out.stderr).into_owned()
}

fn boxes() -> String {
    root()
        .join("crates/atvla-train/tests/fixtures/v30_images.boxes.jsonl")
        .display()
        .to_string()
}

#[test]
fn runs_that_cannot_start_are_refused_up_front() {
    let tmp = tempfile::tempdir().unwrap();
    let plain = base(tmp.path(), 0);
    // Stages with crops read the box sidecar.
    for stage in ["1", "2", "all"] {
        let msg = stderr_of(&run_stage(tmp.path(), &plain, stage, "out"));
        assert!(msg.contains("pass --boxes FILE"), "{msg}");
    }
    assert!(
        !tmp.path().join("out").exists(),
        "a refused run wrote files"
    );
    // A checkpoint whose registers differ from the curriculum's 4.
    let two = base(tmp.path(), 2);
    let msg = stderr_of(&run_stage(tmp.path(), &two, "0", "out2"));
    assert!(
        msg.contains("the checkpoint has register tokens 2, the configuration asks for 4"),
        "{msg}"
    );
}

fn tensors(dir: &Path) -> HashMap<String, Tensor> {
    candle_core::safetensors::load(dir.join("model.safetensors"), &Device::Cpu).unwrap()
}

fn find<'m>(m: &'m HashMap<String, Tensor>, part: &str) -> &'m Tensor {
    let mut hits = m.iter().filter(|(k, _)| k.contains(part));
    let (_, t) = hits.next().unwrap_or_else(|| panic!("no key with {part}"));
    assert!(hits.next().is_none(), "several keys with {part}");
    t
}

fn max_diff(a: &Tensor, b: &Tensor) -> f32 {
    (a - b)
        .unwrap()
        .abs()
        .unwrap()
        .flatten_all()
        .unwrap()
        .max(0)
        .unwrap()
        .to_scalar::<f32>()
        .unwrap()
}

#[test]
fn stage0_runs_both_phases_each_from_the_one_before() {
    let tmp = tempfile::tempdir().unwrap();
    let start = base(tmp.path(), 0);
    let out = run_stage(tmp.path(), &start, "0", "run");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let run = tmp.path().join("run");
    for phase in ["phase-a", "phase-b"] {
        let m =
            std::fs::read_to_string(run.join("stage0").join(phase).join("metrics.jsonl")).unwrap();
        assert_eq!(m.lines().count(), 3, "{phase}: {m}");
    }
    let saved: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("curriculum.json")).unwrap())
            .unwrap();
    assert_eq!(saved["stages"][0]["phases"][1]["steps"], 3);

    let b0 = tensors(&start);
    let a = tensors(&run.join("stage0/phase-a/checkpoints/last/pretrained_model"));
    let b = tensors(&run.join("stage0/phase-b/checkpoints/last/pretrained_model"));
    let regs = "embeddings.register_tokens";
    // The tiny SigLIP has two blocks: phase b unfreezes the last (1), nothing touches block 0.
    let last = "vision_model.encoder.layers.1.self_attn.q_proj.weight";
    let first = "vision_model.encoder.layers.0.self_attn.q_proj.weight";
    // The plain π0 has no registers: phase a adds them (std 1e-6) and trains them.
    assert!(!b0.keys().any(|k| k.contains(regs)));
    let zero = find(&a, regs).zeros_like().unwrap();
    let (ra, rb) = (
        max_diff(find(&a, regs), &zero),
        max_diff(find(&b, regs), find(&a, regs)),
    );
    assert!(ra > 1e-5 && rb > 0.0, "registers did not train: {ra} {rb}");
    // Phase b continues from phase a's registers: 3 steps at 2e-5 move them less than phase a's
    // 3 steps at 1e-4 moved them from the base.
    assert!(
        rb < ra,
        "phase b's registers are not phase a's continued: {rb} vs {ra}"
    );
    assert_eq!(
        max_diff(find(&a, last), find(&b0, last)),
        0.0,
        "phase a trained SigLIP"
    );
    assert!(
        max_diff(find(&b, last), find(&a, last)) > 0.0,
        "phase b left the last block frozen"
    );
    assert_eq!(max_diff(find(&b, first), find(&b0, first)), 0.0);
    let proj = "multi_modal_projector.linear.weight";
    assert_eq!(max_diff(find(&b, proj), find(&b0, proj)), 0.0);

    // Running stage 0 again into the same OUT is refused; with --resume it finds both done.
    let msg = stderr_of(&run_stage(tmp.path(), &start, "0", "run"));
    assert!(msg.contains("already holds a run"), "{msg}");
    let again = run_stage_with(tmp.path(), &start, "0", "run", &["--resume"]);
    assert!(
        again.status.success(),
        "{}",
        String::from_utf8_lossy(&again.stderr)
    );
    let b_again = tensors(&run.join("stage0/phase-b/checkpoints/last/pretrained_model"));
    assert_eq!(max_diff(find(&b_again, regs), find(&b, regs)), 0.0);
    // Another plan on the same OUT is refused.
    let msg = stderr_of(&run_stage_with(
        tmp.path(),
        &start,
        "0",
        "run",
        &["--resume", "--seed", "4"],
    ));
    assert!(msg.contains("holds a run of another curriculum"), "{msg}");
}

/// The whole curriculum from a plain π0 with the fixture's box sidecar: four phases, each from
/// the one before; stage 1 trains on ground-truth crops with L_cp, stage 2 on the crop curriculum
/// with L_ag; the final model loads into the policy and refines.
#[test]
fn all_stages_run_from_a_plain_pi0_and_the_result_refines() {
    let tmp = tempfile::tempdir().unwrap();
    let start = base(tmp.path(), 0);
    let bx = boxes();
    let out = run_stage_with(tmp.path(), &start, "all", "run", &["--boxes", &bx]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let run = tmp.path().join("run");
    let metrics = |phase: &str| -> Vec<serde_json::Value> {
        std::fs::read_to_string(run.join(phase).join("metrics.jsonl"))
            .unwrap()
            .lines()
            .map(|l| serde_json::from_str(l).unwrap())
            .collect()
    };
    let s1 = metrics("stage1/phase-a");
    assert_eq!(s1.len(), 3);
    assert!(s1
        .iter()
        .all(|r| r["cp_loss"].is_f64() && r["crops"]["rollout"] == 0));
    let s2 = metrics("stage2/phase-a");
    assert_eq!(s2.len(), 10);
    // Both losses on every update with an annotated row (3 of the 35 frames have no box).
    let with_losses = s2
        .iter()
        .filter(|r| r["ag_loss"].is_f64() && r["cp_loss"].is_f64())
        .count();
    assert!(with_losses >= 8, "{s2:#?}");
    // The paper's ramp (40 % → 90 %): ground truth only in the first four steps, rollouts later.
    let count = |r: &serde_json::Value, k: &str| r["crops"][k].as_u64().unwrap();
    for r in &s2[..4] {
        assert_eq!(
            count(r, "rollout") + count(r, "invalid_rollout") + count(r, "dropped"),
            0
        );
    }
    let rolled: u64 = s2[4..]
        .iter()
        .map(|r| count(r, "rollout") + count(r, "invalid_rollout"))
        .sum();
    assert!(rolled > 0, "no rollout crop in stage 2's ramp");

    let model_dir = run.join("stage2/phase-a/checkpoints/last/pretrained_model");
    let model = atvla::model::Pi0Model::from_dir(&model_dir, DType::F32, &Device::Cpu).unwrap();
    assert_eq!(model.cfg.vision.num_registers, 4);
    assert!(model.crop_pos.is_some() && model.box_head.is_some());
    let tok = atvla::data::tokenizer::PromptTokenizer::from_file(
        &model_dir.join("tokenizer.json"),
        model.cfg.max_token_len,
        Default::default(),
    )
    .unwrap();
    let policy = atvla::policy::atvla::AtvlaPolicy::new(
        model,
        Some(tok),
        atvla::policy::atvla::PolicyConfig {
            gate: atvla::policy::gate::Gate::Always,
            ..Default::default()
        },
    )
    .unwrap();
    let img = atvla::data::image::RgbImage::filled(32, 40, [120, 60, 30]).unwrap();
    let res = policy
        .infer(&atvla::policy::atvla::Observation {
            images: vec![Some(img.clone()), Some(img)],
            state: vec![0.0; 8],
            prompt: "pick up the red block".into(),
            crop: None,
        })
        .unwrap();
    let d = res.diagnostics;
    assert!(
        d.fired && (d.refined || d.invalid_reason.is_some()),
        "{d:?}"
    );
}

//! `atvla train --curriculum`: the printed plan carries the paper's numbers; stages the trainer
//! cannot run yet are refused before any work; stage 0 runs end to end on the tiny model, its
//! phase b starting from phase a's exported model.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use atvla::model::checkpoint::{self, CheckpointLayout};
use atvla::Pi0Config;
use candle_core::{DType, Device, Tensor};

const BIN: &str = env!("CARGO_BIN_EXE_atvla");

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../..")
}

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

/// A tiny random checkpoint with `registers` register tokens.
fn base(tmp: &Path, registers: usize) -> PathBuf {
    let mut cfg = Pi0Config::tiny().with_registers(registers);
    cfg.vision.image_size = 56;
    cfg.action_horizon = 4;
    let dir = tmp.join(format!("base-r{registers}"));
    std::fs::create_dir_all(&dir).unwrap();
    let params = checkpoint::random_params(&cfg, 0, &Device::Cpu).unwrap();
    checkpoint::save(
        &params,
        CheckpointLayout::LeRobot,
        DType::F32,
        &dir.join("model.safetensors"),
    )
    .unwrap();
    std::fs::write(dir.join("atvla.json"), serde_json::to_string(&cfg).unwrap()).unwrap();
    std::fs::copy(
        root().join("crates/atvla/tests/fixtures/tokenizer/tokenizer.json"),
        dir.join("tokenizer.json"),
    )
    .unwrap();
    dir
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

#[test]
fn stages_with_crops_and_checkpoints_without_registers_are_refused_up_front() {
    let tmp = tempfile::tempdir().unwrap();
    let with = base(tmp.path(), 2);
    for stage in ["1", "all"] {
        let msg = stderr_of(&run_stage(tmp.path(), &with, stage, "out"));
        assert!(
            msg.contains("stage1 needs ground-truth crops: not yet implemented in the trainer"),
            "{msg}"
        );
    }
    let msg = stderr_of(&run_stage(tmp.path(), &with, "2", "out"));
    assert!(
        msg.contains("stage2 needs crops from the crop curriculum"),
        "{msg}"
    );
    assert!(
        !tmp.path().join("out").exists(),
        "a refused run wrote files"
    );

    let without = base(tmp.path(), 0);
    let msg = stderr_of(&run_stage(tmp.path(), &without, "0", "out"));
    assert!(msg.contains("has no register tokens (N_r = 0)"), "{msg}");
    assert!(!tmp.path().join("out").exists());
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
    let start = base(tmp.path(), 2);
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
    let (ra, rb) = (
        max_diff(find(&a, regs), find(&b0, regs)),
        max_diff(find(&b, regs), find(&a, regs)),
    );
    assert!(ra > 0.0 && rb > 0.0, "registers did not train: {ra} {rb}");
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

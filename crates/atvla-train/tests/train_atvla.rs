//! AtVLA's training stages on the lerobot-written fixture dataset with a box sidecar, over the
//! tiny π0: modules are added to a plain checkpoint, each stage trains exactly its parameters,
//! crops come from the annotation or the model's own rollout (eq. crop-curriculum), `L_ag` and
//! `L_cp` are logged, a run with crops resumes bit for bit, and the final export refines.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use atvla::model::checkpoint::{self, CheckpointLayout};
use atvla::Pi0Config;
use atvla_train::config::{AddModules, AtvlaConfig, LoraConfig, ScheduleConfig};
use atvla_train::curriculum::{CropCurriculum, CropInput};
use atvla_train::{TrainConfig, Trainer, TrainerPaths};
use candle_core::{DType, Device, Tensor};

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../..")
}

fn dataset() -> PathBuf {
    root().join("crates/atvla-dataset/tests/fixtures/v30_images")
}

fn tokenizer() -> PathBuf {
    root().join("crates/atvla/tests/fixtures/tokenizer/tokenizer.json")
}

/// A plain tiny π0 (no registers, no crop MLP, no box head) at 224² with horizon 10.
fn plain_checkpoint(dir: &Path) {
    plain_checkpoint_in(dir, DType::F32)
}

fn plain_checkpoint_in(dir: &Path, dtype: DType) {
    let mut cfg = Pi0Config::tiny();
    cfg.action_horizon = 10;
    let params = checkpoint::random_params(&cfg, 0, &Device::Cpu).unwrap();
    std::fs::create_dir_all(dir).unwrap();
    checkpoint::save(
        &params,
        CheckpointLayout::LeRobot,
        dtype,
        &dir.join("model.safetensors"),
    )
    .unwrap();
    std::fs::write(
        dir.join("atvla.json"),
        serde_json::to_string_pretty(&cfg).unwrap(),
    )
    .unwrap();
}

/// The committed sidecar: a box on the main camera (40×32) of every frame but the first of each
/// episode (those frames have no box), drifting with the frame index.
fn boxes() -> PathBuf {
    root().join("crates/atvla-train/tests/fixtures/v30_images.boxes.jsonl")
}

fn base_config(steps: u64) -> TrainConfig {
    let mut c = TrainConfig::preset("paper-lora").unwrap();
    c.steps = steps;
    c.batch_size = 2;
    c.save_every = steps;
    c.log_every = 1;
    c.seed = 3;
    c.trainable.action_head = false;
    c.trainable.lora = None;
    c.schedule = ScheduleConfig::Constant { lr: 1e-3 };
    c
}

fn atvla(boxes: &Path, crops: CropInput, lambda_ag: f64, lambda_cp: f64) -> Option<AtvlaConfig> {
    Some(AtvlaConfig {
        boxes: boxes.display().to_string(),
        camera: None,
        crops,
        lambda_ag,
        lambda_cp,
        lambda_ag_crop: 0.0,
    })
}

fn lora(gemma: bool, expert: bool, siglip: bool) -> Option<LoraConfig> {
    Some(LoraConfig {
        rank: 2,
        alpha: 2.0,
        siglip,
        gemma,
        expert,
    })
}

fn paths(base: &Path, out: &Path) -> TrainerPaths {
    TrainerPaths {
        dataset: dataset(),
        checkpoint: base.to_path_buf(),
        out: out.to_path_buf(),
        tokenizer: Some(tokenizer()),
        norm_stats: None,
    }
}

fn export(out: &Path) -> PathBuf {
    out.join("checkpoints/last/pretrained_model")
}

fn tensors(dir: &Path) -> BTreeMap<String, Tensor> {
    let w = checkpoint::Weights::open(&dir.join("model.safetensors")).unwrap();
    let cfg =
        atvla::model::pi0::open_checkpoint(dir, atvla::model::LoadOptions::default(), &Device::Cpu)
            .unwrap()
            .0;
    checkpoint::load_params(&w, &cfg, Some(DType::F32), &Device::Cpu).unwrap()
}

fn same(a: &Tensor, b: &Tensor) -> bool {
    a.dims() == b.dims()
        && (a - b)
            .unwrap()
            .abs()
            .unwrap()
            .flatten_all()
            .unwrap()
            .max(0)
            .unwrap()
            .to_scalar::<f32>()
            .unwrap()
            == 0.0
}

/// The keys that differ between two exports (a key only in `after` counts as changed).
fn changed(before: &BTreeMap<String, Tensor>, after: &BTreeMap<String, Tensor>) -> Vec<String> {
    after
        .iter()
        .filter(|(k, t)| before.get(*k).is_none_or(|b| !same(b, t)))
        .map(|(k, _)| k.clone())
        .collect()
}

/// Runs a stage; its evaluation loss (the stage's whole objective on fixed rows, noise and
/// time, ground-truth crops) must fall.
fn run(cfg: TrainConfig, p: TrainerPaths) -> Vec<atvla_train::metrics::Record> {
    let mut t = Trainer::new(cfg, p.clone(), false, Device::Cpu).unwrap();
    let eval: Vec<usize> = (0..6).map(|i| 2 + i * 5).collect();
    let before = t.loss_on(&eval, 5).unwrap();
    t.run(&mut |_| {}).unwrap();
    let after = t.loss_on(&eval, 5).unwrap();
    println!(
        "{}: evaluation loss {before:.8} → {after:.8}",
        p.out.display()
    );
    assert!(after < before, "{}: {before} → {after}", p.out.display());
    atvla_train::metrics::read(&p.out.join("metrics.jsonl")).unwrap()
}

#[test]
fn three_stages_train_their_parameters_and_the_export_refines() {
    let tmp = tempfile::tempdir().unwrap();
    let t = tmp.path();
    plain_checkpoint(&t.join("pi0"));
    let bx = boxes();
    let vision = "paligemma_with_expert.paligemma.model.vision_tower.vision_model";
    let registers = format!("{vision}.embeddings.register_tokens");

    // Stage 0: registers added to the plain π0 and trained alone, base view only.
    // Registers reach the loss only through the frozen random towers: a larger rate (the
    // evaluation loss moves by ~1e-5 here: 1.988668 → 1.988654 when written).
    let mut c0 = base_config(8);
    c0.schedule = ScheduleConfig::Constant { lr: 3e-2 };
    c0.add = AddModules {
        registers: 4,
        crop_pos_mlp: Some(16),
        box_head: Some(16),
    };
    c0.trainable.registers = true;
    let m0 = run(c0, paths(&t.join("pi0"), &t.join("s0")));
    assert!(m0.iter().all(|r| r.crops.is_none() && r.ag_loss.is_none()));
    let pi0 = tensors(&t.join("pi0"));
    let s0 = tensors(&export(&t.join("s0")));
    let ch0 = changed(&pi0, &s0);
    let mut added: Vec<&str> = ch0.iter().map(String::as_str).collect();
    added.sort_unstable();
    // Every base tensor is bit-identical; the added ones are new, and only the registers moved
    // away from their initialisation (the MLPs' fc2 stay at their zero init).
    assert_eq!(added.len(), 9, "{added:?}");
    assert!(ch0.iter().all(|k| !pi0.contains_key(k)));
    let zero = |t: &Tensor| {
        t.abs()
            .unwrap()
            .sum_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap()
            == 0.0
    };
    assert!(zero(&s0["crop_pos_mlp.fc2.weight"]) && zero(&s0["box_head.fc2.weight"]));
    let reg_max = s0[&registers]
        .abs()
        .unwrap()
        .flatten_all()
        .unwrap()
        .max(0)
        .unwrap()
        .to_scalar::<f32>()
        .unwrap();
    assert!(
        reg_max > 1e-4,
        "registers trained away from N(0, 1e-6): {reg_max}"
    );

    // Stage 1: ground-truth crops, crop MLP + box head + LoRA in Gemma and the expert, L_cp.
    let mut c1 = base_config(3);
    c1.trainable.crop_pos_mlp = true;
    c1.trainable.box_head = true;
    c1.trainable.lora = lora(true, true, false);
    c1.atvla = atvla(&bx, CropInput::GroundTruth, 0.0, 0.1);
    let m1 = run(c1, paths(&export(&t.join("s0")), &t.join("s1")));
    for r in &m1 {
        let c = r.crops.expect("a crop stage logs its sources");
        assert_eq!(c.ground_truth + c.no_box, 2, "{c:?}");
        assert_eq!(c.rollout + c.invalid_rollout + c.dropped, 0);
        assert!(r.cp_loss.is_some_and(f64::is_finite) && r.ag_loss.is_none());
    }
    let s1 = tensors(&export(&t.join("s1")));
    let ch1 = changed(&s0, &s1);
    assert!(ch1.iter().any(|k| k.starts_with("crop_pos_mlp.")));
    assert!(ch1.iter().any(|k| k.starts_with("box_head.")));
    for k in &ch1 {
        let ok = k.starts_with("crop_pos_mlp.")
            || k.starts_with("box_head.")
            || k.contains(".language_model.layers.")
            || k.contains(".gemma_expert.model.layers.");
        assert!(ok, "stage 1 changed {k}");
    }
    assert!(
        same(&s0[&registers], &s1[&registers]),
        "SigLIP and registers stay frozen"
    );

    // Stage 2: the crop curriculum (α ramps to 1 by mid-run so rollouts run), L_ag, LoRA in
    // all three towers + registers + projector + crop MLP.
    let mut c2 = base_config(8);
    c2.trainable.registers = true;
    c2.trainable.projector = true;
    c2.trainable.crop_pos_mlp = true;
    c2.trainable.lora = lora(true, true, true);
    c2.atvla = atvla(
        &bx,
        CropInput::Curriculum(CropCurriculum::paper()),
        1.0,
        0.0,
    );
    let m2 = run(c2.clone(), paths(&export(&t.join("s1")), &t.join("s2")));
    // Steps 1–4 lie before the ramp (α = p_drop = 0): ground truth only. Steps 5–8 have
    // α = 0.2 … 0.95: rollout crops run.
    let counts: Vec<_> = m2.iter().map(|r| r.crops.expect("crop counts")).collect();
    for c in &counts[..4] {
        assert_eq!(c.rollout + c.invalid_rollout + c.dropped, 0, "{c:?}");
    }
    assert!(
        counts[4..]
            .iter()
            .map(|c| c.rollout + c.invalid_rollout)
            .sum::<u32>()
            > 0,
        "rollout crops ran: {counts:?}"
    );
    assert!(m2.iter().all(|r| r.ag_loss.is_some_and(f64::is_finite)));
    let s2 = tensors(&export(&t.join("s2")));
    let ch2 = changed(&s1, &s2);
    for k in &ch2 {
        assert!(
            !k.starts_with("box_head.") && !k.starts_with("state_proj"),
            "stage 2 changed {k}"
        );
    }
    // Every group stage 2 trains moved (LoRA reaches the export merged into its layers).
    let groups = [
        ("registers", registers.as_str()),
        ("projector", "multi_modal_projector."),
        ("crop-position MLP", "crop_pos_mlp."),
        ("LoRA in SigLIP", ".vision_model.encoder.layers."),
        ("LoRA in Gemma", ".language_model.layers."),
        ("LoRA in the expert", ".gemma_expert.model.layers."),
    ];
    for (group, key) in groups {
        assert!(
            ch2.iter().any(|k| k.contains(key)),
            "stage 2 left the {group} ({key}) unchanged"
        );
    }

    // A run with rollout crops resumes bit for bit: stopped after 5 of its 8 steps (a
    // checkpoint every step), then resumed by a new trainer.
    let mut stopped = c2.clone();
    stopped.save_every = 1;
    let out = t.join("s2-resumed");
    let p2 = paths(&export(&t.join("s1")), &out);
    let mut first = Trainer::new(stopped.clone(), p2.clone(), false, Device::Cpu).unwrap();
    first.run_until(5, &mut |_| {}).unwrap();
    drop(first);
    let mut tr = Trainer::new(stopped, p2, true, Device::Cpu).unwrap();
    tr.run(&mut |_| {}).unwrap();
    let again = atvla_train::metrics::read(&out.join("metrics.jsonl")).unwrap();
    assert_eq!(again.len(), m2.len());
    for (a, b) in again.iter().zip(&m2) {
        assert_eq!(
            (a.loss, a.grad_norm, a.ag_loss, a.crops),
            (b.loss, b.grad_norm, b.ag_loss, b.crops),
            "step {}",
            a.step
        );
    }

    // The export serves: the policy refines with it (or names the invalid rollout).
    let model =
        atvla::model::Pi0Model::from_dir(&export(&t.join("s2")), DType::F32, &Device::Cpu).unwrap();
    assert!(model.crop_pos.is_some() && model.cfg.vision.num_registers == 4);
    let tok = atvla::data::tokenizer::PromptTokenizer::from_file(
        &tokenizer(),
        model.cfg.max_token_len,
        Default::default(),
    )
    .unwrap();
    let mut policy = atvla::policy::atvla::AtvlaPolicy::new(
        model,
        Some(tok),
        atvla::policy::atvla::PolicyConfig {
            gate: atvla::policy::gate::Gate::Always,
            ..Default::default()
        },
    )
    .unwrap();
    // A frame with structure (a gradient and a bright square), so the rollout has a peak.
    let (h, w) = (32, 40);
    let mut px = Vec::with_capacity(h * w * 3);
    for y in 0..h {
        for x in 0..w {
            let spot = (10..18).contains(&y) && (22..30).contains(&x);
            px.extend_from_slice(&if spot {
                [250, 240, 230]
            } else {
                [(4 * x) as u8, (6 * y) as u8, 60]
            });
        }
    }
    let img = atvla::data::image::RgbImage::new(h, w, px).unwrap();
    let obs = atvla::policy::atvla::Observation {
        images: vec![Some(img.clone()), Some(img)],
        state: vec![0.0; 8],
        prompt: "pick up the block".into(),
        crop: None,
    };
    policy.reset_noise(3);
    let out = policy.infer(&obs).unwrap();
    let d = &out.diagnostics;
    // The gate fires, the rollout is valid, a crop inside the frame is chosen and re-encoded.
    assert!(d.fired && d.refined, "{d:?}");
    let b = d
        .crop
        .expect("a refined call names its crop")
        .box_normalized;
    assert!(
        b[0] >= 0.0 && b[1] >= 0.0 && b[2] <= 1.0 && b[3] <= 1.0 && b[0] < b[2] && b[1] < b[3],
        "{b:?}"
    );
    // The refined chunk is what the call returns, not the K-mean the closed gate returns with the
    // same noise (that the crop itself moves the actions is `model_equivalence`'s check).
    policy.cfg.gate = atvla::policy::gate::Gate::Never;
    policy.reset_noise(3);
    let base = policy.infer(&obs).unwrap();
    assert!(!base.diagnostics.fired);
    let diff = out
        .actions
        .iter()
        .zip(&base.actions)
        .map(|(a, b)| (a - b).abs())
        .fold(0f32, f32::max);
    assert!(
        out.actions.iter().all(|a| a.is_finite()) && diff > 1e-6,
        "the refined call returned the K-mean ({diff})"
    );
}

/// Every tensor of an export as stored: dtype and exact values (widened to f32, losslessly).
fn stored(dir: &Path) -> BTreeMap<String, (DType, Vec<f32>)> {
    use atvla::model::checkpoint::TensorSource;
    let (cfg, w) =
        atvla::model::pi0::open_checkpoint(dir, atvla::model::LoadOptions::default(), &Device::Cpu)
            .unwrap();
    let mut out = BTreeMap::new();
    for (name, shape) in atvla::model::pi0::param_shapes(&cfg, &Device::Cpu).unwrap() {
        let dt = w.dtype(&name).unwrap();
        let v = w.tensor(&name, &shape, DType::F32, &Device::Cpu).unwrap();
        out.insert(
            name,
            (dt, v.flatten_all().unwrap().to_vec1::<f32>().unwrap()),
        );
    }
    out
}

/// A bf16 base (every published π0 checkpoint is bf16) through three phases. Phase A trains
/// the action head in full and LoRA in the expert: its export holds those in f32 (the adapted
/// weights as `W + (α/r)·B·A` from the run's own factors, with digits bf16 cannot hold) and
/// every frozen tensor bit for bit as the base stored it. Phase B, from A's export, trains the
/// projector, with the action head and the expert's LoRA at rate 0: it runs over a bf16 base
/// (the export's f32 tensors do not make it an f32 model), reads A's f32 tensors unrounded
/// and writes them back so. Phase C
/// asks for the rounded export (`round_export`): every tensor in bf16.
#[test]
fn a_bf16_base_hands_each_phase_what_it_trained_unrounded() {
    let tmp = tempfile::tempdir().unwrap();
    let t = tmp.path();
    plain_checkpoint_in(&t.join("pi0"), DType::BF16);
    let train = |cfg: TrainConfig, p: TrainerPaths| {
        let mut tr = Trainer::new(cfg, p, false, Device::Cpu).unwrap();
        assert_eq!(tr.base_dtype(), DType::BF16, "the base runs in bf16");
        tr.run(&mut |_| {}).unwrap();
    };
    let mut a = base_config(3);
    a.trainable.action_head = true;
    a.trainable.lora = lora(false, true, false);
    let scale = a
        .trainable
        .lora
        .as_ref()
        .map(|l| l.alpha / l.rank as f64)
        .unwrap();
    train(a, paths(&t.join("pi0"), &t.join("a")));

    let base = stored(&t.join("pi0"));
    let ea = stored(&export(&t.join("a")));
    let state = candle_core::safetensors::load(
        t.join("a/checkpoints/last/training_state/trainable.safetensors"),
        &Device::Cpu,
    )
    .unwrap();
    let (mut full, mut adapted, mut finer) = (0, 0, 0usize);
    for (name, (dt, v)) in &ea {
        let (bdt, bv) = &base[name];
        assert_eq!(*bdt, DType::BF16, "{name}: the base is bf16");
        if let Some(var) = state.get(name) {
            full += 1;
            assert_eq!(*dt, DType::F32, "{name} trained in full");
            let want = var.flatten_all().unwrap().to_vec1::<f32>().unwrap();
            assert!(
                v == &want,
                "{name}: the export is not the trained f32 value"
            );
        } else if let Some(la) = state.get(&format!("{name}.lora_A")) {
            adapted += 1;
            assert_eq!(*dt, DType::F32, "{name} adapted");
            let lb = &state[&format!("{name}.lora_B")];
            let w = Tensor::from_vec(
                bv.clone(),
                la.dim(1).unwrap() * lb.dim(0).unwrap(),
                &Device::Cpu,
            )
            .unwrap()
            .reshape((lb.dim(0).unwrap(), la.dim(1).unwrap()))
            .unwrap();
            let want = (w + (lb.matmul(la).unwrap() * scale).unwrap())
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap();
            for (x, y) in v.iter().zip(&want) {
                assert!(
                    (x - y).abs() <= 1e-6 * y.abs().max(1e-3),
                    "{name}: {x} vs {y}"
                );
            }
            finer += v
                .iter()
                .filter(|x| half::bf16::from_f32(**x).to_f32() != **x)
                .count();
        } else {
            assert_eq!(*dt, DType::BF16, "{name} is frozen");
            assert!(v == bv, "{name}: frozen but not the base's bits");
        }
    }
    assert!(full > 0 && adapted > 0, "{full} full, {adapted} adapted");
    assert!(
        finer > 0,
        "the merged adapters hold digits below bf16's resolution"
    );

    let mut b = base_config(2);
    b.trainable.projector = true;
    b.trainable.lora = lora(false, true, false);
    b.trainable.action_head = true;
    b.optimizer.lr_scale.insert("lora".into(), 0.0);
    b.optimizer.lr_scale.insert("action_head".into(), 0.0);
    let c = {
        let mut c = b.clone();
        c.steps = 1;
        c.save_every = 1;
        c.round_export = true;
        c
    };
    train(b, paths(&export(&t.join("a")), &t.join("b")));
    let eb = stored(&export(&t.join("b")));
    let projector = |n: &str| n.contains("multi_modal_projector.");
    for (name, (dt, v)) in &eb {
        let (adt, av) = &ea[name];
        if projector(name) {
            assert_eq!(*dt, DType::F32, "{name} trained in B");
            assert!(v != av, "{name}: B trained the projector");
        } else {
            assert_eq!(dt, adt, "{name}: B keeps A's dtype");
            assert!(v == av, "{name}: B changed what it did not train");
        }
    }

    train(c, paths(&export(&t.join("a")), &t.join("c")));
    let ec = stored(&export(&t.join("c")));
    assert!(
        ec.values().all(|(dt, _)| *dt == DType::BF16),
        "rounded on request"
    );
}

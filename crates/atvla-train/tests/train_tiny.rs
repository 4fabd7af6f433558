//! Training on the tiny π0: the loss falls, exactly the trainable set moves, frozen tensors get
//! no gradient, and a merged LoRA checkpoint gives the unmerged model's outputs.

// The model crate's test helpers (deterministic tensors), shared rather than copied.
#[path = "../../atvla/tests/common/mod.rs"]
mod common;

use std::collections::BTreeMap;

use atvla::model::checkpoint::random_params;
use atvla::model::pi0::Pi0Model;
use atvla::nn::remat::Recomputation;
use atvla::objective::{flow_matching_loss, Batch, BatchSource};
use atvla::Pi0Config;
use atvla_train::optim::Grads;
use atvla_train::{
    train_step, AdamW, AdamWConfig, LoraSpec, Schedule, SingleProcess, StepOptions,
    TrainableParams, TrainableSpec,
};
use candle_core::{DType, Device, Tensor};
use common::{det, max_abs};

const EXPERT_Q: &str = "paligemma_with_expert.gemma_expert.model.layers.0.self_attn.q_proj.weight";

fn batch(cfg: &Pi0Config, b: usize) -> Batch {
    let s = cfg.vision.image_size;
    let l = cfg.max_token_len;
    let (h, a) = (cfg.action_horizon, cfg.max_action_dim);
    Batch {
        images: det(&[b, 2, 3, s, s], 11, 1.0),
        image_masks: vec![vec![true, true]; b],
        lang_tokens: (0..b)
            .map(|bi| (0..l).map(|i| ((i * 5 + bi + 1) % 400) as u32).collect())
            .collect(),
        lang_masks: (0..b)
            .map(|bi| (0..l).map(|i| i < l - bi).collect())
            .collect(),
        state: det(&[b, cfg.max_state_dim], 12, 1.0),
        actions: det(&[b, h, a], 13, 1.0),
        action_is_pad: vec![vec![false; h]; b],
        action_dim: a - 2,
        noise: Some(det(&[b, h, a], 14, 1.0)),
        time: Some((0..b).map(|i| 0.2 + 0.5 * i as f32).collect()),
        crop: None,
        grounding: Vec::new(),
    }
}

fn spec() -> TrainableSpec {
    TrainableSpec {
        registers: true,
        last_siglip_blocks: 1,
        projector: true,
        action_head: true,
        crop_pos_mlp: false,
        box_head: false,
        full: false,
        freeze_vision: false,
        lora: Some(LoraSpec {
            rank: 4,
            alpha: 8.0,
            ..Default::default()
        }),
    }
}

/// Whether a loss gradient can reach the adapter of `key`: the last Gemma layer's prefix
/// stream only provides keys and values to the suffix, so its query, output and MLP
/// projections do not affect the loss (as in π0, whose prefix output is discarded).
fn reaches_loss(cfg: &Pi0Config, key: &str) -> bool {
    let last = format!(
        "paligemma_with_expert.paligemma.model.language_model.layers.{}.",
        cfg.llm.depth - 1
    );
    !key.starts_with(&last) || key.contains("k_proj") || key.contains("v_proj")
}

fn values(t: &Tensor) -> Vec<f32> {
    t.flatten_all().unwrap().to_vec1::<f32>().unwrap()
}

fn trainable_keys(p: &TrainableParams) -> Vec<String> {
    p.groups
        .iter()
        .filter(|g| g.name != "lora")
        .flat_map(|g| g.params.iter().map(|(k, _)| k.clone()))
        .collect()
}

#[test]
fn loss_falls_and_only_the_trainable_set_changes() {
    let cfg = Pi0Config::tiny().with_registers(2);
    let d = Device::Cpu;
    let base = random_params(&cfg, 5, &d).unwrap();
    let before: BTreeMap<String, Vec<f32>> =
        base.iter().map(|(k, t)| (k.clone(), values(t))).collect();
    // With decay on: SigLIP's key bias has an exactly zero gradient (a constant shift of every
    // key's logit cancels in the softmax), so only the decay moves it.
    let p = TrainableParams::new(base, &cfg, &spec(), 0.01, 9).unwrap();
    let full = trainable_keys(&p);
    assert!(full.len() > 10, "{full:?}");
    let mut opt = AdamW::new(AdamWConfig::lerobot_pi0(), p.groups.clone()).unwrap();
    let sched = Schedule::Constant { lr: 3e-3 };
    let b = batch(&cfg, 2);
    let mut rng = <rand::rngs::StdRng as rand::SeedableRng>::seed_from_u64(1);
    let mut losses = Vec::new();
    for step in 0..6 {
        let m = p.model(&cfg, DType::F32, &d).unwrap();
        let loss = flow_matching_loss(&m, &b, &mut rng).unwrap();
        losses.push(loss.to_scalar::<f32>().unwrap());
        let store = loss.backward().unwrap();
        let mut g = Grads::from_store(&opt.groups, &store);
        opt.step(&mut g, sched.lr(step)).unwrap();
    }
    println!("losses: {losses:?}");
    assert!(losses.iter().all(|l| l.is_finite()));
    assert!(losses[5] < 0.9 * losses[0], "loss did not fall: {losses:?}");
    // Every fully trained tensor moved; every other checkpoint tensor is bit-identical.
    for (k, t) in &p.tensors {
        let now = values(t);
        if full.contains(k) {
            assert_ne!(now, before[k], "{k} is trainable but did not change");
        } else {
            assert_eq!(now, before[k], "{k} is frozen but changed");
        }
    }
    // Both factors of every adapter moved (B from zero; A once B is non-zero).
    assert!(!p.adapters.is_empty());
    for (k, l) in &p.adapters {
        let moved = values(l.b.as_tensor()).iter().any(|&x| x != 0.0);
        assert_eq!(moved, reaches_loss(&cfg, k), "{k}: B moved = {moved}");
    }
    // The merged export changes exactly the adapted weights and the trained keys.
    let merged = p.merged().unwrap();
    for (k, t) in &merged {
        let same = values(t) == before[k];
        let should_change =
            full.contains(k) || (p.adapters.contains_key(k) && reaches_loss(&cfg, k));
        assert_eq!(same, !should_change, "{k}");
    }
    // The streamed export writes the same values (an f32 base: nothing to round), an adapter
    // over a block trained in full included (the last SigLIP block here has both).
    let overlap = p.adapters.keys().filter(|k| full.contains(*k)).count();
    assert!(overlap > 0, "the spec trains some adapted weights in full");
    for t in p.export_plan(None, None) {
        let atvla::model::checkpoint::Make::Tensor(make) = t.make else {
            panic!("{}: every model tensor is made", t.name)
        };
        let made = make().unwrap();
        assert_eq!(t.dtype, DType::F32, "{}", t.name);
        assert_eq!(values(&made), values(&merged[&t.name]), "{}", t.name);
    }
}

#[test]
fn frozen_tensors_get_no_gradient() {
    let cfg = Pi0Config::tiny().with_registers(2);
    let d = Device::Cpu;
    let base = random_params(&cfg, 6, &d).unwrap();
    let p = TrainableParams::new(base, &cfg, &spec(), 0.0, 3).unwrap();
    let full = trainable_keys(&p);
    let m = p.model(&cfg, DType::F32, &d).unwrap();
    let mut rng = <rand::rngs::StdRng as rand::SeedableRng>::seed_from_u64(2);
    let store = flow_matching_loss(&m, &batch(&cfg, 2), &mut rng)
        .unwrap()
        .backward()
        .unwrap();
    let mut with_grad = Vec::new();
    for (k, t) in &p.tensors {
        let has = store.get(t).is_some();
        if full.contains(k) {
            assert!(has, "{k} is trainable but has no gradient");
        } else if has {
            with_grad.push(k.clone());
        }
    }
    assert!(
        with_grad.is_empty(),
        "frozen tensors with a gradient: {with_grad:?}"
    );
    let mut unreached = 0;
    for (k, l) in &p.adapters {
        let (a, b) = (store.get(l.a.as_tensor()), store.get(l.b.as_tensor()));
        if reaches_loss(&cfg, k) {
            assert!(a.is_some() && b.is_some(), "{k}: no gradient for A or B");
            // B starts at zero, so A's first gradient is zero and B's is not.
            assert!(
                b.is_some_and(|b| values(b).iter().any(|&x| x != 0.0)),
                "{k}: zero dB"
            );
        } else {
            // Absent, or (the last layer's queries, whose attention runs jointly with the
            // suffix's) exactly zero.
            let zero = |t: Option<&Tensor>| t.is_none_or(|t| values(t).iter().all(|&x| x == 0.0));
            assert!(
                zero(a) && zero(b),
                "{k}: unreachable adapter got a gradient"
            );
            unreached += 1;
        }
    }
    // q, o, gate, up, down of the last Gemma layer.
    assert_eq!(unreached, 5);
}

#[test]
fn merged_lora_checkpoint_gives_the_unmerged_outputs() {
    let cfg = Pi0Config::tiny().with_registers(2);
    let d = Device::Cpu;
    let base = random_params(&cfg, 8, &d).unwrap();
    let p = TrainableParams::new(base, &cfg, &spec(), 0.0, 4).unwrap();
    // Non-zero B everywhere, so every adapter contributes.
    for (i, l) in p.adapters.values().enumerate() {
        let dims = l.b.as_tensor().dims().to_vec();
        l.b.set(&det(&dims, 100 + i as u64, 0.05)).unwrap();
    }
    let adapted = p.model(&cfg, DType::F32, &d).unwrap();
    let merged = Pi0Model::load(&p.merged().unwrap(), &cfg, DType::F32, &d).unwrap();
    let plain = Pi0Model::load(&p.tensors, &cfg, DType::F32, &d).unwrap();
    let b = batch(&cfg, 2);
    let inp = b.prefix_inputs().unwrap();
    let x_t = det(b.actions.dims(), 21, 1.0);
    let v = |m: &Pi0Model| {
        let prefix = m.embed_prefix(&inp).unwrap();
        m.joint_velocity(&prefix, &b.state, &x_t, &[0.3, 0.7])
            .unwrap()
    };
    let (va, vm, vp) = (v(&adapted), v(&merged), v(&plain));
    let diff = max_abs(&va, &vm);
    println!(
        "merged vs unmerged: max |Δv| = {diff:e}; adapters vs none: {:e}",
        max_abs(&va, &vp)
    );
    assert!(max_abs(&va, &vp) > 1e-3, "the adapters change nothing");
    assert!(diff < 1e-5, "{diff}");
}

#[test]
fn recomputation_gives_the_plain_graphs_gradients() {
    let cfg = Pi0Config::tiny().with_registers(2);
    let d = Device::Cpu;
    let base = random_params(&cfg, 12, &d).unwrap();
    let p = TrainableParams::new(base, &cfg, &spec(), 0.0, 5).unwrap();
    // Non-zero B, so the A factors get non-zero gradients too.
    for (i, l) in p.adapters.values().enumerate() {
        let dims = l.b.as_tensor().dims().to_vec();
        l.b.set(&det(&dims, 300 + i as u64, 0.05)).unwrap();
    }
    let vars: Vec<_> = p
        .groups
        .iter()
        .flat_map(|g| g.params.iter().map(|(k, v)| (k.clone(), v.clone())))
        .collect();
    let b = batch(&cfg, 2);
    let mut rng = <rand::rngs::StdRng as rand::SeedableRng>::seed_from_u64(3);

    let plain_model = p.model(&cfg, DType::F32, &d).unwrap();
    let plain_loss = flow_matching_loss(&plain_model, &b, &mut rng).unwrap();
    let plain = plain_loss.backward().unwrap();

    let mut re_model = p.model(&cfg, DType::F32, &d).unwrap();
    let remat = Recomputation {
        vars: vars.iter().map(|(_, v)| v.clone()).collect(),
        ..Default::default()
    };
    re_model.recompute = Some(remat.clone());
    let re_loss = flow_matching_loss(&re_model, &b, &mut rng).unwrap();
    assert_eq!(
        plain_loss.to_scalar::<f32>().unwrap(),
        re_loss.to_scalar::<f32>().unwrap()
    );
    let mut re = re_loss.backward().unwrap();
    // The backbone's parameter gradients came through the recomputation, not the graph.
    let backbone_var = &p.adapters[EXPERT_Q].a;
    assert!(re.get(backbone_var.as_tensor()).is_none());
    assert!(remat.sink.len() > 20, "{}", remat.sink.len());
    remat.sink.drain_into(&mut re).unwrap();
    assert!(re.get(backbone_var.as_tensor()).is_some());

    let mut worst = 0f32;
    let mut compared = 0;
    for (k, v) in &vars {
        match (plain.get(v.as_tensor()), re.get(v.as_tensor())) {
            (Some(a), Some(g)) => {
                let scale = a.abs().unwrap().flatten_all().unwrap().max(0).unwrap();
                let scale = scale.to_scalar::<f32>().unwrap().max(1e-12);
                worst = worst.max(max_abs(a, g) / scale);
                compared += 1;
            }
            (None, None) => {}
            // The last Gemma layer's prefix output is unused: the recomputed block returns it
            // with a zero incoming gradient, so its weights may get explicit zeros.
            (a, g) => {
                let t = a.or(g).unwrap();
                assert!(
                    values(t).iter().all(|&x| x == 0.0),
                    "{k}: only one graph has a non-zero gradient"
                );
            }
        }
    }
    println!("recomputed vs plain: {compared} gradients, worst max-relative error {worst:e}");
    assert!(compared > 50, "{compared}");
    assert!(worst <= 1e-6, "{worst}");
}

/// Fixed batches in a cycle; the position is the number handed out.
struct Cycle {
    batches: Vec<Batch>,
    pos: u64,
}

impl BatchSource for Cycle {
    fn next_batch(&mut self) -> atvla::Result<Batch> {
        let b = self.batches[self.pos as usize % self.batches.len()].clone();
        self.pos += 1;
        Ok(b)
    }
    fn position(&self) -> u64 {
        self.pos
    }
    fn seek(&mut self, position: u64) -> atvla::Result<()> {
        self.pos = position;
        Ok(())
    }
}

#[test]
fn accumulated_recomputed_steps_and_the_non_finite_guard() {
    let cfg = Pi0Config::tiny().with_registers(2);
    let d = Device::Cpu;
    let good = batch(&cfg, 2);
    let mut bad = good.clone();
    let h = cfg.action_horizon;
    bad.actions = (bad.actions.clone() * f64::NAN).unwrap();

    // Two micro-batches of one row each give the gradient of the two-row batch.
    let row = |i: usize| {
        let mut b = good.clone();
        b.images = b.images.narrow(0, i, 1).unwrap();
        b.image_masks = vec![b.image_masks[i].clone()];
        b.lang_tokens = vec![b.lang_tokens[i].clone()];
        b.lang_masks = vec![b.lang_masks[i].clone()];
        b.state = b.state.narrow(0, i, 1).unwrap();
        b.actions = b.actions.narrow(0, i, 1).unwrap();
        b.action_is_pad = vec![vec![false; h]];
        b.noise = b.noise.as_ref().map(|n| n.narrow(0, i, 1).unwrap());
        b.time = b.time.as_ref().map(|t| vec![t[i]]);
        b
    };
    let run = |batches: Vec<Batch>, accumulation: usize, recompute: bool| {
        let base = random_params(&cfg, 21, &d).unwrap();
        let p = TrainableParams::new(base, &cfg, &spec(), 0.01, 2).unwrap();
        let mut opt = AdamW::new(AdamWConfig::lerobot_pi0(), p.groups.clone()).unwrap();
        let mut src = Cycle { batches, pos: 0 };
        let opts = StepOptions {
            accumulation,
            recompute,
            ..Default::default()
        };
        let mut rng = <rand::rngs::StdRng as rand::SeedableRng>::seed_from_u64(4);
        let sched = Schedule::Constant { lr: 1e-3 };
        let r = train_step(
            &p,
            &cfg,
            &mut opt,
            &sched,
            &mut src,
            &SingleProcess,
            &opts,
            &mut rng,
        )
        .unwrap();
        let head = values(&p.tensors["action_out_proj.weight"]);
        (r, head)
    };
    let (whole, w_whole) = run(vec![good.clone()], 1, false);
    let (acc, w_acc) = run(vec![row(0), row(1)], 2, true);
    assert_eq!(acc.positions, vec![0, 1]);
    assert_eq!(whole.step, 1);
    assert!(
        (whole.loss - acc.loss).abs() <= 1e-6 * whole.loss,
        "{whole:?} vs {acc:?}"
    );
    assert!((whole.grad_norm - acc.grad_norm).abs() <= 1e-5 * whole.grad_norm);
    let dw = w_whole
        .iter()
        .zip(&w_acc)
        .map(|(a, b)| (a - b).abs())
        .fold(0f32, f32::max);
    assert!(dw < 1e-6, "{dw}");

    // A NaN batch stops the step, naming the step and the batch's data position.
    let base = random_params(&cfg, 21, &d).unwrap();
    let p = TrainableParams::new(base, &cfg, &spec(), 0.01, 2).unwrap();
    let before = values(&p.tensors["action_out_proj.weight"]);
    let mut opt = AdamW::new(AdamWConfig::lerobot_pi0(), p.groups.clone()).unwrap();
    let mut src = Cycle {
        batches: vec![good, bad],
        pos: 0,
    };
    let mut rng = <rand::rngs::StdRng as rand::SeedableRng>::seed_from_u64(4);
    let sched = Schedule::Constant { lr: 1e-3 };
    let opts = StepOptions::default();
    train_step(
        &p,
        &cfg,
        &mut opt,
        &sched,
        &mut src,
        &SingleProcess,
        &opts,
        &mut rng,
    )
    .unwrap();
    let after_one = values(&p.tensors["action_out_proj.weight"]);
    assert_ne!(after_one, before);
    let e = train_step(
        &p,
        &cfg,
        &mut opt,
        &sched,
        &mut src,
        &SingleProcess,
        &opts,
        &mut rng,
    )
    .expect_err("NaN batch must stop the step")
    .to_string();
    assert!(e.contains("step 2") && e.contains("data position 1"), "{e}");
    assert_eq!(values(&p.tensors["action_out_proj.weight"]), after_one);
}

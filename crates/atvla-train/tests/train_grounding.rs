//! AtVLA's training objective on the tiny model: `L_ag`'s `A_p` is the inference rollout's
//! saliency (same layers, heads, rows and patches), the crop segment and `L_ag` reach the
//! parameters they should, and a batch whose crops are all dropped is the base-only loss.

// The model crate's test helpers (deterministic tensors), shared rather than copied.
#[path = "../../atvla/tests/common/mod.rs"]
mod common;

use atvla::model::pi0::Pi0Model;
use atvla::model::{Kernels, PrefillOptions, PrefixInputs, VelocityOptions};
use atvla::objective::grounding::{rollout_mean_rows, RegionTarget};
use atvla::objective::{training_loss, Batch, CropBatch, Objectives};
use atvla::policy::rollout::{action_rows, layer_matrix, rollout_rows, saliency, TokenLayout};
use atvla::Pi0Config;
use atvla_train::{LoraSpec, TrainableParams, TrainableSpec};
use candle_core::{DType, Device, Tensor};
use common::det;

fn tiny() -> Pi0Config {
    Pi0Config::preset("tiny-atvla").unwrap()
}

fn inputs(cfg: &Pi0Config, b: usize) -> PrefixInputs {
    let s = cfg.vision.image_size;
    let l = cfg.max_token_len;
    PrefixInputs {
        images: vec![det(&[b, 3, s, s], 1, 1.0), det(&[b, 3, s, s], 2, 1.0)],
        image_masks: vec![vec![true, true]; b],
        lang_tokens: (0..b)
            .map(|bi| (0..l).map(|i| ((i * 3 + bi + 2) % 300) as u32).collect())
            .collect(),
        lang_masks: (0..b)
            .map(|bi| (0..l).map(|i| i < l - 1 - bi).collect())
            .collect(),
    }
}

/// The training forward's rollout saliency equals the one the policy localises with, computed
/// from the KV-cached inference passes (prefix pass + one denoising step at the same `t`).
#[test]
fn training_rollout_saliency_is_the_inference_saliency() {
    let cfg = tiny();
    let (m, _) = Pi0Model::random(&cfg, 3, DType::F32, &Device::Cpu).unwrap();
    let inp = inputs(&cfg, 1);
    let (h, a) = (cfg.action_horizon, cfg.max_action_dim);
    let state = det(&[1, cfg.max_state_dim], 4, 1.0);
    let actions = det(&[1, h, a], 5, 1.0);
    let noise = det(&[1, h, a], 6, 1.0);
    let t = 0.6f32;
    let x_t = ((&noise * t as f64).unwrap() + (&actions * (1.0 - t as f64)).unwrap()).unwrap();
    let near = 3;

    let prefix = m.embed_prefix_with(&inp, Kernels::Differentiable).unwrap();
    let p = prefix.embs.dim(1).unwrap();
    let probs = m
        .training_pass(&prefix, &state, &actions, &noise, &[t], true)
        .unwrap()
        .probs
        .unwrap();
    let rows = action_rows(p, 1, near);
    let train = rollout_mean_rows(&probs, rows.clone()).unwrap();

    // Inference: prefill with attention, one velocity call at t with attention.
    let cache = m
        .prefill(
            &m.embed_prefix(&inp).unwrap(),
            PrefillOptions {
                probs: true,
                hidden: false,
            },
        )
        .unwrap();
    let (_, step) = m
        .velocity(
            &cache,
            &state,
            &x_t,
            t,
            VelocityOptions {
                groups: 1,
                probs: true,
            },
        )
        .unwrap();
    let step = step.unwrap();
    let sx = 1 + h;
    let layout = TokenLayout::new(1, p, sx);
    let mut valid = cache.valid[0].clone();
    valid.extend(std::iter::repeat_n(true, sx));
    let host = |t: &Tensor| t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    let prefix_probs = cache.probs.as_ref().unwrap();
    let layers: Vec<_> = prefix_probs
        .iter()
        .zip(&step)
        .map(|(pp, st)| layer_matrix(&layout, &host(pp), &[&host(st)], &valid).unwrap())
        .collect();
    let rows_v: Vec<usize> = rows.collect();
    let rr = rollout_rows(&layers, &rows_v).unwrap();
    let cams: Vec<_> = (0..2)
        .map(|c| cache.layout.patch_range(c).unwrap())
        .collect();
    let maps = saliency(&rr, &rows_v, &cams, cfg.vision.grid()).unwrap();
    let train = train.to_vec2::<f32>().unwrap();
    let mut worst = 0f32;
    for (c, map) in cams.iter().zip(&maps) {
        for (k, col) in c.clone().enumerate() {
            worst = worst.max((train[0][col] - map.values[k]).abs());
        }
    }
    // Fused inference kernels against the differentiable ones, f32: a few ulps of each entry.
    assert!(worst < 1e-6, "training vs inference saliency: {worst}");
    let mass: f32 = maps[0].values.iter().sum();
    assert!(
        mass > 1e-3,
        "the saliency carries mass ({mass}): the test can fail"
    );
}

fn batch(cfg: &Pi0Config, b: usize) -> Batch {
    let s = cfg.vision.image_size;
    let (h, a) = (cfg.action_horizon, cfg.max_action_dim);
    let inp = inputs(cfg, b);
    Batch {
        images: Tensor::stack(&inp.images, 1).unwrap(),
        image_masks: inp.image_masks,
        lang_tokens: inp.lang_tokens,
        lang_masks: inp.lang_masks,
        state: det(&[b, cfg.max_state_dim], 12, 1.0),
        actions: det(&[b, h, a], 13, 1.0),
        action_is_pad: vec![vec![false; h]; b],
        action_dim: 7,
        noise: Some(det(&[b, h, a], 14, 1.0)),
        time: Some((0..b).map(|i| 0.3 + 0.4 * i as f32).collect()),
        crop: Some(CropBatch {
            images: det(&[b, 3, s, s], 15, 1.0),
            boxes: (0..b)
                .map(|i| [0.1, 0.2 + 0.1 * i as f32, 0.5, 0.7])
                .collect(),
            present: vec![true; b],
            camera: 0,
            // A detail in one patch of the crop on every row but each third.
            detail: (0..b)
                .map(|i| {
                    let g = cfg.vision.grid();
                    (i % 3 != 1).then(|| (0..g * g).map(|p| p == (i * 5 + 3) % (g * g)).collect())
                })
                .collect(),
        }),
        grounding: (0..b)
            .map(|i| {
                let g = cfg.vision.grid();
                Some(RegionTarget {
                    camera: i % 2,
                    inside: (0..g * g).map(|p| p % g < g / 2 && p / g < g / 2).collect(),
                    box_normalized: [0.0, 0.0, 0.5, 0.5],
                })
            })
            .collect(),
    }
}

/// Non-zero LoRA `B` factors (PEFT starts them at 0), so that every factor gets a gradient.
fn nonzero_lora_b(tp: &TrainableParams, seed: u64) {
    for (i, l) in tp.adapters.values().enumerate() {
        let dims = l.b.as_tensor().dims().to_vec();
        l.b.set(&det(&dims, seed + i as u64, 0.05)).unwrap();
    }
}

fn scalar(t: &Tensor) -> f64 {
    t.to_dtype(DType::F64).unwrap().to_scalar::<f64>().unwrap()
}

/// `‖∂ℓ/∂θ‖²` over the vars of the parameter groups named `name` (0 when none reached them).
fn grad_sq_norm(tp: &TrainableParams, store: &candle_core::backprop::GradStore, name: &str) -> f64 {
    tp.groups
        .iter()
        .filter(|g| g.name == name)
        .flat_map(|g| g.params.iter())
        .filter_map(|(_, v)| store.get(v.as_tensor()))
        .map(|g| scalar(&g.sqr().unwrap().sum_all().unwrap()))
        .sum()
}

/// Rank-2 LoRA in every tower.
fn lora2() -> Option<LoraSpec> {
    Some(LoraSpec {
        rank: 2,
        alpha: 2.0,
        ..Default::default()
    })
}

#[test]
fn crops_and_grounding_reach_the_parameters_they_train() {
    let cfg = tiny();
    let params = atvla::model::checkpoint::random_params(&cfg, 8, &Device::Cpu).unwrap();
    let spec = TrainableSpec {
        registers: true,
        projector: true,
        crop_pos_mlp: true,
        lora: lora2(),
        ..Default::default()
    };
    let tp = TrainableParams::new(params, &cfg, &spec, 0.0, 1).unwrap();
    // ‖∂ℓ/∂θ‖ over the vars of one parameter group (0 when none reached it).
    let group_norm = |store: &candle_core::backprop::GradStore, name: &str| -> f64 {
        let group = tp.groups.iter().find(|g| g.name == name).unwrap();
        group
            .params
            .iter()
            .filter_map(|(_, v)| store.get(v.as_tensor()))
            .map(|g| scalar(&g.sqr().unwrap().sum_all().unwrap()))
            .sum::<f64>()
            .sqrt()
    };
    let m = tp.model(&cfg, DType::F32, &Device::Cpu).unwrap();
    let mut rng = <rand::rngs::StdRng as rand::SeedableRng>::seed_from_u64(0);
    let b = batch(&cfg, 2);
    let obj = Objectives {
        lambda_ag: 1.0,
        lambda_cp: 0.0,
        lambda_ag_crop: 0.0,
        near_term: 3,
    };
    let terms = training_loss(&m, &b, &obj, &mut rng).unwrap();
    let ag = terms.ag.clone().expect("the batch has grounding targets");
    let (total, pi0, ag_v) = (scalar(&terms.total), scalar(&terms.pi0), scalar(&ag));
    assert!((total - (pi0 + ag_v)).abs() < 1e-6 * total.abs().max(1.0));
    assert!(ag_v > 0.0 && ag_v.is_finite());

    // L_ag alone reaches the registers and the projector (through the rollout's prefix rows)…
    let store = ag.backward().unwrap();
    for group in ["registers", "projector"] {
        let norm = group_norm(&store, group);
        assert!(norm > 0.0, "L_ag gives {group} no gradient");
    }

    // …and the total reaches the crop-position MLP through the crop segment.
    let store = terms.total.backward().unwrap();
    assert!(group_norm(&store, "crop_pos_mlp") > 0.0);

    // λ_ag = 0: the π0 term alone, equal to the π0 term above.
    let mut rng = <rand::rngs::StdRng as rand::SeedableRng>::seed_from_u64(0);
    let plain = training_loss(&m, &b, &Objectives::pi0(), &mut rng).unwrap();
    assert!(plain.ag.is_none());
    assert_eq!(scalar(&plain.total), pi0);
}

#[test]
fn a_batch_with_every_crop_dropped_is_the_base_only_loss() {
    let cfg = tiny();
    let (m, _) = Pi0Model::random(&cfg, 9, DType::F32, &Device::Cpu).unwrap();
    let mut rng = <rand::rngs::StdRng as rand::SeedableRng>::seed_from_u64(0);
    let mut with = batch(&cfg, 2);
    let mut without = with.clone();
    without.crop = None;
    let base = scalar(
        &training_loss(&m, &without, &Objectives::pi0(), &mut rng)
            .unwrap()
            .total,
    );
    let kept = scalar(
        &training_loss(&m, &with, &Objectives::pi0(), &mut rng)
            .unwrap()
            .total,
    );
    assert!((kept - base).abs() > 1e-6, "the crop changes the loss");
    if let Some(c) = with.crop.as_mut() {
        c.present = vec![false, false];
        c.detail = vec![None, None];
    }
    let dropped = scalar(
        &training_loss(&m, &with, &Objectives::pi0(), &mut rng)
            .unwrap()
            .total,
    );
    assert_eq!(dropped, base);
}

/// The crop-grounding term: eq. ag-loss over the crop segment toward each row's detail, added
/// with its weight, reaching the crop path's parameters; rows without a detail (or whose crop
/// was dropped) carry none, and without any the term is absent.
#[test]
fn crop_grounding_trains_the_crop_path_toward_the_detail() {
    let cfg = tiny();
    let params = atvla::model::checkpoint::random_params(&cfg, 12, &Device::Cpu).unwrap();
    let spec = TrainableSpec {
        projector: true,
        crop_pos_mlp: true,
        lora: lora2(),
        ..Default::default()
    };
    let tp = TrainableParams::new(params, &cfg, &spec, 0.0, 1).unwrap();
    nonzero_lora_b(&tp, 900);
    let m = tp.model(&cfg, DType::F32, &Device::Cpu).unwrap();
    let obj = Objectives {
        lambda_ag: 0.0,
        lambda_cp: 0.0,
        lambda_ag_crop: 0.25,
        near_term: 3,
    };
    let b = batch(&cfg, 3);
    let mut rng = <rand::rngs::StdRng as rand::SeedableRng>::seed_from_u64(0);
    let terms = training_loss(&m, &b, &obj, &mut rng).unwrap();
    let ag_c = terms.ag_crop.clone().expect("rows 0 and 2 have a detail");
    assert!(terms.ag.is_none());
    let (total, pi0, v) = (scalar(&terms.total), scalar(&terms.pi0), scalar(&ag_c));
    assert!((total - (pi0 + 0.25 * v)).abs() < 1e-6 * total.abs().max(1.0));
    assert!(v > 0.0 && v.is_finite());
    let store = ag_c.backward().unwrap();
    for name in ["projector", "crop_pos_mlp", "lora"] {
        let g = grad_sq_norm(&tp, &store, name);
        assert!(g > 0.0, "the crop term gives {name} no gradient");
    }
    // Only row 1 (no detail) kept: no term. Row 0 alone, its crop dropped: no term either.
    let mut rng = <rand::rngs::StdRng as rand::SeedableRng>::seed_from_u64(0);
    let one = b.rows(1, 1).unwrap();
    assert!(training_loss(&m, &one, &obj, &mut rng)
        .unwrap()
        .ag_crop
        .is_none());
    let mut first = b.rows(0, 1).unwrap();
    if let Some(c) = first.crop.as_mut() {
        c.present = vec![false];
        c.detail = vec![None];
    }
    assert!(training_loss(&m, &first, &obj, &mut rng)
        .unwrap()
        .ag_crop
        .is_none());
}

#[test]
fn box_head_reads_the_base_prefix_and_l_cp_trains_it() {
    let mut cfg = tiny();
    cfg.box_head_hidden = Some(16);
    let params = atvla::model::checkpoint::random_params(&cfg, 10, &Device::Cpu).unwrap();
    let spec = TrainableSpec {
        box_head: true,
        lora: Some(LoraSpec {
            rank: 2,
            alpha: 2.0,
            siglip: false,
            gemma: true,
            expert: false,
        }),
        ..Default::default()
    };
    let tp = TrainableParams::new(params, &cfg, &spec, 0.0, 1).unwrap();
    let m = tp.model(&cfg, DType::F32, &Device::Cpu).unwrap();
    let b = batch(&cfg, 2);
    let obj = Objectives {
        lambda_ag: 0.0,
        lambda_cp: 0.1,
        lambda_ag_crop: 0.0,
        near_term: 3,
    };
    let mut rng = <rand::rngs::StdRng as rand::SeedableRng>::seed_from_u64(0);
    let terms = training_loss(&m, &b, &obj, &mut rng).unwrap();
    let cp = terms.cp.clone().expect("the batch has boxes");
    let (total, pi0, cp_v) = (scalar(&terms.total), scalar(&terms.pi0), scalar(&cp));
    assert!((total - (pi0 + 0.1 * cp_v)).abs() < 1e-6 * total.abs().max(1.0));
    let store = cp.backward().unwrap();
    for name in ["box_head", "lora"] {
        let g = grad_sq_norm(&tp, &store, name);
        assert!(g > 0.0, "L_cp gives {name} no gradient");
    }

    // The base prefix never attends to the crop: b̂ is the same with and without it.
    let inp = b.prefix_inputs().unwrap();
    let (h, a) = (cfg.action_horizon, cfg.max_action_dim);
    let noise = det(&[2, h, a], 20, 1.0);
    let box_of = |with_crop: bool| {
        let mut prefix = m.embed_prefix_with(&inp, Kernels::Differentiable).unwrap();
        if with_crop {
            let c = b.crop.as_ref().unwrap();
            let toks = m
                .embed_crops_with(&c.images, &c.boxes, Kernels::Differentiable)
                .unwrap();
            prefix = prefix.with_crop_segment(&toks, &c.present, 0).unwrap();
        }
        let pass = m
            .training_pass(&prefix, &b.state, &b.actions, &noise, &[0.4, 0.4], false)
            .unwrap();
        m.predict_box(&prefix, &pass.prefix_hidden.unwrap())
            .unwrap()
            .to_vec2::<f32>()
            .unwrap()
    };
    let (plain, cropped) = (box_of(false), box_of(true));
    for (p, c) in plain.iter().flatten().zip(cropped.iter().flatten()) {
        assert!((p - c).abs() < 1e-6, "{plain:?} vs {cropped:?}");
    }
    assert!(
        plain.iter().all(|r| r[0] < r[2] && r[1] < r[3]),
        "proper boxes: {plain:?}"
    );
}

/// With the joint layers recomputed, `L_ag`'s attention leaves each recomputed layer beside its
/// outputs: the loss and every gradient equal the plain graph's.
#[test]
fn grounding_under_recomputation_gives_the_plain_graphs_gradients() {
    let cfg = tiny();
    let params = atvla::model::checkpoint::random_params(&cfg, 21, &Device::Cpu).unwrap();
    let spec = TrainableSpec {
        registers: true,
        projector: true,
        lora: lora2(),
        ..Default::default()
    };
    let tp = TrainableParams::new(params, &cfg, &spec, 0.0, 1).unwrap();
    nonzero_lora_b(&tp, 500);
    let vars: Vec<_> = tp
        .groups
        .iter()
        .flat_map(|g| g.params.iter().map(|(_, v)| v.clone()))
        .collect();
    let mut b = batch(&cfg, 2);
    b.crop = None;
    let obj = Objectives {
        lambda_ag: 1.0,
        lambda_cp: 0.0,
        lambda_ag_crop: 0.0,
        near_term: 3,
    };
    let mut rng = <rand::rngs::StdRng as rand::SeedableRng>::seed_from_u64(0);
    let plain_m = tp.model(&cfg, DType::F32, &Device::Cpu).unwrap();
    let plain = training_loss(&plain_m, &b, &obj, &mut rng).unwrap();
    let plain_g = plain.ag.clone().unwrap().backward().unwrap();

    let mut re_m = tp.model(&cfg, DType::F32, &Device::Cpu).unwrap();
    let remat = atvla::nn::remat::Recomputation {
        vars: vars.clone(),
        ..Default::default()
    };
    re_m.recompute = Some(remat.clone());
    let re = training_loss(&re_m, &b, &obj, &mut rng).unwrap();
    assert_eq!(scalar(&plain.total), scalar(&re.total));
    assert_eq!(
        scalar(plain.ag.as_ref().unwrap()),
        scalar(re.ag.as_ref().unwrap())
    );
    let mut re_g = re.ag.unwrap().backward().unwrap();
    remat.sink.drain_into(&mut re_g).unwrap();
    let mut reached = 0;
    let zero_like = |v: &candle_core::Var| v.as_tensor().zeros_like().unwrap();
    for v in &vars {
        // A parameter that cannot reach the attention (the last layer's MLP) has no gradient in
        // the plain graph and a zero one from the recomputation.
        let a = plain_g
            .get(v.as_tensor())
            .cloned()
            .unwrap_or_else(|| zero_like(v));
        let r = re_g
            .get(v.as_tensor())
            .cloned()
            .unwrap_or_else(|| zero_like(v));
        let max = |t: &Tensor| scalar(&t.abs().unwrap().flatten_all().unwrap().max(0).unwrap());
        let d = max(&(&a - &r).unwrap());
        let scale = max(&a);
        assert!(
            d <= 1e-5 * scale.max(1e-9),
            "gradient differs by {d} (scale {scale})"
        );
        if scale > 0.0 {
            reached += 1;
        }
    }
    assert!(reached > 20, "{reached} gradients compared");
}

/// One batch from a fixed list, as a data source.
struct Fixed(Batch, u64);

impl atvla::objective::BatchSource for Fixed {
    fn next_batch(&mut self) -> atvla::Result<Batch> {
        self.1 += 1;
        Ok(self.0.clone())
    }
    fn position(&self) -> u64 {
        self.1
    }
    fn seek(&mut self, position: u64) -> atvla::Result<()> {
        self.1 = position;
        Ok(())
    }
}

/// A step over row shards (computed at once) is the unsharded step: the same losses, gradient
/// norm and update, on a batch where the shards hold different numbers of targets and crops —
/// one shard with neither, so that its `L_ag` and `L_cp` are absent and its crop segment is
/// skipped — and with the noise and time drawn by the step (not given by the batch).
#[test]
fn row_shards_give_the_unsharded_step() {
    use atvla_train::{train_step, AdamW, AdamWConfig, Schedule, SingleProcess, StepOptions};
    let mut cfg = tiny();
    cfg.box_head_hidden = Some(16);
    let mut b = batch(&cfg, 5);
    b.noise = None;
    b.time = None;
    for i in [2, 4] {
        b.grounding[i] = None;
    }
    if let Some(c) = b.crop.as_mut() {
        c.present = vec![true, false, true, true, false];
        // Details on rows 0 and 3 only: shards with one, and with none.
        for (i, d) in c.detail.iter_mut().enumerate() {
            if i != 0 && i != 3 {
                *d = None;
            } else if d.is_none() {
                let g = cfg.vision.grid();
                *d = Some((0..g * g).map(|p| p == 1).collect());
            }
        }
    }
    let obj = Objectives {
        lambda_ag: 0.7,
        lambda_cp: 0.3,
        lambda_ag_crop: 0.5,
        near_term: 3,
    };
    let run = |shards: usize| {
        let params = atvla::model::checkpoint::random_params(&cfg, 30, &Device::Cpu).unwrap();
        let spec = TrainableSpec {
            registers: true,
            projector: true,
            crop_pos_mlp: true,
            box_head: true,
            action_head: true,
            lora: lora2(),
            ..Default::default()
        };
        let tp = TrainableParams::new(params, &cfg, &spec, 0.0, 1).unwrap();
        nonzero_lora_b(&tp, 700);
        // AdamW's first update is lr·g/(|g| + eps): with eps ≫ |g| it is g·lr/eps, so the
        // update shows the gradient itself, not only its sign.
        let adam = AdamWConfig {
            eps: 1e6,
            max_grad_norm: None,
            ..AdamWConfig::lerobot_pi0()
        };
        let mut opt = AdamW::new(adam, tp.groups.clone()).unwrap();
        let before: Vec<Vec<f32>> = opt
            .groups
            .iter()
            .flat_map(|g| g.params.iter())
            .map(|(_, v)| v.as_tensor().flatten_all().unwrap().to_vec1().unwrap())
            .collect();
        let opts = StepOptions {
            objectives: obj,
            shards,
            ..Default::default()
        };
        let mut rng = <rand::rngs::StdRng as rand::SeedableRng>::seed_from_u64(9);
        let r = train_step(
            &tp,
            &cfg,
            &mut opt,
            &Schedule::Constant { lr: 1e6 },
            &mut Fixed(b.clone(), 0),
            &SingleProcess,
            &opts,
            &mut rng,
        )
        .unwrap();
        let delta: Vec<Vec<f64>> = opt
            .groups
            .iter()
            .flat_map(|g| g.params.iter())
            .zip(&before)
            .map(|((_, v), b0)| {
                let now: Vec<f32> = v.as_tensor().flatten_all().unwrap().to_vec1().unwrap();
                now.iter()
                    .zip(b0)
                    .map(|(a, b)| *a as f64 - *b as f64)
                    .collect()
            })
            .collect();
        (r, delta)
    };
    let (whole, d_whole) = run(1);
    assert!(whole.ag_loss.is_some() && whole.cp_loss.is_some() && whole.ag_crop_loss.is_some());
    let scale = d_whole.iter().flatten().fold(0f64, |m, x| m.max(x.abs()));
    assert!(scale > 1e-3, "the update carries the gradient ({scale})");
    for shards in [2, 3, 5] {
        let (r, d) = run(shards);
        let close = |a: f64, b: f64| (a - b).abs() <= 1e-5 * a.abs().max(1e-3);
        assert!(close(whole.loss, r.loss), "{shards}: {whole:?} vs {r:?}");
        assert!(
            close(whole.ag_loss.unwrap(), r.ag_loss.unwrap()),
            "{shards}"
        );
        assert!(
            close(whole.cp_loss.unwrap(), r.cp_loss.unwrap()),
            "{shards}"
        );
        assert!(
            close(whole.ag_crop_loss.unwrap(), r.ag_crop_loss.unwrap()),
            "{shards}"
        );
        assert!(close(whole.grad_norm, r.grad_norm), "{shards}");
        let worst = d_whole
            .iter()
            .flatten()
            .zip(d.iter().flatten())
            .fold(0f64, |m, (a, b)| m.max((a - b).abs()));
        assert!(
            worst <= 1e-4 * scale,
            "{shards} shards: update differs by {worst} (scale {scale})"
        );
    }
}

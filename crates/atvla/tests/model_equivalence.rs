//! Equivalences the inference path relies on, on a tiny random π0 (f32, CPU):
//! the cached prefix + per-step suffix equals one uncached joint forward; K samples batched over
//! one cache equal K sequential samples; a crop segment prefilled onto the cache equals one
//! uncached forward over the extended prefix; dropping all-masked views changes nothing valid.

use atvla::model::Pi0Model;
use atvla::model::{Kernels, PrefillOptions, Prefix, PrefixInputs, SampleOptions};
use atvla::Pi0Config;
use candle_core::{DType, Device, Tensor, Var};

mod common;
use common::{det, max_abs};

fn inputs(cfg: &Pi0Config, b: usize, views: usize, seed: u64) -> PrefixInputs {
    let s = cfg.vision.image_size;
    let l = cfg.max_token_len;
    PrefixInputs {
        images: (0..views)
            .map(|v| det(&[b, 3, s, s], seed + v as u64, 1.0))
            .collect(),
        image_masks: (0..b)
            .map(|bi| (0..views).map(|v| !(bi == 1 && v == 1)).collect())
            .collect(),
        lang_tokens: (0..b)
            .map(|bi| {
                (0..l)
                    .map(|i| ((i * 7 + bi * 3 + 1) % 500) as u32)
                    .collect()
            })
            .collect(),
        lang_masks: (0..b)
            .map(|bi| (0..l).map(|i| i < l - 2 * bi).collect())
            .collect(),
    }
}

fn model(registers: usize) -> (Pi0Model, Pi0Config) {
    let cfg = Pi0Config::tiny().with_registers(registers);
    let (m, _) = Pi0Model::random(&cfg, 7, DType::F32, &Device::Cpu).unwrap();
    (m, cfg)
}

#[test]
fn cached_velocity_equals_uncached_joint_forward() {
    for registers in [0, 4] {
        let (m, cfg) = model(registers);
        let inp = inputs(&cfg, 2, 2, 1);
        let prefix = m.embed_prefix(&inp).unwrap();
        let cache = m.prefill(&prefix, PrefillOptions::default()).unwrap();
        let state = det(&[2, cfg.max_state_dim], 3, 1.0);
        let x_t = det(&[2, cfg.action_horizon, cfg.max_action_dim], 4, 1.0);
        let (v_cached, _) = m
            .velocity(
                &cache,
                &state,
                &x_t,
                0.7,
                atvla::model::VelocityOptions::default(),
            )
            .unwrap();
        let v_joint = m
            .joint_velocity(&prefix, &state, &x_t, &[0.7, 0.7])
            .unwrap();
        let d = max_abs(&v_cached, &v_joint);
        assert!(d < 1e-5, "registers {registers}: {d}");
    }
}

#[test]
fn batched_k_samples_equal_sequential_samples() {
    let (m, cfg) = model(4);
    let k = 4;
    let inp = inputs(&cfg, 2, 2, 10);
    let prefix = m.embed_prefix(&inp).unwrap();
    let cache = m.prefill(&prefix, PrefillOptions::default()).unwrap();
    let state = det(&[2, cfg.max_state_dim], 11, 1.0);
    let (h, a) = (cfg.action_horizon, cfg.max_action_dim);
    let noise = det(&[2 * k, h, a], 12, 1.0);
    let batched = m
        .sample(&cache, &state, &noise, k, &SampleOptions::default())
        .unwrap()
        .actions;
    for b in 0..2 {
        let single_inp = PrefixInputs {
            images: inp
                .images
                .iter()
                .map(|t| t.narrow(0, b, 1).unwrap())
                .collect(),
            image_masks: vec![inp.image_masks[b].clone()],
            lang_tokens: vec![inp.lang_tokens[b].clone()],
            lang_masks: vec![inp.lang_masks[b].clone()],
        };
        let p1 = m.embed_prefix(&single_inp).unwrap();
        let c1 = m.prefill(&p1, PrefillOptions::default()).unwrap();
        for g in 0..k {
            let row = b * k + g;
            let n1 = noise.narrow(0, row, 1).unwrap();
            let s1 = state.narrow(0, b, 1).unwrap();
            let one = m
                .sample(&c1, &s1, &n1, 1, &SampleOptions::default())
                .unwrap()
                .actions;
            let d = max_abs(&one, &batched.narrow(0, row, 1).unwrap());
            assert!(d < 1e-5, "batch {b} sample {g}: {d}");
        }
    }
}

#[test]
fn crop_prefill_on_cache_equals_uncached_extended_prefix() {
    let (m, cfg) = model(4);
    let inp = inputs(&cfg, 2, 2, 20);
    let prefix = m.embed_prefix(&inp).unwrap();
    let cache = m.prefill(&prefix, PrefillOptions::default()).unwrap();
    let nc = 16;
    let crop = det(&[2, nc, cfg.llm.width], 21, 1.0);
    let crop_valid = vec![vec![true; nc], vec![true; nc]];
    let ext = m.extend_cache(&cache, &crop, &crop_valid, 0).unwrap();
    let state = det(&[2, cfg.max_state_dim], 22, 1.0);
    let noise = det(&[2, cfg.action_horizon, cfg.max_action_dim], 23, 1.0);
    let cached = m
        .sample(&ext, &state, &noise, 1, &SampleOptions::default())
        .unwrap()
        .actions;
    // Uncached reference: the training-side `C_t^+` (the crop block after the base prefix with
    // ar = [1, 0, …]: the crop sees the base prefix and itself, the base prefix never sees it).
    let joint = m
        .embed_prefix(&inp)
        .unwrap()
        .with_crop_segment(&crop, &[true, true], 0)
        .unwrap();
    assert_eq!(
        joint.layout.crops,
        vec![(0, prefix.embs.dim(1).unwrap(), nc)]
    );
    let dt = -1.0 / cfg.num_steps as f64;
    let mut x = noise.clone();
    for step in 0..cfg.num_steps {
        let t = (1.0 + step as f64 * dt) as f32;
        let v = m.joint_velocity(&joint, &state, &x, &[t, t]).unwrap();
        x = (x + (v * dt).unwrap()).unwrap();
    }
    let d = max_abs(&cached, &x);
    assert!(d < 1e-5, "{d}");
    // And the crop actually changes the actions (the test can fail).
    let base = m
        .sample(&cache, &state, &noise, 1, &SampleOptions::default())
        .unwrap()
        .actions;
    assert!(max_abs(&base, &cached) > 1e-4);
}

#[test]
fn dropping_all_masked_views_keeps_valid_outputs() {
    let (m, cfg) = model(4);
    let mut inp = inputs(&cfg, 2, 3, 30);
    for row in inp.image_masks.iter_mut() {
        row[2] = false;
    }
    let prefix = m.embed_prefix(&inp).unwrap();
    assert_eq!(
        prefix.layout.views.len(),
        2,
        "camera 2 is masked everywhere and left out"
    );
    let state = det(&[2, cfg.max_state_dim], 31, 1.0);
    let x_t = det(&[2, cfg.action_horizon, cfg.max_action_dim], 32, 1.0);
    let v_dropped = m
        .joint_velocity(&prefix, &state, &x_t, &[0.4, 0.4])
        .unwrap();
    // Keep the camera in the sequence with all its tokens invalid.
    let mut with_cam = inp.clone();
    for row in with_cam.image_masks.iter_mut() {
        row[2] = true;
    }
    let mut kept = m.embed_prefix(&with_cam).unwrap();
    let range = kept.layout.views[2].1..kept.layout.views[2].1 + cfg.vision.tokens_per_view();
    for v in kept.valid.iter_mut() {
        for i in range.clone() {
            v[i] = false;
        }
    }
    let v_kept = m.joint_velocity(&kept, &state, &x_t, &[0.4, 0.4]).unwrap();
    let d = max_abs(&v_dropped, &v_kept);
    assert!(d < 1e-5, "{d}");
}

#[test]
fn loss_gradients_reach_every_trainable_group() {
    let cfg = Pi0Config::tiny().with_registers(2);
    let params = atvla::model::checkpoint::random_params(&cfg, 3, &Device::Cpu).unwrap();
    let pg = "paligemma_with_expert.paligemma.model";
    let watched = [
        format!("{pg}.vision_tower.vision_model.embeddings.register_tokens"),
        format!("{pg}.vision_tower.vision_model.encoder.layers.1.self_attn.q_proj.weight"),
        format!("{pg}.multi_modal_projector.linear.weight"),
        format!("{pg}.language_model.layers.0.mlp.up_proj.weight"),
        "paligemma_with_expert.gemma_expert.model.layers.1.self_attn.k_proj.weight".to_string(),
        "action_time_mlp_in.weight".to_string(),
        "state_proj.bias".to_string(),
    ];
    let mut params = params;
    let mut vars = Vec::new();
    for name in &watched {
        let v = Var::from_tensor(&params[name]).unwrap();
        params.insert(name.clone(), v.as_tensor().clone());
        vars.push(v);
    }
    let mut m = Pi0Model::load(&params, &cfg, DType::F32, &Device::Cpu).unwrap();
    // The loss runs differentiable kernels whatever the inference kernels are...
    m.kernels = Kernels::Fused;
    let inp = inputs(&cfg, 2, 2, 40);
    let (h, a) = (cfg.action_horizon, cfg.max_action_dim);
    let (st, act, eps) = (
        det(&[2, cfg.max_state_dim], 41, 1.0),
        det(&[2, h, a], 42, 1.0),
        det(&[2, h, a], 43, 1.0),
    );
    // ...and refuses a prefix embedded by gradient-dropping kernels.
    let fused = m.embed_prefix(&inp).unwrap();
    let e = m.loss(&fused, &st, &act, &eps, &[0.3, 0.8]).err().unwrap();
    assert!(e.to_string().contains("Differentiable"), "{e}");
    let prefix = m.embed_prefix_with(&inp, Kernels::Differentiable).unwrap();
    let loss = m
        .loss(&prefix, &st, &act, &eps, &[0.3, 0.8])
        .unwrap()
        .mean_all()
        .unwrap();
    let grads = loss.backward().unwrap();
    for (name, v) in watched.iter().zip(&vars) {
        let g = grads
            .get(v.as_tensor())
            .unwrap_or_else(|| panic!("no gradient for {name}"));
        let norm = g
            .sqr()
            .unwrap()
            .sum_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert!(norm > 0.0 && norm.is_finite(), "{name}: {norm}");
    }
}

#[test]
fn fused_projections_equal_separate_ones() {
    let (mut m, cfg) = model(2);
    let inp = inputs(&cfg, 2, 2, 50);
    let state = det(&[2, cfg.max_state_dim], 51, 1.0);
    let x_t = det(&[2, cfg.action_horizon, cfg.max_action_dim], 52, 1.0);
    let prefix = m.embed_prefix(&inp).unwrap();
    let fused = m
        .joint_velocity(&prefix, &state, &x_t, &[0.6, 0.6])
        .unwrap();
    let bb = &mut m.backbone;
    for l in bb.llm.layers.iter_mut().chain(bb.expert.layers.iter_mut()) {
        assert!(l.qkv.is_some() && l.gate_up.is_some());
        l.qkv = None;
        l.gate_up = None;
    }
    let separate = m
        .joint_velocity(&prefix, &state, &x_t, &[0.6, 0.6])
        .unwrap();
    let d = max_abs(&fused, &separate);
    assert!(d < 1e-5, "{d}");
}

/// Sampling end to end (prefix embedding, prefill, 10 Euler steps, the crop prefill) on fused
/// kernels equals the differentiable kernels. Bound: 1e-5 max-abs on actions of scale ~1 (each
/// fused op is within ~1e-6 relative; the steps compound it a little).
#[test]
fn fused_sampling_equals_differentiable() {
    let (mut m, cfg) = model(4);
    let inp = inputs(&cfg, 2, 2, 60);
    let state = det(&[2, cfg.max_state_dim], 61, 1.0);
    let noise = det(&[2 * 2, cfg.action_horizon, cfg.max_action_dim], 62, 1.0);
    let s = cfg.vision.image_size;
    let crop = det(&[1, 3, s, s], 63, 1.0);
    let mut run = |kernels: Kernels| {
        m.kernels = kernels;
        let prefix = m.embed_prefix(&inp).unwrap();
        let cache = m.prefill(&prefix, PrefillOptions::default()).unwrap();
        let base = m
            .sample(&cache, &state, &noise, 2, &SampleOptions::default())
            .unwrap()
            .actions;
        let one = Prefix {
            embs: prefix.embs.narrow(0, 0, 1).unwrap(),
            valid: vec![prefix.valid[0].clone()],
            ar: prefix.ar.clone(),
            layout: prefix.layout.clone(),
            vision_features: vec![],
            vision_pre_norm: vec![],
            vision_secs: 0.0,
            kernels,
        };
        let c1 = m.prefill(&one, PrefillOptions::default()).unwrap();
        let toks = m.embed_crop(&crop, [0.1, 0.2, 0.6, 0.7]).unwrap();
        let n = toks.dim(1).unwrap();
        let ext = m.extend_cache(&c1, &toks, &[vec![true; n]], 0).unwrap();
        let refined = m
            .sample(
                &ext,
                &state.narrow(0, 0, 1).unwrap(),
                &noise.narrow(0, 0, 1).unwrap(),
                1,
                &SampleOptions::default(),
            )
            .unwrap()
            .actions;
        (base, refined)
    };
    let (fb, fr) = run(Kernels::Fused);
    let (db, dr) = run(Kernels::Differentiable);
    let (d1, d2) = (max_abs(&fb, &db), max_abs(&fr, &dr));
    println!("fused vs differentiable: base {d1:.2e}, crop-refined {d2:.2e}");
    assert!(d1 < 1e-5 && d2 < 1e-5, "{d1} {d2}");
}

#[test]
fn a_dropped_crop_segment_is_the_base_only_path() {
    let (m, cfg) = model(4);
    let inp = inputs(&cfg, 2, 2, 30);
    let nc = 16;
    let crop = det(&[2, nc, cfg.llm.width], 31, 1.0);
    let state = det(&[2, cfg.max_state_dim], 32, 1.0);
    let x_t = det(&[2, cfg.action_horizon, cfg.max_action_dim], 33, 1.0);
    let t = [0.35, 0.8];
    let base = m
        .joint_velocity(&m.embed_prefix(&inp).unwrap(), &state, &x_t, &t)
        .unwrap();
    // Row 0 keeps its crop, row 1's is dropped (crop dropout / an invalid rollout).
    let aug = m
        .embed_prefix(&inp)
        .unwrap()
        .with_crop_segment(&crop, &[true, false], 1)
        .unwrap();
    let v = m.joint_velocity(&aug, &state, &x_t, &t).unwrap();
    let row = |x: &Tensor, i| x.narrow(0, i, 1).unwrap();
    let d_dropped = max_abs(&row(&base, 1), &row(&v, 1));
    assert!(
        d_dropped < 1e-6,
        "dropped row differs from the base path by {d_dropped}"
    );
    assert!(
        max_abs(&row(&base, 0), &row(&v, 0)) > 1e-4,
        "the kept crop changes row 0"
    );
}

#[test]
fn batched_crop_embedding_equals_one_crop_at_a_time() {
    let mut cfg = Pi0Config::tiny().with_registers(4);
    cfg.crop_pos_hidden = Some(8);
    let (m, _) = Pi0Model::random(&cfg, 5, DType::F32, &Device::Cpu).unwrap();
    let s = cfg.vision.image_size;
    let crops = det(&[2, 3, s, s], 41, 1.0);
    let boxes = [[0.1f32, 0.2, 0.5, 0.6], [0.3, 0.0, 0.9, 0.7]];
    let both = m
        .embed_crops_with(&crops, &boxes, Kernels::Differentiable)
        .unwrap();
    for (i, bx) in boxes.iter().enumerate() {
        let one = m.embed_crop(&crops.narrow(0, i, 1).unwrap(), *bx).unwrap();
        let d = max_abs(&one, &both.narrow(0, i, 1).unwrap());
        assert!(d < 1e-5, "crop {i}: {d}");
    }
    // The position term depends on the box (the test can fail).
    let moved = m
        .embed_crops_with(&crops, &[boxes[1], boxes[0]], Kernels::Differentiable)
        .unwrap();
    assert!(max_abs(&moved, &both) > 1e-4);
}

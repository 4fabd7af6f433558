//! The AtVLA inference path on a tiny random model: rollout from the cached passes equals the
//! rollout of one uncached forward; the gate returns the mean chunk below τ and the refined chunk
//! (= sampling on the crop-extended cache) above it; external boxes; invalid-rollout fallback;
//! the crop is taken from the full-resolution observation.

use std::path::Path;

use atvla::data::image::{crop_and_resize, resize_with_pad, ImageF32};
use atvla::data::tokenizer::{PromptStyle, PromptTokenizer};
use atvla::model::Pi0Model;
use atvla::model::{gaussian_noise, PrefillOptions, PrefixCache, PrefixInputs, SampleOptions};
use atvla::policy::atvla::{AtvlaPolicy, Mode, Observation, PolicyConfig};
use atvla::policy::gate::Gate;
use atvla::policy::rollout::{layer_matrix, rollout_rows, TokenLayout};
use atvla::policy::InvalidRollout;
use atvla::Pi0Config;
use atvla_types::{ExternalCrop, PixelBox, RgbImage};
use candle_core::{DType, Device, Tensor};

fn tokenizer(max_len: usize) -> PromptTokenizer {
    let p = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/tokenizer/tokenizer.json");
    PromptTokenizer::from_file(&p, max_len, PromptStyle::OpenPi).unwrap()
}

fn model() -> Pi0Model {
    let cfg = Pi0Config::preset("tiny-atvla").unwrap();
    Pi0Model::random(&cfg, 11, DType::F32, &Device::Cpu)
        .unwrap()
        .0
}

fn image(h: usize, w: usize, seed: u32) -> RgbImage {
    let data = (0..h * w * 3)
        .map(|i| ((i as u32).wrapping_mul(2654435761).wrapping_add(seed) >> 24) as u8)
        .collect();
    RgbImage::new(h, w, data).unwrap()
}

fn obs() -> Observation {
    Observation {
        images: vec![Some(image(256, 256, 1)), Some(image(240, 320, 2)), None],
        state: vec![0.1, -0.2, 0.3, 0.0, 0.5, -0.5, 1.0, 0.25],
        prompt: "pick up the red block".into(),
        crop: None,
    }
}

fn max_abs(a: &[f32], b: &[f32]) -> f32 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

/// Dense Abnar & Zuidema over the valid tokens of full square matrices, in f64.
fn dense_rollout(full: &[Vec<f32>], n: usize, valid: &[bool], rows: &[usize]) -> Vec<Vec<f64>> {
    let kept: Vec<usize> = (0..n).filter(|&i| valid[i]).collect();
    let m = kept.len();
    let mut r: Option<Vec<f64>> = None;
    for a in full {
        let mut t = vec![0f64; m * m];
        for (i, &q) in kept.iter().enumerate() {
            for (j, &k) in kept.iter().enumerate() {
                t[i * m + j] = a[q * n + k] as f64 + if i == j { 1.0 } else { 0.0 };
            }
            let s: f64 = t[i * m..(i + 1) * m].iter().sum();
            t[i * m..(i + 1) * m].iter_mut().for_each(|v| *v /= s);
        }
        // R_l = M̃_l · R_{l−1}
        r = Some(match r {
            None => t,
            Some(prev) => {
                let mut out = vec![0f64; m * m];
                for i in 0..m {
                    for k in 0..m {
                        let w = t[i * m + k];
                        for j in 0..m {
                            out[i * m + j] += w * prev[k * m + j];
                        }
                    }
                }
                out
            }
        });
    }
    let r = r.unwrap();
    rows.iter()
        .map(|&row| {
            let i = kept.iter().position(|&k| k == row).unwrap();
            let mut full_row = vec![0f64; n];
            for (j, &k) in kept.iter().enumerate() {
                full_row[k] = r[i * m + j];
            }
            full_row
        })
        .collect()
}

#[test]
fn rollout_from_cached_passes_equals_rollout_of_an_uncached_forward() {
    let m = model();
    let cfg = m.cfg.clone();
    let tok = tokenizer(cfg.max_token_len);
    let s = cfg.vision.image_size;
    let p = tok.encode("open the drawer").unwrap();
    let img = |seed: u32| {
        let i = image(s, s, seed);
        let (f, _) = atvla::data::image::resize_with_pad(&i, s, s).unwrap();
        Tensor::from_vec(f.data, (1, 3, s, s), &Device::Cpu).unwrap()
    };
    let inp = PrefixInputs {
        images: vec![img(3), img(4)],
        image_masks: vec![vec![true, true]],
        lang_tokens: vec![p.ids],
        lang_masks: vec![p.mask],
    };
    let prefix = m.embed_prefix(&inp).unwrap();
    let cache = m
        .prefill(
            &prefix,
            PrefillOptions {
                probs: true,
                hidden: false,
            },
        )
        .unwrap();
    let state = Tensor::zeros((1, cfg.max_state_dim), DType::F32, &Device::Cpu).unwrap();
    let noise = gaussian_noise(
        &[1, cfg.action_horizon, cfg.max_action_dim],
        3,
        &Device::Cpu,
    )
    .unwrap();
    let step = 5;
    let out = m
        .sample(
            &cache,
            &state,
            &noise,
            1,
            &SampleOptions {
                capture_steps: vec![step],
                trace: true,
            },
        )
        .unwrap();
    let tr = out.trace.unwrap();
    // Uncached: one joint forward at the same x_t and t yields the square matrices directly.
    let (_, full) = m
        .joint_velocity_with_probs(&prefix, &state, &tr.x_t[step], &[tr.t[step]])
        .unwrap();
    let pl = cache.len();
    let sx = 1 + cfg.action_horizon;
    let n = pl + sx;
    let mut valid = cache.valid[0].clone();
    valid.extend(std::iter::repeat_n(true, sx));
    let rows: Vec<usize> = (0..3).map(|j| pl + 1 + j).collect();
    let full: Vec<Vec<f32>> = full
        .iter()
        .map(|t| t.flatten_all().unwrap().to_vec1::<f32>().unwrap())
        .collect();
    let want = dense_rollout(&full, n, &valid, &rows);
    // Cached: prefix rows from the prefix pass, suffix rows from the captured step.
    let layout = TokenLayout {
        prefix_heads: 1,
        suffix_heads: 1,
        prefix_len: pl,
        suffix_len: sx,
    };
    let layers: Vec<_> = cache
        .probs
        .as_ref()
        .unwrap()
        .iter()
        .zip(&out.probs[0].1)
        .map(|(pp, sp)| {
            let pre = pp.flatten_all().unwrap().to_vec1::<f32>().unwrap();
            let suf = sp.flatten_all().unwrap().to_vec1::<f32>().unwrap();
            layer_matrix(&layout, &pre, &[&suf], &valid).unwrap()
        })
        .collect();
    let got = rollout_rows(&layers, &rows).unwrap();
    let mut worst = 0f64;
    for (i, &r) in rows.iter().enumerate() {
        for (a, b) in got.row(r).unwrap().iter().zip(&want[i]) {
            worst = worst.max((a - b).abs());
        }
    }
    assert!(worst < 1e-6, "cached vs uncached rollout differ by {worst}");
}

fn policy(cfg: PolicyConfig) -> AtvlaPolicy {
    let m = model();
    let tok = tokenizer(m.cfg.max_token_len);
    AtvlaPolicy::new(m, Some(tok), cfg).unwrap()
}

#[test]
fn gate_below_tau_returns_the_mean_chunk() {
    let pol = policy(PolicyConfig {
        gate: Gate::Above(1e9),
        samples: 4,
        seed: 9,
        ..Default::default()
    });
    assert!(pol.gate_can_fire());
    let out = pol.infer(&obs()).unwrap();
    let d = &out.diagnostics;
    assert!(!d.fired && !d.refined && d.uncertainty.unwrap() > 0.0);
    // Recompute: the same noise (seed + call index 0), K chunks over one cache, their mean.
    let m = &pol.model;
    let o = obs();
    let (h, a) = (m.cfg.action_horizon, m.cfg.max_action_dim);
    let noise = gaussian_noise(&[4, h, a], 9, &Device::Cpu).unwrap();
    let chunks = sample_k(&pol, &o, &noise, 4);
    let mean: Vec<f32> = (0..h * a)
        .map(|i| (0..4).map(|k| chunks[k * h * a + i]).sum::<f32>() / 4.0)
        .collect();
    assert!(max_abs(&out.actions, &mean) < 1e-6);
}

/// The base prefix inputs and padded state exactly as the policy builds them.
fn base_inputs(pol: &AtvlaPolicy, o: &Observation) -> (PrefixInputs, Tensor) {
    let m = &pol.model;
    let s = m.cfg.vision.image_size;
    let mut images = Vec::new();
    let mut masks = Vec::new();
    for img in &o.images {
        match img {
            Some(i) => {
                let (f, _) = atvla::data::image::resize_with_pad(i, s, s).unwrap();
                images.push(Tensor::from_vec(f.data, (1, 3, s, s), &Device::Cpu).unwrap());
                masks.push(true);
            }
            None => {
                images.push(Tensor::full(-1f32, (1, 3, s, s), &Device::Cpu).unwrap());
                masks.push(false);
            }
        }
    }
    let p = pol.tokenizer.as_ref().unwrap().encode(&o.prompt).unwrap();
    let inp = PrefixInputs {
        images,
        image_masks: vec![masks],
        lang_tokens: vec![p.ids],
        lang_masks: vec![p.mask],
    };
    let mut st = o.state.clone();
    st.resize(m.cfg.max_state_dim, 0.0);
    let state = Tensor::from_vec(st, (1, m.cfg.max_state_dim), &Device::Cpu).unwrap();
    (inp, state)
}

fn sample_k(pol: &AtvlaPolicy, o: &Observation, noise: &Tensor, k: usize) -> Vec<f32> {
    let m = &pol.model;
    let (inp, state) = base_inputs(pol, o);
    let prefix = m.embed_prefix(&inp).unwrap();
    let cache = m.prefill(&prefix, Default::default()).unwrap();
    sampled(m, &cache, &state, noise, k)
}

/// `k` chunks sampled over `cache` with `noise`, flattened.
fn sampled(
    m: &Pi0Model,
    cache: &PrefixCache,
    state: &Tensor,
    noise: &Tensor,
    k: usize,
) -> Vec<f32> {
    m.sample(cache, state, noise, k, &SampleOptions::default())
        .unwrap()
        .actions
        .flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap()
}

#[test]
fn gate_above_tau_returns_the_chunk_of_the_crop_extended_cache() {
    let pol = policy(PolicyConfig {
        gate: Gate::Above(-1.0),
        samples: 4,
        seed: 21,
        return_saliency: true,
        ..Default::default()
    });
    let o = obs();
    let out = pol.infer(&o).unwrap();
    let d = &out.diagnostics;
    assert!(d.fired, "U = {:?} > τ = -1", d.uncertainty);
    assert!(d.refined, "refinement skipped: {:?}", d.invalid_reason);
    let sel = d.crop.unwrap();
    let (cam, b) = (sel.camera, sel.box_original);
    let maps = d.saliency.as_ref().unwrap();
    assert_eq!(maps.len(), 2, "one map per present camera");
    assert_eq!(maps[0].1.values.len(), 256);
    // Recompute the refined chunk by hand: crop → encode → extend the cache → one chunk with the
    // first sample's noise.
    let m = &pol.model;
    let s = m.cfg.vision.image_size;
    let (h, a) = (m.cfg.action_horizon, m.cfg.max_action_dim);
    let noise = gaussian_noise(&[4, h, a], 21, &Device::Cpu).unwrap();
    let img = o.images[cam].as_ref().unwrap();
    // The two frames of the box agree through the resize-with-pad geometry.
    let round_trip = b
        .to_input(&resize_with_pad(img, s, s).unwrap().1)
        .to_array();
    let box_input = sel.box_input.to_array();
    assert!(round_trip
        .iter()
        .zip(box_input)
        .all(|(x, y)| (x - y).abs() < 1e-9));
    let want = refined_one_by_one(&pol, &o, &sel, &noise, 1).remove(0);
    assert!(max_abs(&out.actions, &want) < 1e-6);
    // And it differs from the base mean chunk.
    let base = sample_k(&pol, &o, &noise, 4);
    let mean: Vec<f32> = (0..h * a)
        .map(|i| (0..4).map(|k| base[k * h * a + i]).sum::<f32>() / 4.0)
        .collect();
    assert!(max_abs(&out.actions, &mean) > 1e-4);
    assert!(d.times.rollout > 0.0 && d.times.crop_encode > 0.0 && d.times.refine > 0.0);
}

/// The refined chunks recomputed by hand, one per noise row `0..r` and each drawn alone: crop →
/// encode → extend the base cache → one chunk with that row's noise.
fn refined_one_by_one(
    pol: &AtvlaPolicy,
    o: &Observation,
    sel: &atvla::policy::Selection,
    noise: &Tensor,
    r: usize,
) -> Vec<Vec<f32>> {
    let m = &pol.model;
    let s = m.cfg.vision.image_size;
    let img = o.images[sel.camera].as_ref().unwrap();
    let crop = crop_and_resize(img, sel.box_original, s).unwrap();
    let crop = Tensor::from_vec(crop.data, (1, 3, s, s), &Device::Cpu).unwrap();
    let embs = m.embed_crop(&crop, sel.box_normalized).unwrap();
    let (inp, state) = base_inputs(pol, o);
    let cache = m
        .prefill(&m.embed_prefix(&inp).unwrap(), Default::default())
        .unwrap();
    let ext = m
        .extend_cache(
            &cache,
            &embs,
            &[vec![true; embs.dim(1).unwrap()]],
            sel.camera,
        )
        .unwrap();
    (0..r)
        .map(|k| sampled(m, &ext, &state, &noise.narrow(0, k, 1).unwrap(), 1))
        .collect()
}

/// `K_r` > 1: the executed chunk is the mean of `K_r` chunks on the crop-extended cache, drawn
/// with the first `K_r` of the K noise rows (checked against each drawn alone).
#[test]
fn refinement_with_several_samples_executes_their_mean() {
    let pol = policy(PolicyConfig {
        gate: Gate::Always,
        samples: 4,
        refine_samples: 3,
        seed: 21,
        ..Default::default()
    });
    let o = obs();
    let out = pol.infer(&o).unwrap();
    let d = &out.diagnostics;
    assert!(d.fired && d.refined, "{:?}", d.invalid_reason);
    let m = &pol.model;
    let (h, a) = (m.cfg.action_horizon, m.cfg.max_action_dim);
    let noise = gaussian_noise(&[4, h, a], 21, &Device::Cpu).unwrap();
    let chunks = refined_one_by_one(&pol, &o, &d.crop.unwrap(), &noise, 3);
    let mean: Vec<f32> = (0..h * a)
        .map(|i| chunks.iter().map(|c| c[i]).sum::<f32>() / 3.0)
        .collect();
    assert!(max_abs(&out.actions, &mean) < 1e-5);
    // Not the single-sample chunk the paper's default executes.
    assert!(max_abs(&out.actions, &chunks[0]) > 1e-4);
    for (mode, samples, r) in [
        (Mode::Atvla, 4, 5),
        (Mode::Atvla, 4, 0),
        (Mode::ExternalCrop, 1, 0),
    ] {
        let e = AtvlaPolicy::new(
            model(),
            None,
            PolicyConfig {
                mode,
                samples,
                refine_samples: r,
                ..Default::default()
            },
        )
        .err()
        .unwrap();
        assert!(e.to_string().contains("K_r"), "{e}");
    }
}

#[test]
fn invalid_rollout_falls_back_to_the_base_prediction() {
    let mut cfg = PolicyConfig {
        gate: Gate::Above(-1.0),
        samples: 4,
        seed: 5,
        ..Default::default()
    };
    cfg.window.min_side = 500.0; // no crop can be that large in the 224 frame
    let pol = policy(cfg);
    let o = obs();
    let out = pol.infer(&o).unwrap();
    let d = &out.diagnostics;
    assert!(d.fired && !d.refined);
    match &d.invalid_reason {
        Some(InvalidRollout::TooSmall { side, min_side, .. }) => {
            assert!(*side < 500.0 && *min_side == 500.0, "{side} vs {min_side}")
        }
        other => panic!("expected a too-small crop, got {other:?}"),
    }
    assert!(d.crop.is_none() && d.base_actions.is_none());
    let wire = serde_json::to_value(d).unwrap();
    assert_eq!(wire["invalid_reason"]["kind"], "too_small");
    // The returned chunk is the base mean, recomputed independently: the same noise (seed + call
    // index 0), K chunks over one uncaptured cache, their mean.
    let m = &pol.model;
    let (h, a) = (m.cfg.action_horizon, m.cfg.max_action_dim);
    let noise = gaussian_noise(&[4, h, a], 5, &Device::Cpu).unwrap();
    let chunks = sample_k(&pol, &o, &noise, 4);
    let mean: Vec<f32> = (0..h * a)
        .map(|i| (0..4).map(|k| chunks[k * h * a + i]).sum::<f32>() / 4.0)
        .collect();
    assert!(max_abs(&out.actions, &mean) < 1e-6);
}

#[test]
fn external_crop_mode_uses_the_given_box() {
    let pol = policy(PolicyConfig {
        mode: Mode::ExternalCrop,
        ..Default::default()
    });
    assert!(
        !pol.gate_can_fire(),
        "no attention capture without the gate"
    );
    let mut o = obs();
    o.crop = Some(ExternalCrop {
        camera: 1,
        bbox: PixelBox::new(10.0, 20.0, 150.0, 160.0),
    });
    let out = pol.infer(&o).unwrap();
    let d = &out.diagnostics;
    assert!(d.refined && d.crop.map(|c| c.camera) == Some(1) && d.uncertainty.is_none());
    assert_eq!(
        d.crop.map(|c| c.box_original),
        Some(PixelBox::new(10.0, 20.0, 150.0, 160.0))
    );
    let wire = serde_json::to_value(d).unwrap();
    assert_eq!(
        wire["box_original"],
        serde_json::json!([10.0, 20.0, 150.0, 160.0])
    );
    o.crop = Some(ExternalCrop {
        camera: 1,
        bbox: PixelBox::new(10.0, 20.0, 400.0, 160.0),
    });
    let e = pol.infer(&o).err().unwrap();
    assert!(
        matches!(&e, atvla::Error::Input(m) if m.contains("320x240")),
        "box outside the 320-wide image: {e}"
    );
    o.crop = None;
    assert!(matches!(pol.infer(&o), Err(atvla::Error::Input(_))));
}

/// In mode `atvla` a caller's box replaces the rollout's window on the calls the gate fires
/// (the demo's misplaced-crop control), and is ignored on the calls it does not: the refined
/// chunk is then the crop-extended sample at that box, the same as mode `external-crop` gives
/// with the same noise row.
#[test]
fn atvla_mode_takes_the_callers_box_only_when_the_gate_fires() {
    let b = PixelBox::new(30.0, 40.0, 130.0, 140.0);
    let mut o = obs();
    o.crop = Some(ExternalCrop { camera: 0, bbox: b });
    let fired = policy(PolicyConfig {
        gate: Gate::Always,
        ..Default::default()
    })
    .infer(&o)
    .unwrap();
    let d = &fired.diagnostics;
    assert!(d.fired && d.refined);
    assert_eq!(
        d.crop.map(|c| (c.camera, c.box_original, c.score)),
        Some((0, b, None))
    );
    assert!(d.saliency.is_none(), "no rollout ran");
    let ext = policy(PolicyConfig {
        mode: Mode::ExternalCrop,
        ..Default::default()
    })
    .infer(&o)
    .unwrap();
    assert!(max_abs(&fired.actions, &ext.actions) < 1e-5);
    let closed = policy(PolicyConfig::default()).infer(&o).unwrap();
    let d = &closed.diagnostics;
    assert!(!d.fired && !d.refined && d.crop.is_none());
    // Without the box the same gate crops where the rollout points.
    o.crop = None;
    let own = policy(PolicyConfig {
        gate: Gate::Always,
        ..Default::default()
    })
    .infer(&o)
    .unwrap();
    assert!(
        own.diagnostics.crop.is_some_and(|c| c.score.is_some())
            || own.diagnostics.invalid_reason.is_some()
    );
}

#[test]
fn base_and_confident_modes_do_not_capture_attention() {
    let pol = policy(PolicyConfig {
        mode: Mode::Pi0,
        ..Default::default()
    });
    assert!(!pol.gate_can_fire());
    let out = pol.infer(&obs()).unwrap();
    assert!(!out.diagnostics.fired && out.diagnostics.uncertainty.is_none());
    let pol = policy(PolicyConfig {
        gate: Gate::Never,
        ..Default::default()
    });
    assert!(
        !pol.gate_can_fire(),
        "Gate::Never: the gate can never fire, so nothing is captured"
    );
}

#[test]
fn gate_thresholds_at_the_edges() {
    // τ = −∞: every step fires, so attention must be captured and refinement runs.
    let pol = policy(PolicyConfig {
        gate: Gate::Above(f64::NEG_INFINITY),
        samples: 2,
        ..Default::default()
    });
    assert!(pol.gate_can_fire());
    let out = pol.infer(&obs()).unwrap();
    assert!(out.diagnostics.fired && out.diagnostics.refined);
    assert!(
        out.diagnostics.base_actions.is_some(),
        "base chunk kept for calibration"
    );
    // τ = NaN would silently never fire: rejected.
    let m = model();
    let tok = tokenizer(m.cfg.max_token_len);
    assert!(AtvlaPolicy::new(
        m,
        Some(tok),
        PolicyConfig {
            gate: Gate::Above(f64::NAN),
            ..Default::default()
        }
    )
    .is_err());
}

#[test]
fn forced_refinement_with_a_single_sample() {
    let pol = policy(PolicyConfig {
        samples: 1,
        gate: Gate::Always,
        ..Default::default()
    });
    let out = pol.infer(&obs()).unwrap();
    let d = &out.diagnostics;
    assert!(d.uncertainty.is_none(), "U needs K ≥ 2");
    assert!(d.fired && d.refined, "{:?}", d.invalid_reason);
}

#[test]
fn bad_observations_are_input_errors() {
    let pol = policy(PolicyConfig::default());
    let input_error = |o: &Observation| match pol.infer(o) {
        Err(atvla::Error::Input(m)) => m,
        Err(e) => panic!("expected an input error, got {e}"),
        Ok(_) => panic!("a bad observation was accepted"),
    };
    let mut o = obs();
    o.images = vec![None, None];
    let m = input_error(&o);
    assert!(m.contains("every camera is missing"), "{m}");
    o.images = Vec::new();
    let m = input_error(&o);
    assert!(m.contains("no camera slots"), "{m}");
    let mut o = obs();
    o.state[2] = f32::NAN;
    let e = pol.infer(&o).err().unwrap().to_string();
    assert!(e.contains("state[2]") && e.contains("NaN"), "{e}");
    let mut o = obs();
    o.images[0] = Some(image(1, 5000, 3)); // degenerate aspect ratio for resize-with-pad
    let m = input_error(&o);
    assert!(m.contains("camera 0") && m.contains("1x5000"), "{m}");
    // A zero-sized image built without the checking constructor.
    let mut o = obs();
    o.images[1] = Some(RgbImage {
        height: 0,
        width: 5,
        data: Vec::new(),
    });
    let m = input_error(&o);
    assert!(m.contains("camera 1") && m.contains("empty"), "{m}");
}

/// Mean and variance of channel 0 of `img` over the rows/columns `r0..r1`, `c0..c1`.
fn region_variance(img: &ImageF32, (r0, r1): (usize, usize), (c0, c1): (usize, usize)) -> f64 {
    let vals: Vec<f64> = (r0..r1)
        .flat_map(|r| (c0..c1).map(move |c| (r, c)))
        .map(|(r, c)| f64::from(img.at(0, r, c)))
        .collect();
    let mean = vals.iter().sum::<f64>() / vals.len() as f64;
    vals.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / vals.len() as f64
}

#[test]
fn the_crop_reads_detail_that_only_the_full_resolution_image_has() {
    // A 672×672 grey observation with a 1-px checkerboard in [240, 432)². Resize-with-pad to 224
    // is a 3× bilinear downscale without antialias: output pixel d reads source 3(d + 0.5) − 0.5
    // = 3d + 1 exactly, so grey is planted on every pixel (3i + 1, 3j + 1) and the base view of
    // the pattern is flat grey. A crop of the region from the original keeps the checkerboard.
    let (n, lo, hi) = (672usize, 240usize, 432usize);
    let mut data = Vec::with_capacity(n * n * 3);
    for r in 0..n {
        for c in 0..n {
            let inside = (lo..hi).contains(&r) && (lo..hi).contains(&c);
            let sampled = r % 3 == 1 && c % 3 == 1;
            let v = match (inside && !sampled, (r + c) % 2) {
                (true, 0) => 0u8,
                (true, _) => 255,
                (false, _) => 128,
            };
            data.extend([v, v, v]);
        }
    }
    let big = RgbImage::new(n, n, data).unwrap();
    let pol = policy(PolicyConfig {
        mode: Mode::ExternalCrop,
        return_crop: true,
        seed: 4,
        ..Default::default()
    });
    let s = pol.model.cfg.vision.image_size;
    let mut o = obs();
    o.images[0] = Some(big.clone());
    let b = PixelBox::new(lo as f64, lo as f64, hi as f64, hi as f64);
    o.crop = Some(ExternalCrop { camera: 0, bbox: b });
    let out = pol.infer(&o).unwrap();
    let d = &out.diagnostics;
    assert!(d.refined && d.crop.map(|c| c.camera) == Some(0));
    assert_eq!(
        d.crop.map(|c| c.box_input),
        Some(PixelBox::new(80.0, 80.0, 144.0, 144.0))
    );

    // The base view of the region is flat; the crop that entered the vision tower is not.
    let (base, _) = resize_with_pad(&big, s, s).unwrap();
    let base_var = region_variance(&base, (80, 144), (80, 144));
    let crop = d.crop_image.as_ref().expect("return_crop keeps the crop");
    assert_eq!((crop.h, crop.w), (s, s));
    let crop_var = region_variance(crop, (0, s), (0, s));
    assert!(base_var < 1e-12, "base view variance {base_var}");
    assert!(crop_var > 0.1, "crop variance {crop_var}");
    assert_eq!(crop, &crop_and_resize(&big, b, s).unwrap());

    // And it is exactly what the vision tower saw: the refined chunk recomputed from it.
    let m = &pol.model;
    let (h, a) = (m.cfg.action_horizon, m.cfg.max_action_dim);
    let noise = gaussian_noise(&[1, h, a], 4, &Device::Cpu).unwrap();
    let pixels = Tensor::from_vec(crop.data.clone(), (1, 3, s, s), &Device::Cpu).unwrap();
    let embs = m
        .embed_crop(&pixels, d.crop.unwrap().box_normalized)
        .unwrap();
    let (inp, state) = base_inputs(&pol, &o);
    let cache = m
        .prefill(&m.embed_prefix(&inp).unwrap(), Default::default())
        .unwrap();
    let ext = m
        .extend_cache(&cache, &embs, &[vec![true; embs.dim(1).unwrap()]], 0)
        .unwrap();
    let want = m
        .sample(&ext, &state, &noise, 1, &SampleOptions::default())
        .unwrap()
        .actions
        .flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap();
    assert!(max_abs(&out.actions, &want) < 1e-6);
}

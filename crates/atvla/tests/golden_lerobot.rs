//! Golden parity with LeRobot's PyTorch π0 (lerobot 0.6.1).
//!
//! Fixtures come from `scripts/golden/gen_pi0_fixtures.py`: small randomly initialised PI0
//! policies saved with LeRobot's own `save_pretrained`, inputs, and LeRobot's intermediate
//! outputs. Every fixture directory is loaded through the normal loader (`Pi0Model::from_dir`)
//! and every intermediate is compared at valid positions (invalid rows hold implementation-defined
//! garbage: the reference masks them out of every softmax). Tolerances: max-abs error ≤ 1e-5 on final actions (the target was ≤ 1e-4; we reach ≈1e-6), and ≤ 1e-5
//! relative to each tensor's scale on intermediates (f32).

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use atvla::model::Pi0Model;
use atvla::model::{Kernels, PrefillOptions, PrefixInputs, SampleOptions};
use candle_core::{DType, Device, IndexOp, Tensor};

fn fixtures() -> Vec<PathBuf> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/pi0");
    let mut dirs: Vec<PathBuf> = std::fs::read_dir(&root)
        .expect("fixtures directory")
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.join("golden.safetensors").exists())
        .collect();
    dirs.sort();
    assert!(
        dirs.len() >= 3,
        "expected at least 3 golden fixtures in {}",
        root.display()
    );
    dirs
}

struct Golden(HashMap<String, Tensor>);

impl Golden {
    fn load(dir: &Path) -> Self {
        Golden(
            candle_core::safetensors::load(dir.join("golden.safetensors"), &Device::Cpu).unwrap(),
        )
    }
    fn get(&self, n: &str) -> &Tensor {
        self.0
            .get(n)
            .unwrap_or_else(|| panic!("golden tensor `{n}` missing"))
    }
    fn has(&self, n: &str) -> bool {
        self.0.contains_key(n)
    }
}

/// Max-abs difference over the positions selected by `valid` ([B][S], applied to axis 1), and
/// the reference's max-abs value.
fn diff(ours: &Tensor, reference: &Tensor, valid: Option<&[Vec<bool>]>) -> (f32, f32) {
    assert_eq!(ours.dims(), reference.dims(), "shape mismatch");
    let a = ours.to_dtype(DType::F32).unwrap();
    let r = reference.to_dtype(DType::F32).unwrap();
    let b = a.dim(0).unwrap();
    let mut worst = 0f32;
    let mut scale = 0f32;
    for bi in 0..b {
        let ab = a.i(bi).unwrap();
        let rb = r.i(bi).unwrap();
        let s = if ab.rank() >= 1 {
            ab.dim(0).unwrap()
        } else {
            1
        };
        for si in 0..s {
            if let Some(v) = valid {
                if !v[bi][si] {
                    continue;
                }
            }
            let (x, y) = if ab.rank() >= 1 {
                (ab.i(si).unwrap(), rb.i(si).unwrap())
            } else {
                (ab.clone(), rb.clone())
            };
            let x = x.flatten_all().unwrap().to_vec1::<f32>().unwrap();
            let y = y.flatten_all().unwrap().to_vec1::<f32>().unwrap();
            for (p, q) in x.iter().zip(&y) {
                worst = worst.max((p - q).abs());
                scale = scale.max(q.abs());
            }
        }
    }
    (worst, scale)
}

fn check(name: &str, ours: &Tensor, reference: &Tensor, valid: Option<&[Vec<bool>]>, rel: f32) {
    let (d, s) = diff(ours, reference, valid);
    println!("  {name:<28} max|Δ| = {d:.3e}   (ref max {s:.3e})");
    assert!(d <= rel * s.max(1.0), "{name}: max|Δ| {d} > {rel} × {s}");
}

fn u8_images_to_model(images: &Tensor) -> Vec<Tensor> {
    // (x / 255) · 2 − 1 in f32, NCHW — exactly the fixture generator's conversion.
    let (b, c, h, w, _) = images.dims5().unwrap();
    (0..c)
        .map(|ci| {
            let x = images.i((.., ci)).unwrap().to_dtype(DType::F32).unwrap();
            let x = ((x / 255.0).unwrap() * 2.0).unwrap();
            let x = (x - 1.0).unwrap();
            let x = x.permute((0, 3, 1, 2)).unwrap().contiguous().unwrap();
            assert_eq!(x.dims(), &[b, 3, h, w]);
            x
        })
        .collect()
}

fn masks(t: &Tensor) -> Vec<Vec<bool>> {
    t.to_vec2::<u8>()
        .unwrap()
        .into_iter()
        .map(|r| r.into_iter().map(|x| x != 0).collect())
        .collect()
}

/// Inference on the differentiable primitives (the training path's kernels).
#[test]
fn golden_parity_with_lerobot() {
    golden_parity(Kernels::Differentiable);
}

/// Inference on candle-nn's fused norms and softmax: same bounds.
#[test]
fn golden_parity_with_lerobot_fused_kernels() {
    golden_parity(Kernels::Fused);
}

fn golden_parity(kernels: Kernels) {
    for dir in fixtures() {
        println!("fixture {} ({kernels:?} kernels)", dir.display());
        let g = Golden::load(&dir);
        let mut model = Pi0Model::from_dir(&dir, DType::F32, &Device::Cpu).unwrap();
        model.kernels = kernels;
        let cfg = model.cfg.clone();
        let images = u8_images_to_model(g.get("inputs.images"));
        let inp = PrefixInputs {
            images,
            image_masks: masks(g.get("inputs.image_masks")),
            lang_tokens: g
                .get("inputs.lang_tokens")
                .to_vec2::<i64>()
                .unwrap()
                .into_iter()
                .map(|r| r.into_iter().map(|x| x as u32).collect())
                .collect(),
            lang_masks: masks(g.get("inputs.lang_masks")),
        };
        let prefix = model.embed_prefix(&inp).unwrap();
        let valid = masks(g.get("prefix.pad_masks"));
        assert_eq!(prefix.valid, valid, "prefix validity differs");
        // Vision tower and projector, per camera (only cameras valid in a row are compared).
        for (vi, &(cam, start)) in prefix.layout.views.iter().enumerate() {
            let cam_valid: Vec<Vec<bool>> = inp
                .image_masks
                .iter()
                .map(|m| vec![m[cam]; cfg.vision.num_patches()])
                .collect();
            check(
                &format!("vision.features.{cam}"),
                &prefix.vision_features[vi],
                g.get(&format!("vision.features.{cam}")),
                Some(&cam_valid),
                1e-5,
            );
            let toks = prefix
                .embs
                .narrow(1, start, cfg.vision.num_patches())
                .unwrap();
            check(
                &format!("vision.tokens.{cam}"),
                &toks,
                g.get(&format!("vision.tokens.{cam}")),
                Some(&cam_valid),
                1e-5,
            );
        }
        check(
            "prefix.embs",
            &prefix.embs,
            g.get("prefix.embs"),
            Some(&valid),
            1e-5,
        );
        let cache = model
            .prefill(
                &prefix,
                PrefillOptions {
                    probs: false,
                    hidden: true,
                },
            )
            .unwrap();
        let hidden = cache.hidden.as_ref().unwrap();
        for (l, h) in hidden.iter().enumerate() {
            check(
                &format!("prefix.hidden.{l}"),
                h,
                g.get(&format!("prefix.hidden.{l}")),
                Some(&valid),
                1e-5,
            );
            let kv = &cache.kv[l];
            // LeRobot stores K/V as [B, kv_heads, S, head_dim]; compare per token.
            for (n, ours) in [("key", &kv.k), ("value", &kv.v)] {
                let name = format!("prefix.kv.{l}.{n}");
                if g.has(&name) {
                    let o = ours.transpose(1, 2).unwrap().contiguous().unwrap();
                    let r = g.get(&name).transpose(1, 2).unwrap().contiguous().unwrap();
                    check(&name, &o, &r, Some(&valid), 1e-5);
                }
            }
        }
        let state = g.get("inputs.state").clone();
        let noise = g.get("inputs.noise").clone();
        let out = model
            .sample(
                &cache,
                &state,
                &noise,
                1,
                &SampleOptions {
                    capture_steps: vec![],
                    trace: true,
                },
            )
            .unwrap();
        let trace = out.trace.unwrap();
        let ref_t = g.get("steps.t").to_vec1::<f32>().unwrap();
        assert_eq!(trace.t, ref_t, "Euler times differ");
        let ref_v = g.get("steps.v_t");
        let ref_x = g.get("steps.x_t");
        for k in 0..cfg.num_steps {
            check(
                &format!("steps.x_t[{k}]"),
                &trace.x_t[k],
                &ref_x.i(k).unwrap(),
                None,
                1e-5,
            );
            check(
                &format!("steps.v_t[{k}]"),
                &trace.v_t[k],
                &ref_v.i(k).unwrap(),
                None,
                1e-5,
            );
        }
        let (d, _) = diff(&out.actions, g.get("actions"), None);
        println!("  {:<28} max|Δ| = {d:.3e}   (bound 1e-5)", "actions");
        assert!(d <= 1e-5, "actions differ by {d}");
        // Training loss (one uncached joint forward), element-wise like LeRobot, always on
        // differentiable kernels.
        let train_prefix = model
            .embed_prefix_with(&inp, Kernels::Differentiable)
            .unwrap();
        let loss = model
            .loss(
                &train_prefix,
                &state,
                g.get("loss.actions"),
                g.get("loss.noise"),
                &g.get("loss.time").to_vec1::<f32>().unwrap(),
            )
            .unwrap();
        check("loss.losses", &loss, g.get("loss.losses"), None, 1e-5);
    }
}

//! Where the AtVLA policy looks on a decisive frame, and the vision tower's patch-norm maps
//! without and with registers (paper §"Register tokens").

use super::*;

/// What the AtVLA model did on one frame with refinement forced.
pub(crate) struct Looked {
    pub(crate) seed: u64,
    /// The frame's step in the expert's episode (the frame just before the final move).
    pub(crate) step: usize,
    pub(crate) u: Option<f64>,
    pub(crate) box_original: Option<PixelBox>,
    pub(crate) invalid: Option<String>,
    pub(crate) target: PixelBox,
    pub(crate) button_in_crop: Option<bool>,
}

/// The frame of episode `seed` where the scripted expert hovers over the plate's centre, about
/// to make its final move: the frame on which looking closer decides (the first frame if the
/// expert never pauses).
pub(crate) fn decisive_frame(seed: u64) -> Result<(atvla_sim::SimFrame, String, usize)> {
    let mut env = Env::new(seed);
    let mut expert = atvla_sim::expert::Expert::new(seed, ExpertConfig::default());
    let mut obs = env.observe();
    for _ in 0..atvla_sim::env::MAX_STEPS {
        let a = expert.act(env.scene(), env.effector());
        if matches!(expert.phase(), atvla_sim::expert::Phase::Pause(_)) {
            return Ok((obs, env.instruction().to_string(), env.steps()));
        }
        let r = env.step(a)?;
        if r.done {
            break;
        }
        obs = r.obs;
    }
    let env = Env::new(seed);
    Ok((env.observe(), env.instruction().to_string(), 0))
}

/// The first frame of episode `seed`.
pub(crate) fn first_frame(seed: u64) -> Result<(atvla_sim::SimFrame, String)> {
    let env = Env::new(seed);
    Ok((env.observe(), env.instruction().to_string()))
}

/// look_seed{S}.png for the decisive frame of episode `seed`: the rollout saliency over the 448
/// frame with the chosen window (white) and b^gt (green); the crop as re-encoded at 224; the
/// same region of the 224 base view the policy saw, enlarged alike (what looking closer adds).
pub(crate) fn look_once(dir: &Path, seed: u64, out: &Path) -> Result<Looked> {
    let opened = atvla::policy::open::open(
        dir,
        &Overrides {
            gate: Some(Gate::Always),
            ..Overrides::default()
        },
        "tabletop",
    )?;
    let (model, tok, knobs, emb) = (
        opened.model,
        opened.tokenizer,
        opened.knobs,
        opened.embodiment,
    );
    let (size, grid) = (model.cfg.vision.image_size, model.cfg.vision.grid());
    let policy = AtvlaPolicy::new(
        model,
        Some(tok),
        PolicyConfig {
            return_saliency: true,
            ..knobs.policy_config(Mode::Atvla, seed)
        },
    )?;
    let (obs, prompt, step) = decisive_frame(seed)?;
    let raw: Vec<f64> = obs.state.iter().map(|&v| v as f64).collect();
    let state = emb.state(raw)?;
    let img = obs.image.clone();
    let o = policy.infer(&Observation {
        images: vec![Some(img.clone())],
        state: state.model.clone(),
        prompt,
        crop: None,
    })?;
    let d = &o.diagnostics;
    let (base, geom) = resize_with_pad(&img, size, size)?;
    let mut panels = Vec::new();
    if let Some((_, map)) = d.saliency.iter().flatten().find(|(c, _)| *c == 0) {
        let chosen = d.crop.map(|c| c.box_original);
        let mut over = overlay_saliency(&img, &map.values, grid, &geom, chosen, 0.55)?;
        let target = obs.task_box.normalized(over.width, over.height);
        crate::filmstrip::draw_box(&mut over, target, GREEN);
        panels.push(over);
    }
    if let Some((b, bi)) = d.crop.map(|c| (c.box_original, c.box_input)) {
        let crop = crop_and_resize(&img, b, size)?.to_u8();
        let base_u8 = base.to_u8();
        let same = crop_and_resize(&base_u8, bi, size)?.to_u8();
        // Side by side at the 448 frame's height.
        let pad = |p: RgbImage| -> Result<RgbImage> {
            let mut c = RgbImage::filled(img.height, img.width, [255, 255, 255])?;
            for r in 0..p.height.min(c.height) {
                let n = p.width.min(c.width) * 3;
                c.data[r * c.width * 3..r * c.width * 3 + n]
                    .copy_from_slice(&p.data[r * p.width * 3..r * p.width * 3 + n]);
            }
            Ok(c)
        };
        panels.push(pad(crop)?);
        panels.push(pad(same)?);
    }
    if !panels.is_empty() {
        to_png(
            &grid_of(&[panels])?,
            out.join(format!("look_seed{seed}.png")),
        )?;
    }
    let button = Env::new(seed).scene().detail_point();
    Ok(Looked {
        seed,
        step,
        u: d.uncertainty,
        box_original: d.crop.map(|c| c.box_original),
        invalid: d.invalid_reason.as_ref().map(|r| r.to_string()),
        target: obs.task_box,
        button_in_crop: d
            .crop
            .map(|c| crate::closed_loop::box_contains(c.box_normalized, button)),
    })
}

/// The norm of each patch token of the vision tower's residual stream before its final
/// LayerNorm (where high-norm artefacts appear, paper §"Register tokens"), scaled to [0, 1].
pub(crate) fn patch_norms(model: &Pi0Model, img: &RgbImage) -> Result<Vec<f32>> {
    let s = model.cfg.vision.image_size;
    let (f, _) = resize_with_pad(img, s, s)?;
    let x = Tensor::from_vec(f.data, (1, 3, s, s), &model.device)?;
    let out = model.encoder.vision.forward(&x, model.kernels)?;
    let nr = model.cfg.vision.num_registers;
    let n = out.pre_norm.dim(1)?;
    let patches = out.pre_norm.narrow(1, nr, n - nr)?;
    let norms: Vec<f32> = patches.sqr()?.sum(2)?.sqrt()?.flatten_all()?.to_vec1()?;
    let (lo, hi) = norms
        .iter()
        .fold((f32::INFINITY, f32::NEG_INFINITY), |(a, b), &v| {
            (a.min(v), b.max(v))
        });
    let span = (hi - lo).max(1e-12);
    Ok(norms.iter().map(|v| (v - lo) / span).collect())
}

/// artifacts.png: the patch-norm map of the π0 model (left) and the registers model (right) on
/// the same frame.
pub(crate) fn artifact_maps(pi0: &Path, regs: &Path, seed: u64, path: &Path) -> Result<()> {
    let (obs, _) = first_frame(seed)?;
    let img = obs.image;
    let mut panels = Vec::new();
    for dir in [pi0, regs] {
        let (model, _) = load(dir)?;
        let s = model.cfg.vision.image_size;
        let (_, geom) = resize_with_pad(&img, s, s)?;
        let map = patch_norms(&model, &img)?;
        panels.push(overlay_saliency(
            &img,
            &map,
            model.cfg.vision.grid(),
            &geom,
            None,
            0.7,
        )?);
    }
    to_png(&grid_of(&[panels])?, path)?;
    Ok(())
}

/// Rows of equally sized panels on a white background, 8 px apart.
pub(crate) fn grid_of(rows: &[Vec<RgbImage>]) -> Result<RgbImage> {
    let first = rows
        .first()
        .and_then(|r| r.first())
        .ok_or_else(|| Error::Config("no panels to lay out".into()))?;
    let (w, h, gap) = (first.width, first.height, 8);
    let cols = rows.iter().map(Vec::len).max().unwrap_or(0);
    let mut out = RgbImage::filled(
        rows.len() * (h + gap) - gap,
        cols * (w + gap) - gap,
        [255, 255, 255],
    )?;
    for (i, row) in rows.iter().enumerate() {
        for (k, p) in row.iter().enumerate() {
            if (p.width, p.height) != (w, h) {
                fail!("panels of different sizes");
            }
            for r in 0..h {
                let dst = ((i * (h + gap) + r) * out.width + k * (w + gap)) * 3;
                out.data[dst..dst + w * 3].copy_from_slice(&p.data[r * w * 3..(r + 1) * w * 3]);
            }
        }
    }
    Ok(out)
}

/// registers.png: for each of `models` whose tower has registers (a row), where each register
/// looks in the last SigLIP block (its attention over the patches, scaled to its own range), on
/// the same frame as the other pictures, at half resolution. Returns the variants drawn, in
/// order; with none, no picture is written.
pub(crate) fn register_maps(
    models: &[(Mode, PathBuf)],
    seed: u64,
    path: &Path,
) -> Result<Vec<Mode>> {
    let (obs, _) = first_frame(seed)?;
    let img = obs.image;
    let mut rows = Vec::new();
    let mut drawn = Vec::new();
    for (v, dir) in models {
        let (model, _) = load(dir)?;
        // A model assembled from other runs may lack the registers its variant names.
        if model.cfg.vision.num_registers == 0 {
            continue;
        }
        drawn.push(*v);
        let s = model.cfg.vision.image_size;
        let (f, geom) = resize_with_pad(&img, s, s)?;
        let x = Tensor::from_vec(f.data, (1, 3, s, s), &model.device)?;
        let att: Vec<Vec<f32>> = model
            .encoder
            .vision
            .register_attention(&x, model.kernels)?
            .squeeze(0)?
            .to_vec2()?;
        let mut row = Vec::new();
        for a in att {
            let (lo, hi) = a
                .iter()
                .fold((f32::INFINITY, f32::NEG_INFINITY), |(l, h), &v| {
                    (l.min(v), h.max(v))
                });
            let span = (hi - lo).max(1e-12);
            let map: Vec<f32> = a.iter().map(|v| (v - lo) / span).collect();
            let over = overlay_saliency(&img, &map, model.cfg.vision.grid(), &geom, None, 0.7)?;
            row.push(crate::filmstrip::shrink(&over, 2));
        }
        rows.push(row);
    }
    if !rows.is_empty() {
        to_png(&grid_of(&rows)?, path)?;
    }
    Ok(drawn)
}

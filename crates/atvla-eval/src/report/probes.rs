//! Linear probes of what the vision tokens hold: the red plate's position and the button's
//! offset, in the base view and in b^gt's crop.

use super::*;

/// One linear probe: which tokens, of which model, and its held-out R² per target (`None`
/// where the target is fixed by construction: the crop is centred on the plate).
#[derive(Debug, Clone, PartialEq)]
pub struct Probe {
    pub model: String,
    pub features: &'static str,
    pub dims: usize,
    pub r2_plate: Option<f64>,
    pub r2_button_offset: f64,
}

/// Which frame of each seed the probes read.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ProbeFrame {
    /// Where the scripted expert hovers over the plate's centre before its final move (the
    /// effector's crosshair and shadow over the plate): the frame on which looking closer decides.
    Decisive,
    /// The episode's first frame (the effector at its start, away from the plate as a rule).
    First,
}

impl std::str::FromStr for ProbeFrame {
    type Err = String;

    fn from_str(s: &str) -> std::result::Result<Self, String> {
        match s {
            "decisive" => Ok(ProbeFrame::Decisive),
            "first" => Ok(ProbeFrame::First),
            _ => Err(format!("unknown frame `{s}`: decisive or first")),
        }
    }
}

/// Frames the probes read: one frame of this many seeds from the report's first seed
/// (more than a row's episodes: a 256-dimensional probe needs many more frames than 140).
pub const PROBE_FRAMES: u64 = 1000;

/// The fewest frames a 70 / 30 split with 5-fold λ selection is run on.
pub const MIN_PROBE_FRAMES: u64 = 20;

/// The frames' targets, in 448 px: the red plate's centre and the button's offset from it.
pub(crate) struct Probed {
    pub(crate) frame: RgbImage,
    pub(crate) plate: [f64; 2],
    pub(crate) offset: [f64; 2],
    /// b^gt padded and clipped as the crops of training and of the oracle row.
    pub(crate) crop_box: PixelBox,
}

/// Side, in patches, of the central block of b^gt's crop the probes read: where the button lies
/// in a crop centred on the plate (within ±37 px of the 224 crop's centre, a patch is 28 px, so
/// a `4 × 4` block, ±56 px, holds every button position).
pub(crate) const CROP_BLOCK: usize = 4;

/// Token indices of the `k × k` patches around the centre of a `g × g` grid (after `nr`
/// registers), row-major.
pub(crate) fn central_patches(g: usize, nr: usize, k: usize) -> Vec<u32> {
    let lo = (g - k) / 2;
    (lo..lo + k)
        .flat_map(|r| (lo..lo + k).map(move |c| (nr + r * g + c) as u32))
        .collect()
}

/// Token indices of the `2 × 2` patches of the `s`-px base view whose corner is nearest the plate's
/// centre `plate` (in `frame_px`-px frame coordinates; the frame is square, resized without pad).
pub(crate) fn plate_patches(
    plate: [f64; 2],
    frame_px: f64,
    s: usize,
    patch: usize,
    nr: usize,
) -> [usize; 4] {
    let g = s / patch;
    let corner = |v: f64| -> usize {
        let c = (v * s as f64 / frame_px / patch as f64).round() as usize;
        c.clamp(1, g - 1)
    };
    let (cx, cy) = (corner(plate[0]), corner(plate[1]));
    [(cy - 1, cx - 1), (cy - 1, cx), (cy, cx - 1), (cy, cx)].map(|(r, c)| nr + r * g + c)
}

/// The crop's central `side`-px square of pixels, luminance pooled `pool × pool`: a reference
/// that holds the button's offset linearly (its dark pixels' first moment), whatever a tower
/// keeps.
pub(crate) fn central_pixels(img: &ImageF32, side: usize, pool: usize) -> Vec<f64> {
    let w = img.w;
    let (lo, hi) = (w / 2 - side / 2, w / 2 + side / 2);
    let lum = |r: usize, c: usize| -> f64 {
        (0..3)
            .map(|ch| f64::from(img.data[(ch * img.h + r) * w + c]))
            .sum::<f64>()
            / 3.0
    };
    let mut v = Vec::with_capacity((hi - lo) * (hi - lo) / (pool * pool));
    for r in (lo..hi).step_by(pool) {
        for c in (lo..hi).step_by(pool) {
            let cell = (0..pool).flat_map(|i| (0..pool).map(move |j| (r + i, c + j)));
            v.push(cell.map(|(i, j)| lum(i, j)).sum::<f64>() / (pool * pool) as f64);
        }
    }
    v
}

/// The paper's register claim at this scale, and whether the crop holds what the base view
/// does not: linear probes of the red plate's position and of the button's offset from the
/// plate's centre (px) on one frame of each of `seeds` (`which`) (70 % to fit, 30 % to score). Base view
/// (224): register outputs, pooled patch tokens, the first patch token, for π0 and each model with
/// registers. b^gt's crop (re-encoded at 224, as the oracle row and training crop): the central
/// `CROP_BLOCK`² patches' embeddings before the encoder and their tokens after it, for π0 and each model
/// trained with crops, and the crop's central pixels as the reference.
pub fn probe_rows(
    m: &Manifest,
    models: &Path,
    seeds: &[u64],
    which: ProbeFrame,
) -> Result<Vec<Probe>> {
    let mut out = Vec::new();
    if (seeds.len() as u64) < MIN_PROBE_FRAMES {
        return Ok(out);
    }
    let frames = probed_frames(seeds, which)?;
    let train = seeds.len() * 7 / 10;
    let plate: Vec<[f64; 2]> = frames.iter().map(|f| f.plate).collect();
    let offset: Vec<[f64; 2]> = frames.iter().map(|f| f.offset).collect();
    let mut pixels_done = false;
    for v in [Mode::Pi0, Mode::Registers, Mode::ExternalCrop, Mode::Atvla] {
        let Some(e) = m.entry(v) else {
            continue;
        };
        let (model, _) = load(&models.join(&e.dir))?;
        let feats = features(&model, v, &frames, !pixels_done)?;
        pixels_done |= !feats[PIXELS].is_empty();
        for (k, f) in feats.iter().enumerate() {
            if f.is_empty() {
                continue;
            }
            out.push(Probe {
                model: if k == PIXELS { "–" } else { v.name() }.to_string(),
                features: FEATURES[k],
                dims: f[0].len(),
                r2_plate: (k < 3 || k == 6).then(|| probe_r2(f, &plate, train)),
                r2_button_offset: probe_r2(f, &offset, train),
            });
        }
    }
    Ok(out)
}

/// What each feature set of [`features`] is.
const FEATURES: [&str; 7] = [
    "base view: register outputs",
    "base view: pooled patch tokens",
    "base view: first patch token",
    "b^gt crop: central 4×4 patch embeddings (before the encoder)",
    "b^gt crop: central 4×4 patch tokens",
    "b^gt crop: central 112×112 px (luminance, pooled 4×4; no model)",
    "base view: the 2×2 patch tokens nearest the plate's centre",
];
/// The model-free feature set (the crop's pixels), read once.
const PIXELS: usize = 5;

/// One frame of each seed (`which`) with its targets and b^gt's padded crop box.
fn probed_frames(seeds: &[u64], which: ProbeFrame) -> Result<Vec<Probed>> {
    let px = atvla_sim::scene::MAIN_SIZE as f64;
    let mut frames = Vec::with_capacity(seeds.len());
    for &seed in seeds {
        let env = Env::new(seed);
        let t = env.scene().target();
        let obs = match which {
            ProbeFrame::First => env.observe(),
            ProbeFrame::Decisive => decisive_frame(seed)?.0,
        };
        let frame = obs.image;
        let crop_box = env.scene().task_box().pad_clip(frame.width, frame.height);
        frames.push(Probed {
            frame,
            plate: [t.centre[0] * px, t.centre[1] * px],
            offset: [
                (t.button[0] - t.centre[0]) * px,
                (t.button[1] - t.centre[1]) * px,
            ],
            crop_box,
        });
    }
    Ok(frames)
}

/// The feature sets of [`FEATURES`] of `model` (variant `v`) on every frame, one row per frame;
/// a set the variant does not have stays empty (the base view for the external-crop model, the
/// crop for the registers model, the pixels unless `pixels`).
fn features(
    model: &Pi0Model,
    v: Mode,
    frames: &[Probed],
    pixels: bool,
) -> Result<[Vec<Vec<f64>>; 7]> {
    let row = |t: Tensor| -> Result<Vec<f64>> {
        Ok(t.flatten_all()?
            .to_vec1::<f32>()?
            .into_iter()
            .map(f64::from)
            .collect())
    };
    let px = atvla_sim::scene::MAIN_SIZE as f64;
    let vision = &model.encoder.vision;
    let s = model.cfg.vision.image_size;
    let nr = model.cfg.vision.num_registers;
    let base_view = v != Mode::ExternalCrop;
    let crop_view = v != Mode::Registers;
    let patch = model.cfg.vision.patch_size;
    let centre = central_patches(model.cfg.vision.grid(), nr, CROP_BLOCK);
    let idx = Tensor::new(centre.as_slice(), &model.device)?;
    // Base view: registers, pooled patches, first patch; crop: embeddings, tokens; pixels.
    let mut feats: [Vec<Vec<f64>>; 7] = Default::default();
    for f in frames {
        if base_view {
            let (x, _) = resize_with_pad(&f.frame, s, s)?;
            let x = Tensor::from_vec(x.data, (1, 3, s, s), &model.device)?;
            let tok = vision.forward(&x, model.kernels)?.tokens.squeeze(0)?;
            let n = tok.dim(0)?;
            if nr > 0 {
                feats[0].push(row(tok.narrow(0, 0, nr)?)?);
            }
            feats[1].push(row(tok.narrow(0, nr, n - nr)?.mean(0)?)?);
            feats[2].push(row(tok.narrow(0, nr, 1)?)?);
            let near = plate_patches(f.plate, px, s, model.cfg.vision.patch_size, nr);
            let near = Tensor::new(&near.map(|i| i as u32), &model.device)?;
            feats[6].push(row(tok.index_select(&near, 0)?)?);
        }
        if crop_view {
            let c = crop_and_resize(&f.frame, f.crop_box, s)?;
            if pixels {
                feats[PIXELS].push(central_pixels(&c, CROP_BLOCK * patch, 4));
            }
            let x = Tensor::from_vec(c.data, (1, 3, s, s), &model.device)?;
            let emb = vision.patch_embeddings(&x)?.squeeze(0)?;
            let first: Vec<u32> = centre.iter().map(|&i| i - nr as u32).collect();
            let first = Tensor::new(first.as_slice(), &model.device)?;
            feats[3].push(row(emb.index_select(&first, 0)?)?);
            let tok = vision.forward(&x, model.kernels)?.tokens.squeeze(0)?;
            feats[4].push(row(tok.index_select(&idx, 0)?)?);
        }
    }
    Ok(feats)
}

/// `atvla demo probe`: the probe table of the models in `models` on `frames` frames, in Markdown.
pub fn probe_table(
    models: &Path,
    frames: u64,
    seed_start: Option<u64>,
    which: ProbeFrame,
) -> Result<String> {
    if frames < MIN_PROBE_FRAMES {
        fail!(
            "--frames must be at least {MIN_PROBE_FRAMES} (the probes fit on 70 % and score the rest)"
        );
    }
    let m = manifest::read(models)?;
    let start = seed_start.unwrap_or(m.eval_seed_start);
    let seeds: Vec<u64> = (start..start + frames).collect();
    let mut t = String::from(
        "| model | features | dims | R² plate position | R² button offset |\n|---|---|---:|---:|---:|\n",
    );
    for p in probe_rows(&m, models, &seeds, which)? {
        t += &probe_line(&p);
        t.push('\n');
    }
    Ok(t)
}

/// One row of the probe table.
pub(crate) fn probe_line(p: &Probe) -> String {
    format!(
        "| {} | {} | {} | {} | {:.3} |",
        p.model,
        p.features,
        p.dims,
        p.r2_plate.map_or("–".to_string(), |r| format!("{r:.3}")),
        p.r2_button_offset
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The probes' block covers every button position of b^gt's crop, and reads the patches the
    /// grid has there.
    #[test]
    fn the_central_block_holds_the_buttons_spread() {
        use atvla_sim::scene::{BUTTON_SIZE_PX, BUTTON_SPREAD_PX, TASK_BOX_SIDE_PX};
        // The 224 crop of the padded window: 1.2 · 168 px of 448 → 224 px.
        let zoom = 224.0 / (1.2 * TASK_BOX_SIDE_PX);
        let reach = (BUTTON_SPREAD_PX + 0.5 * BUTTON_SIZE_PX) * zoom;
        assert!(reach <= 0.5 * (CROP_BLOCK * 28) as f64, "{reach}");
        // 8 × 8 grid after 4 registers: rows and columns 2..6.
        // The report's labels name the block the features read.
        let k = format!("{CROP_BLOCK}×{CROP_BLOCK} patch");
        assert!(FEATURES[3].contains(&k) && FEATURES[4].contains(&k));
        let side = format!("{0}×{0} px", CROP_BLOCK * 28);
        assert!(FEATURES[PIXELS].contains(&side), "{}", FEATURES[PIXELS]);
        let idx = central_patches(8, 4, CROP_BLOCK);
        let want: Vec<u32> = (2..6u32)
            .flat_map(|r| (2..6u32).map(move |c| 4 + r * 8 + c))
            .collect();
        assert_eq!(idx, want);
        // The pixels: the central 112 px pooled 4 × 4, the mean of each cell.
        let (h, w) = (224, 224);
        let data: Vec<f32> = (0..3 * h * w).map(|i| ((i % w) / 4) as f32).collect();
        let img = ImageF32 { h, w, data };
        let v = central_pixels(&img, 112, 4);
        assert_eq!(v.len(), 28 * 28);
        // Columns 56..168 in cells of 4: the cell's column index / 4, 14 + j.
        for (j, &x) in v[..28].iter().enumerate() {
            assert!((x - (14 + j) as f64).abs() < 1e-12, "{j}: {x}");
        }
    }
}

//! `atvla look`: where does the policy look? One AtVLA step on real images with refinement
//! forced, writing the rollout saliency of every camera over its image (with the chosen crop box)
//! and the crop as it is re-encoded, as PNGs, plus the diagnostics as JSON.

use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use atvla::data::image::{crop_and_resize, overlay_saliency, resize_with_pad, to_png, RgbImage};
use atvla::policy::atvla::{AtvlaPolicy, Mode, Observation, PolicyConfig};

use crate::policy_load::{self, PolicyArgs};

#[derive(clap::Args)]
pub struct LookArgs {
    /// The policy (refinement is always forced here; --tau and --no-refine do not apply).
    #[command(flatten)]
    pub policy: PolicyArgs,
    /// One PNG/JPEG per camera, in the model's camera order.
    #[arg(long = "image", required = true)]
    pub images: Vec<PathBuf>,
    #[arg(long)]
    pub prompt: String,
    /// Normalised state, comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "0")]
    pub state: Vec<f32>,
    #[arg(long, default_value = "look-out")]
    pub out: PathBuf,
}

fn read_image(p: &PathBuf) -> Result<RgbImage> {
    let img = image::open(p)
        .with_context(|| format!("reading {}", p.display()))?
        .to_rgb8();
    let (w, h) = img.dimensions();
    Ok(RgbImage::new(h as usize, w as usize, img.into_raw())?)
}

pub fn run(a: LookArgs) -> Result<()> {
    if a.images.is_empty() {
        bail!("give at least one --image");
    }
    if a.policy.knobs.no_refine || a.policy.knobs.tau.is_some() {
        bail!("`look` always refines: drop --tau / --no-refine");
    }
    let mut policy_args = a.policy.clone();
    policy_args.knobs.force_refine = true;
    let opened = policy_load::open(&policy_args, "libero")?;
    opened.log();
    let (model, tok, knobs) = (opened.model, opened.tokenizer, opened.knobs);
    let images: Vec<RgbImage> = a.images.iter().map(read_image).collect::<Result<_>>()?;
    let size = model.cfg.vision.image_size;
    let grid = model.cfg.vision.grid();
    let policy = AtvlaPolicy::new(
        model,
        Some(tok),
        PolicyConfig {
            return_saliency: true,
            ..knobs.policy_config(Mode::Atvla, 0)
        },
    )?;
    let obs = Observation {
        images: images.iter().cloned().map(Some).collect(),
        state: a.state.clone(),
        prompt: a.prompt.clone(),
        crop: None,
    };
    let out = policy.infer(&obs)?;
    let d = &out.diagnostics;
    std::fs::create_dir_all(&a.out)?;
    for (cam, map) in d.saliency.iter().flatten() {
        let img = &images[*cam];
        let (_, geom) = resize_with_pad(img, size, size)?;
        let boxed = d.crop.filter(|c| c.camera == *cam).map(|c| c.box_original);
        let over = overlay_saliency(img, &map.values, grid, &geom, boxed, 0.55)?;
        let p = a.out.join(format!("saliency_cam{cam}.png"));
        to_png(&over, &p)?;
        println!("wrote {}", p.display());
    }
    if let Some((cam, b)) = d.crop.map(|c| (c.camera, c.box_original)) {
        let crop = crop_and_resize(&images[cam], b, size)?.to_u8();
        let p = a.out.join("crop.png");
        to_png(&crop, &p)?;
        println!("wrote {} (camera {cam}, box {b})", p.display());
    } else {
        match &d.invalid_reason {
            Some(reason) => println!("no crop: {reason}"),
            None => println!("no crop: refinement skipped"),
        }
    }
    let j = serde_json::to_string_pretty(d)?;
    std::fs::write(a.out.join("diagnostics.json"), &j)?;
    println!("U = {:?}, refined = {}", d.uncertainty, d.refined);
    Ok(())
}

//! `atvla look`: where does the policy look? One AtVLA step on real images with refinement
//! forced, writing the rollout saliency of every camera over its image (with the chosen crop box)
//! and the crop as it is re-encoded, as PNGs, plus the diagnostics as JSON.

use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use atvla::data::image::{crop_and_resize, overlay_saliency, resize_with_pad, to_png, ImageU8};
use atvla::data::tokenizer::{PromptStyle, PromptTokenizer};
use atvla::model::Pi0Model;
use atvla::policy::atvla::{AtvlaPolicy, Mode, Observation, PolicyConfig};
use candle_core::DType;

use crate::device::DeviceArg;
use crate::knobs::KnobArgs;

#[derive(clap::Args)]
pub struct LookArgs {
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// tokenizer.json (default: CHECKPOINT/tokenizer.json).
    #[arg(long)]
    pub tokenizer: Option<PathBuf>,
    /// One PNG/JPEG per camera, in the model's camera order.
    #[arg(long = "image", required = true)]
    pub images: Vec<PathBuf>,
    #[arg(long)]
    pub prompt: String,
    /// Normalised state, comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "0")]
    pub state: Vec<f32>,
    /// Embodiment (preset or JSON file) supplying h, D_tr and K; refinement is always forced here.
    #[arg(long, default_value = "libero")]
    pub embodiment: String,
    /// h: near-term actions whose attention forms the map (default: the embodiment's).
    #[arg(long)]
    pub executed: Option<usize>,
    /// D_tr for the reported U_t, comma-separated (default: the embodiment's).
    #[arg(long, value_delimiter = ',')]
    pub translational_dims: Option<Vec<usize>>,
    /// K samples for the reported U_t (default: the embodiment's).
    #[arg(long)]
    pub samples: Option<usize>,
    /// Where the model runs: cpu, cuda or cuda:N (CUDA needs a build with `--features cuda`).
    #[arg(long, default_value = "cpu")]
    pub device: DeviceArg,
    #[arg(long, default_value = "look-out")]
    pub out: PathBuf,
}

fn read_image(p: &PathBuf) -> Result<ImageU8> {
    let img = image::open(p)
        .with_context(|| format!("reading {}", p.display()))?
        .to_rgb8();
    let (w, h) = img.dimensions();
    Ok(ImageU8::new(h as usize, w as usize, img.into_raw())?)
}

pub fn run(a: LookArgs) -> Result<()> {
    if a.images.is_empty() {
        bail!("give at least one --image");
    }
    let embodiment = atvla_embodiment::Embodiment::load(&a.embodiment)?;
    let knobs = KnobArgs {
        force_refine: true,
        executed: a.executed,
        translational_dims: a.translational_dims.clone(),
        samples: a.samples,
        tau: None,
    }
    .resolve(embodiment.atvla())?;
    let dev = a.device.open()?;
    let model = Pi0Model::from_dir(&a.checkpoint, DType::F32, &dev)?;
    let tok_path = a
        .tokenizer
        .clone()
        .unwrap_or_else(|| a.checkpoint.join("tokenizer.json"));
    let tok = PromptTokenizer::from_file(&tok_path, model.cfg.max_token_len, PromptStyle::OpenPi)?;
    let images: Vec<ImageU8> = a.images.iter().map(read_image).collect::<Result<_>>()?;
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
        external_box: None,
        crop_camera: 0,
    };
    let out = policy.infer(&obs)?;
    let d = &out.diagnostics;
    std::fs::create_dir_all(&a.out)?;
    for (cam, map) in d.saliency.iter().flatten() {
        let img = &images[*cam];
        let (_, geom) = resize_with_pad(img, size, size)?;
        let boxed = (d.view == Some(*cam)).then_some(d.box_original).flatten();
        let over = overlay_saliency(img, &map.values, grid, &geom, boxed, 0.55)?;
        let p = a.out.join(format!("saliency_cam{cam}.png"));
        to_png(&over, &p)?;
        println!("wrote {}", p.display());
    }
    if let (Some(cam), Some(b)) = (d.view, d.box_original) {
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

//! Writes a tabletop episode's camera frames as PNGs for review: the first frame, the frame just
//! before the expert's press, and both downsampled to the policy's 224 (2×2 box filter), where
//! the button is 2 px.
//!
//! `cargo run -p atvla-sim --example render -- SEED OUT_DIR`

use std::path::PathBuf;

use atvla_sim::record::expert_episode;
use atvla_sim::ExpertConfig;
use atvla_types::RgbImage;

fn save(img: &RgbImage, path: &std::path::Path) -> Result<(), Box<dyn std::error::Error>> {
    image::save_buffer(
        path,
        &img.data,
        img.width as u32,
        img.height as u32,
        image::ExtendedColorType::Rgb8,
    )?;
    println!("{}", path.display());
    Ok(())
}

/// Halves an image by averaging 2×2 blocks.
fn half(img: &RgbImage) -> RgbImage {
    let (h, w) = (img.height / 2, img.width / 2);
    let mut data = Vec::with_capacity(h * w * 3);
    for y in 0..h {
        for x in 0..w {
            for c in 0..3 {
                let at = |dy: usize, dx: usize| {
                    img.data[((2 * y + dy) * img.width + 2 * x + dx) * 3 + c] as u32
                };
                data.push(((at(0, 0) + at(0, 1) + at(1, 0) + at(1, 1) + 2) / 4) as u8);
            }
        }
    }
    RgbImage {
        height: h,
        width: w,
        data,
    }
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut args = std::env::args().skip(1);
    let seed: u64 = args.next().as_deref().unwrap_or("0").parse()?;
    let out = PathBuf::from(args.next().unwrap_or_else(|| ".".into()));
    std::fs::create_dir_all(&out)?;
    let ep = expert_episode(seed, &ExpertConfig::default())?;
    let steps = &ep.steps;
    println!(
        "seed {seed}: \"{}\", {} steps, success {}",
        ep.instruction,
        steps.len(),
        ep.success
    );
    let (first, _) = &steps[0];
    let (last, _) = &steps[steps.len() - 1];
    save(&first.image, &out.join(format!("seed{seed}_main.png")))?;
    save(
        &half(&first.image),
        &out.join(format!("seed{seed}_main224.png")),
    )?;
    save(&last.image, &out.join(format!("seed{seed}_main_last.png")))?;
    save(
        &half(&last.image),
        &out.join(format!("seed{seed}_main224_last.png")),
    )?;
    Ok(())
}

//! One picture per episode: the main-camera frame of every policy call, left to right and top
//! to bottom, each shrunk by an integer factor, with the crop box drawn (magenta) on the calls
//! whose refinement cropped the main camera and a coloured bar under each frame: grey for the
//! confident path, magenta for a refined call, orange for a fired call with an invalid rollout.

use atvla::data::image::{to_png, RgbImage};

use crate::closed_loop::{Call, Episode};
use crate::error::{Error, Result};

const MAGENTA: [u8; 3] = [230, 30, 200];
const ORANGE: [u8; 3] = [240, 140, 20];
const GREY: [u8; 3] = [150, 150, 150];
const BAR: usize = 4;
const GAP: usize = 2;

/// `img` shrunk by `f` (box filter over `f × f` blocks).
pub fn shrink(img: &RgbImage, f: usize) -> RgbImage {
    let (h, w) = (img.height / f, img.width / f);
    let mut data = vec![0u8; h * w * 3];
    for r in 0..h {
        for c in 0..w {
            for ch in 0..3 {
                let mut s = 0u32;
                for dr in 0..f {
                    for dc in 0..f {
                        s += img.data[((r * f + dr) * img.width + c * f + dc) * 3 + ch] as u32;
                    }
                }
                data[(r * w + c) * 3 + ch] = (s / (f * f) as u32) as u8;
            }
        }
    }
    RgbImage {
        height: h,
        width: w,
        data,
    }
}

fn put(img: &mut RgbImage, r: usize, c: usize, rgb: [u8; 3]) {
    if r < img.height && c < img.width {
        let i = (r * img.width + c) * 3;
        img.data[i..i + 3].copy_from_slice(&rgb);
    }
}

/// The outline of `b` (fractions of the frame), 1 px wide.
pub fn draw_box(img: &mut RgbImage, b: [f32; 4], rgb: [u8; 3]) {
    let px = |v: f32, n: usize| ((v.clamp(0.0, 1.0) * n as f32) as usize).min(n.saturating_sub(1));
    let (x1, y1, x2, y2) = (
        px(b[0], img.width),
        px(b[1], img.height),
        px(b[2], img.width),
        px(b[3], img.height),
    );
    for x in x1..=x2 {
        put(img, y1, x, rgb);
        put(img, y2, x, rgb);
    }
    for y in y1..=y2 {
        put(img, y, x1, rgb);
        put(img, y, x2, rgb);
    }
}

fn bar_colour(c: &Call) -> [u8; 3] {
    if c.refined {
        MAGENTA
    } else if c.fired && c.invalid {
        ORANGE
    } else {
        GREY
    }
}

/// The filmstrip of `ep` (its frames must have been kept), `per_row` frames a row, each frame
/// shrunk by `shrink_by`.
pub fn render(ep: &Episode, per_row: usize, shrink_by: usize) -> Result<RgbImage> {
    if ep.frames.is_empty() || ep.frames.len() != ep.calls.len() {
        return Err(Error::Config(format!(
            "episode {}: {} frames for {} calls (run with keep_frames)",
            ep.seed,
            ep.frames.len(),
            ep.calls.len()
        )));
    }
    if per_row == 0 || shrink_by == 0 {
        return Err(Error::Config("per_row and shrink_by must be ≥ 1".into()));
    }
    let tiles: Vec<RgbImage> = ep
        .frames
        .iter()
        .zip(&ep.calls)
        .map(|(f, c)| {
            let mut t = shrink(f, shrink_by);
            if let (true, Some(b)) = (c.refined, c.crop_box) {
                draw_box(&mut t, b, MAGENTA);
            }
            t
        })
        .collect();
    let (th, tw) = (tiles[0].height, tiles[0].width);
    let cols = per_row.min(tiles.len());
    let rows = tiles.len().div_ceil(cols);
    let cell_h = th + BAR + GAP;
    let cell_w = tw + GAP;
    let mut out = RgbImage::filled(rows * cell_h, cols * cell_w, [255, 255, 255])?;
    for (i, (t, c)) in tiles.iter().zip(&ep.calls).enumerate() {
        let (r0, c0) = ((i / cols) * cell_h, (i % cols) * cell_w);
        for r in 0..t.height {
            for x in 0..t.width {
                let s = (r * t.width + x) * 3;
                put(
                    &mut out,
                    r0 + r,
                    c0 + x,
                    [t.data[s], t.data[s + 1], t.data[s + 2]],
                );
            }
        }
        for r in 0..BAR {
            for x in 0..t.width {
                put(&mut out, r0 + th + r, c0 + x, bar_colour(c));
            }
        }
    }
    Ok(out)
}

/// [`render`] written as a PNG.
pub fn write(ep: &Episode, path: &std::path::Path, per_row: usize, shrink_by: usize) -> Result<()> {
    Ok(to_png(&render(ep, per_row, shrink_by)?, path)?)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn boxes_and_bars_land_where_they_should() -> Result<()> {
        let frame = RgbImage::filled(8, 8, [10, 10, 10])?;
        let ep = Episode {
            seed: 1,
            success: false,
            steps: 2,
            instruction: String::new(),
            final_distance_px: 10.0,
            reached: false,
            final_offset_px: [0.0; 2],
            button_offset_px: [0.0; 2],
            calls: vec![
                Call::default(),
                Call {
                    fired: true,
                    refined: true,
                    crop_box: Some([0.25, 0.25, 0.75, 0.75]),
                    ..Call::default()
                },
            ],
            frames: vec![frame.clone(), frame],
        };
        let img = render(&ep, 2, 2)?;
        // Two 4×4 tiles side by side, each with a 4-row bar and a 2-px gap.
        assert_eq!((img.height, img.width), (4 + BAR + GAP, 2 * (4 + GAP)));
        assert_eq!(img.pixel(0, 0), [10, 10, 10]);
        assert_eq!(img.pixel(4, 0), GREY);
        let x0 = 4 + GAP;
        assert_eq!(img.pixel(4, x0), MAGENTA);
        // The second tile's box starts at (1, 1) of the 4×4 tile.
        assert_eq!(img.pixel(1, x0 + 1), MAGENTA);
        assert_eq!(img.pixel(0, x0), [10, 10, 10]);
        Ok(())
    }
}

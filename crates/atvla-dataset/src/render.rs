//! A picture of one sample for `atvla dataset show`: the camera frame scaled up (nearest
//! neighbour) with its task-relevant box outlined, above a bar chart of the action chunk's
//! first steps (one row per step, one bar per action dimension, scaled by the largest |value|
//! shown; green ≥ 0, red < 0; padded steps drawn grey).

use atvla_types::{PixelBox, RgbImage};

const BOX: [u8; 3] = [255, 40, 40];
const POS: [u8; 3] = [40, 200, 80];
const NEG: [u8; 3] = [220, 60, 60];
const PAD: [u8; 3] = [150, 150, 150];
const BG: [u8; 3] = [24, 24, 24];

/// `actions` is row-major `[steps, dim]`, `pad[s]` marks repeated (padded) steps.
pub fn render_sample(
    frame: &RgbImage,
    bbox: Option<PixelBox>,
    actions: &[f32],
    dim: usize,
    pad: &[bool],
    scale: usize,
) -> RgbImage {
    let scale = scale.max(1);
    let (w, h) = (frame.width * scale, frame.height * scale);
    let steps = actions.len().checked_div(dim).unwrap_or(0);
    let row_h = 12;
    let chart_h = steps * row_h + if steps > 0 { 4 } else { 0 };
    let width = w.max(dim * 6);
    let height = h + chart_h;
    let mut out = RgbImage {
        height,
        width,
        data: BG.repeat(width * height),
    };
    let mut put = |x: usize, y: usize, c: [u8; 3]| {
        if x < width && y < height {
            let o = (y * width + x) * 3;
            out.data[o..o + 3].copy_from_slice(&c);
        }
    };
    for y in 0..h {
        for x in 0..w {
            put(x, y, frame.pixel(y / scale, x / scale));
        }
    }
    if let Some(b) = bbox {
        let [x0, y0, x1, y1] = b.to_array();
        // The outline sits on the box's boundary pixels (box coordinates are pixel corners).
        let px = |v: f64| (v * scale as f64).round() as usize;
        let (x0, y0, x1, y1) = (
            px(x0),
            px(y0),
            px(x1).saturating_sub(1),
            px(y1).saturating_sub(1),
        );
        for t in 0..scale.clamp(1, 2) {
            for x in x0..=x1 {
                put(x, y0 + t, BOX);
                put(x, y1.saturating_sub(t), BOX);
            }
            for y in y0..=y1 {
                put(x0 + t, y, BOX);
                put(x1.saturating_sub(t), y, BOX);
            }
        }
    }
    let peak = actions
        .iter()
        .fold(0f32, |m, v| m.max(v.abs()))
        .max(f32::MIN_POSITIVE);
    let bar_w = (width / dim.max(1)).max(2);
    for s in 0..steps {
        let top = h + 4 + s * row_h;
        let mid = top + row_h / 2;
        for d in 0..dim {
            let v = actions[s * dim + d];
            let len = ((v.abs() / peak) * (row_h as f32 / 2.0 - 1.0)).round() as usize;
            let c = if pad.get(s).copied().unwrap_or(false) {
                PAD
            } else if v >= 0.0 {
                POS
            } else {
                NEG
            };
            for x in d * bar_w + 1..(d + 1) * bar_w - 1 {
                for k in 0..=len {
                    put(x, if v >= 0.0 { mid - k } else { mid + k }, c);
                }
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn box_outline_and_bars_land_where_expected() {
        let frame = RgbImage {
            height: 4,
            width: 5,
            data: vec![0; 60],
        };
        let img = render_sample(
            &frame,
            Some(PixelBox::new(1.0, 1.0, 3.0, 3.0)),
            &[1.0, -0.5],
            2,
            &[false],
            2,
        );
        // 5 px × 2 = 10, widened to 6 px per action dimension.
        assert_eq!((img.width, img.height), (12, 8 + 16));
        let at = |x: usize, y: usize| {
            img.data[(y * img.width + x) * 3..(y * img.width + x) * 3 + 3].to_vec()
        };
        assert_eq!(at(2, 2), BOX.to_vec()); // top-left corner of the box, scaled by 2
        assert_eq!(at(5, 5), BOX.to_vec()); // bottom-right boundary pixel
        assert_eq!(at(0, 0), vec![0, 0, 0]); // outside the box: the frame
        let mid = 8 + 4 + 6;
        assert_eq!(at(2, mid - 5), POS.to_vec()); // full-height positive bar of dim 0
        assert_eq!(at(7, mid + 2), NEG.to_vec()); // half-height negative bar of dim 1
        assert_eq!(at(7, mid - 2), BG.to_vec());
    }
}

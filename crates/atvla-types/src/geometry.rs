//! Boxes and pi0's resize-with-pad geometry.
//!
//! # Coordinates
//!
//! Boxes ([`PixelBox`]) are `[x1, y1, x2, y2]` in continuous pixel-edge coordinates: pixel
//! `(r, c)` covers `[c, c+1) × [r, r+1)`, so a box over the whole `W × H` image is `[0, 0, W, H]`
//! and its side is `x2 − x1`. Pixel centres sit at `c + 0.5`. A box is in the frame of the image
//! it came from (the original observation or the 224 model input); [`ResizePad`] maps between the
//! two exactly as LeRobot/openpi's `resize_with_pad_torch` resizes (the pixel resampling itself is
//! `atvla::data::image::resize_with_pad`).

use crate::ShapeError;

/// Fraction of the side added on each side of a ground-truth box b^gt before it is cropped
/// ([`PixelBox::pad_clip`]): the window search's padding (Appendix "Contrastive Window Search"),
/// so ground-truth crops in training frame their target as the search's crops do at deployment.
pub const GT_PADDING: f64 = 0.1;

/// Geometry of `resize_with_pad` (LeRobot/openpi `resize_with_pad_torch`): the single source of truth for the forward map
/// (original → model input) and its inverse (model input → original), shared with the crop-window
/// search.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ResizePad {
    /// Original height `H_I`.
    pub in_h: usize,
    /// Original width `W`.
    pub in_w: usize,
    /// Model input height (224).
    pub out_h: usize,
    /// Model input width (224).
    pub out_w: usize,
    /// Resized content height `int(H / ratio)`.
    pub new_h: usize,
    /// Resized content width `int(W / ratio)`.
    pub new_w: usize,
    /// Rows of padding above the content, `floor((out_h − new_h) / 2)`.
    pub pad_top: usize,
    /// Columns of padding left of the content, `floor((out_w − new_w) / 2)`.
    pub pad_left: usize,
}

impl ResizePad {
    /// Mirrors LeRobot/openpi `resize_with_pad_torch`'s size arithmetic exactly (Python floats and
    /// `int()` truncation), including the skip when the image already has the target size.
    pub fn new(in_h: usize, in_w: usize, out_h: usize, out_w: usize) -> Result<Self, ShapeError> {
        if in_h == 0 || in_w == 0 || out_h == 0 || out_w == 0 {
            return Err(ShapeError::Empty {
                height: in_h.min(out_h),
                width: in_w.min(out_w),
            });
        }
        let (new_h, new_w) = if in_h == out_h && in_w == out_w {
            (in_h, in_w)
        } else {
            let ratio = (in_w as f64 / out_w as f64).max(in_h as f64 / out_h as f64);
            // `as usize` truncates toward zero like Python's int() for positive values.
            (
                (in_h as f64 / ratio) as usize,
                (in_w as f64 / ratio) as usize,
            )
        };
        if new_h == 0 || new_w == 0 || new_h > out_h || new_w > out_w {
            return Err(ShapeError::DegenerateResize {
                in_h,
                in_w,
                out_h,
                out_w,
            });
        }
        Ok(Self {
            in_h,
            in_w,
            out_h,
            out_w,
            new_h,
            new_w,
            pad_top: (out_h - new_h) / 2,
            pad_left: (out_w - new_w) / 2,
        })
    }

    /// Original pixels per resized pixel along x (`W / new_w`; F.interpolate's per-axis scale).
    pub fn scale_x(&self) -> f64 {
        self.in_w as f64 / self.new_w as f64
    }

    /// Original pixels per resized pixel along y (`H / new_h`).
    pub fn scale_y(&self) -> f64 {
        self.in_h as f64 / self.new_h as f64
    }

    /// Maps a point (pixel-edge coordinates) of the original image into the model input frame.
    /// With align_corners=False, edge coordinates scale exactly: `u = x / scale_x + pad_left`.
    pub fn to_input(&self, x: f64, y: f64) -> (f64, f64) {
        (
            x / self.scale_x() + self.pad_left as f64,
            y / self.scale_y() + self.pad_top as f64,
        )
    }

    /// Inverse of [`Self::to_input`]: model-input point → original image point.
    pub fn to_original(&self, u: f64, v: f64) -> (f64, f64) {
        (
            (u - self.pad_left as f64) * self.scale_x(),
            (v - self.pad_top as f64) * self.scale_y(),
        )
    }

    /// The non-padding region of the model input.
    pub fn content_box(&self) -> PixelBox {
        PixelBox::new(
            self.pad_left as f64,
            self.pad_top as f64,
            (self.pad_left + self.new_w) as f64,
            (self.pad_top + self.new_h) as f64,
        )
    }
}

/// An axis-aligned box `[x1, y1, x2, y2]` in pixel-edge coordinates (see the module docs). The
/// frame (original observation or 224 model input) is a property of where a box comes from; the
/// conversions between frames are named ([`Self::to_input`], [`Self::to_original`],
/// [`Self::normalized`]). Serialised as the array `[x1, y1, x2, y2]`.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(from = "[f64; 4]", into = "[f64; 4]")]
pub struct PixelBox {
    pub x1: f64,
    pub y1: f64,
    pub x2: f64,
    pub y2: f64,
}

impl PixelBox {
    pub const fn new(x1: f64, y1: f64, x2: f64, y2: f64) -> Self {
        Self { x1, y1, x2, y2 }
    }

    /// The whole `w × h` image, `[0, 0, w, h]`.
    pub fn image(w: usize, h: usize) -> Self {
        Self::new(0.0, 0.0, w as f64, h as f64)
    }

    pub fn width(&self) -> f64 {
        self.x2 - self.x1
    }

    pub fn height(&self) -> f64 {
        self.y2 - self.y1
    }

    /// `min(width, height)`, the side the minimum-size rule reads.
    pub fn min_side(&self) -> f64 {
        self.width().min(self.height())
    }

    pub fn is_finite(&self) -> bool {
        self.to_array().iter().all(|v| v.is_finite())
    }

    /// Positive width and height (false for NaN coordinates).
    pub fn is_proper(&self) -> bool {
        self.x2 > self.x1 && self.y2 > self.y1
    }

    /// Whether `other` lies inside `self` (edges included).
    pub fn contains(&self, other: &PixelBox) -> bool {
        other.x1 >= self.x1 && other.y1 >= self.y1 && other.x2 <= self.x2 && other.y2 <= self.y2
    }

    /// Intersection with `other`; not [`Self::is_proper`] when they do not overlap.
    pub fn intersect(&self, other: &PixelBox) -> Self {
        Self::new(
            self.x1.max(other.x1),
            self.y1.max(other.y1),
            self.x2.min(other.x2),
            self.y2.min(other.y2),
        )
    }

    /// The box grown by `m` pixels on every side.
    pub fn grow(&self, m: f64) -> Self {
        Self::new(self.x1 - m, self.y1 - m, self.x2 + m, self.y2 + m)
    }

    /// b^gt as training crops it: grown by [`GT_PADDING`] of its side on each side, clipped to
    /// the `w × h` image.
    pub fn pad_clip(&self, w: usize, h: usize) -> Self {
        let (mx, my) = (self.width() * GT_PADDING, self.height() * GT_PADDING);
        Self::new(self.x1 - mx, self.y1 - my, self.x2 + mx, self.y2 + my)
            .intersect(&Self::image(w, h))
    }

    /// Original-image box → model-input frame of `g` (no clipping).
    pub fn to_input(&self, g: &ResizePad) -> Self {
        let (x1, y1) = g.to_input(self.x1, self.y1);
        let (x2, y2) = g.to_input(self.x2, self.y2);
        Self::new(x1, y1, x2, y2)
    }

    /// Model-input box of `g` → original image (no clipping), the inverse of `resize_with_pad`.
    pub fn to_original(&self, g: &ResizePad) -> Self {
        let (x1, y1) = g.to_original(self.x1, self.y1);
        let (x2, y2) = g.to_original(self.x2, self.y2);
        Self::new(x1, y1, x2, y2)
    }

    /// `(x1/W, y1/H, x2/W, y2/H)` of a box in a `w × h` image: the crop-position MLP's input `b`
    /// (eq. `eq:aug-prefix`).
    pub fn normalized(&self, w: usize, h: usize) -> [f32; 4] {
        let (w, h) = (w as f64, h as f64);
        [
            (self.x1 / w) as f32,
            (self.y1 / h) as f32,
            (self.x2 / w) as f32,
            (self.y2 / h) as f32,
        ]
    }

    pub fn to_array(&self) -> [f64; 4] {
        [self.x1, self.y1, self.x2, self.y2]
    }

    /// A box stored at f32 precision (the box sidecar, the simulator's annotations), exactly.
    pub fn from_f32([x1, y1, x2, y2]: [f32; 4]) -> Self {
        Self::new(x1.into(), y1.into(), x2.into(), y2.into())
    }

    /// `[x1, y1, x2, y2]` rounded to f32, the precision the box sidecar stores.
    pub fn to_f32(&self) -> [f32; 4] {
        self.to_array().map(|v| v as f32)
    }
}

impl From<[f64; 4]> for PixelBox {
    fn from([x1, y1, x2, y2]: [f64; 4]) -> Self {
        Self::new(x1, y1, x2, y2)
    }
}

impl From<PixelBox> for [f64; 4] {
    fn from(b: PixelBox) -> Self {
        b.to_array()
    }
}

impl std::fmt::Display for PixelBox {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "[{}, {}, {}, {}]", self.x1, self.y1, self.x2, self.y2)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn geometry_matches_python_arithmetic() {
        // (H, W) -> (new_h, new_w, pad_top, pad_left), values from Python's
        // `ratio = max(W/224, H/224); int(H/ratio), int(W/ratio)`.
        for (h, w, nh, nw) in [
            (224usize, 224usize, 224usize, 224usize),
            (256, 256, 224, 224),
            (480, 640, 168, 224),
            (640, 480, 224, 168),
            (100, 1000, 22, 224),
            (257, 999, 57, 224),
            (720, 1280, 126, 224),
            (225, 225, 223, 223), // 225/(225/224) = 223.99999999999997 -> 223
            (300, 224, 224, 167),
        ] {
            let g = ResizePad::new(h, w, 224, 224).unwrap();
            assert_eq!((g.new_h, g.new_w), (nh, nw), "{h}x{w}");
            assert_eq!(g.pad_top, (224 - nh) / 2);
            assert_eq!(g.pad_left, (224 - nw) / 2);
        }
        let g = ResizePad::new(480, 640, 224, 224).unwrap();
        assert_eq!((g.pad_top, g.pad_left), (28, 0));
        assert!(matches!(
            ResizePad::new(1, 1000, 224, 224),
            Err(ShapeError::DegenerateResize { .. })
        ));
        assert!(ResizePad::new(0, 10, 224, 224).is_err());
    }

    #[test]
    fn forward_inverse_round_trip() {
        for (h, w) in [(256usize, 256usize), (480, 640), (640, 480), (224, 224)] {
            let g = ResizePad::new(h, w, 224, 224).unwrap();
            // Content box maps to the whole original image.
            let full = g.content_box().to_original(&g);
            for (a, b) in full.to_array().iter().zip([0.0, 0.0, w as f64, h as f64]) {
                assert!((a - b).abs() < 1e-9, "{h}x{w}: {full}");
            }
            for b in [[10.0, 20.0, 100.5, 130.25], [0.0, 0.0, 1.0, 1.0]] {
                let rt = PixelBox::from(b).to_original(&g).to_input(&g);
                for (x, y) in rt.to_array().iter().zip(b) {
                    assert!((x - y).abs() < 1e-9);
                }
            }
        }
    }

    #[test]
    fn pixel_box_is_an_array_on_the_wire_and_names_its_conversions() {
        let b = PixelBox::new(10.0, 20.0, 110.5, 70.0);
        let j = serde_json::to_string(&b).unwrap();
        assert_eq!(j, "[10.0,20.0,110.5,70.0]");
        assert_eq!(serde_json::from_str::<PixelBox>(&j).unwrap(), b);
        assert_eq!((b.width(), b.height(), b.min_side()), (100.5, 50.0, 50.0));
        assert_eq!(b.to_string(), "[10, 20, 110.5, 70]");
        // 480x640 (HxW) → 224: scale 640/224 on both axes, 28 rows of padding on top.
        let g = ResizePad::new(480, 640, 224, 224).unwrap();
        let s = 640.0 / 224.0;
        let i = b.to_input(&g);
        let e = [10.0 / s, 20.0 / s + 28.0, 110.5 / s, 70.0 / s + 28.0];
        assert!(i
            .to_array()
            .iter()
            .zip(e)
            .all(|(x, y)| (x - y).abs() < 1e-12));
        assert_eq!(
            b.normalized(640, 480),
            [10.0 / 640.0, 20.0 / 480.0, 110.5 / 640.0, 70.0 / 480.0]
        );
        let whole = PixelBox::image(640, 480);
        assert!(whole.contains(&b) && !b.contains(&whole));
        assert_eq!(
            b.intersect(&PixelBox::new(0.0, 0.0, 50.0, 30.0)),
            PixelBox::new(10.0, 20.0, 50.0, 30.0)
        );
        assert!(!b
            .intersect(&PixelBox::new(200.0, 0.0, 300.0, 10.0))
            .is_proper());
        assert!(!PixelBox::new(f64::NAN, 0.0, 1.0, 1.0).is_proper());
        assert!(!PixelBox::new(f64::INFINITY, 0.0, 1.0, 1.0).is_finite());
        assert_eq!(b.grow(1.5), PixelBox::new(8.5, 18.5, 112.0, 71.5));
    }

    #[test]
    fn pad_clip_grows_by_the_window_padding_and_stays_in_the_image() {
        let b = PixelBox::new(100.0, 200.0, 150.0, 260.0);
        let p = b.pad_clip(448, 448);
        let close = |a: PixelBox, e: [f64; 4]| {
            a.to_array()
                .iter()
                .zip(e)
                .all(|(x, y)| (x - y).abs() < 1e-12)
        };
        assert!(close(p, [95.0, 194.0, 155.0, 266.0]), "{p}");
        // Clipped at the image's edges.
        let edge = PixelBox::new(0.0, 400.0, 40.0, 448.0).pad_clip(448, 448);
        assert!(close(edge, [0.0, 395.2, 44.0, 448.0]), "{edge}");
        let small = PixelBox::new(0.0, 10.0, 20.0, 30.0).pad_clip(40, 32);
        assert_eq!(small.to_array(), [0.0, 8.0, 22.0, 32.0]);
        let f = [10.1f32, 20.2, 30.3, 40.4];
        assert_eq!(PixelBox::from_f32(f).to_f32(), f);
    }
}

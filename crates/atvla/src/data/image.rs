//! Image operations on 8-bit RGB observations: pi0's `resize_with_pad` preprocessing, the crop of
//! the refinement path (§"Attention-Guided Local Refinement": "the selected region is cropped from
//! `I_t`, resized to 224×224"), the shared resize/pad geometry ([`ResizePad`], also used by
//! [`crate::policy::window`] to map a window back to the original observation), and PNG debugging
//! overlays.
//!
//! # Coordinates
//!
//! Boxes ([`PixelBox`]) are `[x1, y1, x2, y2]` in continuous pixel-edge coordinates: pixel
//! `(r, c)` covers `[c, c+1) × [r, r+1)`, so a box over the whole `W × H` image is `[0, 0, W, H]`
//! and its side is `x2 − x1`. Pixel centres sit at `c + 0.5`.
//!
//! # `resize_with_pad` pipeline (LeRobot pi0, `_preprocess_images` + `resize_with_pad_torch`)
//!
//! 1. `u8 → f32` as `v / 255` (LeRobot feeds `[0, 1]` float images);
//! 2. if the image is already `out_h × out_w`, skip to step 5 (LeRobot compares shapes and skips
//!    the resize entirely);
//! 3. `ratio = max(W / out_w, H / out_h)` (f64, Python float), `new_h = int(H / ratio)`,
//!    `new_w = int(W / ratio)` (truncation; e.g. 225×225 → 223×223), then
//!    `F.interpolate(mode="bilinear", align_corners=False)`, no antialias, in f32, clamped to
//!    `[0, 1]`;
//! 4. constant pad with `0.0`, top/left `floor(pad / 2)`, bottom/right the rest;
//! 5. `x * 2 − 1` (f32), so padding becomes exactly `−1` and an unresized image gives exactly
//!    `(v / 255) * 2 − 1`.
//!
//! Output is channel-first `[3, out_h, out_w]`, as SigLIP's patch embedding consumes it. The
//! bilinear kernel mirrors PyTorch's CPU `upsample_bilinear2d` for contiguous f32 NCHW input
//! (f32 source index `scale * (dst + 0.5) − 0.5` with `scale = in / out`, negative indices clamped
//! to 0, upper neighbour clamped to `in − 1`, `λ0 = 1 − λ1`), including the FMA contraction of
//! torch's compiled kernel; it is bit-exact against the LeRobot fixtures in
//! `tests/fixtures/pi0/*/preprocess.safetensors`.

use std::path::Path;

use thiserror::Error;

/// Number of colour channels of every image here (RGB).
pub const CHANNELS: usize = 3;

/// Errors of the image operations.
#[derive(Debug, Error)]
pub enum ImageOpsError {
    /// The buffer does not hold `h · w · 3` bytes (or `3 · h · w` floats).
    #[error("image buffer holds {got} values, {h}x{w}x3 needs {expected}")]
    ShapeMismatch {
        h: usize,
        w: usize,
        expected: usize,
        got: usize,
    },
    /// A zero-sized image or target.
    #[error("empty image or target size ({h}x{w})")]
    Empty { h: usize, w: usize },
    /// The aspect ratio is so extreme that one resized side truncates to zero.
    #[error("resizing {in_h}x{in_w} into {out_h}x{out_w} truncates a side to zero")]
    DegenerateResize {
        in_h: usize,
        in_w: usize,
        out_h: usize,
        out_w: usize,
    },
    /// A crop box that is non-finite, empty, or does not overlap the image.
    #[error("bad crop box {0}")]
    BadBox(PixelBox),
    /// Saliency map length is not `grid²`.
    #[error("saliency map has {got} values, grid {grid} needs {}", grid * grid)]
    BadSaliency { grid: usize, got: usize },
    /// PNG encoding or file I/O failed.
    #[error("png: {0}")]
    Png(#[from] image::ImageError),
}

/// An 8-bit RGB image, row-major HWC (`data[(r * w + c) * 3 + ch]`).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ImageU8 {
    /// Height in pixels.
    pub h: usize,
    /// Width in pixels.
    pub w: usize,
    /// `h · w · 3` bytes.
    pub data: Vec<u8>,
}

impl ImageU8 {
    /// Wraps an HWC RGB buffer, checking its length.
    pub fn new(h: usize, w: usize, data: Vec<u8>) -> Result<Self, ImageOpsError> {
        let img = Self { h, w, data };
        img.check()?;
        Ok(img)
    }

    /// Checks that the buffer length matches `h · w · 3` and the image is not empty.
    pub fn check(&self) -> Result<(), ImageOpsError> {
        if self.h == 0 || self.w == 0 {
            return Err(ImageOpsError::Empty {
                h: self.h,
                w: self.w,
            });
        }
        if self.data.len() != self.h * self.w * CHANNELS {
            return Err(ImageOpsError::ShapeMismatch {
                h: self.h,
                w: self.w,
                expected: self.h * self.w * CHANNELS,
                got: self.data.len(),
            });
        }
        Ok(())
    }

    /// A constant-colour image.
    pub fn filled(h: usize, w: usize, rgb: [u8; 3]) -> Result<Self, ImageOpsError> {
        let data = rgb.iter().copied().cycle().take(h * w * CHANNELS).collect();
        Self::new(h, w, data)
    }

    /// Pixel `(r, c)`.
    pub fn pixel(&self, r: usize, c: usize) -> [u8; 3] {
        let i = (r * self.w + c) * CHANNELS;
        [self.data[i], self.data[i + 1], self.data[i + 2]]
    }

    fn set_pixel(&mut self, r: usize, c: usize, rgb: [u8; 3]) {
        let i = (r * self.w + c) * CHANNELS;
        self.data[i..i + 3].copy_from_slice(&rgb);
    }
}

/// A float image, channel-first `[3, h, w]` (`data[(ch * h + r) * w + c]`), values in `[-1, 1]`
/// for model inputs.
#[derive(Debug, Clone, PartialEq)]
pub struct ImageF32 {
    /// Height in pixels.
    pub h: usize,
    /// Width in pixels.
    pub w: usize,
    /// `3 · h · w` values.
    pub data: Vec<f32>,
}

impl ImageF32 {
    /// Value at channel `ch`, pixel `(r, c)`.
    pub fn at(&self, ch: usize, r: usize, c: usize) -> f32 {
        self.data[(ch * self.h + r) * self.w + c]
    }

    /// Back to 8-bit HWC for debugging: `round((x + 1) / 2 · 255)`, clamped.
    pub fn to_u8(&self) -> ImageU8 {
        let mut data = vec![0u8; self.h * self.w * CHANNELS];
        for ch in 0..CHANNELS {
            for r in 0..self.h {
                for c in 0..self.w {
                    let v = (self.at(ch, r, c) + 1.0) * 0.5 * 255.0;
                    data[(r * self.w + c) * CHANNELS + ch] = v.round().clamp(0.0, 255.0) as u8;
                }
            }
        }
        ImageU8 {
            h: self.h,
            w: self.w,
            data,
        }
    }
}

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
    pub fn new(
        in_h: usize,
        in_w: usize,
        out_h: usize,
        out_w: usize,
    ) -> Result<Self, ImageOpsError> {
        if in_h == 0 || in_w == 0 || out_h == 0 || out_w == 0 {
            return Err(ImageOpsError::Empty {
                h: in_h.min(out_h),
                w: in_w.min(out_w),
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
            return Err(ImageOpsError::DegenerateResize {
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

/// Precomputed 1-D bilinear taps for PyTorch's align_corners=False convention, in f32 exactly as
/// torch's CPU kernel for float tensors computes them: its `scale * (dst + 0.5) - 0.5` is compiled
/// with FMA contraction, so we use `mul_add` (at source indices near 128 one f32 ulp is 7.6e-6, and
/// the unfused form is visibly off against LeRobot fixtures).
fn linear_taps(in_len: usize, out_len: usize) -> Vec<(usize, usize, f32, f32)> {
    let scale = in_len as f32 / out_len as f32;
    (0..out_len)
        .map(|d| {
            let src = scale.mul_add(d as f32 + 0.5, -0.5).max(0.0);
            let i0 = (src as usize).min(in_len - 1);
            let i1 = (i0 + 1).min(in_len - 1);
            let l1 = (src - i0 as f32).clamp(0.0, 1.0);
            (i0, i1, 1.0 - l1, l1)
        })
        .collect()
}

/// `resize_with_pad(img, out_h, out_w)` as LeRobot's pi0 preprocessing (see the module docs for
/// the exact pipeline), returning `[3, out_h, out_w]` f32 in `[-1, 1]` and the geometry.
pub fn resize_with_pad(
    img: &ImageU8,
    out_h: usize,
    out_w: usize,
) -> Result<(ImageF32, ResizePad), ImageOpsError> {
    img.check()?;
    let g = ResizePad::new(img.h, img.w, out_h, out_w)?;
    // Padding value 0.0 in [0, 1] space becomes -1 after x*2-1.
    let mut data = vec![-1.0f32; CHANNELS * out_h * out_w];
    let unit = |v: u8| f32::from(v) / 255.0;
    if g.new_h == img.h && g.new_w == img.w {
        // Identity resize (F.interpolate to the same size is exact; LeRobot skips it at 224²).
        for ch in 0..CHANNELS {
            for r in 0..img.h {
                for c in 0..img.w {
                    let v = unit(img.data[(r * img.w + c) * CHANNELS + ch]);
                    data[(ch * out_h + r + g.pad_top) * out_w + c + g.pad_left] = v * 2.0 - 1.0;
                }
            }
        }
    } else {
        let ty = linear_taps(img.h, g.new_h);
        let tx = linear_taps(img.w, g.new_w);
        for ch in 0..CHANNELS {
            let px = |r: usize, c: usize| unit(img.data[(r * img.w + c) * CHANNELS + ch]);
            for (r, &(y0, y1, wy0, wy1)) in ty.iter().enumerate() {
                for (c, &(x0, x1, wx0, wx1)) in tx.iter().enumerate() {
                    // torch evaluates `t0 * w0 + t1 * w1` per axis (width inner, height
                    // outer), contracted to fma(t0, w0, t1 * w1); mirroring that is bit-exact.
                    let top = px(y0, x0).mul_add(wx0, px(y0, x1) * wx1);
                    let bot = px(y1, x0).mul_add(wx0, px(y1, x1) * wx1);
                    let v = top.mul_add(wy0, bot * wy1).clamp(0.0, 1.0);
                    data[(ch * out_h + r + g.pad_top) * out_w + c + g.pad_left] = v * 2.0 - 1.0;
                }
            }
        }
    }
    Ok((
        ImageF32 {
            h: out_h,
            w: out_w,
            data,
        },
        g,
    ))
}

/// Crops the float box `b = [x1, y1, x2, y2]` (original-image pixel-edge coordinates) from `img`
/// and resizes it to `out × out` with bilinear sampling, returning `[3, out, out]` in `[-1, 1]`
/// (`(v/255)·2 − 1`, the same normalisation as the base path).
///
/// Output pixel `(r, c)` samples the original at the continuous point
/// `(x1 + (c + 0.5)·(x2−x1)/out, y1 + (r + 0.5)·(y2−y1)/out)`, i.e. pixel-centre index
/// `x − 0.5`, interpolated from the four neighbours with indices clamped to the image (the
/// align_corners=False convention, ROIAlign `aligned=True` with one sample per bin). For an integer
/// box this equals `F.interpolate(img[y1:y2, x1:x2], bilinear, align_corners=False)` except at the
/// crop border, where we read the true neighbours outside the crop instead of replicating the
/// border. No antialias, as the base path. The box must be finite, non-empty and overlap the image.
pub fn crop_and_resize(img: &ImageU8, b: PixelBox, out: usize) -> Result<ImageF32, ImageOpsError> {
    img.check()?;
    if out == 0 {
        return Err(ImageOpsError::Empty { h: out, w: out });
    }
    let overlaps = b.intersect(&PixelBox::image(img.w, img.h)).is_proper();
    if !b.is_finite() || !b.is_proper() || !overlaps {
        return Err(ImageOpsError::BadBox(b));
    }
    let taps = |lo: f64, hi: f64, len: usize| -> Vec<(usize, usize, f64, f64)> {
        let step = (hi - lo) / out as f64;
        (0..out)
            .map(|d| {
                let src = (lo + (d as f64 + 0.5) * step - 0.5).clamp(0.0, (len - 1) as f64);
                let i0 = src.floor() as usize;
                let i1 = (i0 + 1).min(len - 1);
                let l1 = src - i0 as f64;
                (i0, i1, 1.0 - l1, l1)
            })
            .collect()
    };
    let ty = taps(b.y1, b.y2, img.h);
    let tx = taps(b.x1, b.x2, img.w);
    let mut data = vec![0.0f32; CHANNELS * out * out];
    for ch in 0..CHANNELS {
        let px = |r: usize, c: usize| f64::from(img.data[(r * img.w + c) * CHANNELS + ch]) / 255.0;
        for (r, &(r0, r1, wy0, wy1)) in ty.iter().enumerate() {
            for (c, &(c0, c1, wx0, wx1)) in tx.iter().enumerate() {
                let v = wy0 * (wx0 * px(r0, c0) + wx1 * px(r0, c1))
                    + wy1 * (wx0 * px(r1, c0) + wx1 * px(r1, c1));
                data[(ch * out + r) * out + c] = (v as f32) * 2.0 - 1.0;
            }
        }
    }
    Ok(ImageF32 {
        h: out,
        w: out,
        data,
    })
}

/// Encodes an image as PNG bytes.
pub fn encode_png(img: &ImageU8) -> Result<Vec<u8>, ImageOpsError> {
    img.check()?;
    let mut out = std::io::Cursor::new(Vec::new());
    image::write_buffer_with_format(
        &mut out,
        &img.data,
        img.w as u32,
        img.h as u32,
        image::ExtendedColorType::Rgb8,
        image::ImageFormat::Png,
    )?;
    Ok(out.into_inner())
}

/// Writes an image as a PNG file (debugging, saliency overlays).
pub fn to_png(img: &ImageU8, path: impl AsRef<Path>) -> Result<(), ImageOpsError> {
    let bytes = encode_png(img)?;
    std::fs::write(path, bytes).map_err(|e| ImageOpsError::Png(image::ImageError::IoError(e)))
}

/// A perceptual "jet"-like colour map for `t ∈ [0, 1]` (blue → cyan → yellow → red).
fn heat_colour(t: f64) -> [f64; 3] {
    let t = t.clamp(0.0, 1.0);
    let r = (1.5 - (4.0 * t - 3.0).abs()).clamp(0.0, 1.0);
    let g = (1.5 - (4.0 * t - 2.0).abs()).clamp(0.0, 1.0);
    let b = (1.5 - (4.0 * t - 1.0).abs()).clamp(0.0, 1.0);
    [r * 255.0, g * 255.0, b * 255.0]
}

/// Debug overlay: the `grid × grid` saliency map (which lives in the model-input frame of `geom`),
/// bilinearly upsampled (align_corners=False), normalised by its maximum, colour-mapped and
/// alpha-blended over `img` (the ORIGINAL observation, `geom.in_h × geom.in_w`), plus an optional
/// box outline (original-image coordinates, 2 px, white). Use `ResizePad::new(224, 224, 224, 224)`
/// to overlay on a 224² input image.
pub fn overlay_saliency(
    img: &ImageU8,
    saliency: &[f32],
    grid: usize,
    geom: &ResizePad,
    box_original: Option<PixelBox>,
    alpha: f64,
) -> Result<ImageU8, ImageOpsError> {
    img.check()?;
    let mut out = img.clone();
    if grid == 0 || saliency.len() != grid * grid {
        return Err(ImageOpsError::BadSaliency {
            grid,
            got: saliency.len(),
        });
    }
    if img.h != geom.in_h || img.w != geom.in_w {
        return Err(ImageOpsError::ShapeMismatch {
            h: geom.in_h,
            w: geom.in_w,
            expected: geom.in_h * geom.in_w * CHANNELS,
            got: img.data.len(),
        });
    }
    let max = saliency
        .iter()
        .filter(|v| v.is_finite())
        .fold(0.0f32, |m, &v| m.max(v));
    let norm = if max > 0.0 { 1.0 / f64::from(max) } else { 0.0 };
    let at = |r: usize, c: usize| -> f64 {
        let v = saliency[r * grid + c];
        if v.is_finite() {
            f64::from(v)
        } else {
            0.0
        }
    };
    let alpha = alpha.clamp(0.0, 1.0);
    for r in 0..img.h {
        for c in 0..img.w {
            // Pixel centre → model-input frame → grid cell coordinates (align_corners=False).
            let (u, v) = geom.to_input(c as f64 + 0.5, r as f64 + 0.5);
            let gx = (u * grid as f64 / geom.out_w as f64 - 0.5).clamp(0.0, (grid - 1) as f64);
            let gy = (v * grid as f64 / geom.out_h as f64 - 0.5).clamp(0.0, (grid - 1) as f64);
            let (x0, y0) = (gx.floor() as usize, gy.floor() as usize);
            let (x1, y1) = ((x0 + 1).min(grid - 1), (y0 + 1).min(grid - 1));
            let (lx, ly) = (gx - x0 as f64, gy - y0 as f64);
            let s = (1.0 - ly) * ((1.0 - lx) * at(y0, x0) + lx * at(y0, x1))
                + ly * ((1.0 - lx) * at(y1, x0) + lx * at(y1, x1));
            let heat = heat_colour(s * norm);
            let p = out.pixel(r, c);
            let mut q = [0u8; 3];
            for ch in 0..3 {
                q[ch] = ((1.0 - alpha) * f64::from(p[ch]) + alpha * heat[ch])
                    .round()
                    .clamp(0.0, 255.0) as u8;
            }
            out.set_pixel(r, c, q);
        }
    }
    if let Some(b) = box_original.filter(PixelBox::is_finite) {
        let clampi = |v: f64, hi: usize| v.floor().clamp(0.0, (hi - 1) as f64) as usize;
        let (c1, c2) = (clampi(b.x1, img.w), clampi(b.x2 - 1.0, img.w));
        let (r1, r2) = (clampi(b.y1, img.h), clampi(b.y2 - 1.0, img.h));
        let white = [255u8; 3];
        for t in 0..2usize {
            for c in c1..=c2.max(c1) {
                out.set_pixel((r1 + t).min(img.h - 1), c, white);
                out.set_pixel(r2.saturating_sub(t), c, white);
            }
            for r in r1..=r2.max(r1) {
                out.set_pixel(r, (c1 + t).min(img.w - 1), white);
                out.set_pixel(r, c2.saturating_sub(t), white);
            }
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    fn random_image(rng: &mut impl Rng, h: usize, w: usize) -> ImageU8 {
        ImageU8::new(h, w, (0..h * w * 3).map(|_| rng.random()).collect()).unwrap()
    }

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
            Err(ImageOpsError::DegenerateResize { .. })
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
    fn unresized_224_is_exact_affine() {
        let mut rng = rand::rngs::StdRng::seed_from_u64(3);
        let img = random_image(&mut rng, 224, 224);
        let (out, g) = resize_with_pad(&img, 224, 224).unwrap();
        assert_eq!((g.new_h, g.new_w, g.pad_top, g.pad_left), (224, 224, 0, 0));
        for ch in 0..3 {
            for r in [0usize, 17, 223] {
                for c in [0usize, 100, 223] {
                    let v = img.data[(r * 224 + c) * 3 + ch];
                    assert_eq!(out.at(ch, r, c), (f32::from(v) / 255.0) * 2.0 - 1.0);
                }
            }
        }
    }

    #[test]
    fn downscale_by_two_averages_pairs() {
        // 448x448 -> 224x224: scale 2, src = 2*(d+0.5)-0.5 = 2d+0.5, so each output is the mean
        // of the 2x2 block (2d, 2d+1) — a hand-checkable align_corners=False case.
        let mut rng = rand::rngs::StdRng::seed_from_u64(4);
        let img = random_image(&mut rng, 448, 448);
        let (out, _) = resize_with_pad(&img, 224, 224).unwrap();
        for (r, c) in [(0usize, 0usize), (5, 200), (223, 223)] {
            for ch in 0..3 {
                let p = |rr: usize, cc: usize| f64::from(img.data[(rr * 448 + cc) * 3 + ch]);
                let m = (p(2 * r, 2 * c)
                    + p(2 * r, 2 * c + 1)
                    + p(2 * r + 1, 2 * c)
                    + p(2 * r + 1, 2 * c + 1))
                    / 4.0;
                let e = (m / 255.0) * 2.0 - 1.0;
                assert!((f64::from(out.at(ch, r, c)) - e).abs() < 1e-5);
            }
        }
    }

    #[test]
    fn upscale_hand_computed_and_padding() {
        // 2x4 (H x W) -> ratio = max(4/8, 2/8) = 0.5 -> 4x8, pad_top = 2 inside an 8x8 target.
        // Row 0 = [0, 255, 0, 255], row 1 all 255 (every channel).
        let mut data = Vec::new();
        for r in 0..2 {
            for c in 0..4 {
                let v = if r == 1 || c % 2 == 1 { 255u8 } else { 0 };
                data.extend([v, v, v]);
            }
        }
        let img = ImageU8::new(2, 4, data).unwrap();
        let (out, g) = resize_with_pad(&img, 8, 8).unwrap();
        assert_eq!((g.new_h, g.new_w, g.pad_top, g.pad_left), (4, 8, 2, 0));
        // Padding rows are exactly -1.
        for c in 0..8 {
            assert_eq!(out.at(0, 0, c), -1.0);
            assert_eq!(out.at(2, 7, c), -1.0);
        }
        // Output row 0 (src y = 0.25-0.5 -> clamp 0): row 0 of the input; along x
        // src = 0.5(d+0.5)-0.5: d=0 -> 0 (clamped) -> 0; d=1 -> 0.25 -> 0.75*0+0.25*1 = 0.25;
        // d=2 -> 0.75 -> 0.75; d=3 -> 1.25 -> 0.75*1+0.25*0 = 0.75.
        let expect_row0 = [0.0, 0.25, 0.75, 0.75];
        for (c, e) in expect_row0.iter().enumerate() {
            assert!((out.at(1, 2, c) - (e * 2.0 - 1.0)).abs() < 1e-6);
        }
        // Output row 1: src y = 0.25 -> 0.75*row0 + 0.25*row1. At d_x = 1: 0.75*0.25 + 0.25*1.
        let e = 0.75 * 0.25 + 0.25;
        assert!((out.at(0, 3, 1) - (e * 2.0 - 1.0)).abs() < 1e-6);
        // Output row 3: src y = 1.25 -> row 1 only (all white) -> +1.
        assert!((out.at(0, 5, 4) - 1.0).abs() < 1e-6);
    }

    #[test]
    fn non_square_content_matches_geometry() {
        // A 480x640 image that is red on the left half: after resize_with_pad the content has
        // 168 rows starting at 28, and the red/other boundary is at column 112.
        let mut data = Vec::new();
        for _r in 0..480 {
            for c in 0..640 {
                data.extend(if c < 320 { [255u8, 0, 0] } else { [0, 0, 255] });
            }
        }
        let img = ImageU8::new(480, 640, data).unwrap();
        let (out, g) = resize_with_pad(&img, 224, 224).unwrap();
        assert_eq!((g.pad_top, g.new_h), (28, 168));
        assert_eq!(out.at(0, 27, 5), -1.0);
        assert_eq!(out.at(0, 196, 5), -1.0);
        assert!((out.at(0, 28, 5) - 1.0).abs() < 1e-6);
        assert!((out.at(0, 195, 110) - 1.0).abs() < 1e-6);
        assert!((out.at(2, 100, 113) - 1.0).abs() < 1e-6);
    }

    #[test]
    fn crop_integer_box_identity_and_interior() {
        let mut rng = rand::rngs::StdRng::seed_from_u64(5);
        let img = random_image(&mut rng, 300, 400);
        // Box of exactly 224x224 at an integer offset: the crop is a plain copy.
        let out = crop_and_resize(&img, PixelBox::new(50.0, 30.0, 274.0, 254.0), 224).unwrap();
        for (r, c) in [(0usize, 0usize), (100, 17), (223, 223)] {
            for ch in 0..3 {
                let v = img.data[((r + 30) * 400 + c + 50) * 3 + ch];
                let e = (f64::from(v) / 255.0) * 2.0 - 1.0;
                assert!((f64::from(out.at(ch, r, c)) - e).abs() < 1e-6);
            }
        }
        // Whole-image box of a 448x448 image == resize_with_pad (2x2 block means).
        let img2 = random_image(&mut rng, 448, 448);
        let a = crop_and_resize(&img2, PixelBox::image(448, 448), 224).unwrap();
        let (b, _) = resize_with_pad(&img2, 224, 224).unwrap();
        for (x, y) in a.data.iter().zip(&b.data) {
            assert!((x - y).abs() < 1e-5);
        }
        // Errors.
        assert!(crop_and_resize(&img, [10.0, 10.0, 10.0, 20.0].into(), 224).is_err());
        assert!(crop_and_resize(&img, [f64::NAN, 10.0, 20.0, 20.0].into(), 224).is_err());
        assert!(crop_and_resize(&img, [400.0, 0.0, 500.0, 20.0].into(), 224).is_err());
        assert!(crop_and_resize(&img, [0.0, 0.0, 10.0, 10.0].into(), 0).is_err());
    }

    #[test]
    fn crop_upsamples_a_constant_region() {
        // A white square at rows/cols 100..150 of a black 300x300 image; cropping its interior
        // gives an all-white output.
        let mut img = ImageU8::filled(300, 300, [0, 0, 0]).unwrap();
        for r in 100..150 {
            for c in 100..150 {
                img.set_pixel(r, c, [255, 255, 255]);
            }
        }
        let out = crop_and_resize(&img, [101.0, 101.0, 149.0, 149.0].into(), 224).unwrap();
        assert!(out.data.iter().all(|&v| (v - 1.0).abs() < 1e-6));
    }

    #[test]
    fn png_and_overlay() {
        let mut rng = rand::rngs::StdRng::seed_from_u64(6);
        let img = random_image(&mut rng, 48, 64);
        let g = ResizePad::new(48, 64, 224, 224).unwrap();
        let mut sal = vec![0.0f32; 16];
        sal[5] = 1.0;
        let ov = overlay_saliency(
            &img,
            &sal,
            4,
            &g,
            Some(PixelBox::new(8.0, 8.0, 40.0, 30.0)),
            0.5,
        )
        .unwrap();
        assert_eq!((ov.h, ov.w), (48, 64));
        assert_eq!(ov.pixel(8, 20), [255, 255, 255]); // top edge of the outline
        let bytes = encode_png(&ov).unwrap();
        assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n");
        let dir = std::env::temp_dir().join(format!("atvla_png_{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("overlay.png");
        to_png(&ov, &path).unwrap();
        let back = image::open(&path).unwrap().to_rgb8();
        assert_eq!(back.as_raw(), &ov.data);
        std::fs::remove_dir_all(&dir).unwrap();
        assert!(overlay_saliency(&img, &sal[..3], 4, &g, None, 0.5).is_err());
        // ImageF32 -> u8 round trip of resize_with_pad at 224 is lossless.
        let img224 = random_image(&mut rng, 224, 224);
        let (f, _) = resize_with_pad(&img224, 224, 224).unwrap();
        assert_eq!(f.to_u8(), img224);
    }

    /// LeRobot fixtures from `scripts/golden/gen_pi0_fixtures.py` (`preprocess_fixture`):
    /// `raw.{i}` u8 HWC, `out.{i}` = `PI0Policy._preprocess_images` f32 CHW. Skipped when absent.
    #[test]
    fn matches_lerobot_preprocess_fixtures() {
        let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/pi0");
        let Ok(dirs) = std::fs::read_dir(&root) else {
            eprintln!("no fixtures at {}; skipped", root.display());
            return;
        };
        let mut checked = 0;
        // `pi0/preprocess.safetensors` itself or one per fixture directory `pi0/*/`.
        let candidates = std::iter::once(root.clone()).chain(dirs.map(|d| d.unwrap().path()));
        for dir in candidates {
            let path = dir.join("preprocess.safetensors");
            let Ok(bytes) = std::fs::read(&path) else {
                continue;
            };
            let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
            for i in 0.. {
                let Ok(raw) = st.tensor(&format!("raw.{i}")) else {
                    break;
                };
                let out = st.tensor(&format!("out.{i}")).unwrap();
                let (h, w) = (raw.shape()[0], raw.shape()[1]);
                let (oh, ow) = (out.shape()[1], out.shape()[2]);
                let img = ImageU8::new(h, w, raw.data().to_vec()).unwrap();
                let expect: Vec<f32> = out
                    .data()
                    .chunks_exact(4)
                    .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                    .collect();
                let (got, _) = resize_with_pad(&img, oh, ow).unwrap();
                let max = got
                    .data
                    .iter()
                    .zip(&expect)
                    .map(|(a, b)| (a - b).abs())
                    .fold(0.0f32, f32::max);
                eprintln!(
                    "{} #{i}: {h}x{w} -> {oh}x{ow}, max |diff| = {max:e}",
                    path.display()
                );
                // Bit-exact: the kernel reproduces PyTorch's FMA-contracted f32 arithmetic (see
                // `linear_taps` and `resize_with_pad`). A 1-ulp mismatch here means the operation
                // order drifted from torch's CPU `upsample_bilinear2d`.
                assert_eq!(max, 0.0, "{} #{i}: max diff {max}", path.display());
                checked += 1;
            }
        }
        eprintln!("checked {checked} LeRobot preprocessing fixtures");
    }

    #[test]
    fn constructor_checks() {
        assert!(ImageU8::new(2, 2, vec![0; 11]).is_err());
        assert!(ImageU8::new(0, 2, vec![]).is_err());
        let bad = ImageU8 {
            h: 2,
            w: 2,
            data: vec![0; 5],
        };
        assert!(resize_with_pad(&bad, 224, 224).is_err());
        assert!(encode_png(&bad).is_err());
    }
}

//! Image operations on 8-bit RGB observations: pi0's `resize_with_pad` preprocessing, the crop of
//! the refinement path (§"Attention-Guided Local Refinement": "the selected region is cropped from
//! `I_t`, resized to 224×224"), and PNG debugging overlays. The image ([`RgbImage`]), the box
//! ([`PixelBox`], pixel-edge coordinates) and the resize/pad geometry ([`ResizePad`], also used by
//! [`crate::policy::window`] to map a window back to the original observation) are the
//! workspace's vocabulary, defined in `atvla-types` and re-exported here.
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

pub use atvla_types::{PixelBox, ResizePad, RgbImage, ShapeError, CHANNELS};

/// Errors of the image operations.
#[derive(Debug, Error)]
pub enum ImageOpsError {
    /// An empty image or a buffer of the wrong length ([`RgbImage::check`]), or a resize that
    /// truncates a side to zero ([`ResizePad::new`]).
    #[error(transparent)]
    Shape(#[from] ShapeError),
    /// An image whose size is not the one its geometry was computed for.
    #[error("image is {height}x{width}, its geometry is for {expected_h}x{expected_w}")]
    WrongSize {
        height: usize,
        width: usize,
        expected_h: usize,
        expected_w: usize,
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
    pub fn to_u8(&self) -> RgbImage {
        let mut data = vec![0u8; self.h * self.w * CHANNELS];
        for ch in 0..CHANNELS {
            for r in 0..self.h {
                for c in 0..self.w {
                    let v = (self.at(ch, r, c) + 1.0) * 0.5 * 255.0;
                    data[(r * self.w + c) * CHANNELS + ch] = v.round().clamp(0.0, 255.0) as u8;
                }
            }
        }
        RgbImage {
            height: self.h,
            width: self.w,
            data,
        }
    }
}

/// Precomputed 1-D bilinear taps for PyTorch's align_corners=False convention, in f32 exactly as
/// torch's CPU kernel for float tensors computes them: its `scale * (dst + 0.5) - 0.5` is compiled
/// with FMA contraction, so we use `mul_add` (at source indices near 128 one f32 ulp is 7.6e-6, and
/// the unfused form is visibly off against LeRobot fixtures).
/// One output pixel's two source indices and their weights along an axis.
type Tap = (usize, usize, f32, f32);

fn linear_taps(in_len: usize, out_len: usize) -> Vec<Tap> {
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
    img: &RgbImage,
    out_h: usize,
    out_w: usize,
) -> Result<(ImageF32, ResizePad), ImageOpsError> {
    img.check()?;
    let g = ResizePad::new(img.height, img.width, out_h, out_w)?;
    // Padding value 0.0 in [0, 1] space becomes -1 after x*2-1.
    let mut data = vec![-1.0f32; CHANNELS * out_h * out_w];
    let unit = |v: u8| f32::from(v) / 255.0;
    if g.new_h == img.height && g.new_w == img.width {
        // Identity resize (F.interpolate to the same size is exact; LeRobot skips it at 224²).
        for ch in 0..CHANNELS {
            for r in 0..img.height {
                for c in 0..img.width {
                    let v = unit(img.data[(r * img.width + c) * CHANNELS + ch]);
                    data[(ch * out_h + r + g.pad_top) * out_w + c + g.pad_left] = v * 2.0 - 1.0;
                }
            }
        }
    } else {
        let ty = linear_taps(img.height, g.new_h);
        let tx = linear_taps(img.width, g.new_w);
        bilinear(img, &g, (&ty, &tx), &mut data);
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

/// The bilinear part of [`resize_with_pad`] into `data` (`[3, out_h, out_w]`), with the FMA
/// instructions where the CPU has them: `f32::mul_add` is an exact fused multiply-add either
/// way, but without the target feature it compiles to a call to `fmaf` per use (≈ 8 % of a
/// demo-size training run's samples, in the loader's workers).
fn bilinear(img: &RgbImage, g: &ResizePad, taps: (&[Tap], &[Tap]), data: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("fma") {
        // SAFETY: the CPU has FMA (checked just above), the one feature the function enables.
        return unsafe { bilinear_fma(img, g, taps, data) };
    }
    bilinear_body(img, g, taps, data)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "fma")]
unsafe fn bilinear_fma(img: &RgbImage, g: &ResizePad, taps: (&[Tap], &[Tap]), data: &mut [f32]) {
    bilinear_body(img, g, taps, data)
}

#[inline(always)]
fn bilinear_body(img: &RgbImage, g: &ResizePad, (ty, tx): (&[Tap], &[Tap]), data: &mut [f32]) {
    let (out_h, out_w) = (g.out_h, g.out_w);
    // `v / 255` for every byte, looked up: the same values, without four divisions per output.
    let mut unit = [0f32; 256];
    for (v, u) in unit.iter_mut().enumerate() {
        *u = v as f32 / 255.0;
    }
    for ch in 0..CHANNELS {
        let px =
            |r: usize, c: usize| unit[usize::from(img.data[(r * img.width + c) * CHANNELS + ch])];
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
pub fn crop_and_resize(img: &RgbImage, b: PixelBox, out: usize) -> Result<ImageF32, ImageOpsError> {
    img.check()?;
    if out == 0 {
        return Err(ShapeError::Empty {
            height: out,
            width: out,
        }
        .into());
    }
    let overlaps = b
        .intersect(&PixelBox::image(img.width, img.height))
        .is_proper();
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
    let ty = taps(b.y1, b.y2, img.height);
    let tx = taps(b.x1, b.x2, img.width);
    let mut data = vec![0.0f32; CHANNELS * out * out];
    for ch in 0..CHANNELS {
        let px =
            |r: usize, c: usize| f64::from(img.data[(r * img.width + c) * CHANNELS + ch]) / 255.0;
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
pub fn encode_png(img: &RgbImage) -> Result<Vec<u8>, ImageOpsError> {
    img.check()?;
    let mut out = std::io::Cursor::new(Vec::new());
    image::write_buffer_with_format(
        &mut out,
        &img.data,
        img.width as u32,
        img.height as u32,
        image::ExtendedColorType::Rgb8,
        image::ImageFormat::Png,
    )?;
    Ok(out.into_inner())
}

/// Writes an image as a PNG file (debugging, saliency overlays).
pub fn to_png(img: &RgbImage, path: impl AsRef<Path>) -> Result<(), ImageOpsError> {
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
    img: &RgbImage,
    saliency: &[f32],
    grid: usize,
    geom: &ResizePad,
    box_original: Option<PixelBox>,
    alpha: f64,
) -> Result<RgbImage, ImageOpsError> {
    img.check()?;
    let mut out = img.clone();
    if grid == 0 || saliency.len() != grid * grid {
        return Err(ImageOpsError::BadSaliency {
            grid,
            got: saliency.len(),
        });
    }
    if img.height != geom.in_h || img.width != geom.in_w {
        return Err(ImageOpsError::WrongSize {
            height: img.height,
            width: img.width,
            expected_h: geom.in_h,
            expected_w: geom.in_w,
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
    for r in 0..img.height {
        for c in 0..img.width {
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
        let (c1, c2) = (clampi(b.x1, img.width), clampi(b.x2 - 1.0, img.width));
        let (r1, r2) = (clampi(b.y1, img.height), clampi(b.y2 - 1.0, img.height));
        let white = [255u8; 3];
        for t in 0..2usize {
            for c in c1..=c2.max(c1) {
                out.set_pixel((r1 + t).min(img.height - 1), c, white);
                out.set_pixel(r2.saturating_sub(t), c, white);
            }
            for r in r1..=r2.max(r1) {
                out.set_pixel(r, (c1 + t).min(img.width - 1), white);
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

    fn random_image(rng: &mut impl Rng, h: usize, w: usize) -> RgbImage {
        RgbImage::new(h, w, (0..h * w * 3).map(|_| rng.random()).collect()).unwrap()
    }

    /// The FMA build of the bilinear kernel and the portable one (`fmaf` calls) give the same
    /// bits: both fuse each `mul_add` exactly.
    #[test]
    fn bilinear_kernel_is_the_same_with_and_without_fma() {
        let mut rng = rand::rngs::StdRng::seed_from_u64(5);
        let img = random_image(&mut rng, 256, 181);
        let g = ResizePad::new(256, 181, 224, 224).unwrap();
        let taps = (
            linear_taps(img.height, g.new_h),
            linear_taps(img.width, g.new_w),
        );
        let mut fast = vec![-1.0f32; 3 * 224 * 224];
        let mut plain = fast.clone();
        bilinear(&img, &g, (&taps.0, &taps.1), &mut fast);
        bilinear_body(&img, &g, (&taps.0, &taps.1), &mut plain);
        assert!(fast
            .iter()
            .zip(&plain)
            .all(|(a, b)| a.to_bits() == b.to_bits()));
        assert_eq!(fast, resize_with_pad(&img, 224, 224).unwrap().0.data);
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
        let img = RgbImage::new(2, 4, data).unwrap();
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
        let img = RgbImage::new(480, 640, data).unwrap();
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
        let mut img = RgbImage::filled(300, 300, [0, 0, 0]).unwrap();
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
        assert_eq!((ov.height, ov.width), (48, 64));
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
                let img = RgbImage::new(h, w, raw.data().to_vec()).unwrap();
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
        assert!(RgbImage::new(2, 2, vec![0; 11]).is_err());
        assert!(RgbImage::new(0, 2, vec![]).is_err());
        let bad = RgbImage {
            height: 2,
            width: 2,
            data: vec![0; 5],
        };
        assert!(resize_with_pad(&bad, 224, 224).is_err());
        assert!(encode_png(&bad).is_err());
    }
}

//! Contrastive crop-window search (paper eq. `eq:crop-selection` = Appendix eq.
//! `eq:crop-window-app`, Appendix "Contrastive Window Search" and "Invalid Rollout Handling").
//!
//! Pipeline, per call of [`select_crop`]:
//!
//! 1. validity of the saliency maps: any non-finite value → [`InvalidRollout::NonFiniteSaliency`];
//!    views whose total mass `Σ S < ε = 1e-6` are skipped (e.g. a masked camera, whose rollout
//!    columns are zero); if no view is left → [`InvalidRollout::LowMass`];
//! 2. bilinear upsampling of each `g × g` map to the `224 × 224` model input
//!    ([`upsample_bilinear`], PyTorch `F.interpolate(mode="bilinear", align_corners=False)`
//!    convention). The appendix says "to the original image resolution"; the windows are defined
//!    on the 224² input, so we upsample to the input frame, where they live;
//! 3. square windows `b` of sides `{84, 112, 140}` px at a 14 px stride (`x, y ∈ {0, 14, …}` with
//!    `x + side ≤ 224`), context `ρ(b)` = `b` grown about its centre to ≈1.25× the side and clipped
//!    to the image, score = mean over `b` − mean over `ρ(b) \ b`, in `f64` with a summed-area
//!    table. A candidate whose clipped ring is empty has no finite score and is skipped;
//! 4. best view–window pair over all views. **Tie rule**: candidates are visited in
//!    `(view, side in config order, y, x)` order and a later candidate replaces the best only if
//!    its score is strictly greater, so the first maximum in that order wins;
//! 5. pad by 10 % of the side on each side, clip to the 224² input;
//! 6. clip to the *content* region of the view's [`ResizePad`] (the non-padding part of the
//!    input); an empty result (the box lies in padding) → [`InvalidRollout::DegenerateBox`];
//! 7. **minimum side**: measured in the 224 input frame on the box of step 6, i.e. before mapping
//!    to the original: `min(width, height) < 56` → [`InvalidRollout::TooSmall`]. The input frame
//!    makes the rule independent of the camera resolution and commensurate with the window sizes;
//! 8. mapping to the original observation through the inverse of `resize_with_pad`
//!    ([`PixelBox::to_original`]), clipped to the original image, and the normalised box
//!    `(x1/W, y1/H_I, x2/W, y2/H_I)` for the crop-position MLP (eq. `eq:aug-prefix`).
//!
//! # Ring rounding
//!
//! `1.25 × {84, 112, 140} = {105, 140, 175}`: for two of the three sizes the growth per side
//! (`0.125 × side` = 10.5 and 17.5 px) is not an integer. We grow each side by
//! `m = floor(0.125·side + 0.5)` whole pixels (round half up: 11, 14, 18), keeping the ring
//! symmetric and pixel-aligned; the context sides are 106, 140 and 176 px (1.26×, 1.25×, 1.26×).
//!
//! Boxes are [`PixelBox`]es in pixel-edge coordinates (see [`crate::data::image`]).

use thiserror::Error;

use crate::data::image::{PixelBox, ResizePad};
use crate::policy::invalid::InvalidRollout;
use crate::policy::rollout::SaliencyMap;

/// Window-search configuration (Appendix Table `tab:app-config`).
#[derive(Debug, Clone, PartialEq)]
pub struct WindowConfig {
    /// Side of the square model input the windows live on (224).
    pub input_size: usize,
    /// Candidate window sides in pixels, searched in this order (`{84, 112, 140}`).
    pub sides: Vec<usize>,
    /// Window stride in pixels (14, the SigLIP patch size).
    pub stride: usize,
    /// Context expansion factor of `ρ(b)` (1.25).
    pub context_scale: f64,
    /// Padding added on each side of the selected window, as a fraction of its side (0.10).
    pub pad_frac: f64,
    /// Minimum side of the final crop in input-frame pixels (56).
    pub min_side: f64,
    /// Minimum total saliency mass of a usable view (`ε = 1e-6`).
    pub mass_eps: f64,
}

impl Default for WindowConfig {
    fn default() -> Self {
        Self {
            input_size: 224,
            sides: vec![84, 112, 140],
            stride: 14,
            context_scale: 1.25,
            pad_frac: 0.10,
            min_side: 56.0,
            mass_eps: 1e-6,
        }
    }
}

impl WindowConfig {
    /// The paper's configuration scaled to a `size`-pixel input with `patch`-pixel patches (a
    /// smaller test model): window sides and the minimum side in proportion to 224, the stride
    /// one patch. `for_input(224, 14)` is [`WindowConfig::default`].
    pub fn for_input(size: usize, patch: usize) -> Self {
        let paper = Self::default();
        let scale = size as f64 / paper.input_size as f64;
        Self {
            input_size: size,
            sides: paper
                .sides
                .iter()
                .map(|&s| ((s as f64 * scale).round() as usize).max(1))
                .collect(),
            stride: patch,
            min_side: paper.min_side * scale,
            ..paper
        }
    }

    /// Pixels added on each side of a window of side `side` to form `ρ(b)` (see "Ring rounding").
    pub fn ring_margin(&self, side: usize) -> usize {
        ((self.context_scale - 1.0) * side as f64 * 0.5 + 0.5).floor() as usize
    }

    fn validate(&self) -> Result<(), CropError> {
        let bad = |m: &str| Err(CropError::BadConfig(m.to_string()));
        if self.input_size == 0 {
            return bad("input_size must be positive");
        }
        if self.sides.is_empty() || self.sides.contains(&0) {
            return bad("sides must be non-empty and positive");
        }
        if self.stride == 0 {
            return bad("stride must be positive");
        }
        if !(self.context_scale.is_finite() && self.context_scale >= 1.0) {
            return bad("context_scale must be finite and >= 1");
        }
        if !(self.pad_frac.is_finite() && self.pad_frac >= 0.0) {
            return bad("pad_frac must be finite and >= 0");
        }
        if !(self.min_side.is_finite() && self.min_side >= 0.0) {
            return bad("min_side must be finite and >= 0");
        }
        if !(self.mass_eps.is_finite() && self.mass_eps >= 0.0) {
            return bad("mass_eps must be finite and >= 0");
        }
        Ok(())
    }
}

/// Errors of [`select_crop`]: an invalid rollout (fall back to the base path) or a caller error.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum CropError {
    /// The rollout is invalid by the paper's rules; skip refinement.
    #[error("invalid rollout: {0}")]
    Invalid(#[from] InvalidRollout),
    /// The configuration is unusable.
    #[error("bad window config: {0}")]
    BadConfig(String),
    /// No saliency maps were given.
    #[error("no views")]
    NoViews,
    /// Saliency maps and geometries differ in number.
    #[error("{maps} saliency maps but {geoms} geometries")]
    ViewCountMismatch { maps: usize, geoms: usize },
    /// A map does not hold `grid²` values.
    #[error("view {view}: saliency has {len} values, grid {grid} needs grid²")]
    BadMap {
        view: usize,
        grid: usize,
        len: usize,
    },
    /// A geometry's output size is not the configured input size.
    #[error("view {view}: geometry output {out_h}x{out_w} != input size {input_size}")]
    GeometryMismatch {
        view: usize,
        out_h: usize,
        out_w: usize,
        input_size: usize,
    },
}

/// The selected crop.
#[derive(Debug, Clone, PartialEq)]
pub struct CropSelection {
    /// Index of the selected view.
    pub view: usize,
    /// The selected window `b*` in the input frame (integer pixel edges).
    pub window: PixelBox,
    /// Its score (eq. `eq:crop-window-app`).
    pub score: f64,
    /// The padded box, clipped to the input image and its content region (input frame).
    pub box_input: PixelBox,
    /// The same box in the original observation's pixels, clipped to the original image.
    pub box_original: PixelBox,
    /// `(x1/W, y1/H_I, x2/W, y2/H_I)` of `box_original` (crop-position MLP input, eq. `eq:aug-prefix`).
    pub box_normalized: [f32; 4],
}

/// One candidate window and its score.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Candidate {
    /// Window side in pixels.
    pub side: usize,
    /// Left edge.
    pub x: usize,
    /// Top edge.
    pub y: usize,
    /// `mean(b) − mean(ρ(b) \ b)`; NaN when the clipped ring is empty.
    pub score: f64,
}

/// Bilinear resampling of a row-major `in_h × in_w` map to `out_h × out_w`, PyTorch
/// `F.interpolate(mode="bilinear", align_corners=False)` convention: destination pixel `d` reads
/// source coordinate `(d + 0.5)·in/out − 0.5`, clamped below at 0; the upper neighbour is clamped
/// to `in − 1`. Computed in `f64`. Used for the saliency upsampling of Appendix "Rollout
/// Aggregation" ("bilinearly upsampled ... before window search"). `None` when a size is zero or
/// `values.len() != in_h · in_w`.
pub fn upsample_bilinear(
    values: &[f32],
    in_h: usize,
    in_w: usize,
    out_h: usize,
    out_w: usize,
) -> Option<Vec<f64>> {
    let taps = |inp: usize, out: usize| -> Vec<(usize, usize, f64)> {
        let scale = inp as f64 / out as f64;
        (0..out)
            .map(|d| {
                let src = ((d as f64 + 0.5) * scale - 0.5).max(0.0);
                let i0 = (src.floor() as usize).min(inp - 1);
                let i1 = (i0 + 1).min(inp - 1);
                (i0, i1, (src - i0 as f64).clamp(0.0, 1.0))
            })
            .collect()
    };
    if in_h == 0 || in_w == 0 || values.len() != in_h * in_w {
        return None;
    }
    let ty = taps(in_h, out_h);
    let tx = taps(in_w, out_w);
    let at = |r: usize, c: usize| f64::from(values[r * in_w + c]);
    let mut out = Vec::with_capacity(out_h * out_w);
    for &(y0, y1, ly) in &ty {
        for &(x0, x1, lx) in &tx {
            let top = (1.0 - lx) * at(y0, x0) + lx * at(y0, x1);
            let bot = (1.0 - lx) * at(y1, x0) + lx * at(y1, x1);
            out.push((1.0 - ly) * top + ly * bot);
        }
    }
    Some(out)
}

/// Summed-area table of an `n × n` map: `I[y][x] = Σ_{r<y, c<x} S[r][c]`, `(n+1)²` entries.
struct SummedArea {
    n: usize,
    table: Vec<f64>,
}

impl SummedArea {
    fn new(map: &[f64], n: usize) -> Self {
        let w = n + 1;
        let mut table = vec![0.0f64; w * w];
        for r in 0..n {
            let mut row = 0.0;
            for c in 0..n {
                row += map[r * n + c];
                table[(r + 1) * w + c + 1] = table[r * w + c + 1] + row;
            }
        }
        Self { n, table }
    }

    /// Sum over `[x1, x2) × [y1, y2)`.
    fn sum(&self, x1: usize, y1: usize, x2: usize, y2: usize) -> f64 {
        let w = self.n + 1;
        self.table[y2 * w + x2] - self.table[y1 * w + x2] - self.table[y2 * w + x1]
            + self.table[y1 * w + x1]
    }
}

/// Scores of every candidate window of one upsampled `n × n` map (eq. `eq:crop-window-app`), in
/// `(side in config order, y, x)` order. `map` is row-major with `n = cfg.input_size`.
pub fn window_scores(map: &[f64], cfg: &WindowConfig) -> Vec<Candidate> {
    let n = cfg.input_size;
    if map.len() != n * n {
        return Vec::new();
    }
    let sat = SummedArea::new(map, n);
    let mut out = Vec::new();
    for &side in &cfg.sides {
        if side > n {
            continue;
        }
        let m = cfg.ring_margin(side);
        let inner_area = (side * side) as f64;
        for y in (0..=n - side).step_by(cfg.stride) {
            for x in (0..=n - side).step_by(cfg.stride) {
                let inner = sat.sum(x, y, x + side, y + side);
                let (rx1, ry1) = (x.saturating_sub(m), y.saturating_sub(m));
                let (rx2, ry2) = ((x + side + m).min(n), (y + side + m).min(n));
                let ring_area = ((rx2 - rx1) * (ry2 - ry1) - side * side) as f64;
                let score = if ring_area > 0.0 {
                    let ring = sat.sum(rx1, ry1, rx2, ry2) - inner;
                    inner / inner_area - ring / ring_area
                } else {
                    f64::NAN
                };
                out.push(Candidate { side, x, y, score });
            }
        }
    }
    out
}

/// Selects the crop of Appendix "Contrastive Window Search" over all views (eq.
/// `eq:crop-window-app`), applies padding, clipping and the invalid-rollout rules, and maps the box
/// to the original observation. `saliency[v]` is view `v`'s `g × g` map (from
/// [`crate::policy::rollout::saliency`]) and `geoms[v]` its `resize_with_pad` geometry. See the
/// module docs for every convention.
pub fn select_crop(
    saliency: &[SaliencyMap],
    geoms: &[ResizePad],
    cfg: &WindowConfig,
) -> Result<CropSelection, CropError> {
    cfg.validate()?;
    check_views(saliency, geoms, cfg.input_size)?;
    let masses = view_masses(saliency, cfg)?;
    let (view, c) = best_window(saliency, &masses, cfg)?;
    finish_box(view, c, &geoms[view], cfg)
}

/// The caller's errors: no views, as many maps as geometries, each map square and each
/// geometry's output the `n × n` input.
fn check_views(saliency: &[SaliencyMap], geoms: &[ResizePad], n: usize) -> Result<(), CropError> {
    if saliency.is_empty() {
        return Err(CropError::NoViews);
    }
    if saliency.len() != geoms.len() {
        return Err(CropError::ViewCountMismatch {
            maps: saliency.len(),
            geoms: geoms.len(),
        });
    }
    for (view, (s, g)) in saliency.iter().zip(geoms).enumerate() {
        if s.grid == 0 || s.values.len() != s.grid * s.grid {
            return Err(CropError::BadMap {
                view,
                grid: s.grid,
                len: s.values.len(),
            });
        }
        if g.out_h != n || g.out_w != n {
            return Err(CropError::GeometryMismatch {
                view,
                out_h: g.out_h,
                out_w: g.out_w,
                input_size: n,
            });
        }
    }
    Ok(())
}

/// Step 1: each view's total mass `Σ S`, once every value is known finite; an invalid rollout
/// when no view reaches `ε`.
fn view_masses(saliency: &[SaliencyMap], cfg: &WindowConfig) -> Result<Vec<f64>, CropError> {
    // Non-finite anywhere invalidates the rollout: a NaN means the attention product broke.
    for (view, s) in saliency.iter().enumerate() {
        if let Some(index) = s.values.iter().position(|v| !v.is_finite()) {
            return Err(InvalidRollout::NonFiniteSaliency { view, index }.into());
        }
    }
    let masses: Vec<f64> = saliency
        .iter()
        .map(|s| s.values.iter().map(|&v| f64::from(v)).sum())
        .collect();
    if masses.iter().all(|&m| m < cfg.mass_eps) {
        let max_mass = masses.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
        return Err(InvalidRollout::LowMass {
            max_mass,
            eps: cfg.mass_eps,
        }
        .into());
    }
    Ok(masses)
}

/// Steps 2–4: the best finite-scored window over the views with enough mass (`masses[v]`),
/// the first maximum in `(view, side, y, x)` order.
fn best_window(
    saliency: &[SaliencyMap],
    masses: &[f64],
    cfg: &WindowConfig,
) -> Result<(usize, Candidate), CropError> {
    let n = cfg.input_size;
    let mut best: Option<(usize, Candidate)> = None;
    for (view, s) in saliency.iter().enumerate() {
        if masses[view] < cfg.mass_eps {
            continue;
        }
        // `check_views` validated the map, so upsampling cannot fail; skip the view defensively.
        let Some(up) = upsample_bilinear(&s.values, s.grid, s.grid, n, n) else {
            continue;
        };
        for c in window_scores(&up, cfg) {
            if !c.score.is_finite() {
                continue;
            }
            // Strictly greater: the first maximum in (view, side, y, x) order wins.
            if best.is_none_or(|(_, b)| c.score > b.score) {
                best = Some((view, c));
            }
        }
    }
    best.ok_or(CropError::Invalid(InvalidRollout::NoFiniteCandidate))
}

/// Steps 5–8 for window `c` of `view` (geometry `geom`): pad and clip it, apply the
/// degenerate-box and minimum-side rules, map it to the original observation.
fn finish_box(
    view: usize,
    c: Candidate,
    geom: &ResizePad,
    cfg: &WindowConfig,
) -> Result<CropSelection, CropError> {
    let n = cfg.input_size;
    let window = PixelBox::new(
        c.x as f64,
        c.y as f64,
        (c.x + c.side) as f64,
        (c.y + c.side) as f64,
    );
    // Steps 5–6: pad, clip to the input square and to the view's content region.
    let b = window
        .grow(cfg.pad_frac * c.side as f64)
        .intersect(&PixelBox::image(n, n))
        .intersect(&geom.content_box());
    if !b.is_proper() {
        return Err(InvalidRollout::DegenerateBox { view, box_input: b }.into());
    }
    let side = b.min_side();
    if side < cfg.min_side {
        return Err(InvalidRollout::TooSmall {
            view,
            side,
            min_side: cfg.min_side,
        }
        .into());
    }
    let o = b
        .to_original(geom)
        .intersect(&PixelBox::image(geom.in_w, geom.in_h));
    if !o.is_proper() {
        return Err(InvalidRollout::DegenerateBox { view, box_input: b }.into());
    }
    Ok(CropSelection {
        view,
        window,
        score: c.score,
        box_input: b,
        box_original: o,
        box_normalized: o.normalized(geom.in_w, geom.in_h),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scaled_configuration_keeps_the_papers_at_224() {
        assert_eq!(WindowConfig::for_input(224, 14), WindowConfig::default());
        let small = WindowConfig::for_input(56, 14);
        assert_eq!(small.sides, vec![21, 28, 35]);
        assert_eq!((small.stride, small.min_side), (14, 14.0));
    }
    use rand::{Rng, SeedableRng};

    /// An integer-edged box (the windows live on the pixel grid).
    fn px([x1, y1, x2, y2]: [usize; 4]) -> PixelBox {
        PixelBox::new(x1 as f64, y1 as f64, x2 as f64, y2 as f64)
    }

    fn identity_geom() -> ResizePad {
        ResizePad::new(224, 224, 224, 224).unwrap()
    }

    fn map(grid: usize, values: Vec<f32>) -> SaliencyMap {
        SaliencyMap { grid, values }
    }

    /// A 224² "grid" map (upsampling to 224 is then the identity) with `value` on a square.
    fn square_map(x: usize, y: usize, side: usize, value: f32) -> SaliencyMap {
        let mut v = vec![0.0f32; 224 * 224];
        for r in y..y + side {
            for c in x..x + side {
                v[r * 224 + c] = value;
            }
        }
        map(224, v)
    }

    #[test]
    fn upsample_hand_computed() {
        // torch: F.interpolate([[1,2],[3,4]], size=(4,4), bilinear, align_corners=False) =
        // [[1, 1.25, 1.75, 2], [1.5, 1.75, 2.25, 2.5], [2.5, 2.75, 3.25, 3.5], [3, 3.25, 3.75, 4]]
        // (src = (d+0.5)/2 - 0.5 = -0.25 -> 0, 0.25, 0.75, 1.25 -> clamped neighbour).
        let up = upsample_bilinear(&[1.0, 2.0, 3.0, 4.0], 2, 2, 4, 4).unwrap();
        let e = [
            1.0, 1.25, 1.75, 2.0, 1.5, 1.75, 2.25, 2.5, 2.5, 2.75, 3.25, 3.5, 3.0, 3.25, 3.75, 4.0,
        ];
        for (a, b) in up.iter().zip(e) {
            assert!((a - b).abs() < 1e-12);
        }
        // 16 -> 224 (scale 1/14): pixel 0..6 clamp to cell 0; pixel 7 is exactly cell 0
        // ((7.5)/14 - 0.5 = 0.0357.. -> 0.0357 of the way to cell 1); pixel 21: (21.5/14 - 0.5)
        // = 1.0357 -> cells 1 and 2 with weight 0.0357.
        let mut g = vec![0.0f32; 256];
        g[1] = 14.0; // row 0, col 1
        let up = upsample_bilinear(&g, 16, 16, 224, 224).unwrap();
        assert_eq!(up[0], 0.0);
        assert!((up[7] - 14.0 * (7.5 / 14.0 - 0.5)).abs() < 1e-12);
        assert!((up[20] - 14.0 * (20.5 / 14.0 - 0.5)).abs() < 1e-12);
        assert!((up[21] - 14.0 * (1.0 - (21.5 / 14.0 - 1.5))).abs() < 1e-12);
        // Identity when sizes match.
        let v: Vec<f32> = (0..9).map(|i| i as f32).collect();
        let up = upsample_bilinear(&v, 3, 3, 3, 3).unwrap();
        assert!(up.iter().zip(&v).all(|(a, &b)| *a == f64::from(b)));
    }

    #[test]
    fn candidate_grid_and_margins() {
        let cfg = WindowConfig::default();
        assert_eq!(
            cfg.sides
                .iter()
                .map(|&s| cfg.ring_margin(s))
                .collect::<Vec<_>>(),
            vec![11, 14, 18]
        );
        let c = window_scores(&vec![1.0; 224 * 224], &cfg);
        assert_eq!(c.len(), 11 * 11 + 9 * 9 + 7 * 7);
        assert_eq!((c[0].side, c[0].x, c[0].y), (84, 0, 0));
        assert_eq!((c[1].side, c[1].x, c[1].y), (84, 14, 0));
        assert_eq!((c[11].x, c[11].y), (0, 14));
        let last = c.last().unwrap();
        assert_eq!((last.side, last.x, last.y), (140, 84, 84));
        assert!(c.iter().all(|c| c.score == 0.0));
    }

    /// Independent brute force: direct summation of `b` and of the clipped ring for every
    /// candidate, margins hard-coded from the documented rounding (84→11, 112→14, 140→18).
    fn brute_force(up: &[f64]) -> Vec<(usize, usize, usize, f64)> {
        let mut out = Vec::new();
        for (side, m) in [(84usize, 11i64), (112, 14), (140, 18)] {
            let mut y = 0;
            while y + side <= 224 {
                let mut x = 0;
                while x + side <= 224 {
                    let (mut sin, mut nin, mut sring, mut nring) = (0.0, 0usize, 0.0, 0usize);
                    for r in (y as i64 - m)..(y as i64 + side as i64 + m) {
                        for c in (x as i64 - m)..(x as i64 + side as i64 + m) {
                            if r < 0 || c < 0 || r >= 224 || c >= 224 {
                                continue;
                            }
                            let v = up[r as usize * 224 + c as usize];
                            let inside = r >= y as i64
                                && r < (y + side) as i64
                                && c >= x as i64
                                && c < (x + side) as i64;
                            if inside {
                                sin += v;
                                nin += 1;
                            } else {
                                sring += v;
                                nring += 1;
                            }
                        }
                    }
                    out.push((side, x, y, sin / nin as f64 - sring / nring as f64));
                    x += 14;
                }
                y += 14;
            }
        }
        out
    }

    #[test]
    fn equals_brute_force_on_random_maps() {
        let mut rng = rand::rngs::StdRng::seed_from_u64(2024);
        let cfg = WindowConfig::default();
        for trial in 0..4 {
            let views = 1 + trial % 3;
            let grid = [16usize, 8, 16, 5][trial];
            let maps: Vec<SaliencyMap> = (0..views)
                .map(|_| {
                    map(
                        grid,
                        (0..grid * grid)
                            .map(|_| rng.random_range(0.0f32..1.0).powi(4))
                            .collect(),
                    )
                })
                .collect();
            let mut best: Option<(usize, usize, usize, usize, f64)> = None;
            for (v, m) in maps.iter().enumerate() {
                let up = upsample_bilinear(&m.values, grid, grid, 224, 224).unwrap();
                let fast = window_scores(&up, &cfg);
                let slow = brute_force(&up);
                assert_eq!(fast.len(), slow.len());
                for (f, s) in fast.iter().zip(&slow) {
                    assert_eq!((f.side, f.x, f.y), (s.0, s.1, s.2));
                    assert!((f.score - s.3).abs() < 1e-9, "{f:?} vs {s:?}");
                }
                for s in slow {
                    if best.is_none_or(|b| s.3 > b.4) {
                        best = Some((v, s.0, s.1, s.2, s.3));
                    }
                }
            }
            let geoms = vec![identity_geom(); views];
            let sel = select_crop(&maps, &geoms, &cfg).unwrap();
            let (v, side, x, y, score) = best.unwrap();
            assert!((sel.score - score).abs() < 1e-9);
            assert_eq!((sel.view, sel.window), (v, px([x, y, x + side, y + side])));
        }
    }

    #[test]
    fn planted_pixel_square_is_found_exactly() {
        // A 112-px bright square at (42, 56) on a zero map: the identical window scores
        // 1 - 0 = 1, the maximum possible for a {0, 1} map, and is the only such window.
        let cfg = WindowConfig::default();
        let sel = select_crop(&[square_map(42, 56, 112, 1.0)], &[identity_geom()], &cfg).unwrap();
        assert_eq!(sel.window, px([42, 56, 154, 168]));
        assert_eq!(sel.score, 1.0);
        // Padding 11.2 px each side.
        let e = [30.8, 44.8, 165.2, 179.2];
        for (a, b) in sel.box_input.to_array().iter().zip(e) {
            assert!((a - b).abs() < 1e-9);
        }
        assert_eq!(sel.box_original, sel.box_input); // identity geometry
    }

    #[test]
    fn planted_grid_square_is_found() {
        // 16×16 map with a bright 6×6-cell block at cells (rows 3..9, cols 5..11) = pixels
        // x 70..154, y 42..126: the bilinear blur is symmetric about the block, so the aligned
        // 84-px window is the best.
        let mut v = vec![0.0f32; 256];
        for r in 3..9 {
            for c in 5..11 {
                v[r * 16 + c] = 1.0;
            }
        }
        let other = map(16, vec![0.01; 256]);
        let sel = select_crop(
            &[other, map(16, v)],
            &[identity_geom(), identity_geom()],
            &WindowConfig::default(),
        )
        .unwrap();
        assert_eq!(sel.view, 1);
        assert_eq!(sel.window, px([70, 42, 154, 126]));
    }

    #[test]
    fn ties_pick_first_in_view_side_y_x_order() {
        let cfg = WindowConfig::default();
        // Constant map: every score is exactly 0 -> view 0, side 84, y 0, x 0.
        let flat = map(16, vec![0.5; 256]);
        let sel = select_crop(
            &[flat.clone(), flat],
            &[identity_geom(), identity_geom()],
            &cfg,
        )
        .unwrap();
        assert_eq!((sel.view, sel.window), (0, px([0, 0, 84, 84])));
        assert_eq!(sel.score, 0.0);
        // Two identical squares side by side (mirror-symmetric map): the smaller x wins.
        let mut m = square_map(14, 70, 84, 1.0);
        for r in 70..154 {
            for c in 126..210 {
                m.values[r * 224 + c] = 1.0;
            }
        }
        let sel = select_crop(&[m.clone()], &[identity_geom()], &cfg).unwrap();
        assert_eq!(sel.window, px([14, 70, 98, 154]));
        // The same map in two views: view 0 wins.
        let sel = select_crop(&[m.clone(), m], &[identity_geom(), identity_geom()], &cfg).unwrap();
        assert_eq!(sel.view, 0);
    }

    #[test]
    fn corners_use_clipped_rings() {
        let cfg = WindowConfig::default();
        // Top-left corner: ring = [0, 95)² \ [0, 84)² = 95² - 84² = 1969 pixels, all zero.
        let sel = select_crop(&[square_map(0, 0, 84, 1.0)], &[identity_geom()], &cfg).unwrap();
        assert_eq!(sel.window, px([0, 0, 84, 84]));
        assert_eq!(sel.score, 1.0);
        let e = [0.0, 0.0, 92.4, 92.4];
        for (a, b) in sel.box_input.to_array().iter().zip(e) {
            assert!((a - b).abs() < 1e-9);
        }
        // Bottom-right corner.
        let sel = select_crop(&[square_map(140, 140, 84, 1.0)], &[identity_geom()], &cfg).unwrap();
        assert_eq!(sel.window, px([140, 140, 224, 224]));
        let e = [131.6, 131.6, 224.0, 224.0];
        for (a, b) in sel.box_input.to_array().iter().zip(e) {
            assert!((a - b).abs() < 1e-9);
        }
        // Ring mean with a clipped ring: a corner window over a map that is 1 inside and 0.5 on
        // the clipped ring [0,95)²: score = 1 - 0.5.
        let mut m = square_map(0, 0, 95, 0.5);
        for r in 0..84 {
            for c in 0..84 {
                m.values[r * 224 + c] = 1.0;
            }
        }
        let up = upsample_bilinear(&m.values, 224, 224, 224, 224).unwrap();
        let c = window_scores(&up, &cfg);
        assert!((c[0].score - 0.5).abs() < 1e-12);
    }

    #[test]
    fn masked_view_is_skipped() {
        let cfg = WindowConfig::default();
        let sel = select_crop(
            &[map(16, vec![0.0; 256]), square_map(42, 42, 84, 1.0)],
            &[identity_geom(), identity_geom()],
            &cfg,
        )
        .unwrap();
        assert_eq!(sel.view, 1);
    }

    #[test]
    fn invalid_non_finite() {
        let mut v = vec![0.1f32; 256];
        v[37] = f32::NAN;
        let err = select_crop(
            &[map(16, vec![0.1; 256]), map(16, v)],
            &[identity_geom(), identity_geom()],
            &WindowConfig::default(),
        )
        .unwrap_err();
        assert_eq!(
            err,
            CropError::Invalid(InvalidRollout::NonFiniteSaliency { view: 1, index: 37 })
        );
        let mut v = vec![0.1f32; 256];
        v[0] = f32::INFINITY;
        assert!(matches!(
            select_crop(&[map(16, v)], &[identity_geom()], &WindowConfig::default()),
            Err(CropError::Invalid(InvalidRollout::NonFiniteSaliency { .. }))
        ));
    }

    #[test]
    fn invalid_low_mass() {
        let err = select_crop(
            &[map(16, vec![1e-9; 256]), map(16, vec![0.0; 256])],
            &[identity_geom(), identity_geom()],
            &WindowConfig::default(),
        )
        .unwrap_err();
        assert!(matches!(
            err,
            CropError::Invalid(InvalidRollout::LowMass { max_mass, .. }) if max_mass < 1e-6
        ));
    }

    #[test]
    fn invalid_no_finite_candidate() {
        // A full-image window has an empty ring; a too-large window has no position at all.
        for sides in [vec![224], vec![300]] {
            let cfg = WindowConfig {
                sides,
                ..WindowConfig::default()
            };
            assert_eq!(
                select_crop(&[map(16, vec![0.5; 256])], &[identity_geom()], &cfg),
                Err(CropError::Invalid(InvalidRollout::NoFiniteCandidate))
            );
        }
    }

    #[test]
    fn invalid_box_in_padding() {
        // 100×1000 (H×W) original: content rows 101..123 of the 224 input. A bright square at the
        // top of the input is selected and its padded box [*, 0, *, 92.4] lies in the padding.
        let geom = ResizePad::new(100, 1000, 224, 224).unwrap();
        assert_eq!((geom.pad_top, geom.new_h), (101, 22));
        let err = select_crop(
            &[square_map(70, 0, 84, 1.0)],
            &[geom],
            &WindowConfig::default(),
        )
        .unwrap_err();
        assert!(matches!(
            err,
            CropError::Invalid(InvalidRollout::DegenerateBox { view: 0, .. })
        ));
    }

    #[test]
    fn invalid_too_small() {
        // Small windows: 28 px + 2·2.8 px padding = 33.6 < 56.
        let cfg = WindowConfig {
            sides: vec![28],
            ..WindowConfig::default()
        };
        let err =
            select_crop(&[square_map(98, 98, 28, 1.0)], &[identity_geom()], &cfg).unwrap_err();
        match err {
            CropError::Invalid(InvalidRollout::TooSmall { side, .. }) => {
                assert!((side - 33.6).abs() < 1e-9)
            }
            e => panic!("{e:?}"),
        }
        // A thin content strip: 100×1000 has 22 content rows, so any crop is < 56 px tall.
        let geom = ResizePad::new(100, 1000, 224, 224).unwrap();
        let err = select_crop(
            &[square_map(70, 98, 84, 1.0)],
            &[geom],
            &WindowConfig::default(),
        )
        .unwrap_err();
        assert!(matches!(
            err,
            CropError::Invalid(InvalidRollout::TooSmall { .. })
        ));
    }

    #[test]
    fn maps_back_to_original_and_round_trips() {
        let cfg = WindowConfig::default();
        for (h, w) in [(256usize, 256usize), (480, 640), (640, 480)] {
            let geom = ResizePad::new(h, w, 224, 224).unwrap();
            // Bright square in the middle of the content.
            let sel = select_crop(&[square_map(70, 70, 84, 1.0)], &[geom], &cfg).unwrap();
            assert_eq!(sel.window, px([70, 70, 154, 154]));
            let b = sel.box_input;
            let o = sel.box_original;
            assert!(PixelBox::image(w, h).contains(&o));
            // Round trip original -> input.
            let rt = o.to_input(&geom);
            for (a, e) in rt.to_array().iter().zip(b.to_array()) {
                assert!((a - e).abs() < 1e-9, "{h}x{w}: {rt} vs {b}");
            }
            let (b, o) = (b.to_array(), o.to_array());
            // Explicit inverse of resize_with_pad.
            let sx = w as f64 / geom.new_w as f64;
            let sy = h as f64 / geom.new_h as f64;
            assert!((o[0] - (b[0] - geom.pad_left as f64) * sx).abs() < 1e-9);
            assert!((o[3] - (b[3] - geom.pad_top as f64) * sy).abs() < 1e-9);
            let nrm = sel.box_normalized;
            assert!((f64::from(nrm[0]) - o[0] / w as f64).abs() < 1e-6);
            assert!((f64::from(nrm[3]) - o[3] / h as f64).abs() < 1e-6);
        }
        // 480×640 (H×W): the content spans rows 28..196; a square near the top gets clipped to
        // the content, so its original box starts at row 0.
        let geom = ResizePad::new(480, 640, 224, 224).unwrap();
        let sel = select_crop(&[square_map(70, 14, 84, 1.0)], &[geom], &cfg).unwrap();
        assert_eq!(sel.box_input.y1, 28.0);
        assert_eq!(sel.box_original.y1, 0.0);
        assert_eq!(sel.box_normalized[1], 0.0);
        // 256×256: scale 256/224 on both axes, no padding.
        let geom = ResizePad::new(256, 256, 224, 224).unwrap();
        let sel = select_crop(&[square_map(70, 70, 84, 1.0)], &[geom], &cfg).unwrap();
        let s = 256.0 / 224.0;
        assert!((sel.box_original.x1 - (70.0 - 8.4) * s).abs() < 1e-9);
        assert!((sel.box_original.x2 - (154.0 + 8.4) * s).abs() < 1e-9);
    }

    #[test]
    fn caller_errors() {
        let cfg = WindowConfig::default();
        assert_eq!(select_crop(&[], &[], &cfg), Err(CropError::NoViews));
        assert!(matches!(
            select_crop(&[map(16, vec![0.1; 256])], &[], &cfg),
            Err(CropError::ViewCountMismatch { .. })
        ));
        assert!(matches!(
            select_crop(&[map(16, vec![0.1; 255])], &[identity_geom()], &cfg),
            Err(CropError::BadMap { .. })
        ));
        let g = ResizePad::new(300, 300, 256, 256).unwrap();
        assert!(matches!(
            select_crop(&[map(16, vec![0.1; 256])], &[g], &cfg),
            Err(CropError::GeometryMismatch { .. })
        ));
        let bad = WindowConfig {
            stride: 0,
            ..WindowConfig::default()
        };
        assert!(matches!(
            select_crop(&[map(16, vec![0.1; 256])], &[identity_geom()], &bad),
            Err(CropError::BadConfig(_))
        ));
    }
}

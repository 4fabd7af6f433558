//! The scene the camera renders: plates on a table, the target plate, its button, and the
//! instruction — "press the button on the red plate".
//!
//! World coordinates: the table is the unit square, x to the right and y towards the viewer (down
//! in the overhead camera), so world `(x, y)` is camera pixel `(x·448, y·448)`. Every size is
//! fixed here, in camera pixels at 448, before any policy is compared (`docs/demo.md`, "The
//! task"): the task is not tuned afterwards on the variants' results.
//!
//! The task isolates precision given coarse localisation, the case the paper's refinement is
//! for (§Method, "Uncertainty-Gated Refinement"; its largest gain is on a single-view real-world
//! benchmark). Finding the plate is easy: it is the only red one, Ø96 px (48 px at the policy's
//! 224 input). Where to press is not: the button is a dark 6 × 6-px square anywhere within
//! [`BUTTON_SPREAD_PX`] of the plate's centre, 3 px inside a 28-px patch at the 224 input, and
//! 8 px with a spread of ±37 px (more than a patch either way) in a crop of the smallest window
//! the contrastive search picks (84 of 224 → 168 of 448 → re-encoded at 224); a press succeeds
//! within [`SUCCESS_RADIUS_PX`] of it. A policy that reaches the plate's centre without seeing
//! the button succeeds about a third of the time by geometry; one that sees it and places its
//! press as well as the demo's policies do (≈ 7.5 px rms per axis, measured) about 90 %.
//!
//! These sizes are the second version: at half the scale (Ø48 plate, 4-px button within 14 px,
//! 8-px radius; commit 1f7805d) the success radius was finer than any trained policy's placement
//! and the button moved less than a patch in the crop (`docs/demo.md`, "The answer handed over").

use atvla_types::PixelBox;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

/// Side of the camera image, in pixels.
pub const MAIN_SIZE: usize = 448;
/// Plates on the table: the red target and grey distractors of the same size.
pub const NUM_PLATES: usize = 3;
/// Plate radius (px at 448): Ø96, 48 px at the 224 input.
pub const PLATE_RADIUS_PX: f64 = 48.0;
/// Side of the square button (px at 448): 3 px at the 224 input, 8 px in the smallest window's
/// crop.
pub const BUTTON_SIZE_PX: f64 = 6.0;
/// The button's centre lies uniformly in a disc of this radius around its plate's centre.
pub const BUTTON_SPREAD_PX: f64 = 28.0;
/// A press counts as a hit within this horizontal distance of the target's button (px at 448).
pub const SUCCESS_RADIUS_PX: f64 = 16.0;
/// Smallest distance between two plate centres (px at 448).
pub const MIN_SPACING_PX: f64 = 120.0;
/// Plate centres lie in `[MARGIN, 1 − MARGIN]²` (world units), so the padded smallest window
/// (202 px at 448) around any plate fits in the image.
pub const MARGIN: f64 = 0.23;
/// Side of b^gt (px at 448): the smallest window of the contrastive search (84 px at 224),
/// centred on the target plate, so a ground-truth crop (`pad_clip(b^gt)`) is the crop of a
/// perfectly placed smallest rollout window and both have the same zoom.
pub const TASK_BOX_SIDE_PX: f64 = 168.0;

/// One camera pixel in world units.
pub const PX: f64 = 1.0 / MAIN_SIZE as f64;

/// The one instruction: nothing to ground but "red".
pub const INSTRUCTION: &str = "press the button on the red plate";

pub const RED_RGB: [u8; 3] = [210, 45, 45];
pub const GREY_RGB: [u8; 3] = [150, 150, 155];
/// The button's colour.
pub const BUTTON_RGB: [u8; 3] = [20, 20, 20];
/// The table, its faint grid lines (every 56 px) and the floor beyond the table's edge.
pub const TABLE_RGB: [u8; 3] = [205, 190, 160];
pub const GRID_RGB: [u8; 3] = [190, 174, 142];
pub const FLOOR_RGB: [u8; 3] = [45, 45, 45];

#[derive(Debug, Clone, PartialEq)]
pub struct Plate {
    /// Centre (world units).
    pub centre: [f64; 2],
    /// The button's centre (world units), on a pixel corner so it renders as exactly 6 × 6 px.
    pub button: [f64; 2],
    pub red: bool,
}

impl Plate {
    /// Whether world point `p` lies on the plate (its button included).
    pub fn contains(&self, p: [f64; 2]) -> bool {
        let r = PLATE_RADIUS_PX * PX;
        (p[0] - self.centre[0]).powi(2) + (p[1] - self.centre[1]).powi(2) <= r * r
    }

    /// Whether `p` lies on the button.
    pub fn on_button(&self, p: [f64; 2]) -> bool {
        let h = 0.5 * BUTTON_SIZE_PX * PX;
        (p[0] - self.button[0]).abs() < h && (p[1] - self.button[1]).abs() < h
    }

    /// Tight bounding box `[x0, y0, x1, y1]` in world units.
    pub fn bounds(&self) -> [f64; 4] {
        let [cx, cy] = self.centre;
        let r = PLATE_RADIUS_PX * PX;
        [cx - r, cy - r, cx + r, cy + r]
    }

    pub fn rgb(&self) -> [u8; 3] {
        if self.red {
            RED_RGB
        } else {
            GREY_RGB
        }
    }
}

/// One seeded layout: everything the camera and the success check read.
#[derive(Debug, Clone, PartialEq)]
pub struct Scene {
    pub plates: Vec<Plate>,
    /// Index of the red plate in `plates`.
    pub target: usize,
    pub instruction: String,
}

impl Scene {
    /// The layout of `seed`: all randomness from one `StdRng`.
    pub fn generate(seed: u64) -> Self {
        let mut rng = StdRng::seed_from_u64(seed);
        let centres = place(&mut rng);
        let plates = centres
            .into_iter()
            .enumerate()
            .map(|(i, centre)| Plate {
                centre,
                button: button_position(centre, &mut rng),
                red: i == 0,
            })
            .collect();
        Self {
            plates,
            target: 0,
            instruction: INSTRUCTION.to_owned(),
        }
    }

    pub fn target(&self) -> &Plate {
        &self.plates[self.target]
    }

    /// The point to press (world units): the red plate's button.
    pub fn detail_point(&self) -> [f64; 2] {
        self.target().button
    }

    /// The ground-truth task-relevant box b^gt (app. "Training Data") in camera pixels: the
    /// [`TASK_BOX_SIDE_PX`] square centred on the target plate (inside the image by
    /// [`MARGIN`]).
    pub fn task_box(&self) -> PixelBox {
        square_box(self.target().centre, TASK_BOX_SIDE_PX)
    }

    /// The same window centred on the red plate's button instead of its centre: a box whose
    /// position is the answer (the crop-branch control `atvla demo record --box-on button`).
    pub fn button_box(&self) -> PixelBox {
        square_box(self.detail_point(), TASK_BOX_SIDE_PX)
    }

    /// The red plate's button's own square (`BUTTON_SIZE_PX`), camera pixels: the decisive
    /// detail, written to the box sidecar as `detail_box`.
    pub fn detail_box(&self) -> PixelBox {
        square_box(self.detail_point(), BUTTON_SIZE_PX)
    }

    /// The same window centred on distractor plate `i` (the misplaced-crop control).
    pub fn window_on(&self, i: usize) -> PixelBox {
        square_box(self.plates[i].centre, TASK_BOX_SIDE_PX)
    }

    /// The target plate's tight bounding box in camera pixels (for reporting).
    pub fn tight_box(&self) -> PixelBox {
        let b = self.target().bounds();
        let s = MAIN_SIZE as f64;
        PixelBox::from_f32(b.map(|v| (v * s).clamp(0.0, s) as f32))
    }

    /// The scene's colour at world point `p`, without the effector.
    pub fn shade(&self, p: [f64; 2]) -> [u8; 3] {
        if !(0.0..1.0).contains(&p[0]) || !(0.0..1.0).contains(&p[1]) {
            return FLOOR_RGB;
        }
        for o in &self.plates {
            if o.contains(p) {
                return if o.on_button(p) { BUTTON_RGB } else { o.rgb() };
            }
        }
        let cell = 56.0 * PX;
        if p[0] % cell < PX || p[1] % cell < PX {
            GRID_RGB
        } else {
            TABLE_RGB
        }
    }
}

/// The `side`-pixel square centred at world point `c`, clipped to the image, in camera pixels.
/// Rounded to f32, the precision of the box sidecar, so the box the evaluation crops at is the
/// one training read back from the recorded dataset.
fn square_box(c: [f64; 2], side: f64) -> PixelBox {
    let s = MAIN_SIZE as f64;
    let h = 0.5 * side;
    let (x, y) = (c[0] * s, c[1] * s);
    PixelBox::from_f32([x - h, y - h, x + h, y + h].map(|v| v.clamp(0.0, s) as f32))
}

/// Centres in `[MARGIN, 1 − MARGIN]²`, pairwise at least `MIN_SPACING_PX` apart (rejection
/// sampling; three plates always fit).
fn place(rng: &mut StdRng) -> Vec<[f64; 2]> {
    let min = MIN_SPACING_PX * PX;
    'layout: loop {
        let mut c: Vec<[f64; 2]> = Vec::with_capacity(NUM_PLATES);
        for _ in 0..NUM_PLATES {
            let mut tries = 0;
            loop {
                let p = [
                    rng.random_range(MARGIN..1.0 - MARGIN),
                    rng.random_range(MARGIN..1.0 - MARGIN),
                ];
                if c.iter().all(|q| (p[0] - q[0]).hypot(p[1] - q[1]) >= min) {
                    c.push(p);
                    break;
                }
                tries += 1;
                if tries > 200 {
                    continue 'layout;
                }
            }
        }
        return c;
    }
}

/// A button centre uniform in the disc of radius `BUTTON_SPREAD_PX` around `centre`, snapped to
/// a pixel corner (an even-sided square then covers whole pixels).
fn button_position(centre: [f64; 2], rng: &mut StdRng) -> [f64; 2] {
    let snap = |v: f64| (v * MAIN_SIZE as f64).round() * PX;
    loop {
        let d = [
            rng.random_range(-1.0..1.0f64),
            rng.random_range(-1.0..1.0f64),
        ];
        if d[0].hypot(d[1]) <= 1.0 {
            let r = BUTTON_SPREAD_PX * PX;
            return [snap(centre[0] + r * d[0]), snap(centre[1] + r * d[1])];
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn layouts_follow_the_fixed_task() {
        let mut far = 0usize;
        for seed in 0..500 {
            let s = Scene::generate(seed);
            assert_eq!(s.plates.len(), NUM_PLATES);
            assert_eq!(s.plates.iter().filter(|p| p.red).count(), 1);
            assert!(s.target().red);
            for (i, a) in s.plates.iter().enumerate() {
                let off = (a.button[0] - a.centre[0]).hypot(a.button[1] - a.centre[1]) / PX;
                // Snapping moves a button by at most half a pixel diagonal.
                assert!(off <= BUTTON_SPREAD_PX + 0.71, "seed {seed}: {off}");
                for c in 0..2 {
                    assert!((MARGIN..=1.0 - MARGIN).contains(&a.centre[c]));
                    let px = a.button[c] * MAIN_SIZE as f64;
                    assert!((px - px.round()).abs() < 1e-9, "on a pixel corner");
                }
                for b in &s.plates[i + 1..] {
                    let d = (a.centre[0] - b.centre[0]).hypot(a.centre[1] - b.centre[1]);
                    assert!(d >= MIN_SPACING_PX * PX, "seed {seed}");
                }
            }
            let t = s.target();
            let off = (t.button[0] - t.centre[0]).hypot(t.button[1] - t.centre[1]) / PX;
            far += usize::from(off > SUCCESS_RADIUS_PX);
            // b^gt is the full-size square, inside the image, centred on the plate.
            let b = s.task_box().to_f32();
            assert!((b[2] - b[0] - TASK_BOX_SIDE_PX as f32).abs() < 1e-3);
            assert!((b[3] - b[1] - TASK_BOX_SIDE_PX as f32).abs() < 1e-3);
            let pad = 0.1 * TASK_BOX_SIDE_PX as f32;
            assert!(
                b[0] - pad >= 0.0 && b[3] + pad <= MAIN_SIZE as f32,
                "seed {seed}"
            );
            let tb = s.tight_box().to_f32();
            assert!((tb[2] - tb[0] - 2.0 * PLATE_RADIUS_PX as f32).abs() < 1e-3);
            assert_eq!(s.instruction, INSTRUCTION);
        }
        // Uniform in a disc of 28 px: P(r > 16) = 1 − (16/28)² ≈ 0.67, so pressing the plate's
        // centre misses about two thirds of the time.
        let frac = far as f64 / 500.0;
        assert!((0.6..0.74).contains(&frac), "{frac}");
    }

    #[test]
    fn the_button_is_six_by_six_pixels_on_its_plate() {
        for seed in 0..20 {
            let s = Scene::generate(seed);
            for p in &s.plates {
                let mut n = 0;
                for v in 0..MAIN_SIZE {
                    for u in 0..MAIN_SIZE {
                        let w = [(u as f64 + 0.5) * PX, (v as f64 + 0.5) * PX];
                        n += usize::from(s.shade(w) == BUTTON_RGB && p.contains(w));
                    }
                }
                assert_eq!(n, 36, "seed {seed}");
            }
        }
    }
}

//! The scene description both cameras render: objects on a table, the target, and its instruction.
//!
//! World coordinates: the table is the unit square, x to the right and y towards the viewer (down
//! in the overhead camera), so world `(x, y)` is main-camera pixel `(x·448, y·448)`. Every size is
//! fixed here, in main-camera pixels, before any policy is compared (issue 11: the task is not tuned
//! afterwards).
//!
//! The task-relevant detail is a dark 3×3-pixel dot at 448 (1.5 px at the policy's 224 input), set
//! off the object's centre: the target is named by colour, shape and either "the one with the dot"
//! (its twin of the same colour and shape has none) or a relation to that twin, and success needs
//! contact within [`SUCCESS_RADIUS_PX`] of the dot. That is the paper's case for looking closer
//! (§Method, "Uncertainty-Gated Refinement"): the crop is re-encoded at 224 from the original
//! 448-pixel frame, where the dot is nine pixels instead of about two.

use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

/// Side of the overhead (main) camera image, in pixels.
pub const MAIN_SIZE: usize = 448;
/// Objects on the table: the target, its twin, three distractors.
pub const NUM_OBJECTS: usize = 5;
/// Disc radius; squares have half-side 0.85× and triangles circumradius 1.15× this (main px).
pub const OBJECT_RADIUS_PX: f64 = 22.0;
/// Side of the square detail dot (main px): 1.5 px once downsampled to 224.
pub const DOT_SIZE_PX: f64 = 3.0;
/// Distance from an object's centre to its dot (main px), so touching the centre misses.
pub const DOT_OFFSET_PX: f64 = 8.8;
/// Contact counts as a hit within this horizontal distance of the target's dot (main px).
pub const SUCCESS_RADIUS_PX: f64 = 4.0;
/// Smallest distance between two object centres (main px): bounding boxes never overlap.
pub const MIN_SPACING_PX: f64 = 67.0;
/// Object centres lie in `[MARGIN, 1 − MARGIN]²` (world units).
pub const MARGIN: f64 = 0.12;

/// One main-camera pixel in world units.
pub const PX: f64 = 1.0 / MAIN_SIZE as f64;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Shape {
    Disc,
    Square,
    Triangle,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Colour {
    Red,
    Green,
    Blue,
    Yellow,
}

pub const SHAPES: [Shape; 3] = [Shape::Disc, Shape::Square, Shape::Triangle];
pub const COLOURS: [Colour; 4] = [Colour::Red, Colour::Green, Colour::Blue, Colour::Yellow];

impl Shape {
    pub fn name(self) -> &'static str {
        match self {
            Shape::Disc => "disc",
            Shape::Square => "square",
            Shape::Triangle => "triangle",
        }
    }
}

impl Colour {
    pub fn name(self) -> &'static str {
        match self {
            Colour::Red => "red",
            Colour::Green => "green",
            Colour::Blue => "blue",
            Colour::Yellow => "yellow",
        }
    }

    pub fn rgb(self) -> [u8; 3] {
        match self {
            Colour::Red => [210, 45, 45],
            Colour::Green => [40, 160, 60],
            Colour::Blue => [45, 85, 205],
            Colour::Yellow => [225, 190, 35],
        }
    }
}

/// The detail dot's colour.
pub const DOT_RGB: [u8; 3] = [20, 20, 20];
/// The table, its faint grid lines (every 56 main px, so the wrist view shows motion) and the floor
/// beyond the table's edge.
pub const TABLE_RGB: [u8; 3] = [205, 190, 160];
pub const GRID_RGB: [u8; 3] = [190, 174, 142];
pub const FLOOR_RGB: [u8; 3] = [45, 45, 45];

/// How the instruction singles out the target from its twin (same colour and shape).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Relation {
    /// Only the target has a dot: "touch the dot on the red square".
    Marked,
    /// Both have a dot: "touch the dot on the left red square" (and right, upper, lower).
    Left,
    Right,
    Upper,
    Lower,
}

#[derive(Debug, Clone, PartialEq)]
pub struct Object {
    pub shape: Shape,
    pub colour: Colour,
    /// Centre (world units); the centroid for triangles.
    pub centre: [f64; 2],
    /// The detail dot's centre (world units), a main-camera pixel centre.
    pub dot: Option<[f64; 2]>,
}

impl Object {
    /// Whether world point `p` lies on the object (its dot included).
    pub fn contains(&self, p: [f64; 2]) -> bool {
        let (dx, dy) = (p[0] - self.centre[0], p[1] - self.centre[1]);
        let r = OBJECT_RADIUS_PX * PX;
        match self.shape {
            Shape::Disc => dx * dx + dy * dy <= r * r,
            Shape::Square => dx.abs() <= 0.85 * r && dy.abs() <= 0.85 * r,
            // Apex up (smaller y), centroid at the centre: base at y = ρ/2, slanted edges of slope √3.
            Shape::Triangle => {
                let rho = 1.15 * r;
                dy <= 0.5 * rho && 3f64.sqrt() * dx.abs() - dy <= rho
            }
        }
    }

    /// Whether `p` lies on the dot.
    pub fn on_dot(&self, p: [f64; 2]) -> bool {
        let h = 0.5 * DOT_SIZE_PX * PX;
        self.dot
            .is_some_and(|d| (p[0] - d[0]).abs() < h && (p[1] - d[1]).abs() < h)
    }

    /// Tight bounding box `[x0, y0, x1, y1]` in world units.
    pub fn bounds(&self) -> [f64; 4] {
        let [cx, cy] = self.centre;
        let r = OBJECT_RADIUS_PX * PX;
        match self.shape {
            Shape::Disc => [cx - r, cy - r, cx + r, cy + r],
            Shape::Square => {
                let h = 0.85 * r;
                [cx - h, cy - h, cx + h, cy + h]
            }
            Shape::Triangle => {
                let rho = 1.15 * r;
                let hw = 0.5 * 3f64.sqrt() * rho;
                [cx - hw, cy - rho, cx + hw, cy + 0.5 * rho]
            }
        }
    }
}

/// One seeded layout: everything both cameras and the success check read.
#[derive(Debug, Clone, PartialEq)]
pub struct Scene {
    pub objects: Vec<Object>,
    /// Index of the target in `objects`; its twin is `objects[twin]`.
    pub target: usize,
    pub twin: usize,
    pub relation: Relation,
    pub instruction: String,
}

impl Scene {
    /// The layout of `seed`: all randomness from one `StdRng`.
    pub fn generate(seed: u64) -> Self {
        let mut rng = StdRng::seed_from_u64(seed);
        let colour = COLOURS[rng.random_range(0..COLOURS.len())];
        let shape = SHAPES[rng.random_range(0..SHAPES.len())];
        let marked = rng.random_bool(0.5);
        let mut kinds: Vec<(Shape, Colour, bool)> =
            vec![(shape, colour, true), (shape, colour, !marked)];
        while kinds.len() < NUM_OBJECTS {
            let c = COLOURS[rng.random_range(0..COLOURS.len())];
            let s = SHAPES[rng.random_range(0..SHAPES.len())];
            if (s, c) != (shape, colour) {
                kinds.push((s, c, rng.random_bool(0.5)));
            }
        }
        let centres = loop {
            let c = place(&mut rng);
            // A relation needs the twins apart along its axis by at least one spacing.
            let (dx, dy) = (c[1][0] - c[0][0], c[1][1] - c[0][1]);
            if marked || dx.abs().max(dy.abs()) >= MIN_SPACING_PX * PX {
                break c;
            }
        };
        let objects: Vec<Object> = kinds
            .iter()
            .zip(&centres)
            .map(|(&(shape, colour, dotted), &centre)| {
                let mut o = Object {
                    shape,
                    colour,
                    centre,
                    dot: None,
                };
                if dotted {
                    o.dot = Some(dot_position(&o, &mut rng));
                }
                o
            })
            .collect();
        let relation = if marked {
            Relation::Marked
        } else {
            let (dx, dy) = (
                objects[0].centre[0] - objects[1].centre[0],
                objects[0].centre[1] - objects[1].centre[1],
            );
            match (dx.abs() >= dy.abs(), dx < 0.0, dy < 0.0) {
                (true, true, _) => Relation::Left,
                (true, false, _) => Relation::Right,
                (false, _, true) => Relation::Upper,
                (false, _, false) => Relation::Lower,
            }
        };
        let instruction = instruction(relation, colour, shape);
        Self {
            objects,
            target: 0,
            twin: 1,
            relation,
            instruction,
        }
    }

    pub fn target(&self) -> &Object {
        &self.objects[self.target]
    }

    /// The point to touch (world units): the target's dot.
    pub fn detail_point(&self) -> [f64; 2] {
        // Every generated target has a dot; the centre is the fallback of a hand-built scene.
        self.target().dot.unwrap_or(self.target().centre)
    }

    /// The ground-truth task-relevant box b^gt (app. "Training Data") in main-camera pixels: the
    /// target's tight bounding box, clipped to the image.
    pub fn task_box(&self) -> [f32; 4] {
        let b = self.target().bounds();
        let s = MAIN_SIZE as f64;
        [
            (b[0] * s).clamp(0.0, s) as f32,
            (b[1] * s).clamp(0.0, s) as f32,
            (b[2] * s).clamp(0.0, s) as f32,
            (b[3] * s).clamp(0.0, s) as f32,
        ]
    }

    /// The scene's colour at world point `p`, without the effector.
    pub fn shade(&self, p: [f64; 2]) -> [u8; 3] {
        if !(0.0..1.0).contains(&p[0]) || !(0.0..1.0).contains(&p[1]) {
            return FLOOR_RGB;
        }
        for o in &self.objects {
            if o.on_dot(p) {
                return DOT_RGB;
            }
            if o.contains(p) {
                return o.colour.rgb();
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

/// Centres in `[MARGIN, 1 − MARGIN]²`, pairwise at least `MIN_SPACING_PX` apart (rejection sampling).
fn place(rng: &mut StdRng) -> Vec<[f64; 2]> {
    let min = MIN_SPACING_PX * PX;
    'layout: loop {
        let mut c: Vec<[f64; 2]> = Vec::with_capacity(NUM_OBJECTS);
        for _ in 0..NUM_OBJECTS {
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

/// A dot `DOT_OFFSET_PX` from the centre in a random direction, snapped to a main-camera pixel
/// centre so it renders as exactly 3×3 pixels there, kept when all of it is on the object.
fn dot_position(o: &Object, rng: &mut StdRng) -> [f64; 2] {
    let snap = |v: f64| ((v * MAIN_SIZE as f64).floor() + 0.5) * PX;
    loop {
        let a = rng.random_range(0.0..std::f64::consts::TAU);
        let d = [
            snap(o.centre[0] + DOT_OFFSET_PX * PX * a.cos()),
            snap(o.centre[1] + DOT_OFFSET_PX * PX * a.sin()),
        ];
        let h = (0.5 * DOT_SIZE_PX + 1.0) * PX;
        let corners = [[-h, -h], [h, -h], [-h, h], [h, h]];
        if corners
            .iter()
            .all(|c| o.contains([d[0] + c[0], d[1] + c[1]]))
        {
            return d;
        }
    }
}

/// The instruction naming the target.
pub fn instruction(relation: Relation, colour: Colour, shape: Shape) -> String {
    let which = match relation {
        Relation::Marked => "",
        Relation::Left => "left ",
        Relation::Right => "right ",
        Relation::Upper => "upper ",
        Relation::Lower => "lower ",
    };
    format!(
        "touch the dot on the {which}{} {}",
        colour.name(),
        shape.name()
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn layouts_follow_the_fixed_task() {
        for seed in 0..300 {
            let s = Scene::generate(seed);
            assert_eq!(s.objects.len(), NUM_OBJECTS);
            let (t, w) = (s.target(), &s.objects[s.twin]);
            assert!(t.dot.is_some());
            assert_eq!((t.shape, t.colour), (w.shape, w.colour));
            assert_eq!(
                w.dot.is_some(),
                s.relation != Relation::Marked,
                "seed {seed}"
            );
            // Only the twins share the target's colour and shape.
            let same = s
                .objects
                .iter()
                .filter(|o| (o.shape, o.colour) == (t.shape, t.colour))
                .count();
            assert_eq!(same, 2, "seed {seed}");
            for (i, a) in s.objects.iter().enumerate() {
                for b in &s.objects[i + 1..] {
                    let d = (a.centre[0] - b.centre[0]).hypot(a.centre[1] - b.centre[1]);
                    assert!(d >= MIN_SPACING_PX * PX, "seed {seed}");
                }
            }
            let dist = |o: &Object| {
                let d = o.dot.unwrap();
                (d[0] - o.centre[0]).hypot(d[1] - o.centre[1]) / PX
            };
            // Snapping moves a dot by at most half a pixel diagonal.
            assert!((dist(t) - DOT_OFFSET_PX).abs() <= 0.71, "seed {seed}");
            assert!(dist(t) > SUCCESS_RADIUS_PX, "touching the centre must miss");
            let (dx, dy) = (t.centre[0] - w.centre[0], t.centre[1] - w.centre[1]);
            let ok = match s.relation {
                Relation::Marked => true,
                Relation::Left => dx < 0.0 && dx.abs() >= dy.abs(),
                Relation::Right => dx > 0.0 && dx.abs() >= dy.abs(),
                Relation::Upper => dy < 0.0 && dy.abs() > dx.abs(),
                Relation::Lower => dy > 0.0 && dy.abs() > dx.abs(),
            };
            assert!(ok, "seed {seed}: {:?}", s.relation);
            assert!(
                s.instruction.contains(t.colour.name()) && s.instruction.contains(t.shape.name())
            );
        }
    }

    #[test]
    fn shapes_and_bounds_agree() {
        for shape in SHAPES {
            let o = Object {
                shape,
                colour: Colour::Red,
                centre: [0.5, 0.5],
                dot: None,
            };
            let b = o.bounds();
            // Points just inside each extreme of the box are on the shape somewhere along that edge,
            // and nothing outside the box is.
            let mut hit = [false; 4];
            for i in 0..=400 {
                for j in 0..=400 {
                    let p = [
                        b[0] - 0.01 + (b[2] - b[0] + 0.02) * i as f64 / 400.0,
                        b[1] - 0.01 + (b[3] - b[1] + 0.02) * j as f64 / 400.0,
                    ];
                    if o.contains(p) {
                        assert!(p[0] >= b[0] - 1e-12 && p[0] <= b[2] + 1e-12, "{shape:?}");
                        assert!(p[1] >= b[1] - 1e-12 && p[1] <= b[3] + 1e-12, "{shape:?}");
                        hit[0] |= p[0] < b[0] + 0.3 * PX;
                        hit[1] |= p[1] < b[1] + 0.3 * PX;
                        hit[2] |= p[0] > b[2] - 0.3 * PX;
                        hit[3] |= p[1] > b[3] - 0.3 * PX;
                    }
                }
            }
            assert_eq!(hit, [true; 4], "{shape:?}: bounds not tight");
        }
    }

    #[test]
    fn instructions_read_as_written() {
        assert_eq!(
            instruction(Relation::Marked, Colour::Red, Shape::Square),
            "touch the dot on the red square"
        );
        assert_eq!(
            instruction(Relation::Upper, Colour::Blue, Shape::Triangle),
            "touch the dot on the upper blue triangle"
        );
    }
}

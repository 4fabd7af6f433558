//! The camera as a view of one [`Scene`]: an affine map pixel ↔ world, and point sampling of
//! `Scene::shade` at pixel centres (pure float math, no threads, so frames are bit-identical for a
//! seed). The one camera looks straight down at the whole table (448×448), as the single-view
//! real-world setting of the paper; there is no wrist view, so looking closer can only come from
//! a crop.

use atvla_types::RgbImage;

use crate::scene::{Scene, MAIN_SIZE, PX};

/// The effector as the cameras see it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Effector {
    /// Position (world units): x, y in the table plane, z the height above it.
    pub pos: [f64; 3],
    pub closed: bool,
}

/// A square camera whose pixel `(u, v)` (continuous, `(0, 0)` the top-left corner) sees world point
/// `origin + scale · (u, v)`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct View {
    pub origin: [f64; 2],
    /// World units per pixel.
    pub scale: f64,
    pub size: usize,
}

impl View {
    pub fn main() -> Self {
        Self {
            origin: [0.0, 0.0],
            scale: PX,
            size: MAIN_SIZE,
        }
    }

    pub fn to_world(&self, uv: [f64; 2]) -> [f64; 2] {
        [
            self.origin[0] + self.scale * uv[0],
            self.origin[1] + self.scale * uv[1],
        ]
    }

    /// Projects a world point on the table into continuous pixel coordinates.
    pub fn project(&self, p: [f64; 2]) -> [f64; 2] {
        [
            (p[0] - self.origin[0]) / self.scale,
            (p[1] - self.origin[1]) / self.scale,
        ]
    }

    fn render(&self, scene: &Scene, overlay: impl Fn([f64; 2], [u8; 3]) -> [u8; 3]) -> RgbImage {
        let n = self.size;
        let mut data = Vec::with_capacity(n * n * 3);
        for v in 0..n {
            for u in 0..n {
                let uv = [u as f64 + 0.5, v as f64 + 0.5];
                let c = overlay(uv, scene.shade(self.to_world(uv)));
                data.extend_from_slice(&c);
            }
        }
        RgbImage {
            height: n,
            width: n,
            data,
        }
    }
}

/// Crosshair colours: open and closed gripper.
pub const CROSSHAIR_OPEN_RGB: [u8; 3] = [245, 245, 245];
pub const CROSSHAIR_CLOSED_RGB: [u8; 3] = [230, 30, 200];

/// The overhead frame: the scene, the effector's shadow (radius grows with height: the only depth
/// cue of this camera) and a crosshair whose centre is left open so it never hides what is under it.
pub fn render_main(scene: &Scene, e: &Effector) -> RgbImage {
    let view = View::main();
    let centre = view.project([e.pos[0], e.pos[1]]);
    let shadow = 3.0 + 12.0 * e.pos[2].max(0.0);
    let cross = if e.closed {
        CROSSHAIR_CLOSED_RGB
    } else {
        CROSSHAIR_OPEN_RGB
    };
    view.render(scene, |uv, c| {
        let (dx, dy) = (uv[0] - centre[0], uv[1] - centre[1]);
        let arm =
            |along: f64, across: f64| across.abs() < 0.5 && (3.0..=8.0).contains(&along.abs());
        if arm(dx, dy) || arm(dy, dx) {
            cross
        } else if dx * dx + dy * dy <= shadow * shadow {
            c.map(|v| (v as u16 * 7 / 10) as u8)
        } else {
            c
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scene::{BUTTON_RGB, BUTTON_SIZE_PX};

    /// Centroid (continuous pixel coordinates) of the pixels of colour `rgb` within `r` px of `near`.
    fn centroid(img: &RgbImage, rgb: [u8; 3], near: [f64; 2], r: f64) -> ([f64; 2], usize) {
        let (mut sx, mut sy, mut n) = (0.0, 0.0, 0usize);
        for v in 0..img.height {
            for u in 0..img.width {
                let (x, y) = (u as f64 + 0.5, v as f64 + 0.5);
                let i = (v * img.width + u) * 3;
                if (x - near[0]).hypot(y - near[1]) <= r && img.data[i..i + 3] == rgb {
                    sx += x;
                    sy += y;
                    n += 1;
                }
            }
        }
        ([sx / n as f64, sy / n as f64], n)
    }

    #[test]
    fn the_frame_shows_the_button_where_the_scene_puts_it() {
        for seed in 0..6 {
            let scene = Scene::generate(seed);
            let d = scene.detail_point();
            // The effector far away: the button is whole, 6 × 6 at its projection.
            let e = Effector {
                pos: [0.02, 0.02, 0.5],
                closed: false,
            };
            let img = render_main(&scene, &e);
            let p = View::main().project(d);
            let (c, n) = centroid(&img, BUTTON_RGB, p, BUTTON_SIZE_PX);
            assert_eq!(n, (BUTTON_SIZE_PX * BUTTON_SIZE_PX) as usize, "seed {seed}");
            assert!((c[0] - p[0]).abs() < 1e-9 && (c[1] - p[1]).abs() < 1e-9);
        }
    }

    #[test]
    fn main_view_is_the_table_in_pixels() {
        let v = View::main();
        assert_eq!(v.project([0.25, 0.75]), [112.0, 336.0]);
        assert_eq!(v.to_world([112.0, 336.0]), [0.25, 0.75]);
    }
}

//! Both cameras as views of one [`Scene`]: an affine map pixel ↔ world, and point sampling of
//! `Scene::shade` at pixel centres (pure float math, no threads, so frames are bit-identical for a
//! seed). The main camera looks straight down at the whole table (448×448); the wrist camera
//! (128×128) is centred on the effector and sees less of the table the lower it is.

use atvla_dataset::ImageU8;

use crate::scene::{Scene, MAIN_SIZE, PX};

/// Side of the wrist image, in pixels.
pub const WRIST_SIZE: usize = 128;
/// Wrist view half-width (world units) at height z: `WRIST_HALF_BASE + WRIST_HALF_PER_Z · z`, so it
/// magnifies ~2.7× over the main camera at contact height and shows half a table at z = 1.
pub const WRIST_HALF_BASE: f64 = 0.04;
pub const WRIST_HALF_PER_Z: f64 = 0.3;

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

    pub fn wrist(e: &Effector) -> Self {
        let half = WRIST_HALF_BASE + WRIST_HALF_PER_Z * e.pos[2].max(0.0);
        Self {
            origin: [e.pos[0] - half, e.pos[1] - half],
            scale: 2.0 * half / WRIST_SIZE as f64,
            size: WRIST_SIZE,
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

    fn render(&self, scene: &Scene, overlay: impl Fn([f64; 2], [u8; 3]) -> [u8; 3]) -> ImageU8 {
        let n = self.size;
        let mut data = Vec::with_capacity(n * n * 3);
        for v in 0..n {
            for u in 0..n {
                let uv = [u as f64 + 0.5, v as f64 + 0.5];
                let c = overlay(uv, scene.shade(self.to_world(uv)));
                data.extend_from_slice(&c);
            }
        }
        ImageU8 {
            height: n,
            width: n,
            channels: 3,
            data,
        }
    }
}

/// Crosshair colours: open and closed gripper.
pub const CROSSHAIR_OPEN_RGB: [u8; 3] = [245, 245, 245];
pub const CROSSHAIR_CLOSED_RGB: [u8; 3] = [230, 30, 200];
pub const FINGER_RGB: [u8; 3] = [110, 110, 120];

/// The overhead frame: the scene, the effector's shadow (radius grows with height: the only depth
/// cue of this camera) and a crosshair whose centre is left open so it never hides the dot.
pub fn render_main(scene: &Scene, e: &Effector) -> ImageU8 {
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

/// The wrist frame: the scene around the effector, with the two fingers at the left and right
/// edges (wider when closed).
pub fn render_wrist(scene: &Scene, e: &Effector) -> ImageU8 {
    let view = View::wrist(e);
    let finger = if e.closed { 20.0 } else { 6.0 };
    let n = WRIST_SIZE as f64;
    view.render(scene, |uv, c| {
        let rows = (0.375 * n..0.625 * n).contains(&uv[1]);
        if rows && (uv[0] < finger || uv[0] > n - finger) {
            FINGER_RGB
        } else {
            c
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scene::DOT_RGB;

    /// Centroid (continuous pixel coordinates) of the pixels of colour `rgb` within `r` px of `near`.
    fn centroid(img: &ImageU8, rgb: [u8; 3], near: [f64; 2], r: f64) -> ([f64; 2], usize) {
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
    fn both_views_agree_on_where_the_detail_is() {
        for seed in 0..6 {
            let scene = Scene::generate(seed);
            let d = scene.detail_point();
            // Hover beside the dot, low and high: the wrist view zooms but still sees it.
            for z in [0.05, 0.3] {
                let e = Effector {
                    pos: [d[0] + 0.02, d[1] - 0.015, z],
                    closed: false,
                };
                let main = render_main(&scene, &e);
                let wrist = render_wrist(&scene, &e);
                let (pm, pw) = (View::main().project(d), View::wrist(&e).project(d));
                let (cm, nm) = centroid(&main, DOT_RGB, pm, 4.0);
                assert_eq!(nm, 9, "seed {seed}: the dot is 3×3 at 448");
                assert!((cm[0] - pm[0]).abs() < 1e-9 && (cm[1] - pm[1]).abs() < 1e-9);
                let vw = View::wrist(&e);
                let side = 3.0 * PX / vw.scale;
                let (cw, nw) = centroid(&wrist, DOT_RGB, pw, side);
                assert!(
                    nw >= 4,
                    "seed {seed} z {z}: {nw} dot pixels in the wrist view"
                );
                // Point sampling puts the centroid within half a wrist pixel of the projection.
                assert!(
                    (cw[0] - pw[0]).abs() <= 0.5 && (cw[1] - pw[1]).abs() <= 0.5,
                    "seed {seed} z {z}: {cw:?} vs {pw:?}"
                );
                // The wrist camera is centred on the effector.
                let c = vw.project([e.pos[0], e.pos[1]]);
                assert!((c[0] - 64.0).abs() < 1e-9 && (c[1] - 64.0).abs() < 1e-9);
            }
        }
    }

    #[test]
    fn main_view_is_the_table_in_pixels() {
        let v = View::main();
        assert_eq!(v.project([0.25, 0.75]), [112.0, 336.0]);
        assert_eq!(v.to_world([112.0, 336.0]), [0.25, 0.75]);
        let e = Effector {
            pos: [0.5, 0.5, 1.0],
            closed: false,
        };
        let w = View::wrist(&e);
        let half = WRIST_HALF_BASE + WRIST_HALF_PER_Z;
        assert!((w.to_world([0.0, 0.0])[0] - (0.5 - half)).abs() < 1e-12);
        assert!((w.to_world([128.0, 128.0])[1] - (0.5 + half)).abs() < 1e-12);
    }
}

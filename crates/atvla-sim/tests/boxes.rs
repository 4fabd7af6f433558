//! The boxes of every frame against the rendered pixels: the pixels that change when the red
//! plate is taken out of the scene all lie inside its tight box and reach each of its edges to
//! within a pixel, and b^gt is the smallest window's square centred on that box.

use atvla_sim::render::render_main;
use atvla_sim::scene::{BUTTON_RGB, MAIN_SIZE, RED_RGB, TASK_BOX_SIDE_PX};
use atvla_sim::{Env, ExpertConfig};

fn shadowed(rgb: [u8; 3]) -> [u8; 3] {
    rgb.map(|v| (v as u16 * 7 / 10) as u8)
}

#[test]
fn the_boxes_are_the_rendered_plate() {
    for seed in 0..8u64 {
        let env = Env::new(seed);
        let scene = env.scene().clone();
        let mut without = scene.clone();
        without.plates.remove(scene.target);
        let mut env = env;
        let mut frames = vec![(env.observe(), *env.effector())];
        // Expert frames: far from the plate at first, over it (shadow and crosshair) at the end.
        let mut expert = atvla_sim::Expert::new(seed, ExpertConfig::default());
        loop {
            let a = expert.act(env.scene(), env.effector());
            let r = env.step(a).unwrap();
            frames.push((r.obs, *env.effector()));
            if r.done {
                break;
            }
        }
        for (t, (obs, eff)) in frames.iter().enumerate() {
            let other = render_main(&without, eff);
            let [x0, y0, x1, y1] = obs.tight_box.to_array();
            let (mut lo, mut hi) = ([f64::MAX; 2], [f64::MIN; 2]);
            let (mut plate_px, mut button_px) = (0, 0);
            for v in 0..MAIN_SIZE {
                for u in 0..MAIN_SIZE {
                    let i = (v * MAIN_SIZE + u) * 3;
                    let px = &obs.image.data[i..i + 3];
                    if px == &other.data[i..i + 3] {
                        continue;
                    }
                    let (cu, cv) = (u as f64 + 0.5, v as f64 + 0.5);
                    assert!(
                        (x0..=x1).contains(&cu) && (y0..=y1).contains(&cv),
                        "seed {seed} frame {t}: plate pixel ({u}, {v}) outside {:?}",
                        obs.tight_box
                    );
                    lo = [lo[0].min(u as f64), lo[1].min(v as f64)];
                    hi = [hi[0].max(u as f64 + 1.0), hi[1].max(v as f64 + 1.0)];
                    // Exactly the scene's colour, or darkened under the effector's shadow.
                    let is = |rgb: [u8; 3]| px == rgb || px == shadowed(rgb);
                    plate_px += is(RED_RGB) as usize;
                    button_px += is(BUTTON_RGB) as usize;
                }
            }
            for (a, b) in [(lo[0], x0), (lo[1], y0), (hi[0], x1), (hi[1], y1)] {
                assert!(
                    (a - b).abs() <= 1.0,
                    "seed {seed} frame {t}: box {:?} vs pixels {lo:?}..{hi:?}",
                    obs.tight_box
                );
            }
            assert!(
                plate_px > 6000,
                "seed {seed} frame {t}: {plate_px} plate pixels"
            );
            // The button is 6×6 unless the crosshair covers part of it.
            assert!(
                (24..=36).contains(&button_px),
                "seed {seed} frame {t}: {button_px} button pixels"
            );
            // b^gt: the smallest window's square on the same centre.
            let g = obs.task_box;
            let side = TASK_BOX_SIDE_PX;
            assert!((g.width() - side).abs() < 1e-3 && (g.height() - side).abs() < 1e-3);
            let c = |b: atvla_types::PixelBox| [(b.x1 + b.x2) / 2.0, (b.y1 + b.y2) / 2.0];
            let (cg, ct) = (c(g), c(obs.tight_box));
            assert!((cg[0] - ct[0]).abs() < 1e-3 && (cg[1] - ct[1]).abs() < 1e-3);
        }
    }
}

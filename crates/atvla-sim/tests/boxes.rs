//! The ground-truth box of every frame against the rendered pixels of the target: the pixels that
//! change when the target is taken out of the scene all lie inside the box, and reach each of its
//! edges to within a pixel.

use atvla_sim::render::render_main;
use atvla_sim::scene::{DOT_RGB, MAIN_SIZE};
use atvla_sim::{Env, ExpertConfig};

fn shadowed(rgb: [u8; 3]) -> [u8; 3] {
    rgb.map(|v| (v as u16 * 7 / 10) as u8)
}

#[test]
fn the_box_is_the_rendered_target() {
    for seed in 0..8u64 {
        let env = Env::new(seed);
        let scene = env.scene().clone();
        let mut without = scene.clone();
        without.objects.remove(scene.target);
        let target_rgb = scene.target().colour.rgb();
        let mut env = env;
        let mut frames = vec![(env.observe(), *env.effector())];
        // Expert frames: far from the target at first, over it (shadow and crosshair) at the end.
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
            let [x0, y0, x1, y1] = obs.task_box.map(|v| v as f64);
            let (mut lo, mut hi) = ([f64::MAX; 2], [f64::MIN; 2]);
            let (mut target_px, mut dot_px) = (0, 0);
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
                        "seed {seed} frame {t}: target pixel ({u}, {v}) outside {:?}",
                        obs.task_box
                    );
                    lo = [lo[0].min(u as f64), lo[1].min(v as f64)];
                    hi = [hi[0].max(u as f64 + 1.0), hi[1].max(v as f64 + 1.0)];
                    // Exactly the scene's colour, or darkened under the effector's shadow.
                    let is = |rgb: [u8; 3]| px == rgb || px == shadowed(rgb);
                    target_px += is(target_rgb) as usize;
                    dot_px += is(DOT_RGB) as usize;
                }
            }
            for (a, b) in [(lo[0], x0), (lo[1], y0), (hi[0], x1), (hi[1], y1)] {
                assert!(
                    (a - b).abs() <= 1.0,
                    "seed {seed} frame {t}: box {:?} vs pixels {lo:?}..{hi:?}",
                    obs.task_box
                );
            }
            assert!(
                target_px > 600,
                "seed {seed} frame {t}: {target_px} target pixels"
            );
            // The dot is 3×3 unless the crosshair covers part of it.
            assert!(
                (6..=9).contains(&dot_px),
                "seed {seed} frame {t}: {dot_px} dot pixels"
            );
        }
    }
}

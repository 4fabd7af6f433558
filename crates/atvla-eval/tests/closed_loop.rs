//! The policy in the tabletop's closed loop (a tiny random AtVLA, the `tabletop` embodiment, the
//! gate always firing): calls replan every h steps, every call fires and either refines or names
//! its invalid rollout, episodes are reproducible and independent of their order, and the
//! filmstrip decodes.

use atvla::data::tokenizer::{PromptStyle, PromptTokenizer};
use atvla::model::Pi0Model;
use atvla::policy::atvla::{AtvlaPolicy, PolicyConfig};
use atvla::policy::gate::Gate;
use atvla::Pi0Config;
use atvla_embodiment::{Embodiment, NormStats, Stats};
use atvla_eval::{evaluate, CropSource, Episode, LoopConfig, PolicyController};
use candle_core::{DType, Device};

/// Zero-mean, unit-std statistics of `n` dims (the raw values are the model's).
fn unit(n: usize) -> Stats {
    Stats {
        mean: vec![0.0; n],
        std: vec![1.0; n],
        q01: None,
        q99: None,
    }
}

fn controller() -> PolicyController {
    let cfg = Pi0Config::preset("tiny-atvla").unwrap();
    let (model, _) = Pi0Model::random(&cfg, 3, DType::F32, &Device::Cpu).unwrap();
    let tok = PromptTokenizer::from_file(
        &std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR"))
            .join("../atvla/tests/fixtures/tokenizer/tokenizer.json"),
        cfg.max_token_len,
        PromptStyle::OpenPi,
    )
    .unwrap();
    let embodiment = Embodiment::preset("tabletop")
        .unwrap()
        .with_norm_stats(NormStats {
            state: Some(unit(4)),
            actions: Some(unit(4)),
        })
        .unwrap();
    let h = embodiment.atvla().executed_horizon;
    let policy = AtvlaPolicy::new(
        model,
        Some(tok),
        PolicyConfig {
            gate: Gate::Always,
            horizon_executed: h,
            ..PolicyConfig::default()
        },
    )
    .unwrap();
    PolicyController::new(policy, embodiment, CropSource::Policy, None)
}

/// What an episode decided, timings left out (they differ run to run).
fn key(e: &Episode) -> String {
    let calls: Vec<_> = e
        .calls
        .iter()
        .map(|c| (c.refined, c.invalid, c.crop_box))
        .collect();
    format!("{} {} {} {calls:?}", e.seed, e.success, e.steps)
}

#[test]
fn the_policy_drives_the_tabletop_through_the_serving_path() {
    let mut ctrl = controller();
    let h = ctrl.embodiment.atvla().executed_horizon;
    let cfg = LoopConfig {
        replan: h,
        keep_frames: true,
        start: atvla_sim::Start::Anywhere,
    };
    let (eps, s) = evaluate(&[11, 12], &cfg, &mut ctrl, &mut |_| {}).unwrap();
    for e in &eps {
        assert_eq!(e.calls.len(), e.steps.div_ceil(h), "seed {}", e.seed);
        assert_eq!(e.frames.len(), e.calls.len());
        assert!(e
            .calls
            .iter()
            .all(|c| c.fired && (c.refined != c.invalid) && c.uncertainty.is_some()));
    }
    assert_eq!(s.trigger_rate, 1.0);
    assert_eq!(s.calls, eps.iter().map(|e| e.calls.len()).sum::<usize>());
    assert!(s.secs_per_step > 0.0);

    // Reproducible, and each episode independent of the ones before it.
    let (again, _) = evaluate(&[12, 11], &cfg, &mut ctrl, &mut |_| {}).unwrap();
    assert_eq!(key(&eps[0]), key(&again[1]));
    assert_eq!(key(&eps[1]), key(&again[0]));

    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("seed11.png");
    atvla_eval::filmstrip::write(&eps[0], &p, 6, 4).unwrap();
    let bytes = std::fs::read(&p).unwrap();
    assert_eq!(&bytes[1..4], b"PNG");
}

/// Mode `external-crop` with the oracle box: every call refines at the frame's ground-truth task
/// box padded as in training, which the diagnostics report back as fractions of the 448² frame.
#[test]
fn the_oracle_box_is_the_crop_of_every_call() {
    let mut ctrl = controller();
    ctrl.policy.cfg.mode = atvla::policy::atvla::Mode::ExternalCrop;
    ctrl.crop = CropSource::Oracle;
    let cfg = LoopConfig {
        replan: ctrl.embodiment.atvla().executed_horizon,
        keep_frames: false,
        start: atvla_sim::Start::Anywhere,
    };
    let seed = 21;
    let (eps, s) = evaluate(&[seed], &cfg, &mut ctrl, &mut |_| {}).unwrap();
    assert_eq!(s.refine_rate, 1.0);
    let task_box = atvla_sim::scene::Scene::generate(seed).task_box();
    let main = atvla_sim::scene::MAIN_SIZE;
    let padded = task_box.pad_clip(main, main);
    assert!(padded.width() > task_box.width(), "the box is padded");
    let want = padded.normalized(main, main);
    let got = eps[0].calls[0]
        .crop_box
        .expect("the first call cropped the main camera");
    for (g, w) in got.iter().zip(want) {
        assert!((g - w).abs() < 1e-6, "{got:?} vs {want:?}");
    }
    assert!(eps[0].final_distance_px.is_finite() && eps[0].final_distance_px >= 0.0);
    assert_eq!(s.median_final_distance_px, eps[0].final_distance_px);
}

/// The misplaced-crop control: the gate fires as it would, but the crop is the oracle window
/// moved onto the grey plate farthest from the red one, so it holds the button less often than
/// the oracle's (which always does); the random gate fires at its rate whatever U_t is,
/// reproducibly per episode.
#[test]
fn the_controls_move_the_crop_and_randomise_the_gate() {
    use atvla_eval::closed_loop::{box_contains, farthest_distractor};
    let mut ctrl = controller();
    ctrl.crop = CropSource::Distractor;
    let cfg = LoopConfig {
        replan: ctrl.embodiment.atvla().executed_horizon,
        keep_frames: false,
        start: atvla_sim::Start::Anywhere,
    };
    let seeds: Vec<u64> = (31..39).collect();
    let (eps, s) = evaluate(&seeds, &cfg, &mut ctrl, &mut |_| {}).unwrap();
    assert_eq!(s.refine_rate, 1.0);
    let mut hits = 0;
    for e in &eps {
        let scene = atvla_sim::scene::Scene::generate(e.seed);
        let grey = farthest_distractor(&scene).unwrap();
        assert_ne!(grey, scene.target);
        let c = scene.plates[grey].centre;
        for call in &e.calls {
            let b = call.crop_box.expect("every call cropped");
            assert!(box_contains(b, c), "{b:?}");
            assert_eq!(call.crop_hit, Some(box_contains(b, scene.detail_point())));
            hits += usize::from(call.crop_hit == Some(true));
        }
    }
    assert!(
        s.crop_hit_rate.unwrap() < 0.5,
        "{:?} ({hits} hits)",
        s.crop_hit_rate
    );
    // The oracle crop always holds the button.
    ctrl.crop = CropSource::Oracle;
    let (_, s) = evaluate(&seeds, &cfg, &mut ctrl, &mut |_| {}).unwrap();
    assert_eq!(s.crop_hit_rate, Some(1.0));
    // The button crop is the same window centred on the button (clipped where the padded
    // window leaves the image: a button up to 28 px outward of a plate at the margin).
    ctrl.crop = CropSource::Button;
    let (eps, s) = evaluate(&seeds, &cfg, &mut ctrl, &mut |_| {}).unwrap();
    assert_eq!(s.crop_hit_rate, Some(1.0));
    let mut centred = 0;
    for e in &eps {
        let d = atvla_sim::scene::Scene::generate(e.seed).detail_point();
        for call in &e.calls {
            let b = call.crop_box.expect("every call cropped");
            if b.iter().any(|&v| v <= 0.0 || v >= 1.0) {
                continue;
            }
            let c = [0.5 * (b[0] + b[2]), 0.5 * (b[1] + b[3])].map(f64::from);
            assert!(
                (c[0] - d[0]).abs() < 1e-5 && (c[1] - d[1]).abs() < 1e-5,
                "{b:?} {d:?}"
            );
            centred += 1;
        }
    }
    assert!(centred > 0, "no button crop inside the image");

    ctrl.crop = CropSource::Policy;
    ctrl.random_gate = Some(0.5);
    let seeds: Vec<u64> = (40..48).collect();
    let (a, s) = evaluate(&seeds, &cfg, &mut ctrl, &mut |_| {}).unwrap();
    assert!(
        (0.2..0.8).contains(&s.trigger_rate),
        "trigger rate {}",
        s.trigger_rate
    );
    let (b, _) = evaluate(&seeds, &cfg, &mut ctrl, &mut |_| {}).unwrap();
    for (x, y) in a.iter().zip(&b) {
        assert_eq!(key(x), key(y));
    }
    ctrl.random_gate = Some(0.0);
    let (_, s) = evaluate(&seeds[..3], &cfg, &mut ctrl, &mut |_| {}).unwrap();
    assert_eq!(s.trigger_rate, 0.0);
}

/// The privileged-state control: its 6-dim state needs an embodiment of 6 state dims (the
/// task's 4-dim one is refused with the length named), and with one an episode runs.
#[test]
fn the_privileged_state_needs_an_embodiment_that_reads_it() {
    let cfg = LoopConfig {
        replan: 5,
        keep_frames: false,
        start: atvla_sim::Start::OverTarget,
    };
    let mut ctrl = controller();
    ctrl.privileged_state = true;
    let e = evaluate(&[100_000], &cfg, &mut ctrl, &mut |_| {})
        .unwrap_err()
        .to_string();
    assert!(e.contains("expected 4 state values, got 6"), "{e}");

    let mut spec = ctrl.embodiment.spec().clone();
    spec.state.dim = 6;
    spec.norm_stats = None;
    ctrl.embodiment = Embodiment::from_spec(spec)
        .unwrap()
        .with_norm_stats(NormStats {
            state: Some(unit(6)),
            actions: Some(unit(4)),
        })
        .unwrap();
    let (eps, _) = evaluate(&[100_000], &cfg, &mut ctrl, &mut |_| {}).unwrap();
    assert_eq!(eps.len(), 1);
    assert!(!eps[0].calls.is_empty());
}

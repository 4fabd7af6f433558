//! Recorded demonstrations open as a LeRobot dataset with a valid box sidecar, and replaying an
//! episode's recorded actions reproduces its frames bit for bit.

use atvla_dataset::boxes::Boxes;
use atvla_dataset::keymap::KeyMap;
use atvla_dataset::{LeRobotDataset, SampleSpec};
use atvla_embodiment::{Embodiment, KeyPath};
use atvla_sim::env::{button_offset, ACTION_DIM, PRIVILEGED_STATE_NAMES, STATE_DIM};
use atvla_sim::expert::rollout;
use atvla_sim::record::{
    record_demos, BoxOn, RecordConfig, ACTION_KEY, BOXES_FILE, MAIN_CAMERA, SEEDS_FILE, STATE_KEY,
};
use atvla_sim::scene::{BUTTON_SPREAD_PX, MAIN_SIZE};
use atvla_sim::{Env, ExpertConfig, Scene, SimError, Start};

#[test]
fn demonstrations_round_trip_through_lerobot() {
    // A noisier expert than the recorded one, so that some seed fails and is left out.
    let cfg = RecordConfig {
        expert: ExpertConfig {
            noise_std: 0.25,
            ..ExpertConfig::default()
        },
        ..RecordConfig::default()
    };
    let ok = |s: &u64| rollout(*s, &cfg.expert).unwrap().0;
    let failing = (0..400)
        .find(|s| !ok(s))
        .expect("the noisy expert misses some seed");
    let good: Vec<u64> = (1000..1400).filter(ok).take(2).collect();
    let seeds = [failing, good[0], good[1]];
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("tabletop");
    let sum = record_demos(&root, &seeds, &cfg).unwrap();
    assert_eq!(sum.failed_seeds, vec![failing]);
    assert_eq!(sum.episode_seeds, good);

    let ds = LeRobotDataset::open(&root).unwrap();
    assert_eq!(ds.len(), sum.frames);
    assert_eq!(ds.episodes.len(), 2);
    assert_eq!(ds.fps(), 10.0);
    assert_eq!(
        KeyMap::detect(&ds.info).unwrap(),
        KeyMap::lerobot_single_camera()
    );
    assert!(!ds
        .info
        .features
        .contains_key("observation.images.wrist_image"));
    let boxes = Boxes::read(&root.join(BOXES_FILE), &ds).unwrap();
    assert_eq!(boxes.boxes.len(), sum.frames);
    let seeds_json: Vec<u64> =
        serde_json::from_str(&std::fs::read_to_string(root.join(SEEDS_FILE)).unwrap()).unwrap();
    assert_eq!(seeds_json, sum.episode_seeds);

    let spec = SampleSpec::default();
    for (ep, &seed) in sum.episode_seeds.iter().enumerate() {
        let e = ds.episode(ep as i64).unwrap();
        let mut env = Env::new(seed);
        let mut obs = env.observe();
        let rows: Vec<usize> = (0..ds.len())
            .filter(|&i| ds.episode_index[i] == ep as i64)
            .collect();
        assert_eq!(rows.len(), e.length);
        for (t, &i) in rows.iter().enumerate() {
            let s = ds.get(i, &spec).unwrap();
            assert_eq!(s.task, env.instruction());
            assert_eq!(s.frame_index, t as i64);
            assert_eq!(
                s.images[MAIN_CAMERA][0], obs.image,
                "episode {ep} frame {t}"
            );
            assert_eq!(s.values[STATE_KEY].data, obs.state.to_vec());
            assert_eq!(
                boxes.get(ep as i64, t as i64, MAIN_CAMERA),
                Some(obs.task_box)
            );
            // The decisive detail: the red plate's button, inside b^gt.
            let d = boxes.get_detail(ep as i64, t as i64, MAIN_CAMERA).unwrap();
            assert_eq!(d, env.scene().detail_box());
            assert_eq!(d.intersect(&obs.task_box), d);
            let a = &s.values[ACTION_KEY].data;
            let r = env.step([a[0], a[1], a[2], a[3]]).unwrap();
            // The last recorded action is the expert's successful touch.
            assert_eq!(r.done, t + 1 == rows.len(), "episode {ep} frame {t}");
            assert_eq!(r.success, r.done);
            obs = r.obs;
        }
    }
}

/// The privileged-state control's recording: the same episodes, with the scene's button offset
/// appended to every frame's state (constant over the episode, named in `info.json`).
#[test]
fn privileged_state_appends_the_button_offset() {
    let seeds = [3, 4];
    let dir = tempfile::tempdir().unwrap();
    let record = |name: &str, privileged_state: bool| {
        let cfg = RecordConfig {
            start: Start::OverTarget,
            privileged_state,
            ..RecordConfig::default()
        };
        let root = dir.path().join(name);
        record_demos(&root, &seeds, &cfg).unwrap();
        LeRobotDataset::open(&root).unwrap()
    };
    let (plain, privileged) = (record("plain", false), record("privileged", true));
    assert_eq!(plain.len(), privileged.len());
    let f = &privileged.info.features[STATE_KEY];
    assert_eq!(f.shape, vec![STATE_DIM + 2]);
    assert_eq!(
        f.names,
        serde_json::json!(["x", "y", "z", "gripper"]
            .into_iter()
            .chain(PRIVILEGED_STATE_NAMES)
            .collect::<Vec<_>>())
    );
    let spec = SampleSpec::default();
    for i in 0..plain.len() {
        let (a, b) = (
            plain.get(i, &spec).unwrap(),
            privileged.get(i, &spec).unwrap(),
        );
        let seed = seeds[a.episode_index as usize];
        let want = button_offset(&Scene::generate(seed));
        let (sa, sb) = (&a.values[STATE_KEY].data, &b.values[STATE_KEY].data);
        assert_eq!(sb.len(), STATE_DIM + 2);
        assert_eq!(
            sb[..STATE_DIM],
            sa[..],
            "row {i}: the effector's state is unchanged"
        );
        assert_eq!(sb[STATE_DIM..], want, "row {i}");
        assert_eq!(a.values[ACTION_KEY].data, b.values[ACTION_KEY].data);
        assert_eq!(a.images[MAIN_CAMERA][0], b.images[MAIN_CAMERA][0]);
    }
    // The button-centred sidecar: the same window on the button, the tight box the plate's.
    let cfg = RecordConfig {
        start: Start::OverTarget,
        box_on: BoxOn::Button,
        ..RecordConfig::default()
    };
    let root = dir.path().join("button-box");
    record_demos(&root, &seeds, &cfg).unwrap();
    let ds = LeRobotDataset::open(&root).unwrap();
    let boxes = Boxes::read(&root.join(BOXES_FILE), &ds).unwrap();
    let plain_boxes = Boxes::read(&dir.path().join("plain").join(BOXES_FILE), &plain).unwrap();
    for (ep, &seed) in seeds.iter().enumerate() {
        let scene = Scene::generate(seed);
        let b = boxes.get(ep as i64, 0, MAIN_CAMERA).unwrap();
        assert_eq!(b, scene.button_box());
        assert_eq!(
            plain_boxes.get(ep as i64, 0, MAIN_CAMERA),
            Some(scene.task_box())
        );
        let c = [0.5 * (b.x1 + b.x2), 0.5 * (b.y1 + b.y2)];
        let d = scene.detail_point().map(|v| v * MAIN_SIZE as f64);
        assert!(
            (c[0] - d[0]).abs() < 1e-3 && (c[1] - d[1]).abs() < 1e-3,
            "{b} {d:?}"
        );
    }
    assert_eq!("button".parse::<BoxOn>(), Ok(BoxOn::Button));
    assert!("centre".parse::<BoxOn>().is_err());

    // The offset is the button's: within its spread of the red plate's centre, not zero.
    let o = button_offset(&Scene::generate(seeds[0]));
    let r = f64::from(o[0]).hypot(f64::from(o[1])) * MAIN_SIZE as f64;
    assert!(r > 0.0 && r <= BUTTON_SPREAD_PX + 1e-9, "{r}");
}

#[test]
fn bad_requests_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let e = record_demos(&dir.path().join("x"), &[], &RecordConfig::default()).unwrap_err();
    assert!(matches!(e, SimError::NoSeeds), "{e}");
    std::fs::write(dir.path().join("f"), "x").unwrap();
    let e = record_demos(dir.path(), &[0], &RecordConfig::default())
        .unwrap_err()
        .to_string();
    assert!(e.contains("not empty"), "{e}");
}

/// The `tabletop` embodiment reads exactly what the `lerobot-single-camera` key map makes of our
/// features: one camera, no wrist view.
#[test]
fn the_tabletop_embodiment_fits_the_recorded_keys() {
    let e = Embodiment::preset("tabletop").unwrap();
    let spec = e.spec();
    let map = KeyMap::lerobot_single_camera();
    let mapped = |k: &str| KeyPath::key(&map.keys[k]);
    assert_eq!(spec.cameras.len(), 1);
    assert_eq!(spec.cameras[0].key, mapped(MAIN_CAMERA));
    assert_eq!(spec.cameras[0].slot, 0);
    assert_eq!(spec.state.keys, vec![mapped(STATE_KEY)]);
    assert_eq!(spec.state.dim, STATE_DIM);
    assert_eq!(spec.action_dim, ACTION_DIM);
    assert_eq!(map.action, ACTION_KEY);
}

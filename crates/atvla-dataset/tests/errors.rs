//! Bad input is named at `open` (or at the sample that needs it), never half-read: each case
//! copies a lerobot-written fixture and breaks one thing.

use std::path::{Path, PathBuf};

use atvla_dataset::{DatasetError, LeRobotDataset, SampleSpec};

fn fixture(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures")
        .join(name)
}

fn copy_dir(src: &Path, dst: &Path) {
    std::fs::create_dir_all(dst).unwrap();
    for e in std::fs::read_dir(src).unwrap() {
        let p = e.unwrap().path();
        let to = dst.join(p.file_name().unwrap());
        if p.is_dir() {
            copy_dir(&p, &to);
        } else {
            std::fs::copy(&p, &to).unwrap();
        }
    }
}

fn broken(name: &str, f: impl FnOnce(&Path)) -> (tempfile::TempDir, PathBuf) {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join(name);
    copy_dir(&fixture(name), &root);
    f(&root);
    (dir, root)
}

fn edit_info(root: &Path, f: impl FnOnce(&mut serde_json::Value)) {
    let p = root.join("meta/info.json");
    let mut v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap();
    f(&mut v);
    std::fs::write(&p, v.to_string()).unwrap();
}

#[test]
fn truncated_parquet_is_named() {
    let (_d, root) = broken("v30_images", |r| {
        let p = r.join("data/chunk-000/file-000.parquet");
        let bytes = std::fs::read(&p).unwrap();
        std::fs::write(&p, &bytes[..bytes.len() / 2]).unwrap();
    });
    let e = LeRobotDataset::open(&root).err().expect("must fail");
    assert!(matches!(e, DatasetError::Parquet { .. }), "{e}");
    assert!(
        e.to_string().contains("data/chunk-000/file-000.parquet"),
        "{e}"
    );
}

#[test]
fn missing_video_is_named() {
    let (_d, root) = broken("v30_video", |r| {
        std::fs::remove_file(
            r.join("videos/observation.images.wrist_image/chunk-000/file-000.mp4"),
        )
        .unwrap();
    });
    let e = LeRobotDataset::open(&root).err().expect("must fail");
    let s = e.to_string();
    assert!(matches!(e, DatasetError::MissingVideo { .. }), "{s}");
    assert!(
        s.contains("observation.images.wrist_image") && s.contains("episode 0"),
        "{s}"
    );
}

#[test]
fn timestamp_outside_tolerance_is_named() {
    // Shift episode 1's span in the shared video by a third of a frame: its queries then fall
    // between frames, as LeRobot's FrameTimestampError reports.
    let (_d, root) = broken("v30_video", |_| {});
    let mut ds = LeRobotDataset::open(&root).unwrap();
    for v in ds.episodes[1].videos.values_mut() {
        v.from_timestamp += 1.0 / 30.0;
    }
    let spec = SampleSpec::action_chunk("action", 5, ds.fps());
    let e = ds.get(13, &spec).expect_err("must fail");
    let s = e.to_string();
    assert!(matches!(e, DatasetError::FrameTimestamp { .. }), "{s}");
    assert!(s.contains("episode 1") && s.contains("0.0001"), "{s}");
    // Episode 0 is untouched and still reads.
    ds.get(3, &spec).unwrap();
}

#[test]
fn info_json_that_does_not_match_the_data_is_named() {
    let (_d, root) = broken("v30_images", |r| {
        edit_info(r, |v| v["total_frames"] = 36.into())
    });
    let e = LeRobotDataset::open(&root)
        .err()
        .expect("must fail")
        .to_string();
    assert!(
        e.contains("total_frames is 36") && e.contains("35 rows"),
        "{e}"
    );

    let (_d, root) = broken("v30_images", |r| {
        edit_info(r, |v| {
            v["features"]["action"]["shape"] = serde_json::json!([6])
        })
    });
    let e = LeRobotDataset::open(&root)
        .err()
        .expect("must fail")
        .to_string();
    assert!(e.contains("`action`") && e.contains("declares 6"), "{e}");

    let (_d, root) = broken("v30_images", |r| {
        edit_info(
            r,
            |v| {
                v["features"]["observation.images.extra"] =
                    serde_json::json!({"dtype": "image", "shape": [4, 4, 3], "names": null})
            },
        )
    });
    let e = LeRobotDataset::open(&root)
        .err()
        .expect("must fail")
        .to_string();
    assert!(e.contains("observation.images.extra"), "{e}");

    let (_d, root) = broken("v30_images", |r| {
        edit_info(r, |v| {
            v["features"]["observation.images.image"]["shape"] = serde_json::json!([30, 40, 3])
        })
    });
    let ds = LeRobotDataset::open(&root).unwrap();
    let e = ds
        .get(0, &SampleSpec::default())
        .expect_err("must fail")
        .to_string();
    assert!(
        e.contains("32x40") && e.contains("30x40") && e.contains("observation.images.image"),
        "{e}"
    );
}

#[test]
fn bad_indices_and_deltas_are_named() {
    let ds = LeRobotDataset::open(fixture("v21_images")).unwrap();
    let e = ds
        .get(35, &SampleSpec::default())
        .expect_err("must fail")
        .to_string();
    assert!(e.contains("35") && e.contains("35 frames"), "{e}");
    let mut spec = SampleSpec::default();
    spec.delta_timestamps
        .insert("action".into(), vec![0.0, 0.05]);
    let e = ds.get(0, &spec).expect_err("must fail").to_string();
    assert!(e.contains("0.05") && e.contains("action"), "{e}");
    spec.delta_timestamps.clear();
    spec.delta_timestamps.insert("nope".into(), vec![0.0]);
    assert!(ds
        .get(0, &spec)
        .expect_err("must fail")
        .to_string()
        .contains("nope"));
}

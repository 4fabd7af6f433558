//! The v3.0 writer: what it writes reads back to the samples it was given, its stats.json is
//! LeRobot's, and bad frames are refused with their problem named.

use std::collections::BTreeMap;
use std::path::PathBuf;

use atvla_dataset::writer::{rewrite, DatasetWriter, FeatureSpec, Frame, WriterConfig};
use atvla_dataset::{LeRobotDataset, RgbImage, SampleSpec};
use serde_json::Value;

fn fixture(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures")
        .join(name)
}

#[test]
fn rewrite_reads_back_identically() {
    let src = LeRobotDataset::open(fixture("v30_images")).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let out = rewrite(&src, &dir.path().join("ds")).unwrap();
    let back = LeRobotDataset::open(&out).unwrap();
    assert_eq!(back.len(), src.len());
    let spec = SampleSpec::action_chunk("action", 50, src.fps());
    for i in 0..src.len() {
        let (a, b) = (src.get(i, &spec).unwrap(), back.get(i, &spec).unwrap());
        assert_eq!(
            (
                a.index,
                a.episode_index,
                a.frame_index,
                a.task_index,
                a.timestamp
            ),
            (
                b.index,
                b.episode_index,
                b.frame_index,
                b.task_index,
                b.timestamp
            )
        );
        assert_eq!(a.task, b.task);
        assert_eq!(a.values, b.values, "row {i}");
        assert_eq!(a.pads, b.pads);
        assert_eq!(a.images, b.images, "row {i}");
    }
    // Same frames, so LeRobot's statistics must come out the same as lerobot's own file.
    let ours: Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("meta/stats.json")).unwrap())
            .unwrap();
    let theirs: Value = serde_json::from_str(
        &std::fs::read_to_string(fixture("v30_images/meta/stats.json")).unwrap(),
    )
    .unwrap();
    for (k, st) in theirs.as_object().unwrap() {
        for (s, v) in st.as_object().unwrap() {
            let (a, b) = (flat(&ours[k][s]), flat(v));
            assert_eq!(a.len(), b.len(), "{k}/{s}");
            for (x, y) in a.iter().zip(&b) {
                assert!(
                    (x - y).abs() <= 4.0 * f64::EPSILON * y.abs().max(1e-300),
                    "{k}/{s}: {x} vs {y}"
                );
            }
        }
    }
}

fn flat(v: &Value) -> Vec<f64> {
    match v {
        Value::Array(a) => a.iter().flat_map(flat).collect(),
        Value::Number(n) => vec![n.as_f64().unwrap()],
        _ => panic!("not numeric"),
    }
}

fn config() -> WriterConfig {
    let mut features = BTreeMap::new();
    features.insert(
        "cam".to_owned(),
        FeatureSpec::Image {
            height: 2,
            width: 3,
        },
    );
    features.insert(
        "state".to_owned(),
        FeatureSpec::Vector {
            dim: 2,
            names: None,
        },
    );
    WriterConfig {
        fps: 10,
        robot_type: None,
        features,
    }
}

fn frame(h: usize, w: usize, dim: usize) -> Frame {
    Frame {
        images: [(
            "cam".to_owned(),
            RgbImage {
                height: h,
                width: w,
                data: vec![7; h * w * 3],
            },
        )]
        .into(),
        vectors: [("state".to_owned(), vec![0.5; dim])].into(),
        task: "t".into(),
    }
}

#[test]
fn bad_frames_are_named() {
    let dir = tempfile::tempdir().unwrap();
    let mut w = DatasetWriter::create(dir.path().join("x"), config()).unwrap();
    let e = w.add_frame(frame(3, 3, 2)).unwrap_err().to_string();
    assert!(
        e.contains("cam") && e.contains("3x3x3") && e.contains("2x3x3"),
        "{e}"
    );
    let e = w.add_frame(frame(2, 3, 5)).unwrap_err().to_string();
    assert!(e.contains("state") && e.contains("5 values"), "{e}");
    assert!(w
        .save_episode()
        .unwrap_err()
        .to_string()
        .contains("no frames"));
    w.add_frame(frame(2, 3, 2)).unwrap();
    w.add_frame(frame(2, 3, 2)).unwrap();
    w.save_episode().unwrap();
    let root = w.finalize().unwrap();
    let ds = LeRobotDataset::open(root).unwrap();
    assert_eq!((ds.len(), ds.episodes.len(), ds.tasks.len()), (2, 1, 1));
    // A non-empty directory is never overwritten.
    assert!(DatasetWriter::create(dir.path().join("x"), config()).is_err());
}

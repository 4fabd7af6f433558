//! Our samples against `LeRobotDataset.__getitem__` (lerobot 0.6.1) on the fixtures written by
//! `scripts/dataset/make_fixtures.py`, with PI0's delta_timestamps (an action chunk of 50):
//! state, actions, `action_is_pad`, task and indices exact; PNG frames exact; video frames
//! within 1/255 of PyAV's decode (they are equal on these fixtures).

use std::collections::HashMap;
use std::path::PathBuf;

use atvla_dataset::{LeRobotDataset, SampleSpec};
use safetensors::{Dtype, SafeTensors};

fn fixture(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures")
        .join(name)
}

struct Expected {
    bytes: Vec<u8>,
    meta: HashMap<String, String>,
}

impl Expected {
    fn load(name: &str) -> Self {
        let bytes = std::fs::read(fixture(name).join("expected.safetensors"))
            .expect("expected.safetensors");
        let (_, m) = SafeTensors::read_metadata(&bytes).expect("header");
        Self {
            meta: m.metadata().clone().unwrap_or_default(),
            bytes,
        }
    }
    fn indices(&self) -> Vec<usize> {
        serde_json::from_str(&self.meta["indices"]).expect("indices")
    }
    fn horizon(&self) -> usize {
        self.meta["horizon"].parse().expect("horizon")
    }
    fn tensor(&self, name: &str) -> (Dtype, Vec<usize>, Vec<u8>) {
        let st = SafeTensors::deserialize(&self.bytes).expect("safetensors");
        let t = st
            .tensor(name)
            .unwrap_or_else(|_| panic!("expected tensor {name}"));
        (t.dtype(), t.shape().to_vec(), t.data().to_vec())
    }
    fn f32s(&self, name: &str) -> (Vec<usize>, Vec<f32>) {
        let (d, s, b) = self.tensor(name);
        assert_eq!(d, Dtype::F32, "{name}");
        (
            s,
            b.chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect(),
        )
    }
    fn i64(&self, name: &str) -> i64 {
        let (d, _, b) = self.tensor(name);
        assert_eq!(d, Dtype::I64, "{name}");
        i64::from_le_bytes(b[..8].try_into().expect("8 bytes"))
    }
}

/// Checks every probed index; `max_pixel_diff` is 0 for PNG and 1 (of 255) for video.
fn check(name: &str, max_pixel_diff: u8) {
    let ds = LeRobotDataset::open(fixture(name)).expect("open");
    let exp = Expected::load(name);
    let spec = SampleSpec::action_chunk("action", exp.horizon(), ds.fps());
    let idx = exp.indices();
    assert!(
        idx.len() >= 9,
        "probes starts, middles and ends of every episode"
    );
    let mut worst = 0u8;
    for i in idx {
        let s = ds.get(i, &spec).expect("sample");
        let p = |k: &str| format!("{i}/{k}");
        assert_eq!(s.index, exp.i64(&p("index")), "{name} {i}");
        assert_eq!(s.episode_index, exp.i64(&p("episode_index")));
        assert_eq!(s.frame_index, exp.i64(&p("frame_index")));
        assert_eq!(s.task_index, exp.i64(&p("task_index")));
        assert_eq!(s.timestamp, exp.f32s(&p("timestamp")).1[0]);
        assert_eq!(s.task, exp.meta[&p("task")]);
        for key in ["observation.state", "action"] {
            let (shape, data) = exp.f32s(&p(key));
            assert_eq!(s.values[key].shape, shape, "{name} {i} {key}");
            assert_eq!(s.values[key].data, data, "{name} {i} {key}");
        }
        let (_, _, pad) = exp.tensor(&p("action_is_pad"));
        let pad: Vec<bool> = pad.iter().map(|&b| b != 0).collect();
        assert_eq!(s.pads["action_is_pad"], pad, "{name} {i}");
        for (key, frames) in &s.images {
            assert_eq!(frames.len(), 1);
            let (d, shape, want) = exp.tensor(&p(key));
            assert_eq!(d, Dtype::U8);
            let f = &frames[0];
            assert_eq!(vec![f.height, f.width, 3], shape, "{name} {i} {key}");
            let diff = f
                .data
                .iter()
                .zip(&want)
                .map(|(a, b)| a.abs_diff(*b))
                .max()
                .unwrap_or(0);
            worst = worst.max(diff);
            assert!(
                diff <= max_pixel_diff,
                "{name} {i} {key}: pixel differs by {diff}"
            );
        }
    }
    eprintln!("{name}: worst pixel difference {worst}/255");
}

#[test]
fn v30_images_match_lerobot() {
    check("v30_images", 0);
}

#[test]
fn v21_images_match_lerobot() {
    check("v21_images", 0);
}

#[test]
fn v30_video_matches_lerobot_within_one_level() {
    check("v30_video", 1);
}

#[test]
fn episode_boundaries_and_tasks() {
    let ds = LeRobotDataset::open(fixture("v30_video")).expect("open");
    let spans: Vec<(i64, i64)> = ds.episodes.iter().map(|e| (e.from, e.to)).collect();
    assert_eq!(spans, vec![(0, 12), (12, 19), (19, 35)]);
    let v = &ds.episodes[1].videos["observation.images.image"];
    assert!(
        (v.from_timestamp - 1.2).abs() < 1e-9 && (v.to_timestamp - 1.9).abs() < 1e-9,
        "{v:?}"
    );
    assert_eq!(ds.tasks.len(), 2);
    let v21 = LeRobotDataset::open(fixture("v21_images")).expect("open v2.1");
    assert_eq!(
        v21.episodes
            .iter()
            .map(|e| (e.from, e.to))
            .collect::<Vec<_>>(),
        spans
    );
}

/// A dataset our writer produced (`examples/rewrite.rs` on v30_images), as LeRobotDataset read it.
#[test]
fn written_by_atvla_matches_lerobot() {
    check("written_by_atvla", 0);
}

/// `atvla dataset sample` files use LeRobot's item keys: every tensor equals the one lerobot's
/// `__getitem__` gave (pads as BOOL rather than the generator's u8).
#[test]
fn exported_sample_has_lerobot_names_and_values() {
    let ds = LeRobotDataset::open(fixture("v30_images")).expect("open");
    let exp = Expected::load("v30_images");
    let spec = SampleSpec::action_chunk("action", exp.horizon(), ds.fps());
    let i = exp.indices()[3];
    let bytes = atvla_dataset::export::sample_to_safetensors(
        &ds.get(i, &spec).expect("sample"),
        "v30_images",
    )
    .expect("export");
    let st = SafeTensors::deserialize(&bytes).expect("parse");
    let (_, meta) = SafeTensors::read_metadata(&bytes).expect("meta");
    assert_eq!(
        meta.metadata().as_ref().expect("metadata")["task"],
        exp.meta[&format!("{i}/task")]
    );
    let mut compared = 0;
    for (name, t) in st.tensors() {
        if name.ends_with(".query_rows") {
            continue;
        }
        let (_, shape, data) = exp.tensor(&format!("{i}/{name}"));
        assert_eq!(t.shape(), shape.as_slice(), "{name}");
        assert_eq!(t.data(), data.as_slice(), "{name}");
        compared += 1;
    }
    assert_eq!(
        compared, 10,
        "2 cameras, state, action, action_is_pad, 5 index/time scalars"
    );
}

#[test]
fn v21_video_matches_lerobot_within_one_level() {
    check("v21_video", 1);
}

//! Task-relevant regions: the paper's b^gt (app. "Training Data": every observation carries an
//! annotated task-relevant region, used for ground-truth crops and for Ω(b^gt) in eq. ag-loss).
//!
//! Sidecar format (JSON Lines, one box per line, any order; blank lines ignored):
//!
//! ```text
//! {"episode_index": 0, "frame_index": 3, "camera": "observation.images.image", "box": [x0, y0, x1, y1]}
//! ```
//!
//! A line may also carry `"tight_box": [x0, y0, x1, y1]`, a second box for reporting (the embedded
//! demo writes the target's tight box there, and a window around it as `box`); it is not read.
//! And `"detail_box": [x0, y0, x1, y1]`: the decisive detail inside the region (the embedded
//! demo's button), checked as `box` is and read by the crop-grounding term of training
//! (`λ_ag_crop`, docs/training-atvla.md), which points the crop's attention at it.
//!
//! `box` is in pixels of the original (native-resolution) camera image: x to the right, y down,
//! (0, 0) the top-left corner of the top-left pixel, so a box covering the whole W×H image is
//! `[0, 0, W, H]`. It needs `0 ≤ x0 < x1 ≤ W` and `0 ≤ y0 < y1 ≤ H`. A frame and camera appear at
//! most once; frames without a line have no box. `Boxes::read` checks every line against the
//! dataset (episode, frame and camera exist, box inside that camera's image) and reports the
//! first bad line by number, so nothing is half-read.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::Deserialize;

use crate::dataset::LeRobotDataset;
use crate::error::{io_err, DatasetError, Result};

pub use atvla_types::PixelBox;

/// A box as the sidecar stores it, `[x0, y0, x1, y1]` at f32 precision (read into a
/// [`PixelBox`] exactly).
type StoredBox = [f32; 4];

#[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord)]
pub struct BoxKey {
    pub episode_index: i64,
    pub frame_index: i64,
    pub camera: String,
}

#[derive(Debug, Clone, Default)]
pub struct Boxes {
    pub path: PathBuf,
    pub boxes: BTreeMap<BoxKey, PixelBox>,
    /// The lines' `detail_box`es, where given.
    pub details: BTreeMap<BoxKey, PixelBox>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct Line {
    episode_index: i64,
    frame_index: i64,
    camera: String,
    #[serde(rename = "box")]
    bbox: StoredBox,
    /// An optional second box of the same frame kept for reporting (e.g. the object's tight box
    /// when `box` is a window around it); training reads `box` only.
    #[serde(default)]
    #[allow(dead_code)]
    tight_box: Option<StoredBox>,
    /// The decisive detail inside the region, for the crop-grounding term.
    #[serde(default)]
    detail_box: Option<StoredBox>,
}

impl Boxes {
    pub fn read(path: &Path, ds: &LeRobotDataset) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(io_err(path))?;
        Self::parse(&text, path, ds)
    }

    pub fn parse(text: &str, path: &Path, ds: &LeRobotDataset) -> Result<Self> {
        let mut boxes = BTreeMap::new();
        let mut details = BTreeMap::new();
        for (no, raw) in text.lines().enumerate() {
            if raw.trim().is_empty() {
                continue;
            }
            let bad = |msg: String| DatasetError::Boxes {
                path: path.to_owned(),
                msg: format!("line {}: {msg}", no + 1),
            };
            let l: Line = serde_json::from_str(raw).map_err(|e| bad(e.to_string()))?;
            let at = format!(
                "episode {} frame {} camera `{}`",
                l.episode_index, l.frame_index, l.camera
            );
            let ep = ds.episode(l.episode_index).map_err(|_| {
                bad(format!(
                    "{at}: the dataset has no episode {}",
                    l.episode_index
                ))
            })?;
            if l.frame_index < 0 || l.frame_index >= ep.length as i64 {
                return Err(bad(format!(
                    "{at}: the episode has frames 0..{}",
                    ep.length
                )));
            }
            let hwc = ds
                .info
                .features
                .get(&l.camera)
                .and_then(|f| f.hwc())
                .ok_or_else(|| {
                    bad(format!(
                        "{at}: not a camera of the dataset ({})",
                        ds.info.camera_keys().join(", ")
                    ))
                })?;
            let (w, h) = (hwc.width as f32, hwc.height as f32);
            let inside = |b: &StoredBox| {
                let [x0, y0, x1, y1] = *b;
                b.iter().all(|v| v.is_finite())
                    && 0.0 <= x0
                    && x0 < x1
                    && x1 <= w
                    && 0.0 <= y0
                    && y0 < y1
                    && y1 <= h
            };
            for (name, b) in [
                ("box", Some(&l.bbox)),
                ("detail_box", l.detail_box.as_ref()),
            ] {
                if let Some(b) = b.filter(|b| !inside(b)) {
                    return Err(bad(format!(
                        "{at}: {name} {b:?} is not inside the {}x{} image with x0 < x1, y0 < y1",
                        hwc.width, hwc.height
                    )));
                }
            }
            let key = BoxKey {
                episode_index: l.episode_index,
                frame_index: l.frame_index,
                camera: l.camera,
            };
            if let Some(d) = l.detail_box {
                details.insert(key.clone(), PixelBox::from_f32(d));
            }
            if boxes.insert(key, PixelBox::from_f32(l.bbox)).is_some() {
                return Err(bad(format!(
                    "{at}: a second box for the same frame and camera"
                )));
            }
        }
        Ok(Self {
            path: path.to_owned(),
            boxes,
            details,
        })
    }

    pub fn get(&self, episode_index: i64, frame_index: i64, camera: &str) -> Option<PixelBox> {
        self.boxes
            .get(&BoxKey {
                episode_index,
                frame_index,
                camera: camera.to_owned(),
            })
            .copied()
    }

    /// The frame's `detail_box`, when its line has one.
    pub fn get_detail(
        &self,
        episode_index: i64,
        frame_index: i64,
        camera: &str,
    ) -> Option<PixelBox> {
        self.details
            .get(&BoxKey {
                episode_index,
                frame_index,
                camera: camera.to_owned(),
            })
            .copied()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ds() -> LeRobotDataset {
        LeRobotDataset::open(
            PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/v30_images"),
        )
        .unwrap()
    }

    #[test]
    fn valid_sidecar_reads() {
        let text = "{\"episode_index\": 1, \"frame_index\": 6, \"camera\": \"observation.images.image\", \"box\": [0, 0, 40, 32]}\n\n\
                    {\"episode_index\": 0, \"frame_index\": 0, \"camera\": \"observation.images.wrist_image\", \"box\": [1.5, 2, 10, 20]}\n";
        let b = Boxes::parse(text, Path::new("b.jsonl"), &ds()).unwrap();
        assert_eq!(
            b.get(1, 6, "observation.images.image"),
            Some(PixelBox::new(0.0, 0.0, 40.0, 32.0))
        );
        assert_eq!(b.get(0, 0, "observation.images.image"), None);
        assert_eq!(b.get_detail(1, 6, "observation.images.image"), None);
    }

    #[test]
    fn a_detail_box_is_read_and_checked() {
        let cam = "observation.images.image";
        let line = |d: &str| {
            format!("{{\"episode_index\": 1, \"frame_index\": 2, \"camera\": \"{cam}\", \"box\": [0, 0, 40, 32], \"tight_box\": [1, 1, 9, 9], \"detail_box\": {d}}}")
        };
        let b = Boxes::parse(&line("[3, 4, 6, 7.5]"), Path::new("b.jsonl"), &ds()).unwrap();
        assert_eq!(
            b.get_detail(1, 2, cam),
            Some(PixelBox::new(3.0, 4.0, 6.0, 7.5))
        );
        assert_eq!(b.get(1, 2, cam), Some(PixelBox::new(0.0, 0.0, 40.0, 32.0)));
        let e = err(&line("[3, 4, 41, 7]"));
        assert!(e.contains("detail_box") && e.contains("40x32"), "{e}");
    }

    fn err(line: &str) -> String {
        Boxes::parse(line, Path::new("b.jsonl"), &ds())
            .unwrap_err()
            .to_string()
    }

    #[test]
    fn bad_lines_are_named() {
        let cam = "observation.images.image";
        // Episode 1 has 7 frames: frame 7 does not exist.
        let e = err(&format!("{{\"episode_index\": 1, \"frame_index\": 7, \"camera\": \"{cam}\", \"box\": [0, 0, 4, 4]}}"));
        assert!(
            e.contains("line 1") && e.contains("episode 1 frame 7") && e.contains("0..7"),
            "{e}"
        );
        let e = err(&format!("{{\"episode_index\": 9, \"frame_index\": 0, \"camera\": \"{cam}\", \"box\": [0, 0, 4, 4]}}"));
        assert!(e.contains("no episode 9"), "{e}");
        let e = err(&format!("{{\"episode_index\": 0, \"frame_index\": 0, \"camera\": \"{cam}\", \"box\": [0, 0, 41, 4]}}"));
        assert!(e.contains("40x32"), "{e}");
        let e = err("{\"episode_index\": 0, \"frame_index\": 0, \"camera\": \"nope\", \"box\": [0, 0, 4, 4]}");
        assert!(e.contains("`nope`") && e.contains("not a camera"), "{e}");
        let e = err(&format!("{{\"episode_index\": 0, \"frame_index\": 0, \"camera\": \"{cam}\", \"box\": [5, 0, 4, 4]}}"));
        assert!(e.contains("x0 < x1"), "{e}");
        let one = format!("{{\"episode_index\": 0, \"frame_index\": 0, \"camera\": \"{cam}\", \"box\": [0, 0, 4, 4]}}\n");
        let e = err(&format!("{one}{one}"));
        assert!(e.contains("line 2") && e.contains("second box"), "{e}");
    }
}

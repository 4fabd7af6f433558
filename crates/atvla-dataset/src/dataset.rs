//! A LeRobot dataset on disk, read as `LeRobotDataset.__getitem__` builds samples
//! (`src/lerobot/datasets/dataset_reader.py::get_item` @ lerobot 0.6.1): the row's columns,
//! the `delta_timestamps` keys as stacked query rows with `{key}_is_pad`, camera frames at the
//! row's timestamp (shifted by the episode's `from_timestamp` in shared v3 videos) and the
//! task string of `task_index`.
//!
//! `open` reads every footer, metadata file and non-image column up front and checks them
//! against `meta/info.json`, so a broken dataset fails before training, not halfway through.
//! PNG bytes are read per row group (one episode) when a sample needs them.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use crate::cache::ByteLru;
use crate::chunk::{delta_indices, query_indices, DEFAULT_TOLERANCE_S};
use crate::error::{DatasetError, Result};
use crate::info::{DatasetInfo, Feature, FeatureKind};
use crate::meta::{read_episodes, read_tasks, Episode};
use crate::table::{self, ParquetFile};
use crate::video;
use atvla_types::RgbImage;

/// Which keys are read as chunks, in seconds relative to the frame (LeRobot's
/// `delta_timestamps`). PI0: `{"action": chunk_delta_timestamps(50, fps)}`.
#[derive(Debug, Clone, Default)]
pub struct SampleSpec {
    pub delta_timestamps: BTreeMap<String, Vec<f64>>,
    pub tolerance_s: Option<f64>,
}

impl SampleSpec {
    /// PI0 / openpi: an action chunk of `horizon` steps, one frame of everything else.
    pub fn action_chunk(action_key: &str, horizon: usize, fps: f64) -> Self {
        let mut d = BTreeMap::new();
        d.insert(
            action_key.to_owned(),
            crate::chunk::chunk_delta_timestamps(horizon, fps),
        );
        Self {
            delta_timestamps: d,
            tolerance_s: None,
        }
    }
}

/// A numeric value of a sample, row-major: `[D]` for one frame, `[H, D]` for a chunk.
#[derive(Debug, Clone, PartialEq)]
pub struct Values {
    pub shape: Vec<usize>,
    pub data: Vec<f32>,
}

/// One sample, named as LeRobot names the item's keys.
#[derive(Debug, Clone)]
pub struct Sample {
    pub index: i64,
    pub episode_index: i64,
    pub frame_index: i64,
    pub timestamp: f32,
    pub task_index: i64,
    pub task: String,
    /// Camera key → frames (one, or one per delta for chunked cameras).
    pub images: BTreeMap<String, Vec<RgbImage>>,
    /// Numeric features (`observation.state`, `action`, ...).
    pub values: BTreeMap<String, Values>,
    /// `{key}_is_pad` of every chunked key.
    pub pads: BTreeMap<String, Vec<bool>>,
    /// Global rows each chunked key read (after clamping).
    pub query_rows: BTreeMap<String, Vec<i64>>,
}

struct DataFile {
    path: PathBuf,
    /// First row of each row group within the file, and one past the last.
    group_starts: Vec<usize>,
    image_columns: Vec<String>,
}

/// Where a global row lives: data file, row group, row within the group.
#[derive(Clone, Copy)]
struct RowLoc {
    file: u32,
    group: u32,
    row: u32,
}

type GroupImages = Arc<Vec<Vec<u8>>>;
/// (data file, row group, camera key) → that group's encoded images.
type GroupCache = ByteLru<(u32, u32, String), Vec<Vec<u8>>>;

pub struct LeRobotDataset {
    pub root: PathBuf,
    pub info: DatasetInfo,
    pub tasks: BTreeMap<i64, String>,
    pub episodes: Vec<Episode>,
    /// Per row: `index`, `episode_index`, `frame_index`, `task_index`, `timestamp`.
    pub index: Vec<i64>,
    pub episode_index: Vec<i64>,
    pub frame_index: Vec<i64>,
    pub task_index: Vec<i64>,
    pub timestamp: Vec<f32>,
    /// Numeric features other than the defaults, flattened row-major, with their width.
    pub vectors: BTreeMap<String, (usize, Vec<f32>)>,
    episode_pos: BTreeMap<i64, usize>,
    files: Vec<DataFile>,
    rows: Vec<RowLoc>,
    cache: GroupCache,
    videos: SpanCache,
}

/// (video file, span start) → the decoded frames of that episode's span.
type SpanCache = ByteLru<(PathBuf, u64), video::DecodedSpan>;

/// Decoded video kept for reuse: a few LIBERO episodes (256×256, ~200 frames) per camera.
const VIDEO_CACHE_BYTES: usize = 512 << 20;

/// Encoded images kept for reuse, by row group. A training loader reads the rows in a shuffled
/// order, so each sample's group is a random one: with a cache of a few groups nearly every
/// sample re-read its group and the file's footer (a third of the loader's time on the demo's
/// data, one row group per episode). Small image datasets now stay whole in memory after the
/// first epoch (the embedded demo's 2 000 episodes: ≈ 145 MB of parquet, images included).
const IMAGE_CACHE_BYTES: usize = 256 << 20;

impl LeRobotDataset {
    pub fn open(root: impl AsRef<Path>) -> Result<Self> {
        let root = root.as_ref().to_owned();
        let info = DatasetInfo::read(&root)?;
        let tasks = read_tasks(&root, &info)?;
        let episodes = read_episodes(&root, &info)?;
        let info_err = |msg: String| DatasetError::Info {
            path: info.path.clone(),
            msg,
        };

        // Data files in path order, as LeRobot concatenates them into its hf_dataset.
        let mut paths: Vec<PathBuf> = episodes.iter().map(|e| e.data_path.clone()).collect();
        paths.sort();
        paths.dedup();
        let image_keys = info.image_keys();
        let numeric: Vec<(String, usize)> = info
            .features
            .iter()
            .filter(|(k, f)| {
                matches!(f.kind, FeatureKind::Numeric(_))
                    && !crate::info::DEFAULT_FEATURES.contains(&k.as_str())
            })
            .map(|(k, f)| (k.clone(), f.numel()))
            .collect();
        let mut ds = Self {
            root: root.clone(),
            tasks,
            episodes,
            index: Vec::new(),
            episode_index: Vec::new(),
            frame_index: Vec::new(),
            task_index: Vec::new(),
            timestamp: Vec::new(),
            vectors: numeric
                .iter()
                .map(|(k, d)| (k.clone(), (*d, Vec::new())))
                .collect(),
            episode_pos: BTreeMap::new(),
            files: Vec::new(),
            rows: Vec::new(),
            cache: ByteLru::new(IMAGE_CACHE_BYTES),
            videos: ByteLru::new(VIDEO_CACHE_BYTES),
            info: info.clone(),
        };
        for (fi, path) in paths.iter().enumerate() {
            if !path.is_file() {
                return Err(DatasetError::Parquet {
                    path: path.clone(),
                    msg: "data file is missing".into(),
                });
            }
            let pf = ParquetFile::open(path)?;
            let mut cols: Vec<&str> = crate::info::DEFAULT_FEATURES.to_vec();
            cols.extend(numeric.iter().map(|(k, _)| k.as_str()));
            for k in &image_keys {
                if !pf.columns.iter().any(|c| c == k) {
                    return Err(DatasetError::Column {
                        path: path.clone(),
                        column: k.clone(),
                        msg: "image feature declared in info.json has no column".into(),
                    });
                }
            }
            let b = pf.read(&cols, None)?;
            let n0 = ds.index.len();
            ds.index.extend(table::i64_column(path, &b, "index")?);
            ds.episode_index
                .extend(table::i64_column(path, &b, "episode_index")?);
            ds.frame_index
                .extend(table::i64_column(path, &b, "frame_index")?);
            ds.task_index
                .extend(table::i64_column(path, &b, "task_index")?);
            ds.timestamp
                .extend(table::f32_column(path, &b, "timestamp")?);
            for (k, d) in &numeric {
                let v = table::vector_column(path, &b, k, *d)?;
                if let Some(e) = ds.vectors.get_mut(k) {
                    e.1.extend(v);
                }
            }
            let mut starts = vec![0usize];
            for n in &pf.group_rows {
                starts.push(starts.last().copied().unwrap_or(0) + n);
            }
            for g in 0..pf.group_rows.len() {
                for r in 0..pf.group_rows[g] {
                    ds.rows.push(RowLoc {
                        file: fi as u32,
                        group: g as u32,
                        row: r as u32,
                    });
                }
            }
            debug_assert_eq!(ds.rows.len(), n0 + pf.num_rows());
            ds.files.push(DataFile {
                path: path.clone(),
                group_starts: starts,
                image_columns: image_keys.clone(),
            });
        }
        let n = ds.index.len();
        if n != info.total_frames {
            return Err(info_err(format!(
                "total_frames is {} but the data files hold {n} rows",
                info.total_frames
            )));
        }
        // LeRobot addresses rows by the global `index`; it must be the row position.
        if let Some(r) = (0..n).find(|&r| ds.index[r] != r as i64) {
            return Err(DatasetError::Column {
                path: ds.files[ds.rows[r].file as usize].path.clone(),
                column: "index".into(),
                msg: format!(
                    "row {r} has index {} (rows must be in index order)",
                    ds.index[r]
                ),
            });
        }
        for (pos, e) in ds.episodes.iter().enumerate() {
            ds.episode_pos.insert(e.episode_index, pos);
            if e.to as usize > n || e.from < 0 {
                return Err(DatasetError::Episode {
                    episode: e.episode_index,
                    msg: format!("rows {}..{} beyond the {n} data rows", e.from, e.to),
                });
            }
            for r in e.from..e.to {
                let r = r as usize;
                if ds.episode_index[r] != e.episode_index {
                    return Err(DatasetError::Episode {
                        episode: e.episode_index,
                        msg: format!(
                            "row {r} belongs to episode {} in the data",
                            ds.episode_index[r]
                        ),
                    });
                }
            }
        }
        for (r, t) in ds.task_index.iter().enumerate() {
            if !ds.tasks.contains_key(t) {
                return Err(DatasetError::Column {
                    path: ds.files[ds.rows[r].file as usize].path.clone(),
                    column: "task_index".into(),
                    msg: format!("row {r}: task_index {t} is not in the tasks table"),
                });
            }
        }
        for e in &ds.episodes {
            for (k, v) in &e.videos {
                if !v.path.is_file() {
                    return Err(DatasetError::MissingVideo {
                        path: v.path.clone(),
                        key: k.clone(),
                        episode: e.episode_index,
                    });
                }
            }
        }
        Ok(ds)
    }

    pub fn len(&self) -> usize {
        self.index.len()
    }

    pub fn is_empty(&self) -> bool {
        self.index.is_empty()
    }

    pub fn fps(&self) -> f64 {
        self.info.fps
    }

    pub fn episode(&self, episode_index: i64) -> Result<&Episode> {
        self.episode_pos
            .get(&episode_index)
            .map(|&p| &self.episodes[p])
            .ok_or_else(|| DatasetError::Episode {
                episode: episode_index,
                msg: "not in the dataset".into(),
            })
    }

    /// `__getitem__(idx)`.
    pub fn get(&self, idx: usize, spec: &SampleSpec) -> Result<Sample> {
        if idx >= self.len() {
            return Err(DatasetError::IndexOutOfRange {
                index: idx,
                len: self.len(),
            });
        }
        let tol = spec.tolerance_s.unwrap_or(DEFAULT_TOLERANCE_S);
        let ep = self.episode(self.episode_index[idx])?;
        let abs = self.index[idx];
        let mut s = Sample {
            index: abs,
            episode_index: ep.episode_index,
            frame_index: self.frame_index[idx],
            timestamp: self.timestamp[idx],
            task_index: self.task_index[idx],
            task: self
                .tasks
                .get(&self.task_index[idx])
                .cloned()
                .unwrap_or_default(),
            images: BTreeMap::new(),
            values: BTreeMap::new(),
            pads: BTreeMap::new(),
            query_rows: BTreeMap::new(),
        };
        for (key, dts) in &spec.delta_timestamps {
            self.info.feature(key)?;
            let d = delta_indices(key, dts, self.fps(), tol)?;
            let (q, pad) = query_indices(abs, ep.from, ep.to, &d);
            s.pads.insert(format!("{key}_is_pad"), pad);
            s.query_rows.insert(key.clone(), q);
        }
        for (key, (dim, data)) in &self.vectors {
            let v = match s.query_rows.get(key) {
                Some(q) => Values {
                    shape: vec![q.len(), *dim],
                    data: q
                        .iter()
                        .flat_map(|&r| {
                            data[r as usize * dim..(r as usize + 1) * dim]
                                .iter()
                                .copied()
                        })
                        .collect(),
                },
                None => Values {
                    shape: self.info.features[key].shape.clone(),
                    data: data[idx * dim..(idx + 1) * dim].to_vec(),
                },
            };
            s.values.insert(key.clone(), v);
        }
        for key in self.info.camera_keys() {
            let rows = s.query_rows.get(&key).cloned().unwrap_or_else(|| vec![abs]);
            let frames = self.camera_frames(&key, ep, &rows, tol)?;
            s.images.insert(key, frames);
        }
        Ok(s)
    }

    /// Frames of one camera at the given global rows (all of episode `ep`).
    pub fn camera_frames(
        &self,
        key: &str,
        ep: &Episode,
        rows: &[i64],
        tolerance_s: f64,
    ) -> Result<Vec<RgbImage>> {
        let f: &Feature = self.info.feature(key)?;
        let out = match f.kind {
            FeatureKind::Image => rows
                .iter()
                .map(|&r| self.png_frame(key, r as usize))
                .collect::<Result<Vec<_>>>()?,
            FeatureKind::Video => {
                let span = ep.videos.get(key).ok_or_else(|| DatasetError::Episode {
                    episode: ep.episode_index,
                    msg: format!("no video span for camera `{key}`"),
                })?;
                let hwc = f.hwc().ok_or_else(|| DatasetError::Info {
                    path: self.info.path.clone(),
                    msg: format!("camera `{key}` has shape {:?}, not 3-D", f.shape),
                })?;
                // Query time = the row's own timestamp + the episode's offset in the file.
                let times: Vec<f64> = rows
                    .iter()
                    .map(|&r| span.from_timestamp + self.timestamp[r as usize] as f64)
                    .collect();
                let decoded = self.video_span(key, ep, (hwc.height, hwc.width))?;
                video::pick_frames(
                    &decoded,
                    &span.path,
                    key,
                    ep.episode_index,
                    &times,
                    tolerance_s,
                )?
            }
            _ => {
                return Err(DatasetError::UnknownFeature(format!(
                    "{key} (not a camera)"
                )))
            }
        };
        if let Some(hwc) = f.hwc() {
            for (img, &r) in out.iter().zip(rows) {
                if (img.height, img.width) != (hwc.height, hwc.width) {
                    return Err(DatasetError::Image {
                        path: self.files[self.rows[r as usize].file as usize].path.clone(),
                        index: r,
                        key: key.to_owned(),
                        msg: format!(
                            "frame is {}x{} but info.json declares {}x{}",
                            img.height, img.width, hwc.height, hwc.width
                        ),
                    });
                }
            }
        }
        Ok(out)
    }

    /// The decoded frames of camera `key` over episode `ep`'s span, from the cache when there.
    fn video_span(
        &self,
        key: &str,
        ep: &Episode,
        hw: (usize, usize),
    ) -> Result<Arc<video::DecodedSpan>> {
        let span = ep.videos.get(key).ok_or_else(|| DatasetError::Episode {
            episode: ep.episode_index,
            msg: format!("no video span for camera `{key}`"),
        })?;
        let id = (span.path.clone(), span.from_timestamp.to_bits());
        if let Some(v) = self.videos.get(&id) {
            return Ok(v);
        }
        let range = (span.from_timestamp, span.to_timestamp);
        let v = Arc::new(video::decode_span(
            &span.path,
            key,
            ep.episode_index,
            range,
            self.fps(),
            hw,
        )?);
        self.videos.insert(id, v.clone(), v.bytes());
        Ok(v)
    }

    fn png_frame(&self, key: &str, row: usize) -> Result<RgbImage> {
        let loc = self.rows[row];
        let group = self.group_images(loc.file, loc.group, key)?;
        let path = &self.files[loc.file as usize].path;
        let bytes = group
            .get(loc.row as usize)
            .ok_or_else(|| DatasetError::Image {
                path: path.clone(),
                index: row as i64,
                key: key.into(),
                msg: "row missing from its row group".into(),
            })?;
        crate::image::decode(bytes, |msg| DatasetError::Image {
            path: path.clone(),
            index: row as i64,
            key: key.into(),
            msg,
        })
    }

    fn group_images(&self, file: u32, group: u32, key: &str) -> Result<GroupImages> {
        let id = (file, group, key.to_owned());
        if let Some(v) = self.cache.get(&id) {
            return Ok(v);
        }
        let df = &self.files[file as usize];
        debug_assert!(df.image_columns.iter().any(|c| c == key));
        let pf = ParquetFile::open(&df.path)?;
        let b = pf.read(&[key], Some(vec![group as usize]))?;
        let v = Arc::new(table::image_bytes_column(&df.path, &b, key)?);
        let expect = df.group_starts[group as usize + 1] - df.group_starts[group as usize];
        if v.len() != expect {
            return Err(DatasetError::Column {
                path: df.path.clone(),
                column: key.into(),
                msg: format!("row group {group} has {} images for {expect} rows", v.len()),
            });
        }
        let bytes = v.iter().map(Vec::len).sum();
        self.cache.insert(id, v.clone(), bytes);
        Ok(v)
    }
}

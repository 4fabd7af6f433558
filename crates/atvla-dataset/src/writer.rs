//! Writes LeRobot codebase v3.0 datasets with PNG frames in parquet, laid out as lerobot 0.6.1's
//! `LeRobotDataset.create` → `add_frame` → `save_episode` → `finalize` leaves them, so
//! `LeRobotDataset(root=...)` opens them unchanged (checked by `scripts/dataset/make_fixtures.py`).
//!
//! Files: `meta/info.json`, `meta/tasks.parquet` (pandas index `task`, which
//! `tasks.iloc[i].name` relies on), `meta/episodes/chunk-000/file-000.parquet`,
//! `meta/stats.json` (LeRobot's per-episode statistics, aggregated), and
//! `data/chunk-CCC/file-FFF.parquet` with one row group per episode, snappy, a new file once
//! one passes `data_files_size_in_mb`. Per-episode `stats/...` columns are not written
//! (LeRobot drops them when it loads the episodes table).

use std::collections::BTreeMap;
use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow_array::builder::{BinaryBuilder, StringBuilder};
use arrow_array::{
    ArrayRef, FixedSizeListArray, Float32Array, Int64Array, ListArray, RecordBatch, StringArray,
    StructArray,
};
use arrow_schema::{DataType, Field, Fields, Schema};
use parquet::arrow::ArrowWriter;
use parquet::basic::Compression;
use parquet::file::properties::WriterProperties;
use serde_json::{json, Value};

use crate::error::{io_err, DatasetError, Result};
use crate::stats::{
    aggregate_incremental, episode_feature_stats, lerobot_sample_indices, FeatureStats, Precision,
};
use atvla_types::RgbImage;

/// `DEFAULT_CHUNK_SIZE`, `DEFAULT_DATA_FILE_SIZE_IN_MB`, `DEFAULT_VIDEO_FILE_SIZE_IN_MB`.
const CHUNKS_SIZE: usize = 1000;
const DATA_FILE_MB: usize = 100;
const VIDEO_FILE_MB: usize = 200;
const DATA_PATH: &str = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet";

/// One feature a writer records.
#[derive(Debug, Clone)]
pub enum FeatureSpec {
    /// An RGB camera stored as PNG, `height`×`width`.
    Image { height: usize, width: usize },
    /// A float32 vector (`observation.state`, `action`), with optional per-component names.
    Vector {
        dim: usize,
        names: Option<Vec<String>>,
    },
}

#[derive(Debug, Clone)]
pub struct WriterConfig {
    pub fps: u32,
    pub robot_type: Option<String>,
    /// Feature key → spec, e.g. `observation.images.image`, `observation.state`, `action`.
    pub features: BTreeMap<String, FeatureSpec>,
}

/// One recorded frame: every configured feature and the task string.
#[derive(Debug, Clone, Default)]
pub struct Frame {
    pub images: BTreeMap<String, RgbImage>,
    pub vectors: BTreeMap<String, Vec<f32>>,
    pub task: String,
}

struct EpisodeRow {
    index: i64,
    tasks: Vec<String>,
    length: i64,
    chunk: i64,
    file: i64,
    from: i64,
    to: i64,
}

pub struct DatasetWriter {
    root: PathBuf,
    cfg: WriterConfig,
    schema: Arc<Schema>,
    tasks: Vec<String>,
    episodes: Vec<EpisodeRow>,
    buffer: Vec<Frame>,
    writer: Option<ArrowWriter<File>>,
    file_pos: (i64, i64),
    total_frames: i64,
    stats: BTreeMap<String, Vec<FeatureStats>>,
}

fn werr(path: &Path, e: impl std::fmt::Display) -> DatasetError {
    DatasetError::Write {
        path: path.to_owned(),
        msg: e.to_string(),
    }
}

impl DatasetWriter {
    /// Starts a dataset in `root`, which must not exist or be empty.
    pub fn create(root: impl AsRef<Path>, cfg: WriterConfig) -> Result<Self> {
        let root = root.as_ref().to_owned();
        if root.exists()
            && std::fs::read_dir(&root)
                .map_err(io_err(&root))?
                .next()
                .is_some()
        {
            return Err(werr(&root, "directory exists and is not empty"));
        }
        if cfg.fps == 0 {
            return Err(werr(&root, "fps must be positive"));
        }
        for k in crate::info::DEFAULT_FEATURES {
            if cfg.features.contains_key(k) {
                return Err(werr(
                    &root,
                    format!("`{k}` is written by the writer itself"),
                ));
            }
        }
        std::fs::create_dir_all(root.join("meta")).map_err(io_err(&root))?;
        let schema = Arc::new(data_schema(&cfg));
        Ok(Self {
            root,
            cfg,
            schema,
            tasks: Vec::new(),
            episodes: Vec::new(),
            buffer: Vec::new(),
            writer: None,
            file_pos: (0, 0),
            total_frames: 0,
            stats: BTreeMap::new(),
        })
    }

    /// Buffers a frame of the current episode after checking it against the config.
    pub fn add_frame(&mut self, frame: Frame) -> Result<()> {
        let at = self.buffer.len();
        let bad = |msg: String| DatasetError::Write {
            path: self.root.clone(),
            msg: format!("frame {at}: {msg}"),
        };
        for (k, spec) in &self.cfg.features {
            match spec {
                FeatureSpec::Image { height, width } => {
                    let img = frame
                        .images
                        .get(k)
                        .ok_or_else(|| bad(format!("missing image `{k}`")))?;
                    if (img.height, img.width) != (*height, *width)
                        || img.data.len() != height * width * 3
                    {
                        return Err(bad(format!(
                            "image `{k}` is {}x{}x3 ({} bytes), expected {height}x{width}x3",
                            img.height,
                            img.width,
                            img.data.len()
                        )));
                    }
                }
                FeatureSpec::Vector { dim, .. } => {
                    let v = frame
                        .vectors
                        .get(k)
                        .ok_or_else(|| bad(format!("missing vector `{k}`")))?;
                    if v.len() != *dim {
                        return Err(bad(format!("`{k}` has {} values, expected {dim}", v.len())));
                    }
                }
            }
        }
        let extra = frame
            .images
            .keys()
            .chain(frame.vectors.keys())
            .find(|k| !self.cfg.features.contains_key(*k));
        if let Some(k) = extra {
            return Err(bad(format!("`{k}` is not a configured feature")));
        }
        if frame.task.is_empty() {
            return Err(bad("empty task".into()));
        }
        self.buffer.push(frame);
        Ok(())
    }

    /// Writes the buffered frames as one episode (one row group).
    pub fn save_episode(&mut self) -> Result<()> {
        if self.buffer.is_empty() {
            return Err(werr(&self.root, "save_episode with no frames"));
        }
        let frames = std::mem::take(&mut self.buffer);
        let ep = self.episodes.len() as i64;
        let n = frames.len();
        let task_idx: Vec<i64> = frames.iter().map(|f| self.task_index(&f.task)).collect();
        let mut ep_tasks: Vec<String> = Vec::new();
        for f in &frames {
            if !ep_tasks.contains(&f.task) {
                ep_tasks.push(f.task.clone());
            }
        }
        self.episode_stats(&frames, &task_idx, ep);
        let batch = self.batch(&frames, &task_idx, ep)?;
        // Roll to a new file once this one is past the size limit (`update_chunk_file_indices`).
        if let Some(w) = &self.writer {
            if w.bytes_written() >= DATA_FILE_MB * 1024 * 1024 {
                self.close_file()?;
                let (c, f) = self.file_pos;
                self.file_pos = if f as usize == CHUNKS_SIZE - 1 {
                    (c + 1, 0)
                } else {
                    (c, f + 1)
                };
            }
        }
        if self.writer.is_none() {
            let path = self.data_path(self.file_pos);
            std::fs::create_dir_all(path.parent().unwrap_or(&self.root)).map_err(io_err(&path))?;
            let file = File::create(&path).map_err(io_err(&path))?;
            let props = WriterProperties::builder()
                .set_compression(Compression::SNAPPY)
                .build();
            self.writer = Some(
                ArrowWriter::try_new(file, self.schema.clone(), Some(props))
                    .map_err(|e| werr(&path, e))?,
            );
        }
        let path = self.data_path(self.file_pos);
        if let Some(w) = self.writer.as_mut() {
            w.write(&batch).map_err(|e| werr(&path, e))?;
            w.flush().map_err(|e| werr(&path, e))?;
        }
        self.episodes.push(EpisodeRow {
            index: ep,
            tasks: ep_tasks,
            length: n as i64,
            chunk: self.file_pos.0,
            file: self.file_pos.1,
            from: self.total_frames,
            to: self.total_frames + n as i64,
        });
        self.total_frames += n as i64;
        Ok(())
    }

    /// Closes the data file and writes the metadata; the dataset is readable only after this.
    pub fn finalize(mut self) -> Result<PathBuf> {
        if !self.buffer.is_empty() {
            return Err(werr(
                &self.root,
                format!(
                    "{} frames added after the last save_episode",
                    self.buffer.len()
                ),
            ));
        }
        self.close_file()?;
        self.write_tasks()?;
        self.write_episodes()?;
        let stats: serde_json::Map<String, Value> = self
            .stats
            .iter()
            .filter_map(|(k, v)| {
                let image = matches!(self.cfg.features.get(k), Some(FeatureSpec::Image { .. }));
                aggregate_incremental(v).map(|s| (k.clone(), s.to_json(image)))
            })
            .collect();
        write_json(&self.root.join("meta/stats.json"), &Value::Object(stats))?;
        write_json(&self.root.join("meta/info.json"), &self.info_json())?;
        Ok(self.root)
    }

    fn task_index(&mut self, task: &str) -> i64 {
        match self.tasks.iter().position(|t| t == task) {
            Some(i) => i as i64,
            None => {
                self.tasks.push(task.to_owned());
                self.tasks.len() as i64 - 1
            }
        }
    }

    fn data_path(&self, (c, f): (i64, i64)) -> PathBuf {
        self.root
            .join(format!("data/chunk-{c:03}/file-{f:03}.parquet"))
    }

    fn close_file(&mut self) -> Result<()> {
        if let Some(w) = self.writer.take() {
            let path = self.data_path(self.file_pos);
            w.close().map_err(|e| werr(&path, e))?;
        }
        Ok(())
    }

    fn batch(&self, frames: &[Frame], task_idx: &[i64], ep: i64) -> Result<RecordBatch> {
        let n = frames.len();
        let mut cols: Vec<ArrayRef> = Vec::new();
        for (k, spec) in &self.cfg.features {
            match spec {
                FeatureSpec::Image { .. } => {
                    let mut bytes = BinaryBuilder::new();
                    let mut names = StringBuilder::new();
                    let imgs: Vec<&RgbImage> = frames.iter().map(|f| &f.images[k]).collect();
                    for (t, png) in encode_pngs(&imgs, &self.root)?.into_iter().enumerate() {
                        bytes.append_value(png);
                        names.append_value(format!("frame-{t:06}.png"));
                    }
                    cols.push(Arc::new(StructArray::new(
                        image_fields(),
                        vec![Arc::new(bytes.finish()), Arc::new(names.finish())],
                        None,
                    )));
                }
                FeatureSpec::Vector { dim, .. } => {
                    let vals: Vec<f32> = frames
                        .iter()
                        .flat_map(|f| f.vectors[k].iter().copied())
                        .collect();
                    let item = Arc::new(Field::new("element", DataType::Float32, true));
                    let arr = FixedSizeListArray::try_new(
                        item,
                        *dim as i32,
                        Arc::new(Float32Array::from(vals)),
                        None,
                    )
                    .map_err(|e| werr(&self.root, e))?;
                    cols.push(Arc::new(arr));
                }
            }
        }
        let from = self.total_frames;
        let fps = self.cfg.fps as f64;
        cols.push(Arc::new(Float32Array::from(
            (0..n).map(|t| (t as f64 / fps) as f32).collect::<Vec<_>>(),
        )));
        cols.push(Arc::new(Int64Array::from(
            (0..n as i64).collect::<Vec<_>>(),
        )));
        cols.push(Arc::new(Int64Array::from(vec![ep; n])));
        cols.push(Arc::new(Int64Array::from(
            (from..from + n as i64).collect::<Vec<_>>(),
        )));
        cols.push(Arc::new(Int64Array::from(task_idx.to_vec())));
        RecordBatch::try_new(self.schema.clone(), cols).map_err(|e| werr(&self.root, e))
    }

    /// Per-episode statistics as `compute_episode_stats` computes them while recording.
    fn episode_stats(&mut self, frames: &[Frame], task_idx: &[i64], ep: i64) {
        let n = frames.len();
        let fps = self.cfg.fps as f64;
        for (k, spec) in &self.cfg.features {
            let st = match spec {
                FeatureSpec::Image { .. } => {
                    let picks = lerobot_sample_indices(n);
                    let px: Vec<f64> = picks
                        .iter()
                        .flat_map(|&i| frames[i].images[k].data.iter().map(|&v| v as f64))
                        .collect();
                    episode_feature_stats(&px, 3, picks.len() as u64, Precision::F32)
                        .scaled_for_image()
                }
                FeatureSpec::Vector { dim, .. } => {
                    let v: Vec<f64> = frames
                        .iter()
                        .flat_map(|f| f.vectors[k].iter().map(|&x| x as f64))
                        .collect();
                    episode_feature_stats(&v, *dim, n as u64, Precision::F32)
                }
            };
            self.stats.entry(k.clone()).or_default().push(st);
        }
        let from = self.total_frames;
        let cols: [(&str, Vec<f64>); 5] = [
            ("timestamp", (0..n).map(|t| t as f64 / fps).collect()),
            ("frame_index", (0..n).map(|t| t as f64).collect()),
            ("episode_index", vec![ep as f64; n]),
            ("index", (0..n).map(|t| (from + t as i64) as f64).collect()),
            ("task_index", task_idx.iter().map(|&t| t as f64).collect()),
        ];
        for (k, v) in cols {
            self.stats
                .entry(k.to_owned())
                .or_default()
                .push(episode_feature_stats(&v, 1, n as u64, Precision::F64));
        }
    }

    fn write_tasks(&self) -> Result<()> {
        let path = self.root.join("meta/tasks.parquet");
        let schema = Schema::new(vec![
            Field::new("task_index", DataType::Int64, true),
            Field::new("task", DataType::Utf8, true),
        ])
        .with_metadata(std::collections::HashMap::from([(
            "pandas".to_owned(),
            PANDAS_TASKS.to_owned(),
        )]));
        let batch = RecordBatch::try_new(
            Arc::new(schema),
            vec![
                Arc::new(Int64Array::from(
                    (0..self.tasks.len() as i64).collect::<Vec<_>>(),
                )),
                Arc::new(StringArray::from(self.tasks.clone())),
            ],
        )
        .map_err(|e| werr(&path, e))?;
        write_parquet(&path, &batch)
    }

    fn write_episodes(&self) -> Result<()> {
        let path = self.root.join("meta/episodes/chunk-000/file-000.parquet");
        let e = &self.episodes;
        let i64s = |f: &dyn Fn(&EpisodeRow) -> i64| -> ArrayRef {
            Arc::new(Int64Array::from(e.iter().map(f).collect::<Vec<_>>()))
        };
        let mut tasks = arrow_array::builder::ListBuilder::new(StringBuilder::new())
            .with_field(Field::new("element", DataType::Utf8, true));
        for row in e {
            for t in &row.tasks {
                tasks.values().append_value(t);
            }
            tasks.append(true);
        }
        let tasks: ListArray = tasks.finish();
        let names = [
            "episode_index",
            "tasks",
            "length",
            "data/chunk_index",
            "data/file_index",
            "dataset_from_index",
            "dataset_to_index",
            "meta/episodes/chunk_index",
            "meta/episodes/file_index",
        ];
        let cols: Vec<ArrayRef> = vec![
            i64s(&|r| r.index),
            Arc::new(tasks),
            i64s(&|r| r.length),
            i64s(&|r| r.chunk),
            i64s(&|r| r.file),
            i64s(&|r| r.from),
            i64s(&|r| r.to),
            i64s(&|_| 0),
            i64s(&|_| 0),
        ];
        let fields: Vec<Field> = names
            .iter()
            .zip(&cols)
            .map(|(n, c)| Field::new(*n, c.data_type().clone(), true))
            .collect();
        let batch = RecordBatch::try_new(Arc::new(Schema::new(fields)), cols)
            .map_err(|e| werr(&path, e))?;
        write_parquet(&path, &batch)
    }

    fn info_json(&self) -> Value {
        let mut features = serde_json::Map::new();
        for (k, spec) in &self.cfg.features {
            features.insert(
                k.clone(),
                match spec {
                    FeatureSpec::Image { height, width } => {
                        json!({"dtype": "image", "shape": [height, width, 3], "names": ["height", "width", "channels"]})
                    }
                    FeatureSpec::Vector { dim, names } => json!({"dtype": "float32", "shape": [dim], "names": names}),
                },
            );
        }
        features.insert(
            "timestamp".into(),
            json!({"dtype": "float32", "shape": [1], "names": null}),
        );
        for k in ["frame_index", "episode_index", "index", "task_index"] {
            features.insert(
                k.into(),
                json!({"dtype": "int64", "shape": [1], "names": null}),
            );
        }
        json!({
            "codebase_version": "v3.0",
            "fps": self.cfg.fps,
            "features": features,
            "total_episodes": self.episodes.len(),
            "total_frames": self.total_frames,
            "total_tasks": self.tasks.len(),
            "chunks_size": CHUNKS_SIZE,
            "data_files_size_in_mb": DATA_FILE_MB,
            "video_files_size_in_mb": VIDEO_FILE_MB,
            "data_path": DATA_PATH,
            "video_path": null,
            "robot_type": self.cfg.robot_type,
            "splits": {"train": format!("0:{}", self.episodes.len())},
        })
    }
}

/// The pandas metadata of LeRobot's tasks table: `task` is the DataFrame index.
const PANDAS_TASKS: &str = r#"{"index_columns": ["task"], "column_indexes": [{"name": null, "field_name": null, "pandas_type": "unicode", "numpy_type": "object", "metadata": {"encoding": "UTF-8"}}], "columns": [{"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64", "metadata": null}, {"name": "task", "field_name": "task", "pandas_type": "unicode", "numpy_type": "object", "metadata": null}], "attributes": {}, "creator": {"library": "atvla-dataset", "version": "0.1.0"}, "pandas_version": "2.3.3"}"#;

fn image_fields() -> Fields {
    Fields::from(vec![
        Field::new("bytes", DataType::Binary, true),
        Field::new("path", DataType::Utf8, true),
    ])
}

/// The data schema, with the HF `datasets` features LeRobot writes in the `huggingface` key.
fn data_schema(cfg: &WriterConfig) -> Schema {
    let mut fields = Vec::new();
    let mut hf = serde_json::Map::new();
    for (k, spec) in &cfg.features {
        match spec {
            FeatureSpec::Image { .. } => {
                fields.push(Field::new(k, DataType::Struct(image_fields()), true));
                hf.insert(k.clone(), json!({"_type": "Image"}));
            }
            FeatureSpec::Vector { dim, .. } => {
                let item = Arc::new(Field::new("element", DataType::Float32, true));
                fields.push(Field::new(
                    k,
                    DataType::FixedSizeList(item, *dim as i32),
                    true,
                ));
                hf.insert(k.clone(), json!({"feature": {"dtype": "float32", "_type": "Value"}, "length": dim, "_type": "List"}));
            }
        }
    }
    fields.push(Field::new("timestamp", DataType::Float32, true));
    hf.insert(
        "timestamp".into(),
        json!({"dtype": "float32", "_type": "Value"}),
    );
    for k in ["frame_index", "episode_index", "index", "task_index"] {
        fields.push(Field::new(k, DataType::Int64, true));
        hf.insert(k.into(), json!({"dtype": "int64", "_type": "Value"}));
    }
    let meta = json!({"info": {"features": hf}}).to_string();
    Schema::new(fields).with_metadata(std::collections::HashMap::from([(
        "huggingface".to_owned(),
        meta,
    )]))
}

/// One lossless PNG per image, encoded on every core (order kept). Fast deflate: the frames
/// are written once and read many times, and decoding does not depend on the level.
fn encode_pngs(imgs: &[&RgbImage], root: &Path) -> Result<Vec<Vec<u8>>> {
    let threads = std::thread::available_parallelism().map_or(1, |n| n.get());
    let per = imgs.len().div_ceil(threads).max(1);
    std::thread::scope(|s| {
        let handles: Vec<_> = imgs
            .chunks(per)
            .map(|part| {
                s.spawn(move || part.iter().map(|i| encode_png(i, root)).collect::<Vec<_>>())
            })
            .collect();
        let mut out = Vec::with_capacity(imgs.len());
        for h in handles {
            let part = h
                .join()
                .map_err(|_| werr(root, "a PNG encoding thread panicked"))?;
            for png in part {
                out.push(png?);
            }
        }
        Ok(out)
    })
}

fn encode_png(img: &RgbImage, root: &Path) -> Result<Vec<u8>> {
    use image::codecs::png::{CompressionType, FilterType, PngEncoder};
    use image::ImageEncoder;
    if img.data.len() != img.width * img.height * 3 {
        return Err(werr(root, "image buffer does not match its size"));
    }
    let mut out = Vec::new();
    PngEncoder::new_with_quality(&mut out, CompressionType::Fast, FilterType::Sub)
        .write_image(
            &img.data,
            img.width as u32,
            img.height as u32,
            image::ExtendedColorType::Rgb8,
        )
        .map_err(|e| werr(root, e))?;
    Ok(out)
}

fn write_parquet(path: &Path, batch: &RecordBatch) -> Result<()> {
    std::fs::create_dir_all(path.parent().unwrap_or(Path::new("."))).map_err(io_err(path))?;
    let file = File::create(path).map_err(io_err(path))?;
    let props = WriterProperties::builder()
        .set_compression(Compression::SNAPPY)
        .build();
    let mut w =
        ArrowWriter::try_new(file, batch.schema(), Some(props)).map_err(|e| werr(path, e))?;
    w.write(batch).map_err(|e| werr(path, e))?;
    w.close().map_err(|e| werr(path, e))?;
    Ok(())
}

fn write_json(path: &Path, v: &Value) -> Result<()> {
    let text = serde_json::to_string_pretty(v).map_err(|e| werr(path, e))?;
    std::fs::write(path, text).map_err(io_err(path))
}

/// Rewrites every frame of `ds` (PNG or video cameras) into a new v3.0 PNG dataset at `out`.
pub fn rewrite(ds: &crate::LeRobotDataset, out: &Path) -> Result<PathBuf> {
    let mut features = BTreeMap::new();
    for (k, f) in &ds.info.features {
        if let Some(hwc) = f.hwc() {
            features.insert(
                k.clone(),
                FeatureSpec::Image {
                    height: hwc.height,
                    width: hwc.width,
                },
            );
        } else if let Some((dim, _)) = ds.vectors.get(k) {
            let names = f.names.as_array().map(|a| {
                a.iter()
                    .filter_map(|v| v.as_str().map(str::to_owned))
                    .collect()
            });
            features.insert(k.clone(), FeatureSpec::Vector { dim: *dim, names });
        }
    }
    let fps = ds.fps().round() as u32;
    let mut w = DatasetWriter::create(
        out,
        WriterConfig {
            fps,
            robot_type: ds.info.robot_type.clone(),
            features,
        },
    )?;
    let spec = crate::SampleSpec::default();
    for ep in &ds.episodes {
        for r in ep.from..ep.to {
            let s = ds.get(r as usize, &spec)?;
            let images = s
                .images
                .into_iter()
                .filter_map(|(k, mut v)| v.pop().map(|i| (k, i)))
                .collect();
            let vectors = s.values.into_iter().map(|(k, v)| (k, v.data)).collect();
            w.add_frame(Frame {
                images,
                vectors,
                task: s.task,
            })?;
        }
        w.save_episode()?;
    }
    w.finalize()
}

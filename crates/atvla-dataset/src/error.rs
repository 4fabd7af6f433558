//! One error type for the crate: every variant names the file and, where it applies, the
//! episode, frame, camera or column that was wrong, so bad data is reported before training.

use std::path::PathBuf;

#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: invalid JSON: {source}")]
    Json {
        path: PathBuf,
        #[source]
        source: serde_json::Error,
    },
    /// `meta/info.json` is malformed or does not match the files next to it.
    #[error("{path}: {msg}")]
    Info { path: PathBuf, msg: String },
    /// A parquet file cannot be read (truncated, no footer, not parquet).
    #[error("{path}: unreadable parquet file: {msg}")]
    Parquet { path: PathBuf, msg: String },
    /// A column is missing or has a type or width other than info.json declares.
    #[error("{path}: column `{column}`: {msg}")]
    Column {
        path: PathBuf,
        column: String,
        msg: String,
    },
    #[error("episode {episode}: {msg}")]
    Episode { episode: i64, msg: String },
    #[error("video file {path} is missing (camera `{key}`, episode {episode})")]
    MissingVideo {
        path: PathBuf,
        key: String,
        episode: i64,
    },
    /// LeRobot's `FrameTimestampError`: no decoded frame within `tolerance_s` of a query time.
    #[error(
        "{path}: camera `{key}`, episode {episode}: no frame within {tolerance_s} s of t = {query} s (nearest decoded frame at {nearest} s)"
    )]
    FrameTimestamp {
        path: PathBuf,
        key: String,
        episode: i64,
        query: f64,
        nearest: f64,
        tolerance_s: f64,
    },
    #[error("{path}: ffmpeg: {msg}")]
    Video { path: PathBuf, msg: String },
    #[error("{path}: frame {index}, camera `{key}`: {msg}")]
    Image {
        path: PathBuf,
        index: i64,
        key: String,
        msg: String,
    },
    #[error("index {index} is out of range: the dataset has {len} frames")]
    IndexOutOfRange { index: usize, len: usize },
    #[error("feature `{0}` is not in the dataset")]
    UnknownFeature(String),
    /// `delta_timestamps` that are not whole frames (LeRobot's `check_delta_timestamps`).
    #[error("delta timestamp {delta} s of `{key}` is not a whole number of frames at {fps} fps (tolerance {tolerance_s} s)")]
    DeltaTimestamp {
        key: String,
        delta: f64,
        fps: f64,
        tolerance_s: f64,
    },
    #[error("boxes {path}: {msg}")]
    Boxes { path: PathBuf, msg: String },
    #[error("writing {path}: {msg}")]
    Write { path: PathBuf, msg: String },
    #[error("{0}")]
    Invalid(String),
}

pub type Result<T> = std::result::Result<T, DatasetError>;

pub(crate) fn io_err(path: impl Into<PathBuf>) -> impl FnOnce(std::io::Error) -> DatasetError {
    let path = path.into();
    move |source| DatasetError::Io { path, source }
}

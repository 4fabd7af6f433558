//! What can stop a training run, each naming the file, key or step at fault.

/// A training error.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    #[error(transparent)]
    Model(#[from] atvla::Error),
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
    #[error("dataset: {0}")]
    Dataset(#[from] atvla_dataset::DatasetError),
    #[error("calibration: {0}")]
    Calibration(#[from] atvla::policy::calibrate::CalibrationError),
    #[error("embodiment: {0}")]
    Embodiment(#[from] atvla_embodiment::EmbodimentError),
    #[error("i/o error on {path}: {source}")]
    Io {
        path: String,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: {msg}")]
    File { path: String, msg: String },
    #[error("training configuration: {0}")]
    Config(String),
    /// The dataset and the model (or embodiment) do not fit together.
    #[error("dataset and model do not fit: {0}")]
    Mismatch(String),
    /// A resume found a run that is not this one.
    #[error("cannot resume: {0}")]
    Resume(String),
}

pub type Result<T> = std::result::Result<T, TrainError>;

impl TrainError {
    pub fn io(path: &std::path::Path, source: std::io::Error) -> Self {
        TrainError::Io {
            path: path.display().to_string(),
            source,
        }
    }

    pub fn file(path: &std::path::Path, msg: impl Into<String>) -> Self {
        TrainError::File {
            path: path.display().to_string(),
            msg: msg.into(),
        }
    }
}

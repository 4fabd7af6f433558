//! The one error of evaluation: what stops an offline evaluation, a calibration, a closed-loop
//! run or the report, with the file or the step it concerns.

use std::path::Path;

#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error(transparent)]
    Model(#[from] atvla::Error),
    /// The data pipeline shared with training (held-out rows, batches, the run's config).
    #[error(transparent)]
    Train(#[from] atvla_train::TrainError),
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
    #[error(transparent)]
    Sim(#[from] atvla_sim::SimError),
    #[error("dataset: {0}")]
    Dataset(#[from] atvla_dataset::DatasetError),
    #[error("embodiment: {0}")]
    Embodiment(String),
    #[error("image: {0}")]
    Image(#[from] atvla::data::image::ImageOpsError),
    #[error("calibration: {0}")]
    Calibration(#[from] atvla::policy::calibrate::CalibrationError),
    #[error("i/o error on {path}: {source}")]
    Io {
        path: String,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: {msg}")]
    File { path: String, msg: String },
    /// An argument or setting out of range.
    #[error("{0}")]
    Config(String),
    /// The dataset, the policy and the embodiment do not fit together.
    #[error("{0}")]
    Mismatch(String),
    /// A file system or JSON error of a step that says what it was doing ([`Context`]).
    #[error("{0}")]
    Other(String),
    /// What was being done when `cause` happened (the report's steps, a row's evaluation).
    #[error("{what}: {cause}")]
    Context { what: String, cause: Box<Error> },
}

pub type Result<T> = std::result::Result<T, Error>;

impl Error {
    pub fn io(path: &Path, source: std::io::Error) -> Self {
        Error::Io {
            path: path.display().to_string(),
            source,
        }
    }

    pub fn file(path: &Path, msg: impl Into<String>) -> Self {
        Error::File {
            path: path.display().to_string(),
            msg: msg.into(),
        }
    }
}

impl From<std::io::Error> for Error {
    fn from(e: std::io::Error) -> Self {
        Error::Other(e.to_string())
    }
}

impl From<serde_json::Error> for Error {
    fn from(e: serde_json::Error) -> Self {
        Error::Other(e.to_string())
    }
}

impl From<image::ImageError> for Error {
    fn from(e: image::ImageError) -> Self {
        Error::Other(e.to_string())
    }
}

impl From<atvla_types::ShapeError> for Error {
    fn from(e: atvla_types::ShapeError) -> Self {
        Error::Image(e.into())
    }
}

impl From<atvla_embodiment::EmbodimentError> for Error {
    fn from(e: atvla_embodiment::EmbodimentError) -> Self {
        Error::Embodiment(e.to_string())
    }
}

impl From<atvla_embodiment::StateError> for Error {
    fn from(e: atvla_embodiment::StateError) -> Self {
        Error::Embodiment(e.to_string())
    }
}

impl From<atvla_embodiment::policy_dir::PolicyDirError> for Error {
    fn from(e: atvla_embodiment::policy_dir::PolicyDirError) -> Self {
        Error::Model(e.into())
    }
}

/// Says what was being done when an error happened, as `anyhow::Context` does at the edges.
pub trait Context<T> {
    fn context(self, what: impl Into<String>) -> Result<T>;
    fn with_context<S: Into<String>>(self, what: impl FnOnce() -> S) -> Result<T>;
}

impl<T, E: Into<Error>> Context<T> for std::result::Result<T, E> {
    fn context(self, what: impl Into<String>) -> Result<T> {
        self.map_err(|e| Error::Context {
            what: what.into(),
            cause: Box::new(e.into()),
        })
    }

    fn with_context<S: Into<String>>(self, what: impl FnOnce() -> S) -> Result<T> {
        self.map_err(|e| Error::Context {
            what: what().into(),
            cause: Box::new(e.into()),
        })
    }
}

/// `std::fs::write` with the path in the error.
pub(crate) fn write(path: &Path, bytes: impl AsRef<[u8]>) -> Result<()> {
    std::fs::write(path, bytes).map_err(|e| Error::io(path, e))
}

/// `std::fs::create_dir_all` with the path in the error.
pub(crate) fn create_dir(path: &Path) -> Result<()> {
    std::fs::create_dir_all(path).map_err(|e| Error::io(path, e))
}

/// Returns a [`Error::Config`] from the enclosing function (`anyhow::bail!` of the library).
macro_rules! fail {
    ($($t:tt)*) => {
        return Err($crate::error::Error::Config(format!($($t)*)))
    };
}
pub(crate) use fail;

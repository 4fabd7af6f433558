//! Library error type: every failure names what was wrong.

use thiserror::Error;

#[derive(Debug, Error)]
pub enum Error {
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
    #[error("i/o error on {path}: {source}")]
    Io {
        path: String,
        #[source]
        source: std::io::Error,
    },
    #[error("invalid JSON in {path}: {source}")]
    Json {
        path: String,
        #[source]
        source: serde_json::Error,
    },
    #[error("checkpoint {path}: missing tensor `{name}`")]
    MissingTensor { path: String, name: String },
    #[error("checkpoint {path}: tensor `{name}` has shape {got:?}, expected {expected:?}")]
    ShapeMismatch {
        path: String,
        name: String,
        expected: Vec<usize>,
        got: Vec<usize>,
    },
    #[error("checkpoint {path}: {msg}")]
    Checkpoint { path: String, msg: String },
    #[error("invalid configuration: {0}")]
    Config(String),
    #[error("invalid input: {0}")]
    Input(String),
    /// A failure inside the model or the policy (not the caller's input).
    #[error("internal: {0}")]
    Internal(String),
    #[error("tokenizer: {0}")]
    Tokenizer(String),
    #[error("image: {0}")]
    Image(#[from] crate::data::image::ImageOpsError),
    /// An embodiment spec that does not load or does not fit (`policy::open`).
    #[error(transparent)]
    Embodiment(#[from] atvla_embodiment::EmbodimentError),
    /// A policy directory whose description does not hold together, or whose training stats
    /// differ from those a command would use (`policy::open`).
    #[error(transparent)]
    PolicyDir(#[from] atvla_embodiment::policy_dir::PolicyDirError),
}

pub type Result<T> = std::result::Result<T, Error>;

// Public: the training crate's optimiser, parameters and step report model errors in these terms.
impl Error {
    pub fn input(msg: impl Into<String>) -> Self {
        Error::Input(msg.into())
    }
    pub fn config(msg: impl Into<String>) -> Self {
        Error::Config(msg.into())
    }
    pub fn internal(msg: impl Into<String>) -> Self {
        Error::Internal(msg.into())
    }
}

impl From<atvla_types::ShapeError> for Error {
    fn from(e: atvla_types::ShapeError) -> Self {
        Error::Image(e.into())
    }
}

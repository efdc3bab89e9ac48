//! Typed errors of the model crate. Each names what was wrong (tensor, file, field).

use std::path::PathBuf;

#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
    #[error(transparent)]
    Uaor(#[from] uaor::Error),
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
    #[error("config: {0}")]
    Config(String),
    #[error("missing tensor `{name}` (expected shape {expected:?})")]
    MissingTensor { name: String, expected: Vec<usize> },
    /// A layer the config builds that the weights end before (strict weights).
    #[error("missing tensor `{name}` (expected shape {expected:?}): weights hold layers {held}, config.json says {configured}")]
    MissingLayers { name: String, expected: Vec<usize>, held: String, configured: usize },
    /// Tensors of a checkpoint that the model its config describes never reads (strict weights).
    #[error("checkpoint {path}: {summary} (allow_unused_weights = true loads it anyway, for a deliberately truncated model)")]
    UnusedTensors { path: PathBuf, summary: String },
    #[error("tensor `{name}`: expected shape {expected:?}, found {found:?}")]
    ShapeMismatch { name: String, expected: Vec<usize>, found: Vec<usize> },
    #[error("checkpoint {path}: {message}")]
    Checkpoint { path: PathBuf, message: String },
    #[error("tokenizer has no token `{token}`")]
    MissingToken { token: String },
    #[error("invalid input `{field}`: {message}")]
    InvalidInput { field: String, message: String },
    /// A family's load failing, with the directory and the family it was read as.
    #[error("loading {family} from {}", path.display())]
    Load {
        family: &'static str,
        path: PathBuf,
        #[source]
        source: Box<Error>,
    },
}

pub type Result<T> = std::result::Result<T, Error>;

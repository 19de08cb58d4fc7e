//! What loading or running the Stable Diffusion networks fails with (every part returns it).

use std::path::PathBuf;

#[derive(Debug, thiserror::Error)]
pub enum SdError {
    #[error("{path}: {message}")]
    File { path: PathBuf, message: String },
    #[error("{path}: field '{key}': {message}")]
    Config { path: PathBuf, key: String, message: String },
    #[error("{path}: no tensor '{key}' (the weights do not match the config, or are of another model)")]
    MissingKey { path: PathBuf, key: String },
    #[error(
        "{path}: tensor '{key}' is not used by this model (the weights do not match the config, or are of another model)"
    )]
    UnexpectedKey { path: PathBuf, key: String },
    #[error("{path}: tensor '{key}' has shape {found:?}, the config needs {expected:?}")]
    Shape { path: PathBuf, key: String, expected: Vec<usize>, found: Vec<usize> },
    #[error("{0}")]
    Unsupported(String),
    #[error(transparent)]
    Schedule(#[from] crate::pipeline::morph::diffusion::scheduler::ScheduleError),
}

//! What stage 3 fails with (at the bottom of the folder: every part of the fit returns it).

use std::path::{Path, PathBuf};

#[derive(Debug, thiserror::Error)]
pub enum SplatError {
    #[error("{}: {message}", path.display())]
    File { path: PathBuf, message: String },
    #[error("{0}")]
    Invalid(String),
    #[error("the fit diverged at iteration {0} (non-finite loss)")]
    Diverged(usize),
    #[error("cancelled")]
    Cancelled,
    #[error("the GPU rasteriser failed: {0}")]
    Device(String),
}

impl SplatError {
    pub fn file(path: &Path, message: impl Into<String>) -> SplatError {
        SplatError::File { path: path.to_path_buf(), message: message.into() }
    }
}

//! The pipeline's stages in the app, one file each (see `app/stage.rs` for the slot they share).
//! Stage 3 (splats) is not built yet; the pipeline panel lists it as such.

pub mod flow;
pub mod morph;
pub mod refine;
pub mod views;

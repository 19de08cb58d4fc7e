//! The pipeline's stages in the app, one file each (see `app/stage.rs` for the slot they share).
//! Stages 2 (morph) and 3 (splats) are not built yet; the pipeline panel lists them as such.

pub mod flow;
pub mod refine;
pub mod views;

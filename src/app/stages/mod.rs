//! The pipeline's stages in the app, one file each (see `app/stage.rs` for the slot they share).

pub mod flow;
pub mod morph;
pub mod refine;
pub mod splats;
pub mod views;

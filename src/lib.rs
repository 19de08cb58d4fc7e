//! SRIF Studio: semantic 3D shape registration and morphing.
//!
//! Layers, each usable without the ones after it:
//! - [`geometry`]: meshes, I/O, validation, normalisation, alignment (pure computation);
//! - [`render`]: wgpu offscreen rendering (no UI);
//! - [`app`]: the egui/eframe desktop application.

pub mod app;
pub mod bench;
pub mod eval;
pub mod geometry;
pub mod pipeline;
pub mod render;

//! SRIF Studio: semantic 3D shape registration and morphing.
//!
//! Layers, bottom up; each uses only the ones before it:
//! - [`geometry`]: meshes, I/O in four formats, validation, welding (keeping the file's vertex
//!   order), normalisation, alignment, k-d tree queries, test primitives (pure computation);
//! - [`render`]: wgpu offscreen rendering of meshes and splats, cameras, read-back (no UI, no
//!   pipeline);
//! - [`pipeline`]: the method's stages (inputs, views, morph, splats, flow, refinement,
//!   registration, export), usable as a library without the app;
//! - [`eval`]: metrics (geodesics, landmark error, coverage, bijectivity), pair lists and the
//!   `srif eval` harness;
//! - [`app`]: the egui/eframe desktop application (its document, stages and job runner touch no
//!   egui; its panels do).
//!
//! The `srif` binary (`src/main.rs`, `src/cli/`) sits on top: flag parsing, one module per
//! subcommand, and the benchmarks.

pub mod app;
pub mod eval;
pub mod geometry;
pub mod pipeline;
pub mod render;

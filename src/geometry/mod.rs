//! Meshes and point clouds, their I/O, validation, normalisation and rigid alignment.
//!
//! Pure computation: nothing here knows about the GPU or the UI.

pub mod align;
pub mod geodesic;
pub mod io;
pub mod mesh;
pub mod primitives;
pub mod sampling;
pub mod spatial;
pub mod transform;
pub mod validate;

pub use mesh::{Aabb, FileOrder, Mesh, Texture, map_in_file_order};
pub use transform::Similarity;
pub use validate::{MeshReport, Warning};

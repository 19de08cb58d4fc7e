//! Inputs of the pipeline: shapes read, validated and normalised, and the aligned target.

use crate::geometry::Mesh;
use crate::geometry::io::{LoadOptions, LoadedMesh, load_mesh};
use crate::geometry::transform::{Alignment, CenterMode, NormalizedMesh};
use std::path::Path;
use std::sync::atomic::{AtomicU64, Ordering};

/// An input shape: as read, and normalised into the unit sphere.
pub struct Shape {
    pub loaded: LoadedMesh,
    pub normalized: NormalizedMesh,
    /// Changes whenever the geometry does, so the GPU copy knows when to refresh.
    pub generation: u64,
}

static GENERATION: AtomicU64 = AtomicU64::new(1);

/// Read, validate and normalise a shape (runs on a worker thread).
pub fn load_shape(path: &Path, weld: bool) -> Result<Shape, String> {
    let loaded = load_mesh(path, &LoadOptions { weld, weld_tolerance: 0.0 }).map_err(|e| e.to_string())?;
    let normalized = NormalizedMesh::new(&loaded.mesh, CenterMode::BoundingBox)
        .ok_or_else(|| format!("{}: cannot normalise (zero extent)", path.display()))?;
    Ok(Shape { loaded, normalized, generation: GENERATION.fetch_add(1, Ordering::Relaxed) })
}

impl Shape {
    /// The shape as the cameras see it: normalised, and for the target, aligned.
    pub fn aligned(&self, alignment: &Alignment) -> Mesh {
        alignment.apply_to_mesh(&self.normalized.mesh)
    }

    /// This shape's original frame from the normalised, aligned frame the stages work in
    /// (undo the alignment, then the normalisation): where results on the target go back to.
    pub(crate) fn original_from_aligned(&self, alignment: &Alignment) -> glam::Affine3A {
        self.normalized.original_from_normalized().to_affine() * alignment.to_affine().inverse()
    }
}

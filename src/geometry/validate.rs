//! Checks that turn bad input into clear errors, and odd-but-usable input into warnings.

use super::mesh::Mesh;
use serde::Serialize;
use std::collections::HashMap;

/// Something wrong with a mesh that makes it unusable.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum InvalidMesh {
    #[error("the file holds no vertices")]
    Empty,
    #[error("vertex {index} has a non-finite coordinate ({value:?})")]
    NonFinite { index: usize, value: [f32; 3] },
    #[error("face {face} refers to vertex {index}, but there are only {vertex_count} vertices")]
    FaceIndexOutOfRange { face: usize, index: i64, vertex_count: usize },
    #[error("all vertices coincide: the shape has zero extent")]
    ZeroExtent,
    #[error("{attribute} has {got} entries for {expected} vertices")]
    AttributeLength { attribute: &'static str, got: usize, expected: usize },
}

/// Something odd about a mesh that still lets it load.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub enum Warning {
    DegenerateFaces(usize),
    NonManifoldEdges(usize),
    BoundaryEdges(usize),
    UnreferencedVertices(usize),
    MultipleComponents(usize),
    PointCloud,
    Welded {
        removed: usize,
    },
    /// A loader remark (e.g. a texture that could not be read).
    Note(String),
}

impl std::fmt::Display for Warning {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Warning::DegenerateFaces(n) => write!(f, "{n} degenerate (zero-area) faces"),
            Warning::NonManifoldEdges(n) => write!(f, "{n} non-manifold edges (shared by more than two faces)"),
            Warning::BoundaryEdges(n) => write!(f, "open surface: {n} boundary edges"),
            Warning::UnreferencedVertices(n) => write!(f, "{n} vertices used by no face"),
            Warning::MultipleComponents(n) => write!(f, "{n} connected components"),
            Warning::PointCloud => write!(f, "no faces: loaded as a point cloud"),
            Warning::Welded { removed } => write!(f, "welded {removed} duplicate vertices"),
            Warning::Note(s) => write!(f, "{s}"),
        }
    }
}

/// Facts about a loaded mesh, shown in the inputs panel.
#[derive(Debug, Clone, Serialize)]
pub struct MeshReport {
    pub vertices: usize,
    pub faces: usize,
    pub components: usize,
    pub bbox_min: [f32; 3],
    pub bbox_max: [f32; 3],
    pub area: f32,
    pub has_normals: bool,
    pub has_uvs: bool,
    pub has_colors: bool,
    pub has_texture: bool,
    pub warnings: Vec<Warning>,
}

impl MeshReport {
    /// Whether loading merged duplicate vertices (so vertex indices are no longer the file's).
    pub(crate) fn was_welded(&self) -> bool {
        self.warnings.iter().any(|w| matches!(w, Warning::Welded { .. }))
    }
}

/// Hard checks: any failure makes the mesh unusable.
pub fn check(mesh: &Mesh) -> Result<(), InvalidMesh> {
    let n = mesh.positions.len();
    if n == 0 {
        return Err(InvalidMesh::Empty);
    }
    if let Some((index, p)) = mesh.positions.iter().enumerate().find(|(_, p)| !p.is_finite()) {
        return Err(InvalidMesh::NonFinite { index, value: p.to_array() });
    }
    for (face, f) in mesh.faces.iter().enumerate() {
        if let Some(&i) = f.iter().find(|&&i| i as usize >= n) {
            return Err(InvalidMesh::FaceIndexOutOfRange { face, index: i as i64, vertex_count: n });
        }
    }
    let attr = |name: &'static str, len: Option<usize>| match len {
        Some(got) if got != n => Err(InvalidMesh::AttributeLength { attribute: name, got, expected: n }),
        _ => Ok(()),
    };
    attr("normals", mesh.normals.as_ref().map(Vec::len))?;
    attr("texture coordinates", mesh.uvs.as_ref().map(Vec::len))?;
    attr("vertex colours", mesh.colors.as_ref().map(Vec::len))?;
    if let Some(bb) = mesh.bbox()
        && bb.size().max_element() <= 0.0
    {
        return Err(InvalidMesh::ZeroExtent);
    }
    Ok(())
}

/// Soft checks. Call after `check` succeeded.
pub fn report(mesh: &Mesh) -> MeshReport {
    let mut warnings = Vec::new();
    if mesh.faces.is_empty() {
        warnings.push(Warning::PointCloud);
    } else {
        let degenerate = mesh
            .faces
            .iter()
            .filter(|f| {
                let [a, b, c] = f.map(|i| mesh.positions[i as usize]);
                f[0] == f[1] || f[1] == f[2] || f[0] == f[2] || (b - a).cross(c - a).length_squared() == 0.0
            })
            .count();
        if degenerate > 0 {
            warnings.push(Warning::DegenerateFaces(degenerate));
        }
        let mut edge_faces: HashMap<(u32, u32), u32> = HashMap::with_capacity(mesh.faces.len() * 3 / 2);
        for f in &mesh.faces {
            for k in 0..3 {
                let (a, b) = (f[k], f[(k + 1) % 3]);
                *edge_faces.entry((a.min(b), a.max(b))).or_default() += 1;
            }
        }
        let non_manifold = edge_faces.values().filter(|&&c| c > 2).count();
        let boundary = edge_faces.values().filter(|&&c| c == 1).count();
        if non_manifold > 0 {
            warnings.push(Warning::NonManifoldEdges(non_manifold));
        }
        if boundary > 0 {
            warnings.push(Warning::BoundaryEdges(boundary));
        }
        let mut used = vec![false; mesh.positions.len()];
        for f in &mesh.faces {
            for &i in f {
                used[i as usize] = true;
            }
        }
        let unreferenced = used.iter().filter(|u| !**u).count();
        if unreferenced > 0 {
            warnings.push(Warning::UnreferencedVertices(unreferenced));
        }
    }
    let components = if mesh.faces.is_empty() { 1 } else { mesh.connected_components() };
    if components > 1 && !mesh.faces.is_empty() {
        warnings.push(Warning::MultipleComponents(components));
    }
    let bb = mesh.bbox().unwrap_or(super::mesh::Aabb { min: glam::Vec3::ZERO, max: glam::Vec3::ZERO });
    MeshReport {
        vertices: mesh.vertex_count(),
        faces: mesh.face_count(),
        components,
        bbox_min: bb.min.to_array(),
        bbox_max: bb.max.to_array(),
        area: mesh.area(),
        has_normals: mesh.normals.is_some(),
        has_uvs: mesh.uvs.is_some(),
        has_colors: mesh.colors.is_some(),
        has_texture: mesh.texture.is_some(),
        warnings,
    }
}

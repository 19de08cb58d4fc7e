//! What every format's reader and writer shares: the error, the format names, the load
//! options and what a load returns, and the atomic write.

use crate::geometry::mesh::{FileOrder, Mesh};
use crate::geometry::validate::{InvalidMesh, MeshReport};
use std::fs;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

/// Why a mesh could not be read or written.
#[derive(Debug, thiserror::Error)]
pub enum MeshIoError {
    #[error("{}: {source}", path.display())]
    Io { path: PathBuf, source: std::io::Error },
    #[error("{}: unknown mesh format (expected .obj, .ply, .off, .gltf or .glb)", path.display())]
    UnknownFormat { path: PathBuf },
    #[error("{}: not a valid {format} file: {message}", path.display())]
    Parse { path: PathBuf, format: &'static str, message: String },
    #[error("{}: {problem}", path.display())]
    Invalid { path: PathBuf, problem: InvalidMesh },
    #[error("{}: cannot write {format}: {message}", path.display())]
    Write { path: PathBuf, format: &'static str, message: String },
}

impl MeshIoError {
    pub fn path(&self) -> &Path {
        match self {
            MeshIoError::Io { path, .. }
            | MeshIoError::UnknownFormat { path }
            | MeshIoError::Parse { path, .. }
            | MeshIoError::Invalid { path, .. }
            | MeshIoError::Write { path, .. } => path,
        }
    }
}

/// Mesh file formats this crate reads and writes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Format {
    Obj,
    Ply,
    Off,
    Gltf,
    Glb,
}

impl Format {
    pub fn name(self) -> &'static str {
        match self {
            Format::Obj => "OBJ",
            Format::Ply => "PLY",
            Format::Off => "OFF",
            Format::Gltf => "glTF",
            Format::Glb => "GLB",
        }
    }
    pub(super) fn from_extension(path: &Path) -> Option<Format> {
        let ext = path.extension()?.to_str()?.to_ascii_lowercase();
        Some(match ext.as_str() {
            "obj" => Format::Obj,
            "ply" => Format::Ply,
            "off" => Format::Off,
            "gltf" => Format::Gltf,
            "glb" => Format::Glb,
            _ => return None,
        })
    }
    /// Guess from the first bytes, for files with a missing or odd extension.
    pub(super) fn sniff(head: &[u8]) -> Option<Format> {
        if head.starts_with(b"ply") {
            Some(Format::Ply)
        } else if head.starts_with(b"glTF") {
            Some(Format::Glb)
        } else if head.starts_with(b"OFF") || head.starts_with(b"COFF") || head.starts_with(b"NOFF") {
            Some(Format::Off)
        } else {
            None
        }
    }
}

/// Options for [`load_mesh`].
#[derive(Clone, Copy, Debug)]
pub struct LoadOptions {
    /// Merge vertices with identical positions (OBJ files split vertices at UV seams).
    pub weld: bool,
    /// Distance under which welded vertices merge; 0 merges only identical positions.
    pub weld_tolerance: f32,
}

impl Default for LoadOptions {
    fn default() -> Self {
        LoadOptions { weld: false, weld_tolerance: 0.0 }
    }
}

/// A mesh read from disk, with what was noticed about it.
#[derive(Clone, Debug)]
pub struct LoadedMesh {
    pub path: PathBuf,
    pub format: Format,
    pub mesh: Mesh,
    pub report: MeshReport,
    /// When loading welded vertices: how the file's vertices map to `mesh`'s.
    pub file_order: Option<FileOrder>,
}

impl LoadedMesh {
    /// This mesh with new per-vertex `positions` (one per vertex of `mesh`), written the way
    /// every per-vertex result is: in the file's own vertex order when loading welded vertices
    /// (the file's faces, UVs and texture), else with the mesh's faces, UVs (when they match) and
    /// texture. Normals and colours are dropped: they belonged to the old positions.
    pub(crate) fn with_positions(&self, name: &str, positions: &[glam::Vec3]) -> Mesh {
        match &self.file_order {
            Some(order) => order.file_mesh(name, positions),
            None => Mesh {
                name: name.to_string(),
                positions: positions.to_vec(),
                faces: self.mesh.faces.clone(),
                uvs: self.mesh.uvs.clone().filter(|u| u.len() == positions.len()),
                texture: self.mesh.texture.clone(),
                ..Default::default()
            },
        }
    }
}

pub(super) fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> MeshIoError + '_ {
    move |source| MeshIoError::Io { path: path.to_path_buf(), source }
}

pub(super) fn parse_err(path: &Path, format: Format, message: impl Into<String>) -> MeshIoError {
    MeshIoError::Parse { path: path.to_path_buf(), format: format.name(), message: message.into() }
}

/// Write through a temporary file in the same folder, then rename over `path`, so a crash
/// or a full disk never leaves a half-written file where a good one was.
pub fn atomic_write<F>(path: &Path, write: F) -> std::io::Result<()>
where
    F: FnOnce(&mut BufWriter<fs::File>) -> std::io::Result<()>,
{
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d.to_path_buf(),
        _ => PathBuf::from("."),
    };
    let name = path.file_name().and_then(|n| n.to_str()).unwrap_or("out");
    let tmp = dir.join(format!(".{name}.{}.tmp", std::process::id()));
    let result = (|| {
        let file = fs::File::create(&tmp)?;
        let mut w = BufWriter::new(file);
        write(&mut w)?;
        let file = w.into_inner().map_err(|e| e.into_error())?;
        file.sync_all()?;
        fs::rename(&tmp, path)
    })();
    if result.is_err() {
        let _ = fs::remove_file(&tmp);
    }
    result
}

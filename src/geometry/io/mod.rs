//! Reading and writing meshes: OBJ (+MTL, diffuse texture), glTF/GLB, PLY (ASCII and
//! binary, faces optional), OFF. Every error names the file and the problem; every write
//! goes to a temporary file in the same folder first and is renamed into place.

use super::validate::{self, InvalidMesh, MeshReport, Warning};
use super::{Mesh, Texture};
use glam::{Mat3, Mat4, Vec2, Vec3};
use std::fs;
use std::io::{BufRead, BufReader, BufWriter, Write};
use std::path::{Path, PathBuf};

mod gltf;
pub mod landmarks;
mod obj;
mod off;
mod ply;

pub use self::gltf::{GlbBuilder, gltf_primitive};
use self::gltf::{read_gltf, write_glb};
use self::obj::{read_obj, write_obj};
use self::off::{read_off, write_off};
use self::ply::read_ply;
pub use self::ply::{PlyEncoding, save_ply};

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
    fn from_extension(path: &Path) -> Option<Format> {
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
    fn sniff(head: &[u8]) -> Option<Format> {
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
    pub file_order: Option<super::FileOrder>,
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

/// Read a mesh or point cloud, validate it and report warnings. Never panics on bad data.
pub fn load_mesh(path: &Path, options: &LoadOptions) -> Result<LoadedMesh, MeshIoError> {
    let meta = fs::metadata(path).map_err(io_err(path))?;
    if meta.is_dir() {
        return Err(MeshIoError::Io {
            path: path.to_path_buf(),
            source: std::io::Error::new(std::io::ErrorKind::InvalidInput, "is a folder, not a mesh file"),
        });
    }
    if meta.len() == 0 {
        return Err(MeshIoError::Invalid { path: path.to_path_buf(), problem: InvalidMesh::Empty });
    }
    let format = match Format::from_extension(path) {
        Some(f) => f,
        None => {
            let mut head = [0u8; 8];
            let n = std::io::Read::read(&mut fs::File::open(path).map_err(io_err(path))?, &mut head)
                .map_err(io_err(path))?;
            Format::sniff(&head[..n]).ok_or_else(|| MeshIoError::UnknownFormat { path: path.to_path_buf() })?
        }
    };
    let mut notes = Vec::new();
    let mut mesh = match format {
        Format::Obj => read_obj(path, &mut notes)?,
        Format::Ply => read_ply(path)?,
        Format::Off => read_off(path)?,
        Format::Gltf | Format::Glb => read_gltf(path, format, &mut notes)?,
    };
    if mesh.name.is_empty() {
        mesh.name = path.file_stem().and_then(|s| s.to_str()).unwrap_or("mesh").to_string();
    }
    validate::check(&mesh).map_err(|problem| MeshIoError::Invalid { path: path.to_path_buf(), problem })?;
    let file_order = if options.weld { mesh.weld_keeping_file_order(options.weld_tolerance) } else { None };
    let removed = file_order.as_ref().map_or(0, |o| o.file_vertices() - mesh.positions.len());
    let mut report = validate::report(&mesh);
    if removed > 0 {
        report.warnings.push(Warning::Welded { removed });
    }
    report.warnings.extend(notes.into_iter().map(Warning::Note));
    Ok(LoadedMesh { path: path.to_path_buf(), format, mesh, report, file_order })
}

// ---------------------------------------------------------------- saving

/// Write a mesh in the format its extension names (.obj, .ply (binary), .off, .glb).
pub fn save_mesh(mesh: &Mesh, path: &Path) -> Result<(), MeshIoError> {
    match Format::from_extension(path) {
        Some(Format::Obj) => write_obj(mesh, path),
        Some(Format::Ply) => save_ply(mesh, path, PlyEncoding::BinaryLittleEndian),
        Some(Format::Off) => write_off(mesh, path),
        Some(Format::Glb) => write_glb(mesh, path),
        Some(Format::Gltf) => Err(MeshIoError::Write {
            path: path.to_path_buf(),
            format: "glTF",
            message: "write .glb (binary glTF) instead: it keeps the buffers in one file".into(),
        }),
        None => Err(MeshIoError::UnknownFormat { path: path.to_path_buf() }),
    }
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

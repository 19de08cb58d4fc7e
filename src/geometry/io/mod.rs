//! Reading and writing meshes: OBJ (+MTL, diffuse texture), glTF/GLB, PLY (ASCII and
//! binary, faces optional), OFF. Every error names the file and the problem; every write
//! goes to a temporary file in the same folder first and is renamed into place.

use super::mesh::Mesh;
use super::validate::{self, InvalidMesh, Warning};
use std::fs;
use std::path::Path;

mod file;
mod gltf;
pub mod landmarks;
mod obj;
mod off;
mod ply;

use self::file::io_err;
pub use self::file::{Format, LoadOptions, LoadedMesh, MeshIoError, atomic_write};
pub use self::gltf::{GlbBuilder, gltf_primitive};
use self::gltf::{read_gltf, write_glb};
use self::obj::{read_obj, write_obj};
use self::off::{read_off, write_off};
use self::ply::read_ply;
pub use self::ply::{PlyEncoding, save_ply};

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

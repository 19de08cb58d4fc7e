//! Reading and writing meshes: OBJ (+MTL, diffuse texture), glTF/GLB, PLY (ASCII and
//! binary, faces optional), OFF. Every error names the file and the problem; every write
//! goes to a temporary file in the same folder first and is renamed into place.

use super::validate::{self, InvalidMesh, MeshReport, Warning};
use super::{Mesh, Texture};
use glam::{Mat3, Mat4, Vec2, Vec3};
use std::fs;
use std::io::{BufRead, BufReader, BufWriter, Write};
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
    pub fn from_extension(path: &Path) -> Option<Format> {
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
    pub fn sniff(head: &[u8]) -> Option<Format> {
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
}

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> MeshIoError + '_ {
    move |source| MeshIoError::Io { path: path.to_path_buf(), source }
}

fn parse_err(path: &Path, format: Format, message: impl Into<String>) -> MeshIoError {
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
    let removed = if options.weld { mesh.weld(options.weld_tolerance) } else { 0 };
    let mut report = validate::report(&mesh);
    if removed > 0 {
        report.warnings.push(Warning::Welded { removed });
    }
    report.warnings.extend(notes.into_iter().map(Warning::Note));
    Ok(LoadedMesh { path: path.to_path_buf(), format, mesh, report })
}

// ---------------------------------------------------------------- OBJ

/// OBJ reader. Vertices keep the file's order: ground-truth correspondences between OBJ files
/// are "vertex i matches vertex i", and tobj renumbers vertices by first use in a face (and
/// drops vertices no face uses), so only the MTL library is read with tobj. A position used
/// with different texture coordinates or normals (a seam) gets extra vertices appended after
/// the file's own, so indices below the file's vertex count always mean file vertices.
fn read_obj(path: &Path, notes: &mut Vec<String>) -> Result<Mesh, MeshIoError> {
    let file = fs::File::open(path).map_err(io_err(path))?;
    let mut positions: Vec<Vec3> = Vec::new();
    let mut colors: Vec<[f32; 3]> = Vec::new();
    let mut tex: Vec<Vec2> = Vec::new();
    let mut norms: Vec<Vec3> = Vec::new();
    // Faces as corners (position, texcoord, normal), indices already 0-based.
    let mut corners: Vec<[(usize, Option<usize>, Option<usize>); 3]> = Vec::new();
    let mut mtllibs: Vec<String> = Vec::new();
    let mut first_material: Option<String> = None;
    let mut name = String::new();
    let bad = |line_no: usize, what: &str| parse_err(path, Format::Obj, format!("line {line_no}: {what}"));
    for (line_idx, line) in BufReader::new(file).split(b'\n').enumerate() {
        let line_no = line_idx + 1;
        let raw = line.map_err(io_err(path))?;
        let text = String::from_utf8_lossy(&raw);
        let content = text.split('#').next().unwrap_or("").trim();
        if content.is_empty() {
            continue;
        }
        let mut toks = content.split_whitespace();
        let keyword = toks.next().unwrap_or("");
        let nums = |toks: std::str::SplitWhitespace, n: usize| -> Option<Vec<f32>> {
            let v: Vec<f32> = toks.map(|t| t.parse::<f32>()).collect::<Result<_, _>>().ok()?;
            (v.len() >= n).then_some(v)
        };
        match keyword {
            "v" => {
                let v = nums(toks, 3).ok_or_else(|| bad(line_no, "a vertex needs three numbers"))?;
                positions.push(Vec3::new(v[0], v[1], v[2]));
                if v.len() >= 6 {
                    colors.push([v[3], v[4], v[5]]);
                }
            }
            "vt" => {
                let v = nums(toks, 1).ok_or_else(|| bad(line_no, "bad texture coordinate"))?;
                tex.push(Vec2::new(v[0], v.get(1).copied().unwrap_or(0.0)));
            }
            "vn" => {
                let v = nums(toks, 3).ok_or_else(|| bad(line_no, "a normal needs three numbers"))?;
                norms.push(Vec3::new(v[0], v[1], v[2]));
            }
            "f" => {
                let mut poly = Vec::new();
                for t in toks {
                    let mut parts = t.split('/');
                    // OBJ indices are 1-based; negative ones count back from the latest element.
                    let resolve = |s: Option<&str>, count: usize| -> Result<Option<usize>, MeshIoError> {
                        match s {
                            None | Some("") => Ok(None),
                            Some(s) => {
                                let i: i64 = s.parse().map_err(|_| bad(line_no, &format!("bad index '{s}'")))?;
                                let idx = if i > 0 { i - 1 } else { count as i64 + i };
                                if i == 0 || idx < 0 || idx as usize >= count {
                                    return Err(parse_err(
                                        path,
                                        Format::Obj,
                                        format!("line {line_no}: a face refers to a vertex that does not exist (index {i}, {count} defined)"),
                                    ));
                                }
                                Ok(Some(idx as usize))
                            }
                        }
                    };
                    let p = resolve(parts.next(), positions.len())?.ok_or_else(|| bad(line_no, "face corner without a vertex"))?;
                    let t_idx = resolve(parts.next(), tex.len())?;
                    let n_idx = resolve(parts.next(), norms.len())?;
                    poly.push((p, t_idx, n_idx));
                }
                if poly.len() < 3 {
                    return Err(bad(line_no, "a face needs at least three corners"));
                }
                for k in 1..poly.len() - 1 {
                    corners.push([poly[0], poly[k], poly[k + 1]]);
                }
            }
            "mtllib" => mtllibs.extend(toks.map(str::to_string)),
            "usemtl" => {
                if first_material.is_none() {
                    first_material = toks.next().map(str::to_string);
                }
            }
            "o" if name.is_empty() => name = toks.collect::<Vec<_>>().join(" "),
            // Groups, smoothing groups, lines, points, curves: nothing registration uses.
            _ => {}
        }
    }
    let file_vertices = positions.len();
    let all_uv = !corners.is_empty() && !tex.is_empty() && corners.iter().flatten().all(|c| c.1.is_some());
    let all_n = !corners.is_empty() && !norms.is_empty() && corners.iter().flatten().all(|c| c.2.is_some());
    let mut vertex_uv: Vec<Option<usize>> = vec![None; file_vertices];
    let mut vertex_n: Vec<Option<usize>> = vec![None; file_vertices];
    let mut claimed = vec![false; file_vertices];
    let mut extra: std::collections::HashMap<(usize, Option<usize>, Option<usize>), u32> = std::collections::HashMap::new();
    let mut mesh = Mesh { name, ..Default::default() };
    mesh.positions = positions;
    let mut faces = Vec::with_capacity(corners.len());
    for tri in &corners {
        let mut f = [0u32; 3];
        for (k, &(p, t, n)) in tri.iter().enumerate() {
            let (t, n) = (if all_uv { t } else { None }, if all_n { n } else { None });
            if !claimed[p] {
                claimed[p] = true;
                vertex_uv[p] = t;
                vertex_n[p] = n;
                f[k] = p as u32;
            } else if vertex_uv[p] == t && vertex_n[p] == n {
                f[k] = p as u32;
            } else {
                let next = mesh.positions.len() as u32;
                let idx = *extra.entry((p, t, n)).or_insert(next);
                if idx == next {
                    let pos = mesh.positions[p];
                    mesh.positions.push(pos);
                    if !colors.is_empty() && colors.len() == file_vertices {
                        colors.push(colors[p]);
                    }
                    vertex_uv.push(t);
                    vertex_n.push(n);
                }
                f[k] = idx;
            }
        }
        faces.push(f);
    }
    mesh.faces = faces;
    if all_uv {
        mesh.uvs = Some(vertex_uv.iter().map(|t| t.map_or(Vec2::ZERO, |i| tex[i])).collect());
    }
    if all_n {
        mesh.normals = Some(vertex_n.iter().map(|n| n.map_or(Vec3::Z, |i| norms[i].normalize_or(Vec3::Z))).collect());
    }
    if !colors.is_empty() {
        if colors.len() == mesh.positions.len() {
            mesh.colors = Some(colors);
        } else {
            notes.push("vertex colours on only some vertices: ignored".into());
        }
    }
    // The material library: the first material with a diffuse map gives the texture.
    let dir = path.parent().unwrap_or(Path::new("."));
    let mut materials = Vec::new();
    for lib in &mtllibs {
        match tobj::load_mtl(dir.join(lib)) {
            Ok((m, _)) => materials.extend(m),
            Err(e) => notes.push(format!("material library {lib} not read ({e})")),
        }
    }
    let texture_name = materials
        .iter()
        .filter(|m| first_material.as_deref().is_none_or(|f| f == m.name))
        .chain(materials.iter())
        .find_map(|m| m.diffuse_texture.clone());
    if let Some(tex_name) = texture_name {
        let tex_path = dir.join(tex_name.trim());
        match image::open(&tex_path) {
            Ok(img) => mesh.texture = Some(Texture { source_path: Some(tex_path), image: img.to_rgba8() }),
            Err(e) => notes.push(format!("diffuse texture {} not loaded: {e}", tex_path.display())),
        }
    }
    Ok(mesh)
}

fn write_obj(mesh: &Mesh, path: &Path) -> Result<(), MeshIoError> {
    let stem = path.file_stem().and_then(|s| s.to_str()).unwrap_or("mesh").to_string();
    let dir = path.parent().unwrap_or(Path::new("."));
    let mut mtl_name = None;
    if let Some(tex) = &mesh.texture {
        let tex_name = format!("{stem}_diffuse.png");
        atomic_write(&dir.join(&tex_name), |w| {
            tex.image
                .write_to(w, image::ImageFormat::Png)
                .map_err(|e| std::io::Error::other(e.to_string()))
        })
        .map_err(io_err(path))?;
        let name = format!("{stem}.mtl");
        atomic_write(&dir.join(&name), |w| {
            writeln!(w, "# written by SRIF Studio")?;
            writeln!(w, "newmtl material0")?;
            writeln!(w, "Kd 1 1 1")?;
            writeln!(w, "map_Kd {tex_name}")
        })
        .map_err(io_err(path))?;
        mtl_name = Some(name);
    }
    atomic_write(path, |w| {
        writeln!(w, "# written by SRIF Studio: {} vertices, {} faces", mesh.positions.len(), mesh.faces.len())?;
        if let Some(m) = &mtl_name {
            writeln!(w, "mtllib {m}")?;
        }
        writeln!(w, "o {}", if mesh.name.is_empty() { "mesh" } else { &mesh.name })?;
        for (i, p) in mesh.positions.iter().enumerate() {
            // {:?} prints the shortest string that reads back to the same f32.
            match &mesh.colors {
                Some(c) => writeln!(w, "v {:?} {:?} {:?} {:?} {:?} {:?}", p.x, p.y, p.z, c[i][0], c[i][1], c[i][2])?,
                None => writeln!(w, "v {:?} {:?} {:?}", p.x, p.y, p.z)?,
            }
        }
        if let Some(uv) = &mesh.uvs {
            for t in uv {
                writeln!(w, "vt {:?} {:?}", t.x, t.y)?;
            }
        }
        if let Some(n) = &mesh.normals {
            for v in n {
                writeln!(w, "vn {:?} {:?} {:?}", v.x, v.y, v.z)?;
            }
        }
        if mtl_name.is_some() {
            writeln!(w, "usemtl material0")?;
        }
        let (has_uv, has_n) = (mesh.uvs.is_some(), mesh.normals.is_some());
        for f in &mesh.faces {
            let [a, b, c] = f.map(|i| i + 1);
            match (has_uv, has_n) {
                (true, true) => writeln!(w, "f {a}/{a}/{a} {b}/{b}/{b} {c}/{c}/{c}")?,
                (true, false) => writeln!(w, "f {a}/{a} {b}/{b} {c}/{c}")?,
                (false, true) => writeln!(w, "f {a}//{a} {b}//{b} {c}//{c}")?,
                (false, false) => writeln!(w, "f {a} {b} {c}")?,
            }
        }
        Ok(())
    })
    .map_err(io_err(path))
}

// ---------------------------------------------------------------- PLY

use ply_rs_bw::ply::{self, Addable, ElementDef, Encoding, Property, PropertyDef, PropertyType, ScalarType};

fn prop_f32(p: &Property) -> Option<f32> {
    Some(match *p {
        Property::Char(v) => v as f32,
        Property::UChar(v) => v as f32,
        Property::Short(v) => v as f32,
        Property::UShort(v) => v as f32,
        Property::Int(v) => v as f32,
        Property::UInt(v) => v as f32,
        Property::Float(v) => v,
        Property::Double(v) => v as f32,
        _ => return None,
    })
}

/// Colours: integer channels are 0..255, float channels already 0..1.
fn prop_color(p: &Property) -> Option<f32> {
    match p {
        Property::Float(_) | Property::Double(_) => prop_f32(p),
        _ => prop_f32(p).map(|v| v / 255.0),
    }
}

fn prop_list(p: &Property) -> Option<Vec<i64>> {
    Some(match p {
        Property::ListChar(v) => v.iter().map(|&x| x as i64).collect(),
        Property::ListUChar(v) => v.iter().map(|&x| x as i64).collect(),
        Property::ListShort(v) => v.iter().map(|&x| x as i64).collect(),
        Property::ListUShort(v) => v.iter().map(|&x| x as i64).collect(),
        Property::ListInt(v) => v.iter().map(|&x| x as i64).collect(),
        Property::ListUInt(v) => v.iter().map(|&x| x as i64).collect(),
        _ => return None,
    })
}

/// Fan-triangulate a polygon, checking every index against the vertex count.
fn push_polygon(faces: &mut Vec<[u32; 3]>, poly: &[i64], vertex_count: usize, face_no: usize) -> Result<(), InvalidMesh> {
    for &i in poly {
        if i < 0 || i as usize >= vertex_count {
            return Err(InvalidMesh::FaceIndexOutOfRange { face: face_no, index: i, vertex_count });
        }
    }
    for k in 1..poly.len().saturating_sub(1) {
        faces.push([poly[0] as u32, poly[k] as u32, poly[k + 1] as u32]);
    }
    Ok(())
}

fn read_ply(path: &Path) -> Result<Mesh, MeshIoError> {
    let file = fs::File::open(path).map_err(io_err(path))?;
    let mut reader = BufReader::new(file);
    let parser = ply_rs_bw::parser::Parser::<ply::DefaultElement>::new();
    let parsed = parser.read_ply(&mut reader).map_err(|e| parse_err(path, Format::Ply, e.to_string()))?;
    let vertices = parsed
        .payload
        .get("vertex")
        .ok_or_else(|| parse_err(path, Format::Ply, "no 'vertex' element"))?;
    let declared = parsed.header.elements.get("vertex").map(|e| e.count).unwrap_or(0);
    if vertices.len() != declared {
        return Err(parse_err(path, Format::Ply, format!("header declares {declared} vertices, file holds {}", vertices.len())));
    }
    let mut mesh = Mesh::default();
    let get = |v: &ply::DefaultElement, names: &[&str]| names.iter().find_map(|n| v.get(*n).and_then(prop_f32));
    for (i, v) in vertices.iter().enumerate() {
        let (Some(x), Some(y), Some(z)) = (get(v, &["x"]), get(v, &["y"]), get(v, &["z"])) else {
            return Err(parse_err(path, Format::Ply, format!("vertex {i} lacks numeric x, y, z")));
        };
        mesh.positions.push(Vec3::new(x, y, z));
    }
    let first = vertices.first();
    let has = |names: &[&str]| first.is_some_and(|v| names.iter().any(|n| v.contains_key(*n)));
    if has(&["nx"]) && has(&["ny"]) && has(&["nz"]) {
        mesh.normals = Some(
            vertices
                .iter()
                .map(|v| Vec3::new(get(v, &["nx"]).unwrap_or(0.0), get(v, &["ny"]).unwrap_or(0.0), get(v, &["nz"]).unwrap_or(0.0)))
                .collect(),
        );
    }
    const U: [&str; 3] = ["s", "u", "texture_u"];
    const V: [&str; 3] = ["t", "v", "texture_v"];
    if has(&U) && has(&V) {
        mesh.uvs = Some(vertices.iter().map(|v| Vec2::new(get(v, &U).unwrap_or(0.0), get(v, &V).unwrap_or(0.0))).collect());
    }
    if has(&["red"]) && has(&["green"]) && has(&["blue"]) {
        let c = |v: &ply::DefaultElement, n: &str| v.get(n).and_then(prop_color).unwrap_or(0.0);
        mesh.colors = Some(vertices.iter().map(|v| [c(v, "red"), c(v, "green"), c(v, "blue")]).collect());
    }
    if let Some(faces) = parsed.payload.get("face") {
        let n = mesh.positions.len();
        for (fi, f) in faces.iter().enumerate() {
            let list = f
                .get("vertex_indices")
                .or_else(|| f.get("vertex_index"))
                .and_then(prop_list)
                .ok_or_else(|| parse_err(path, Format::Ply, format!("face {fi} has no vertex_indices list")))?;
            push_polygon(&mut mesh.faces, &list, n, fi)
                .map_err(|problem| MeshIoError::Invalid { path: path.to_path_buf(), problem })?;
        }
    }
    Ok(mesh)
}

/// PLY encodings for [`save_ply`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PlyEncoding {
    Ascii,
    BinaryLittleEndian,
}

pub fn save_ply(mesh: &Mesh, path: &Path, encoding: PlyEncoding) -> Result<(), MeshIoError> {
    let mut out = ply::Ply::<ply::DefaultElement>::new();
    out.header.encoding = match encoding {
        PlyEncoding::Ascii => Encoding::Ascii,
        PlyEncoding::BinaryLittleEndian => Encoding::BinaryLittleEndian,
    };
    out.header.comments.push("written by SRIF Studio".to_string());
    let float = || PropertyType::Scalar(ScalarType::Float);
    let mut vdef = ElementDef::new("vertex".to_string());
    let mut names: Vec<&str> = vec!["x", "y", "z"];
    if mesh.normals.is_some() {
        names.extend(["nx", "ny", "nz"]);
    }
    if mesh.uvs.is_some() {
        names.extend(["s", "t"]);
    }
    for n in &names {
        vdef.properties.add(PropertyDef::new(n.to_string(), float()));
    }
    if mesh.colors.is_some() {
        for n in ["red", "green", "blue"] {
            vdef.properties.add(PropertyDef::new(n.to_string(), PropertyType::Scalar(ScalarType::UChar)));
        }
    }
    out.header.elements.add(vdef);
    let mut vertices = Vec::with_capacity(mesh.positions.len());
    for (i, p) in mesh.positions.iter().enumerate() {
        let mut e = ply::DefaultElement::new();
        e.insert("x".into(), Property::Float(p.x));
        e.insert("y".into(), Property::Float(p.y));
        e.insert("z".into(), Property::Float(p.z));
        if let Some(n) = &mesh.normals {
            e.insert("nx".into(), Property::Float(n[i].x));
            e.insert("ny".into(), Property::Float(n[i].y));
            e.insert("nz".into(), Property::Float(n[i].z));
        }
        if let Some(uv) = &mesh.uvs {
            e.insert("s".into(), Property::Float(uv[i].x));
            e.insert("t".into(), Property::Float(uv[i].y));
        }
        if let Some(c) = &mesh.colors {
            let q = |v: f32| (v.clamp(0.0, 1.0) * 255.0).round() as u8;
            e.insert("red".into(), Property::UChar(q(c[i][0])));
            e.insert("green".into(), Property::UChar(q(c[i][1])));
            e.insert("blue".into(), Property::UChar(q(c[i][2])));
        }
        vertices.push(e);
    }
    out.payload.insert("vertex".to_string(), vertices);
    if !mesh.faces.is_empty() {
        let mut fdef = ElementDef::new("face".to_string());
        fdef.properties.add(PropertyDef::new(
            "vertex_indices".to_string(),
            PropertyType::List(ScalarType::UChar, ScalarType::Int),
        ));
        out.header.elements.add(fdef);
        let faces = mesh
            .faces
            .iter()
            .map(|f| {
                let mut e = ply::DefaultElement::new();
                e.insert("vertex_indices".into(), Property::ListInt(f.iter().map(|&i| i as i32).collect()));
                e
            })
            .collect();
        out.payload.insert("face".to_string(), faces);
    }
    let writer = ply_rs_bw::writer::Writer::new();
    let mut err = None;
    let res = atomic_write(path, |w| {
        writer.write_ply(w, &mut out).map(|_| ()).map_err(|e| {
            err = Some(e.to_string());
            std::io::Error::other("ply write failed")
        })
    });
    match (res, err) {
        (Err(_), Some(message)) => Err(MeshIoError::Write { path: path.to_path_buf(), format: "PLY", message }),
        (Err(e), None) => Err(io_err(path)(e)),
        (Ok(()), _) => Ok(()),
    }
}

// ---------------------------------------------------------------- OFF

fn read_off(path: &Path) -> Result<Mesh, MeshIoError> {
    let file = fs::File::open(path).map_err(io_err(path))?;
    let mut lines = Vec::new();
    for line in BufReader::new(file).lines() {
        let line = line.map_err(|e| parse_err(path, Format::Off, format!("unreadable text ({e})")))?;
        let content = line.split('#').next().unwrap_or("").trim().to_string();
        if !content.is_empty() {
            lines.push(content);
        }
    }
    let mut it = lines.iter();
    let first = it.next().ok_or_else(|| parse_err(path, Format::Off, "no header"))?;
    let mut header_tokens: Vec<&str> = first.split_whitespace().collect();
    let keyword = header_tokens.remove(0);
    let with_color = match keyword {
        "OFF" => false,
        "COFF" => true,
        _ if keyword.starts_with("OFF") => {
            // "OFF5 3 0" style: counts glued to the keyword.
            header_tokens.insert(0, &keyword[3..]);
            false
        }
        _ => return Err(parse_err(path, Format::Off, format!("expected 'OFF', found '{keyword}'"))),
    };
    let counts_line;
    let counts: Vec<&str> = if header_tokens.len() >= 2 {
        header_tokens
    } else {
        counts_line = it.next().ok_or_else(|| parse_err(path, Format::Off, "missing vertex/face counts"))?;
        counts_line.split_whitespace().collect()
    };
    let parse_count = |s: Option<&&str>, what: &str| -> Result<usize, MeshIoError> {
        s.and_then(|s| s.parse::<usize>().ok()).ok_or_else(|| parse_err(path, Format::Off, format!("bad {what} count")))
    };
    let nv = parse_count(counts.first(), "vertex")?;
    let nf = parse_count(counts.get(1), "face")?;
    let mut mesh = Mesh::default();
    let mut colors = Vec::new();
    for i in 0..nv {
        let line = it.next().ok_or_else(|| parse_err(path, Format::Off, format!("file ends after {i} of {nv} vertices")))?;
        let vals: Vec<f32> = line
            .split_whitespace()
            .map(|t| t.parse::<f32>())
            .collect::<Result<_, _>>()
            .map_err(|_| parse_err(path, Format::Off, format!("vertex {i}: not a number in '{line}'")))?;
        if vals.len() < 3 {
            return Err(parse_err(path, Format::Off, format!("vertex {i} has {} coordinates", vals.len())));
        }
        mesh.positions.push(Vec3::new(vals[0], vals[1], vals[2]));
        if with_color {
            let c = |k: usize| vals.get(k).copied().unwrap_or(1.0);
            // COFF colours are 0..255 integers or 0..1 floats.
            let scale = if vals[3..].iter().any(|&v| v > 1.0) { 1.0 / 255.0 } else { 1.0 };
            colors.push([c(3) * scale, c(4) * scale, c(5) * scale]);
        }
    }
    for fi in 0..nf {
        let line = it.next().ok_or_else(|| parse_err(path, Format::Off, format!("file ends after {fi} of {nf} faces")))?;
        let mut toks = line.split_whitespace();
        let n: usize = toks
            .next()
            .and_then(|t| t.parse().ok())
            .ok_or_else(|| parse_err(path, Format::Off, format!("face {fi}: bad vertex count")))?;
        let poly: Vec<i64> = toks
            .take(n)
            .map(|t| t.parse::<i64>())
            .collect::<Result<_, _>>()
            .map_err(|_| parse_err(path, Format::Off, format!("face {fi}: bad index in '{line}'")))?;
        if poly.len() != n {
            return Err(parse_err(path, Format::Off, format!("face {fi} lists {} of {n} indices", poly.len())));
        }
        push_polygon(&mut mesh.faces, &poly, nv, fi).map_err(|problem| MeshIoError::Invalid { path: path.to_path_buf(), problem })?;
    }
    if with_color {
        mesh.colors = Some(colors);
    }
    Ok(mesh)
}

fn write_off(mesh: &Mesh, path: &Path) -> Result<(), MeshIoError> {
    atomic_write(path, |w| {
        writeln!(w, "OFF")?;
        writeln!(w, "{} {} 0", mesh.positions.len(), mesh.faces.len())?;
        for p in &mesh.positions {
            writeln!(w, "{:?} {:?} {:?}", p.x, p.y, p.z)?;
        }
        for f in &mesh.faces {
            writeln!(w, "3 {} {} {}", f[0], f[1], f[2])?;
        }
        Ok(())
    })
    .map_err(io_err(path))
}

// ---------------------------------------------------------------- glTF / GLB

fn read_gltf(path: &Path, format: Format, notes: &mut Vec<String>) -> Result<Mesh, MeshIoError> {
    let (doc, buffers, images) = gltf::import(path).map_err(|e| match e {
        gltf::Error::Io(source) => MeshIoError::Io { path: path.to_path_buf(), source },
        other => parse_err(path, format, other.to_string()),
    })?;
    let mut mesh = Mesh::default();
    let mut normals: Vec<Vec3> = Vec::new();
    let mut uvs: Vec<Vec2> = Vec::new();
    let mut colors: Vec<[f32; 3]> = Vec::new();
    let (mut all_normals, mut all_uvs, mut all_colors) = (true, true, true);
    let mut texture_index: Option<usize> = None;

    // Walk the default scene (or every scene) so node transforms are applied.
    let mut stack: Vec<(gltf::Node, Mat4)> = Vec::new();
    let scenes: Vec<gltf::Scene> = match doc.default_scene() {
        Some(s) => vec![s],
        None => doc.scenes().collect(),
    };
    for scene in &scenes {
        for node in scene.nodes() {
            stack.push((node, Mat4::IDENTITY));
        }
    }
    let mut visited_nodes = 0usize;
    while let Some((node, parent)) = stack.pop() {
        visited_nodes += 1;
        if visited_nodes > 1_000_000 {
            return Err(parse_err(path, format, "node hierarchy too deep or cyclic"));
        }
        let world = parent * Mat4::from_cols_array_2d(&node.transform().matrix());
        let normal_matrix = Mat3::from_mat4(world).inverse().transpose();
        let mirrored = Mat3::from_mat4(world).determinant() < 0.0;
        if let Some(gmesh) = node.mesh() {
            for prim in gmesh.primitives() {
                let mode = prim.mode();
                if !matches!(mode, gltf::mesh::Mode::Triangles | gltf::mesh::Mode::Points) {
                    notes.push(format!("skipped a primitive in mode {mode:?}"));
                    continue;
                }
                let reader = prim.reader(|b| buffers.get(b.index()).map(|d| &d.0[..]));
                let Some(pos) = reader.read_positions() else { continue };
                let base = mesh.positions.len() as u32;
                let pos: Vec<Vec3> = pos.map(|p| world.transform_point3(Vec3::from(p))).collect();
                let count = pos.len();
                mesh.positions.extend(pos);
                match reader.read_normals() {
                    Some(n) if all_normals => normals.extend(n.map(|v| (normal_matrix * Vec3::from(v)).normalize_or(Vec3::Z))),
                    _ => all_normals = false,
                }
                match reader.read_tex_coords(0) {
                    // glTF puts v = 0 at the top of the image; store OBJ's convention (bottom).
                    Some(t) if all_uvs => uvs.extend(t.into_f32().map(|[u, v]| Vec2::new(u, 1.0 - v))),
                    _ => all_uvs = false,
                }
                match reader.read_colors(0) {
                    Some(c) if all_colors => colors.extend(c.into_rgb_f32()),
                    _ => all_colors = false,
                }
                if mode == gltf::mesh::Mode::Triangles {
                    let indices: Vec<u32> = match reader.read_indices() {
                        Some(ix) => ix.into_u32().collect(),
                        None => (0..count as u32).collect(),
                    };
                    for tri in indices.chunks_exact(3) {
                        if tri.iter().any(|&i| i as usize >= count) {
                            return Err(parse_err(path, format, "an index points past the end of its vertex list"));
                        }
                        let mut f = [base + tri[0], base + tri[1], base + tri[2]];
                        if mirrored {
                            f.swap(1, 2);
                        }
                        mesh.faces.push(f);
                    }
                }
                if texture_index.is_none()
                    && let Some(info) = prim.material().pbr_metallic_roughness().base_color_texture()
                {
                    texture_index = Some(info.texture().source().index());
                }
            }
            if mesh.name.is_empty() {
                mesh.name = gmesh.name().unwrap_or("").to_string();
            }
        }
        for child in node.children() {
            stack.push((child, world));
        }
    }
    let n = mesh.positions.len();
    if all_normals && normals.len() == n && n > 0 {
        mesh.normals = Some(normals);
    }
    if all_uvs && uvs.len() == n && n > 0 {
        mesh.uvs = Some(uvs);
    }
    if all_colors && colors.len() == n && n > 0 {
        mesh.colors = Some(colors);
    }
    if let Some(idx) = texture_index
        && let Some(img) = images.get(idx)
    {
        match gltf_image_to_rgba(img) {
            Some(image) => mesh.texture = Some(Texture { source_path: None, image }),
            None => notes.push(format!("base-colour texture in format {:?} not supported", img.format)),
        }
    }
    Ok(mesh)
}

fn gltf_image_to_rgba(img: &gltf::image::Data) -> Option<image::RgbaImage> {
    use gltf::image::Format as F;
    let (w, h) = (img.width, img.height);
    let px = &img.pixels;
    let rgba: Vec<u8> = match img.format {
        F::R8G8B8A8 => px.clone(),
        F::R8G8B8 => px.chunks_exact(3).flat_map(|c| [c[0], c[1], c[2], 255]).collect(),
        F::R8 => px.iter().flat_map(|&g| [g, g, g, 255]).collect(),
        F::R8G8 => px.chunks_exact(2).flat_map(|c| [c[0], c[0], c[0], c[1]]).collect(),
        _ => return None,
    };
    image::RgbaImage::from_raw(w, h, rgba)
}

/// Assembles a binary glTF: one buffer, views and accessors appended as data is added.
/// Kept separate from the mesh writer so later stages can add morph targets and animations.
pub struct GlbBuilder {
    pub bin: Vec<u8>,
    pub buffer_views: Vec<serde_json::Value>,
    pub accessors: Vec<serde_json::Value>,
    /// Other top-level entries (materials, textures, images, samplers), merged in by `finish`.
    pub top_level: serde_json::Map<String, serde_json::Value>,
}

impl Default for GlbBuilder {
    fn default() -> Self {
        Self::new()
    }
}

impl GlbBuilder {
    pub fn new() -> Self {
        GlbBuilder { bin: Vec::new(), buffer_views: Vec::new(), accessors: Vec::new(), top_level: serde_json::Map::new() }
    }
    fn align(&mut self) {
        while self.bin.len() % 4 != 0 {
            self.bin.push(0);
        }
    }
    /// Append raw bytes as a buffer view; returns its index.
    pub fn add_view(&mut self, bytes: &[u8], target: Option<u32>) -> usize {
        self.align();
        let offset = self.bin.len();
        self.bin.extend_from_slice(bytes);
        let mut v = serde_json::json!({ "buffer": 0, "byteOffset": offset, "byteLength": bytes.len() });
        if let Some(t) = target {
            v["target"] = t.into();
        }
        self.buffer_views.push(v);
        self.buffer_views.len() - 1
    }
    /// Append float vectors (VEC2/VEC3/SCALAR by `components`); returns the accessor index.
    pub fn add_f32(&mut self, data: &[f32], components: usize, with_bounds: bool) -> usize {
        let view = self.add_view(bytemuck::cast_slice(data), Some(34962));
        let kind = match components {
            1 => "SCALAR",
            2 => "VEC2",
            3 => "VEC3",
            _ => "VEC4",
        };
        let mut acc = serde_json::json!({
            "bufferView": view, "componentType": 5126, "count": data.len() / components, "type": kind
        });
        if with_bounds && !data.is_empty() {
            let mut min = vec![f32::INFINITY; components];
            let mut max = vec![f32::NEG_INFINITY; components];
            for c in data.chunks_exact(components) {
                for k in 0..components {
                    min[k] = min[k].min(c[k]);
                    max[k] = max[k].max(c[k]);
                }
            }
            acc["min"] = serde_json::json!(min);
            acc["max"] = serde_json::json!(max);
        }
        self.accessors.push(acc);
        self.accessors.len() - 1
    }
    pub fn add_indices(&mut self, data: &[u32]) -> usize {
        let view = self.add_view(bytemuck::cast_slice(data), Some(34963));
        self.accessors.push(serde_json::json!({
            "bufferView": view, "componentType": 5125, "count": data.len(), "type": "SCALAR"
        }));
        self.accessors.len() - 1
    }
    /// Serialise with the given document (its `buffers`, `bufferViews`, `accessors` and the
    /// collected top-level entries are filled in).
    pub fn finish(mut self, mut doc: serde_json::Value) -> Vec<u8> {
        self.align();
        if let Some(d) = doc.as_object_mut() {
            d.extend(std::mem::take(&mut self.top_level));
        }
        doc["buffers"] = serde_json::json!([{ "byteLength": self.bin.len() }]);
        doc["bufferViews"] = serde_json::Value::Array(self.buffer_views);
        doc["accessors"] = serde_json::Value::Array(self.accessors);
        let mut json = serde_json::to_vec(&doc).unwrap_or_default();
        while json.len() % 4 != 0 {
            json.push(b' ');
        }
        let total = 12 + 8 + json.len() + 8 + self.bin.len();
        let mut out = Vec::with_capacity(total);
        out.extend_from_slice(b"glTF");
        out.extend_from_slice(&2u32.to_le_bytes());
        out.extend_from_slice(&(total as u32).to_le_bytes());
        out.extend_from_slice(&(json.len() as u32).to_le_bytes());
        out.extend_from_slice(b"JSON");
        out.extend_from_slice(&json);
        out.extend_from_slice(&(self.bin.len() as u32).to_le_bytes());
        out.extend_from_slice(b"BIN\0");
        out.extend_from_slice(&self.bin);
        out
    }
}

/// The glTF primitive of a mesh, written into `builder` with its material (and texture, image
/// and sampler, which go into the builder's top-level entries). Returns the primitive JSON.
pub fn gltf_primitive(mesh: &Mesh, builder: &mut GlbBuilder) -> serde_json::Value {
    let flat = |v: &[Vec3]| v.iter().flat_map(|p| p.to_array()).collect::<Vec<f32>>();
    let pos = builder.add_f32(&flat(&mesh.positions), 3, true);
    let mut attributes = serde_json::json!({ "POSITION": pos });
    if let Some(n) = &mesh.normals {
        attributes["NORMAL"] = builder.add_f32(&flat(n), 3, false).into();
    }
    if let Some(uv) = &mesh.uvs {
        let data: Vec<f32> = uv.iter().flat_map(|t| [t.x, 1.0 - t.y]).collect();
        attributes["TEXCOORD_0"] = builder.add_f32(&data, 2, false).into();
    }
    if let Some(c) = &mesh.colors {
        let data: Vec<f32> = c.iter().flatten().copied().collect();
        attributes["COLOR_0"] = builder.add_f32(&data, 3, false).into();
    }
    let mut prim = serde_json::json!({ "attributes": attributes, "material": 0 });
    if mesh.faces.is_empty() {
        prim["mode"] = 0.into();
    } else {
        let idx: Vec<u32> = mesh.faces.iter().flatten().copied().collect();
        prim["indices"] = builder.add_indices(&idx).into();
        prim["mode"] = 4.into();
    }
    let mut pbr = serde_json::json!({ "baseColorFactor": [1.0, 1.0, 1.0, 1.0], "metallicFactor": 0.0, "roughnessFactor": 1.0 });
    if let Some(tex) = &mesh.texture {
        let mut png = Vec::new();
        if tex.image.write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png).is_ok() {
            let view = builder.add_view(&png, None);
            pbr["baseColorTexture"] = serde_json::json!({ "index": 0 });
            let top = &mut builder.top_level;
            top.insert("images".into(), serde_json::json!([{ "bufferView": view, "mimeType": "image/png" }]));
            top.insert("textures".into(), serde_json::json!([{ "source": 0, "sampler": 0 }]));
            top.insert("samplers".into(), serde_json::json!([{ "magFilter": 9729, "minFilter": 9987 }]));
        }
    }
    let material = serde_json::json!({ "pbrMetallicRoughness": pbr, "doubleSided": true });
    builder.top_level.insert("materials".into(), serde_json::json!([material]));
    prim
}

fn write_glb(mesh: &Mesh, path: &Path) -> Result<(), MeshIoError> {
    let mut builder = GlbBuilder::new();
    let prim = gltf_primitive(mesh, &mut builder);
    let doc = serde_json::json!({
        "asset": { "version": "2.0", "generator": "SRIF Studio" },
        "scene": 0,
        "scenes": [{ "nodes": [0] }],
        "nodes": [{ "mesh": 0, "name": mesh.name }],
        "meshes": [{ "name": mesh.name, "primitives": [prim] }],
    });
    let bytes = builder.finish(doc);
    atomic_write(path, |w| w.write_all(&bytes)).map_err(io_err(path))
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

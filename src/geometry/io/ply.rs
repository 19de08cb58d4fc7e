//! PLY, ASCII and binary, through ply-rs-bw: faces optional (point clouds), colours, UVs.

use super::file::*;
use crate::geometry::mesh::Mesh;
use crate::geometry::validate::InvalidMesh;
use glam::{Vec2, Vec3};
use ply_rs_bw::ply::{self, Addable, ElementDef, Encoding, Property, PropertyDef, PropertyType, ScalarType};
use std::fs;
use std::io::BufReader;
use std::path::Path;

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
pub(super) fn push_polygon(
    faces: &mut Vec<[u32; 3]>,
    poly: &[i64],
    vertex_count: usize,
    face_no: usize,
) -> Result<(), InvalidMesh> {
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

pub(super) fn read_ply(path: &Path) -> Result<Mesh, MeshIoError> {
    let file = fs::File::open(path).map_err(io_err(path))?;
    let mut reader = BufReader::new(file);
    let parser = ply_rs_bw::parser::Parser::<ply::DefaultElement>::new();
    let parsed = parser.read_ply(&mut reader).map_err(|e| parse_err(path, Format::Ply, e.to_string()))?;
    let vertices = parsed.payload.get("vertex").ok_or_else(|| parse_err(path, Format::Ply, "no 'vertex' element"))?;
    let declared = parsed.header.elements.get("vertex").map(|e| e.count).unwrap_or(0);
    if vertices.len() != declared {
        return Err(parse_err(
            path,
            Format::Ply,
            format!("header declares {declared} vertices, file holds {}", vertices.len()),
        ));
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
                .map(|v| {
                    Vec3::new(
                        get(v, &["nx"]).unwrap_or(0.0),
                        get(v, &["ny"]).unwrap_or(0.0),
                        get(v, &["nz"]).unwrap_or(0.0),
                    )
                })
                .collect(),
        );
    }
    const U: [&str; 3] = ["s", "u", "texture_u"];
    const V: [&str; 3] = ["t", "v", "texture_v"];
    if has(&U) && has(&V) {
        mesh.uvs =
            Some(vertices.iter().map(|v| Vec2::new(get(v, &U).unwrap_or(0.0), get(v, &V).unwrap_or(0.0))).collect());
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

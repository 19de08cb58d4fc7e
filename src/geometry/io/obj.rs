//! OBJ: our own reader (vertex order kept, seams appended after the file's vertices), MTL
//! through tobj, and the writer (OBJ + MTL + PNG texture).

use super::file::*;
use crate::geometry::mesh::{Mesh, Texture};
use glam::{Vec2, Vec3};
use std::fs;
use std::io::{BufRead, BufReader, Write};
use std::path::Path;
/// OBJ reader. Vertices keep the file's order: ground-truth correspondences between OBJ files
/// are "vertex i matches vertex i", and tobj renumbers vertices by first use in a face (and
/// drops vertices no face uses), so only the MTL library is read with tobj. A position used
/// with different texture coordinates or normals (a seam) gets extra vertices appended after
/// the file's own, so indices below the file's vertex count always mean file vertices.
pub(super) fn read_obj(path: &Path, notes: &mut Vec<String>) -> Result<Mesh, MeshIoError> {
    let file = fs::File::open(path).map_err(io_err(path))?;
    let mut positions: Vec<Vec3> = Vec::new();
    let mut colors: Vec<[f32; 3]> = Vec::new();
    let mut tex: Vec<Vec2> = Vec::new();
    let mut norms: Vec<Vec3> = Vec::new();
    // Faces as corners (position, texcoord, normal), indices already 0-based.
    // Per face corner: position, UV and normal indices.
    type Corner = (usize, Option<usize>, Option<usize>);
    let mut corners: Vec<[Corner; 3]> = Vec::new();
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
                                        format!(
                                            "line {line_no}: a face refers to a vertex that does not exist (index {i}, {count} defined)"
                                        ),
                                    ));
                                }
                                Ok(Some(idx as usize))
                            }
                        }
                    };
                    let p = resolve(parts.next(), positions.len())?
                        .ok_or_else(|| bad(line_no, "face corner without a vertex"))?;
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
            "usemtl" if first_material.is_none() => {
                first_material = toks.next().map(str::to_string);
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
    let mut extra: std::collections::HashMap<(usize, Option<usize>, Option<usize>), u32> =
        std::collections::HashMap::new();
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

pub(super) fn write_obj(mesh: &Mesh, path: &Path) -> Result<(), MeshIoError> {
    let stem = path.file_stem().and_then(|s| s.to_str()).unwrap_or("mesh").to_string();
    let dir = path.parent().unwrap_or(Path::new("."));
    let mut mtl_name = None;
    if let Some(tex) = &mesh.texture {
        let tex_name = format!("{stem}_diffuse.png");
        atomic_write(&dir.join(&tex_name), |w| {
            tex.image.write_to(w, image::ImageFormat::Png).map_err(|e| std::io::Error::other(e.to_string()))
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

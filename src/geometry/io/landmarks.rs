//! Landmark files: SHREC'07 / BIM `.vts` style lists of points on a mesh, one per line, line k
//! of one file matching line k of another (a benchmark's ground truth, or a user's constraints).

use crate::geometry::Mesh;
use crate::geometry::spatial::PointIndex;
use glam::Vec3;
use std::path::Path;

/// Read a landmark file and turn each landmark into a vertex of `mesh`. Lines may be
///
/// - `i`: a 0-based vertex index (SHREC'07 / BIM `.vts` files put the vertex index first;
///   any further numbers on the line are ignored unless they match a form below);
/// - `f b0 b1 b2`: a face index and barycentric coordinates (summing to 1): the face's
///   vertex with the largest weight;
/// - `x y z`: a position: the nearest vertex.
///
/// `one_based` subtracts 1 from vertex and face indices (files written by MATLAB tools).
pub fn read_landmarks(path: &Path, mesh: &Mesh, one_based: bool) -> Result<Vec<usize>, String> {
    let text = std::fs::read_to_string(path).map_err(|e| format!("{}: {e}", path.display()))?;
    let bad = |n: usize, msg: String| format!("{}:{}: {msg}", path.display(), n + 1);
    let offset = usize::from(one_based);
    let index = PointIndex::new(&mesh.positions);
    let mut out = Vec::new();
    for (n, line) in text.lines().enumerate() {
        let line = line.split('#').next().unwrap_or("").trim();
        if line.is_empty() {
            continue;
        }
        let nums: Vec<f64> = line
            .split(|c: char| c.is_whitespace() || c == ',')
            .filter(|s| !s.is_empty())
            .map(|s| s.parse::<f64>().map_err(|_| bad(n, format!("not a number: '{s}'"))))
            .collect::<Result<_, _>>()?;
        let as_index = |v: f64, what: &str, len: usize| -> Result<usize, String> {
            if v.fract() != 0.0 || v < offset as f64 {
                return Err(bad(n, format!("{what} index {v} is not a valid index")));
            }
            let i = v as usize - offset;
            if i >= len {
                return Err(bad(n, format!("{what} index {} out of range (the mesh has {len})", v as usize)));
            }
            Ok(i)
        };
        let is_int = |v: f64| v.fract() == 0.0;
        let vertex = match nums.as_slice() {
            [f, b @ ..]
                if b.len() == 3
                    && is_int(*f)
                    && (b.iter().sum::<f64>() - 1.0).abs() < 1e-3
                    && b.iter().all(|w| (-1e-6..=1.0 + 1e-6).contains(w)) =>
            {
                let face = mesh.faces[as_index(*f, "face", mesh.faces.len())?];
                let k = (0..3).max_by(|&a, &c| b[a].total_cmp(&b[c])).unwrap_or(0);
                face[k] as usize
            }
            [x, y, z] if !(is_int(*x) && is_int(*y) && is_int(*z)) => {
                let p = Vec3::new(*x as f32, *y as f32, *z as f32);
                let idx = index.as_ref().ok_or_else(|| bad(n, "the mesh has no vertices".into()))?;
                idx.nearest(p).0
            }
            [i, ..] => as_index(*i, "vertex", mesh.positions.len())?,
            [] => continue,
        };
        out.push(vertex);
    }
    if out.is_empty() {
        return Err(format!("{}: no landmarks", path.display()));
    }
    Ok(out)
}

//! Texture transfer: what the source wears (its own UVs and texture, else a checkerboard on
//! UVs from its two principal axes, or a colour per position), carried to the target through
//! the target-to-source map, and per-vertex error against a ground-truth map.

use crate::geometry::Mesh;
use glam::{DMat3, DVec3, Vec2, Vec3};

/// UVs from the two principal axes of the points (largest variance first), normalised to
/// [0, 1]² by the extent along each axis, so the checkerboard has square cells when the
/// shape's two largest extents are equal. Deterministic: each axis points so that its
/// largest-magnitude component is positive.
pub fn principal_axis_uvs(points: &[Vec3]) -> Vec<Vec2> {
    if points.is_empty() {
        return Vec::new();
    }
    let n = points.len() as f64;
    let mean = points.iter().map(|p| p.as_dvec3()).sum::<DVec3>() / n;
    let mut cov = DMat3::ZERO;
    for p in points {
        let d = p.as_dvec3() - mean;
        cov += DMat3::from_cols(d * d.x, d * d.y, d * d.z);
    }
    let m = nalgebra::Matrix3::from_fn(|r, c| cov.col(c)[r] / n);
    let eig = m.symmetric_eigen();
    let mut order = [0usize, 1, 2];
    order.sort_by(|&a, &b| eig.eigenvalues[b].total_cmp(&eig.eigenvalues[a]));
    let axis = |k: usize| {
        let v = eig.eigenvectors.column(order[k]);
        let mut a = DVec3::new(v[0], v[1], v[2]);
        let big = if a.x.abs() >= a.y.abs() && a.x.abs() >= a.z.abs() {
            a.x
        } else if a.y.abs() >= a.z.abs() {
            a.y
        } else {
            a.z
        };
        if big < 0.0 {
            a = -a;
        }
        a
    };
    let (u_axis, v_axis) = (axis(0), axis(1));
    let coords: Vec<(f64, f64)> =
        points.iter().map(|p| ((p.as_dvec3() - mean).dot(u_axis), (p.as_dvec3() - mean).dot(v_axis))).collect();
    let (mut lo, mut hi) = ((f64::INFINITY, f64::INFINITY), (f64::NEG_INFINITY, f64::NEG_INFINITY));
    for &(u, v) in &coords {
        lo = (lo.0.min(u), lo.1.min(v));
        hi = (hi.0.max(u), hi.1.max(v));
    }
    // One scale for both axes keeps the cells square; the longer axis spans [0, 1].
    let extent = (hi.0 - lo.0).max(hi.1 - lo.1).max(1e-30);
    coords.iter().map(|&(u, v)| Vec2::new(((u - lo.0) / extent) as f32, ((v - lo.1) / extent) as f32)).collect()
}

/// The UVs the source wears: its own when it has one per vertex, else principal-axis UVs.
/// The flag says whether they are the mesh's own.
pub fn source_uvs(mesh: &Mesh) -> (Vec<Vec2>, bool) {
    match &mesh.uvs {
        Some(uv) if uv.len() == mesh.positions.len() && uv.iter().all(|t| t.is_finite()) => (uv.clone(), true),
        _ => (principal_axis_uvs(&mesh.positions), false),
    }
}

/// Per-vertex values of the source seen on the target: value of source vertex t2s[j] at target
/// vertex j. An index out of range gives `fallback`.
pub fn pull_back<T: Copy>(t2s: &[usize], source_values: &[T], fallback: T) -> Vec<T> {
    t2s.iter().map(|&i| source_values.get(i).copied().unwrap_or(fallback)).collect()
}

/// A colour per vertex from its position in the bounding box (x → red, y → green, z → blue),
/// a map that makes a wrong correspondence show as a colour jump.
pub fn position_colors(points: &[Vec3]) -> Vec<[f32; 3]> {
    let Some(b) = crate::geometry::Aabb::from_points(points) else { return Vec::new() };
    let size = b.size().max(Vec3::splat(1e-12));
    points.iter().map(|p| ((*p - b.min) / size).clamp(Vec3::ZERO, Vec3::ONE).to_array()).collect()
}

/// Error at every target vertex j: the source vertex i = t2s[j] the map gives it should sit at
/// gt_s2t[i] on the target; the error is the Euclidean distance between target vertex j and
/// that true position, over sqrt(area of the target). NaN where an index is out of range.
pub fn target_errors(target: &Mesh, t2s: &[usize], gt_s2t: &[usize]) -> Vec<f32> {
    let norm = target.area().sqrt().max(1e-30);
    t2s.iter()
        .enumerate()
        .map(|(j, &i)| match (target.positions.get(j), gt_s2t.get(i).and_then(|&k| target.positions.get(k))) {
            (Some(p), Some(q)) => p.distance(*q) / norm,
            _ => f32::NAN,
        })
        .collect()
}

/// A checkerboard image (for exports and for sources without a texture), `cells` per side.
pub fn checkerboard(size: u32, cells: u32) -> image::RgbaImage {
    let cell = (size / cells.max(1)).max(1);
    image::RgbaImage::from_fn(size, size, |x, y| {
        if ((x / cell) + (y / cell)).is_multiple_of(2) {
            image::Rgba([232, 230, 222, 255])
        } else {
            image::Rgba([38, 84, 190, 255])
        }
    })
}

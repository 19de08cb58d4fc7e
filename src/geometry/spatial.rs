//! Nearest-neighbour queries over point sets (a k-d tree from kiddo).

use glam::Vec3;
use kiddo::{ImmutableKdTree, SquaredEuclidean};
use rayon::prelude::*;

/// A static point set with nearest-neighbour queries.
pub struct PointIndex {
    tree: ImmutableKdTree<f32, 3>,
    len: usize,
}

impl PointIndex {
    /// None for an empty set.
    pub fn new(points: &[Vec3]) -> Option<PointIndex> {
        if points.is_empty() {
            return None;
        }
        let raw: Vec<[f32; 3]> = points.iter().map(|p| p.to_array()).collect();
        let tree = ImmutableKdTree::new_from_slice(&raw).ok()?;
        Some(PointIndex { tree, len: points.len() })
    }
    pub fn len(&self) -> usize {
        self.len
    }
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }
    /// (index, squared distance) of the nearest point.
    pub fn nearest(&self, q: Vec3) -> (usize, f32) {
        let r = self.tree.query(&q.to_array()).nearest_one::<SquaredEuclidean<f32>>().execute();
        (r.item as usize, r.distance)
    }
    /// Indices of the `k` nearest points (fewer when the set is smaller), nearest first.
    pub(crate) fn nearest_k(&self, q: Vec3, k: usize) -> Vec<usize> {
        let Some(k) = std::num::NonZeroUsize::new(k.min(self.len)) else { return Vec::new() };
        self.tree
            .query(&q.to_array())
            .nearest_n::<SquaredEuclidean<f32>>(k)
            .execute()
            .into_iter()
            .map(|r| r.item as usize)
            .collect()
    }
    /// Nearest point of every query, in parallel.
    pub fn nearest_all(&self, queries: &[Vec3]) -> Vec<(usize, f32)> {
        queries.par_iter().map(|&q| self.nearest(q)).collect()
    }
}

/// Symmetric Chamfer distance: mean squared nearest distance both ways.
pub fn chamfer_squared(a: &[Vec3], b: &[Vec3]) -> Option<f32> {
    let (ia, ib) = (PointIndex::new(a)?, PointIndex::new(b)?);
    let ab: f64 = ib.nearest_all(a).iter().map(|&(_, d)| d as f64).sum::<f64>() / a.len() as f64;
    let ba: f64 = ia.nearest_all(b).iter().map(|&(_, d)| d as f64).sum::<f64>() / b.len() as f64;
    Some((ab + ba) as f32)
}

/// Every `len / max`-th point, so at most about `max` remain (deterministic).
pub(crate) fn stride_subsample(points: &[Vec3], max: usize) -> Vec<Vec3> {
    if points.len() <= max || max == 0 {
        return points.to_vec();
    }
    let step = points.len().div_ceil(max);
    points.iter().step_by(step).copied().collect()
}

/// The point of triangle (a, b, c) closest to `p`, with its barycentric coordinates
/// (Voronoi regions of the vertices, then the edges, then the face).
pub fn closest_point_on_triangle(p: Vec3, a: Vec3, b: Vec3, c: Vec3) -> (Vec3, [f32; 3]) {
    let (ab, ac, ap) = (b - a, c - a, p - a);
    let (d1, d2) = (ab.dot(ap), ac.dot(ap));
    if d1 <= 0.0 && d2 <= 0.0 {
        return (a, [1.0, 0.0, 0.0]);
    }
    let bp = p - b;
    let (d3, d4) = (ab.dot(bp), ac.dot(bp));
    if d3 >= 0.0 && d4 <= d3 {
        return (b, [0.0, 1.0, 0.0]);
    }
    let vc = d1 * d4 - d3 * d2;
    if vc <= 0.0 && d1 >= 0.0 && d3 <= 0.0 {
        let v = d1 / (d1 - d3);
        return (a + ab * v, [1.0 - v, v, 0.0]);
    }
    let cp = p - c;
    let (d5, d6) = (ab.dot(cp), ac.dot(cp));
    if d6 >= 0.0 && d5 <= d6 {
        return (c, [0.0, 0.0, 1.0]);
    }
    let vb = d5 * d2 - d1 * d6;
    if vb <= 0.0 && d2 >= 0.0 && d6 <= 0.0 {
        let w = d2 / (d2 - d6);
        return (a + ac * w, [1.0 - w, 0.0, w]);
    }
    let va = d3 * d6 - d5 * d4;
    if va <= 0.0 && (d4 - d3) >= 0.0 && (d5 - d6) >= 0.0 {
        let w = (d4 - d3) / ((d4 - d3) + (d5 - d6));
        return (b + (c - b) * w, [0.0, 1.0 - w, w]);
    }
    let denom = va + vb + vc;
    if denom.abs() < 1e-30 {
        // Degenerate triangle: its nearest vertex.
        let best = [(a, 0), (b, 1), (c, 2)]
            .into_iter()
            .min_by(|x, y| x.0.distance_squared(p).total_cmp(&y.0.distance_squared(p)))
            .map_or(0, |x| x.1);
        let mut bary = [0.0; 3];
        bary[best] = 1.0;
        return ([a, b, c][best], bary);
    }
    let (v, w) = (vb / denom, vc / denom);
    (a + ab * v + ac * w, [1.0 - v - w, v, w])
}

/// A point on a mesh surface: the three vertices of its triangle and its barycentric weights
/// (a vertex of no triangle: itself three times with weights 1, 0, 0).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SurfacePoint {
    pub vertices: [usize; 3],
    pub weights: [f32; 3],
    pub point: Vec3,
}

/// Closest points on a triangle mesh, found among the triangles around the nearest few
/// vertices (exact where the mesh is fine against its curvature, which is where nearest
/// vertices would instead snap a point to the vertex grid).
pub struct SurfaceIndex<'a> {
    positions: &'a [Vec3],
    faces: &'a [[u32; 3]],
    vertex_index: PointIndex,
    /// Faces around each vertex, as offsets into `incident`.
    offsets: Vec<usize>,
    incident: Vec<u32>,
}

impl<'a> SurfaceIndex<'a> {
    /// None for no vertices.
    pub fn new(positions: &'a [Vec3], faces: &'a [[u32; 3]]) -> Option<SurfaceIndex<'a>> {
        let n = positions.len();
        let vertex_index = PointIndex::new(positions)?;
        let mut counts = vec![0usize; n + 1];
        for f in faces.iter().filter(|f| f.iter().all(|&v| (v as usize) < n)) {
            for &v in f {
                counts[v as usize + 1] += 1;
            }
        }
        for i in 0..n {
            counts[i + 1] += counts[i];
        }
        let mut fill = counts.clone();
        let mut incident = vec![0u32; counts[n]];
        for (fi, f) in faces.iter().enumerate().filter(|(_, f)| f.iter().all(|&v| (v as usize) < n)) {
            for &v in f {
                incident[fill[v as usize]] = fi as u32;
                fill[v as usize] += 1;
            }
        }
        Some(SurfaceIndex { positions, faces, vertex_index, offsets: counts, incident })
    }

    /// The closest surface point to `q` on the triangles around its 3 nearest vertices.
    pub fn closest(&self, q: Vec3) -> SurfacePoint {
        let nearest = self
            .vertex_index
            .tree
            .query(&q.to_array())
            .nearest_n::<SquaredEuclidean<f32>>(std::num::NonZeroUsize::new(3).unwrap_or(std::num::NonZeroUsize::MIN))
            .execute();
        let first = nearest.first().map_or(0, |r| r.item as usize);
        let mut best = SurfacePoint { vertices: [first; 3], weights: [1.0, 0.0, 0.0], point: self.positions[first] };
        let mut best_d = best.point.distance_squared(q);
        for r in &nearest {
            let v = r.item as usize;
            for &fi in &self.incident[self.offsets[v]..self.offsets[v + 1]] {
                let f = self.faces[fi as usize].map(|i| i as usize);
                let (p, w) =
                    closest_point_on_triangle(q, self.positions[f[0]], self.positions[f[1]], self.positions[f[2]]);
                let d = p.distance_squared(q);
                if d < best_d {
                    best_d = d;
                    best = SurfacePoint { vertices: f, weights: w, point: p };
                }
            }
        }
        best
    }

    /// [`SurfaceIndex::closest`] of every query, in parallel.
    pub(crate) fn closest_all(&self, queries: &[Vec3]) -> Vec<SurfacePoint> {
        queries.par_iter().map(|&q| self.closest(q)).collect()
    }
}

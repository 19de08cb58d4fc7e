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
pub fn stride_subsample(points: &[Vec3], max: usize) -> Vec<Vec3> {
    if points.len() <= max || max == 0 {
        return points.to_vec();
    }
    let step = points.len().div_ceil(max);
    points.iter().step_by(step).copied().collect()
}

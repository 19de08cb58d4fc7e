//! Point-set sampling and clean-up: farthest point sampling, k-NN outlier removal.

use glam::Vec3;
use kiddo::{ImmutableKdTree, SquaredEuclidean};
use rayon::prelude::*;
use std::num::NonZeroUsize;

/// Deterministic farthest point sampling: start at `start`, then repeatedly take the point
/// farthest from everything taken so far. Returns indices (all of them when k >= n).
pub fn farthest_point_sampling(points: &[Vec3], k: usize, start: usize) -> Vec<usize> {
    let n = points.len();
    if n == 0 || k == 0 {
        return Vec::new();
    }
    if k >= n {
        return (0..n).collect();
    }
    let mut chosen = Vec::with_capacity(k);
    let mut nearest = vec![f32::INFINITY; n];
    let mut current = start.min(n - 1);
    for _ in 0..k {
        chosen.push(current);
        let c = points[current];
        nearest.par_iter_mut().zip(points.par_iter()).for_each(|(d, p)| *d = d.min(p.distance_squared(c)));
        // The farthest point; ties go to the lowest index, so runs repeat exactly.
        current = nearest
            .par_iter()
            .copied()
            .enumerate()
            .reduce(|| (0, f32::NEG_INFINITY), |a, b| if b.1 > a.1 || (b.1 == a.1 && b.0 < a.0) { b } else { a })
            .0;
    }
    chosen
}

/// Soft landmarks from end points of source vertices: `count` of the given `(vertex, end)`
/// pairs spread over the source by farthest point sampling (among the given vertices, from the
/// first), each vertex paired with the target vertex nearest its end. Empty without a target.
pub(crate) fn spread_snapped_pairs(
    source: &[Vec3],
    ends: &[(usize, Vec3)],
    target: &[Vec3],
    count: usize,
) -> Vec<(usize, Vec3)> {
    let Some(index) = crate::geometry::spatial::PointIndex::new(target) else { return Vec::new() };
    spread_pairs(source, ends, count).into_iter().map(|(i, end)| (i, target[index.nearest(end).0])).collect()
}

/// `count` of the given `(vertex, point)` pairs spread over the source by farthest point
/// sampling (among the given vertices, from the first), as they are.
pub(crate) fn spread_pairs(source: &[Vec3], pairs: &[(usize, Vec3)], count: usize) -> Vec<(usize, Vec3)> {
    let points: Vec<Vec3> = pairs.iter().map(|&(i, _)| source[i]).collect();
    farthest_point_sampling(&points, count, 0).into_iter().map(|k| pairs[k]).collect()
}

/// Mean distance from each point to its `k` nearest other points.
fn mean_knn_distance(points: &[Vec3], k: usize) -> Vec<f32> {
    if points.len() < 2 || k == 0 {
        return vec![0.0; points.len()];
    }
    let raw: Vec<[f32; 3]> = points.iter().map(|p| p.to_array()).collect();
    let Ok(tree) = ImmutableKdTree::<f32, 3>::new_from_slice(&raw) else { return vec![0.0; points.len()] };
    let want = NonZeroUsize::new((k + 1).min(points.len())).unwrap_or(NonZeroUsize::MIN);
    raw.par_iter()
        .map(|q| {
            let found = tree.query(q).nearest_n::<SquaredEuclidean<f32>>(want).execute();
            // The query point itself comes back at distance 0: skip one zero.
            let mut skipped = false;
            let mut sum = 0.0f32;
            let mut count = 0;
            for r in found {
                if !skipped && r.distance == 0.0 {
                    skipped = true;
                    continue;
                }
                if count < k {
                    sum += r.distance.sqrt();
                    count += 1;
                }
            }
            if count == 0 { 0.0 } else { sum / count as f32 }
        })
        .collect()
}

/// Keep points whose mean distance to their `k` nearest neighbours is below mean + `sigmas`·σ
/// of that quantity over the whole set (the reference uses k = 10, 2σ). Returns kept indices.
pub(crate) fn remove_outliers(points: &[Vec3], k: usize, sigmas: f32) -> Vec<usize> {
    let d = mean_knn_distance(points, k);
    if d.is_empty() {
        return Vec::new();
    }
    let n = d.len() as f64;
    let mean = d.iter().map(|&v| v as f64).sum::<f64>() / n;
    let var = d.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / n;
    let limit = (mean + sigmas as f64 * var.sqrt()) as f32;
    (0..points.len()).filter(|&i| d[i] < limit || d[i] <= mean as f32).collect()
}

//! Losses on burn tensors: Chamfer distance (nearest neighbours from a k-d tree, found on the
//! values and then gathered so gradients flow), the reference's edge energy and a true ARAP
//! energy against the rest shape with per-vertex best-fit rotations.

use crate::geometry::spatial::PointIndex;
use burn::prelude::*;
use burn::tensor::TensorData;
use glam::Vec3;
use nalgebra::Matrix3;
use rayon::prelude::*;

pub fn points_tensor(points: &[Vec3], device: &Device) -> Tensor<2> {
    let flat: Vec<f32> = points.iter().flat_map(|p| p.to_array()).collect();
    Tensor::<2>::from_data(TensorData::new(flat, [points.len(), 3]), device)
}

pub fn tensor_points(t: &Tensor<2>) -> Vec<Vec3> {
    let v = t.clone().detach().into_data().try_to_vec::<f32>().unwrap_or_default();
    v.chunks_exact(3).map(|c| Vec3::new(c[0], c[1], c[2])).collect()
}

/// A 1-element tensor's value (NaN when it cannot be read).
pub fn scalar(t: Tensor<1>) -> f32 {
    t.into_data().try_to_vec::<f32>().ok().and_then(|v| v.first().copied()).unwrap_or(f32::NAN)
}

pub(crate) fn index_tensor(idx: &[usize], device: &Device) -> Tensor<1, Int> {
    let v: Vec<i64> = idx.iter().map(|&i| i as i64).collect();
    Tensor::<1, Int>::from_data(TensorData::new(v, [idx.len()]), device)
}

/// A fixed point cloud to match: its k-d tree and its tensor are built once.
pub struct CloudTarget {
    pub points: Vec<Vec3>,
    index: PointIndex,
    tensor: Tensor<2>,
}

impl CloudTarget {
    pub fn new(points: Vec<Vec3>, device: &Device) -> Option<CloudTarget> {
        let index = PointIndex::new(&points)?;
        let tensor = points_tensor(&points, device);
        Some(CloudTarget { points, index, tensor })
    }
}

/// Squared Chamfer distance, mean both ways: mean_i min_j |x_i - y_j|² + mean_j min_i |x_i - y_j|².
pub fn chamfer(pred: Tensor<2>, target: &CloudTarget) -> Tensor<1> {
    let device = pred.device();
    let pred_points = tensor_points(&pred);
    let to_target: Vec<usize> = target.index.nearest_all(&pred_points).into_iter().map(|(i, _)| i).collect();
    let forward = (pred.clone() - target.tensor.clone().select(0, index_tensor(&to_target, &device)))
        .powi_scalar(2)
        .sum_dim(1)
        .mean();
    let Some(pred_index) = PointIndex::new(&pred_points) else { return forward };
    let to_pred: Vec<usize> = pred_index.nearest_all(&target.points).into_iter().map(|(i, _)| i).collect();
    let backward =
        (pred.select(0, index_tensor(&to_pred, &device)) - target.tensor.clone()).powi_scalar(2).sum_dim(1).mean();
    forward + backward
}

/// Directed pairs (i, j) of neighbouring points, with the rest shape they came from.
pub struct Neighbourhood {
    pub pairs: Vec<(usize, usize)>,
    pub rest: Vec<Vec3>,
    i: Tensor<1, Int>,
    j: Tensor<1, Int>,
}

impl Neighbourhood {
    fn from_pairs(pairs: Vec<(usize, usize)>, rest: Vec<Vec3>, device: &Device) -> Neighbourhood {
        let (is, js): (Vec<usize>, Vec<usize>) = pairs.iter().copied().unzip();
        Neighbourhood { i: index_tensor(&is, device), j: index_tensor(&js, device), pairs, rest }
    }

    /// Each point with its `k` nearest points in the rest shape (the point itself included,
    /// as the reference does for point clouds).
    pub fn knn(rest: &[Vec3], k: usize, device: &Device) -> Neighbourhood {
        let raw: Vec<[f32; 3]> = rest.iter().map(|p| p.to_array()).collect();
        let k = k.clamp(1, rest.len().max(1));
        let pairs: Vec<(usize, usize)> = match kiddo::ImmutableKdTree::<f32, 3>::new_from_slice(&raw) {
            Ok(tree) => raw
                .par_iter()
                .enumerate()
                .flat_map_iter(|(i, q)| {
                    let n = std::num::NonZeroUsize::new(k).unwrap_or(std::num::NonZeroUsize::MIN);
                    tree.query(q)
                        .nearest_n::<kiddo::SquaredEuclidean<f32>>(n)
                        .execute()
                        .into_iter()
                        .map(move |r| (i, r.item as usize))
                })
                .collect(),
            Err(_) => Vec::new(),
        };
        Neighbourhood::from_pairs(pairs, rest.to_vec(), device)
    }

    /// Mesh one-rings, truncated or padded with the vertex itself to `k` entries per vertex
    /// (the reference's 18).
    pub fn mesh(rest: &[Vec3], faces: &[[u32; 3]], k: usize, device: &Device) -> Neighbourhood {
        let mut ring: Vec<Vec<usize>> = vec![Vec::new(); rest.len()];
        for f in faces {
            for a in 0..3 {
                for b in 0..3 {
                    if a != b {
                        let (u, v) = (f[a] as usize, f[b] as usize);
                        if !ring[u].contains(&v) {
                            ring[u].push(v);
                        }
                    }
                }
            }
        }
        let mut pairs = Vec::with_capacity(rest.len() * k);
        for (i, r) in ring.iter_mut().enumerate() {
            r.sort_unstable();
            r.truncate(k);
            pairs.extend(r.iter().map(|&j| (i, j)));
            pairs.extend(std::iter::repeat_n((i, i), k - r.len()));
        }
        Neighbourhood::from_pairs(pairs, rest.to_vec(), device)
    }

    pub(crate) fn point_count(&self) -> usize {
        self.rest.len()
    }
}

/// The reference's "ARAP" term: sum of squared neighbour distances / N (a membrane energy
/// with no rest shape: it shrinks everything a little).
pub(crate) fn edge_energy(x: Tensor<2>, nb: &Neighbourhood) -> Tensor<1> {
    let n = nb.point_count().max(1) as f32;
    (x.clone().select(0, nb.i.clone()) - x.select(0, nb.j.clone())).powi_scalar(2).sum() / n
}

/// As-rigid-as-possible energy against the rest shape: sum over pairs of
/// |(x_i - x_j) - R_i (r_i - r_j)|² / N, with each R_i the best-fit rotation of the current
/// neighbourhood (found on the values, then held fixed: the usual local step of ARAP).
pub fn arap_energy(x: Tensor<2>, nb: &Neighbourhood) -> Tensor<1> {
    let device = x.device();
    let n = nb.point_count();
    let rotations = best_fit_rotations(&tensor_points(&x), nb);
    let rotated: Vec<f32> = nb
        .pairs
        .iter()
        .flat_map(|&(i, j)| {
            let e = nb.rest[i] - nb.rest[j];
            let r = rotations[i] * nalgebra::Vector3::new(e.x, e.y, e.z);
            [r.x, r.y, r.z]
        })
        .collect();
    let rotated = Tensor::<2>::from_data(TensorData::new(rotated, [nb.pairs.len(), 3]), &device);
    let edges = x.clone().select(0, nb.i.clone()) - x.select(0, nb.j.clone());
    (edges - rotated).powi_scalar(2).sum() / n.max(1) as f32
}

/// Each point's best-fit rotation of its rest neighbourhood onto its current one (Kabsch via
/// SVD of M_i = sum_j e'_ij e_ij^T, reflections flipped out): ARAP's local step.
pub(crate) fn best_fit_rotations(current: &[Vec3], nb: &Neighbourhood) -> Vec<Matrix3<f32>> {
    let n = nb.point_count();
    let mut cov = vec![Matrix3::<f32>::zeros(); n];
    for &(i, j) in &nb.pairs {
        let e_now = current[i] - current[j];
        let e_rest = nb.rest[i] - nb.rest[j];
        cov[i] += nalgebra::Vector3::new(e_now.x, e_now.y, e_now.z)
            * nalgebra::Vector3::new(e_rest.x, e_rest.y, e_rest.z).transpose();
    }
    cov.par_iter().map(crate::geometry::align::nearest_rotation).collect()
}

//! Non-rigid ICP on the source mesh itself: as-rigid-as-possible to the *source's* rest shape
//! (one-ring edges, per-vertex rotations), pulled by nearest points in both directions, with a
//! stiffness that falls stage by stage, each step solved exactly with a sparse Cholesky factor.
//!
//! Why this and not only the deformation graph: the graph refinement starts from the flow's
//! output as its rest shape and moves by gradient steps, so a stretch the flow made is kept, and
//! a pull at one end of a long shape travels along it one neighbourhood per step (hundreds of
//! Adam steps for a 40:1 tube). Here the rest shape is the source, so a stretch costs, and
//! every step is a global solve: a rope pulled at both ends slides as a whole (issue #17).

use crate::geometry::spatial::{SurfaceIndex, SurfacePoint};
use faer::linalg::solvers::Solve;
use faer::sparse::linalg::solvers::{Llt, SymbolicLlt};
use faer::sparse::{SparseColMat, Triplet};
use glam::{DVec3, Vec3};
use nalgebra::{Matrix3, Vector3};
use rayon::prelude::*;
use std::sync::atomic::{AtomicBool, Ordering};

/// One-ring graph of a triangle mesh: each undirected edge once, (i < j).
pub fn mesh_edges(vertex_count: usize, faces: &[[u32; 3]]) -> Vec<(usize, usize)> {
    let mut edges: Vec<(usize, usize)> = faces
        .iter()
        .flat_map(|f| [(f[0], f[1]), (f[1], f[2]), (f[2], f[0])])
        .map(|(a, b)| (a as usize, b as usize))
        .filter(|&(a, b)| a != b && a < vertex_count && b < vertex_count)
        .map(|(a, b)| (a.min(b), a.max(b)))
        .collect();
    edges.sort_unstable();
    edges.dedup();
    edges
}

/// Settings of [`arap_icp`].
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default)]
pub struct ArapIcpSettings {
    /// ARAP weight relative to the data term at the first and the last stage (geometric in between).
    pub stiffness_start: f64,
    pub stiffness_end: f64,
    pub stages: usize,
    /// Correspond-rotate-solve rounds per stage (at most: see `settle_distance`).
    pub iterations_per_stage: usize,
    /// Weight of the target-to-source pulls (each target point pulls its nearest vertex),
    /// relative to the source-to-target ones, after scaling by the two point counts.
    pub reverse_weight: f64,
    /// Pulls longer than this (in the normalised space, where both shapes fit the unit
    /// sphere) are dropped: a part the flow left far from the target is not dragged across.
    pub max_pull: f32,
    /// A stage ends early once a round moves the vertices less than this on average.
    pub settle_distance: f64,
    /// Weight of each user landmark's pull (its source vertex to its target point) against one
    /// vertex's closest-point pull: a landmark is a few vertices' say against thousands.
    pub landmark_weight: f64,
    /// A pull whose two ends face directions more than this many degrees apart is dropped (the
    /// deformed vertex's normal against the surface's at the point it would be pulled to): a
    /// heel is not pulled onto an ankle's side, nor a sheet onto its back face. 180 (or more) is
    /// off, the refinement as it was made before this setting; off is left out of the record and
    /// a record without it reads as off, so folders made before it keep their keys.
    #[serde(skip_serializing_if = "normal_test_is_off", default = "normal_test_off")]
    pub max_normal_angle: f32,
}

fn normal_test_off() -> f32 {
    180.0
}

fn normal_test_is_off(angle: &f32) -> bool {
    *angle >= 180.0 || angle.is_nan()
}

/// Vertex normals turned to point out of the shape: area-weighted, flipped as a whole where the
/// faces' winding encloses a negative volume (a mesh stored inside out still compares with a
/// right one). None without faces (a point cloud has no normals here).
fn outward_normals(positions: &[Vec3], faces: &[[u32; 3]]) -> Option<Vec<Vec3>> {
    if faces.is_empty() {
        return None;
    }
    let sign = outward_sign(positions, faces);
    Some(crate::geometry::mesh::vertex_normals(positions, faces).into_iter().map(|n| n * sign).collect())
}

/// -1 where the faces' winding encloses a negative volume (normals point in), else 1.
fn outward_sign(positions: &[Vec3], faces: &[[u32; 3]]) -> f32 {
    if crate::geometry::mesh::signed_volume6(positions, faces) < 0.0 { -1.0 } else { 1.0 }
}

/// The normal at a closest point, blended from its triangle's vertex normals.
fn normal_at(normals: &[Vec3], c: &SurfacePoint) -> Vec3 {
    (0..3).map(|a| normals[c.vertices[a]] * c.weights[a]).sum::<Vec3>().normalize_or_zero()
}

impl Default for ArapIcpSettings {
    fn default() -> Self {
        ArapIcpSettings {
            stiffness_start: 100.0,
            stiffness_end: 1.0,
            stages: 5,
            iterations_per_stage: 80,
            reverse_weight: 1.0,
            max_pull: 0.3,
            settle_distance: 1e-5,
            landmark_weight: 50.0,
            max_normal_angle: normal_test_off(),
        }
    }
}

/// Result of [`arap_icp`].
pub struct ArapIcpOutcome {
    pub positions: Vec<Vec3>,
    pub iterations: usize,
    pub cancelled: bool,
}

/// Best rotation of each vertex's rest one-ring onto its current one (Kabsch, reflections
/// flipped out).
fn rotations(rest: &[DVec3], current: &[DVec3], edges: &[(usize, usize)]) -> Vec<Matrix3<f64>> {
    let mut cov = vec![Matrix3::<f64>::zeros(); rest.len()];
    for &(i, j) in edges {
        let (e0, e1) = (rest[i] - rest[j], current[i] - current[j]);
        let m = Vector3::new(e1.x, e1.y, e1.z) * Vector3::new(e0.x, e0.y, e0.z).transpose();
        // The edge belongs to both ends' one-rings (the sign cancels in the outer product).
        cov[i] += m;
        cov[j] += m;
    }
    cov.par_iter().map(crate::geometry::align::nearest_rotation).collect()
}

/// What a refinement deforms and onto what: the source mesh at rest (`rest`, `faces`: the shape
/// ARAP keeps), where it starts (`start`, the flow's output, one position per rest vertex), the
/// target (`target`, `target_faces`; no faces: a point cloud) and soft landmark pulls
/// (source vertex, target point). One value instead of six arguments, so a caller names each.
#[derive(Clone, Copy, Debug)]
pub struct RefineProblem<'a> {
    pub rest: &'a [Vec3],
    pub faces: &'a [[u32; 3]],
    pub start: &'a [Vec3],
    pub target: &'a [Vec3],
    pub target_faces: &'a [[u32; 3]],
    /// Each weighs `landmark_weight` in every round, whatever its distance (a landmark the user
    /// set is not an outlier); out-of-range vertices and non-finite points are skipped.
    pub landmarks: &'a [(usize, Vec3)],
}

impl<'a> RefineProblem<'a> {
    /// Deform `rest` (starting at `start`) onto `target`, no landmarks.
    pub fn new(
        rest: &'a [Vec3],
        faces: &'a [[u32; 3]],
        start: &'a [Vec3],
        target: &'a [Vec3],
        target_faces: &'a [[u32; 3]],
    ) -> Self {
        RefineProblem { rest, faces, start, target, target_faces, landmarks: &[] }
    }
    /// The same problem with these landmark pulls.
    pub fn with_landmarks(self, landmarks: &'a [(usize, Vec3)]) -> Self {
        RefineProblem { landmarks, ..self }
    }
}

/// Deform the problem's mesh onto its target. The pulls go to the closest points on the
/// surfaces, not to the nearest vertices: a vertex grid would hold a sliding shape in place.
/// None when there is nothing to solve (no vertices or no target points) or the factorisation
/// fails.
pub fn arap_icp(problem: &RefineProblem, settings: &ArapIcpSettings, cancel: &AtomicBool) -> Option<ArapIcpOutcome> {
    let RefineProblem { rest, faces, start, target, target_faces, landmarks } = *problem;
    let n = rest.len();
    if n == 0 || start.len() != n || target.is_empty() {
        return None;
    }
    let edges = mesh_edges(n, faces);
    let rest_d: Vec<DVec3> = rest.iter().map(|p| p.as_dvec3()).collect();
    let mut current: Vec<DVec3> = start.iter().map(|p| p.as_dvec3()).collect();
    let target_surface = SurfaceIndex::new(target, target_faces)?;
    let reverse_scale = settings.reverse_weight * n as f64 / target.len() as f64;
    // The normal test needs faces on both sides; the source's winding is judged on its rest
    // shape once (a fold the flow made must not flip the whole mesh's normals).
    let normal_test = (!normal_test_is_off(&settings.max_normal_angle))
        .then(|| {
            let target_normals = outward_normals(target, target_faces)?;
            let rest_sign = outward_sign(rest, faces);
            (!faces.is_empty()).then_some((target_normals, rest_sign, settings.max_normal_angle.to_radians().cos()))
        })
        .flatten();
    // A small pull to the current position keeps vertices without pulls (a component that
    // nothing matched) where they are, and the matrix positive definite.
    let damping = 1e-4;
    let mut symbolic: Option<SymbolicLlt<usize>> = None;
    let stages = settings.stages.max(1);
    let mut done = 0;
    for stage in 0..stages {
        let f = if stages == 1 { 1.0 } else { stage as f64 / (stages - 1) as f64 };
        let alpha = settings.stiffness_start * (settings.stiffness_end / settings.stiffness_start).powf(f);
        for _ in 0..settings.iterations_per_stage.max(1) {
            if cancel.load(Ordering::Relaxed) {
                return Some(ArapIcpOutcome {
                    positions: current.iter().map(|p| p.as_vec3()).collect(),
                    iterations: done,
                    cancelled: true,
                });
            }
            let now: Vec<Vec3> = current.iter().map(|p| p.as_vec3()).collect();
            let current_normals: Option<Vec<Vec3>> = normal_test.as_ref().map(|(_, sign, _)| {
                crate::geometry::mesh::vertex_normals(&now, faces).into_iter().map(|v| v * *sign).collect()
            });
            // Whether a pull is kept: the deformed vertex `i` to closest point `c` on the target,
            // and target vertex `k` to closest point `c` on the deformed source.
            let forward_kept = |i: usize, c: &SurfacePoint| match (&normal_test, &current_normals) {
                (Some((target_normals, _, min_cos)), Some(own)) => own[i].dot(normal_at(target_normals, c)) >= *min_cos,
                _ => true,
            };
            let reverse_kept = |k: usize, c: &SurfacePoint| match (&normal_test, &current_normals) {
                (Some((target_normals, _, min_cos)), Some(own)) => target_normals[k].dot(normal_at(own, c)) >= *min_cos,
                _ => true,
            };
            // Pulls: each vertex to its closest target point, each target vertex on the closest
            // point of the deformed source (shared by that triangle's three vertices).
            let mut diag = vec![damping; n];
            let mut rhs: Vec<DVec3> = current.iter().map(|p| *p * damping).collect();
            let mut triplets: Vec<Triplet<usize, usize, f64>> =
                Vec::with_capacity(n + 2 * edges.len() + 6 * target.len());
            let max_pull_sq = settings.max_pull * settings.max_pull;
            for (i, c) in target_surface.closest_all(&now).into_iter().enumerate() {
                if c.point.distance_squared(now[i]) > max_pull_sq || !forward_kept(i, &c) {
                    continue;
                }
                diag[i] += 1.0;
                rhs[i] += c.point.as_dvec3();
            }
            for &(i, q) in landmarks.iter().filter(|(i, q)| *i < n && q.is_finite()) {
                diag[i] += settings.landmark_weight;
                rhs[i] += q.as_dvec3() * settings.landmark_weight;
            }
            let current_surface = SurfaceIndex::new(&now, faces)?;
            for (k, (q, c)) in target.iter().zip(current_surface.closest_all(target)).enumerate() {
                if c.point.distance_squared(*q) > max_pull_sq || !reverse_kept(k, &c) {
                    continue;
                }
                for a in 0..3 {
                    let wa = c.weights[a] as f64 * reverse_scale;
                    rhs[c.vertices[a]] += q.as_dvec3() * wa;
                    for b in 0..3 {
                        let w = wa * c.weights[b] as f64;
                        if c.vertices[a] == c.vertices[b] {
                            diag[c.vertices[a]] += w;
                        } else if w != 0.0 {
                            triplets.push(Triplet::new(c.vertices[a], c.vertices[b], w));
                        }
                    }
                }
            }
            // ARAP: sum over edges of w |(x_i - x_j) - (R_i + R_j)/2 (p_i - p_j)|^2, times alpha.
            let rots = rotations(&rest_d, &current, &edges);
            for &(i, j) in &edges {
                diag[i] += alpha;
                diag[j] += alpha;
                triplets.push(Triplet::new(i, j, -alpha));
                triplets.push(Triplet::new(j, i, -alpha));
                let e = rest_d[i] - rest_d[j];
                let r = (rots[i] + rots[j]) * Vector3::new(e.x, e.y, e.z) * (0.5 * alpha);
                let r = DVec3::new(r.x, r.y, r.z);
                rhs[i] += r;
                rhs[j] -= r;
            }
            triplets.extend(diag.iter().enumerate().map(|(i, &d)| Triplet::new(i, i, d)));
            let matrix = SparseColMat::<usize, f64>::try_new_from_triplets(n, n, &triplets).ok()?;
            if symbolic.is_none() {
                symbolic = Some(SymbolicLlt::try_new(matrix.symbolic(), faer::Side::Lower).ok()?);
            }
            let llt = Llt::try_new_with_symbolic(symbolic.clone()?, matrix.as_ref(), faer::Side::Lower).ok()?;
            let b = faer::Mat::<f64>::from_fn(n, 3, |i, c| rhs[i][c]);
            let x = llt.solve(&b);
            let mut moved = 0.0;
            for (i, p) in current.iter_mut().enumerate() {
                let next = DVec3::new(x[(i, 0)], x[(i, 1)], x[(i, 2)]);
                moved += next.distance(*p);
                *p = next;
            }
            done += 1;
            // A stage that has settled ends early (a slide still moving does not).
            if moved / (n as f64) < settings.settle_distance {
                break;
            }
        }
    }
    Some(ArapIcpOutcome {
        positions: current.iter().map(|p| p.as_vec3()).collect(),
        iterations: done,
        cancelled: false,
    })
}

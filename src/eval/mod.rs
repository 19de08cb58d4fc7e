//! Evaluation: the metrics of the SRIF paper's supplementary material (landmark geodesic
//! error normalised by sqrt(area), cumulative error curve, coverage, bijectivity, Dirichlet
//! energy), with geodesic distances from the heat method.

pub mod dataset;
pub mod harness;
pub mod plot;
pub mod shard;

use crate::geometry::Mesh;
use faer::linalg::solvers::Solve;
use faer::sparse::{SparseColMat, Triplet};
use glam::DVec3;

#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    #[error("the mesh has no faces: geodesics need a surface")]
    NoFaces,
    #[error("sparse factorisation failed: {0}")]
    Factorisation(String),
    #[error("{0}")]
    Bad(String),
}

fn cot(a: DVec3, b: DVec3) -> f64 {
    let c = a.cross(b).length();
    if c < 1e-300 { 0.0 } else { a.dot(b) / c }
}

/// Heat time factor used by the evaluation: t = factor × (mean edge length)². Crane et al.
/// suggest 1; on the MakeHuman body (edges from 0.003 to 0.65, mean 0.10) factor 1 gives a
/// 13 % mean relative error against exact geodesics, 3 gives 1.8 % and 10 gives 3.4 % (the
/// same numbers potpourri3d's non-robust solver gives), while on regular meshes 3 costs
/// little (tests/eval.rs measures both).
pub const HEAT_TIME_FACTOR: f64 = 3.0;

/// Geodesic distances on a triangle mesh by the heat method (Crane, Weischedel and Wardetzky):
/// diffuse heat from a source for a short time, normalise its gradient, and recover the
/// distance from a Poisson equation. Both systems are factorised once (sparse Cholesky).
pub struct HeatGeodesics {
    positions: Vec<DVec3>,
    faces: Vec<[usize; 3]>,
    heat: faer::sparse::linalg::solvers::Llt<usize, f64>,
    poisson: faer::sparse::linalg::solvers::Llt<usize, f64>,
    area: f64,
    /// Connected component of each vertex: heat never crosses between components, so
    /// distances to other components are infinite.
    components: Vec<usize>,
}

impl HeatGeodesics {
    /// `time_factor` scales the heat time t = factor × (mean edge length)²; 1 is the method's choice.
    pub fn new(mesh: &Mesh, time_factor: f64) -> Result<HeatGeodesics, EvalError> {
        if mesh.faces.is_empty() {
            return Err(EvalError::NoFaces);
        }
        let n = mesh.positions.len();
        let positions: Vec<DVec3> = mesh.positions.iter().map(|p| p.as_dvec3()).collect();
        let faces: Vec<[usize; 3]> = mesh.faces.iter().map(|f| f.map(|i| i as usize)).collect();
        // Cotangent stiffness L (positive semi-definite) and lumped mass M.
        let mut l: Vec<Triplet<usize, usize, f64>> = Vec::with_capacity(faces.len() * 12);
        let mut mass = vec![0.0f64; n];
        let mut edge_sum = 0.0;
        let mut area = 0.0;
        for f in &faces {
            let p = f.map(|i| positions[i]);
            let a = 0.5 * (p[1] - p[0]).cross(p[2] - p[0]).length();
            area += a;
            for k in 0..3 {
                mass[f[k]] += a / 3.0;
                let (i, j, o) = (f[(k + 1) % 3], f[(k + 2) % 3], f[k]);
                // The angle at o faces edge (i, j).
                let w = 0.5 * cot(positions[i] - positions[o], positions[j] - positions[o]);
                l.push(Triplet::new(i, j, -w));
                l.push(Triplet::new(j, i, -w));
                l.push(Triplet::new(i, i, w));
                l.push(Triplet::new(j, j, w));
                edge_sum += (positions[i] - positions[j]).length();
            }
        }
        let h = edge_sum / (3 * faces.len()) as f64;
        let t = time_factor * h * h;
        let heat_triplets: Vec<Triplet<usize, usize, f64>> = l
            .iter()
            .map(|e| Triplet::new(e.row, e.col, t * e.val))
            .chain((0..n).map(|i| Triplet::new(i, i, mass[i])))
            .collect();
        // L is singular (constants): a tiny mass term pins the free constant.
        let poisson_triplets: Vec<Triplet<usize, usize, f64>> =
            l.iter().copied().chain((0..n).map(|i| Triplet::new(i, i, 1e-9 * mass[i]))).collect();
        let build =
            |tr: &[Triplet<usize, usize, f64>]| -> Result<faer::sparse::linalg::solvers::Llt<usize, f64>, EvalError> {
                let m = SparseColMat::<usize, f64>::try_new_from_triplets(n, n, tr)
                    .map_err(|e| EvalError::Factorisation(format!("{e:?}")))?;
                m.sp_cholesky(faer::Side::Lower).map_err(|e| EvalError::Factorisation(e.to_string()))
            };
        let components = mesh.component_labels();
        Ok(HeatGeodesics {
            heat: build(&heat_triplets)?,
            poisson: build(&poisson_triplets)?,
            positions,
            faces,
            area,
            components,
        })
    }

    pub fn area(&self) -> f64 {
        self.area
    }

    pub fn vertex_count(&self) -> usize {
        self.positions.len()
    }

    pub fn position(&self, i: usize) -> DVec3 {
        self.positions[i]
    }

    /// Whether two vertices lie on the same connected component.
    pub fn connected(&self, a: usize, b: usize) -> bool {
        self.components.get(a).is_some_and(|c| Some(c) == self.components.get(b))
    }

    /// Distance from vertex `source` to every vertex (0 at the source, infinite on other
    /// connected components).
    pub fn distances_from(&self, source: usize) -> Vec<f64> {
        let n = self.positions.len();
        let rhs = faer::col::Col::<f64>::from_fn(n, |i| if i == source { 1.0 } else { 0.0 });
        let u = self.heat.solve(&rhs);
        // Per face: X = -grad u / |grad u|; accumulate its integrated divergence at the vertices.
        let mut div = vec![0.0f64; n];
        for f in &self.faces {
            let p = f.map(|i| self.positions[i]);
            let normal = (p[1] - p[0]).cross(p[2] - p[0]);
            let double_area = normal.length();
            if double_area < 1e-300 {
                continue;
            }
            let nn = normal / double_area;
            let mut grad = DVec3::ZERO;
            for k in 0..3 {
                let e = p[(k + 2) % 3] - p[(k + 1) % 3];
                grad += u[f[k]] * nn.cross(e);
            }
            let g = grad / double_area;
            let len = g.length();
            if len < 1e-300 {
                continue;
            }
            let x = -g / len;
            for k in 0..3 {
                let (i, j, o) = (f[k], f[(k + 1) % 3], f[(k + 2) % 3]);
                let (e1, e2) = (p[(k + 1) % 3] - p[k], p[(k + 2) % 3] - p[k]);
                let cot_at_o = cot(self.positions[i] - self.positions[o], self.positions[j] - self.positions[o]);
                let cot_at_j = cot(self.positions[i] - self.positions[j], self.positions[o] - self.positions[j]);
                div[i] += 0.5 * (cot_at_o * e1.dot(x) + cot_at_j * e2.dot(x));
            }
        }
        let rhs = faer::col::Col::<f64>::from_fn(n, |i| div[i]);
        let phi = self.poisson.solve(&rhs);
        let mine = self.components[source];
        let mut d: Vec<f64> = (0..n).map(|i| if self.components[i] == mine { phi[i] } else { f64::INFINITY }).collect();
        let base = d[source];
        let (mut sum, mut count) = (0.0, 0usize);
        for v in d.iter_mut().filter(|v| v.is_finite()) {
            *v -= base;
            sum += *v;
            count += 1;
        }
        // The sign depends on the Laplacian's convention: distances grow away from the source.
        if sum / (count.max(1) as f64) < 0.0 {
            for v in d.iter_mut().filter(|v| v.is_finite()) {
                *v = -*v;
            }
        }
        d
    }
}

/// Fraction of target vertices hit by the map (the paper's coverage).
pub fn coverage(s2t: &[usize], target_vertices: usize) -> f64 {
    let mut hit = vec![false; target_vertices];
    for &j in s2t {
        if let Some(h) = hit.get_mut(j) {
            *h = true;
        }
    }
    hit.iter().filter(|&&h| h).count() as f64 / target_vertices.max(1) as f64
}

/// Mean round-trip displacement, S→T→S and T→S→T averaged, in units of sqrt(area) of each
/// shape (Euclidean here; the displacement of a vertex from where the round trip brings it).
pub fn bijectivity(source: &Mesh, target: &Mesh, s2t: &[usize], t2s: &[usize]) -> f64 {
    let trip = |m: &Mesh, there: &[usize], back: &[usize]| {
        let norm = (m.area() as f64).sqrt().max(1e-300);
        let sum: f64 = there
            .iter()
            .enumerate()
            .filter_map(|(i, &j)| back.get(j).map(|&k| m.positions[i].distance(m.positions[k]) as f64))
            .sum();
        sum / there.len().max(1) as f64 / norm
    };
    0.5 * (trip(source, s2t, t2s) + trip(target, t2s, s2t))
}

/// Dirichlet energy of the map seen as the function p ↦ position of f(p) on the target:
/// ½ Σ_edges w_ij |f(p_i) − f(p_j)|² with cotangent weights of the source, divided by the
/// target's area. Cotangent weights do not change when the source is scaled, and the sum
/// scales with the target's area, so the value depends on neither shape's scale; the
/// identity of a mesh onto itself gives exactly 1, and a jagged map gives more.
pub fn dirichlet_energy(source: &Mesh, target: &Mesh, s2t: &[usize]) -> f64 {
    let mut e = 0.0;
    for f in &source.faces {
        let p = f.map(|i| source.positions[i as usize].as_dvec3());
        for k in 0..3 {
            let (i, j, o) = (f[(k + 1) % 3] as usize, f[(k + 2) % 3] as usize, k);
            let w = 0.5 * cot(p[(k + 1) % 3] - p[o], p[(k + 2) % 3] - p[o]);
            let (Some(&a), Some(&b)) = (s2t.get(i), s2t.get(j)) else { continue };
            let d = (target.positions[a] - target.positions[b]).as_dvec3();
            e += 0.5 * w * d.length_squared();
        }
    }
    e / (target.area() as f64).max(1e-300)
}

/// Landmark (or dense) geodesic error: for each pair (p, q) with p on the source and q its true
/// match on the target, d_T(f(p), q) / sqrt(area(T)). Where f(p) lands on another connected
/// component than q there is no geodesic; the Euclidean distance stands in (a lower bound),
/// and [`GeodesicErrors::cross_component`] counts how often that happened.
pub fn geodesic_errors(geodesics: &HeatGeodesics, s2t: &[usize], pairs: &[(usize, usize)]) -> GeodesicErrors {
    let norm = geodesics.area().sqrt().max(1e-300);
    let n = geodesics.vertex_count();
    let mut cross_component = 0;
    let mut missing = 0;
    // One heat solve per distinct true match q.
    let mut by_target: std::collections::BTreeMap<usize, Vec<usize>> = std::collections::BTreeMap::new();
    for (k, &(_, q)) in pairs.iter().enumerate() {
        by_target.entry(q).or_default().push(k);
    }
    let mut errors = vec![f64::NAN; pairs.len()];
    for (&q, ks) in &by_target {
        if q >= n {
            missing += ks.len();
            continue;
        }
        let d = geodesics.distances_from(q);
        for &k in ks {
            let p = pairs[k].0;
            let Some(&fp) = s2t.get(p).filter(|&&fp| fp < n) else {
                missing += 1;
                continue;
            };
            errors[k] = if d[fp].is_finite() {
                d[fp].max(0.0) / norm
            } else {
                cross_component += 1;
                geodesics.position(fp).distance(geodesics.position(q)) / norm
            };
        }
    }
    GeodesicErrors { errors, cross_component, missing }
}

/// Per-pair errors of [`geodesic_errors`] (NaN where the map or the truth has no entry).
#[derive(Clone, Debug, Default)]
pub struct GeodesicErrors {
    pub errors: Vec<f64>,
    /// Matches that landed on another connected component than the true one.
    pub cross_component: usize,
    /// Pairs whose source vertex has no entry in the map (or an out-of-range one).
    pub missing: usize,
}

/// Fraction of errors within each threshold (the cumulative error curve).
/// NaN errors (no match) count as misses at every threshold.
pub fn cumulative_curve(errors: &[f64], thresholds: &[f64]) -> Vec<f64> {
    thresholds.iter().map(|&t| errors.iter().filter(|&&e| e <= t).count() as f64 / errors.len().max(1) as f64).collect()
}

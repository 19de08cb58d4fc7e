//! Non-rigid refinement of the flow's result onto the target with an embedded deformation
//! graph: nodes by farthest point sampling, each vertex bound to its 3 nearest nodes with
//! Gaussian weights, a rotation (axis-angle) and a translation per node, optimised with Adam
//! against a data term (nearest target points, refreshed periodically), Chamfer distance, ARAP
//! between neighbouring nodes and rotation smoothness.

use super::flow::loss::{CloudTarget, chamfer, index_tensor as ints, points_tensor, tensor_points};
use crate::geometry::sampling::farthest_point_sampling;
use crate::geometry::spatial::PointIndex;
use burn::module::{Module, Param};
use burn::optim::{AdamConfig, GradientsParams};
use burn::prelude::*;
use burn::tensor::TensorData;
use glam::Vec3;
use kiddo::{ImmutableKdTree, SquaredEuclidean};
use serde::{Deserialize, Serialize};
use std::num::NonZeroUsize;
use std::sync::atomic::{AtomicBool, Ordering};

pub mod arap_icp;
pub mod extremities;
pub use arap_icp::{ArapIcpSettings, RefineProblem};
pub use extremities::{ExtremityMatches, ExtremitySettings};

/// Which refinement runs after the flow.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum RefineMethod {
    /// Embedded deformation graph on the flow's output, Adam on data + Chamfer + node ARAP
    /// (the reference implementation's refinement).
    Graph,
    /// Non-rigid ICP on the mesh: ARAP to the source's rest shape, closest surface points both
    /// ways, falling stiffness, exact sparse solves ([`arap_icp`]). The default: it wins on
    /// every benchmark pair (BENCHMARKS.md, issue #17).
    #[default]
    ArapIcp,
}

/// Settings of the refinement (the reference's weights: 0.01 data, 1 ARAP, 1 Chamfer, 0.2
/// rotation smoothness; Adam 5e-3; nearest neighbours refreshed every 100 iterations).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct RefineSettings {
    /// Graph nodes (at most half the vertices).
    pub nodes: usize,
    /// Neighbouring nodes per node for the ARAP and smoothness terms.
    pub node_neighbours: usize,
    pub iterations: usize,
    pub learning_rate: f64,
    pub data_weight: f32,
    pub chamfer_weight: f32,
    pub arap_weight: f32,
    pub smooth_weight: f32,
    pub refresh_every: usize,
    /// Gaussian width of the vertex-node weights, in multiples of the mean node spacing.
    pub sigma_spacing: f32,
    pub method: RefineMethod,
    /// Settings of [`RefineMethod::ArapIcp`].
    pub arap_icp: ArapIcpSettings,
    /// After ARAP-ICP, match the shapes' extremities given its map and refine again from the
    /// flow's result with the new matches as landmarks ([`extremities`]); None: one pass, as
    /// the refinement was made before this setting. None is left out of the record and a record
    /// without it reads as None, so folders made before it keep their keys.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub extremities: Option<ExtremitySettings>,
}

impl Default for RefineSettings {
    fn default() -> Self {
        RefineSettings {
            nodes: 400,
            node_neighbours: 8,
            iterations: 300,
            learning_rate: 5e-3,
            data_weight: 0.01,
            chamfer_weight: 1.0,
            arap_weight: 1.0,
            smooth_weight: 0.2,
            refresh_every: 100,
            sigma_spacing: 20.0,
            method: RefineMethod::default(),
            arap_icp: ArapIcpSettings::default(),
            extremities: Some(ExtremitySettings::default()),
        }
    }
}

#[derive(Module, Debug)]
struct NodeParams {
    axis_angle: Param<Tensor<2>>,
    translation: Param<Tensor<2>>,
}

fn column(t: &Tensor<2>, c: usize) -> Tensor<2> {
    t.clone().slice([0..t.dims()[0], c..c + 1])
}

/// Rotation matrices of axis-angle rows, as three [M, 3] tensors (the rows of each R).
/// Rodrigues' formula, written so it stays differentiable at zero rotation.
fn rotation_rows(a: Tensor<2>) -> [Tensor<2>; 3] {
    let theta = (a.clone().powi_scalar(2).sum_dim(1) + 1e-12).sqrt();
    let k = a / theta.clone();
    let (s, c1) = (theta.clone().sin(), theta.cos().neg() + 1.0);
    let (x, y, z) = (column(&k, 0), column(&k, 1), column(&k, 2));
    let r00 = (y.clone().powi_scalar(2) + z.clone().powi_scalar(2)).neg() * c1.clone() + 1.0;
    let r11 = (x.clone().powi_scalar(2) + z.clone().powi_scalar(2)).neg() * c1.clone() + 1.0;
    let r22 = (x.clone().powi_scalar(2) + y.clone().powi_scalar(2)).neg() * c1.clone() + 1.0;
    let r01 = z.clone().neg() * s.clone() + x.clone() * y.clone() * c1.clone();
    let r02 = y.clone() * s.clone() + x.clone() * z.clone() * c1.clone();
    let r10 = z.clone() * s.clone() + x.clone() * y.clone() * c1.clone();
    let r12 = x.clone().neg() * s.clone() + y.clone() * z.clone() * c1.clone();
    let r20 = y.clone().neg() * s.clone() + x.clone() * z.clone() * c1.clone();
    let r21 = x * s + y * z * c1;
    [Tensor::cat(vec![r00, r01, r02], 1), Tensor::cat(vec![r10, r11, r12], 1), Tensor::cat(vec![r20, r21, r22], 1)]
}

/// R (as rows) applied to vectors, all [P, 3].
fn rotate(rows: &[Tensor<2>; 3], v: Tensor<2>) -> Tensor<2> {
    Tensor::cat(rows.iter().map(|r| (r.clone() * v.clone()).sum_dim(1)).collect(), 1)
}

/// Result of [`refine`].
#[derive(Clone, Debug)]
pub struct RefineOutcome {
    pub positions: Vec<Vec3>,
    /// Chamfer distance to the target before and after.
    pub chamfer_before: f32,
    pub chamfer_after: f32,
    pub iterations: usize,
    pub cancelled: bool,
    /// What the extremity matching found (None: not asked for, or the graph refinement).
    pub extremities: Option<ExtremityMatches>,
}

/// Refine the flow's output (`problem.start`) onto the target mesh by `settings.method`. The
/// problem's rest mesh is the source before the flow (ARAP-ICP keeps its shape; a source point
/// cloud, with no faces, falls back to the deformation graph, which ignores the landmarks).
pub fn refine_mesh(problem: &RefineProblem, settings: &RefineSettings, cancel: &AtomicBool) -> Option<RefineOutcome> {
    let RefineProblem { rest, faces, start, target, target_faces, landmarks } = *problem;
    if settings.method == RefineMethod::Graph || faces.is_empty() || rest.len() != start.len() {
        return refine(start, target, settings, cancel);
    }
    if start.len() < 4 || target.len() < 4 {
        return None;
    }
    let chamfer_before = crate::geometry::spatial::chamfer_squared(start, target)?;
    let solve = |landmarks: &[(usize, Vec3)]| {
        arap_icp::arap_icp(&problem.with_landmarks(landmarks), &settings.arap_icp, cancel)
    };
    let mut out = solve(landmarks)?;
    let mut iterations = out.iterations;
    let mut found = None;
    if let Some(x) = &settings.extremities
        && !out.cancelled
    {
        let matches = match_extremities_after(rest, faces, &out.positions, target, target_faces, x);
        if !matches.matched.is_empty() {
            // The second pass starts from the flow's result again, not from the first pass's:
            // what the first pass pulled onto the wrong limb would otherwise have to be pulled off.
            let with: Vec<(usize, Vec3)> =
                landmarks.iter().copied().chain(matches.matched.iter().map(|&(i, j, _)| (i, target[j]))).collect();
            out = solve(&with)?;
            iterations += out.iterations;
        }
        found = Some(matches);
    }
    let chamfer_after = crate::geometry::spatial::chamfer_squared(&out.positions, target)?;
    Some(RefineOutcome {
        positions: out.positions,
        chamfer_before,
        chamfer_after,
        iterations,
        cancelled: out.cancelled,
        extremities: found,
    })
}

/// The extremities of the source (at rest) and the target matched through the map that
/// `deformed` (the source after a refinement) gives: each vertex to its nearest target vertex.
fn match_extremities_after(
    rest: &[Vec3],
    faces: &[[u32; 3]],
    deformed: &[Vec3],
    target: &[Vec3],
    target_faces: &[[u32; 3]],
    settings: &ExtremitySettings,
) -> ExtremityMatches {
    let Some(index) = PointIndex::new(target) else { return ExtremityMatches::default() };
    let s2t: Vec<usize> = index.nearest_all(deformed).into_iter().map(|(j, _)| j).collect();
    let source = extremities::ShapeExtremities::find(rest, faces, settings.radius);
    let target = extremities::ShapeExtremities::find(target, target_faces, settings.radius);
    extremities::match_extremities(&source, &target, &s2t, settings)
}

/// Deform `vertices` (the flow's output) onto `target` with the embedded deformation graph.
pub fn refine(
    vertices: &[Vec3],
    target: &[Vec3],
    settings: &RefineSettings,
    cancel: &AtomicBool,
) -> Option<RefineOutcome> {
    let n = vertices.len();
    if n < 4 || target.len() < 4 {
        return None;
    }
    // An unusable BURN_DEVICE leaves the shape as it is (the caller reports no refinement).
    let device = crate::pipeline::burn_device().ok()?.autodiff();
    let m = settings.nodes.clamp(4, (n / 2).max(4));
    let node_idx = farthest_point_sampling(vertices, m, 0);
    let nodes: Vec<Vec3> = node_idx.iter().map(|&i| vertices[i]).collect();
    let m = nodes.len();
    let raw: Vec<[f32; 3]> = nodes.iter().map(|p| p.to_array()).collect();
    let tree = ImmutableKdTree::<f32, 3>::new_from_slice(&raw).ok()?;
    // Node graph: each node's nearest other nodes; the spacing sets the weights' width.
    let k_nodes = NonZeroUsize::new((settings.node_neighbours + 1).min(m)).unwrap_or(NonZeroUsize::MIN);
    let mut edge_i = Vec::new();
    let mut edge_j = Vec::new();
    let mut spacing = 0.0f64;
    for (i, q) in raw.iter().enumerate() {
        let found = tree.query(q).nearest_n::<SquaredEuclidean<f32>>(k_nodes).execute();
        let mut first = true;
        for r in found.into_iter().filter(|r| r.item as usize != i) {
            if first {
                spacing += (r.distance as f64).sqrt();
                first = false;
            }
            edge_i.push(i);
            edge_j.push(r.item as usize);
        }
    }
    let sigma = (settings.sigma_spacing as f64 * spacing / m as f64).max(1e-6) as f32;
    // Vertex bindings: 3 nearest nodes, Gaussian weights normalised per vertex.
    let k3 = NonZeroUsize::new(3.min(m)).unwrap_or(NonZeroUsize::MIN);
    let mut pair_node = Vec::with_capacity(n * 3);
    let mut pair_offset = Vec::with_capacity(n * 9);
    let mut pair_weight = Vec::with_capacity(n * 3);
    for v in vertices {
        let found = tree.query(&v.to_array()).nearest_n::<SquaredEuclidean<f32>>(k3).execute();
        let mut ws: Vec<(usize, f32)> =
            found.iter().map(|r| (r.item as usize, (-r.distance / (2.0 * sigma * sigma)).exp())).collect();
        while ws.len() < 3 {
            ws.push((ws[0].0, 0.0));
        }
        let total: f32 = ws.iter().map(|w| w.1).sum::<f32>().max(1e-12);
        for (node, w) in ws {
            pair_node.push(node);
            pair_offset.extend((*v - nodes[node]).to_array());
            pair_weight.push(w / total);
        }
    }
    let p = pair_node.len();
    let pair_node_t = ints(&pair_node, &device);
    let offsets = Tensor::<2>::from_data(TensorData::new(pair_offset, [p, 3]), &device);
    let weights = Tensor::<2>::from_data(TensorData::new(pair_weight, [p, 1]), &device);
    let nodes_t = points_tensor(&nodes, &device);
    let (ei, ej) = (ints(&edge_i, &device), ints(&edge_j, &device));
    let rest_edges = nodes_t.clone().select(0, ei.clone()) - nodes_t.clone().select(0, ej.clone());

    let mut params = NodeParams {
        axis_angle: Param::from_tensor(Tensor::<2>::zeros([m, 3], &device)),
        translation: Param::from_tensor(Tensor::<2>::zeros([m, 3], &device)),
    };
    let mut optimizer = AdamConfig::new().with_epsilon(1e-8).init();
    let cloud = CloudTarget::new(target.to_vec(), &device)?;
    let target_index = PointIndex::new(target)?;
    let target_t = points_tensor(target, &device);

    let warp = |params: &NodeParams| -> (Tensor<2>, [Tensor<2>; 3]) {
        let rows = rotation_rows(params.axis_angle.val());
        let pair_rows = [
            rows[0].clone().select(0, pair_node_t.clone()),
            rows[1].clone().select(0, pair_node_t.clone()),
            rows[2].clone().select(0, pair_node_t.clone()),
        ];
        let moved = rotate(&pair_rows, offsets.clone())
            + nodes_t.clone().select(0, pair_node_t.clone())
            + params.translation.val().select(0, pair_node_t.clone());
        let blended = (moved * weights.clone()).reshape([n, 3, 3]).sum_dim(1).reshape([n, 3]);
        (blended, rows)
    };
    let chamfer_before = crate::geometry::spatial::chamfer_squared(vertices, target)?;
    let mut data_idx: Option<Tensor<1, Int>> = None;
    let mut cancelled = false;
    let mut done = 0;
    for it in 0..settings.iterations {
        if cancel.load(Ordering::Relaxed) {
            cancelled = true;
            break;
        }
        let (current, rows) = warp(&params);
        if data_idx.is_none() || it % settings.refresh_every.max(1) == 0 {
            let pts = tensor_points(&current);
            let nn: Vec<usize> = target_index.nearest_all(&pts).into_iter().map(|(i, _)| i).collect();
            data_idx = Some(ints(&nn, &device));
        }
        let Some(idx) = data_idx.clone() else { break };
        let data = (current.clone() - target_t.clone().select(0, idx)).powi_scalar(2).sum_dim(1).mean();
        let cd = chamfer(current, &cloud);
        // ARAP between nodes: (g_i + t_i) - (g_j + t_j) should be R_i (g_i - g_j).
        let t = params.translation.val();
        let moved_edges = rest_edges.clone() + t.clone().select(0, ei.clone()) - t.select(0, ej.clone());
        let rows_i = [
            rows[0].clone().select(0, ei.clone()),
            rows[1].clone().select(0, ei.clone()),
            rows[2].clone().select(0, ei.clone()),
        ];
        let arap = (moved_edges - rotate(&rows_i, rest_edges.clone())).powi_scalar(2).sum() / m as f32;
        let smooth = {
            let mut acc: Option<Tensor<1>> = None;
            for r in &rows {
                let d = (r.clone().select(0, ei.clone()) - r.clone().select(0, ej.clone())).powi_scalar(2).mean();
                acc = Some(match acc {
                    None => d,
                    Some(a) => a + d,
                });
            }
            acc.unwrap_or_else(|| Tensor::<1>::zeros([1], &device))
        };
        let loss = data * settings.data_weight
            + cd * settings.chamfer_weight
            + arap * settings.arap_weight
            + smooth * settings.smooth_weight;
        let grads = GradientsParams::from_grads(loss.backward(), &params);
        params = optimizer.step(settings.learning_rate, params, grads);
        done = it + 1;
    }
    let positions = tensor_points(&warp(&params).0);
    let chamfer_after = crate::geometry::spatial::chamfer_squared(&positions, target)?;
    Some(RefineOutcome { positions, chamfer_before, chamfer_after, iterations: done, cancelled, extremities: None })
}

//! The dynamic Gaussian model (SC-GS style): canonical Gaussians, sparse control nodes that
//! carry them, and a small time-conditioned MLP giving every node a rotation and translation
//! at time t. Forward and hand-written backward.

use super::raster::{Splat, SplatGrad, normalize_quat, normalize_quat_backward, quat_to_mat, quat_to_mat_backward};
use crate::pipeline::flow::net::SeededRng;
use glam::{Mat3, Vec3};
use rayon::prelude::*;

/// The SH degree-0 constant: colour = 0.5 + C0 · f_dc (the 3DGS PLY convention).
pub(crate) const SH_C0: f32 = 0.282_094_8;

pub(crate) fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + (-x).exp())
}

/// One fully connected layer, weights row-major (outputs × inputs).
#[derive(Clone, Debug, PartialEq)]
pub struct Dense {
    pub inputs: usize,
    pub outputs: usize,
    pub weight: Vec<f32>,
    pub bias: Vec<f32>,
}

impl Dense {
    fn new(inputs: usize, outputs: usize, init_scale: f32, rng: &mut SeededRng) -> Dense {
        let weight = (0..inputs * outputs).map(|_| rng.uniform(init_scale)).collect();
        Dense { inputs, outputs, weight, bias: vec![0.0; outputs] }
    }
    /// rows × inputs -> rows × outputs.
    fn forward(&self, x: &[f32], rows: usize) -> Vec<f32> {
        let (ni, no) = (self.inputs, self.outputs);
        // Each output's dot product summed in one chain ran at an add's latency; with the
        // weights transposed, one input's share of every output is a sweep the compiler
        // vectorises. Each output still adds its products in input order, starting from -0.0
        // as the iterator's sum does, so the results are the same bits.
        let mut transposed = vec![0.0f32; ni * no];
        for o in 0..no {
            for i in 0..ni {
                transposed[i * no + o] = self.weight[o * ni + i];
            }
        }
        let mut y = vec![0.0f32; rows * no];
        y.par_chunks_mut(no).with_min_len(16).enumerate().for_each(|(r, out)| {
            out.fill(-0.0);
            for (i, &xv) in x[r * ni..(r + 1) * ni].iter().enumerate() {
                for (acc, w) in out.iter_mut().zip(&transposed[i * no..(i + 1) * no]) {
                    *acc += w * xv;
                }
            }
            for (v, b) in out.iter_mut().zip(&self.bias) {
                *v += b;
            }
        });
        y
    }
}

/// The time-conditioned node network: [PE(node position), PE(t)] -> (Δq (4), translation (3)).
#[derive(Clone, Debug, PartialEq)]
pub struct DeformNet {
    pub position_frequencies: usize,
    pub time_frequencies: usize,
    pub layers: Vec<Dense>,
    /// When set, the warp is the network's output at t minus its output at this time, so the
    /// scene at the anchor is exactly the canonical one. Stage 3 anchors t = 0: frame 0 is the
    /// source's own render, and a free warp there lets the in-betweens pull the source frame
    /// away from what the warm-up fitted (cow -> bull: frame 0 fell from 28 to 21 dB).
    pub anchor_time: Option<f32>,
    /// t is multiplied by this before its encoding. At 1 (the first models) every frequency but
    /// the lowest has a whole number of periods over [0, 1], so t = 1 encodes as t = 0 does but
    /// for two of its features; another scale tells the last frame from the first in all of them.
    pub time_scale: f32,
}

/// [x, sin(2^i π x), cos(2^i π x)] per component.
fn encode(values: &[f32], frequencies: usize, out: &mut Vec<f32>) {
    out.extend_from_slice(values);
    for i in 0..frequencies {
        let f = (1u32 << i) as f32 * std::f32::consts::PI;
        for &v in values {
            out.push((f * v).sin());
            out.push((f * v).cos());
        }
    }
}

impl DeformNet {
    pub fn new(hidden: usize, depth: usize, seed: u64) -> DeformNet {
        DeformNet::with_time_encoding(hidden, depth, seed, 6, 1.0)
    }
    /// [`DeformNet::new`] with `time_frequencies` frequencies of t (scaled by `time_scale`).
    pub(crate) fn with_time_encoding(
        hidden: usize,
        depth: usize,
        seed: u64,
        time_frequencies: usize,
        time_scale: f32,
    ) -> DeformNet {
        let (pf, tf) = (6, time_frequencies);
        let inputs = 3 * (1 + 2 * pf) + (1 + 2 * tf);
        let mut rng = SeededRng::new(seed);
        let mut layers = Vec::new();
        let mut width = inputs;
        for _ in 0..depth {
            layers.push(Dense::new(width, hidden, (6.0 / (width + hidden) as f32).sqrt(), &mut rng));
            width = hidden;
        }
        // A near-zero head, so training starts from the rest pose (SC-GS inits its heads at ~1e-5).
        layers.push(Dense::new(width, 7, 1e-4, &mut rng));
        DeformNet { position_frequencies: pf, time_frequencies: tf, layers, anchor_time: None, time_scale }
    }
    /// The same network with its warp held to the identity at `t` (see [`DeformNet::anchor_time`]).
    pub(crate) fn anchored_at(self, t: Option<f32>) -> DeformNet {
        DeformNet { anchor_time: t, ..self }
    }
    fn input_width(&self) -> usize {
        3 * (1 + 2 * self.position_frequencies) + (1 + 2 * self.time_frequencies)
    }
    fn inputs(&self, nodes: &[Vec3], t: f32) -> Vec<f32> {
        let mut x = Vec::with_capacity(nodes.len() * self.input_width());
        for p in nodes {
            encode(&p.to_array(), self.position_frequencies, &mut x);
            encode(&[t * self.time_scale], self.time_frequencies, &mut x);
        }
        x
    }
    /// Activations of every layer (input first, pre-ReLU values kept for the backward).
    fn forward(&self, nodes: &[Vec3], t: f32) -> Vec<Vec<f32>> {
        let rows = nodes.len();
        let mut acts = vec![self.inputs(nodes, t)];
        for (l, layer) in self.layers.iter().enumerate() {
            let mut y = layer.forward(&acts[l], rows);
            if l + 1 < self.layers.len() {
                y.iter_mut().for_each(|v| *v = v.max(0.0));
            }
            acts.push(y);
        }
        acts
    }
    /// Parameter gradients from dLoss/d(output) (rows × 7).
    fn backward(&self, acts: &[Vec<f32>], d_out: Vec<f32>, rows: usize) -> Vec<(Vec<f32>, Vec<f32>)> {
        let mut grads: Vec<(Vec<f32>, Vec<f32>)> = Vec::with_capacity(self.layers.len());
        let mut d_y = d_out;
        for (l, layer) in self.layers.iter().enumerate().rev() {
            let x = &acts[l];
            let (ni, no) = (layer.inputs, layer.outputs);
            let mut dw = vec![0.0f32; ni * no];
            dw.par_chunks_mut(ni).enumerate().for_each(|(o, row)| {
                for r in 0..rows {
                    let g = d_y[r * no + o];
                    if g != 0.0 {
                        for (w, xv) in row.iter_mut().zip(&x[r * ni..(r + 1) * ni]) {
                            *w += g * xv;
                        }
                    }
                }
            });
            let mut db = vec![0.0f32; no];
            for r in 0..rows {
                for o in 0..no {
                    db[o] += d_y[r * no + o];
                }
            }
            if l > 0 {
                let mut d_x = vec![0.0f32; rows * ni];
                d_x.par_chunks_mut(ni).enumerate().for_each(|(r, dx)| {
                    for o in 0..no {
                        let g = d_y[r * no + o];
                        if g != 0.0 {
                            for (d, w) in dx.iter_mut().zip(&layer.weight[o * ni..(o + 1) * ni]) {
                                *d += g * w;
                            }
                        }
                    }
                    // Through the ReLU of the layer below.
                    for (d, a) in dx.iter_mut().zip(&x[r * ni..(r + 1) * ni]) {
                        if *a <= 0.0 {
                            *d = 0.0;
                        }
                    }
                });
                d_y = d_x;
            }
            grads.push((dw, db));
        }
        grads.reverse();
        grads
    }
    pub(crate) fn parameter_count(&self) -> usize {
        self.layers.iter().map(|l| l.weight.len() + l.bias.len()).sum()
    }
}

/// Canonical Gaussians, nodes and network: everything needed to evaluate the scene at any t.
#[derive(Clone, Debug, PartialEq)]
pub struct SplatModel {
    pub means: Vec<Vec3>,
    pub log_scales: Vec<Vec3>,
    /// Unnormalised quaternions (w, x, y, z).
    pub rotations: Vec<[f32; 4]>,
    pub opacity_logits: Vec<f32>,
    pub f_dc: Vec<Vec3>,
    /// When set, each Gaussian's colour changes linearly over the morph: f_dc + t · rate. The
    /// frames are height codes, and a Gaussian that moves from one shape's height range into
    /// the other's must change colour; a constant one cannot show the target's own code.
    pub f_dc_rate: Option<Vec<Vec3>>,
    /// When set, each Gaussian's opacity logit changes over the morph: logit + rise · t +
    /// bump · 4t(1 - t). The bump leaves both ends alone, so a thin part the in-betweens lack
    /// may fade there and still show on the two shapes. The rise is above 0 for the Gaussians
    /// grown for the last frame alone (see `grow::grow_uncovered`), which start unseen at t = 0
    /// and appear toward t = 1; a source Gaussian's is 0, or below 0 where the fit let it fade
    /// out toward the end once the warp was frozen (`SplatSettings::end_fade`).
    pub opacity_time: Option<Vec<[f32; 2]>>,
    pub nodes: Vec<Vec3>,
    pub node_log_radius: Vec<f32>,
    /// Each Gaussian's 3 nearest nodes.
    pub binding: Vec<[u32; 3]>,
    /// Each node's nearest other nodes (for the ARAP term).
    pub node_neighbours: Vec<Vec<u32>>,
    pub net: DeformNet,
}

/// Every layer's activations of the node network, input first.
type Activations = Vec<Vec<f32>>;

/// Per node at time t: unit rotation, its matrix, translation.
#[derive(Clone, Debug)]
pub struct NodeMotion {
    pub raw: Vec<[f32; 4]>,
    pub rotation: Vec<[f32; 4]>,
    pub matrix: Vec<Mat3>,
    pub translation: Vec<Vec3>,
}

/// What the backward pass keeps of a forward.
pub struct DeformCache {
    pub t: Option<f32>,
    acts: Vec<Vec<f32>>,
    /// The network's activations at the anchor time, when the net is anchored.
    anchor_acts: Option<Vec<Vec<f32>>>,
    motion: Option<NodeMotion>,
}

/// Gradients with the model's shapes.
#[derive(Clone, Debug, Default)]
pub struct ModelGrad {
    pub means: Vec<Vec3>,
    pub log_scales: Vec<Vec3>,
    pub rotations: Vec<[f32; 4]>,
    pub opacity_logits: Vec<f32>,
    pub f_dc: Vec<Vec3>,
    /// Empty unless the model has a colour rate and the pass was at a time.
    pub f_dc_rate: Vec<Vec3>,
    /// (rise, bump) of each Gaussian; empty unless the model has an opacity over time and the
    /// pass was at a time. The rise's is 0 for a Gaussian whose rise is 0 (it stays 0).
    pub opacity_time: Vec<[f32; 2]>,
    pub node_log_radius: Vec<f32>,
    pub net: Vec<(Vec<f32>, Vec<f32>)>,
    /// The ARAP energy that was added (0 when none).
    pub arap: f32,
}

/// Per-Gaussian gradient contributions to its three nodes.
#[derive(Clone, Copy, Default)]
struct NodeShare {
    d_translation: [Vec3; 3],
    d_matrix: [Mat3; 3],
    d_quat: [[f32; 4]; 3],
    d_log_radius: [f32; 3],
}

impl SplatModel {
    pub fn len(&self) -> usize {
        self.means.len()
    }
    pub fn is_empty(&self) -> bool {
        self.means.is_empty()
    }

    /// Node rotations and translations at time t.
    #[cfg(test)]
    pub(crate) fn node_motion(&self, t: f32) -> (NodeMotion, Vec<Vec<f32>>) {
        let (motion, acts, _) = self.node_motion_with_anchor(t);
        (motion, acts)
    }

    /// [`SplatModel::node_motion`] and, for an anchored net, the activations at the anchor.
    fn node_motion_with_anchor(&self, t: f32) -> (NodeMotion, Activations, Option<Activations>) {
        let acts = self.net.forward(&self.nodes, t);
        let anchor_acts = self.net.anchor_time.map(|t0| self.net.forward(&self.nodes, t0));
        let mut out = acts[acts.len() - 1].clone();
        if let Some(a) = &anchor_acts {
            for (o, o0) in out.iter_mut().zip(&a[a.len() - 1]) {
                *o -= o0;
            }
        }
        let m = self.nodes.len();
        let mut motion = NodeMotion {
            raw: Vec::with_capacity(m),
            rotation: Vec::with_capacity(m),
            matrix: Vec::with_capacity(m),
            translation: Vec::with_capacity(m),
        };
        for k in 0..m {
            let o = &out[k * 7..k * 7 + 7];
            let raw = [1.0 + o[0], o[1], o[2], o[3]];
            let q = normalize_quat(raw);
            motion.raw.push(raw);
            motion.rotation.push(q);
            motion.matrix.push(quat_to_mat(q));
            motion.translation.push(Vec3::new(o[4], o[5], o[6]));
        }
        (motion, acts, anchor_acts)
    }

    /// Binding weights of Gaussian i: normalised exp(-d²/2r²) and the squared distances.
    fn weights(&self, i: usize) -> ([f32; 3], [f32; 3]) {
        self.weights_at(self.means[i], &self.binding[i])
    }

    /// Binding weights of a point `x` bound to `nodes`.
    fn weights_at(&self, x: Vec3, nodes: &[u32; 3]) -> ([f32; 3], [f32; 3]) {
        let mut d2 = [0.0f32; 3];
        let mut loge = [0.0f32; 3];
        for (k, &n) in nodes.iter().enumerate() {
            d2[k] = x.distance_squared(self.nodes[n as usize]);
            let r = self.node_log_radius[n as usize].exp();
            loge[k] = -d2[k] / (2.0 * r * r);
        }
        let top = loge.iter().cloned().fold(f32::NEG_INFINITY, f32::max);
        let e = [(loge[0] - top).exp(), (loge[1] - top).exp(), (loge[2] - top).exp()];
        let s = e[0] + e[1] + e[2];
        ([e[0] / s, e[1] / s, e[2] / s], d2)
    }

    /// Σ_k w_k q_k over Gaussian i's nodes (unnormalised).
    fn blended_rotation(&self, i: usize, w: &[f32; 3], motion: &NodeMotion) -> [f32; 4] {
        let mut blend = [0.0f32; 4];
        for (k, &n) in self.binding[i].iter().enumerate() {
            for c in 0..4 {
                blend[c] += w[k] * motion.rotation[n as usize][c];
            }
        }
        blend
    }

    /// Gaussian i's opacity logit at time t (None: canonical).
    pub(crate) fn opacity_logit_at(&self, i: usize, t: Option<f32>) -> f32 {
        let logit = self.opacity_logits[i];
        match (t, &self.opacity_time) {
            (Some(t), Some(time)) => logit + time[i][0] * t + time[i][1] * 4.0 * t * (1.0 - t),
            _ => logit,
        }
    }

    /// Gaussian i's largest opacity logit over the morph (what pruning reads: a Gaussian
    /// grown for the last frame is unseen at t = 0 and must not be pruned for it).
    pub(crate) fn peak_opacity_logit(&self, i: usize) -> f32 {
        [0.0, 0.25, 0.5, 0.75, 1.0].iter().map(|&t| self.opacity_logit_at(i, Some(t))).fold(f32::MIN, f32::max)
    }

    /// Whether Gaussian i was grown for the last frame (its opacity rises over t).
    pub(crate) fn is_grown(&self, i: usize) -> bool {
        self.opacity_time.as_ref().is_some_and(|time| time[i][0] > 0.0)
    }

    fn canonical_splat(&self, i: usize) -> Splat {
        Splat {
            mean: self.means[i],
            scale: Vec3::new(self.log_scales[i].x.exp(), self.log_scales[i].y.exp(), self.log_scales[i].z.exp()),
            rotation: quat_to_mat(normalize_quat(self.rotations[i])),
            opacity: sigmoid(self.opacity_logits[i]),
            color: Vec3::splat(0.5) + SH_C0 * self.f_dc[i],
        }
    }

    /// Where the nodes' motion takes a canonical point `x` bound to `nodes` with weights `w`:
    /// Σ_k w_k (R_k (x - p_k) + p_k + t_k), the blend every Gaussian's mean follows.
    fn blend_motion(&self, x: Vec3, nodes: &[u32; 3], w: &[f32; 3], motion: &NodeMotion) -> Vec3 {
        let mut moved = Vec3::ZERO;
        for (k, &n) in nodes.iter().enumerate() {
            let n = n as usize;
            let p = self.nodes[n];
            moved += w[k] * (motion.matrix[n] * (x - p) + p + motion.translation[n]);
        }
        moved
    }

    /// Each point's three nearest nodes, as Gaussians are bound when the model is made.
    pub(crate) fn bind_points(&self, points: &[Vec3]) -> Vec<[u32; 3]> {
        let Some(index) = crate::geometry::spatial::PointIndex::new(&self.nodes) else {
            return vec![[0; 3]; points.len()];
        };
        points
            .par_iter()
            .map(|&p| {
                let near = index.nearest_k(p, 3);
                let first = near.first().copied().unwrap_or(0) as u32;
                std::array::from_fn(|k| near.get(k).map_or(first, |&n| n as u32))
            })
            .collect()
    }

    /// Canonical points carried by the node warp to each of `times`: the scene's deformation
    /// applied to points that are not Gaussians (the source's vertices, whose Gaussians started
    /// there), so that point i at every time is one track: a correspondence over the morph.
    /// `binding` comes from [`SplatModel::bind_points`].
    pub(crate) fn warp_points(&self, points: &[Vec3], binding: &[[u32; 3]], times: &[f32]) -> Vec<Vec<Vec3>> {
        let weights: Vec<[f32; 3]> =
            points.par_iter().zip(binding).map(|(&p, nodes)| self.weights_at(p, nodes).0).collect();
        times
            .iter()
            .map(|&t| {
                let (motion, _, _) = self.node_motion_with_anchor(t);
                points
                    .par_iter()
                    .zip(binding)
                    .zip(&weights)
                    .map(|((&p, nodes), w)| self.blend_motion(p, nodes, w, &motion))
                    .collect()
            })
            .collect()
    }

    /// The Gaussians at time t (None: the canonical, undeformed scene).
    pub fn splats(&self, t: Option<f32>) -> (Vec<Splat>, DeformCache) {
        let Some(time) = t else {
            let splats = (0..self.len()).into_par_iter().map(|i| self.canonical_splat(i)).collect();
            return (splats, DeformCache { t: None, acts: Vec::new(), anchor_acts: None, motion: None });
        };
        let (motion, acts, anchor_acts) = self.node_motion_with_anchor(time);
        let splats = (0..self.len())
            .into_par_iter()
            .map(|i| {
                let mut s = self.canonical_splat(i);
                let (w, _) = self.weights(i);
                let moved = self.blend_motion(self.means[i], &self.binding[i], &w, &motion);
                let blend = self.blended_rotation(i, &w, &motion);
                s.mean = moved;
                s.rotation = quat_to_mat(normalize_quat(blend)) * s.rotation;
                if let Some(rate) = &self.f_dc_rate {
                    s.color += SH_C0 * time * rate[i];
                }
                if self.opacity_time.is_some() {
                    s.opacity = sigmoid(self.opacity_logit_at(i, Some(time)));
                }
                s
            })
            .collect();
        (splats, DeformCache { t: Some(time), acts, anchor_acts, motion: Some(motion) })
    }

    /// Gradients of every parameter from the rasteriser's per-splat gradients, plus the node
    /// ARAP term `arap_weight · mean ‖(p'_k - p'_j) - R_k (p_k - p_j)‖²` at the cache's time.
    pub fn backward(&self, cache: &DeformCache, grads: &[SplatGrad], arap_weight: f32) -> ModelGrad {
        let n = self.len();
        // Per Gaussian: d mean, d rotation, d log scale, d opacity logit, d colour, node shares.
        type GaussianShare = (Vec3, [f32; 4], Vec3, f32, Vec3, Option<NodeShare>);
        let shares: Vec<GaussianShare> = (0..n)
            .into_par_iter()
            .map(|i| {
                let g = &grads[i];
                let scale =
                    Vec3::new(self.log_scales[i].x.exp(), self.log_scales[i].y.exp(), self.log_scales[i].z.exp());
                let d_log_scale = g.scale * scale;
                let op = sigmoid(self.opacity_logit_at(i, cache.t));
                let d_logit = g.opacity * op * (1.0 - op);
                let d_fdc = g.color * SH_C0;
                let qc = normalize_quat(self.rotations[i]);
                let Some(motion) = &cache.motion else {
                    let d_q = normalize_quat_backward(self.rotations[i], quat_to_mat_backward(qc, &g.rotation));
                    return (g.mean, d_q, d_log_scale, d_logit, d_fdc, None);
                };
                let (w, d2) = self.weights(i);
                let x = self.means[i];
                let blend = self.blended_rotation(i, &w, motion);
                let qb = normalize_quat(blend);
                let rb = quat_to_mat(qb);
                let rc = quat_to_mat(qc);
                // R' = Rb Rc.
                let d_rc = rb.transpose() * g.rotation;
                let d_rb = g.rotation * rc.transpose();
                let d_blend = normalize_quat_backward(blend, quat_to_mat_backward(qb, &d_rb));
                let d_q = normalize_quat_backward(self.rotations[i], quat_to_mat_backward(qc, &d_rc));
                let mut d_x = Vec3::ZERO;
                let mut share = NodeShare::default();
                let mut g_w = [0.0f32; 3];
                for (k, &nk) in self.binding[i].iter().enumerate() {
                    let nk = nk as usize;
                    let p = self.nodes[nk];
                    let r = motion.matrix[nk];
                    let y = r * (x - p) + p + motion.translation[nk];
                    let q = motion.rotation[nk];
                    g_w[k] = g.mean.dot(y) + (0..4).map(|c| d_blend[c] * q[c]).sum::<f32>();
                    share.d_translation[k] = w[k] * g.mean;
                    let dx = x - p;
                    share.d_matrix[k] =
                        Mat3::from_cols(g.mean * (w[k] * dx.x), g.mean * (w[k] * dx.y), g.mean * (w[k] * dx.z));
                    share.d_quat[k] = [w[k] * d_blend[0], w[k] * d_blend[1], w[k] * d_blend[2], w[k] * d_blend[3]];
                    d_x += w[k] * (r.transpose() * g.mean);
                }
                // Softmax-style weights: dlog e_k = w_k (g_k - Σ w_j g_j).
                let mean_g = w[0] * g_w[0] + w[1] * g_w[1] + w[2] * g_w[2];
                for (k, &nk) in self.binding[i].iter().enumerate() {
                    let nk = nk as usize;
                    let r2 = (2.0 * self.node_log_radius[nk]).exp();
                    let d_loge = w[k] * (g_w[k] - mean_g);
                    d_x += d_loge * (-(x - self.nodes[nk]) / r2);
                    share.d_log_radius[k] = d_loge * d2[k] / r2;
                }
                (d_x, d_q, d_log_scale, d_logit, d_fdc, Some(share))
            })
            .collect();
        let mut out = ModelGrad {
            means: Vec::with_capacity(n),
            log_scales: Vec::with_capacity(n),
            rotations: Vec::with_capacity(n),
            opacity_logits: Vec::with_capacity(n),
            f_dc: Vec::with_capacity(n),
            f_dc_rate: Vec::new(),
            opacity_time: Vec::new(),
            node_log_radius: vec![0.0; self.nodes.len()],
            net: Vec::new(),
            arap: 0.0,
        };
        let m = self.nodes.len();
        let mut d_t = vec![Vec3::ZERO; m];
        let mut d_r = vec![Mat3::ZERO; m];
        let mut d_qn = vec![[0.0f32; 4]; m];
        for (i, (dx, dq, ds, dl, dc, share)) in shares.into_iter().enumerate() {
            out.means.push(dx);
            out.rotations.push(dq);
            out.log_scales.push(ds);
            out.opacity_logits.push(dl);
            out.f_dc.push(dc);
            if let Some(s) = share {
                for (k, &nk) in self.binding[i].iter().enumerate() {
                    let nk = nk as usize;
                    d_t[nk] += s.d_translation[k];
                    d_r[nk] += s.d_matrix[k];
                    for c in 0..4 {
                        d_qn[nk][c] += s.d_quat[k][c];
                    }
                    out.node_log_radius[nk] += s.d_log_radius[k];
                }
            }
        }
        if let (Some(t), Some(_)) = (cache.t, &self.f_dc_rate) {
            out.f_dc_rate = out.f_dc.iter().map(|&d| d * t).collect();
        }
        if let (Some(t), Some(_)) = (cache.t, &self.opacity_time) {
            let bump = 4.0 * t * (1.0 - t);
            // The true gradient of every rise: which ones train is the optimiser's choice
            // (a source Gaussian's only with `SplatSettings::end_fade`, once the warp is frozen).
            out.opacity_time = out.opacity_logits.iter().map(|&d| [d * t, d * bump]).collect();
        }
        let Some(motion) = &cache.motion else { return out };
        if arap_weight > 0.0 {
            out.arap = self.arap(motion, arap_weight, Some((&mut d_t, &mut d_r)));
        }
        // Node outputs: raw = [1 + o0, o1, o2, o3], q = raw/|raw|, R = R(q), T = o4..6.
        let mut d_out = vec![0.0f32; m * 7];
        for k in 0..m {
            let mut dq = quat_to_mat_backward(motion.rotation[k], &d_r[k]);
            for c in 0..4 {
                dq[c] += d_qn[k][c];
            }
            let d_raw = normalize_quat_backward(motion.raw[k], dq);
            d_out[k * 7..k * 7 + 4].copy_from_slice(&d_raw);
            d_out[k * 7 + 4..k * 7 + 7].copy_from_slice(&d_t[k].to_array());
        }
        out.net = match &cache.anchor_acts {
            // out = net(t) - net(t0): the anchor's pass gets the opposite gradient.
            Some(anchor) => {
                let negated: Vec<f32> = d_out.iter().map(|g| -g).collect();
                let at_anchor = self.net.backward(anchor, negated, m);
                let mut at_t = self.net.backward(&cache.acts, d_out, m);
                for ((w, b), (w0, b0)) in at_t.iter_mut().zip(&at_anchor) {
                    w.iter_mut().zip(w0).for_each(|(a, c)| *a += c);
                    b.iter_mut().zip(b0).for_each(|(a, c)| *a += c);
                }
                at_t
            }
            None => self.net.backward(&cache.acts, d_out, m),
        };
        out
    }

    /// The node ARAP energy (times `weight`), adding its gradient into `grads` when given.
    pub fn arap(&self, motion: &NodeMotion, weight: f32, grads: Option<(&mut Vec<Vec3>, &mut Vec<Mat3>)>) -> f32 {
        let edges: usize = self.node_neighbours.iter().map(|n| n.len()).sum();
        if edges == 0 {
            return 0.0;
        }
        let scale = weight / edges as f32;
        let mut energy = 0.0f32;
        let mut grads = grads;
        for (k, nbrs) in self.node_neighbours.iter().enumerate() {
            for &j in nbrs {
                let j = j as usize;
                let rest = self.nodes[k] - self.nodes[j];
                let moved = (self.nodes[k] + motion.translation[k]) - (self.nodes[j] + motion.translation[j]);
                let r = moved - motion.matrix[k] * rest;
                energy += r.length_squared();
                if let Some((d_t, d_r)) = grads.as_mut() {
                    let g = 2.0 * scale * r;
                    d_t[k] += g;
                    d_t[j] -= g;
                    d_r[k] -= Mat3::from_cols(g * rest.x, g * rest.y, g * rest.z);
                }
            }
        }
        energy * scale
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Why the time scale exists: at scale 1 every frequency above the lowest has whole periods
    /// over [0, 1], so t = 1 and t = 0 share all but two of their features; at 0.7 none match.
    #[test]
    fn a_time_scale_tells_the_last_frame_from_the_first() {
        let features = |t: f32, scale: f32| {
            let mut x = Vec::new();
            encode(&[t * scale], 6, &mut x);
            x
        };
        let same = |scale: f32| {
            features(0.0, scale).iter().zip(features(1.0, scale)).filter(|(a, b)| (**a - b).abs() < 1e-4).count()
        };
        assert_eq!(same(1.0), 13 - 2, "at scale 1 only t itself and cos(πt) differ");
        assert_eq!(same(0.7), 0);
    }
}

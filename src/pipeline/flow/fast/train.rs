//! The fast path's training step: the losses (Chamfer with k-d trees, ARAP or edge energy)
//! with their gradients between the forward and the backward sweep, and Adam.

use super::super::loss::{Neighbourhood, best_fit_rotations};
use super::{FastNet, Workspace, block_forward, block_size, keeps_activations, rk4_backward, rk4_grid};
use crate::geometry::spatial::PointIndex;
use glam::Vec3;
use rayon::prelude::*;

/// One evaluation of the loss and of every parameter's gradient.
pub struct LossAndGradient {
    pub total: f32,
    pub chamfer_source: f32,
    pub chamfer_target: f32,
    pub chamfer_intermediate: f32,
    /// The pointwise track term summed over the intermediates that have a track.
    pub track: f32,
    /// The landmark term at the end.
    pub landmarks: f32,
    pub regulariser: f32,
    pub gradient: Vec<f32>,
    pub evaluations: usize,
}

/// A cloud to match, with its index.
pub(crate) struct Cloud {
    pub points: Vec<Vec3>,
    index: PointIndex,
}

impl Cloud {
    pub fn new(points: Vec<Vec3>) -> Option<Cloud> {
        let index = PointIndex::new(&points)?;
        Some(Cloud { points, index })
    }
}

/// Squared Chamfer (mean both ways) of `pred` to `target`, adding `weight` x its gradient.
fn chamfer(pred: &[Vec3], target: &Cloud, weight: f32, grad: &mut [Vec3]) -> f32 {
    let n = pred.len() as f32;
    let m = target.points.len() as f32;
    let to_target = target.index.nearest_all(pred);
    let mut forward = 0.0f64;
    for (i, &(j, _)) in to_target.iter().enumerate() {
        let d = pred[i] - target.points[j];
        forward += d.length_squared() as f64;
        grad[i] += weight * 2.0 * d / n;
    }
    let Some(pred_index) = PointIndex::new(pred) else { return (forward / n as f64) as f32 };
    let to_pred = pred_index.nearest_all(&target.points);
    let mut backward = 0.0f64;
    for (j, &(i, _)) in to_pred.iter().enumerate() {
        let d = pred[i] - target.points[j];
        backward += d.length_squared() as f64;
        grad[i] += weight * 2.0 * d / m;
    }
    (forward / n as f64 + backward / m as f64) as f32
}

/// Mean squared distance of points to their own targets, (point, target) pairs, adding `weight`
/// x its gradient: the tracks (every point) and the landmarks (a few) alike.
fn pull_term(
    pred: &[Vec3],
    pairs: impl ExactSizeIterator<Item = (usize, Vec3)>,
    weight: f32,
    grad: &mut [Vec3],
) -> f32 {
    let n = pairs.len().max(1) as f32;
    let mut e = 0.0f64;
    for (i, q) in pairs {
        let d = pred[i] - q;
        e += d.length_squared() as f64;
        grad[i] += weight * 2.0 * d / n;
    }
    (e / n as f64) as f32
}

/// The ARAP (or edge) energy of `x` over `nb`, adding `weight` x its gradient.
fn regulariser(x: &[Vec3], nb: &Neighbourhood, arap: bool, weight: f32, grad: &mut [Vec3]) -> f32 {
    let n = nb.point_count().max(1) as f32;
    let rotations = arap.then(|| best_fit_rotations(x, nb));
    let mut e = 0.0f64;
    for &(i, j) in &nb.pairs {
        let mut r = x[i] - x[j];
        if let Some(rot) = &rotations {
            let rest = nb.rest[i] - nb.rest[j];
            let v = rot[i] * nalgebra::Vector3::new(rest.x, rest.y, rest.z);
            r -= Vec3::new(v.x, v.y, v.z);
        }
        e += r.length_squared() as f64;
        let g = weight * 2.0 * r / n;
        grad[i] += g;
        grad[j] -= g;
    }
    (e / n as f64) as f32
}

fn to_vec3(v: &[f32]) -> Vec<Vec3> {
    v.chunks_exact(3).map(|c| Vec3::new(c[0], c[1], c[2])).collect()
}

/// What one training step is evaluated on.
pub(crate) struct Batch<'a> {
    pub source: &'a [Vec3],
    pub source_target: &'a Cloud,
    pub target: &'a Cloud,
    pub intermediates: &'a [Cloud],
    /// Per intermediate, each point's target position (a track through the morph), or None.
    pub tracks: &'a [Option<Vec<Vec3>>],
    pub track_weight: f32,
    /// (point, where it must end): soft constraints at the last state.
    pub landmarks: &'a [(usize, Vec3)],
    pub landmark_weight: f32,
    /// Output times: 0, the intermediates', 1.
    pub times: &'a [f32],
    pub neighbourhood: &'a Neighbourhood,
    pub arap: bool,
    pub end_weight: f32,
    pub regulariser_weight: f32,
    pub learn_end_time: bool,
    pub steps_per_unit: usize,
}

/// The two sweeps of a training step through the RK4 steps: forward from the start states to
/// the states at the output times, and back from the losses' gradients at those times. The CPU
/// ([`Workspace`], blocks of points on every core) and the device (`flow::gpu`) run them; the
/// losses between them stay on the CPU either way.
pub(crate) trait Sweeps {
    /// The flow-space states at the grid's output times (flat n x 3 each), from the flat start
    /// states `x0`, keeping what the backward needs.
    fn forward(&mut self, net: &FastNet, x0: &[f32], grid: &[(f32, usize, f32)]) -> Result<Vec<Vec<f32>>, String>;
    /// From dL/d(state) at each output time (flat n x 3 each, flow space) back through the
    /// last forward: the layers' parameter gradients (in a vector of the layout's length),
    /// dL/dx0 and dL/dT.
    fn backward(
        &mut self,
        net: &FastNet,
        grid: &[(f32, usize, f32)],
        state_grads: &[Vec<f32>],
    ) -> Result<SweepGradient, String>;
}

/// What the backward sweep gives: the layers' gradients, dL/dx0 (flat) and dL/dT.
pub(crate) struct SweepGradient {
    pub params: Vec<f32>,
    pub start: Vec<f32>,
    pub end_time: f32,
}

impl Sweeps for Workspace {
    fn forward(&mut self, net: &FastNet, x0: &[f32], grid: &[(f32, usize, f32)]) -> Result<Vec<Vec<f32>>, String> {
        let n = x0.len() / 3;
        let keep = keeps_activations(net, n, grid);
        let block = block_size(n);
        let sizes: Vec<usize> = x0.chunks(block * 3).map(|c| c.len() / 3).collect();
        let stores = self.blocks_for(net, &sizes);
        stores.par_iter_mut().enumerate().for_each(|(b, store)| {
            let start = b * block;
            block_forward(net, &x0[start * 3..(start + store.points) * 3], grid, keep, store)
        });
        Ok((0..grid.len()).map(|k| stores.iter().flat_map(|b| b.states[k].iter().copied()).collect()).collect())
    }

    fn backward(
        &mut self,
        net: &FastNet,
        grid: &[(f32, usize, f32)],
        state_grads: &[Vec<f32>],
    ) -> Result<SweepGradient, String> {
        let lay = &net.layout;
        let k_states = grid.len();
        let mut starts = Vec::with_capacity(self.blocks.len());
        let mut at = 0;
        for b in &self.blocks {
            starts.push(at);
            at += b.points;
        }
        let block_grads: Vec<(Vec<f32>, Vec<f32>, f32)> = self
            .blocks
            .par_iter_mut()
            .zip(starts)
            .map(|(fwd, start)| {
                super::amx::with_weights_frozen(|| {
                    let bn = fwd.points;
                    let mut g = vec![0.0f32; lay.len];
                    let mut adj = vec![0.0f32; bn * 3];
                    let mut d_big_t = 0.0f32;
                    for k in (0..k_states).rev() {
                        let dk = &state_grads[k][start * 3..(start + bn) * 3];
                        for (a, d) in adj.iter_mut().zip(dk) {
                            *a += d;
                        }
                        let (s0, steps, h) = grid[k];
                        for step in (0..steps).rev() {
                            let super::BlockStore { step_starts, kept, scratch, .. } = &mut *fwd;
                            d_big_t += rk4_backward(
                                net,
                                bn,
                                &step_starts[k][step],
                                s0 + step as f32 * h,
                                h,
                                &mut adj,
                                &mut g,
                                scratch,
                                kept[k].get(step),
                            );
                        }
                    }
                    (g, adj, d_big_t)
                })
            })
            .collect();
        let mut out = SweepGradient { params: vec![0.0f32; lay.len], start: Vec::new(), end_time: 0.0 };
        for (g, adj, dt) in block_grads {
            for (a, b) in out.params.iter_mut().zip(&g) {
                *a += b;
            }
            out.start.extend(adj);
            out.end_time += dt;
        }
        Ok(out)
    }
}

/// The training loss and its gradient with respect to every parameter, through the given
/// sweeps (a trainer keeps its [`Workspace`] or device buffers from one step to the next, so
/// the step allocates and faults in nothing).
pub(crate) fn loss_and_gradient_in(
    net: &FastNet,
    batch: &Batch,
    sweeps: &mut dyn Sweeps,
) -> Result<LossAndGradient, String> {
    let p = &net.params;
    let lay = &net.layout;
    let grid = rk4_grid(batch.times, batch.steps_per_unit);
    let ils = [p[lay.in_log_scale], p[lay.in_log_scale + 1], p[lay.in_log_scale + 2]];
    let ish = [p[lay.in_shift], p[lay.in_shift + 1], p[lay.in_shift + 2]];
    let ols = [p[lay.out_log_scale], p[lay.out_log_scale + 1], p[lay.out_log_scale + 2]];
    let osh = [p[lay.out_shift], p[lay.out_shift + 1], p[lay.out_shift + 2]];
    let x0: Vec<f32> =
        batch.source.iter().flat_map(|q| (0..3).map(move |a| (q[a] - ish[a]) * (-ils[a]).exp())).collect();
    let flow_states = sweeps.forward(net, &x0, &grid)?;
    let k_states = batch.times.len();
    let last = k_states - 1;
    // States in shape space, and the losses' gradients with respect to them.
    let ys: Vec<Vec<Vec3>> = flow_states
        .iter()
        .map(|flat| {
            to_vec3(flat)
                .into_iter()
                .map(|x| {
                    Vec3::new(x.x * ols[0].exp() + osh[0], x.y * ols[1].exp() + osh[1], x.z * ols[2].exp() + osh[2])
                })
                .collect()
        })
        .collect();
    let n = batch.source.len();
    let reg_weight = batch.regulariser_weight / k_states as f32;
    // Per state: Chamfer, regulariser, the gradient, and the pull to point targets (the tracks at
    // an intermediate, the landmarks at the end).
    let per_state: Vec<(f32, f32, Vec<Vec3>, f32)> = (0..k_states)
        .into_par_iter()
        .map(|k| {
            let mut g = vec![Vec3::ZERO; n];
            let mut pull = 0.0;
            let cd = if k == 0 {
                chamfer(&ys[k], batch.source_target, batch.end_weight, &mut g)
            } else if k == last {
                if !batch.landmarks.is_empty() {
                    pull = pull_term(&ys[k], batch.landmarks.iter().copied(), batch.landmark_weight, &mut g);
                }
                chamfer(&ys[k], batch.target, batch.end_weight, &mut g)
            } else {
                if let Some(Some(t)) = batch.tracks.get(k - 1) {
                    pull = pull_term(&ys[k], t.iter().copied().enumerate(), batch.track_weight, &mut g);
                }
                chamfer(&ys[k], &batch.intermediates[k - 1], 1.0, &mut g)
            };
            let reg = regulariser(&ys[k], batch.neighbourhood, batch.arap, reg_weight, &mut g);
            (cd, reg, g, pull)
        })
        .collect();
    let mut grad = vec![0.0f32; lay.len];
    let track_sum: f32 = per_state[..last].iter().map(|s| s.3).sum();
    let landmark_term_value = per_state[last].3;
    let (mut cd_src, mut cd_tgt, mut cd_inter, mut reg_sum) = (0.0, 0.0, 0.0, 0.0);
    for (k, (cd, reg, _, _)) in per_state.iter().enumerate() {
        if k == 0 {
            cd_src = *cd;
        } else if k == last {
            cd_tgt = *cd;
        } else {
            cd_inter += *cd;
        }
        reg_sum += *reg;
    }
    let reg_mean = reg_sum / k_states as f32;
    // Through the output affine: y = x exp(ols) + osh.
    let flow_grads: Vec<Vec<f32>> = per_state
        .iter()
        .enumerate()
        .map(|(k, (_, _, g, _))| {
            let mut out = Vec::with_capacity(n * 3);
            for (i, gi) in g.iter().enumerate() {
                for a in 0..3 {
                    let x = (ys[k][i][a] - osh[a]) / ols[a].exp();
                    grad[lay.out_log_scale + a] += gi[a] * x * ols[a].exp();
                    grad[lay.out_shift + a] += gi[a];
                    out.push(gi[a] * ols[a].exp());
                }
            }
            out
        })
        .collect();
    let back = sweeps.backward(net, &grid, &flow_grads)?;
    for (a, b) in grad.iter_mut().zip(&back.params) {
        *a += b;
    }
    let (adj0, d_big_t) = (back.start, back.end_time);
    // Through the input affine: x0 = (y0 - ish) exp(-ils).
    for i in 0..n {
        for a in 0..3 {
            let d = adj0[i * 3 + a];
            grad[lay.in_shift + a] += -d * (-ils[a]).exp();
            grad[lay.in_log_scale + a] += -d * x0[i * 3 + a];
        }
    }
    grad[lay.log_end_time] = if batch.learn_end_time { d_big_t * net.end_time() } else { 0.0 };
    let evaluations = grid.iter().map(|g| 4 * g.1).sum();
    Ok(LossAndGradient {
        total: batch.end_weight * (cd_src + cd_tgt)
            + cd_inter
            + batch.regulariser_weight * reg_mean
            + batch.track_weight * track_sum
            + batch.landmark_weight * landmark_term_value,
        chamfer_source: cd_src,
        chamfer_target: cd_tgt,
        chamfer_intermediate: cd_inter,
        track: track_sum,
        landmarks: landmark_term_value,
        regulariser: reg_mean,
        gradient: grad,
        evaluations,
    })
}

/// Adam, as burn's optimiser runs it (bias-corrected moments, epsilon outside the root).
pub struct Adam {
    m: Vec<f32>,
    v: Vec<f32>,
    step: i32,
    pub beta1: f32,
    pub beta2: f32,
    pub epsilon: f32,
}

impl Adam {
    pub fn new(len: usize) -> Adam {
        Adam { m: vec![0.0; len], v: vec![0.0; len], step: 0, beta1: 0.9, beta2: 0.999, epsilon: 1e-8 }
    }
    pub fn step(&mut self, params: &mut [f32], grad: &[f32], lr: f32) {
        self.step += 1;
        let (c1, c2) = (1.0 - self.beta1.powi(self.step), 1.0 - self.beta2.powi(self.step));
        for i in 0..params.len() {
            self.m[i] = self.beta1 * self.m[i] + (1.0 - self.beta1) * grad[i];
            self.v[i] = self.beta2 * self.v[i] + (1.0 - self.beta2) * grad[i] * grad[i];
            let (mh, vh) = (self.m[i] / c1, self.v[i] / c2);
            params[i] -= lr * mh / (vh.sqrt() + self.epsilon);
        }
    }
}

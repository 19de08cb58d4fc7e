//! A cached trajectory of the flow, for scrubbing: positions and velocities at a set of morph
//! times, cubic Hermite interpolation between them (the flow itself gives the derivative), so
//! showing any t costs a few multiply-adds per vertex instead of an ODE solve.

use super::flow::weights::FlowWeights;
use glam::Vec3;
use rayon::prelude::*;

/// Positions and velocities (d position / d s) of every vertex at `times`.
#[derive(Clone, Debug)]
pub struct TrajectoryCache {
    pub times: Vec<f32>,
    pub positions: Vec<Vec<Vec3>>,
    pub velocities: Vec<Vec<Vec3>>,
}

impl TrajectoryCache {
    /// Sample the flow of `points` at `samples` evenly spaced times in [0, 1].
    pub fn build(weights: &FlowWeights, points: &[Vec3], samples: usize, steps_per_unit: usize) -> TrajectoryCache {
        let samples = samples.max(2);
        let times: Vec<f32> = (0..samples).map(|i| i as f32 / (samples - 1) as f32).collect();
        let x: Vec<f32> = points.iter().flat_map(|&p| weights.to_flow_space(p).to_array()).collect();
        let out_scale = Vec3::from(weights.out_log_scale).exp();
        // One pass per block of points through every sample time (batched kernels, every core).
        let net = super::flow::fast::FastNet::from_weights(weights);
        let (states, flow_velocities) = super::flow::fast::states_and_velocities(&net, &x, &times, steps_per_unit);
        let to_vec3 = |v: &[f32]| v.chunks_exact(3).map(|c| Vec3::new(c[0], c[1], c[2])).collect::<Vec<_>>();
        let positions: Vec<Vec<Vec3>> =
            states.iter().map(|s| to_vec3(s).into_iter().map(|p| weights.from_flow_space(p)).collect()).collect();
        // dy/ds = exp(out_log_scale) ⊙ T f(x, T s).
        let velocities: Vec<Vec<Vec3>> =
            flow_velocities.iter().map(|v| to_vec3(v).into_iter().map(|v| out_scale * v).collect()).collect();
        TrajectoryCache { times, positions, velocities }
    }

    pub fn vertex_count(&self) -> usize {
        self.positions.first().map_or(0, Vec::len)
    }

    /// Positions at morph time `s` (clamped to [0, 1]) by cubic Hermite interpolation.
    pub fn sample(&self, s: f32) -> Vec<Vec3> {
        let n = self.times.len();
        if n == 0 {
            return Vec::new();
        }
        let s = s.clamp(self.times[0], self.times[n - 1]);
        let k = self.times.partition_point(|&t| t <= s).clamp(1, n - 1) - 1;
        let (t0, t1) = (self.times[k], self.times[k + 1]);
        let h = t1 - t0;
        let u = if h > 0.0 { (s - t0) / h } else { 0.0 };
        let (u2, u3) = (u * u, u * u * u);
        let (h00, h10, h01, h11) = (2.0 * u3 - 3.0 * u2 + 1.0, u3 - 2.0 * u2 + u, -2.0 * u3 + 3.0 * u2, u3 - u2);
        let (p0, p1, v0, v1) =
            (&self.positions[k], &self.positions[k + 1], &self.velocities[k], &self.velocities[k + 1]);
        (0..p0.len()).into_par_iter().map(|i| h00 * p0[i] + h10 * h * v0[i] + h01 * p1[i] + h11 * h * v1[i]).collect()
    }
}

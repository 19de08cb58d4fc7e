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
        let mut x: Vec<Vec3> = points.iter().map(|&p| weights.to_flow_space(p)).collect();
        let out_scale = Vec3::from(weights.out_log_scale).exp();
        let mut positions = Vec::with_capacity(samples);
        let mut velocities = Vec::with_capacity(samples);
        let mut s = 0.0f32;
        for &t in &times {
            if t > s {
                let n = ((t - s) * steps_per_unit as f32).ceil().max(1.0) as usize;
                weights.integrate_flow_space(&mut x, s, t, n);
                s = t;
            }
            positions.push(x.iter().map(|&p| weights.from_flow_space(p)).collect());
            // dy/ds = exp(out_log_scale) ⊙ T f(x, T s).
            let v: Vec<Vec3> = x
                .par_iter()
                .map_init(
                    || (Vec::new(), Vec::new()),
                    |(a, b), &p| out_scale * weights.velocity_flow_space(p, weights.end_time * t, a, b) * weights.end_time,
                )
                .collect();
            velocities.push(v);
        }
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
        let (p0, p1, v0, v1) = (&self.positions[k], &self.positions[k + 1], &self.velocities[k], &self.velocities[k + 1]);
        (0..p0.len()).into_par_iter().map(|i| h00 * p0[i] + h10 * h * v0[i] + h01 * p1[i] + h11 * h * v1[i]).collect()
    }
}

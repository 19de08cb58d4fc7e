//! ODE integration on burn tensors, recorded by autodiff (backpropagation through the solver):
//! fixed-step RK4 and adaptive Dormand–Prince 5(4).

use super::loss::scalar;
use burn::prelude::*;
use serde::{Deserialize, Serialize};

/// Which integrator to use.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub enum Solver {
    /// Classic fourth-order Runge–Kutta, this many steps per unit of s.
    Rk4 { steps_per_unit: usize },
    /// Dormand–Prince 5(4) with error control; rejected steps are retried smaller.
    Dopri5 { atol: f32, rtol: f32, max_steps: usize },
}

impl Default for Solver {
    fn default() -> Self {
        Solver::Rk4 { steps_per_unit: 8 }
    }
}

/// What the solver did.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct SolverStats {
    pub evaluations: usize,
    pub accepted: usize,
    pub rejected: usize,
}

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum OdeError {
    #[error("output times must be ascending and start at or after 0")]
    BadTimes,
    #[error("the adaptive solver took more than {0} steps")]
    TooManySteps(usize),
    #[error("the state became non-finite at s = {0}")]
    NonFinite(f32),
}

/// Integrate dx/ds = f(x, s) from s = 0 and return x at each of `times` (ascending, >= 0).
pub fn integrate(
    f: &dyn Fn(Tensor<2>, f32) -> Tensor<2>,
    x0: Tensor<2>,
    times: &[f32],
    solver: &Solver,
) -> Result<(Vec<Tensor<2>>, SolverStats), OdeError> {
    if times.first().is_some_and(|&t| t < 0.0) || times.windows(2).any(|w| w[1] < w[0]) {
        return Err(OdeError::BadTimes);
    }
    let mut stats = SolverStats::default();
    let mut out = Vec::with_capacity(times.len());
    let mut x = x0;
    let mut s = 0.0f32;
    let mut h_adaptive: Option<f32> = None;
    for &t in times {
        if t > s {
            x = match *solver {
                Solver::Rk4 { steps_per_unit } => {
                    let n = (((t - s) * steps_per_unit.max(1) as f32).ceil() as usize).max(1);
                    let h = (t - s) / n as f32;
                    let mut y = x;
                    for k in 0..n {
                        y = rk4_step(f, y, s + k as f32 * h, h);
                        stats.evaluations += 4;
                        stats.accepted += 1;
                    }
                    y
                }
                Solver::Dopri5 { atol, rtol, max_steps } => {
                    dopri5_segment(f, x, s, t, atol, rtol, max_steps, &mut h_adaptive, &mut stats)?
                }
            };
            s = t;
        }
        out.push(x.clone());
    }
    Ok((out, stats))
}

fn rk4_step(f: &dyn Fn(Tensor<2>, f32) -> Tensor<2>, y: Tensor<2>, s: f32, h: f32) -> Tensor<2> {
    let k1 = f(y.clone(), s);
    let k2 = f(y.clone() + k1.clone() * (0.5 * h), s + 0.5 * h);
    let k3 = f(y.clone() + k2.clone() * (0.5 * h), s + 0.5 * h);
    let k4 = f(y.clone() + k3.clone() * h, s + h);
    y + (k1 + k2 * 2.0 + k3 * 2.0 + k4) * (h / 6.0)
}

// Dormand–Prince 5(4) tableau.
const C: [f32; 7] = [0.0, 1.0 / 5.0, 3.0 / 10.0, 4.0 / 5.0, 8.0 / 9.0, 1.0, 1.0];
const A: [&[f32]; 7] = [
    &[],
    &[1.0 / 5.0],
    &[3.0 / 40.0, 9.0 / 40.0],
    &[44.0 / 45.0, -56.0 / 15.0, 32.0 / 9.0],
    &[19372.0 / 6561.0, -25360.0 / 2187.0, 64448.0 / 6561.0, -212.0 / 729.0],
    &[9017.0 / 3168.0, -355.0 / 33.0, 46732.0 / 5247.0, 49.0 / 176.0, -5103.0 / 18656.0],
    &[35.0 / 384.0, 0.0, 500.0 / 1113.0, 125.0 / 192.0, -2187.0 / 6784.0, 11.0 / 84.0],
];
/// Fifth-order weights minus the embedded fourth-order ones: the local error estimate.
const E: [f32; 7] =
    [71.0 / 57600.0, 0.0, -71.0 / 16695.0, 71.0 / 1920.0, -17253.0 / 339200.0, 22.0 / 525.0, -1.0 / 40.0];

#[allow(clippy::too_many_arguments)]
fn dopri5_segment(
    f: &dyn Fn(Tensor<2>, f32) -> Tensor<2>,
    x: Tensor<2>,
    s0: f32,
    s1: f32,
    atol: f32,
    rtol: f32,
    max_steps: usize,
    h_state: &mut Option<f32>,
    stats: &mut SolverStats,
) -> Result<Tensor<2>, OdeError> {
    let mut y = x;
    let mut s = s0;
    let mut h = h_state.unwrap_or(0.1 * (s1 - s0)).min(s1 - s0);
    let mut k1 = f(y.clone(), s);
    stats.evaluations += 1;
    let mut steps = 0;
    while s < s1 - 1e-7 {
        steps += 1;
        if steps > max_steps {
            return Err(OdeError::TooManySteps(max_steps));
        }
        h = h.min(s1 - s);
        let mut k = vec![k1.clone()];
        for stage in 1..7 {
            let mut yi = y.clone();
            for (j, &a) in A[stage].iter().enumerate() {
                if a != 0.0 {
                    yi = yi + k[j].clone() * (h * a);
                }
            }
            if stage == 6 {
                // The seventh stage is evaluated at the fifth-order solution (FSAL).
                let y_new = yi;
                let k7 = f(y_new.clone(), s + h);
                stats.evaluations += 1;
                k.push(k7);
                let mut err = k[0].clone() * (h * E[0]);
                for (j, &e) in E.iter().enumerate().skip(1) {
                    if e != 0.0 {
                        err = err + k[j].clone() * (h * e);
                    }
                }
                // Error control on values only: it picks step sizes, it is not differentiated.
                let scale = y.clone().detach().abs().max_pair(y_new.clone().detach().abs()) * rtol + atol;
                let ratio = scalar((err.detach() / scale).powi_scalar(2).mean().sqrt());
                if !ratio.is_finite() {
                    return Err(OdeError::NonFinite(s));
                }
                if ratio <= 1.0 {
                    y = y_new;
                    s += h;
                    k1 = k[6].clone();
                    stats.accepted += 1;
                } else {
                    stats.rejected += 1;
                }
                let factor = if ratio == 0.0 { 5.0 } else { (0.9 * ratio.powf(-0.2)).clamp(0.2, 5.0) };
                h *= factor;
                break;
            }
            let ki = f(yi, s + C[stage] * h);
            stats.evaluations += 1;
            k.push(ki);
        }
    }
    *h_state = Some(h);
    Ok(y)
}

//! The fast training path for the fixed architecture (ConcatSquash MLP 3 -> H -> ... -> 3,
//! tanh between layers, per-axis affines, learnable end time, fixed-step RK4): a hand-written
//! forward and backward.
//!
//! Why it is fast: the matrix products go through the `gemm` crate (faer's, with AVX2 and, with
//! its `x86-v4` feature, AVX-512 kernels, picked at run time by what the CPU has; AVX-512 made
//! the H 256-512 rows 1.3-1.7x faster here); the gate, time term and tanh are one pass over each N x H block
//! with a branch-free exp the compiler vectorises; the points are split into blocks that rayon
//! runs on every core, since a point's trajectory depends on no other point (only the losses
//! couple them, and those are computed between the forward and the backward sweep). The
//! backward sweep recomputes each RK4 step's activations from the step's start state instead
//! of keeping all 32 evaluations' activations (memory stays N x H per block).
//!
//! The burn path (`Trainer::Burn`) stays as the reference: the tests check that both give
//! the same loss and gradients on the same weights and batch, and close training curves.

use super::ode::Solver;
use super::weights::{FlowWeights, LayerWeights};
use gemm::{Parallelism, gemm};
use rayon::prelude::*;

pub mod amx;
pub(crate) mod train;

impl FlowWeights {
    /// Integrate points (in flow space) over s in [s0, s1] with `steps` RK4 steps, where
    /// dx/ds = T f(x, T s): batched matrix kernels on every core (this module's).
    pub fn integrate_flow_space(&self, x: &mut [glam::Vec3], s0: f32, s1: f32, steps: usize) {
        let net = FastNet::from_weights(self);
        let mut flat: Vec<f32> = x.iter().flat_map(|p| p.to_array()).collect();
        integrate_range(&net, &mut flat, s0, s1, steps);
        for (p, c) in x.iter_mut().zip(flat.chunks_exact(3)) {
            *p = glam::Vec3::new(c[0], c[1], c[2]);
        }
    }
}

/// Points per block: the points split evenly over the cores, at most 512 (the matrix
/// kernels' sweet spot here: 512 gave 48 ms a step at N 1000 / H 128 against 55 ms for 256,
/// fewer and longer parallel sections) and at least 64 (smaller blocks cost more in overhead
/// than a second core gains).
pub(crate) fn block_size(points: usize) -> usize {
    points.div_ceil(rayon::current_num_threads().max(1)).clamp(64, 512)
}

/// Where each parameter lives in the flat parameter (and gradient) vector.
#[derive(Clone, Debug)]
pub struct Layout {
    pub layers: Vec<LayerSlots>,
    pub in_log_scale: usize,
    pub in_shift: usize,
    pub out_log_scale: usize,
    pub out_shift: usize,
    pub log_end_time: usize,
    pub len: usize,
}

#[derive(Clone, Copy, Debug)]
pub struct LayerSlots {
    pub inputs: usize,
    pub outputs: usize,
    pub w: usize,
    pub b: usize,
    pub gate_w: usize,
    pub gate_b: usize,
    pub hyper_w: usize,
}

/// The network's parameters as one flat vector.
#[derive(Clone, Debug)]
pub(crate) struct FastNet {
    pub layout: Layout,
    pub params: Vec<f32>,
}

impl FastNet {
    pub fn from_weights(w: &FlowWeights) -> FastNet {
        let mut params = Vec::new();
        let mut layers = Vec::new();
        let push = |v: &[f32], params: &mut Vec<f32>| {
            let at = params.len();
            params.extend_from_slice(v);
            at
        };
        for l in &w.layers {
            layers.push(LayerSlots {
                inputs: l.inputs,
                outputs: l.outputs,
                w: push(&l.w, &mut params),
                b: push(&l.b, &mut params),
                gate_w: push(&l.gate_w, &mut params),
                gate_b: push(&l.gate_b, &mut params),
                hyper_w: push(&l.hyper_w, &mut params),
            });
        }
        let in_log_scale = push(&w.in_log_scale, &mut params);
        let in_shift = push(&w.in_shift, &mut params);
        let out_log_scale = push(&w.out_log_scale, &mut params);
        let out_shift = push(&w.out_shift, &mut params);
        let log_end_time = push(&[w.end_time.ln()], &mut params);
        let len = params.len();
        FastNet {
            layout: Layout { layers, in_log_scale, in_shift, out_log_scale, out_shift, log_end_time, len },
            params,
        }
    }

    pub(crate) fn to_weights(&self) -> FlowWeights {
        let p = &self.params;
        let v3 = |at: usize| [p[at], p[at + 1], p[at + 2]];
        FlowWeights {
            layers: self
                .layout
                .layers
                .iter()
                .map(|l| LayerWeights {
                    inputs: l.inputs,
                    outputs: l.outputs,
                    w: p[l.w..l.w + l.inputs * l.outputs].to_vec(),
                    b: p[l.b..l.b + l.outputs].to_vec(),
                    gate_w: p[l.gate_w..l.gate_w + l.outputs].to_vec(),
                    gate_b: p[l.gate_b..l.gate_b + l.outputs].to_vec(),
                    hyper_w: p[l.hyper_w..l.hyper_w + l.outputs].to_vec(),
                })
                .collect(),
            in_log_scale: v3(self.layout.in_log_scale),
            in_shift: v3(self.layout.in_shift),
            out_log_scale: v3(self.layout.out_log_scale),
            out_shift: v3(self.layout.out_shift),
            end_time: self.end_time(),
        }
    }

    pub fn end_time(&self) -> f32 {
        self.params[self.layout.log_end_time].exp()
    }

    fn widest(&self) -> usize {
        self.layout.layers.iter().map(|l| l.outputs.max(l.inputs)).max().unwrap_or(3)
    }
}

/// e^x for a slice, branch-free so the loop vectorises: 2^n by the exponent bits times a
/// degree-6 polynomial on the reduced argument (relative error about 2e-7).
#[inline(always)]
fn exp_approx(x: f32) -> f32 {
    let x = x.clamp(-87.0, 88.0);
    // Round x log2(e) to the nearest integer n with the 1.5·2^23 trick: the sum's low mantissa
    // bits then hold n itself, so 2^n is built with integer operations only (no float-to-int
    // conversion, which would not vectorise).
    let shifted = x * std::f32::consts::LOG2_E + 12_582_912.0;
    let n = shifted - 12_582_912.0;
    let r = x - n * 0.693_145_75 - n * 1.428_606_8e-6;
    let p = 1.0
        + r * (1.0 + r * (0.5 + r * (0.166_666_67 + r * (0.041_666_668 + r * (0.008_333_334 + r * 0.001_388_889)))));
    let bits = ((shifted.to_bits() as i32).wrapping_sub(0x4B40_0000).wrapping_add(127) as u32) << 23;
    p * f32::from_bits(bits)
}

#[inline(always)]
fn tanh_approx(x: f32) -> f32 {
    // tanh x = 1 - 2 / (e^{2x} + 1): exact at the limits, no cancellation problems for the
    // magnitudes a network produces.
    1.0 - 2.0 / (exp_approx(2.0 * x) + 1.0)
}

#[inline(always)]
fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + exp_approx(-x))
}

/// The elementwise passes, written over plain slices so they vectorise, and compiled twice:
/// for the baseline target and with AVX-512 (picked at run time), since the binary is built for
/// generic x86-64.
macro_rules! dispatch {
    ($generic:ident, $wide:ident, fn $name:ident($($arg:ident: $ty:ty),*)) => {
        #[cfg(target_arch = "x86_64")]
        #[target_feature(enable = "avx512f,avx2,fma")]
        unsafe fn $wide($($arg: $ty),*) {
            $generic($($arg),*)
        }
        fn $name($($arg: $ty),*) {
            #[cfg(target_arch = "x86_64")]
            if std::arch::is_x86_feature_detected!("avx512f") {
                // SAFETY: the CPU was just checked for the features the function is built with.
                return unsafe { $wide($($arg),*) };
            }
            $generic($($arg),*)
        }
    };
}

/// linear += bias (kept for the backward), next = tanh(linear ⊙ gate + hyper), row by row.
#[inline(always)]
fn activate_rows_generic(linear: &mut [f32], next: &mut [f32], bias: &[f32], gate: &[f32], hyper: &[f32]) {
    let outs = bias.len();
    for (row, dst) in linear.chunks_exact_mut(outs).zip(next.chunks_exact_mut(outs)) {
        for ((((z, d), &b), &g), &hy) in row.iter_mut().zip(dst.iter_mut()).zip(bias).zip(gate).zip(hyper) {
            let v = *z + b;
            *z = v;
            *d = tanh_approx(v * g + hy);
        }
    }
}
dispatch!(activate_rows_generic, activate_rows_wide, fn activate_rows(linear: &mut [f32], next: &mut [f32], bias: &[f32], gate: &[f32], hyper: &[f32]));

/// d gate += up ⊙ z and d hyper += up (summed over rows), then up ⊙= gate (in place).
#[inline(always)]
fn gate_backward_rows_generic(up: &mut [f32], linear: &[f32], gate: &[f32], d_gate: &mut [f32], d_hyper: &mut [f32]) {
    let outs = gate.len();
    for (row, z) in up.chunks_exact_mut(outs).zip(linear.chunks_exact(outs)) {
        for ((((u, &zv), &g), dg), dh) in row.iter_mut().zip(z).zip(gate).zip(d_gate.iter_mut()).zip(d_hyper.iter_mut())
        {
            *dg += *u * zv;
            *dh += *u;
            *u *= g;
        }
    }
}
dispatch!(gate_backward_rows_generic, gate_backward_rows_wide, fn gate_backward_rows(up: &mut [f32], linear: &[f32], gate: &[f32], d_gate: &mut [f32], d_hyper: &mut [f32]));

/// d ⊙= 1 - h² (tanh's derivative from its output).
#[inline(always)]
fn tanh_backward_generic(d: &mut [f32], h: &[f32]) {
    for (dv, &hv) in d.iter_mut().zip(h) {
        *dv *= 1.0 - hv * hv;
    }
}
dispatch!(tanh_backward_generic, tanh_backward_wide, fn tanh_backward(d: &mut [f32], h: &[f32]));

/// The narrowest weight matrix whose products go to the AMX kernel (where the CPU has it).
/// Measured on this machine's two cores, whole training steps A/B in alternation: with the
/// two-thirds packing (hi tiles loaded once for two products) AMX at H 128 was level to 1.3x
/// faster than the f32 kernels (N 1000 and 2000; 0.92-1.03x in one table run); with the older
/// three-copy packing it had been slower or level there, hence 256 before. Below 128 the
/// products are too small a share.
pub const AMX_MIN_WIDTH: usize = 128;

/// Whether a product with `points` rows over a `width_in` x `width_out` weight matrix goes to
/// the AMX kernel: the 3-wide first and last layers and narrow networks stay on f32.
fn on_amx(points: usize, width_in: usize, width_out: usize) -> bool {
    points >= 32 && width_in >= AMX_MIN_WIDTH && width_out >= AMX_MIN_WIDTH && amx::available()
}

/// out (n x m) = a (n x k) · b (k x m), or += with `accumulate`. Row-major.
fn matmul(n: usize, k: usize, m: usize, a: &[f32], b: &[f32], out: &mut [f32], accumulate: bool) {
    debug_assert!(a.len() >= n * k && b.len() >= k * m && out.len() >= n * m);
    if on_amx(n, k, m) {
        return amx::matmul(
            n,
            k,
            m,
            amx::Left::Plain(amx::MatRef { data: a, rs: k, cs: 1 }),
            amx::Right::Weights(amx::MatRef { data: b, rs: m, cs: 1 }),
            out,
            m,
            accumulate,
        );
    }
    // SAFETY: the slices hold the n x k, k x m and n x m row-major matrices the strides describe.
    unsafe {
        gemm(
            n,
            m,
            k,
            out.as_mut_ptr(),
            1,
            m as isize,
            accumulate,
            a.as_ptr(),
            1,
            k as isize,
            b.as_ptr(),
            1,
            m as isize,
            1.0,
            1.0,
            false,
            false,
            false,
            Parallelism::None,
        );
    }
}

/// out (k x m) += aᵀ · b, with a (n x k) and b (n x m).
fn matmul_at_b(n: usize, k: usize, m: usize, a: &[f32], b: &[f32], out: &mut [f32]) {
    if on_amx(n, k, m) {
        return amx::matmul(
            k,
            n,
            m,
            amx::Left::Transposed { x: a, ld: k },
            amx::Right::Data(amx::MatRef { data: b, rs: m, cs: 1 }),
            out,
            m,
            true,
        );
    }
    // SAFETY: aᵀ is read through swapped strides of the same n x k buffer.
    unsafe {
        gemm(
            k,
            m,
            n,
            out.as_mut_ptr(),
            1,
            m as isize,
            true,
            a.as_ptr(),
            k as isize,
            1,
            b.as_ptr(),
            1,
            m as isize,
            1.0,
            1.0,
            false,
            false,
            false,
            Parallelism::None,
        );
    }
}

/// out (n x k) = a (n x m) · bᵀ, with b (k x m).
fn matmul_a_bt(n: usize, m: usize, k: usize, a: &[f32], b: &[f32], out: &mut [f32]) {
    if on_amx(n, m, k) {
        return amx::matmul(
            n,
            m,
            k,
            amx::Left::Plain(amx::MatRef { data: a, rs: m, cs: 1 }),
            amx::Right::Weights(amx::MatRef { data: b, rs: 1, cs: m }),
            out,
            k,
            false,
        );
    }
    // SAFETY: bᵀ is read through swapped strides of the same k x m buffer.
    unsafe {
        gemm(
            n,
            k,
            m,
            out.as_mut_ptr(),
            1,
            k as isize,
            false,
            a.as_ptr(),
            1,
            m as isize,
            b.as_ptr(),
            m as isize,
            1,
            1.0,
            1.0,
            false,
            false,
            false,
            Parallelism::None,
        );
    }
}

/// What one evaluation keeps for its backward: every layer's input and pre-gate product.
#[derive(Default, Clone)]
struct Activations {
    inputs: Vec<Vec<f32>>,
    linear: Vec<Vec<f32>>,
    /// f(x, t) itself (before the multiplication by T), for T's gradient.
    f: Vec<f32>,
}

/// Scratch space of one block.
struct Scratch {
    acts: [Activations; 4],
    stage_in: Vec<f32>,
    k: [Vec<f32>; 4],
    grad_a: Vec<f32>,
    grad_b: Vec<f32>,
}

impl Scratch {
    fn new(n: usize, net: &FastNet) -> Scratch {
        let mk = || Activations {
            inputs: net.layout.layers.iter().map(|l| vec![0.0; n * l.inputs]).collect(),
            linear: net.layout.layers.iter().map(|l| vec![0.0; n * l.outputs]).collect(),
            f: vec![0.0; n * 3],
        };
        let w = net.widest();
        Scratch {
            acts: [mk(), mk(), mk(), mk()],
            stage_in: vec![0.0; n * 3],
            k: std::array::from_fn(|_| vec![0.0; n * 3]),
            grad_a: vec![0.0; n * w],
            grad_b: vec![0.0; n * w],
        }
    }
}

/// F(x, s) = T f(x, sT) for `n` points, keeping the activations; writes F into `out`.
fn evaluate(net: &FastNet, n: usize, x: &[f32], s: f32, acts: &mut Activations, out: &mut [f32]) {
    let p = &net.params;
    let big_t = net.end_time();
    let t = s * big_t;
    let last = net.layout.layers.len() - 1;
    acts.inputs[0][..n * 3].copy_from_slice(&x[..n * 3]);
    for (i, l) in net.layout.layers.iter().enumerate() {
        let (ins, outs) = (l.inputs, l.outputs);
        {
            let (input, linear) = (&acts.inputs[i], &mut acts.linear[i]);
            matmul(n, ins, outs, input, &p[l.w..l.w + ins * outs], linear, false);
        }
        let bias = &p[l.b..l.b + outs];
        let gate: Vec<f32> = (0..outs).map(|j| sigmoid(p[l.gate_w + j] * t + p[l.gate_b + j])).collect();
        let hyper: Vec<f32> = (0..outs).map(|j| p[l.hyper_w + j] * t).collect();
        let linear = &mut acts.linear[i];
        // One pass: bias into the kept product, then the gated, time-shifted output.
        if i < last {
            let (_, tail) = acts.inputs.split_at_mut(i + 1);
            activate_rows(&mut linear[..n * outs], &mut tail[0][..n * outs], bias, &gate, &hyper);
        } else {
            for r in 0..n {
                for j in 0..outs {
                    let z = linear[r * outs + j] + bias[j];
                    linear[r * outs + j] = z;
                    let f = z * gate[j] + hyper[j];
                    acts.f[r * 3 + j] = f;
                    out[r * 3 + j] = big_t * f;
                }
            }
        }
    }
}

/// The vector-Jacobian product of one evaluation: given dL/dF (n x 3), add dL/dx into `gx`
/// and the parameters' gradients into `grads`; returns dL/dT through this evaluation.
fn evaluate_backward(
    net: &FastNet,
    n: usize,
    s: f32,
    acts: &Activations,
    g_out: &[f32],
    gx: &mut [f32],
    grads: &mut [f32],
    scratch_a: &mut [f32],
    scratch_b: &mut [f32],
) -> f32 {
    let p = &net.params;
    let big_t = net.end_time();
    let t = s * big_t;
    let layers = &net.layout.layers;
    let last = layers.len() - 1;
    // dL/dT from the multiplication by T.
    let mut d_big_t: f32 = g_out[..n * 3].iter().zip(&acts.f[..n * 3]).map(|(g, f)| g * f).sum();
    // Upstream gradient of the last layer's output.
    let upstream = &mut scratch_a[..n * 3];
    for (u, g) in upstream.iter_mut().zip(&g_out[..n * 3]) {
        *u = g * big_t;
    }
    let mut d_t = 0.0f32;
    let (mut cur, mut other) = (scratch_a, scratch_b);
    for i in (0..=last).rev() {
        let l = layers[i];
        let (ins, outs) = (l.inputs, l.outputs);
        let gate: Vec<f32> = (0..outs).map(|j| sigmoid(p[l.gate_w + j] * t + p[l.gate_b + j])).collect();
        let linear = &acts.linear[i];
        // d gate and d hyper, summed over points; d linear = upstream ⊙ gate (in place).
        let mut d_gate = vec![0.0f32; outs];
        let mut d_hyper = vec![0.0f32; outs];
        let up = &mut cur[..n * outs];
        gate_backward_rows(up, &linear[..n * outs], &gate, &mut d_gate, &mut d_hyper);
        for j in 0..outs {
            let d_pre = d_gate[j] * gate[j] * (1.0 - gate[j]);
            grads[l.gate_w + j] += d_pre * t;
            grads[l.gate_b + j] += d_pre;
            grads[l.hyper_w + j] += d_hyper[j] * t;
            d_t += d_pre * p[l.gate_w + j] + d_hyper[j] * p[l.hyper_w + j];
        }
        // d bias = the gated upstream summed over points.
        for row in up.chunks_exact(outs) {
            for (g, u) in grads[l.b..l.b + outs].iter_mut().zip(row) {
                *g += u;
            }
        }
        // dW += inputᵀ · d linear; d input = d linear · Wᵀ.
        matmul_at_b(n, ins, outs, &acts.inputs[i], up, &mut grads[l.w..l.w + ins * outs]);
        let d_in = &mut other[..n * ins];
        matmul_a_bt(n, outs, ins, up, &p[l.w..l.w + ins * outs], d_in);
        if i > 0 {
            // Through the tanh that made this layer's input.
            tanh_backward(d_in, &acts.inputs[i][..n * ins]);
        } else {
            for (g, d) in gx[..n * 3].iter_mut().zip(d_in.iter()) {
                *g += d;
            }
        }
        std::mem::swap(&mut cur, &mut other);
    }
    d_big_t += d_t * s;
    d_big_t
}

/// How the fixed-step RK4 grid covers the output times: per segment, the step count and size
/// (as `ode::integrate` does it).
pub(crate) fn rk4_grid(times: &[f32], steps_per_unit: usize) -> Vec<(f32, usize, f32)> {
    let mut s = 0.0f32;
    let mut out = Vec::new();
    for &t in times {
        if t > s {
            let n = (((t - s) * steps_per_unit.max(1) as f32).ceil() as usize).max(1);
            out.push((s, n, (t - s) / n as f32));
            s = t;
        } else {
            out.push((s, 0, 0.0));
        }
    }
    out
}

/// One RK4 step forward (stage activations kept in `sc`); returns the new state in `y`.
fn rk4_forward(net: &FastNet, n: usize, y: &mut [f32], s: f32, h: f32, sc: &mut Scratch) {
    let Scratch { acts, stage_in, k, .. } = sc;
    rk4_forward_into(net, n, y, s, h, acts, stage_in, k);
}

/// One RK4 step forward with the stage activations written into `acts` (a kept step's own
/// storage during training, so nothing is copied afterwards).
#[allow(clippy::too_many_arguments)]
fn rk4_forward_into(
    net: &FastNet,
    n: usize,
    y: &mut [f32],
    s: f32,
    h: f32,
    acts: &mut [Activations; 4],
    stage_in: &mut [f32],
    k: &mut [Vec<f32>; 4],
) {
    let coeff = [0.0, 0.5 * h, 0.5 * h, h];
    let offsets = [0.0, 0.5 * h, 0.5 * h, h];
    for stage in 0..4 {
        if stage == 0 {
            stage_in[..n * 3].copy_from_slice(&y[..n * 3]);
        } else {
            let (prev, _) = k.split_at(stage);
            let kp = &prev[stage - 1];
            for q in 0..n * 3 {
                stage_in[q] = y[q] + coeff[stage] * kp[q];
            }
        }
        let (ks, _) = k.split_at_mut(stage + 1);
        evaluate(net, n, stage_in, s + offsets[stage], &mut acts[stage], &mut ks[stage]);
    }
    for q in 0..n * 3 {
        y[q] += h / 6.0 * (k[0][q] + 2.0 * k[1][q] + 2.0 * k[2][q] + k[3][q]);
    }
}

/// Backward through one RK4 step that started at `y0`: `adj` (dL/dy after the step) becomes
/// dL/dy before it; parameter gradients accumulate into `grads`; returns dL/dT.
fn rk4_backward(
    net: &FastNet,
    n: usize,
    y0: &[f32],
    s: f32,
    h: f32,
    adj: &mut [f32],
    grads: &mut [f32],
    sc: &mut Scratch,
    kept: Option<&[Activations; 4]>,
) -> f32 {
    // The forward sweep's activations when it kept them, else recomputed from the step's start.
    if kept.is_none() {
        let mut y = y0[..n * 3].to_vec();
        rk4_forward(net, n, &mut y, s, h, sc);
    }
    let Scratch { acts: recomputed, grad_a, grad_b, .. } = sc;
    let acts = kept.unwrap_or(recomputed);
    let offsets = [0.0, 0.5 * h, 0.5 * h, h];
    let weights = [h / 6.0, h / 3.0, h / 3.0, h / 6.0];
    // Stage inputs: x_1 = y0, x_2 = y0 + h/2 k1, x_3 = y0 + h/2 k2, x_4 = y0 + h k3.
    let into_next = [0.5 * h, 0.5 * h, h];
    let mut d_big_t = 0.0;
    let mut dk_next = vec![0.0f32; n * 3]; // dL/dx_{stage+1}, carried to k_stage
    let mut dy = adj[..n * 3].to_vec();
    let mut dk = vec![0.0f32; n * 3];
    let mut dx = vec![0.0f32; n * 3];
    for stage in (0..4).rev() {
        // dL/dk_stage = its weight in the update + what the next stage's input passes back.
        for q in 0..n * 3 {
            dk[q] = weights[stage] * adj[q] + if stage < 3 { into_next[stage] * dk_next[q] } else { 0.0 };
        }
        dx.iter_mut().for_each(|v| *v = 0.0);
        d_big_t += evaluate_backward(net, n, s + offsets[stage], &acts[stage], &dk, &mut dx, grads, grad_a, grad_b);
        // x_stage = y0 + c k_{stage-1}: its gradient reaches y0 and k_{stage-1}.
        for q in 0..n * 3 {
            dy[q] += dx[q];
        }
        dk_next.copy_from_slice(&dx);
    }
    adj[..n * 3].copy_from_slice(&dy);
    d_big_t
}

/// One block's storage for a training step: the states at the output times (flow space),
/// every RK4 step's start state, every step's stage activations when memory allows (else the
/// backward recomputes them) and the scratch space. It lives in a [`Workspace`] and is reused
/// from one training step to the next: at H 512 the kept activations are hundreds of MB a
/// step, and allocating (page faults) and copying them cost about a tenth of the step.
struct BlockStore {
    points: usize,
    widths: Vec<(usize, usize)>,
    states: Vec<Vec<f32>>,
    step_starts: Vec<Vec<Vec<f32>>>,
    kept: Vec<Vec<[Activations; 4]>>,
    scratch: Scratch,
}

impl BlockStore {
    fn new(net: &FastNet, points: usize) -> BlockStore {
        BlockStore {
            points,
            widths: widths(net),
            states: Vec::new(),
            step_starts: Vec::new(),
            kept: Vec::new(),
            scratch: Scratch::new(points, net),
        }
    }
}

fn widths(net: &FastNet) -> Vec<(usize, usize)> {
    net.layout.layers.iter().map(|l| (l.inputs, l.outputs)).collect()
}

/// The buffers training steps reuse (one [`BlockStore`] per block of points); a trainer keeps
/// one for its whole run. Buffers that no longer fit the step's shape are replaced.
#[derive(Default)]
pub(crate) struct Workspace {
    blocks: Vec<BlockStore>,
}

impl Workspace {
    /// One store per block, block `i` holding `sizes[i]` points, shaped for `net`.
    fn blocks_for(&mut self, net: &FastNet, sizes: &[usize]) -> &mut [BlockStore] {
        let w = widths(net);
        self.blocks.truncate(sizes.len());
        for (i, &n) in sizes.iter().enumerate() {
            if i == self.blocks.len() {
                self.blocks.push(BlockStore::new(net, n));
            } else if self.blocks[i].points != n || self.blocks[i].widths != w {
                self.blocks[i] = BlockStore::new(net, n);
            }
        }
        &mut self.blocks
    }
}

/// Keep the forward activations for the backward when they fit in this many bytes in all:
/// 3 GB, or a quarter of the memory available when the first step runs if that is less
/// (`SRIF_FLOW_KEEP_MB` overrides it). Keeping them saves the backward's recomputation of the
/// forward (a third of the products); PyTorch's autograd always keeps them. At N 2000 / H 512
/// they take 790 MB, at N 5000 / H 512 2 GB.
fn keep_bytes() -> usize {
    static KEEP: std::sync::OnceLock<usize> = std::sync::OnceLock::new();
    *KEEP.get_or_init(|| {
        if let Some(mb) = std::env::var("SRIF_FLOW_KEEP_MB").ok().and_then(|v| v.trim().parse::<usize>().ok()) {
            return mb << 20;
        }
        let available = std::fs::read_to_string("/proc/meminfo").ok().and_then(|m| {
            let line = m.lines().find(|l| l.starts_with("MemAvailable:"))?;
            line.split_whitespace().nth(1)?.parse::<usize>().ok().map(|kb| kb << 10)
        });
        // Without /proc/meminfo (other platforms) the old, smaller cap.
        available.map_or(768 << 20, |bytes| (bytes / 4).min(3 << 30))
    })
}

/// Whether a step of `points` points keeps its activations (see [`keep_bytes`]).
fn keeps_activations(net: &FastNet, points: usize, grid: &[(f32, usize, f32)]) -> bool {
    let per_point: usize = net.layout.layers.iter().map(|l| l.inputs + l.outputs).sum::<usize>() * 4 + 3 * 4;
    let steps: usize = grid.iter().map(|g| g.1).sum();
    points * per_point * steps * 4 <= keep_bytes()
}

fn block_forward(net: &FastNet, x0: &[f32], grid: &[(f32, usize, f32)], keep: bool, store: &mut BlockStore) {
    amx::with_weights_frozen(|| block_forward_frozen(net, x0, grid, keep, store))
}

fn block_forward_frozen(net: &FastNet, x0: &[f32], grid: &[(f32, usize, f32)], keep: bool, store: &mut BlockStore) {
    let n = x0.len() / 3;
    let BlockStore { states, step_starts, kept, scratch, .. } = store;
    let mut y = x0.to_vec();
    states.resize_with(grid.len(), Vec::new);
    step_starts.resize_with(grid.len(), Vec::new);
    kept.resize_with(grid.len(), Vec::new);
    for (g, &(s0, steps, h)) in grid.iter().enumerate() {
        step_starts[g].resize_with(steps, Vec::new);
        kept[g].resize_with(if keep { steps } else { 0 }, || scratch.acts.clone());
        for k in 0..steps {
            step_starts[g][k].clear();
            step_starts[g][k].extend_from_slice(&y);
            let Scratch { acts, stage_in, k: stages, .. } = scratch;
            let acts = if keep { &mut kept[g][k] } else { acts };
            rk4_forward_into(net, n, &mut y, s0 + k as f32 * h, h, acts, stage_in, stages);
        }
        states[g].clear();
        states[g].extend_from_slice(&y);
    }
}

/// Whether the fast path covers these settings (fixed-step RK4).
pub(crate) fn supports(solver: &Solver) -> Option<usize> {
    match solver {
        Solver::Rk4 { steps_per_unit } => Some(*steps_per_unit),
        Solver::Dopri5 { .. } => None,
    }
}

/// Integrate flat flow-space points over s in [s0, s1] with `steps` RK4 steps, blocks on every
/// core (the evaluator behind inference, previews and the timeline's cache).
fn integrate_range(net: &FastNet, x: &mut [f32], s0: f32, s1: f32, steps: usize) {
    let steps = steps.max(1);
    let h = (s1 - s0) / steps as f32;
    let block = block_size(x.len() / 3);
    x.par_chunks_mut(block * 3).for_each(|chunk| {
        let n = chunk.len() / 3;
        let mut sc = Scratch::new(n, net);
        amx::with_weights_frozen(|| {
            for k in 0..steps {
                rk4_forward(net, n, chunk, s0 + k as f32 * h, h, &mut sc);
            }
        });
    });
}

/// Flow-space states and velocities F(x, s) of flat points at every time of `times` (ascending,
/// from 0), `steps_per_unit` RK4 steps per unit of s; each block of points goes through all
/// the times with one scratch space (the timeline's trajectory cache).
pub(crate) fn states_and_velocities(
    net: &FastNet,
    x0: &[f32],
    times: &[f32],
    steps_per_unit: usize,
) -> (Vec<Vec<f32>>, Vec<Vec<f32>>) {
    let grid = rk4_grid(times, steps_per_unit);
    let block = block_size(x0.len() / 3);
    type BlockGrads = (Vec<Vec<f32>>, Vec<Vec<f32>>);
    let per_block: Vec<BlockGrads> = x0
        .par_chunks(block * 3)
        .map(|chunk| {
            amx::with_weights_frozen(|| {
                let n = chunk.len() / 3;
                let mut sc = Scratch::new(n, net);
                let mut y = chunk.to_vec();
                let (mut states, mut velocities) = (Vec::with_capacity(times.len()), Vec::with_capacity(times.len()));
                for (&(s0, steps, h), &t) in grid.iter().zip(times) {
                    for k in 0..steps {
                        rk4_forward(net, n, &mut y, s0 + k as f32 * h, h, &mut sc);
                    }
                    let mut v = vec![0.0f32; n * 3];
                    evaluate(net, n, &y, t, &mut sc.acts[0], &mut v);
                    states.push(y.clone());
                    velocities.push(v);
                }
                (states, velocities)
            })
        })
        .collect();
    let gather = |pick: &dyn Fn(&BlockGrads) -> &Vec<Vec<f32>>, k: usize| -> Vec<f32> {
        per_block.iter().flat_map(|b| pick(b)[k].iter().copied()).collect()
    };
    let states = (0..times.len()).map(|k| gather(&|b| &b.0, k)).collect();
    let velocities = (0..times.len()).map(|k| gather(&|b| &b.1, k)).collect();
    (states, velocities)
}

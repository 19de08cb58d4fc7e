//! The flow network f(y, t) in burn, for training: ConcatSquash layers with tanh between
//! them, per-axis affines before and after (what the reference's never-updated batch-norm
//! layers reduce to) and a learnable end time T = exp(log T) > 0.

use super::weights::{FlowWeights, LayerWeights};
use burn::module::{Module, Param};
use burn::prelude::*;
use burn::tensor::TensorData;
use burn::tensor::activation::sigmoid;

/// out = (x W + b) ⊙ sigmoid(w_g t + b_g) + w_b t, for a scalar time t.
#[derive(Module, Debug)]
pub(crate) struct ConcatSquash {
    w: Param<Tensor<2>>,
    b: Param<Tensor<1>>,
    gate_w: Param<Tensor<1>>,
    gate_b: Param<Tensor<1>>,
    hyper_w: Param<Tensor<1>>,
}

impl ConcatSquash {
    /// The same layer with the network's tanh folded into cheap weight-side operations, so that
    /// each hidden activation is one `sigmoid` over the N x H activations (see
    /// [`FlowNet::velocity`]): with `input_is_sigmoid` the input is s where the true input is
    /// h = 2s - 1, and h W + b = s (2W) + (b - 1ᵀW); `out_scale` multiplies the output through
    /// the gate and the time term.
    fn forward_folded(&self, x: Tensor<2>, t: Tensor<1>, input_is_sigmoid: bool, out_scale: f32) -> Tensor<2> {
        let linear = if input_is_sigmoid {
            let w = self.w.val();
            let bias = self.b.val().unsqueeze_dim(0) - w.clone().sum_dim(0);
            x.matmul(w.mul_scalar(2.0)) + bias
        } else {
            x.matmul(self.w.val()) + self.b.val().unsqueeze_dim(0)
        };
        let gate = sigmoid(self.gate_w.val() * t.clone() + self.gate_b.val()).mul_scalar(out_scale);
        linear * gate.unsqueeze_dim(0) + (self.hyper_w.val() * t).mul_scalar(out_scale).unsqueeze_dim(0)
    }
}

/// The whole flow.
#[derive(Module, Debug)]
pub struct FlowNet {
    layers: Vec<ConcatSquash>,
    in_log_scale: Param<Tensor<1>>,
    in_shift: Param<Tensor<1>>,
    out_log_scale: Param<Tensor<1>>,
    out_shift: Param<Tensor<1>>,
    log_end_time: Param<Tensor<1>>,
}

/// A small deterministic generator (xorshift64*), so a seed fixes the initial weights.
pub struct SeededRng(u64);

impl SeededRng {
    pub fn new(seed: u64) -> SeededRng {
        SeededRng(seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ 0xD1B5_4A32_D192_ED03 | 1)
    }
    pub fn next_f32(&mut self) -> f32 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        ((self.0.wrapping_mul(0x2545_F491_4F6C_DD1D) >> 40) as f32) / (1u64 << 24) as f32
    }
    pub fn uniform(&mut self, bound: f32) -> f32 {
        (2.0 * self.next_f32() - 1.0) * bound
    }
    /// A standard normal sample (Box-Muller from two uniforms).
    pub(crate) fn normal(&mut self) -> f32 {
        let u1 = self.next_f32().max(1e-7);
        (-2.0 * u1.ln()).sqrt() * (std::f32::consts::TAU * self.next_f32()).cos()
    }
}

fn tensor1(v: &[f32], device: &Device) -> Tensor<1> {
    Tensor::<1>::from_data(TensorData::new(v.to_vec(), [v.len()]), device)
}

fn read(t: Tensor<1>) -> Vec<f32> {
    t.into_data().try_to_vec::<f32>().unwrap_or_default()
}

impl FlowNet {
    /// 3 -> hidden -> ... -> 3 with `layers` ConcatSquash layers, initialised like PyTorch's
    /// Linear (uniform in ±1/sqrt(fan_in)) from `seed`; affines at identity, T = 0.5.
    pub fn new(hidden: usize, layers: usize, seed: u64, device: &Device) -> FlowNet {
        let mut rng = SeededRng::new(seed);
        let layers = layers.max(2);
        let mut weights = Vec::with_capacity(layers);
        for i in 0..layers {
            let inputs = if i == 0 { 3 } else { hidden };
            let outputs = if i + 1 == layers { 3 } else { hidden };
            let bound = 1.0 / (inputs as f32).sqrt();
            // Gate and hyper-bias take the scalar t: fan-in 1.
            let mut vec = |n: usize, b: f32| (0..n).map(|_| rng.uniform(b)).collect::<Vec<f32>>();
            weights.push(LayerWeights {
                inputs,
                outputs,
                w: vec(inputs * outputs, bound),
                b: vec(outputs, bound),
                gate_w: vec(outputs, 1.0),
                gate_b: vec(outputs, 1.0),
                hyper_w: vec(outputs, 1.0),
            });
        }
        let w = FlowWeights {
            layers: weights,
            in_log_scale: [0.0; 3],
            in_shift: [0.0; 3],
            out_log_scale: [0.0; 3],
            out_shift: [0.0; 3],
            end_time: 0.5,
        };
        FlowNet::from_weights(&w, device)
    }

    pub fn from_weights(w: &FlowWeights, device: &Device) -> FlowNet {
        let p1 = |v: &[f32]| Param::from_tensor(tensor1(v, device));
        let layers = w
            .layers
            .iter()
            .map(|l| ConcatSquash {
                w: Param::from_tensor(Tensor::<2>::from_data(
                    TensorData::new(l.w.clone(), [l.inputs, l.outputs]),
                    device,
                )),
                b: p1(&l.b),
                gate_w: p1(&l.gate_w),
                gate_b: p1(&l.gate_b),
                hyper_w: p1(&l.hyper_w),
            })
            .collect();
        FlowNet {
            layers,
            in_log_scale: p1(&w.in_log_scale),
            in_shift: p1(&w.in_shift),
            out_log_scale: p1(&w.out_log_scale),
            out_shift: p1(&w.out_shift),
            log_end_time: p1(&[w.end_time.ln()]),
        }
    }

    /// The plain-array copy: for inference, previews and saving.
    pub fn snapshot(&self) -> FlowWeights {
        let v3 = |p: &Param<Tensor<1>>| {
            let v = read(p.val());
            [v.first().copied().unwrap_or(0.0), v.get(1).copied().unwrap_or(0.0), v.get(2).copied().unwrap_or(0.0)]
        };
        FlowWeights {
            layers: self
                .layers
                .iter()
                .map(|l| {
                    let dims = l.w.val().dims();
                    LayerWeights {
                        inputs: dims[0],
                        outputs: dims[1],
                        w: l.w.val().into_data().try_to_vec::<f32>().unwrap_or_default(),
                        b: read(l.b.val()),
                        gate_w: read(l.gate_w.val()),
                        gate_b: read(l.gate_b.val()),
                        hyper_w: read(l.hyper_w.val()),
                    }
                })
                .collect(),
            in_log_scale: v3(&self.in_log_scale),
            in_shift: v3(&self.in_shift),
            out_log_scale: v3(&self.out_log_scale),
            out_shift: v3(&self.out_shift),
            end_time: read(self.end_time()).first().copied().unwrap_or(0.5),
        }
    }

    /// T > 0.
    pub fn end_time(&self) -> Tensor<1> {
        self.log_end_time.val().exp()
    }

    /// f(x, t) in flow space: ConcatSquash layers with tanh between them.
    ///
    /// tanh(z) = 2 sigmoid(2z) - 1, and the affine parts fold into the layers around it (the 2z
    /// into the gate and time term before, the 2s - 1 into the weights and bias after), so each
    /// activation is a single `sigmoid` pass. A profile of a training step had glibc's scalar
    /// `tanhf` (and its `expm1f`) at half the time; burn flex's sigmoid is one fused op on `expf`
    /// whose backward needs only its output, and the folding adds no N x H passes.
    pub fn velocity(&self, x: Tensor<2>, t: Tensor<1>) -> Tensor<2> {
        let last = self.layers.len() - 1;
        let mut h = x;
        for (i, layer) in self.layers.iter().enumerate() {
            let out_scale = if i < last { 2.0 } else { 1.0 };
            h = layer.forward_folded(h, t.clone(), i > 0, out_scale);
            if i < last {
                h = sigmoid(h);
            }
        }
        h
    }

    pub fn to_flow_space(&self, y: Tensor<2>) -> Tensor<2> {
        (y - self.in_shift.val().unsqueeze_dim(0)) * self.in_log_scale.val().neg().exp().unsqueeze_dim(0)
    }

    pub fn from_flow_space(&self, x: Tensor<2>) -> Tensor<2> {
        x * self.out_log_scale.val().exp().unsqueeze_dim(0) + self.out_shift.val().unsqueeze_dim(0)
    }

    /// Every parameter's gradient from a backward pass, flat in [`super::fast::Layout`]'s order
    /// (zeros where a parameter took no part).
    pub(crate) fn flat_gradient(&self, grads: &burn::tensor::Gradients) -> Vec<f32> {
        let mut out = Vec::new();
        let push2 = |p: &Param<Tensor<2>>, out: &mut Vec<f32>| {
            let n = p.val().dims().iter().product::<usize>();
            out.extend(
                p.val()
                    .grad(grads)
                    .and_then(|g| g.into_data().try_to_vec::<f32>().ok())
                    .unwrap_or_else(|| vec![0.0; n]),
            );
        };
        let push1 = |p: &Param<Tensor<1>>, out: &mut Vec<f32>| {
            let n = p.val().dims()[0];
            out.extend(
                p.val()
                    .grad(grads)
                    .and_then(|g| g.into_data().try_to_vec::<f32>().ok())
                    .unwrap_or_else(|| vec![0.0; n]),
            );
        };
        for l in &self.layers {
            push2(&l.w, &mut out);
            for p in [&l.b, &l.gate_w, &l.gate_b, &l.hyper_w] {
                push1(p, &mut out);
            }
        }
        for p in [&self.in_log_scale, &self.in_shift, &self.out_log_scale, &self.out_shift, &self.log_end_time] {
            push1(p, &mut out);
        }
        out
    }

    /// Layer `i`'s weight matrix as a tracked tensor (its gradient can be read from a backward pass).
    pub fn layer_weight(&self, i: usize) -> Option<Tensor<2>> {
        self.layers.get(i).map(|l| l.w.val())
    }
}

/// tanh as 2 sigmoid(2x) - 1 on a tensor: the activation [`FlowNet::velocity`] computes, unfolded.
pub fn tanh_via_exp(x: Tensor<2>) -> Tensor<2> {
    sigmoid(x.mul_scalar(2.0)).mul_scalar(2.0).sub_scalar(1.0)
}

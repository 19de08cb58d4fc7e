//! The layers the Stable Diffusion networks are made of, holding frozen weights read from a
//! diffusers file (plain tensors, not parameters: autodiff tracks only what requires a
//! gradient, so a frozen network costs no gradient memory while LoRA factors train through it).

use super::error::SdError;
use super::weights::Weights;
use burn::prelude::*;
use burn::tensor::module::{conv2d, interpolate, linear};
use burn::tensor::ops::{ConvOptions, InterpolateMode, InterpolateOptions};

/// A torch `nn.Linear`: the file's [out, in] weight, kept transposed for `x · W`.
#[derive(Clone, Debug)]
pub(crate) struct Linear {
    pub weight: Tensor<2>,
    pub bias: Option<Tensor<1>>,
}

impl Linear {
    pub fn load(w: &mut Weights, prefix: &str, d_in: usize, d_out: usize, bias: bool) -> Result<Linear, SdError> {
        let weight = w.take(&format!("{prefix}.weight"), [d_out, d_in])?.transpose();
        let bias = if bias { Some(w.take(&format!("{prefix}.bias"), [d_out])?) } else { None };
        Ok(Linear { weight, bias })
    }

    pub fn forward<const D: usize>(&self, x: Tensor<D>) -> Tensor<D> {
        linear(x, self.weight.clone(), self.bias.clone())
    }
}

/// A torch `nn.Conv2d` with square kernel, stride and padding.
#[derive(Clone, Debug)]
pub(crate) struct Conv2d {
    pub weight: Tensor<4>,
    pub bias: Tensor<1>,
    stride: usize,
    padding: usize,
}

impl Conv2d {
    pub fn load(
        w: &mut Weights,
        prefix: &str,
        c_in: usize,
        c_out: usize,
        kernel: usize,
        stride: usize,
        padding: usize,
    ) -> Result<Conv2d, SdError> {
        Ok(Conv2d {
            weight: w.take(&format!("{prefix}.weight"), [c_out, c_in, kernel, kernel])?,
            bias: w.take(&format!("{prefix}.bias"), [c_out])?,
            stride,
            padding,
        })
    }

    pub fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let options = ConvOptions::new([self.stride; 2], [self.padding; 2], [1, 1], 1);
        conv2d(x, self.weight.clone(), Some(self.bias.clone()), options)
    }
}

/// torch's `nn.GroupNorm` over [N, C, H, W] (biased variance, as torch).
#[derive(Clone, Debug)]
pub(crate) struct GroupNorm {
    pub weight: Tensor<1>,
    pub bias: Tensor<1>,
    groups: usize,
    eps: f64,
}

impl GroupNorm {
    pub fn load(w: &mut Weights, prefix: &str, groups: usize, channels: usize, eps: f64) -> Result<GroupNorm, SdError> {
        if groups == 0 || !channels.is_multiple_of(groups) {
            return Err(SdError::Unsupported(format!(
                "{prefix}: {channels} channels do not split into {groups} groups"
            )));
        }
        Ok(GroupNorm {
            weight: w.take(&format!("{prefix}.weight"), [channels])?,
            bias: w.take(&format!("{prefix}.bias"), [channels])?,
            groups,
            eps,
        })
    }

    pub fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let [n, c, h, wd] = x.dims();
        let grouped = x.reshape([n, self.groups, (c / self.groups) * h * wd]);
        let mean = grouped.clone().mean_dim(2);
        let centred = grouped - mean;
        let var = centred.clone().square().mean_dim(2);
        let normed = (centred / (var + self.eps).sqrt()).reshape([n, c, h, wd]);
        normed * self.weight.clone().reshape([1, c, 1, 1]) + self.bias.clone().reshape([1, c, 1, 1])
    }
}

/// torch's `nn.LayerNorm` over the last axis.
#[derive(Clone, Debug)]
pub(crate) struct LayerNorm {
    pub weight: Tensor<1>,
    pub bias: Tensor<1>,
    eps: f64,
}

impl LayerNorm {
    pub fn load(w: &mut Weights, prefix: &str, dim: usize, eps: f64) -> Result<LayerNorm, SdError> {
        Ok(LayerNorm {
            weight: w.take(&format!("{prefix}.weight"), [dim])?,
            bias: w.take(&format!("{prefix}.bias"), [dim])?,
            eps,
        })
    }

    pub fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        let mean = x.clone().mean_dim(2);
        let centred = x - mean;
        let var = centred.clone().square().mean_dim(2);
        centred / (var + self.eps).sqrt() * self.weight.clone().unsqueeze::<3>() + self.bias.clone().unsqueeze::<3>()
    }
}

/// Nearest-neighbour upsampling by two (torch's `F.interpolate(scale_factor=2.0, mode="nearest")`).
pub(crate) fn upsample_nearest2(x: Tensor<4>) -> Tensor<4> {
    let [_, _, h, w] = x.dims();
    interpolate(x, InterpolateOptions::new(InterpolateMode::Nearest).with_output_size([2 * h, 2 * w]))
}

/// Multi-head scaled dot-product attention of [B, Lq, C] queries over [B, Lk, C] keys and values.
pub(crate) fn multi_head_attention(q: Tensor<3>, k: Tensor<3>, v: Tensor<3>, heads: usize, causal: bool) -> Tensor<3> {
    let [b, lq, c] = q.dims();
    let lk = k.dims()[1];
    let d = c / heads;
    let split = |t: Tensor<3>, l: usize| t.reshape([b, l, heads, d]).swap_dims(1, 2);
    let (q, k, v) = (split(q, lq), split(k, lk), split(v, lk));
    let mut scores = q.matmul(k.swap_dims(2, 3)).mul_scalar((d as f64).powf(-0.5));
    if causal {
        // Token i sees tokens 0..=i only (CLIP's text encoder).
        let mask = Tensor::<2, Bool>::tril_mask([lq, lk], 0, &scores.device()).unsqueeze::<4>();
        scores = scores.mask_fill(mask, f32::NEG_INFINITY);
    }
    let weights = burn::tensor::activation::softmax(scores, 3);
    weights.matmul(v).swap_dims(1, 2).reshape([b, lq, c])
}

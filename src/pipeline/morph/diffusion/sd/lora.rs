//! LoRA on the UNet's attentions (diffusers' `LoRAAttnProcessor`): each of `to_q`, `to_k`,
//! `to_v` and `to_out.0` gains x · down · up, with down initialised N(0, (1/rank)²) and up at
//! zero, so a fresh LoRA leaves the model as it is. Saved and read in diffusers' attention-
//! processor layout (`<attention>.processor.to_q_lora.down.weight`, torch's [out, in]).

use super::error::SdError;
use super::weights::{Weights, write_safetensors};
use crate::pipeline::flow::net::SeededRng;
use burn::module::{Module, Param};
use burn::prelude::*;
use burn::tensor::TensorData;
use std::path::Path;

/// One low-rank update: x [.., in] · down [in, r] · up [r, out].
#[derive(Module, Debug)]
pub struct LoraLinear {
    pub down: Param<Tensor<2>>,
    pub up: Param<Tensor<2>>,
}

impl LoraLinear {
    pub fn forward<const D: usize>(&self, x: Tensor<D>) -> Tensor<D> {
        burn::tensor::module::linear(burn::tensor::module::linear(x, self.down.val(), None), self.up.val(), None)
    }

    fn host(&self) -> (Vec<f32>, [usize; 2], Vec<f32>, [usize; 2]) {
        let read = |t: Tensor<2>| (t.dims(), t.into_data().try_to_vec::<f32>().unwrap_or_default());
        let (dd, dv) = read(self.down.val());
        let (ud, uv) = read(self.up.val());
        (dv, dd, uv, ud)
    }
}

/// The four updates of one attention.
#[derive(Module, Debug)]
pub struct AttentionLora {
    pub to_q: LoraLinear,
    pub to_k: LoraLinear,
    pub to_v: LoraLinear,
    pub to_out: LoraLinear,
}

impl AttentionLora {
    fn layers(&self) -> [(&'static str, &LoraLinear); 4] {
        [("to_q_lora", &self.to_q), ("to_k_lora", &self.to_k), ("to_v_lora", &self.to_v), ("to_out_lora", &self.to_out)]
    }
}

/// The LoRA of a whole UNet, one entry per attention in its [`AttentionLayout`] order.
#[derive(Module, Debug)]
pub struct UnetLora {
    pub attentions: Vec<AttentionLora>,
}

/// A parameter that tracks no gradient (`Param::from_tensor` would make it trainable, which
/// burn refuses for a tensor computed from others).
fn constant(tensor: Tensor<2>) -> Param<Tensor<2>> {
    Param::initialized(burn::module::ParamId::new(), tensor.detach().set_require_grad(false))
}

/// What a LoRA needs of the network it adapts: every attention's name and its query and
/// key/value widths, in the order the network calls them (the UNet implements it; this module
/// depends on no network).
pub trait AttentionLayout {
    fn attention_names(&self) -> &[(String, usize, usize)];
}

fn param(values: Vec<f32>, shape: [usize; 2], device: &Device) -> Param<Tensor<2>> {
    Param::from_tensor(Tensor::<2>::from_data(TensorData::new(values, shape), device))
}

impl UnetLora {
    /// A fresh LoRA of this rank for `unet`: down N(0, 1/rank²), up zero (diffusers' init).
    pub fn new(unet: &impl AttentionLayout, rank: usize, seed: u64, device: &Device) -> UnetLora {
        let mut rng = SeededRng::new(seed);
        let mut layer = |d_in: usize, d_out: usize| {
            let down: Vec<f32> = (0..d_in * rank).map(|_| rng.normal() / rank as f32).collect();
            LoraLinear {
                down: param(down, [d_in, rank], device),
                up: param(vec![0.0; rank * d_out], [rank, d_out], device),
            }
        };
        let attentions = unet
            .attention_names()
            .iter()
            .map(|(_, dim, kv_dim)| AttentionLora {
                to_q: layer(*dim, *dim),
                to_k: layer(*kv_dim, *dim),
                to_v: layer(*kv_dim, *dim),
                to_out: layer(*dim, *dim),
            })
            .collect();
        UnetLora { attentions }
    }

    /// A LoRA whose up factors are non-zero too (uniform, up to `up_scale`), so that it
    /// changes the model: for tests and the parity fixture, where a fresh one would add zero.
    pub fn random(unet: &impl AttentionLayout, rank: usize, seed: u64, up_scale: f32, device: &Device) -> UnetLora {
        let mut lora = UnetLora::new(unet, rank, seed, device);
        let mut rng = SeededRng::new(seed ^ 0x5eed);
        for attention in &mut lora.attentions {
            for layer in [&mut attention.to_q, &mut attention.to_k, &mut attention.to_v, &mut attention.to_out] {
                let dims = layer.up.val().dims();
                let values = (0..dims[0] * dims[1]).map(|_| rng.uniform(up_scale)).collect();
                layer.up = param(values, dims, device);
            }
        }
        lora
    }

    pub fn rank(&self) -> usize {
        self.attentions.first().map(|a| a.to_q.down.val().dims()[1]).unwrap_or(0)
    }

    /// Every tensor of `a` and `b` blended as (1 - alpha) a + alpha b (up and down factors
    /// separately, as DiffMorpher does); both must come from the same UNet and rank. The
    /// blend tracks no gradient.
    pub fn lerp(a: &UnetLora, b: &UnetLora, alpha: f64) -> UnetLora {
        let blend = |x: &Param<Tensor<2>>, y: &Param<Tensor<2>>| {
            constant(x.val().mul_scalar(1.0 - alpha) + y.val().mul_scalar(alpha))
        };
        let layer =
            |x: &LoraLinear, y: &LoraLinear| LoraLinear { down: blend(&x.down, &y.down), up: blend(&x.up, &y.up) };
        UnetLora {
            attentions: a
                .attentions
                .iter()
                .zip(&b.attentions)
                .map(|(x, y)| AttentionLora {
                    to_q: layer(&x.to_q, &y.to_q),
                    to_k: layer(&x.to_k, &y.to_k),
                    to_v: layer(&x.to_v, &y.to_v),
                    to_out: layer(&x.to_out, &y.to_out),
                })
                .collect(),
        }
    }

    /// A copy whose tensors track no gradient (for inference after training).
    pub(crate) fn frozen(&self) -> UnetLora {
        let fix = |p: &Param<Tensor<2>>| constant(p.val());
        let layer = |l: &LoraLinear| LoraLinear { down: fix(&l.down), up: fix(&l.up) };
        UnetLora {
            attentions: self
                .attentions
                .iter()
                .map(|a| AttentionLora {
                    to_q: layer(&a.to_q),
                    to_k: layer(&a.to_k),
                    to_v: layer(&a.to_v),
                    to_out: layer(&a.to_out),
                })
                .collect(),
        }
    }

    /// Writes the LoRA as a diffusers attention-processor safetensors file (atomically).
    pub fn save(&self, unet: &impl AttentionLayout, path: &Path) -> Result<(), SdError> {
        let mut tensors = Vec::new();
        for ((name, _, _), attention) in unet.attention_names().iter().zip(&self.attentions) {
            for (layer_name, layer) in attention.layers() {
                let (down, [d_in, rank], up, [_, d_out]) = layer.host();
                // torch stores Linear weights as [out, in]: down [rank, in], up [out, rank].
                tensors.push((
                    format!("{name}.processor.{layer_name}.down.weight"),
                    vec![rank, d_in],
                    transpose(&down, d_in, rank),
                ));
                tensors.push((
                    format!("{name}.processor.{layer_name}.up.weight"),
                    vec![d_out, rank],
                    transpose(&up, rank, d_out),
                ));
            }
        }
        write_safetensors(path, &tensors)
    }

    /// Reads a LoRA written by [`UnetLora::save`] (or by diffusers' `save_attn_procs`) for this
    /// UNet; every attention must be present with one rank, and no other tensor.
    pub fn load(unet: &impl AttentionLayout, path: &Path, device: &Device) -> Result<UnetLora, SdError> {
        let bytes =
            std::fs::read(path).map_err(|e| SdError::File { path: path.to_path_buf(), message: e.to_string() })?;
        let mut w = Weights::from_bytes(&bytes, path.to_path_buf(), device)?;
        let first = unet
            .attention_names()
            .first()
            .map(|(n, _, _)| format!("{n}.processor.to_q_lora.down.weight"))
            .unwrap_or_default();
        let rank = w
            .shape(&first)
            .and_then(|s| s.first().copied())
            .ok_or_else(|| SdError::MissingKey { path: path.to_path_buf(), key: first.clone() })?;
        let mut attentions = Vec::new();
        for (name, dim, kv_dim) in unet.attention_names() {
            let mut layer = |which: &str, d_in: usize, d_out: usize| -> Result<LoraLinear, SdError> {
                let down = w.take(&format!("{name}.processor.{which}.down.weight"), [rank, d_in])?.transpose();
                let up = w.take(&format!("{name}.processor.{which}.up.weight"), [d_out, rank])?.transpose();
                Ok(LoraLinear { down: Param::from_tensor(down), up: Param::from_tensor(up) })
            };
            attentions.push(AttentionLora {
                to_q: layer("to_q_lora", *dim, *dim)?,
                to_k: layer("to_k_lora", *kv_dim, *dim)?,
                to_v: layer("to_v_lora", *kv_dim, *dim)?,
                to_out: layer("to_out_lora", *dim, *dim)?,
            });
        }
        w.finish()?;
        Ok(UnetLora { attentions })
    }
}

/// The transpose of row-major [rows, cols] values.
fn transpose(values: &[f32], rows: usize, cols: usize) -> Vec<f32> {
    (0..cols).flat_map(|c| (0..rows).map(move |r| values[r * cols + c])).collect()
}

//! transformers' `CLIPTextModel` (SD 2.x's OpenCLIP text tower, SD 1.x's CLIP ViT-L): token ids
//! to the last hidden state after the final layer norm, which is what the UNet is conditioned
//! on. Causal self-attention; the activation is read from the config (`gelu`, exact as SD 2.x
//! uses it, or `quick_gelu`).

use super::error::SdError;
use super::nn::{LayerNorm, Linear, multi_head_attention};
use super::weights::{ComponentConfig, Weights};
use burn::prelude::*;
use burn::tensor::TensorData;
use burn::tensor::activation::{gelu, sigmoid};
use std::path::Path;

#[derive(Clone, Debug, PartialEq)]
pub struct TextConfig {
    pub vocab_size: usize,
    pub hidden_size: usize,
    pub intermediate_size: usize,
    pub layers: usize,
    pub heads: usize,
    pub max_positions: usize,
    pub quick_gelu: bool,
    pub layer_norm_eps: f64,
}

impl TextConfig {
    pub fn load(dir: &Path) -> Result<TextConfig, SdError> {
        let c = ComponentConfig::load(dir)?;
        let activation = c.string("hidden_act", Some("quick_gelu"))?;
        let quick_gelu = match activation.as_str() {
            "gelu" => false,
            "quick_gelu" => true,
            other => {
                return Err(SdError::Config {
                    path: c.path.clone(),
                    key: "hidden_act".into(),
                    message: format!("{other} is not supported (gelu, quick_gelu)"),
                });
            }
        };
        let config = TextConfig {
            vocab_size: c.usize("vocab_size", Some(49408))?,
            hidden_size: c.usize("hidden_size", Some(512))?,
            intermediate_size: c.usize("intermediate_size", Some(2048))?,
            layers: c.usize("num_hidden_layers", Some(12))?,
            heads: c.usize("num_attention_heads", Some(8))?,
            max_positions: c.usize("max_position_embeddings", Some(77))?,
            quick_gelu,
            layer_norm_eps: c.f64("layer_norm_eps", Some(1e-5))?,
        };
        if !config.hidden_size.is_multiple_of(config.heads) {
            return Err(SdError::Config {
                path: c.path,
                key: "num_attention_heads".into(),
                message: format!("hidden_size {} does not split into {} heads", config.hidden_size, config.heads),
            });
        }
        Ok(config)
    }
}

struct EncoderLayer {
    norm1: LayerNorm,
    q: Linear,
    k: Linear,
    v: Linear,
    out: Linear,
    norm2: LayerNorm,
    fc1: Linear,
    fc2: Linear,
}

pub struct TextEncoder {
    pub config: TextConfig,
    token_embedding: Tensor<2>,
    position_embedding: Tensor<2>,
    layers: Vec<EncoderLayer>,
    final_norm: LayerNorm,
}

impl TextEncoder {
    pub fn load(dir: &Path, device: &Device) -> Result<TextEncoder, SdError> {
        super::weights::load_component(dir, device, TextConfig::load, Self::from_weights)
    }

    pub fn from_weights(config: TextConfig, w: &mut Weights) -> Result<TextEncoder, SdError> {
        let (d, inner, eps) = (config.hidden_size, config.intermediate_size, config.layer_norm_eps);
        let token_embedding = w.take("text_model.embeddings.token_embedding.weight", [config.vocab_size, d])?;
        let position_embedding =
            w.take("text_model.embeddings.position_embedding.weight", [config.max_positions, d])?;
        w.skip("text_model.embeddings.position_ids");
        let layers = (0..config.layers)
            .map(|i| {
                let p = format!("text_model.encoder.layers.{i}");
                Ok(EncoderLayer {
                    norm1: LayerNorm::load(w, &format!("{p}.layer_norm1"), d, eps)?,
                    q: Linear::load(w, &format!("{p}.self_attn.q_proj"), d, d, true)?,
                    k: Linear::load(w, &format!("{p}.self_attn.k_proj"), d, d, true)?,
                    v: Linear::load(w, &format!("{p}.self_attn.v_proj"), d, d, true)?,
                    out: Linear::load(w, &format!("{p}.self_attn.out_proj"), d, d, true)?,
                    norm2: LayerNorm::load(w, &format!("{p}.layer_norm2"), d, eps)?,
                    fc1: Linear::load(w, &format!("{p}.mlp.fc1"), d, inner, true)?,
                    fc2: Linear::load(w, &format!("{p}.mlp.fc2"), inner, d, true)?,
                })
            })
            .collect::<Result<_, SdError>>()?;
        let final_norm = LayerNorm::load(w, "text_model.final_layer_norm", d, eps)?;
        Ok(TextEncoder { config, token_embedding, position_embedding, layers, final_norm })
    }

    /// Token ids (one row per prompt, all of the same length, at most `max_positions`) to
    /// hidden states [B, L, hidden].
    pub fn forward(&self, ids: &[Vec<u32>]) -> Result<Tensor<3>, SdError> {
        let length = ids.first().map(Vec::len).unwrap_or(0);
        if length == 0 || length > self.config.max_positions || ids.iter().any(|r| r.len() != length) {
            return Err(SdError::Unsupported(format!(
                "token rows must share one length in 1..={}",
                self.config.max_positions
            )));
        }
        if let Some(bad) = ids.iter().flatten().find(|&&t| t as usize >= self.config.vocab_size) {
            return Err(SdError::Unsupported(format!(
                "token id {bad} outside the vocabulary of {}",
                self.config.vocab_size
            )));
        }
        let device = self.token_embedding.device();
        let flat: Vec<i64> = ids.iter().flatten().map(|&t| t as i64).collect();
        let indices = Tensor::<2, Int>::from_data(TensorData::new(flat, [ids.len(), length]), &device);
        let positions = self.position_embedding.clone().narrow(0, 0, length).unsqueeze::<3>();
        let mut h = burn::tensor::module::embedding(self.token_embedding.clone(), indices) + positions;
        for layer in &self.layers {
            let normed = layer.norm1.forward(h.clone());
            let attended = multi_head_attention(
                layer.q.forward(normed.clone()),
                layer.k.forward(normed.clone()),
                layer.v.forward(normed),
                self.config.heads,
                true,
            );
            h = h + layer.out.forward(attended);
            let inner = layer.fc1.forward(layer.norm2.forward(h.clone()));
            let activated =
                if self.config.quick_gelu { inner.clone() * sigmoid(inner.mul_scalar(1.702)) } else { gelu(inner) };
            h = h + layer.fc2.forward(activated);
        }
        Ok(self.final_norm.forward(h))
    }
}

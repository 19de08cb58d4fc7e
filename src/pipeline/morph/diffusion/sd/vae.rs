//! diffusers' `AutoencoderKL` (the SD VAE): images in [-1, 1] to latents (the posterior mean
//! times the scaling factor, 0.18215 for SD) and back. The mid-block attention is read under
//! either key scheme diffusers has used (`query`/`key`/`value`/`proj_attn`, as the SD 2.1
//! files carry, or `to_q`/`to_k`/`to_v`/`to_out.0`).

use super::error::SdError;
use super::nn::{Conv2d, GroupNorm, Linear, multi_head_attention, upsample_nearest2};
use super::unet::ResnetBlock;
use super::weights::{ComponentConfig, Weights};
use burn::prelude::*;
use burn::tensor::activation::silu;
use burn::tensor::ops::PadMode;
use serde_json::json;
use std::path::Path;

#[derive(Clone, Debug, PartialEq)]
pub struct VaeConfig {
    pub in_channels: usize,
    pub out_channels: usize,
    pub block_out_channels: Vec<usize>,
    pub layers_per_block: usize,
    pub latent_channels: usize,
    pub norm_num_groups: usize,
    pub scaling_factor: f64,
}

impl VaeConfig {
    pub fn load(dir: &Path) -> Result<VaeConfig, SdError> {
        let c = ComponentConfig::load(dir)?;
        let block_out_channels = c.usizes("block_out_channels")?;
        for (key, kind) in [("down_block_types", "DownEncoderBlock2D"), ("up_block_types", "UpDecoderBlock2D")] {
            let kinds = c.strings(key)?;
            if kinds.len() != block_out_channels.len() || kinds.iter().any(|k| k != kind) {
                return Err(SdError::Config {
                    path: c.path.clone(),
                    key: key.into(),
                    message: format!("expected {} x {kind}", block_out_channels.len()),
                });
            }
        }
        c.require("act_fn", &[json!("silu")], "silu")?;
        let config = VaeConfig {
            in_channels: c.usize("in_channels", Some(3))?,
            out_channels: c.usize("out_channels", Some(3))?,
            block_out_channels,
            layers_per_block: c.usize("layers_per_block", Some(1))?,
            latent_channels: c.usize("latent_channels", Some(4))?,
            norm_num_groups: c.usize("norm_num_groups", Some(32))?,
            scaling_factor: c.f64("scaling_factor", Some(0.18215))?,
        };
        Ok(config)
    }

    /// How many times the encoder halves the image side.
    pub(crate) fn downscale(&self) -> usize {
        1 << (self.block_out_channels.len() - 1)
    }
}

/// The VAE's single-head attention over all pixels.
struct PixelAttention {
    norm: GroupNorm,
    q: Linear,
    k: Linear,
    v: Linear,
    out: Linear,
}

impl PixelAttention {
    fn load(w: &mut Weights, prefix: &str, channels: usize, groups: usize) -> Result<PixelAttention, SdError> {
        // The older names when the file has them (SD 2.1's files do), else the newer ones
        // (what diffusers 0.17 and later build and save).
        let old = w.contains(&format!("{prefix}.query.weight"));
        let names = if old { ["query", "key", "value", "proj_attn"] } else { ["to_q", "to_k", "to_v", "to_out.0"] };
        let mut layer = |n: &str| Linear::load(w, &format!("{prefix}.{n}"), channels, channels, true);
        let (q, k, v, out) = (layer(names[0])?, layer(names[1])?, layer(names[2])?, layer(names[3])?);
        Ok(PixelAttention {
            norm: GroupNorm::load(w, &format!("{prefix}.group_norm"), groups, channels, 1e-6)?,
            q,
            k,
            v,
            out,
        })
    }

    fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let [n, c, h, wd] = x.dims();
        let tokens = self.norm.forward(x.clone()).reshape([n, c, h * wd]).swap_dims(1, 2);
        let attended = multi_head_attention(
            self.q.forward(tokens.clone()),
            self.k.forward(tokens.clone()),
            self.v.forward(tokens),
            1,
            false,
        );
        self.out.forward(attended).swap_dims(1, 2).reshape([n, c, h, wd]) + x
    }
}

struct MidBlock {
    first: ResnetBlock,
    attention: PixelAttention,
    second: ResnetBlock,
}

impl MidBlock {
    fn load(w: &mut Weights, prefix: &str, channels: usize, groups: usize) -> Result<MidBlock, SdError> {
        Ok(MidBlock {
            first: ResnetBlock::load(w, &format!("{prefix}.resnets.0"), channels, channels, None, groups, 1e-6)?,
            attention: PixelAttention::load(w, &format!("{prefix}.attentions.0"), channels, groups)?,
            second: ResnetBlock::load(w, &format!("{prefix}.resnets.1"), channels, channels, None, groups, 1e-6)?,
        })
    }

    fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        self.second.forward(self.attention.forward(self.first.forward(x, None)), None)
    }
}

struct Stage {
    resnets: Vec<ResnetBlock>,
    resample: Option<Conv2d>,
}

pub struct Vae {
    pub config: VaeConfig,
    enc_conv_in: Conv2d,
    enc_down: Vec<Stage>,
    enc_mid: MidBlock,
    enc_norm_out: GroupNorm,
    enc_conv_out: Conv2d,
    quant_conv: Conv2d,
    post_quant_conv: Conv2d,
    dec_conv_in: Conv2d,
    dec_mid: MidBlock,
    dec_up: Vec<Stage>,
    dec_norm_out: GroupNorm,
    dec_conv_out: Conv2d,
}

impl Vae {
    pub fn load(dir: &Path, device: &Device) -> Result<Vae, SdError> {
        super::weights::load_component(dir, device, VaeConfig::load, Self::from_weights)
    }

    pub fn from_weights(config: VaeConfig, w: &mut Weights) -> Result<Vae, SdError> {
        let ch = &config.block_out_channels;
        let (blocks, groups, latent) = (ch.len(), config.norm_num_groups, config.latent_channels);
        let last = ch[blocks - 1];
        let enc_conv_in = Conv2d::load(w, "encoder.conv_in", config.in_channels, ch[0], 3, 1, 1)?;
        let mut enc_down = Vec::new();
        let mut out = ch[0];
        for (i, &block_channels) in ch.iter().enumerate() {
            let c_in = out;
            out = block_channels;
            let resnets = (0..config.layers_per_block)
                .map(|j| {
                    ResnetBlock::load(
                        w,
                        &format!("encoder.down_blocks.{i}.resnets.{j}"),
                        if j == 0 { c_in } else { out },
                        out,
                        None,
                        groups,
                        1e-6,
                    )
                })
                .collect::<Result<_, _>>()?;
            // Stride 2 without padding, after a one-pixel zero pad on the right and bottom.
            let resample = (i + 1 < blocks)
                .then(|| Conv2d::load(w, &format!("encoder.down_blocks.{i}.downsamplers.0.conv"), out, out, 3, 2, 0))
                .transpose()?;
            enc_down.push(Stage { resnets, resample });
        }
        let enc_mid = MidBlock::load(w, "encoder.mid_block", last, groups)?;
        let enc_norm_out = GroupNorm::load(w, "encoder.conv_norm_out", groups, last, 1e-6)?;
        let enc_conv_out = Conv2d::load(w, "encoder.conv_out", last, 2 * latent, 3, 1, 1)?;
        let quant_conv = Conv2d::load(w, "quant_conv", 2 * latent, 2 * latent, 1, 1, 0)?;
        let post_quant_conv = Conv2d::load(w, "post_quant_conv", latent, latent, 1, 1, 0)?;
        let dec_conv_in = Conv2d::load(w, "decoder.conv_in", latent, last, 3, 1, 1)?;
        let dec_mid = MidBlock::load(w, "decoder.mid_block", last, groups)?;
        let reversed: Vec<usize> = ch.iter().rev().copied().collect();
        let mut dec_up = Vec::new();
        let mut out = reversed[0];
        for (i, &block_channels) in reversed.iter().enumerate() {
            let c_in = out;
            out = block_channels;
            let resnets = (0..config.layers_per_block + 1)
                .map(|j| {
                    ResnetBlock::load(
                        w,
                        &format!("decoder.up_blocks.{i}.resnets.{j}"),
                        if j == 0 { c_in } else { out },
                        out,
                        None,
                        groups,
                        1e-6,
                    )
                })
                .collect::<Result<_, _>>()?;
            let resample = (i + 1 < blocks)
                .then(|| Conv2d::load(w, &format!("decoder.up_blocks.{i}.upsamplers.0.conv"), out, out, 3, 1, 1))
                .transpose()?;
            dec_up.push(Stage { resnets, resample });
        }
        let dec_norm_out = GroupNorm::load(w, "decoder.conv_norm_out", groups, ch[0], 1e-6)?;
        let dec_conv_out = Conv2d::load(w, "decoder.conv_out", ch[0], config.out_channels, 3, 1, 1)?;
        Ok(Vae {
            config,
            enc_conv_in,
            enc_down,
            enc_mid,
            enc_norm_out,
            enc_conv_out,
            quant_conv,
            post_quant_conv,
            dec_conv_in,
            dec_mid,
            dec_up,
            dec_norm_out,
            dec_conv_out,
        })
    }

    /// Images [B, 3, H, W] in [-1, 1] (H and W multiples of [`VaeConfig::downscale`]) to
    /// latents: the posterior mean times the scaling factor.
    pub fn encode(&self, image: Tensor<4>) -> Tensor<4> {
        self.encode_distribution(image).0
    }

    /// The posterior's mean and standard deviation, both times the scaling factor (the log
    /// variance clamped to [-30, 20] as diffusers does).
    pub(crate) fn encode_distribution(&self, image: Tensor<4>) -> (Tensor<4>, Tensor<4>) {
        let mut h = self.enc_conv_in.forward(image);
        for stage in &self.enc_down {
            for resnet in &stage.resnets {
                h = resnet.forward(h, None);
            }
            if let Some(conv) = &stage.resample {
                h = conv.forward(h.pad([(0, 1), (0, 1)], PadMode::Constant(0.0)));
            }
        }
        h = self.enc_mid.forward(h);
        let moments = self.quant_conv.forward(self.enc_conv_out.forward(silu(self.enc_norm_out.forward(h))));
        let latent = self.config.latent_channels;
        let mean = moments.clone().narrow(1, 0, latent).mul_scalar(self.config.scaling_factor);
        let std = moments
            .narrow(1, latent, latent)
            .clamp(-30.0, 20.0)
            .mul_scalar(0.5)
            .exp()
            .mul_scalar(self.config.scaling_factor);
        (mean, std)
    }

    /// Latents back to images in about [-1, 1].
    pub fn decode(&self, latent: Tensor<4>) -> Tensor<4> {
        let mut h =
            self.dec_conv_in.forward(self.post_quant_conv.forward(latent.div_scalar(self.config.scaling_factor)));
        h = self.dec_mid.forward(h);
        for stage in &self.dec_up {
            for resnet in &stage.resnets {
                h = resnet.forward(h, None);
            }
            if let Some(conv) = &stage.resample {
                h = conv.forward(upsample_nearest2(h));
            }
        }
        self.dec_conv_out.forward(silu(self.dec_norm_out.forward(h)))
    }
}

//! diffusers' `UNet2DConditionModel` for the Stable Diffusion family (1.x and 2.x configs), read
//! from `unet/config.json` and its safetensors file with the checkpoint's own key names.
//!
//! Two things the method needs pass through `forward` as explicit arguments, not hidden state:
//! the LoRA factors ([`UnetLora`], added to `to_q`, `to_k`, `to_v` and `to_out.0` of every
//! attention) and the self-attention control ([`AttnControl`]): DiffMorpher records the input
//! of every up-block self-attention while generating the two endpoints and, for the first
//! calls of an in-between frame, feeds the lerp of the two recordings as keys and values.

use super::error::SdError;
use super::lora::{AttentionLayout, AttentionLora, UnetLora};
use super::nn::{Conv2d, GroupNorm, LayerNorm, Linear, multi_head_attention, upsample_nearest2};
use super::weights::{ComponentConfig, Weights};
use burn::prelude::*;
use burn::tensor::TensorData;
use burn::tensor::activation::{gelu, silu};
use serde_json::json;
use std::path::Path;
use std::sync::Arc;

/// The parts of `unet/config.json` this port reads (and the values it checks are the SD ones).
#[derive(Clone, Debug, PartialEq)]
pub struct UnetConfig {
    pub in_channels: usize,
    pub out_channels: usize,
    pub block_out_channels: Vec<usize>,
    /// Per down block: has cross-attention (`CrossAttnDownBlock2D`) or not (`DownBlock2D`).
    pub down_attention: Vec<bool>,
    /// Per up block, in the up path's order.
    pub up_attention: Vec<bool>,
    pub layers_per_block: usize,
    pub norm_num_groups: usize,
    pub norm_eps: f64,
    pub cross_attention_dim: usize,
    /// Attention heads per down block (diffusers' `attention_head_dim`, which for these models
    /// is the head count: SD 2.1 has 5, 10, 20, 20 heads of 64 channels).
    pub heads: Vec<usize>,
    pub use_linear_projection: bool,
    pub flip_sin_to_cos: bool,
    pub freq_shift: f64,
    pub downsample_padding: usize,
    pub sample_size: usize,
}

impl UnetConfig {
    pub fn load(dir: &Path) -> Result<UnetConfig, SdError> {
        let c = ComponentConfig::load(dir)?;
        let block_out_channels = c.usizes("block_out_channels")?;
        let blocks = block_out_channels.len();
        let kinds = |key: &str, with: &str, without: &str| -> Result<Vec<bool>, SdError> {
            let list = c.strings(key)?;
            if list.len() != blocks {
                return Err(SdError::Config {
                    path: c.path.clone(),
                    key: key.into(),
                    message: format!("{} blocks for {blocks} block_out_channels", list.len()),
                });
            }
            list.iter()
                .map(|k| match k.as_str() {
                    k if k == with => Ok(true),
                    k if k == without => Ok(false),
                    other => Err(SdError::Config {
                        path: c.path.clone(),
                        key: key.into(),
                        message: format!("block type {other} is not supported ({with}, {without})"),
                    }),
                })
                .collect()
        };
        let down_attention = kinds("down_block_types", "CrossAttnDownBlock2D", "DownBlock2D")?;
        let up_attention = kinds("up_block_types", "CrossAttnUpBlock2D", "UpBlock2D")?;
        // diffusers names the head count `attention_head_dim` in these configs; newer configs
        // may carry the same list as `num_attention_heads`.
        let heads = match c.per_block("num_attention_heads", blocks)? {
            Some(h) => h,
            None => c.per_block("attention_head_dim", blocks)?.unwrap_or(vec![8; blocks]),
        };
        for (key, allowed, what) in [
            ("act_fn", vec![json!("silu")], "silu"),
            ("center_input_sample", vec![json!(false)], "false"),
            ("only_cross_attention", vec![json!(false)], "false"),
            ("dual_cross_attention", vec![json!(false)], "false"),
            ("resnet_time_scale_shift", vec![json!("default")], "default"),
            ("time_embedding_type", vec![json!("positional")], "positional"),
            ("mid_block_type", vec![json!("UNetMidBlock2DCrossAttn")], "UNetMidBlock2DCrossAttn"),
            ("conv_in_kernel", vec![json!(3)], "3"),
            ("conv_out_kernel", vec![json!(3)], "3"),
            ("transformer_layers_per_block", vec![json!(1)], "1"),
            // diffusers divides each mid-block resnet's output by it; every SD model has 1.
            ("mid_block_scale_factor", vec![json!(1), json!(1.0)], "1"),
        ] {
            c.require(key, &allowed, what)?;
        }
        for key in [
            "class_embed_type",
            "addition_embed_type",
            "time_cond_proj_dim",
            "encoder_hid_dim",
            "timestep_post_act",
            "time_embedding_dim",
            "num_class_embeds",
        ] {
            c.require(key, &[], "only null")?;
        }
        let config = UnetConfig {
            in_channels: c.usize("in_channels", Some(4))?,
            out_channels: c.usize("out_channels", Some(4))?,
            block_out_channels,
            down_attention,
            up_attention,
            layers_per_block: c.usize("layers_per_block", Some(2))?,
            norm_num_groups: c.usize("norm_num_groups", Some(32))?,
            norm_eps: c.f64("norm_eps", Some(1e-5))?,
            cross_attention_dim: c.usize("cross_attention_dim", Some(1280))?,
            heads,
            use_linear_projection: c.bool("use_linear_projection", false)?,
            flip_sin_to_cos: c.bool("flip_sin_to_cos", true)?,
            freq_shift: c.f64("freq_shift", Some(0.0))?,
            downsample_padding: c
                .usize("downsample_padding", Some(1))
                .or_else(|_| c.f64("downsample_padding", None).map(|p| p as usize))?,
            sample_size: c.usize("sample_size", Some(64))?,
        };
        for (i, (&ch, &h)) in config.block_out_channels.iter().zip(&config.heads).enumerate() {
            if ch % h != 0 || ch % config.norm_num_groups != 0 {
                return Err(SdError::Config {
                    path: c.path.clone(),
                    key: "block_out_channels".into(),
                    message: format!(
                        "block {i}: {ch} channels do not split into {h} heads and {} groups",
                        config.norm_num_groups
                    ),
                });
            }
        }
        Ok(config)
    }

    fn time_embed_dim(&self) -> usize {
        self.block_out_channels[0] * 4
    }
}

pub(super) struct ResnetBlock {
    norm1: GroupNorm,
    conv1: Conv2d,
    time_emb_proj: Option<Linear>,
    norm2: GroupNorm,
    conv2: Conv2d,
    conv_shortcut: Option<Conv2d>,
}

impl ResnetBlock {
    /// `temb_channels` None for the VAE's blocks, which have no time input.
    pub(super) fn load(
        w: &mut Weights,
        prefix: &str,
        c_in: usize,
        c_out: usize,
        temb_channels: Option<usize>,
        groups: usize,
        eps: f64,
    ) -> Result<ResnetBlock, SdError> {
        Ok(ResnetBlock {
            norm1: GroupNorm::load(w, &format!("{prefix}.norm1"), groups, c_in, eps)?,
            conv1: Conv2d::load(w, &format!("{prefix}.conv1"), c_in, c_out, 3, 1, 1)?,
            time_emb_proj: temb_channels
                .map(|t| Linear::load(w, &format!("{prefix}.time_emb_proj"), t, c_out, true))
                .transpose()?,
            norm2: GroupNorm::load(w, &format!("{prefix}.norm2"), groups, c_out, eps)?,
            conv2: Conv2d::load(w, &format!("{prefix}.conv2"), c_out, c_out, 3, 1, 1)?,
            conv_shortcut: (c_in != c_out)
                .then(|| Conv2d::load(w, &format!("{prefix}.conv_shortcut"), c_in, c_out, 1, 1, 0))
                .transpose()?,
        })
    }

    /// `temb_act` is silu(time embedding), shared by every block of one call.
    pub(super) fn forward(&self, x: Tensor<4>, temb_act: Option<&Tensor<2>>) -> Tensor<4> {
        let mut h = self.conv1.forward(silu(self.norm1.forward(x.clone())));
        if let (Some(proj), Some(t)) = (&self.time_emb_proj, temb_act) {
            h = h + proj.forward(t.clone()).unsqueeze_dim::<3>(2).unsqueeze_dim::<4>(3);
        }
        let h = self.conv2.forward(silu(self.norm2.forward(h)));
        let shortcut = match &self.conv_shortcut {
            Some(conv) => conv.forward(x),
            None => x,
        };
        shortcut + h
    }
}

/// What the up blocks' self-attentions do in one UNet call.
enum CallMode<'a> {
    Plain,
    /// Keep each up-block self-attention's input, one slot each.
    Record(&'a mut Vec<Option<Tensor<3>>>),
    /// Keys and values from (1 - alpha) first + alpha second.
    Inject {
        first: &'a [Option<Tensor<3>>],
        second: &'a [Option<Tensor<3>>],
        alpha: f64,
    },
}

/// The up-block self-attention inputs of consecutive UNet calls (one entry per call), up to a
/// limit: DiffMorpher uses only the first 50 x lambda = 30 calls of each endpoint.
#[derive(Clone, Debug, Default)]
pub struct AttnRecord {
    pub limit: usize,
    pub calls: Vec<Vec<Option<Tensor<3>>>>,
}

/// The self-attention control for a sequence of UNet calls.
#[derive(Clone, Debug)]
pub enum AttnControl {
    Plain,
    /// Records the next calls (up to the record's limit).
    Record(AttnRecord),
    /// Injects the lerp of two records into the next calls, as many as both hold; `call` counts
    /// the calls made so far.
    Inject {
        first: Arc<AttnRecord>,
        second: Arc<AttnRecord>,
        alpha: f64,
        call: usize,
    },
}

impl AttnControl {
    pub fn record(limit: usize) -> AttnControl {
        AttnControl::Record(AttnRecord { limit, calls: Vec::new() })
    }

    pub fn inject(first: Arc<AttnRecord>, second: Arc<AttnRecord>, alpha: f64) -> AttnControl {
        AttnControl::Inject { first, second, alpha, call: 0 }
    }

    /// The finished record of a `Record` control.
    pub fn into_record(self) -> Option<AttnRecord> {
        match self {
            AttnControl::Record(r) => Some(r),
            _ => None,
        }
    }
}

struct Attention {
    to_q: Linear,
    to_k: Linear,
    to_v: Linear,
    to_out: Linear,
    heads: usize,
    /// Index into [`UnetLora::attentions`].
    lora_index: usize,
    /// For an up-block self-attention: its slot in an [`AttnRecord`] call.
    record_slot: Option<usize>,
}

impl Attention {
    fn forward(
        &self,
        x: Tensor<3>,
        context: Option<&Tensor<3>>,
        lora: Option<&UnetLora>,
        mode: &mut CallMode,
    ) -> Tensor<3> {
        let lora: Option<&AttentionLora> = lora.and_then(|l| l.attentions.get(self.lora_index));
        // The tensor keys and values come from: the context for cross-attention; for
        // self-attention the input, or the injected blend.
        let mut kv_source = context.cloned().unwrap_or_else(|| x.clone());
        if let Some(slot) = self.record_slot {
            match mode {
                CallMode::Plain => {}
                CallMode::Record(slots) => {
                    if let Some(s) = slots.get_mut(slot) {
                        *s = Some(x.clone().detach());
                    }
                }
                CallMode::Inject { first, second, alpha } => {
                    if let (Some(Some(a)), Some(Some(b))) = (first.get(slot), second.get(slot)) {
                        kv_source = a.clone().mul_scalar(1.0 - *alpha) + b.clone().mul_scalar(*alpha);
                    }
                }
            }
        }
        let with_lora =
            |layer: &Linear, input: Tensor<3>, pick: fn(&AttentionLora) -> &super::lora::LoraLinear| -> Tensor<3> {
                let base = layer.forward(input.clone());
                match lora {
                    Some(l) => base + pick(l).forward(input),
                    None => base,
                }
            };
        let q = with_lora(&self.to_q, x, |l| &l.to_q);
        let k = with_lora(&self.to_k, kv_source.clone(), |l| &l.to_k);
        let v = with_lora(&self.to_v, kv_source, |l| &l.to_v);
        let attended = multi_head_attention(q, k, v, self.heads, false);
        with_lora(&self.to_out, attended, |l| &l.to_out)
    }
}

struct TransformerBlock {
    norm1: LayerNorm,
    attn1: Attention,
    norm2: LayerNorm,
    attn2: Attention,
    norm3: LayerNorm,
    ff_proj: Linear,
    ff_out: Linear,
}

impl TransformerBlock {
    fn forward(&self, x: Tensor<3>, context: &Tensor<3>, lora: Option<&UnetLora>, mode: &mut CallMode) -> Tensor<3> {
        let x = self.attn1.forward(self.norm1.forward(x.clone()), None, lora, mode) + x;
        let x = self.attn2.forward(self.norm2.forward(x.clone()), Some(context), lora, mode) + x;
        // GEGLU: the projection's first half gated by the exact GELU of its second half.
        let projected = self.ff_proj.forward(self.norm3.forward(x.clone()));
        let inner = projected.dims()[2] / 2;
        let value = projected.clone().narrow(2, 0, inner);
        let gate = projected.narrow(2, inner, inner);
        self.ff_out.forward(value * gelu(gate)) + x
    }
}

enum Projection {
    Linear(Linear),
    Conv(Conv2d),
}

struct Transformer2D {
    norm: GroupNorm,
    proj_in: Projection,
    blocks: Vec<TransformerBlock>,
    proj_out: Projection,
}

/// Shared construction state: the weights, and counters that give every attention its LoRA
/// index and every up-block self-attention its record slot, in call order.
pub(super) struct Builder<'a> {
    pub w: &'a mut Weights,
    pub attention_names: Vec<(String, usize, usize)>,
    pub record_slots: usize,
}

impl Builder<'_> {
    fn attention(
        &mut self,
        prefix: &str,
        dim: usize,
        kv_dim: usize,
        heads: usize,
        record: bool,
    ) -> Result<Attention, SdError> {
        let attention = Attention {
            to_q: Linear::load(self.w, &format!("{prefix}.to_q"), dim, dim, false)?,
            to_k: Linear::load(self.w, &format!("{prefix}.to_k"), kv_dim, dim, false)?,
            to_v: Linear::load(self.w, &format!("{prefix}.to_v"), kv_dim, dim, false)?,
            to_out: Linear::load(self.w, &format!("{prefix}.to_out.0"), dim, dim, true)?,
            heads,
            lora_index: self.attention_names.len(),
            record_slot: record.then_some(self.record_slots),
        };
        self.attention_names.push((prefix.to_string(), dim, kv_dim));
        if record {
            self.record_slots += 1;
        }
        Ok(attention)
    }

    fn transformer(
        &mut self,
        prefix: &str,
        channels: usize,
        heads: usize,
        config: &UnetConfig,
        up: bool,
    ) -> Result<Transformer2D, SdError> {
        let projection = |b: &mut Builder, name: &str| -> Result<Projection, SdError> {
            let key = format!("{prefix}.{name}");
            Ok(if config.use_linear_projection {
                Projection::Linear(Linear::load(b.w, &key, channels, channels, true)?)
            } else {
                Projection::Conv(Conv2d::load(b.w, &key, channels, channels, 1, 1, 0)?)
            })
        };
        let norm = GroupNorm::load(self.w, &format!("{prefix}.norm"), config.norm_num_groups, channels, 1e-6)?;
        let proj_in = projection(self, "proj_in")?;
        let block = format!("{prefix}.transformer_blocks.0");
        let blocks = vec![TransformerBlock {
            norm1: LayerNorm::load(self.w, &format!("{block}.norm1"), channels, 1e-5)?,
            attn1: self.attention(&format!("{block}.attn1"), channels, channels, heads, up)?,
            norm2: LayerNorm::load(self.w, &format!("{block}.norm2"), channels, 1e-5)?,
            attn2: self.attention(&format!("{block}.attn2"), channels, config.cross_attention_dim, heads, false)?,
            norm3: LayerNorm::load(self.w, &format!("{block}.norm3"), channels, 1e-5)?,
            ff_proj: Linear::load(self.w, &format!("{block}.ff.net.0.proj"), channels, channels * 8, true)?,
            ff_out: Linear::load(self.w, &format!("{block}.ff.net.2"), channels * 4, channels, true)?,
        }];
        let proj_out = projection(self, "proj_out")?;
        Ok(Transformer2D { norm, proj_in, blocks, proj_out })
    }
}

impl Transformer2D {
    fn forward(&self, x: Tensor<4>, context: &Tensor<3>, lora: Option<&UnetLora>, mode: &mut CallMode) -> Tensor<4> {
        let [n, c, h, w] = x.dims();
        let normed = self.norm.forward(x.clone());
        let tokens = |t: Tensor<4>| t.reshape([n, c, h * w]).swap_dims(1, 2);
        let image = |t: Tensor<3>| t.swap_dims(1, 2).reshape([n, c, h, w]);
        let mut hidden = match &self.proj_in {
            Projection::Linear(l) => l.forward(tokens(normed)),
            Projection::Conv(conv) => tokens(conv.forward(normed)),
        };
        for block in &self.blocks {
            hidden = block.forward(hidden, context, lora, mode);
        }
        let out = match &self.proj_out {
            Projection::Linear(l) => image(l.forward(hidden)),
            Projection::Conv(conv) => conv.forward(image(hidden)),
        };
        out + x
    }
}

struct DownBlock {
    resnets: Vec<ResnetBlock>,
    attentions: Vec<Transformer2D>,
    downsampler: Option<Conv2d>,
}

struct UpBlock {
    resnets: Vec<ResnetBlock>,
    attentions: Vec<Transformer2D>,
    upsampler: Option<Conv2d>,
}

/// The denoising UNet with frozen weights.
pub struct Unet {
    pub config: UnetConfig,
    conv_in: Conv2d,
    time_linear_1: Linear,
    time_linear_2: Linear,
    down: Vec<DownBlock>,
    mid_resnets: [ResnetBlock; 2],
    mid_attention: Transformer2D,
    up: Vec<UpBlock>,
    conv_norm_out: GroupNorm,
    conv_out: Conv2d,
    /// (diffusers module name, query dim, key/value input dim) of every attention, in LoRA order.
    pub attention_names: Vec<(String, usize, usize)>,
    /// How many up-block self-attentions a record call holds.
    pub record_slots: usize,
}

impl AttentionLayout for Unet {
    fn attention_names(&self) -> &[(String, usize, usize)] {
        &self.attention_names
    }
}

impl Unet {
    /// Reads `dir/config.json` and the weights; every tensor of the file must be used.
    pub fn load(dir: &Path, device: &Device) -> Result<Unet, SdError> {
        super::weights::load_component(dir, device, UnetConfig::load, Self::from_weights)
    }

    pub fn from_weights(config: UnetConfig, w: &mut Weights) -> Result<Unet, SdError> {
        let ch = &config.block_out_channels;
        let blocks = ch.len();
        let temb = config.time_embed_dim();
        let groups = config.norm_num_groups;
        let eps = config.norm_eps;
        let mut b = Builder { w, attention_names: Vec::new(), record_slots: 0 };
        let conv_in = Conv2d::load(b.w, "conv_in", config.in_channels, ch[0], 3, 1, 1)?;
        let time_linear_1 = Linear::load(b.w, "time_embedding.linear_1", ch[0], temb, true)?;
        let time_linear_2 = Linear::load(b.w, "time_embedding.linear_2", temb, temb, true)?;

        let mut down = Vec::new();
        let mut out_channels = ch[0];
        for (i, &block_channels) in ch.iter().enumerate() {
            let in_channels = out_channels;
            out_channels = block_channels;
            let mut resnets = Vec::new();
            let mut attentions = Vec::new();
            for j in 0..config.layers_per_block {
                let c_in = if j == 0 { in_channels } else { out_channels };
                resnets.push(ResnetBlock::load(
                    b.w,
                    &format!("down_blocks.{i}.resnets.{j}"),
                    c_in,
                    out_channels,
                    Some(temb),
                    groups,
                    eps,
                )?);
                if config.down_attention[i] {
                    attentions.push(b.transformer(
                        &format!("down_blocks.{i}.attentions.{j}"),
                        out_channels,
                        config.heads[i],
                        &config,
                        false,
                    )?);
                }
            }
            let downsampler = (i + 1 < blocks)
                .then(|| {
                    Conv2d::load(
                        b.w,
                        &format!("down_blocks.{i}.downsamplers.0.conv"),
                        out_channels,
                        out_channels,
                        3,
                        2,
                        config.downsample_padding,
                    )
                })
                .transpose()?;
            down.push(DownBlock { resnets, attentions, downsampler });
        }

        let last = ch[blocks - 1];
        let mid_resnets = [
            ResnetBlock::load(b.w, "mid_block.resnets.0", last, last, Some(temb), groups, eps)?,
            ResnetBlock::load(b.w, "mid_block.resnets.1", last, last, Some(temb), groups, eps)?,
        ];
        let mid_attention = b.transformer("mid_block.attentions.0", last, config.heads[blocks - 1], &config, false)?;

        let reversed: Vec<usize> = ch.iter().rev().copied().collect();
        let reversed_heads: Vec<usize> = config.heads.iter().rev().copied().collect();
        let mut up = Vec::new();
        let mut out_channels = reversed[0];
        for i in 0..blocks {
            let prev_output = out_channels;
            out_channels = reversed[i];
            let input_channels = reversed[(i + 1).min(blocks - 1)];
            let layers = config.layers_per_block + 1;
            let mut resnets = Vec::new();
            let mut attentions = Vec::new();
            for j in 0..layers {
                let skip = if j + 1 == layers { input_channels } else { out_channels };
                let c_in = if j == 0 { prev_output } else { out_channels };
                resnets.push(ResnetBlock::load(
                    b.w,
                    &format!("up_blocks.{i}.resnets.{j}"),
                    c_in + skip,
                    out_channels,
                    Some(temb),
                    groups,
                    eps,
                )?);
                if config.up_attention[i] {
                    attentions.push(b.transformer(
                        &format!("up_blocks.{i}.attentions.{j}"),
                        out_channels,
                        reversed_heads[i],
                        &config,
                        true,
                    )?);
                }
            }
            let upsampler = (i + 1 < blocks)
                .then(|| {
                    Conv2d::load(b.w, &format!("up_blocks.{i}.upsamplers.0.conv"), out_channels, out_channels, 3, 1, 1)
                })
                .transpose()?;
            up.push(UpBlock { resnets, attentions, upsampler });
        }
        let conv_norm_out = GroupNorm::load(b.w, "conv_norm_out", groups, ch[0], eps)?;
        let conv_out = Conv2d::load(b.w, "conv_out", ch[0], config.out_channels, 3, 1, 1)?;
        let (attention_names, record_slots) = (b.attention_names, b.record_slots);
        Ok(Unet {
            config,
            conv_in,
            time_linear_1,
            time_linear_2,
            down,
            mid_resnets,
            mid_attention,
            up,
            conv_norm_out,
            conv_out,
            attention_names,
            record_slots,
        })
    }

    /// diffusers' sinusoidal timestep embedding (`get_timestep_embedding`) of one timestep for
    /// `batch` rows.
    fn timestep_features(&self, timestep: f64, batch: usize, device: &Device) -> Tensor<2> {
        let dim = self.config.block_out_channels[0];
        let half = dim / 2;
        let mut row = vec![0f32; dim];
        for i in 0..half {
            let frequency = (-(10_000f64.ln()) * i as f64 / (half as f64 - self.config.freq_shift)).exp();
            let (sin, cos) = ((timestep * frequency).sin() as f32, (timestep * frequency).cos() as f32);
            // flip_sin_to_cos puts the cosines first.
            if self.config.flip_sin_to_cos {
                (row[i], row[half + i]) = (cos, sin);
            } else {
                (row[i], row[half + i]) = (sin, cos);
            }
        }
        let data: Vec<f32> = (0..batch).flat_map(|_| row.iter().copied()).collect();
        Tensor::<2>::from_data(TensorData::new(data, [batch, dim]), device)
    }

    /// The noise prediction for latents [B, C, H, W] at one timestep, conditioned on text
    /// embeddings [B, L, cross_attention_dim].
    pub fn forward(
        &self,
        sample: Tensor<4>,
        timestep: f64,
        context: &Tensor<3>,
        lora: Option<&UnetLora>,
        control: &mut AttnControl,
    ) -> Tensor<4> {
        let mut record_call: Vec<Option<Tensor<3>>> = vec![None; self.record_slots];
        match control {
            AttnControl::Plain => self.run(sample, timestep, context, lora, &mut CallMode::Plain),
            AttnControl::Record(record) => {
                if record.calls.len() < record.limit {
                    let out = self.run(sample, timestep, context, lora, &mut CallMode::Record(&mut record_call));
                    record.calls.push(record_call);
                    out
                } else {
                    self.run(sample, timestep, context, lora, &mut CallMode::Plain)
                }
            }
            AttnControl::Inject { first, second, alpha, call } => {
                let out = match (first.calls.get(*call), second.calls.get(*call)) {
                    (Some(a), Some(b)) => self.run(
                        sample,
                        timestep,
                        context,
                        lora,
                        &mut CallMode::Inject { first: a, second: b, alpha: *alpha },
                    ),
                    _ => self.run(sample, timestep, context, lora, &mut CallMode::Plain),
                };
                *call += 1;
                out
            }
        }
    }

    fn run(
        &self,
        sample: Tensor<4>,
        timestep: f64,
        context: &Tensor<3>,
        lora: Option<&UnetLora>,
        mode: &mut CallMode,
    ) -> Tensor<4> {
        let device = sample.device();
        let batch = sample.dims()[0];
        let temb = self
            .time_linear_2
            .forward(silu(self.time_linear_1.forward(self.timestep_features(timestep, batch, &device))));
        let temb_act = silu(temb);
        let mut h = self.conv_in.forward(sample);
        let mut skips = vec![h.clone()];
        for block in &self.down {
            for (j, resnet) in block.resnets.iter().enumerate() {
                h = resnet.forward(h, Some(&temb_act));
                if let Some(attention) = block.attentions.get(j) {
                    h = attention.forward(h, context, lora, mode);
                }
                skips.push(h.clone());
            }
            if let Some(conv) = &block.downsampler {
                h = conv.forward(h);
                skips.push(h.clone());
            }
        }
        h = self.mid_resnets[0].forward(h, Some(&temb_act));
        h = self.mid_attention.forward(h, context, lora, mode);
        h = self.mid_resnets[1].forward(h, Some(&temb_act));
        for block in &self.up {
            for (j, resnet) in block.resnets.iter().enumerate() {
                let skip = skips.pop().unwrap_or_else(|| h.clone());
                h = resnet.forward(Tensor::cat(vec![h, skip], 1), Some(&temb_act));
                if let Some(attention) = block.attentions.get(j) {
                    h = attention.forward(h, context, lora, mode);
                }
            }
            if let Some(conv) = &block.upsampler {
                h = conv.forward(upsample_nearest2(h));
            }
        }
        self.conv_out.forward(silu(self.conv_norm_out.forward(h)))
    }
}

//! A tiny random Stable Diffusion model in the exact diffusers folder layout, for tests,
//! benchmarks and the parity script (`bench/diffusion_parity.py` loads the same folder with
//! diffusers and transformers, which is what checks the key names independently): a UNet
//! with two blocks of 32 and 64 channels on 8x8 latents, a VAE for 16x16 images, a two-layer
//! text encoder, the SD 2.1-base scheduler config. Every tensor is drawn from one seed, so
//! the same seed writes the same files.

use super::clip::{TextConfig, TextEncoder};
use super::error::SdError;
use super::unet::{Unet, UnetConfig};
use super::vae::{Vae, VaeConfig};
use super::weights::{Weights, write_safetensors};
use serde_json::json;
use std::path::Path;

/// Text tokens the tiny text encoder reads (its `vocab_size`).
pub const TINY_VOCAB: usize = 1000;

fn unet_config() -> serde_json::Value {
    json!({
        "_class_name": "UNet2DConditionModel",
        "_diffusers_version": "0.17.1",
        "act_fn": "silu",
        "attention_head_dim": [2, 4],
        "block_out_channels": [32, 64],
        "center_input_sample": false,
        "cross_attention_dim": 32,
        "down_block_types": ["CrossAttnDownBlock2D", "DownBlock2D"],
        "downsample_padding": 1,
        "dual_cross_attention": false,
        "flip_sin_to_cos": true,
        "freq_shift": 0,
        "in_channels": 4,
        "layers_per_block": 2,
        "mid_block_scale_factor": 1,
        "norm_eps": 1e-05,
        "norm_num_groups": 8,
        "out_channels": 4,
        "sample_size": 8,
        "up_block_types": ["UpBlock2D", "CrossAttnUpBlock2D"],
        "use_linear_projection": true,
        "upcast_attention": false
    })
}

fn vae_config() -> serde_json::Value {
    json!({
        "_class_name": "AutoencoderKL",
        "_diffusers_version": "0.17.1",
        "act_fn": "silu",
        "block_out_channels": [32, 64],
        "down_block_types": ["DownEncoderBlock2D", "DownEncoderBlock2D"],
        "in_channels": 3,
        "latent_channels": 4,
        "layers_per_block": 1,
        "norm_num_groups": 8,
        "out_channels": 3,
        "sample_size": 16,
        "scaling_factor": 0.18215,
        "up_block_types": ["UpDecoderBlock2D", "UpDecoderBlock2D"]
    })
}

fn text_config() -> serde_json::Value {
    json!({
        "architectures": ["CLIPTextModel"],
        "model_type": "clip_text_model",
        "attention_dropout": 0.0,
        "bos_token_id": 0,
        "eos_token_id": 2,
        "pad_token_id": 1,
        "hidden_act": "gelu",
        "hidden_size": 32,
        "initializer_factor": 1.0,
        "initializer_range": 0.02,
        "intermediate_size": 64,
        "layer_norm_eps": 1e-05,
        "max_position_embeddings": 77,
        "num_attention_heads": 4,
        "num_hidden_layers": 2,
        "projection_dim": 32,
        "torch_dtype": "float32",
        "vocab_size": TINY_VOCAB
    })
}

/// SD 2.1-base's scheduler (PNDM with PLMS steps only).
fn scheduler_config() -> serde_json::Value {
    json!({
        "_class_name": "PNDMScheduler",
        "_diffusers_version": "0.17.1",
        "beta_end": 0.012,
        "beta_schedule": "scaled_linear",
        "beta_start": 0.00085,
        "clip_sample": false,
        "num_train_timesteps": 1000,
        "prediction_type": "epsilon",
        "set_alpha_to_one": false,
        "skip_prk_steps": true,
        "steps_offset": 1,
        "trained_betas": null
    })
}

fn model_index() -> serde_json::Value {
    json!({
        "_class_name": "StableDiffusionPipeline",
        "_diffusers_version": "0.17.1",
        "feature_extractor": [null, null],
        "requires_safety_checker": false,
        "safety_checker": [null, null],
        "scheduler": ["diffusers", "PNDMScheduler"],
        "text_encoder": ["transformers", "CLIPTextModel"],
        "tokenizer": ["transformers", "CLIPTokenizer"],
        "unet": ["diffusers", "UNet2DConditionModel"],
        "vae": ["diffusers", "AutoencoderKL"]
    })
}

fn write_json(path: &Path, value: &serde_json::Value) -> Result<(), SdError> {
    let text = serde_json::to_string_pretty(value)
        .map_err(|e| SdError::File { path: path.to_path_buf(), message: e.to_string() })?;
    crate::geometry::io::atomic_write(path, |f| std::io::Write::write_all(f, text.as_bytes()))
        .map_err(|e| SdError::File { path: path.to_path_buf(), message: e.to_string() })
}

fn make_dir(dir: &Path) -> Result<(), SdError> {
    std::fs::create_dir_all(dir).map_err(|e| SdError::File { path: dir.to_path_buf(), message: e.to_string() })
}

/// The seed the tests and the committed parity fixture use.
pub const TINY_SEED: u64 = 7;

/// Inputs for the parity check (`bench/diffusion_parity.py`), written beside the tiny model in
/// `parity/`: a non-zero LoRA in diffusers' attention-processor layout, and `inputs.safetensors`
/// with a latent [1, 4, 8, 8], text states [1, 77, 32], token ids [1, 77] (as f32), an image
/// [1, 3, 16, 16] in [-1, 1], a second latent, and four noise predictions for scheduler steps.
pub fn write_parity_inputs(root: &Path) -> Result<(), SdError> {
    let device = crate::pipeline::burn_device().map_err(SdError::Unsupported)?;
    let dir = root.join("parity");
    make_dir(&dir)?;
    let unet = Unet::load(&root.join("unet"), &device)?;
    super::lora::UnetLora::random(&unet, 4, TINY_SEED, 0.05, &device).save(&unet, &dir.join("lora.safetensors"))?;
    let wave = |shape: &[usize], phase: f64, amplitude: f64| -> (String, Vec<usize>, Vec<f32>) {
        let n: usize = shape.iter().product();
        let values = (0..n)
            .map(|i| {
                ((i as f64 * 0.618_034 + phase).sin() * amplitude
                    + (i as f64 * 0.137 + 2.0 * phase).cos() * 0.3 * amplitude) as f32
            })
            .collect();
        (String::new(), shape.to_vec(), values)
    };
    let named = |name: &str, t: (String, Vec<usize>, Vec<f32>)| (name.to_string(), t.1, t.2);
    let ids: Vec<f32> =
        (0..77).map(|i| if i == 0 { 0.0 } else { ((i * 37 + 11) % (TINY_VOCAB - 3) + 3) as f32 }).collect();
    let mut tensors = vec![
        named("latent", wave(&[1, 4, 8, 8], 0.1, 1.0)),
        named("latent_b", wave(&[1, 4, 8, 8], 1.3, 0.8)),
        named("context", wave(&[1, 77, 32], 0.7, 1.0)),
        ("ids".to_string(), vec![1, 77], ids),
        named("image", wave(&[1, 3, 16, 16], 2.1, 0.7)),
    ];
    for k in 0..4 {
        tensors.push(named(&format!("eps_{k}"), wave(&[1, 4, 8, 8], 3.0 + k as f64, 1.0)));
    }
    write_safetensors(&dir.join("inputs.safetensors"), &tensors)
}

/// Writes the tiny model under `root` (created if needed).
pub fn write_tiny_model(root: &Path, seed: u64) -> Result<(), SdError> {
    write_random_model(root, [unet_config(), vae_config(), text_config()], seed)
}

/// A random model with Stable Diffusion 2.1-base's configuration (865M UNet parameters, the
/// 23-layer OpenCLIP text tower): the real model's cost without its weights, for benchmarks.
/// About 5 GB on disk.
pub fn write_sd21_shaped_model(root: &Path, seed: u64) -> Result<(), SdError> {
    let mut unet = unet_config();
    for (k, v) in [
        ("attention_head_dim", json!([5, 10, 20, 20])),
        ("block_out_channels", json!([320, 640, 1280, 1280])),
        ("cross_attention_dim", json!(1024)),
        (
            "down_block_types",
            json!(["CrossAttnDownBlock2D", "CrossAttnDownBlock2D", "CrossAttnDownBlock2D", "DownBlock2D"]),
        ),
        ("up_block_types", json!(["UpBlock2D", "CrossAttnUpBlock2D", "CrossAttnUpBlock2D", "CrossAttnUpBlock2D"])),
        ("norm_num_groups", json!(32)),
        ("sample_size", json!(64)),
    ] {
        unet[k] = v;
    }
    let mut vae = vae_config();
    for (k, v) in [
        ("block_out_channels", json!([128, 256, 512, 512])),
        (
            "down_block_types",
            json!(["DownEncoderBlock2D", "DownEncoderBlock2D", "DownEncoderBlock2D", "DownEncoderBlock2D"]),
        ),
        ("up_block_types", json!(["UpDecoderBlock2D", "UpDecoderBlock2D", "UpDecoderBlock2D", "UpDecoderBlock2D"])),
        ("layers_per_block", json!(2)),
        ("norm_num_groups", json!(32)),
        ("sample_size", json!(512)),
    ] {
        vae[k] = v;
    }
    let mut text = text_config();
    for (k, v) in [
        ("hidden_size", json!(1024)),
        ("intermediate_size", json!(4096)),
        ("num_hidden_layers", json!(23)),
        ("num_attention_heads", json!(16)),
        ("projection_dim", json!(512)),
        ("vocab_size", json!(49408)),
    ] {
        text[k] = v;
    }
    write_random_model(root, [unet, vae, text], seed)
}

fn write_random_model(root: &Path, [unet, vae, text]: [serde_json::Value; 3], seed: u64) -> Result<(), SdError> {
    let device = crate::pipeline::burn_device().map_err(SdError::Unsupported)?;
    make_dir(root)?;
    write_json(&root.join("model_index.json"), &model_index())?;
    for (part, config) in [("unet", unet), ("vae", vae), ("text_encoder", text)] {
        let dir = root.join(part);
        make_dir(&dir)?;
        write_json(&dir.join("config.json"), &config)?;
    }
    // A few merges, so that some words are one token and others several.
    let merges = [
        ("c", "o"),
        ("co", "w</w>"),
        ("o", "f</w>"),
        ("s", "h"),
        ("a", "p"),
        ("ap", "e</w>"),
        ("sh", "ape</w>"),
        ("p", "h"),
        ("o", "t"),
        ("ot", "o</w>"),
        ("ph", "oto</w>"),
        ("t", "h"),
        ("th", "e</w>"),
    ];
    super::tokenizer::write_clip_tokenizer(&root.join("tokenizer"), &merges, "!")?;
    make_dir(&root.join("scheduler"))?;
    write_json(&root.join("scheduler").join("scheduler_config.json"), &scheduler_config())?;

    // Each network is built once from invented tensors; what it asked for is what is written.
    let mut w = Weights::random(seed, &device);
    Unet::from_weights(UnetConfig::load(&root.join("unet"))?, &mut w)?;
    write_safetensors(&root.join("unet").join("diffusion_pytorch_model.safetensors"), &w.into_invented())?;
    let mut w = Weights::random(seed.wrapping_add(1), &device);
    Vae::from_weights(VaeConfig::load(&root.join("vae"))?, &mut w)?;
    write_safetensors(&root.join("vae").join("diffusion_pytorch_model.safetensors"), &w.into_invented())?;
    let mut w = Weights::random(seed.wrapping_add(2), &device);
    TextEncoder::from_weights(TextConfig::load(&root.join("text_encoder"))?, &mut w)?;
    write_safetensors(&root.join("text_encoder").join("model.safetensors"), &w.into_invented())?;
    Ok(())
}

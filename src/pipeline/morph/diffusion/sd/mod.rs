//! Stable Diffusion's networks in burn, read from the user's diffusers folder (`unet/`, `vae/`,
//! `text_encoder/`, `scheduler/`, each with its `config.json`; weights as safetensors). The
//! structs follow diffusers' and transformers' modules so that every parameter is read under
//! its checkpoint key; a folder of another model fails on the first key or shape that does not
//! fit. Everything runs on whatever burn device it is loaded on (flex on the CPU here).

pub mod clip;
mod error;
pub mod lora;
pub mod nn;
pub mod tiny;
pub mod tokenizer;
pub mod unet;
pub mod vae;
pub mod weights;

use std::path::{Path, PathBuf};

pub use error::SdError;

/// The networks and the noise schedule of one model folder.
pub struct StableDiffusion {
    pub root: PathBuf,
    pub unet: unet::Unet,
    pub vae: vae::Vae,
    pub text_encoder: clip::TextEncoder,
    pub tokenizer: tokenizer::ClipTokenizer,
    pub schedule: super::scheduler::ScheduleConfig,
}

impl StableDiffusion {
    /// Loads every component, checking first that the folder has the diffusers layout.
    pub fn load(root: &Path, device: &burn::prelude::Device) -> Result<StableDiffusion, SdError> {
        for part in ["unet", "vae", "text_encoder", "tokenizer", "scheduler"] {
            let dir = root.join(part);
            if !dir.is_dir() {
                return Err(SdError::File {
                    path: root.to_path_buf(),
                    message: format!(
                        "no '{part}/' folder: expected a diffusers model folder (unet/, vae/, text_encoder/, tokenizer/, scheduler/)"
                    ),
                });
            }
        }
        let schedule = super::scheduler::ScheduleConfig::load(&root.join("scheduler").join("scheduler_config.json"))?;
        let vae = vae::Vae::load(&root.join("vae"), device)?;
        let text_encoder = clip::TextEncoder::load(&root.join("text_encoder"), device)?;
        let tokenizer = tokenizer::ClipTokenizer::load(&root.join("tokenizer"))?;
        if tokenizer.max_length > text_encoder.config.max_positions {
            return Err(SdError::Unsupported(format!(
                "the tokenizer pads to {} tokens, the text encoder reads {}",
                tokenizer.max_length, text_encoder.config.max_positions
            )));
        }
        let unet = unet::Unet::load(&root.join("unet"), device)?;
        if unet.config.cross_attention_dim != text_encoder.config.hidden_size {
            return Err(SdError::Unsupported(format!(
                "the UNet attends to {}-wide text states, the text encoder gives {}",
                unet.config.cross_attention_dim, text_encoder.config.hidden_size
            )));
        }
        if unet.config.in_channels != vae.config.latent_channels {
            return Err(SdError::Unsupported(format!(
                "the UNet takes {} latent channels, the VAE makes {}",
                unet.config.in_channels, vae.config.latent_channels
            )));
        }
        Ok(StableDiffusion { root: root.to_path_buf(), unet, vae, text_encoder, tokenizer, schedule })
    }
}

//! The diffusion morpher (DiffMorpher on Stable Diffusion 2.1-base, issue #13). Built so far:
//! the noise schedules and samplers ([`scheduler`]) and the interpolation between the endpoints'
//! latents, embeddings and LoRA factors ([`interpolate`]); the networks (UNet, VAE, text
//! encoder), LoRA training and the self-attention capture are still to come.

pub mod interpolate;
pub mod scheduler;

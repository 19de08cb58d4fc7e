//! The diffusion morpher (DiffMorpher on Stable Diffusion 2.1-base, issue #13). Built so far:
//! the noise schedules and samplers ([`scheduler`]), the interpolation between the endpoints'
//! latents, embeddings and LoRA factors ([`interpolate`]) and the networks with LoRA and the
//! self-attention control ([`sd`]); the tokenizer, LoRA training and the morph loop are still
//! to come.

pub mod interpolate;
pub mod morpher;
pub mod scheduler;
pub mod sd;

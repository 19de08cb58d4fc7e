//! The diffusion morpher (DiffMorpher on Stable Diffusion 2.1-base, issue #13). Built so far:
//! the noise schedules and samplers ([`scheduler`]); the UNet, VAE, text encoder, LoRA and the
//! interpolation are still to come.

pub mod scheduler;

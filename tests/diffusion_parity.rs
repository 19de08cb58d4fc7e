//! Parity with the reference implementation (issue #13): the committed fixture
//! `tests/data/diffusion_parity.safetensors` holds what diffusers 0.17.1 (DiffMorpher's pin) and
//! transformers computed on the tiny model `srif bench --write-tiny-model` writes (see
//! bench/diffusion_parity.py for how it was made and how to remake it): the UNet with and
//! without a LoRA loaded by diffusers' `load_attn_procs`, the VAE both ways, the text encoder,
//! PNDM and DDIM steps, and DiffMorpher's slerp + AdaIN. Our outputs must match to 2e-5 of the
//! reference's largest magnitude (measured: at most 3.7e-6, the UNet at t = 500; float32 sums in
//! another order).

use burn::prelude::*;
use burn::tensor::TensorData;
use safetensors::SafeTensors;
use sha2::{Digest, Sha256};
use srif_studio::pipeline::morph::diffusion::interpolate::slerp_adain;
use srif_studio::pipeline::morph::diffusion::scheduler::{NoiseSchedule, Sampler, SamplerState, ScheduleConfig};
use srif_studio::pipeline::morph::diffusion::sd::StableDiffusion;
use srif_studio::pipeline::morph::diffusion::sd::lora::UnetLora;
use srif_studio::pipeline::morph::diffusion::sd::tiny::{TINY_SEED, write_tiny_model};
use srif_studio::pipeline::morph::diffusion::sd::tokenizer::ClipTokenizer;
use srif_studio::pipeline::morph::diffusion::sd::unet::AttnControl;
use srif_studio::pipeline::morph::diffusion::sd::weights::write_safetensors;
use std::collections::BTreeMap;

const FIXTURE: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/data/diffusion_parity.safetensors");
const TOLERANCE: f32 = 2e-5;

struct Fixture {
    tensors: BTreeMap<String, (Vec<usize>, Vec<f32>)>,
    metadata: std::collections::HashMap<String, String>,
}

fn fixture() -> Fixture {
    let bytes = std::fs::read(FIXTURE).unwrap();
    let (_, meta) = SafeTensors::read_metadata(&bytes).unwrap();
    let metadata = meta.metadata().clone().unwrap_or_default();
    let file = SafeTensors::deserialize(&bytes).unwrap();
    let tensors = file
        .tensors()
        .into_iter()
        .map(|(k, v)| {
            (
                k,
                (
                    v.shape().to_vec(),
                    v.data().chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect(),
                ),
            )
        })
        .collect();
    Fixture { tensors, metadata }
}

impl Fixture {
    fn get(&self, key: &str) -> &(Vec<usize>, Vec<f32>) {
        self.tensors.get(key).unwrap_or_else(|| panic!("fixture has no {key}"))
    }
    fn tensor<const D: usize>(&self, key: &str, device: &Device) -> Tensor<D> {
        let (shape, values) = self.get(key);
        let shape: [usize; D] = shape.clone().try_into().unwrap();
        Tensor::<D>::from_data(TensorData::new(values.clone(), shape), device)
    }
}

/// Largest difference relative to the reference's largest magnitude.
fn compare(name: &str, ours: &[f32], reference: &[f32]) -> f32 {
    assert_eq!(ours.len(), reference.len(), "{name}: length");
    assert!(ours.iter().all(|v| v.is_finite()), "{name}: not finite");
    let scale = reference.iter().fold(0f32, |m, v| m.max(v.abs())).max(1e-6);
    let diff = ours.iter().zip(reference).fold(0f32, |m, (a, b)| m.max((a - b).abs()));
    let relative = diff / scale;
    println!("{name}: max |ours - diffusers| = {diff:.3e} ({relative:.2e} of max |ref| {scale:.3})");
    assert!(relative <= TOLERANCE, "{name}: {relative:.3e} > {TOLERANCE:e}");
    relative
}

fn values<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data().try_to_vec::<f32>().unwrap()
}

#[test]
fn networks_match_diffusers_and_transformers() {
    let fx = fixture();
    let dir = tempfile::tempdir().unwrap();
    write_tiny_model(dir.path(), TINY_SEED).unwrap();
    for file in [
        "unet/diffusion_pytorch_model.safetensors",
        "vae/diffusion_pytorch_model.safetensors",
        "text_encoder/model.safetensors",
    ] {
        let hash = format!("{:x}", Sha256::digest(std::fs::read(dir.path().join(file)).unwrap()));
        assert_eq!(
            Some(&hash),
            fx.metadata.get(file),
            "{file} differs from the tiny model the fixture was made from: regenerate it (bench/diffusion_parity.py)"
        );
    }
    let device = Device::default();
    let sd = StableDiffusion::load(dir.path(), &device).unwrap();
    let latent: Tensor<4> = fx.tensor("input.latent", &device);
    let context: Tensor<3> = fx.tensor("input.context", &device);
    for t in [500, 21] {
        let ours = values(sd.unet.forward(latent.clone(), t as f64, &context, None, &mut AttnControl::Plain));
        compare(&format!("unet t={t}"), &ours, &fx.get(&format!("unet_t{t}")).1);
    }
    // The LoRA as diffusers read it, written back to a file of its own and loaded by us.
    let lora_tensors: Vec<(String, Vec<usize>, Vec<f32>)> = fx
        .tensors
        .iter()
        .filter_map(|(k, (s, v))| k.strip_prefix("lora.").map(|name| (name.to_string(), s.clone(), v.clone())))
        .collect();
    let lora_path = dir.path().join("lora.safetensors");
    write_safetensors(&lora_path, &lora_tensors).unwrap();
    let lora = UnetLora::load(&sd.unet, &lora_path, &device).unwrap();
    let ours = values(sd.unet.forward(latent.clone(), 500.0, &context, Some(&lora), &mut AttnControl::Plain));
    compare("unet + LoRA t=500", &ours, &fx.get("unet_lora_t500").1);
    let without = &fx.get("unet_t500").1;
    assert!(
        fx.get("unet_lora_t500").1.iter().zip(without).any(|(a, b)| (a - b).abs() > 1e-3),
        "the LoRA changes the reference output"
    );

    compare("vae encode", &values(sd.vae.encode(fx.tensor("input.image", &device))), &fx.get("vae_latent").1);
    compare("vae decode", &values(sd.vae.decode(latent)), &fx.get("vae_decoded").1);

    let ids: Vec<u32> = fx.get("input.ids").1.iter().map(|&v| v as u32).collect();
    compare("text encoder", &values(sd.text_encoder.forward(&[ids]).unwrap()), &fx.get("text_hidden").1);
}

#[test]
fn schedulers_and_interpolation_match_the_reference() {
    let fx = fixture();
    let schedule = NoiseSchedule::new(&ScheduleConfig::sd21_base()).unwrap();
    let latent = fx.get("input.latent").1.clone();
    for (name, sampler) in [("pndm", Sampler::Pndm), ("ddim", Sampler::Ddim)] {
        let timesteps = schedule.timesteps(sampler, 50);
        let reference: Vec<i64> = fx.get(&format!("{name}_timesteps")).1.iter().map(|&t| t as i64).collect();
        assert_eq!(timesteps, reference, "{name} timesteps");
        let mut state = SamplerState::new(sampler, 50);
        let mut x = latent.clone();
        for (k, &t) in timesteps.iter().take(4).enumerate() {
            x = state.step(&schedule, &fx.get(&format!("input.eps_{k}")).1, t, &x);
        }
        compare(&format!("{name} after 4 steps"), &x, &fx.get(&format!("{name}_after_4")).1);
    }
    let latent_b = fx.get("input.latent_b").1.clone();
    for (alpha, key) in [(0.3, "slerp_adain_3"), (0.5, "slerp_adain_5")] {
        compare(key, &slerp_adain(&latent, &latent_b, 4, alpha), &fx.get(key).1);
    }
}

#[test]
fn tokenizer_matches_transformers_clip_tokenizer() {
    let fx = fixture();
    let dir = tempfile::tempdir().unwrap();
    write_tiny_model(dir.path(), TINY_SEED).unwrap();
    let tokenizer = ClipTokenizer::load(&dir.path().join("tokenizer")).unwrap();
    assert_eq!(tokenizer.pad_id, 0, "SD 2.x pads with '!', the first byte symbol");
    let prompts: Vec<&str> = fx.metadata["prompts"].split('\n').collect();
    assert_eq!(prompts.len(), 5);
    for (i, prompt) in prompts.iter().enumerate() {
        let as_ids = |key: String| -> Vec<u32> { fx.get(&key).1.iter().map(|&v| v as u32).collect() };
        assert_eq!(tokenizer.tokens(prompt).unwrap(), as_ids(format!("tokens_raw_{i}")), "tokens of '{prompt}'");
        assert_eq!(tokenizer.encode(prompt).unwrap(), as_ids(format!("tokens_{i}")), "padded ids of '{prompt}'");
    }
}

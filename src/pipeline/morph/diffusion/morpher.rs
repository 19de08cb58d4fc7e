//! DiffMorpher as a [`Morpher`]: for each view pair, a LoRA fitted to each render, both renders
//! inverted to noise with their own LoRA and prompt, the endpoints' up-block self-attention
//! inputs recorded, then every in-between frame sampled from the slerp (+ AdaIN) of the two
//! noises with the lerped LoRA and text embedding, its first calls attending to the lerp of the
//! recordings. Frames 0 and F-1 are the renders themselves (the morph folder's convention).
//!
//! Settings follow DiffMorpher's: LoRA rank 16, 200 AdamW steps at 2e-4 (weight decay 1e-2,
//! eps 1e-8) per render, each on a fresh draw from the VAE posterior, a random timestep in
//! [0, 1000) and fresh noise; 50 inference steps, guidance 1; self-attention injected for the
//! first 50 x 0.6 = 30 UNet calls. Randomness comes from one seed, so a run repeats exactly.

use super::scheduler::{Latent, NoiseSchedule, Sampler, SamplerState, invert_step};
use super::sd::lora::UnetLora;
use super::sd::unet::AttnControl;
use super::sd::{SdError, StableDiffusion};
use crate::pipeline::flow::net::SeededRng;
use crate::pipeline::morph::{MorphError, MorphFrames, Morpher, ViewPair, mask_of};
use burn::optim::{AdamWConfig, GradientsParams};
use burn::prelude::*;
use burn::tensor::TensorData;
use serde::{Deserialize, Serialize};
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

impl Latent for Tensor<4> {
    fn scale_add(&self, a: f64, other: &Self, b: f64) -> Self {
        self.clone().mul_scalar(a) + other.clone().mul_scalar(b)
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct DiffusionSettings {
    /// The diffusers model folder (Stable Diffusion 2.1-base for the paper's results).
    pub model: PathBuf,
    /// Prompts for the source and target renders (DiffMorpher takes one per image).
    pub prompt_source: String,
    pub prompt_target: String,
    pub sampler: Sampler,
    pub inference_steps: usize,
    pub lora_steps: usize,
    pub lora_rank: usize,
    pub lora_lr: f64,
    /// Share of the inference calls whose self-attention uses the endpoints' recordings.
    pub attention_lambda: f64,
    /// AdaIN of the slerped noise to the blended channel statistics.
    pub adain: bool,
    /// DiffMorpher's optional second pass at alphas that spread the change between
    /// consecutive frames evenly (MSE in place of its LPIPS); twice the sampling.
    pub reschedule: bool,
    pub seed: u64,
}

impl Default for DiffusionSettings {
    fn default() -> Self {
        DiffusionSettings {
            model: PathBuf::new(),
            prompt_source: String::new(),
            prompt_target: String::new(),
            sampler: Sampler::Pndm,
            inference_steps: 50,
            lora_steps: 200,
            lora_rank: 16,
            lora_lr: 2e-4,
            attention_lambda: 0.6,
            adain: true,
            reschedule: false,
            seed: 0,
        }
    }
}

impl crate::pipeline::settings::Describe for DiffusionSettings {
    const SETTINGS: &'static [crate::pipeline::settings::Setting<Self>] = {
        use crate::pipeline::settings::{Setting, SettingInfo, setting};
        &[
            setting!(
                SettingInfo::count("inference steps", "Denoising steps of each frame", 1.0, 1000.0),
                inference_steps as usize
            ),
            setting!(
                SettingInfo::count("LoRA steps", "Fine-tuning steps of each end's LoRA (0: none)", 0.0, 100_000.0),
                lora_steps as usize
            ),
            setting!(SettingInfo::count("LoRA rank", "Rank of the LoRA updates", 1.0, 1024.0), lora_rank as usize),
            setting!(
                SettingInfo::real("attention lambda", "Where the attention interpolation switches on (0..1)", 0.0, 1.0),
                attention_lambda
            ),
            setting!(
                SettingInfo::real("LoRA learning rate", "Adam's learning rate of the LoRA", 0.0, 1.0).advanced(),
                lora_lr
            ),
            setting!(SettingInfo::count("seed", "The shared starting noise", 0.0, u32::MAX as f64), seed as u64),
        ]
    };
}

/// What one view pair costs in UNet calls (LoRA steps count one call each, with a backward).
pub fn calls_per_pair(settings: &DiffusionSettings, in_betweens: usize) -> usize {
    let sampling = match settings.sampler {
        Sampler::Pndm => settings.inference_steps + 1,
        Sampler::Ddim => settings.inference_steps,
    };
    let recorded = injected_calls(settings).min(sampling);
    let passes = if settings.reschedule { 2 } else { 1 };
    2 * settings.lora_steps + 2 * sampling + 2 * recorded + passes * in_betweens * sampling
}

/// DiffMorpher injects while the call index is below 50 x lambda (for 50 steps: 30 calls).
fn injected_calls(settings: &DiffusionSettings) -> usize {
    (settings.inference_steps as f64 * settings.attention_lambda).ceil() as usize
}

fn noise_like(shape: [usize; 4], rng: &mut SeededRng, device: &Device) -> Tensor<4> {
    let values: Vec<f32> = (0..shape.iter().product()).map(|_| rng.normal()).collect();
    Tensor::<4>::from_data(TensorData::new(values, shape), device)
}

/// Counts UNet calls for progress and checks for cancel between them.
struct Calls<'a> {
    done: usize,
    report: &'a dyn Fn(usize),
    cancel: &'a AtomicBool,
}

impl Calls<'_> {
    fn tick(&mut self) -> Result<(), MorphError> {
        if self.cancel.load(Ordering::Relaxed) {
            return Err(MorphError::Cancelled);
        }
        self.done += 1;
        (self.report)(self.done);
        Ok(())
    }
}

fn sd_error(e: SdError) -> MorphError {
    MorphError::Invalid(e.to_string())
}

pub struct DiffusionMorpher {
    pub settings: DiffusionSettings,
    /// (camera, alphas) of each view of the last morph, when rescheduled.
    view_alphas: std::sync::Mutex<Vec<(usize, Vec<f32>)>>,
    model: StableDiffusion,
    schedule: NoiseSchedule,
    device: Device,
}

impl DiffusionMorpher {
    /// Loads the model onto the default device with autodiff (LoRA training needs it; frozen
    /// weights carry no gradient state).
    pub fn load(settings: DiffusionSettings) -> Result<DiffusionMorpher, SdError> {
        crate::pipeline::settings::check_ranges(&settings).map_err(SdError::Unsupported)?;
        if settings.inference_steps == 0
            || settings.lora_rank == 0
            || !(0.0..=1.0).contains(&settings.attention_lambda)
            || settings.lora_lr.is_nan()
            || settings.lora_lr < 0.0
        {
            return Err(SdError::Unsupported(
                "inference steps and LoRA rank must be positive, lambda in [0, 1], the learning rate not negative"
                    .into(),
            ));
        }
        let device = crate::pipeline::burn_device().map_err(SdError::Unsupported)?.autodiff();
        let model = StableDiffusion::load(&settings.model, &device)?;
        let schedule = NoiseSchedule::new(&model.schedule)?;
        Ok(DiffusionMorpher { settings, model, schedule, device, view_alphas: Default::default() })
    }

    /// The image side the model works at (e.g. 512 for SD 2.1-base).
    pub fn image_size(&self) -> usize {
        self.model.unet.config.sample_size * self.model.vae.config.downscale()
    }

    /// A render as the VAE's input: resized to [`Self::image_size`], RGB in [-1, 1].
    pub fn image_tensor(&self, image: &image::RgbaImage) -> Tensor<4> {
        let side = self.image_size() as u32;
        let resized = image::imageops::resize(image, side, side, image::imageops::FilterType::CatmullRom);
        let n = (side * side) as usize;
        let mut values = vec![0f32; 3 * n];
        for (i, p) in resized.pixels().enumerate() {
            for c in 0..3 {
                values[c * n + i] = p.0[c] as f32 / 127.5 - 1.0;
            }
        }
        Tensor::<4>::from_data(TensorData::new(values, [1, 3, side as usize, side as usize]), &self.device)
    }

    fn to_image(&self, decoded: Tensor<4>, width: u32, height: u32) -> image::RgbaImage {
        let [_, _, h, w] = decoded.dims();
        let values = decoded.into_data().try_to_vec::<f32>().unwrap_or_default();
        let n = h * w;
        let byte = |v: f32| (((v.clamp(-1.0, 1.0) + 1.0) * 127.5).round()) as u8;
        let full = image::RgbaImage::from_fn(w as u32, h as u32, |x, y| {
            let i = y as usize * w + x as usize;
            let at = |c: usize| values.get(c * n + i).copied().unwrap_or(-1.0);
            image::Rgba([byte(at(0)), byte(at(1)), byte(at(2)), 255])
        });
        image::imageops::resize(&full, width, height, image::imageops::FilterType::CatmullRom)
    }

    pub fn text_embedding(&self, prompt: &str) -> Result<Tensor<3>, SdError> {
        let ids = self.model.tokenizer.encode(prompt)?;
        Ok(self.model.text_encoder.forward(&[ids])?.detach())
    }

    /// A fresh LoRA for this model (zero up factors: the base model).
    pub fn fresh_lora(&self, rank: usize) -> UnetLora {
        UnetLora::new(&self.model.unet, rank, self.settings.seed, &self.device).frozen()
    }

    /// The posterior mean latent of an image tensor.
    pub fn latent_of(&self, image: &Tensor<4>) -> Tensor<4> {
        self.model.vae.encode(image.clone()).detach()
    }

    /// The LoRA training loss (noise-prediction MSE) of `lora` on `latent`, averaged over
    /// `draws` fixed (timestep, noise) draws of `seed`: a repeatable measure of the fit.
    pub fn lora_loss(
        &self,
        latent: &Tensor<4>,
        embedding: &Tensor<3>,
        lora: &UnetLora,
        seed: u64,
        draws: usize,
    ) -> f32 {
        let mut rng = SeededRng::new(seed);
        let mut total = 0.0;
        for _ in 0..draws {
            let noise = noise_like(latent.dims(), &mut rng, &self.device);
            let t = ((rng.next_f32() * self.schedule.train_timesteps() as f32) as usize)
                .min(self.schedule.train_timesteps() - 1);
            let a = self.schedule.alpha(t as i64);
            let noisy = latent.clone().mul_scalar(a.sqrt()) + noise.clone().mul_scalar((1.0 - a).sqrt());
            let predicted = self.model.unet.forward(noisy, t as f64, embedding, Some(lora), &mut AttnControl::Plain);
            total += (predicted - noise).square().mean().into_scalar::<f32>();
        }
        total / draws.max(1) as f32
    }

    /// DiffMorpher's LoRA fit to one image: returns the LoRA (frozen) and the loss per step.
    pub fn train_lora(
        &self,
        image: &Tensor<4>,
        embedding: &Tensor<3>,
        seed: u64,
        calls: &mut dyn FnMut() -> Result<(), MorphError>,
    ) -> Result<(UnetLora, Vec<f32>), MorphError> {
        let s = &self.settings;
        let (mean, std) = self.model.vae.encode_distribution(image.clone());
        let (mean, std) = (mean.detach(), std.detach());
        let mut rng = SeededRng::new(seed);
        let mut lora = Some(UnetLora::new(&self.model.unet, s.lora_rank, seed, &self.device));
        let mut optimizer =
            AdamWConfig::new().with_beta_1(0.9).with_beta_2(0.999).with_epsilon(1e-8).with_weight_decay(1e-2).init();
        let mut losses = Vec::with_capacity(s.lora_steps);
        let shape = mean.dims();
        for _ in 0..s.lora_steps {
            let current =
                lora.take().ok_or_else(|| MorphError::Invalid("the LoRA was lost in a failed step".into()))?;
            let latent = mean.clone() + std.clone() * noise_like(shape, &mut rng, &self.device);
            let noise = noise_like(shape, &mut rng, &self.device);
            let t = ((rng.next_f32() * self.schedule.train_timesteps() as f32) as usize)
                .min(self.schedule.train_timesteps() - 1);
            let a = self.schedule.alpha(t as i64);
            let noisy = latent.mul_scalar(a.sqrt()) + noise.clone().mul_scalar((1.0 - a).sqrt());
            let predicted =
                self.model.unet.forward(noisy, t as f64, embedding, Some(&current), &mut AttnControl::Plain);
            let loss = (predicted - noise).square().mean();
            let value = loss.clone().into_scalar::<f32>();
            if !value.is_finite() {
                return Err(MorphError::Invalid(format!("the LoRA loss diverged (step {})", losses.len())));
            }
            losses.push(value);
            let grads = GradientsParams::from_grads(loss.backward(), &current);
            lora = Some(optimizer.step(s.lora_lr, current, grads));
            calls()?;
        }
        let lora = lora.ok_or_else(|| MorphError::Invalid("no LoRA after training".into()))?;
        Ok((lora.frozen(), losses))
    }

    fn timesteps(&self) -> Vec<i64> {
        self.schedule.timesteps(self.settings.sampler, self.settings.inference_steps)
    }

    /// Latent to noise with the guidance-1 inversion of the chosen sampler.
    pub fn invert(
        &self,
        latent: Tensor<4>,
        embedding: &Tensor<3>,
        lora: &UnetLora,
        calls: &mut dyn FnMut() -> Result<(), MorphError>,
    ) -> Result<Tensor<4>, MorphError> {
        let mut x = latent;
        for &t in self.timesteps().iter().rev() {
            let eps = self.model.unet.forward(x.clone(), t as f64, embedding, Some(lora), &mut AttnControl::Plain);
            x = invert_step(&self.schedule, self.settings.sampler, self.settings.inference_steps, &eps, t, &x).detach();
            calls()?;
        }
        Ok(x)
    }

    /// Noise to latent; `max_calls` stops early (recording runs need only the first calls).
    pub fn sample(
        &self,
        noise: Tensor<4>,
        embedding: &Tensor<3>,
        lora: &UnetLora,
        control: &mut AttnControl,
        max_calls: usize,
        calls: &mut dyn FnMut() -> Result<(), MorphError>,
    ) -> Result<Tensor<4>, MorphError> {
        let mut state = SamplerState::new(self.settings.sampler, self.settings.inference_steps);
        let mut x = noise;
        for &t in self.timesteps().iter().take(max_calls) {
            let eps = self.model.unet.forward(x.clone(), t as f64, embedding, Some(lora), control);
            x = state.step(&self.schedule, &eps, t, &x).detach();
            calls()?;
        }
        Ok(x)
    }

    /// Everything a pair's frames are sampled from: LoRAs fitted to both renders, their
    /// inverted noises and the endpoints' self-attention recordings.
    fn prepare(&self, pair: &ViewPair, seed: u64, calls: &mut Calls) -> Result<PreparedPair, MorphError> {
        let s = &self.settings;
        let embeddings = [
            self.text_embedding(&s.prompt_source).map_err(sd_error)?,
            self.text_embedding(&s.prompt_target).map_err(sd_error)?,
        ];
        let images = [self.image_tensor(&pair.source), self.image_tensor(&pair.target)];
        let (lora_a, _) = self.train_lora(&images[0], &embeddings[0], seed, &mut || calls.tick())?;
        let (lora_b, _) = self.train_lora(&images[1], &embeddings[1], seed.wrapping_add(1), &mut || calls.tick())?;
        let loras = [lora_a, lora_b];
        let mut noises = Vec::new();
        for k in 0..2 {
            let latent = self.latent_of(&images[k]);
            noises.push(self.invert(latent, &embeddings[k], &loras[k], &mut || calls.tick())?);
        }
        // The endpoints' self-attention inputs, recorded over the calls that will be injected.
        let inject = injected_calls(s);
        let mut records = Vec::new();
        for k in 0..2 {
            let mut control = AttnControl::record(inject);
            self.sample(noises[k].clone(), &embeddings[k], &loras[k], &mut control, inject, &mut || calls.tick())?;
            records.push(Arc::new(control.into_record().unwrap_or_default()));
        }
        let shape = noises[0].dims();
        let host = |t: &Tensor<4>| t.clone().into_data().try_to_vec::<f32>().unwrap_or_default();
        let noises = [host(&noises[0]), host(&noises[1])];
        let records = [records[0].clone(), records[1].clone()];
        Ok(PreparedPair { embeddings, loras, noises, shape, records })
    }

    /// The in-between images of a prepared pair at `alphas` (all strictly between 0 and 1).
    fn generate(
        &self,
        p: &PreparedPair,
        alphas: &[f32],
        size: (u32, u32),
        calls: &mut Calls,
    ) -> Result<Vec<image::RgbaImage>, MorphError> {
        let mut frames = Vec::new();
        for &alpha in alphas {
            let alpha = alpha as f64;
            let blended = if self.settings.adain {
                super::interpolate::slerp_adain(&p.noises[0], &p.noises[1], p.shape[1], alpha)
            } else {
                super::interpolate::slerp(&p.noises[0], &p.noises[1], alpha)
            };
            let noise = Tensor::<4>::from_data(TensorData::new(blended, p.shape), &self.device);
            let lora = UnetLora::lerp(&p.loras[0], &p.loras[1], alpha);
            let embedding = p.embeddings[0].clone().mul_scalar(1.0 - alpha) + p.embeddings[1].clone().mul_scalar(alpha);
            let mut control = AttnControl::inject(p.records[0].clone(), p.records[1].clone(), alpha);
            let latent = self.sample(noise, &embedding, &lora, &mut control, usize::MAX, &mut || calls.tick())?;
            frames.push(self.to_image(self.model.vae.decode(latent), size.0, size.1));
        }
        Ok(frames)
    }
}

struct PreparedPair {
    embeddings: [Tensor<3>; 2],
    loras: [UnetLora; 2],
    noises: [Vec<f32>; 2],
    shape: [usize; 4],
    records: [Arc<super::sd::unet::AttnRecord>; 2],
}

/// Mean squared difference of two images' RGB in [0, 1]: the distance the reschedule uses in
/// place of LPIPS (whose AlexNet weights are not here; DiffMorpher's own code keeps MSE as the
/// commented-out alternative).
fn image_distance(a: &image::RgbaImage, b: &image::RgbaImage) -> f64 {
    let b = if a.dimensions() == b.dimensions() {
        b.clone()
    } else {
        image::imageops::resize(b, a.width(), a.height(), image::imageops::FilterType::Triangle)
    };
    let sum: f64 = a
        .pixels()
        .zip(b.pixels())
        .map(|(p, q)| (0..3).map(|c| ((p.0[c] as f64 - q.0[c] as f64) / 255.0).powi(2)).sum::<f64>())
        .sum();
    sum / (3.0 * a.width() as f64 * a.height() as f64).max(1.0)
}

/// DiffMorpher's reschedule: given frames at `alphas` (ends included, increasing), the alphas at
/// which the cumulative distance between consecutive frames is spread evenly (piecewise-linear
/// inverse of the normalised cumulative distance). Returns the uniform alphas back when every
/// frame is the same.
pub fn reschedule(alphas: &[f32], frames: &[image::RgbaImage]) -> Vec<f32> {
    let n = alphas.len().min(frames.len());
    if n < 3 {
        return alphas.to_vec();
    }
    let mut cumulative = vec![0.0f64];
    for w in frames[..n].windows(2) {
        let last = *cumulative.last().unwrap_or(&0.0);
        cumulative.push(last + image_distance(&w[0], &w[1]));
    }
    let total = cumulative[n - 1];
    if total.is_nan() || total <= 0.0 {
        return alphas.to_vec();
    }
    (0..n)
        .map(|j| {
            let y = j as f64 / (n - 1) as f64 * total;
            // The segment [k, k+1] whose cumulative distances bracket y (zero-length ones skipped).
            let k = (0..n - 1).find(|&k| cumulative[k + 1] >= y && cumulative[k + 1] > cumulative[k]).unwrap_or(n - 2);
            let (y0, y1) = (cumulative[k], cumulative[k + 1]);
            let f = if y1 > y0 { ((y - y0) / (y1 - y0)).clamp(0.0, 1.0) } else { 0.0 };
            (alphas[k] as f64 + f * (alphas[k + 1] - alphas[k]) as f64) as f32
        })
        .collect()
}

impl Morpher for DiffusionMorpher {
    fn name(&self) -> &'static str {
        "diffusion"
    }

    /// The settings, and with the reschedule each view's alphas of the last morph.
    fn settings(&self) -> serde_json::Value {
        let mut value = serde_json::to_value(&self.settings).unwrap_or_default();
        if self.settings.reschedule
            && let Ok(all) = self.view_alphas.lock()
        {
            value["view_alphas"] = serde_json::json!(
                all.iter().map(|(camera, a)| serde_json::json!({"camera": camera, "alphas": a})).collect::<Vec<_>>()
            );
        }
        value
    }

    fn progress_unit(&self) -> &'static str {
        "UNet calls"
    }

    /// Views one after another (each call already uses every core).
    fn morph(
        &self,
        pairs: &[ViewPair],
        alphas: &[f32],
        progress: &(dyn Fn(usize, usize) + Sync),
        cancel: &AtomicBool,
    ) -> Result<Vec<MorphFrames>, MorphError> {
        let inner: Vec<f32> = alphas.iter().copied().filter(|&a| a > 0.0 && a < 1.0).collect();
        let per_pair = calls_per_pair(&self.settings, inner.len());
        let total = per_pair * pairs.len();
        if let Ok(mut all) = self.view_alphas.lock() {
            all.clear();
        }
        let mut out = Vec::new();
        for (v, pair) in pairs.iter().enumerate() {
            let report = |done: usize| progress(v * per_pair + done, total);
            let mut calls = Calls { done: 0, report: &report, cancel };
            let prepared = self.prepare(pair, self.settings.seed.wrapping_add(1000 * v as u64), &mut calls)?;
            let size = (pair.source.width(), pair.source.height());
            let with_ends = |generated: Vec<image::RgbaImage>| -> Vec<image::RgbaImage> {
                let mut generated = generated.into_iter();
                alphas
                    .iter()
                    .map(|&a| {
                        if a <= 0.0 {
                            pair.source.clone()
                        } else if a >= 1.0 {
                            pair.target.clone()
                        } else {
                            generated.next().unwrap_or_else(|| pair.source.clone())
                        }
                    })
                    .collect()
            };
            let mut frames = with_ends(self.generate(&prepared, &inner, size, &mut calls)?);
            let mut used = alphas.to_vec();
            if self.settings.reschedule {
                // Frame j stays at time j / (F - 1); its alpha moves so that the frames change
                // evenly, and is recorded per view in morph.json's settings.
                used = reschedule(alphas, &frames);
                let moved: Vec<f32> = used.iter().copied().filter(|&a| a > 0.0 && a < 1.0).collect();
                if moved.len() == inner.len() {
                    frames = with_ends(self.generate(&prepared, &moved, size, &mut calls)?);
                }
            }
            if let Ok(mut all) = self.view_alphas.lock() {
                all.push((pair.camera.index, used));
            }
            let masks = frames.iter().map(mask_of).collect();
            out.push(MorphFrames { camera: pair.camera, frames, masks });
        }
        Ok(out)
    }
}

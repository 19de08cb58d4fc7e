//! DiffMorpher's interpolation between the two endpoint images' states, for one alpha:
//! spherical interpolation of the inverted latents (in f64, the cosine clamped to ±(1 − 1e-7)),
//! AdaIN towards the linear blend of the endpoints' per-channel statistics, and linear blends
//! of text embeddings and of every LoRA tensor (up and down factors separately, as the
//! reference does: the product of two blends is not the blend of the products).
//!
//! Latents are channel-major, `channels` planes of equal size (one image's [C, H, W]).

use super::scheduler::scale_add;

/// Mean of a plane and its sum of squared deviations from it.
fn mean_and_deviation(plane: &[f32]) -> (f64, f64) {
    let mean = plane.iter().map(|&v| v as f64).sum::<f64>() / plane.len() as f64;
    (mean, plane.iter().map(|&v| (v as f64 - mean).powi(2)).sum())
}

/// Mean and standard deviation of each channel plane: the std from the unbiased variance plus
/// 1e-5, as DiffMorpher's `calc_mean_std` computes it.
pub fn channel_mean_std(latent: &[f32], channels: usize) -> Vec<(f64, f64)> {
    let plane = latent.len() / channels.max(1);
    latent
        .chunks(plane.max(1))
        .take(channels)
        .map(|c| {
            let (mean, deviation) = mean_and_deviation(c);
            (mean, (deviation / (c.len() as f64 - 1.0).max(1.0) + 1e-5).sqrt())
        })
        .collect()
}

/// Spherical interpolation of two latents taken as single vectors: alpha 0 gives `p0`, 1 gives
/// `p1`, and the angle grows linearly in between (so two latents of equal norm keep it).
pub fn slerp(p0: &[f32], p1: &[f32], alpha: f64) -> Vec<f32> {
    let norm = |p: &[f32]| p.iter().map(|&v| (v as f64).powi(2)).sum::<f64>().sqrt();
    let dot = p0.iter().zip(p1).map(|(&a, &b)| a as f64 * b as f64).sum::<f64>() / (norm(p0) * norm(p1));
    let eps = 1e-7;
    // The clamp keeps sin(theta) away from zero for (anti)parallel latents.
    let theta = dot.clamp(-1.0 + eps, 1.0 - eps).acos();
    let (s0, s1) = (((1.0 - alpha) * theta).sin() / theta.sin(), (alpha * theta).sin() / theta.sin());
    p0.iter().zip(p1).map(|(&a, &b)| (s0 * a as f64 + s1 * b as f64) as f32).collect()
}

/// Slerp, then AdaIN: each channel of the result is normalised (instance norm: biased
/// variance + 1e-5) and given the blend (1 − alpha, alpha) of the endpoints' channel means and
/// standard deviations ([`channel_mean_std`]).
pub fn slerp_adain(p0: &[f32], p1: &[f32], channels: usize, alpha: f64) -> Vec<f32> {
    let (s0, s1) = (channel_mean_std(p0, channels), channel_mean_std(p1, channels));
    let mut out = slerp(p0, p1, alpha);
    let plane = out.len() / channels.max(1);
    for (c, chunk) in out.chunks_mut(plane.max(1)).take(channels).enumerate() {
        let (mean, deviation) = mean_and_deviation(chunk);
        let var = deviation / chunk.len() as f64;
        let target_mean = (1.0 - alpha) * s0[c].0 + alpha * s1[c].0;
        let target_std = (1.0 - alpha) * s0[c].1 + alpha * s1[c].1;
        let scale = target_std / (var + 1e-5).sqrt();
        for v in chunk.iter_mut() {
            *v = ((*v as f64 - mean) * scale + target_mean) as f32;
        }
    }
    out
}

/// (1 − alpha)·a + alpha·b, element by element (text embeddings, LoRA factors).
pub fn lerp(a: &[f32], b: &[f32], alpha: f64) -> Vec<f32> {
    scale_add(a, 1.0 - alpha, b, alpha)
}

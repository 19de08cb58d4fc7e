//! A per-frame polish of the fitted Gaussians before a frame's cloud is taken: the dynamic fit
//! carries every Gaussian through one warp, which is only as good as its nodes and network
//! allow, and where the warp misses the frame's surface the photometric loss makes up for it
//! with a shell of Gaussians around it (BENCHMARKS.md, "Stage 3"). Here the frame's Gaussians,
//! as the warp puts them, are fitted a few more steps to that frame's views alone, each
//! Gaussian free of the warp (centre, scale, opacity, colour; rotations kept), so the depth the
//! cloud reads is where this frame's views put the surface. The model itself, its tracks and
//! its renders are left as fitted: this moves only what the cloud is read from.

use super::loss::{LossWeights, image_loss};
use super::raster::{RasterSettings, Splat, backward, render};
use super::train::{Adam, FitTargets};
use glam::Vec3;

/// Learning rates of the polish: the centres' is the dynamic fit's start (4e-4; half of it was
/// measured worse at the same steps), decaying to a tenth over the polish so the Gaussians
/// settle rather than wander; the others are the fit's.
const LR_MEANS: f32 = 4e-4;
const LR_LOG_SCALES: f32 = 5e-3;
const LR_OPACITY_LOGITS: f32 = 0.05;
const LR_COLOURS: f32 = 5e-3;

/// `splats` (frame `frame`'s Gaussians) after `iterations` steps of Adam on the image loss of
/// that frame's views, taken in turn.
pub(crate) fn polish_frame(splats: &[Splat], targets: &FitTargets, frame: usize, iterations: usize) -> Vec<Splat> {
    let views = targets.cameras.len();
    if iterations == 0 || views == 0 || splats.is_empty() {
        return splats.to_vec();
    }
    let raster = RasterSettings::default();
    let weights = LossWeights::default();
    let n = splats.len();
    let mut means: Vec<f32> = splats.iter().flat_map(|s| s.mean.to_array()).collect();
    let mut log_scales: Vec<f32> = splats.iter().flat_map(|s| s.scale.max(Vec3::splat(1e-8)).ln().to_array()).collect();
    let mut logits: Vec<f32> = splats.iter().map(|s| logit(s.opacity)).collect();
    let mut colours: Vec<f32> = splats.iter().flat_map(|s| s.color.to_array()).collect();
    let (mut adam_means, mut adam_scales) = (Adam::new(3 * n), Adam::new(3 * n));
    let (mut adam_logits, mut adam_colours) = (Adam::new(n), Adam::new(3 * n));
    let mut current = splats.to_vec();
    for it in 0..iterations {
        let v = it % views;
        let cam = &targets.cameras[v];
        let out = render(cam, &current, &raster);
        let loss = image_loss(&out.color, &out.alpha, &targets.images[v][frame], &targets.masks[v][frame], &weights);
        if !loss.total.is_finite() {
            break;
        }
        let grads = backward(cam, &current, &raster, &out, &loss.d_color, &loss.d_alpha);
        let d_means: Vec<f32> = grads.iter().flat_map(|g| g.mean.to_array()).collect();
        // Through s = exp(l) and o = sigmoid(l).
        let d_log_scales: Vec<f32> =
            grads.iter().zip(&current).flat_map(|(g, s)| (g.scale * s.scale).to_array()).collect();
        let d_logits: Vec<f32> =
            grads.iter().zip(&current).map(|(g, s)| g.opacity * s.opacity * (1.0 - s.opacity)).collect();
        let d_colours: Vec<f32> = grads.iter().flat_map(|g| g.color.to_array()).collect();
        let step = it + 1;
        let decay = 0.1f32.powf(it as f32 / iterations as f32);
        adam_means.step(&mut means, &d_means, LR_MEANS * decay, step);
        adam_scales.step(&mut log_scales, &d_log_scales, LR_LOG_SCALES, step);
        adam_logits.step(&mut logits, &d_logits, LR_OPACITY_LOGITS, step);
        adam_colours.step(&mut colours, &d_colours, LR_COLOURS, step);
        for (i, s) in current.iter_mut().enumerate() {
            s.mean = Vec3::from_slice(&means[3 * i..3 * i + 3]);
            s.scale = Vec3::from_slice(&log_scales[3 * i..3 * i + 3]).exp();
            s.opacity = sigmoid(logits[i]);
            s.color = Vec3::from_slice(&colours[3 * i..3 * i + 3]).clamp(Vec3::ZERO, Vec3::ONE);
        }
    }
    current
}

fn logit(p: f32) -> f32 {
    let p = p.clamp(1e-6, 1.0 - 1e-6);
    (p / (1.0 - p)).ln()
}

fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + (-x).exp())
}

//! A per-frame polish of the fitted Gaussians before a frame's cloud is taken: the dynamic fit
//! carries every Gaussian through one warp, which is only as good as its nodes and network
//! allow, and where the warp misses the frame's surface the photometric loss makes up for it
//! with a shell of Gaussians around it (BENCHMARKS.md, "Stage 3"). Here the frame's Gaussians,
//! as the warp puts them, are fitted a few more steps to that frame's views alone, each
//! Gaussian free of the warp (centre, scale, opacity, colour; rotations kept), so the depth the
//! cloud reads is where this frame's views put the surface. Frames are polished in order, each
//! starting from what the previous one's polish changed ([`PolishOffsets`]). The model itself,
//! its tracks and its renders are left as fitted: this moves only what the cloud is read from.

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

/// What the polish of one frame changed, per Gaussian and in the polish's own parameters
/// (centre, log scale, opacity logit, colour): the next frame's polish starts from its warped
/// Gaussians plus these, since where the warp misses one frame it misses the next one alike.
#[derive(Clone, Debug, Default, PartialEq)]
pub(crate) struct PolishOffsets {
    values: Vec<f32>,
}

/// One Gaussian's polished parameters, 10 numbers: centre, log scale, opacity logit, colour.
fn parameters(s: &Splat) -> [f32; 10] {
    let l = s.scale.max(Vec3::splat(1e-8)).ln();
    [s.mean.x, s.mean.y, s.mean.z, l.x, l.y, l.z, logit(s.opacity), s.color.x, s.color.y, s.color.z]
}

/// `splats` (frame `frame`'s Gaussians, as the warp puts them) after `iterations` steps of Adam
/// on the image loss of that frame's views, taken in turn, started from `start` (the previous
/// frame's offsets, when they are for as many Gaussians); also what this polish changed.
pub(crate) fn polish_frame(
    splats: &[Splat],
    targets: &FitTargets,
    frame: usize,
    iterations: usize,
    start: Option<&PolishOffsets>,
) -> (Vec<Splat>, PolishOffsets) {
    let views = targets.cameras.len();
    if iterations == 0 || views == 0 || splats.is_empty() {
        return (splats.to_vec(), PolishOffsets::default());
    }
    let raster = RasterSettings::default();
    let weights = LossWeights::default();
    let n = splats.len();
    let warped: Vec<f32> = splats.iter().flat_map(parameters).collect();
    let mut begin = warped.clone();
    if let Some(offsets) = start.filter(|o| o.values.len() == begin.len()) {
        begin.iter_mut().zip(&offsets.values).for_each(|(p, o)| *p += o);
    }
    let column = |k: usize, width: usize| -> Vec<f32> {
        begin.chunks_exact(10).flat_map(|p| p[k..k + width].to_vec()).collect()
    };
    let mut means = column(0, 3);
    let mut log_scales = column(3, 3);
    let mut logits = column(6, 1);
    let mut colours = column(7, 3);
    let mut current: Vec<Splat> = splats
        .iter()
        .enumerate()
        .map(|(i, s)| Splat {
            mean: Vec3::from_slice(&means[3 * i..3 * i + 3]),
            scale: Vec3::from_slice(&log_scales[3 * i..3 * i + 3]).exp(),
            opacity: sigmoid(logits[i]),
            color: Vec3::from_slice(&colours[3 * i..3 * i + 3]).clamp(Vec3::ZERO, Vec3::ONE),
            ..*s
        })
        .collect();
    let (mut adam_means, mut adam_scales) = (Adam::new(3 * n), Adam::new(3 * n));
    let (mut adam_logits, mut adam_colours) = (Adam::new(n), Adam::new(3 * n));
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
    let polished: Vec<f32> = current.iter().flat_map(parameters).collect();
    let values = polished.iter().zip(&warped).map(|(p, w)| p - w).collect();
    (current, PolishOffsets { values })
}

fn logit(p: f32) -> f32 {
    let p = p.clamp(1e-6, 1.0 - 1e-6);
    (p / (1.0 - p)).ln()
}

fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + (-x).exp())
}

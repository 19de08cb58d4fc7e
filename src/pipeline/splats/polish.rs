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
use super::model::sigmoid;
use super::raster::{RasterSettings, Splat, backward, render};
use super::train::{Adam, FitTargets, flat3};
use bytemuck::cast_slice;
use glam::Vec3;

/// Learning rates of the polish: the centres' is the dynamic fit's start (4e-4; half of it was
/// measured worse at the same steps), decaying to a tenth over the polish so the Gaussians
/// settle rather than wander; the others are the fit's.
const LR_MEANS: f32 = 4e-4;
const LR_LOG_SCALES: f32 = 5e-3;
const LR_OPACITY_LOGITS: f32 = 0.05;
const LR_COLOURS: f32 = 5e-3;

/// The polish's parameters of every Gaussian: centre, log scale, opacity logit, colour (the
/// rotation is kept as the warp put it).
#[derive(Clone, Debug, Default, PartialEq)]
struct Parameters {
    means: Vec<Vec3>,
    log_scales: Vec<Vec3>,
    logits: Vec<f32>,
    colours: Vec<Vec3>,
}

impl Parameters {
    fn of(splats: &[Splat]) -> Parameters {
        Parameters {
            means: splats.iter().map(|s| s.mean).collect(),
            log_scales: splats.iter().map(|s| s.scale.max(Vec3::splat(1e-8)).ln()).collect(),
            logits: splats.iter().map(|s| logit(s.opacity)).collect(),
            colours: splats.iter().map(|s| s.color).collect(),
        }
    }
    /// Set `splats` (as many as these parameters) to them.
    fn write_into(&self, splats: &mut [Splat]) {
        for (i, s) in splats.iter_mut().enumerate() {
            s.mean = self.means[i];
            s.scale = self.log_scales[i].exp();
            s.opacity = sigmoid(self.logits[i]);
            s.color = self.colours[i].clamp(Vec3::ZERO, Vec3::ONE);
        }
    }
    /// These parameters plus `sign` times `other`'s, entry by entry.
    fn plus(&self, other: &Parameters, sign: f32) -> Parameters {
        let vec3 = |a: &[Vec3], b: &[Vec3]| a.iter().zip(b).map(|(x, y)| *x + sign * *y).collect();
        Parameters {
            means: vec3(&self.means, &other.means),
            log_scales: vec3(&self.log_scales, &other.log_scales),
            logits: self.logits.iter().zip(&other.logits).map(|(x, y)| x + sign * y).collect(),
            colours: vec3(&self.colours, &other.colours),
        }
    }
}

/// What the polish of one frame changed, per Gaussian and in the polish's own parameters: the
/// next frame's polish starts from its warped Gaussians plus these, since where the warp misses
/// one frame it misses the next one alike.
#[derive(Clone, Debug, Default, PartialEq)]
pub(crate) struct PolishOffsets(Parameters);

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
    let warped = Parameters::of(splats);
    let mut params = match start {
        Some(PolishOffsets(offsets)) if offsets.means.len() == n => warped.plus(offsets, 1.0),
        _ => warped.clone(),
    };
    let mut current = splats.to_vec();
    params.write_into(&mut current);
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
        let d_means: Vec<Vec3> = grads.iter().map(|g| g.mean).collect();
        // Through s = exp(l) and o = sigmoid(l).
        let d_log_scales: Vec<Vec3> = grads.iter().zip(&current).map(|(g, s)| g.scale * s.scale).collect();
        let d_logits: Vec<f32> =
            grads.iter().zip(&current).map(|(g, s)| g.opacity * s.opacity * (1.0 - s.opacity)).collect();
        let d_colours: Vec<Vec3> = grads.iter().map(|g| g.color).collect();
        let step = it + 1;
        let decay = 0.1f32.powf(it as f32 / iterations as f32);
        adam_means.step(flat3(&mut params.means), cast_slice(&d_means), LR_MEANS * decay, step);
        adam_scales.step(flat3(&mut params.log_scales), cast_slice(&d_log_scales), LR_LOG_SCALES, step);
        adam_logits.step(&mut params.logits, &d_logits, LR_OPACITY_LOGITS, step);
        adam_colours.step(flat3(&mut params.colours), cast_slice(&d_colours), LR_COLOURS, step);
        params.write_into(&mut current);
    }
    // Against the Gaussians as they stand (colours clamped), so the next start is this result.
    let offsets = Parameters::of(&current).plus(&warped, -1.0);
    (current, PolishOffsets(offsets))
}

fn logit(p: f32) -> f32 {
    let p = p.clamp(1e-6, 1.0 - 1e-6);
    (p / (1.0 - p)).ln()
}

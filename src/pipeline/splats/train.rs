//! Fitting the dynamic Gaussians to a morph: a static warm-up on frame 0 (the source's own
//! renders), then the dynamic fit over every view and frame, with Adam and pruning.

use super::error::SplatError;
use super::loss::{ImageLoss, LossWeights, Planes, image_loss, psnr};
use super::model::{DeformNet, ModelGrad, SH_C0, SplatModel};
use super::raster::{RasterCamera, RasterSettings, SplatGrad, backward_with_distortion, render};
use crate::geometry::sampling::farthest_point_sampling;
use crate::pipeline::flow::net::SeededRng;
use crate::pipeline::morph::{MorphResult, at_size};
use glam::Vec3;
use kiddo::{ImmutableKdTree, SquaredEuclidean};
use serde::{Deserialize, Serialize};
use std::num::NonZeroUsize;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

/// Everything the fit runs with.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct SplatSettings {
    /// Dynamic-phase iterations (one view of one frame each).
    pub iterations: usize,
    /// Static warm-up iterations on frame 0.
    pub warmup: usize,
    /// Cap on the Gaussian count (farthest point sampling of the source's vertices).
    pub gaussians: usize,
    pub nodes: usize,
    /// Square resolution the frames are fitted at.
    pub size: u32,
    pub hidden: usize,
    pub depth: usize,
    pub loss: LossWeights,
    /// Node ARAP weight at the start; it decays log-linearly to a tenth by the end.
    pub arap: f32,
    pub lr_means: f32,
    pub lr_scales: f32,
    pub lr_rotations: f32,
    pub lr_opacity: f32,
    pub lr_color: f32,
    pub lr_network: f32,
    pub lr_radius: f32,
    pub prune_every: usize,
    pub prune_opacity: f32,
    pub seed: u64,
    /// Send a model snapshot with the progress every this many iterations (0: never).
    pub snapshot_every: usize,
    /// Hold the warp at frame 0's time to the identity (frame 0 is the source's own render). A
    /// report written before this setting existed ran without it, hence false when missing.
    #[serde(default)]
    pub anchor_start: bool,
    /// Each Gaussian's colour may change linearly over t (see `SplatModel::f_dc_rate`). Off by
    /// default: measured on the known-answer pair it let colour explain what the geometry
    /// should, and the clouds came out further from the surface (BENCHMARKS.md).
    #[serde(default)]
    pub colour_over_time: bool,
    /// How much more often the dynamic phase draws the first and last frame than an in-between
    /// one (1: all alike, what reports written before this setting ran). The end frames are
    /// renders of the two shapes, so they agree across views; the in-betweens were morphed view
    /// by view and do not (see `morph::consistency`).
    #[serde(default = "unit_weight")]
    pub end_frame_weight: f32,
    /// Densification (3DGS style): every this many dynamic iterations, Gaussians whose mean
    /// screen-space gradient is large are cloned (small ones) or split in two (large ones).
    /// 0: never, the default (measured: no gain on the known-answer pair for a third more
    /// Gaussians, see BENCHMARKS.md; `srif splats --densify` turns it on at every 250).
    #[serde(default)]
    pub densify_every: usize,
    /// Densify until this share of the dynamic phase (3DGS: 15k of 30k iterations).
    pub densify_until: f32,
    /// Weight of the flattening term: the mean over Gaussians of the smallest of its three
    /// scales, in pixel footprints at the cameras' distance (as PGSR and 2DGS flatten theirs, so
    /// each Gaussian becomes a disc on the surface and its depth is the surface's). 0: off.
    #[serde(default)]
    pub flatten: f32,
    /// Weight of the depth-distortion term (2DGS's): per pixel, Σᵢ Σⱼ wᵢ wⱼ |zᵢ - zⱼ| over the
    /// contributors' compositing weights and camera depths, averaged over the pixels. It pulls
    /// the Gaussians a ray meets into one thin layer, so each view's depth is the surface's and
    /// not somewhere inside a shell. CPU rasteriser only. 0: off, left out of the record.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub depth_distortion: f32,
    /// Mean screen-space gradient (of the loss in NDC units, per time seen) above which a
    /// Gaussian is densified (3DGS: 0.0002 on its mean-normalised loss).
    pub densify_grad: f32,
    /// Cap on the Gaussians densification may add, as a multiple of the initial count.
    pub densify_max_ratio: f32,
    /// A curriculum over time: for this share of the dynamic phase the frames drawn open up
    /// one after the other, from the first two to all of them, so the warp learns the motion a
    /// step at a time instead of being asked for the last shape at once (0: off, every frame
    /// from the start; left out of the record when off, so folders fitted before it stay current).
    #[serde(default, skip_serializing_if = "is_zero")]
    pub time_curriculum: f32,
    /// Frequencies of t in the deformation network's input (sin and cos of 2^i π t, i below
    /// this). Left out of the record at the default 6, so folders fitted before it stay current.
    #[serde(default = "six", skip_serializing_if = "is_six")]
    pub time_frequencies: usize,
    /// t is scaled by this before its encoding (see `DeformNet::time_scale`); left out of the
    /// record at the default 1.
    #[serde(default = "unit_weight", skip_serializing_if = "is_one")]
    pub time_scale: f32,
    /// Each Gaussian's opacity may dip (or swell) over the in-betweens and not at the two ends
    /// (the bump of `SplatModel::opacity_time`): a thin part the in-betweens lack fades there
    /// without fading on the shapes themselves. Off by default: on cow -> bull it lifts the end
    /// frames by 3-4 dB, but on the known-answer pair it lets parts the warp is slow to move
    /// fade in the in-betweens, and their clouds lose coverage (BENCHMARKS.md, session 19).
    /// Left out of the record when off.
    #[serde(default, skip_serializing_if = "is_false")]
    pub opacity_bump: bool,
    /// Rounds of growing Gaussians where the last frame's masks stay uncovered (see
    /// [`super::grow`]), each adding at most [`GROW_SHARE`] of `gaussians`: the first at
    /// [`GROW_FROM`] of the dynamic phase, the others spread over the next fifth of it. The warp
    /// (node network and radii) is frozen from the first round on, so the grown Gaussians fill
    /// only what the warp could not reach, and the source's own Gaussians stay where the warp
    /// took them (what the flow's warp landmarks read). 0: off, left out of the record (so a
    /// folder fitted before keeps its key); default 2.
    #[serde(default, skip_serializing_if = "is_zero_count")]
    pub grow_rounds: usize,
    /// Once the warp is frozen (the first growing round), let each of the source's own
    /// Gaussians fade toward t = 1 (a rise of its opacity logit over t held at or below 0): a
    /// part the source has and the target lacks (a cow's udder) need not be packed into the
    /// target's body by the warp. Only after the freeze, so the warp, which the flow's warp
    /// landmarks read, was trained with every source Gaussian seen at the end. Needs growing
    /// (the freeze). Off by default; left out of the record when off.
    #[serde(default, skip_serializing_if = "is_false")]
    pub end_fade: bool,
}

fn is_false(b: &bool) -> bool {
    !*b
}

fn is_zero_count(n: &usize) -> bool {
    *n == 0
}

/// The most Gaussians one growing round adds, as a share of the initial count.
pub(crate) const GROW_SHARE: f32 = 0.05;

/// The least rise a grown Gaussian keeps (a rise above 0 is what marks a Gaussian grown).
const GROWN_RISE_FLOOR: f32 = 1e-3;

/// Where in the dynamic phase the first growing round runs (and the warp is frozen).
pub(crate) const GROW_FROM: f32 = 0.75;

fn is_zero(x: &f32) -> bool {
    *x == 0.0
}

fn is_one(x: &f32) -> bool {
    *x == 1.0
}

fn six() -> usize {
    6
}

fn is_six(n: &usize) -> bool {
    *n == 6
}

fn unit_weight() -> f32 {
    1.0
}

impl Default for SplatSettings {
    fn default() -> Self {
        SplatSettings {
            iterations: 3000,
            warmup: 400,
            gaussians: 10_000,
            nodes: 256,
            size: 128,
            hidden: 64,
            depth: 3,
            loss: LossWeights::default(),
            arap: 1.0,
            lr_means: 4e-4,
            lr_scales: 5e-3,
            lr_rotations: 1e-3,
            lr_opacity: 0.05,
            lr_color: 5e-3,
            lr_network: 1e-3,
            lr_radius: 1e-3,
            prune_every: 500,
            prune_opacity: 0.005,
            seed: 0,
            snapshot_every: 100,
            anchor_start: true,
            colour_over_time: false,
            end_frame_weight: 1.0,
            densify_every: 0,
            densify_until: 0.5,
            densify_grad: 2e-4,
            densify_max_ratio: 1.5,
            flatten: 0.0,
            depth_distortion: 0.0,
            time_curriculum: 0.0,
            time_frequencies: 6,
            time_scale: 1.0,
            opacity_bump: false,
            grow_rounds: 2,
            end_fade: false,
        }
    }
}

impl SplatSettings {
    /// Whether the model carries an opacity over time (`SplatModel::opacity_time`).
    pub(crate) fn needs_opacity_time(&self) -> bool {
        self.opacity_bump || self.grow_rounds > 0
    }

    /// Check before a long run starts.
    pub fn validate(&self) -> Result<(), SplatError> {
        let bad = |m: String| Err(SplatError::Invalid(m));
        // The described settings (counts, sizes, the flattening and end-frame weights), then the rest.
        crate::pipeline::settings::check_ranges(self).map_err(SplatError::Invalid)?;
        let lrs = [
            self.lr_means,
            self.lr_scales,
            self.lr_rotations,
            self.lr_opacity,
            self.lr_color,
            self.lr_network,
            self.lr_radius,
            self.arap,
            self.loss.ssim,
            self.loss.mask,
        ];
        if lrs.iter().any(|v| !v.is_finite() || *v < 0.0) || self.loss.ssim > 1.0 {
            return bad("learning rates and weights must be finite and non-negative (SSIM weight at most 1)".into());
        }
        let threshold_ok = self.densify_grad.is_finite() && self.densify_grad >= 0.0;
        if !threshold_ok
            || !(0.0..=1.0).contains(&self.densify_until)
            || !(1.0..=16.0).contains(&self.densify_max_ratio)
        {
            return bad(
                "densification: gradient threshold finite and non-negative, until in 0..1, max ratio 1..16".into()
            );
        }
        // The model file refuses more than 16 frequencies.
        if self.time_frequencies > 16 || !(self.time_scale.is_finite() && self.time_scale > 0.0) {
            return bad(format!(
                "time encoding: {} frequencies (0 to 16) scaled by {} (finite, above 0)",
                self.time_frequencies, self.time_scale
            ));
        }
        Ok(())
    }
}

impl crate::pipeline::settings::Describe for SplatSettings {
    const SETTINGS: &'static [crate::pipeline::settings::Setting<Self>] = {
        use crate::pipeline::settings::{Setting, SettingInfo, setting};
        &[
            setting!(
                SettingInfo::count("iterations", "Iterations of the dynamic fit (after the warm-up)", 0.0, 1e7),
                iterations as usize
            ),
            setting!(
                SettingInfo::count("Gaussians", "Gaussians, started on the source's surface", 1.0, 2e6),
                gaussians as usize
            ),
            setting!(SettingInfo::count("nodes", "Control nodes of the deformation", 3.0, 20_000.0), nodes as usize),
            setting!(
                SettingInfo::count("size", "Side of the images the splats are fitted at", 8.0, 2048.0),
                size as u32
            ),
            setting!(
                SettingInfo::count("warm-up", "Static iterations on the source's frame first", 0.0, 1e7).advanced(),
                warmup as usize
            ),
            setting!(
                SettingInfo::count("network width", "Hidden width of the deformation network", 1.0, 1024.0).advanced(),
                hidden as usize
            ),
            setting!(
                SettingInfo::count("network depth", "Hidden layers of the deformation network", 1.0, 8.0).advanced(),
                depth as usize
            ),
            setting!(
                SettingInfo::real("node ARAP", "Weight of the nodes' as-rigid-as-possible term", 0.0, 1e6).advanced(),
                arap as f32
            ),
            setting!(
                SettingInfo::real("flattening", "Weight that flattens the Gaussians onto the surface", 0.0, 100.0)
                    .advanced(),
                flatten as f32
            ),
            setting!(
                SettingInfo::real(
                    "depth distortion",
                    "Weight that gathers the Gaussians along each ray into one thin layer (0: off)",
                    0.0,
                    1e4
                )
                .advanced(),
                depth_distortion as f32
            ),
            setting!(
                SettingInfo::count(
                    "growing rounds",
                    "Rounds of Gaussians grown where the last frame's masks stay uncovered (0: none)",
                    0.0,
                    16.0
                )
                .advanced(),
                grow_rounds as usize
            ),
            setting!(
                SettingInfo::real(
                    "end-frame weight",
                    "Weight of the two end frames (the shapes themselves)",
                    0.0,
                    100.0
                )
                .advanced(),
                end_frame_weight as f32
            ),
            setting!(
                SettingInfo::real(
                    "time curriculum",
                    "Share of the fit over which the later frames open up one by one (0: all at once)",
                    0.0,
                    1.0
                )
                .advanced(),
                time_curriculum as f32
            ),
            setting!(
                SettingInfo::count("seed", "Initial Gaussians and sampling", 0.0, u32::MAX as f64).advanced(),
                seed as u64
            ),
        ]
    };
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SplatPhase {
    Warmup,
    Dynamic,
    Extract,
}

/// Streamed while fitting.
#[derive(Clone, Debug)]
pub struct SplatProgress {
    pub phase: SplatPhase,
    /// Iterations done in all phases, of `total`.
    pub iteration: usize,
    pub total: usize,
    /// Mean loss over the last few iterations.
    pub loss: f32,
    pub psnr: f32,
    pub gaussians: usize,
    pub seconds: f32,
}

/// One logged point of the loss curve.
#[derive(Clone, Copy, Debug, Serialize, Deserialize, PartialEq)]
pub struct SplatLogEntry {
    pub iteration: usize,
    pub loss: f32,
    pub l1: f32,
    pub ssim: f32,
    pub mask: f32,
    pub psnr: f32,
    pub arap: f32,
}

/// A finished fit.
pub struct SplatFit {
    pub model: SplatModel,
    pub history: Vec<SplatLogEntry>,
    /// psnr[view][frame] of the final model.
    pub psnr: Vec<Vec<f32>>,
    /// mask_iou[view][frame] of the final model (rendered alpha > 0.5 against the mask).
    pub mask_iou: Vec<Vec<f32>>,
    pub seconds: f32,
    pub seconds_per_iteration: f32,
    pub pruned: usize,
    /// Gaussians densification cloned, and split in two.
    pub cloned: usize,
    pub split: usize,
    /// Gaussians grown for the last frame's uncovered parts (see [`super::grow`]).
    pub grown: usize,
    /// When some were grown: per view, the last frame's mask IoU of the source's own Gaussians
    /// alone (what the warp carried there; the grown ones explain the rest).
    pub source_last_iou: Vec<f32>,
    /// What fitted it ([`FitDevice::describe`]): "cpu" or the adapter, the CPU also where
    /// `auto`'s device failed part-way and the fit ran again there.
    pub device: String,
}

/// The frames a fit is scored against, at the fit's size.
pub struct FitTargets {
    pub cameras: Vec<RasterCamera>,
    /// [view][frame]
    pub images: Vec<Vec<Planes>>,
    pub masks: Vec<Vec<Vec<f32>>>,
    pub times: Vec<f32>,
}

impl FitTargets {
    pub fn new(morph: &MorphResult, size: u32) -> FitTargets {
        let mut images = Vec::new();
        let mut masks = Vec::new();
        let mut cameras = Vec::new();
        for view in &morph.views {
            cameras.push(RasterCamera::from_view(&view.camera, size, size));
            images.push(view.frames.iter().map(|f| Planes::from_rgba8(&at_size(f, size))).collect());
            masks.push(
                view.masks.iter().map(|m| at_size(m, size).pixels().map(|p| p.0[0] as f32 / 255.0).collect()).collect(),
            );
        }
        FitTargets { cameras, images, masks, times: morph.alphas.clone() }
    }
    pub fn frames(&self) -> usize {
        self.times.len()
    }
}

/// Adam state for one parameter buffer.
pub(crate) struct Adam {
    m: Vec<f32>,
    v: Vec<f32>,
}

impl Adam {
    pub(crate) fn new(n: usize) -> Adam {
        Adam { m: vec![0.0; n], v: vec![0.0; n] }
    }
    pub(crate) fn step(&mut self, params: &mut [f32], grads: &[f32], lr: f32, step: usize) {
        let (b1, b2, eps) = (0.9f32, 0.999f32, 1e-15f32);
        let c1 = 1.0 - b1.powi(step as i32);
        let c2 = 1.0 - b2.powi(step as i32);
        debug_assert!(
            self.m.len() == params.len() && grads.len() == params.len(),
            "Adam state out of step with its parameters"
        );
        for i in 0..params.len() {
            let g = grads[i];
            if !g.is_finite() {
                continue;
            }
            self.m[i] = b1 * self.m[i] + (1.0 - b1) * g;
            self.v[i] = b2 * self.v[i] + (1.0 - b2) * g * g;
            params[i] -= lr * (self.m[i] / c1) / ((self.v[i] / c2).sqrt() + eps);
        }
    }
    fn retain(&mut self, stride: usize, keep: &[bool]) {
        let from: Vec<Option<usize>> = keep.iter().enumerate().filter(|(_, k)| **k).map(|(i, _)| Some(i)).collect();
        self.gather(stride, &from);
    }
    /// Rebuild the state for a new set of Gaussians: entry j takes old entry `from[j]`'s
    /// moments, or starts at zero (a Gaussian densification made).
    fn gather(&mut self, stride: usize, from: &[Option<usize>]) {
        for buf in [&mut self.m, &mut self.v] {
            let mut out = Vec::with_capacity(from.len() * stride);
            for f in from {
                match f {
                    Some(i) => out.extend_from_slice(&buf[i * stride..(i + 1) * stride]),
                    None => out.extend(std::iter::repeat_n(0.0, stride)),
                }
            }
            *buf = out;
        }
    }
}

pub(crate) fn flat3(v: &mut [Vec3]) -> &mut [f32] {
    bytemuck::cast_slice_mut(v)
}

/// k nearest of `queries` among `points` (indices), the point itself excluded when `skip_self`.
fn knn(points: &[Vec3], queries: &[Vec3], k: usize, skip_self: bool) -> Vec<Vec<u32>> {
    let raw: Vec<[f32; 3]> = points.iter().map(|p| p.to_array()).collect();
    let Ok(tree) = ImmutableKdTree::<f32, 3>::new_from_slice(&raw) else { return vec![Vec::new(); queries.len()] };
    let want = NonZeroUsize::new((k + usize::from(skip_self)).min(points.len())).unwrap_or(NonZeroUsize::MIN);
    queries
        .iter()
        .enumerate()
        .map(|(qi, q)| {
            tree.query(&q.to_array())
                .nearest_n::<SquaredEuclidean<f32>>(want)
                .execute()
                .into_iter()
                .map(|r| r.item)
                .filter(|&i| !skip_self || i as usize != qi)
                .take(k)
                .collect()
        })
        .collect()
}

/// Where the Gaussians start: the source's vertices, and when there are fewer than `cap` of them,
/// also points spread over its triangles by area (deterministic), so a coarse mesh still gets
/// enough Gaussians to cover its renders.
pub fn initial_points(positions: &[Vec3], faces: &[[u32; 3]], cap: usize, seed: u64) -> Vec<Vec3> {
    let mut points: Vec<Vec3> = positions.iter().copied().filter(|p| p.is_finite()).collect();
    if points.len() >= cap || faces.is_empty() {
        return points;
    }
    let tri = |f: &[u32; 3]| -> Option<[Vec3; 3]> {
        let g = |i: u32| positions.get(i as usize).copied().filter(|p| p.is_finite());
        Some([g(f[0])?, g(f[1])?, g(f[2])?])
    };
    let mut cumulative = Vec::with_capacity(faces.len());
    let mut total = 0.0f64;
    for f in faces {
        let area = tri(f).map_or(0.0, |[a, b, c]| 0.5 * (b - a).cross(c - a).length() as f64);
        total += area;
        cumulative.push(total);
    }
    if total <= 0.0 {
        return points;
    }
    let mut rng = SeededRng::new(seed ^ 0xA5EA);
    // Twice the missing count, so farthest point sampling can then spread them evenly.
    let extra = 2 * (cap - points.len());
    for _ in 0..extra {
        let r = rng.next_f32() as f64 * total;
        let k = cumulative.partition_point(|&c| c < r).min(faces.len() - 1);
        let Some([a, b, c]) = tri(&faces[k]) else { continue };
        let (mut u, mut v) = (rng.next_f32(), rng.next_f32());
        if u + v > 1.0 {
            (u, v) = (1.0 - u, 1.0 - v);
        }
        points.push(a + u * (b - a) + v * (c - a));
    }
    points
}

/// The initial model: Gaussians at (a farthest-point sample of) `source` points (see
/// [`initial_points`]), sized by their neighbours' distance and coloured by what frame 0 shows
/// there; nodes by farthest point sampling of the Gaussians.
pub fn init_model(source: &[Vec3], targets: &FitTargets, settings: &SplatSettings) -> Result<SplatModel, SplatError> {
    let finite: Vec<Vec3> = source.iter().copied().filter(|p| p.is_finite()).collect();
    if finite.len() < 4 {
        return Err(SplatError::Invalid(format!(
            "the source has {} usable vertices; splats need at least 4",
            finite.len()
        )));
    }
    let chosen = farthest_point_sampling(&finite, settings.gaussians, 0);
    let means: Vec<Vec3> = chosen.iter().map(|&i| finite[i]).collect();
    let n = means.len();
    let nn = knn(&means, &means, 3, true);
    let log_scales = nn
        .iter()
        .zip(&means)
        .map(|(nb, p)| {
            let d2 = nb.iter().map(|&j| p.distance_squared(means[j as usize])).sum::<f32>() / nb.len().max(1) as f32;
            Vec3::splat(d2.sqrt().clamp(1e-4, 0.2).ln())
        })
        .collect();
    // Colour seen at frame 0 where each Gaussian projects inside the mask.
    let f_dc = means
        .iter()
        .map(|&p| {
            let (mut sum, mut count) = (Vec3::ZERO, 0.0f32);
            for (v, cam) in targets.cameras.iter().enumerate() {
                let Some((u, w)) = cam.project(p) else { continue };
                if u < 0.0 || w < 0.0 || u >= cam.width as f32 || w >= cam.height as f32 {
                    continue;
                }
                let idx = w as usize * cam.width as usize + u as usize;
                if targets.masks[v][0][idx] > 0.5 {
                    let img = &targets.images[v][0];
                    sum += Vec3::new(img.channels[0][idx], img.channels[1][idx], img.channels[2][idx]);
                    count += 1.0;
                }
            }
            let c = if count > 0.0 { sum / count } else { Vec3::splat(0.5) };
            (c - Vec3::splat(0.5)) / SH_C0
        })
        .collect();
    let node_idx = farthest_point_sampling(&means, settings.nodes.min(n), 0);
    let nodes: Vec<Vec3> = node_idx.iter().map(|&i| means[i]).collect();
    let range = crate::geometry::Aabb::from_points(&means).map_or(1.0, |b| b.size().length());
    let binding = knn(&nodes, &means, 3, false)
        .into_iter()
        .map(|nb| {
            let mut b = [0u32; 3];
            for k in 0..3 {
                b[k] = *nb.get(k).or(nb.first()).unwrap_or(&0);
            }
            b
        })
        .collect();
    let node_neighbours = knn(&nodes, &nodes, 6, true);
    let initial_opacity = 0.3f32;
    Ok(SplatModel {
        log_scales,
        rotations: vec![[1.0, 0.0, 0.0, 0.0]; n],
        opacity_logits: vec![(initial_opacity / (1.0 - initial_opacity)).ln(); n],
        f_dc_rate: settings.colour_over_time.then(|| vec![Vec3::ZERO; n]),
        opacity_time: settings.needs_opacity_time().then(|| vec![[0.0; 2]; n]),
        f_dc,
        node_log_radius: vec![(0.1 * range).max(1e-3).ln(); nodes.len()],
        nodes,
        binding,
        node_neighbours,
        net: DeformNet::with_time_encoding(
            settings.hidden,
            settings.depth,
            settings.seed,
            settings.time_frequencies,
            settings.time_scale,
        )
        .anchored_at(if settings.anchor_start { targets.times.first().copied() } else { None }),
        means,
    })
}

struct Optimiser {
    means: Adam,
    scales: Adam,
    rotations: Adam,
    opacity: Adam,
    color: Adam,
    color_rate: Adam,
    opacity_time: Adam,
    radius: Adam,
    net: Vec<(Adam, Adam)>,
    step: usize,
}

impl Optimiser {
    fn new(model: &SplatModel) -> Optimiser {
        let n = model.len();
        Optimiser {
            means: Adam::new(3 * n),
            scales: Adam::new(3 * n),
            rotations: Adam::new(4 * n),
            opacity: Adam::new(n),
            color: Adam::new(3 * n),
            color_rate: Adam::new(if model.f_dc_rate.is_some() { 3 * n } else { 0 }),
            opacity_time: Adam::new(if model.opacity_time.is_some() { 2 * n } else { 0 }),
            radius: Adam::new(model.nodes.len()),
            net: model.net.layers.iter().map(|l| (Adam::new(l.weight.len()), Adam::new(l.bias.len()))).collect(),
            step: 0,
        }
    }
    /// One Adam step; `dynamic`: the time-dependent parameters too, and `warp` the warp's.
    fn apply(
        &mut self,
        model: &mut SplatModel,
        g: &mut ModelGrad,
        s: &SplatSettings,
        lr_means: f32,
        dynamic: bool,
        warp: bool,
    ) {
        self.step += 1;
        let t = self.step;
        self.means.step(flat3(&mut model.means), flat3(&mut g.means), lr_means, t);
        self.scales.step(flat3(&mut model.log_scales), flat3(&mut g.log_scales), s.lr_scales, t);
        self.rotations.step(
            bytemuck::cast_slice_mut(&mut model.rotations),
            bytemuck::cast_slice(&g.rotations),
            s.lr_rotations,
            t,
        );
        self.opacity.step(&mut model.opacity_logits, &g.opacity_logits, s.lr_opacity, t);
        self.color.step(flat3(&mut model.f_dc), flat3(&mut g.f_dc), s.lr_color, t);
        if dynamic {
            if let Some(rate) = model.f_dc_rate.as_mut().filter(|_| !g.f_dc_rate.is_empty()) {
                self.color_rate.step(flat3(rate), flat3(&mut g.f_dc_rate), s.lr_color, t);
            }
            if !s.opacity_bump {
                // The bump is a setting of its own: growing alone trains the rise only.
                g.opacity_time.iter_mut().for_each(|d| d[1] = 0.0);
            }
            if let Some(time) = model.opacity_time.as_mut().filter(|_| !g.opacity_time.is_empty()) {
                // A source Gaussian's rise trains only with `end_fade` and the warp frozen, and
                // only downward; a grown one's stays above 0 (which is what marks it grown).
                let grown: Vec<bool> = time.iter().map(|r| r[0] > 0.0).collect();
                let fade = s.end_fade && !warp;
                for (d, &is_grown) in g.opacity_time.iter_mut().zip(&grown) {
                    if !is_grown && !fade {
                        d[0] = 0.0;
                    }
                }
                self.opacity_time.step(
                    bytemuck::cast_slice_mut(time),
                    bytemuck::cast_slice(&g.opacity_time),
                    s.lr_opacity,
                    t,
                );
                for (r, &is_grown) in time.iter_mut().zip(&grown) {
                    r[0] = if is_grown { r[0].max(GROWN_RISE_FLOOR) } else { r[0].min(0.0) };
                }
            }
        }
        if dynamic && warp {
            self.radius.step(&mut model.node_log_radius, &g.node_log_radius, s.lr_radius, t);
            for ((layer, (aw, ab)), (dw, db)) in model.net.layers.iter_mut().zip(&mut self.net).zip(&g.net) {
                aw.step(&mut layer.weight, dw, s.lr_network, t);
                ab.step(&mut layer.bias, db, s.lr_network, t);
            }
        }
        for l in &mut model.log_scales {
            *l = l.clamp(Vec3::splat(-12.0), Vec3::splat(0.0));
        }
    }
    /// Drop near-transparent Gaussians (keeping at least one). Returns how many went.
    fn prune(&mut self, model: &mut SplatModel, threshold: f32) -> usize {
        let logit = (threshold / (1.0 - threshold)).ln();
        let keep: Vec<bool> = (0..model.len()).map(|i| model.peak_opacity_logit(i) >= logit).collect();
        let kept = keep.iter().filter(|k| **k).count();
        if kept == 0 || kept == keep.len() {
            return 0;
        }
        self.remove(model, &keep);
        keep.len() - kept
    }

    /// 3DGS's densification on the canonical Gaussians: each chosen Gaussian whose largest axis
    /// is at most `split_above` is cloned in place (an under-covered region gets more
    /// Gaussians); a larger one is replaced by two drawn from itself, each 1/1.6 its size (a
    /// Gaussian stretched over detail it cannot follow). New Gaussians keep their parent's node
    /// binding and start with fresh optimiser moments. Returns (cloned, split).
    fn densify(
        &mut self,
        model: &mut SplatModel,
        chosen: &[usize],
        split_above: f32,
        rng: &mut SeededRng,
    ) -> (usize, usize) {
        let n = model.len();
        let mut is_split = vec![false; n];
        let mut from: Vec<Option<usize>> = (0..n).map(Some).collect();
        let (mut cloned, mut split) = (0, 0);
        for &i in chosen {
            let scale = model.log_scales[i].map(f32::exp);
            if scale.max_element() <= split_above {
                push_copy(model, i, model.means[i], model.log_scales[i]);
                from.push(None);
                cloned += 1;
            } else {
                let rotation = super::raster::quat_to_mat(super::raster::normalize_quat(model.rotations[i]));
                let smaller = model.log_scales[i] - Vec3::splat(1.6f32.ln());
                for _ in 0..2 {
                    let offset = rotation * (scale * Vec3::new(rng.normal(), rng.normal(), rng.normal()));
                    push_copy(model, i, model.means[i] + offset, smaller);
                    from.push(None);
                }
                is_split[i] = true;
                split += 1;
            }
        }
        // The new Gaussians' moments, then the split parents dropped from every buffer.
        self.gather_gaussians(model, n, &from);
        if split > 0 {
            let keep: Vec<bool> = (0..model.len()).map(|j| j >= n || !is_split[j]).collect();
            self.remove(model, &keep);
        }
        (cloned, split)
    }

    /// Add the grown Gaussians (fresh moments), unseen at t = 0 and rising toward the end.
    fn append_grown(&mut self, model: &mut SplatModel, grown: &super::grow::Grown) -> usize {
        let n = model.len();
        let added = model.push_grown(grown);
        if added == 0 {
            return 0;
        }
        let from: Vec<Option<usize>> = (0..n).map(Some).chain(std::iter::repeat_n(None, added)).collect();
        self.gather_gaussians(model, n, &from);
        added
    }

    /// Rebuild every per-Gaussian moment buffer for the model's new Gaussians (entry j from old
    /// entry `from[j]` of `before` Gaussians, or fresh), a buffer the model gained just now too.
    fn gather_gaussians(&mut self, model: &SplatModel, before: usize, from: &[Option<usize>]) {
        self.means.gather(3, from);
        self.scales.gather(3, from);
        self.rotations.gather(4, from);
        self.opacity.gather(1, from);
        self.color.gather(3, from);
        if model.f_dc_rate.is_some() {
            self.color_rate.gather(3, from);
        }
        if model.opacity_time.is_some() {
            if self.opacity_time.m.len() != 2 * before {
                self.opacity_time = Adam::new(2 * before);
            }
            self.opacity_time.gather(2, from);
        }
    }

    /// Drop the Gaussians whose `keep` is false from the model and every optimiser buffer.
    fn remove(&mut self, model: &mut SplatModel, keep: &[bool]) {
        fn filter<T: Copy>(v: &mut Vec<T>, keep: &[bool]) {
            let mut i = 0;
            v.retain(|_| {
                i += 1;
                keep[i - 1]
            });
        }
        filter(&mut model.means, keep);
        filter(&mut model.log_scales, keep);
        filter(&mut model.rotations, keep);
        filter(&mut model.opacity_logits, keep);
        filter(&mut model.f_dc, keep);
        if let Some(rate) = model.f_dc_rate.as_mut() {
            filter(rate, keep);
            self.color_rate.retain(3, keep);
        }
        if let Some(time) = model.opacity_time.as_mut() {
            filter(time, keep);
            self.opacity_time.retain(2, keep);
        }
        filter(&mut model.binding, keep);
        self.means.retain(3, keep);
        self.scales.retain(3, keep);
        self.rotations.retain(4, keep);
        self.opacity.retain(1, keep);
        self.color.retain(3, keep);
    }
}

/// Append a copy of Gaussian `i` at `mean` with `log_scale` (its node binding kept).
fn push_copy(model: &mut SplatModel, i: usize, mean: Vec3, log_scale: Vec3) {
    model.means.push(mean);
    model.log_scales.push(log_scale);
    model.rotations.push(model.rotations[i]);
    model.opacity_logits.push(model.opacity_logits[i]);
    model.f_dc.push(model.f_dc[i]);
    if let Some(rate) = model.f_dc_rate.as_mut() {
        let r = rate[i];
        rate.push(r);
    }
    if let Some(time) = model.opacity_time.as_mut() {
        let r = time[i];
        time.push(r);
    }
    model.binding.push(model.binding[i]);
}

/// Screen-space gradients gathered between densification steps (3DGS's
/// `xyz_gradient_accum` / `denom`).
struct GradientStats {
    sum: Vec<f32>,
    seen: Vec<u32>,
}

impl GradientStats {
    fn new(n: usize) -> GradientStats {
        GradientStats { sum: vec![0.0; n], seen: vec![0; n] }
    }
    /// One render's |dLoss/d(projected centre)| of every Gaussian in view, in NDC units (NDC
    /// spans 2 over the frame, so d/d(ndc) = d/d(pixel) · side / 2).
    fn add(&mut self, cam: &RasterCamera, grads: &[SplatGrad], visible: &[bool]) {
        let (hx, hy) = (0.5 * cam.width as f32, 0.5 * cam.height as f32);
        for (i, (g, sum)) in grads.iter().zip(self.sum.iter_mut()).enumerate() {
            if visible.get(i).copied().unwrap_or(false) {
                *sum += (g.screen[0] * hx).hypot(g.screen[1] * hy);
                self.seen[i] += 1;
            }
        }
    }
    /// The Gaussians whose mean gradient exceeds `threshold`, largest first, at most `budget`.
    fn chosen(&self, threshold: f32, budget: usize) -> Vec<usize> {
        let mut over: Vec<(usize, f32)> = self
            .sum
            .iter()
            .zip(&self.seen)
            .enumerate()
            .filter(|(_, (_, n))| **n > 0)
            .map(|(i, (s, n))| (i, s / *n as f32))
            .filter(|(_, m)| *m > threshold)
            .collect();
        over.sort_by(|a, b| b.1.total_cmp(&a.1));
        over.truncate(budget);
        over.into_iter().map(|(i, _)| i).collect()
    }
}

/// One render + loss + backward of view `v`, frame `f` (`dynamic`: deformed at the frame's t).
#[cfg(test)]
pub(crate) fn loss_and_grad(
    model: &SplatModel,
    targets: &FitTargets,
    v: usize,
    f: usize,
    dynamic: bool,
    weights: &LossWeights,
    arap: f32,
    raster: &RasterSettings,
) -> (ImageLoss, f32, ModelGrad) {
    let (splats, cache) = model.splats(dynamic.then(|| targets.times[f]));
    let cam = &targets.cameras[v];
    let out = render(cam, &splats, raster);
    let loss = image_loss(&out.color, &out.alpha, &targets.images[v][f], &targets.masks[v][f], weights);
    let p = psnr(&out.color, &targets.images[v][f]);
    let grads = super::raster::backward(cam, &splats, raster, &out, &loss.d_color, &loss.d_alpha);
    let g = model.backward(&cache, &grads, if dynamic { arap } else { 0.0 });
    (loss, p, g)
}

/// Where a fit rasterises: the CPU rasteriser (the reference), or the compute shaders of
/// [`super::gpu`] on a wgpu device (the same forward and backward, within float rounding).
pub type FitDevice = crate::pipeline::device::Compute<super::gpu::GpuRasteriser>;

impl FitDevice {
    /// The device's pipelines built on `ctx`.
    pub fn gpu(ctx: &crate::render::GpuContext) -> Result<FitDevice, SplatError> {
        let raster = super::gpu::GpuRasteriser::new(ctx).map_err(|e| SplatError::Device(e.to_string()))?;
        Ok(FitDevice::on(ctx, raster))
    }
}

pub use crate::pipeline::device::DeviceChoice;

impl DeviceChoice {
    /// The device to fit on; `gpu` is asked for only when the choice needs one.
    pub fn resolve(
        self,
        gpu: impl FnOnce() -> Result<crate::render::GpuContext, crate::render::RenderError>,
    ) -> Result<FitDevice, SplatError> {
        match self {
            DeviceChoice::Cpu => Ok(FitDevice::Cpu),
            DeviceChoice::Gpu => FitDevice::gpu(&gpu().map_err(|e| SplatError::Device(e.to_string()))?),
            DeviceChoice::Auto => {
                Ok(FitDevice::auto("splats", gpu(), crate::pipeline::device::is_real_gpu, FitDevice::gpu))
            }
        }
    }
}

/// One fit step's image loss, PSNR, model gradient, per-splat gradients and visibility.
type Step = (ImageLoss, f32, ModelGrad, Vec<SplatGrad>, Vec<bool>);

/// [`loss_and_grad`] on `device`, also handing back the rasteriser's per-splat gradients and
/// which Gaussians were in view (what densification reads).
#[allow(clippy::too_many_arguments)]
fn loss_step(
    model: &SplatModel,
    targets: &FitTargets,
    v: usize,
    f: usize,
    dynamic: bool,
    weights: &LossWeights,
    arap: f32,
    distortion: f32,
    raster: &RasterSettings,
    device: &FitDevice,
) -> Result<Step, SplatError> {
    let (splats, cache) = model.splats(dynamic.then(|| targets.times[f]));
    let cam = &targets.cameras[v];
    let (loss, p, grads, visible) = match device {
        FitDevice::Cpu => {
            let out = render(cam, &splats, raster);
            let loss = image_loss(&out.color, &out.alpha, &targets.images[v][f], &targets.masks[v][f], weights);
            let p = psnr(&out.color, &targets.images[v][f]);
            // The distortion as a mean over the pixels, as the image loss is.
            let per_pixel = distortion / out.color.len().max(1) as f32;
            let grads = backward_with_distortion(cam, &splats, raster, &out, &loss.d_color, &loss.d_alpha, per_pixel);
            let visible = (0..splats.len()).map(|i| out.is_visible(i)).collect();
            (loss, p, grads, visible)
        }
        FitDevice::Gpu { device, .. } => {
            let (ctx, gpu) = (&device.0, &device.1);
            let device_error = |e: crate::render::RenderError| SplatError::Device(e.to_string());
            let out = gpu.render(ctx, cam, &splats, raster).map_err(device_error)?;
            let loss = image_loss(&out.color, &out.alpha, &targets.images[v][f], &targets.masks[v][f], weights);
            let p = psnr(&out.color, &targets.images[v][f]);
            let grads =
                gpu.backward(ctx, cam, &splats, raster, &out, &loss.d_color, &loss.d_alpha).map_err(device_error)?;
            let visible = out.visible(splats.len());
            (loss, p, grads, visible)
        }
    };
    let g = model.backward(&cache, &grads, if dynamic { arap } else { 0.0 });
    Ok((loss, p, g, grads, visible))
}

/// The flattening term's gradient, `weight` per unit of the mean smallest scale: on each
/// Gaussian's smallest log-scale, weight / N * that scale (d exp(l) / dl = exp(l)).
fn add_flattening(model: &SplatModel, g: &mut ModelGrad, weight: f32) {
    let n = model.log_scales.len();
    if g.log_scales.len() != n || n == 0 {
        return;
    }
    for (l, d) in model.log_scales.iter().zip(g.log_scales.iter_mut()) {
        let axis = if l.x <= l.y && l.x <= l.z {
            0
        } else if l.y <= l.z {
            1
        } else {
            2
        };
        d[axis] += weight / n as f32 * l[axis].exp();
    }
}

/// A frame index with the first and last `end_weight` times as likely as each in-between.
fn draw_frame(rng: &mut SeededRng, frames: usize, end_weight: f32) -> usize {
    if frames <= 2 || end_weight == 1.0 {
        return ((rng.next_f32() * frames as f32) as usize).min(frames - 1);
    }
    let total = 2.0 * end_weight + (frames - 2) as f32;
    let r = rng.next_f32() * total;
    if r < end_weight {
        0
    } else if r < 2.0 * end_weight {
        frames - 1
    } else {
        (1 + (r - 2.0 * end_weight) as usize).min(frames - 2)
    }
}

/// How many frames (from the first) the dynamic phase draws from at `progress` (0..1 of the
/// phase) under a time curriculum over the share `curriculum` of it: two at the start, one more
/// at each equal step, all of them from `curriculum` on.
fn frames_open(frames: usize, progress: f32, curriculum: f32) -> usize {
    if curriculum <= 0.0 || progress >= curriculum || frames <= 2 {
        return frames;
    }
    (2 + (progress / curriculum * (frames - 1) as f32) as usize).min(frames)
}

/// Fit a model to the targets, starting from `model`, on the CPU rasteriser.
pub fn fit(
    model: SplatModel,
    targets: &FitTargets,
    settings: &SplatSettings,
    on_progress: &mut dyn FnMut(&SplatProgress, Option<&SplatModel>),
    cancel: &AtomicBool,
) -> Result<SplatFit, SplatError> {
    fit_on(model, targets, settings, &FitDevice::Cpu, on_progress, cancel)
}

/// [`fit`], rasterising on `device` (and, where `auto` chose it and it fails part-way, again
/// from `model` on the CPU).
pub fn fit_on(
    model: SplatModel,
    targets: &FitTargets,
    settings: &SplatSettings,
    device: &FitDevice,
    on_progress: &mut dyn FnMut(&SplatProgress, Option<&SplatModel>),
    cancel: &AtomicBool,
) -> Result<SplatFit, SplatError> {
    // A copy of the starting model only where a second start may need it.
    let spare = device.falls_back().then(|| model.clone());
    let mut starts = std::iter::once(model).chain(spare);
    device.run(
        "splats",
        |e| matches!(e, SplatError::Device(_)),
        |on| {
            let start = starts.next().ok_or_else(|| SplatError::Invalid("no starting model left to fit".into()))?;
            fit_from(start, targets, settings, on, on_progress, cancel)
        },
    )
}

/// One fit of `model` on `device`, start to end.
fn fit_from(
    mut model: SplatModel,
    targets: &FitTargets,
    settings: &SplatSettings,
    device: &FitDevice,
    on_progress: &mut dyn FnMut(&SplatProgress, Option<&SplatModel>),
    cancel: &AtomicBool,
) -> Result<SplatFit, SplatError> {
    settings.validate()?;
    if settings.depth_distortion > 0.0 && device.is_gpu() {
        return Err(SplatError::Invalid(
            "the depth-distortion term runs on the CPU rasteriser only: fit on the CPU (--device cpu) or set it to 0"
                .into(),
        ));
    }
    // The distortion's sums only where the fit weighs it (they cost the forward pass).
    let raster = RasterSettings { track_distortion: settings.depth_distortion > 0.0, ..Default::default() };
    let mut opt = Optimiser::new(&model);
    let mut rng = SeededRng::new(settings.seed ^ 0x5EED);
    let start = Instant::now();
    let total = settings.warmup + settings.iterations;
    let views = targets.cameras.len();
    let frames = targets.frames();
    if views == 0 || frames == 0 {
        return Err(SplatError::Invalid("the morph has no frames".into()));
    }
    let mut history = Vec::new();
    let mut recent: Vec<(f32, f32)> = Vec::new();
    let mut pruned = 0;
    let densify_cap = (model.len() as f32 * settings.densify_max_ratio.max(1.0)) as usize;
    let mut stats = GradientStats::new(model.len());
    let (mut cloned, mut split) = (0usize, 0usize);
    // Split rather than clone a Gaussian wider than two pixels at the cameras' distance: finer
    // than that a split cannot add detail the frames resolve (3DGS uses 1 % of the scene).
    let footprint = targets.cameras.first().map_or(0.01, |c| c.translation.length() / c.focal.max(1e-6));
    let split_above = 2.0 * footprint;
    // The dynamic iterations after which a growing round runs.
    let grow_after: Vec<usize> = (0..settings.grow_rounds)
        .map(|k| {
            let share = GROW_FROM + 0.2 * k as f32 / settings.grow_rounds as f32;
            settings.warmup + (settings.iterations as f32 * share) as usize
        })
        .collect();
    let grow_budget = ((settings.gaussians as f32 * GROW_SHARE) as usize).max(1);
    let mut grown = 0usize;
    let mut warp_frozen = false;
    for it in 0..total {
        if cancel.load(Ordering::Relaxed) {
            return Err(SplatError::Cancelled);
        }
        let dynamic = it >= settings.warmup;
        let v = ((rng.next_f32() * views as f32) as usize).min(views - 1);
        let progress_in_phase =
            if dynamic { (it - settings.warmup) as f32 / settings.iterations.max(1) as f32 } else { 0.0 };
        let open = frames_open(frames, progress_in_phase, settings.time_curriculum);
        let f = if dynamic { draw_frame(&mut rng, open, settings.end_frame_weight) } else { 0 };
        let arap = settings.arap * 0.1f32.powf(progress_in_phase);
        let (loss, p, mut g, splat_grads, visible) = loss_step(
            &model,
            targets,
            v,
            f,
            dynamic,
            &settings.loss,
            arap,
            settings.depth_distortion,
            &raster,
            device,
        )?;
        if !loss.total.is_finite() {
            return Err(SplatError::Diverged(it));
        }
        if settings.flatten > 0.0 {
            add_flattening(&model, &mut g, settings.flatten / footprint);
        }
        // Means: exponential decay to 1% over the whole run (3DGS's schedule shape).
        let lr_means = settings.lr_means * 0.01f32.powf(it as f32 / total.max(1) as f32);
        opt.apply(&mut model, &mut g, settings, lr_means, dynamic, !warp_frozen);
        if dynamic && settings.densify_every > 0 {
            stats.add(&targets.cameras[v], &splat_grads, &visible);
            let step = it + 1 - settings.warmup;
            if step.is_multiple_of(settings.densify_every)
                && progress_in_phase < settings.densify_until
                && it + 1 < total
            {
                let chosen = stats.chosen(settings.densify_grad, densify_cap.saturating_sub(model.len()));
                let (c, sp) = opt.densify(&mut model, &chosen, split_above, &mut rng);
                cloned += c;
                split += sp;
                stats = GradientStats::new(model.len());
            }
        }
        recent.push((loss.total, p));
        if recent.len() > 20 {
            recent.remove(0);
        }
        if it % 10 == 0 || it + 1 == total {
            history.push(SplatLogEntry {
                iteration: it,
                loss: loss.total,
                l1: loss.l1,
                ssim: loss.ssim,
                mask: loss.mask,
                psnr: p,
                arap: g.arap,
            });
        }
        if settings.prune_every > 0 && (it + 1) % settings.prune_every == 0 && it + 1 < total {
            pruned += opt.prune(&mut model, settings.prune_opacity);
            stats = GradientStats::new(model.len());
        }
        if grow_after.contains(&(it + 1)) && it + 1 < total {
            let last = frames - 1;
            let frame = super::grow::LastFrame {
                time: targets.times[last],
                cameras: &targets.cameras,
                images: targets.images.iter().map(|v| &v[last]).collect(),
                masks: targets.masks.iter().map(|v| v[last].as_slice()).collect(),
            };
            let new = super::grow::grow_uncovered(&model, &frame, grow_budget);
            let added = opt.append_grown(&mut model, &new);
            log::info!(
                "splats: grew {added} Gaussians for {} uncovered pixels of the last frame",
                new.uncovered_pixels
            );
            grown += added;
            warp_frozen = true;
            stats = GradientStats::new(model.len());
        }
        let snapshot = settings.snapshot_every > 0 && ((it + 1) % settings.snapshot_every == 0 || it + 1 == total);
        let n = recent.len() as f32;
        let progress = SplatProgress {
            phase: if dynamic { SplatPhase::Dynamic } else { SplatPhase::Warmup },
            iteration: it + 1,
            total,
            loss: recent.iter().map(|r| r.0).sum::<f32>() / n,
            psnr: recent.iter().map(|r| r.1).sum::<f32>() / n,
            gaussians: model.len(),
            seconds: start.elapsed().as_secs_f32(),
        };
        on_progress(&progress, snapshot.then_some(&model));
    }
    let seconds = start.elapsed().as_secs_f32();
    let (psnr_table, mask_iou) = evaluate(&model, targets, &raster);
    let source_last_iou = if grown > 0 { source_last_frame_iou(&model, targets, &raster) } else { Vec::new() };
    Ok(SplatFit {
        model,
        history,
        psnr: psnr_table,
        mask_iou,
        seconds,
        seconds_per_iteration: seconds / total.max(1) as f32,
        pruned,
        cloned,
        split,
        grown,
        source_last_iou,
        device: device.describe(),
    })
}

/// Per view, the last frame's mask IoU of the model without its grown Gaussians.
fn source_last_frame_iou(model: &SplatModel, targets: &FitTargets, raster: &RasterSettings) -> Vec<f32> {
    let (Some(&t), Some(last)) = (targets.times.last(), targets.frames().checked_sub(1)) else { return Vec::new() };
    let (splats, _) = model.splats(Some(t));
    let own: Vec<super::raster::Splat> =
        splats.into_iter().enumerate().filter(|(i, _)| !model.is_grown(*i)).map(|(_, s)| s).collect();
    targets
        .cameras
        .iter()
        .enumerate()
        .map(|(v, cam)| mask_iou(&render(cam, &own, raster).alpha, &targets.masks[v][last]))
        .collect()
}

/// IoU of rendered alpha > 0.5 against a mask > 0.5 (1 when both are empty).
fn mask_iou(alpha: &[f32], mask: &[f32]) -> f32 {
    let (mut inter, mut union) = (0usize, 0usize);
    for (a, m) in alpha.iter().zip(mask) {
        let (x, y) = (*a > 0.5, *m > 0.5);
        inter += usize::from(x && y);
        union += usize::from(x || y);
    }
    if union == 0 { 1.0 } else { inter as f32 / union as f32 }
}

/// PSNR of every view and frame.
pub fn evaluate_psnr(model: &SplatModel, targets: &FitTargets, raster: &RasterSettings) -> Vec<Vec<f32>> {
    evaluate(model, targets, raster).0
}

/// PSNR and mask IoU (rendered alpha > 0.5 against the frame's mask > 0.5) of every view and
/// frame: [view][frame] each. A part the fit lost (a leg in the later frames) shows in the IoU.
pub(crate) fn evaluate(
    model: &SplatModel,
    targets: &FitTargets,
    raster: &RasterSettings,
) -> (Vec<Vec<f32>>, Vec<Vec<f32>>) {
    let per_frame: Vec<Vec<super::raster::Splat>> = targets.times.iter().map(|&t| model.splats(Some(t)).0).collect();
    let mut psnr_table = Vec::with_capacity(targets.cameras.len());
    let mut iou_table = Vec::with_capacity(targets.cameras.len());
    for (v, cam) in targets.cameras.iter().enumerate() {
        let mut psnr_row = Vec::with_capacity(per_frame.len());
        let mut iou_row = Vec::with_capacity(per_frame.len());
        for (f, splats) in per_frame.iter().enumerate() {
            let out = render(cam, splats, raster);
            psnr_row.push(psnr(&out.color, &targets.images[v][f]));
            iou_row.push(mask_iou(&out.alpha, &targets.masks[v][f]));
        }
        psnr_table.push(psnr_row);
        iou_table.push(iou_row);
    }
    (psnr_table, iou_table)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `auto` takes the device where the rasteriser builds, and falls back to the CPU where it
    /// cannot (here: a device made with WebGL2's limits, no storage buffers, as eframe's GL one
    /// is); `gpu` on that device fails instead, saying why.
    #[test]
    fn auto_falls_back_to_the_cpu_where_the_rasteriser_cannot_run() {
        let Ok(ctx) = crate::render::GpuContext::headless() else {
            assert!(std::env::var_os("SRIF_REQUIRE_GPU").is_none(), "no adapter");
            return;
        };
        let auto_device =
            |gpu, real: fn(&crate::render::GpuContext) -> bool| FitDevice::auto("splats", gpu, real, FitDevice::gpu);
        assert!(
            auto_device(Ok(ctx.clone()), |_| true).falls_back(),
            "a device that can: the GPU, the CPU should it fail"
        );
        assert!(matches!(auto_device(Ok(ctx.clone()), |_| false), FitDevice::Cpu), "a software adapter: the CPU");
        let no_device = Err(crate::render::RenderError::NoAdapter("none".into()));
        assert!(matches!(auto_device(no_device, |_| true), FitDevice::Cpu));
        // The same adapter, a device made for drawing only.
        let instance = wgpu::Instance::new(wgpu::InstanceDescriptor::new_without_display_handle_from_env());
        let adapter = pollster::block_on(instance.request_adapter(&wgpu::RequestAdapterOptions {
            force_fallback_adapter: ctx.adapter_info.device_type == wgpu::DeviceType::Cpu,
            ..Default::default()
        }))
        .expect("the adapter again");
        let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
            required_limits: wgpu::Limits::downlevel_webgl2_defaults().using_resolution(adapter.limits()),
            ..Default::default()
        }))
        .expect("a drawing device");
        let drawing = crate::render::GpuContext::from_adapter(&adapter, device, queue);
        assert!(matches!(auto_device(Ok(drawing.clone()), |_| true), FitDevice::Cpu), "no compute: the CPU");
        let refused = DeviceChoice::Gpu.resolve(|| Ok(drawing)).err().map(|e| e.to_string()).unwrap_or_default();
        assert!(refused.contains("storage buffers"), "{refused}");
    }

    #[test]
    fn a_time_curriculum_opens_the_frames_one_by_one_then_all() {
        // Off: every frame at once.
        assert_eq!(frames_open(10, 0.0, 0.0), 10);
        // Over the first half: two at the start, growing with the phase, all from half-way.
        let open: Vec<usize> = (0..=20).map(|i| frames_open(10, i as f32 / 20.0, 0.5)).collect();
        assert_eq!(open[0], 2);
        assert!(open.windows(2).all(|w| w[0] <= w[1]), "never closes a frame: {open:?}");
        assert!(open[5] > 2 && open[5] < 10, "part-way: {open:?}");
        assert!(open[10..].iter().all(|&n| n == 10), "all from half-way: {open:?}");
        // Two frames (the shapes alone) are always both open.
        assert_eq!(frames_open(2, 0.0, 0.5), 2);
    }

    #[test]
    fn end_frames_are_drawn_as_often_as_their_weight_says() {
        let mut rng = SeededRng::new(9);
        let (frames, draws) = (6usize, 60_000usize);
        for weight in [1.0f32, 3.0] {
            let mut counts = vec![0usize; frames];
            for _ in 0..draws {
                counts[draw_frame(&mut rng, frames, weight)] += 1;
            }
            let total = 2.0 * weight + (frames - 2) as f32;
            for (f, &c) in counts.iter().enumerate() {
                let want = if f == 0 || f + 1 == frames { weight } else { 1.0 } / total;
                let got = c as f32 / draws as f32;
                assert!((got - want).abs() < 0.01, "weight {weight}, frame {f}: {got} vs {want}");
            }
        }
        // Two frames or fewer: both ends only.
        assert!((0..100).all(|_| draw_frame(&mut rng, 2, 5.0) < 2));
        assert_eq!(draw_frame(&mut rng, 1, 5.0), 0);
    }
}

//! Gaussians grown for what the last frame shows and the fit does not cover.
//!
//! Every Gaussian starts on the source, so a part the target has and the source lacks (a bull's
//! horns, a tail raised where the cow's hangs) must be swung or stretched out of the source by
//! the node warp, and often is not: the last frame's silhouettes stay partly uncovered whatever
//! the fit's length (BENCHMARKS.md, session 18). Here the uncovered part is found in the images
//! alone: the last frame's visual hull (grid cells inside every view's mask) is carved, and its
//! surface cells that fall on uncovered pixels in at least two views become new Gaussians. Each
//! is placed in the canonical frame where the warp at the last time takes it onto that cell,
//! and is given an opacity that rises over t (see `SplatModel::opacity_time`): unseen at t = 0,
//! so the source's frame is left as it was, and shown toward the end.

use super::loss::Planes;
use super::model::{SH_C0, SplatModel};
use super::raster::{RasterCamera, RasterSettings, render};
use crate::geometry::sampling::farthest_point_sampling;
use glam::Vec3;
use rayon::prelude::*;

/// Opacity logit at t = 0 and its rise over [0, 1] for a grown Gaussian: about 0.25 % opaque
/// at the source's frame, half at t = 0.75 and 88 % at the last.
pub(crate) const GROWN_LOGIT: f32 = -6.0;
pub(crate) const GROWN_RISE: f32 = 8.0;

/// New Gaussians in the model's canonical frame (positions, log scales, colour coefficients).
#[derive(Clone, Debug, Default)]
pub(crate) struct Grown {
    pub means: Vec<Vec3>,
    pub log_scales: Vec<Vec3>,
    pub f_dc: Vec<Vec3>,
    pub bindings: Vec<[u32; 3]>,
    /// Uncovered pixels of the last frame over every view, before growing (the middles of
    /// uncovered parts: see [`core`]).
    pub uncovered_pixels: usize,
}

/// Rendered alpha below this, where the mask is set, counts as uncovered.
const COVERED_ALPHA: f32 = 0.5;

/// The last frame of a fit: its time, and per view the camera, image and mask.
pub(crate) struct LastFrame<'a> {
    pub time: f32,
    pub cameras: &'a [RasterCamera],
    pub images: Vec<&'a Planes>,
    pub masks: Vec<&'a [f32]>,
}

/// The pixels of `open` whose four neighbours are open too: a silhouette's edge the fit
/// covers a pixel short is a sliver one pixel wide, which this drops; a missing part (a horn,
/// a tail) is wider and keeps its middle.
fn core(open: &[bool], w: usize, h: usize) -> Vec<bool> {
    (0..w * h)
        .map(|i| {
            let (x, y) = (i % w, i / w);
            open[i]
                && x > 0
                && y > 0
                && x + 1 < w
                && y + 1 < h
                && open[i - 1]
                && open[i + 1]
                && open[i - w]
                && open[i + w]
        })
        .collect()
}

/// At most `budget` Gaussians for the last frame's uncovered parts of the masks.
pub(crate) fn grow_uncovered(model: &SplatModel, frame: &LastFrame, budget: usize) -> Grown {
    let t = frame.time;
    let Some(cam0) = frame.cameras.first() else { return Grown::default() };
    if budget == 0 || model.is_empty() || frame.images.len() != frame.cameras.len() {
        return Grown::default();
    }
    let (w, h) = (cam0.width as usize, cam0.height as usize);
    let (splats, _) = model.splats(Some(t));
    let raster = RasterSettings::default();
    let uncovered: Vec<Vec<bool>> = frame
        .cameras
        .par_iter()
        .enumerate()
        .map(|(v, cam)| {
            let out = render(cam, &splats, &raster);
            let open: Vec<bool> =
                out.alpha.iter().zip(frame.masks[v].iter()).map(|(&a, &m)| m > 0.5 && a < COVERED_ALPHA).collect();
            core(&open, w, h)
        })
        .collect();
    let uncovered_pixels = uncovered.iter().flatten().filter(|u| **u).count();
    if uncovered_pixels == 0 {
        return Grown { uncovered_pixels, ..Grown::default() };
    }
    // A grid as fine as a pixel at the origin (the views see the unit ball about a frame wide).
    let grid = (w.max(h)).clamp(16, 256);
    let step = 2.0 / grid as f32;
    let centre =
        |x: usize, y: usize, z: usize| Vec3::new(x as f32 + 0.5, y as f32 + 0.5, z as f32 + 0.5) * step - Vec3::ONE;
    let pixel = |v: usize, p: Vec3| -> Option<usize> {
        let (u, r) = frame.cameras[v].project(p)?;
        (u >= 0.0 && r >= 0.0 && (u as usize) < w && (r as usize) < h).then(|| r as usize * w + u as usize)
    };
    // The hull: inside the unit ball and, in every view that sees the cell, inside the mask.
    let in_hull: Vec<bool> = (0..grid * grid * grid)
        .into_par_iter()
        .map(|i| {
            let p = centre(i % grid, (i / grid) % grid, i / (grid * grid));
            p.length_squared() <= 1.0
                && (0..frame.cameras.len()).all(|v| pixel(v, p).is_none_or(|px| frame.masks[v][px] > 0.5))
        })
        .collect();
    let at = |x: isize, y: isize, z: isize| -> bool {
        let g = grid as isize;
        (0..g).contains(&x) && (0..g).contains(&y) && (0..g).contains(&z) && in_hull[(z * g * g + y * g + x) as usize]
    };
    // Surface cells of the hull on uncovered pixels of two views or more, with their colour.
    let candidates: Vec<(Vec3, Vec3)> = (0..grid * grid * grid)
        .into_par_iter()
        .filter_map(|i| {
            if !in_hull[i] {
                return None;
            }
            let (x, y, z) = ((i % grid) as isize, ((i / grid) % grid) as isize, (i / (grid * grid)) as isize);
            let surface = [(1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0), (0, 0, 1), (0, 0, -1)]
                .iter()
                .any(|&(dx, dy, dz)| !at(x + dx, y + dy, z + dz));
            if !surface {
                return None;
            }
            let p = centre(x as usize, y as usize, z as usize);
            let (mut seen, mut colour) = (0usize, Vec3::ZERO);
            for (v, holes) in uncovered.iter().enumerate() {
                if let Some(px) = pixel(v, p).filter(|&px| holes[px]) {
                    let img = &frame.images[v];
                    colour += Vec3::new(img.channels[0][px], img.channels[1][px], img.channels[2][px]);
                    seen += 1;
                }
            }
            (seen >= 2).then(|| (p, colour / seen as f32))
        })
        .collect();
    if candidates.is_empty() {
        return Grown { uncovered_pixels, ..Grown::default() };
    }
    let points: Vec<Vec3> = candidates.iter().map(|c| c.0).collect();
    let chosen = farthest_point_sampling(&points, budget.min(points.len()), 0);
    let at_last: Vec<Vec3> = chosen.iter().map(|&i| points[i]).collect();
    // Where in the canonical frame the warp at t takes each point onto it: a few fixed-point
    // steps x <- x + (target - warp(x)), rebinding each time (the warp is near-rigid locally).
    let mut canonical = at_last.clone();
    let mut bindings = model.bind_points(&canonical);
    for _ in 0..6 {
        let moved = model.warp_points(&canonical, &bindings, &[t]);
        let Some(moved) = moved.first() else { break };
        for ((c, m), target) in canonical.iter_mut().zip(moved).zip(&at_last) {
            *c += *target - *m;
        }
        bindings = model.bind_points(&canonical);
    }
    let log_scale = Vec3::splat((0.75 * step).ln());
    Grown {
        log_scales: vec![log_scale; canonical.len()],
        f_dc: chosen.iter().map(|&i| (candidates[i].1 - Vec3::splat(0.5)) / SH_C0).collect(),
        means: canonical,
        bindings,
        uncovered_pixels,
    }
}

impl SplatModel {
    /// Append `grown` as Gaussians unseen at t = 0 whose opacity rises toward the end (the
    /// model gains an opacity over time if it had none). Returns how many were added.
    pub(crate) fn push_grown(&mut self, grown: &Grown) -> usize {
        let n = self.len();
        let added = grown.means.len().min(grown.log_scales.len()).min(grown.f_dc.len()).min(grown.bindings.len());
        if added == 0 {
            return 0;
        }
        let time = self.opacity_time.get_or_insert_with(|| vec![[0.0; 2]; n]);
        for k in 0..added {
            self.means.push(grown.means[k]);
            self.log_scales.push(grown.log_scales[k]);
            self.rotations.push([1.0, 0.0, 0.0, 0.0]);
            self.opacity_logits.push(GROWN_LOGIT);
            time.push([GROWN_RISE, 0.0]);
            self.f_dc.push(grown.f_dc[k]);
            if let Some(rate) = self.f_dc_rate.as_mut() {
                rate.push(Vec3::ZERO);
            }
            self.binding.push(grown.bindings[k]);
        }
        added
    }
}

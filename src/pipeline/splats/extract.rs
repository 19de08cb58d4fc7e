//! Surface clouds from the fitted Gaussians: per frame, the median depth of every view where the
//! render is opaque, unprojected; points that fall outside the other views' masks are dropped
//! (each view was morphed on its own, so the views disagree), then voxel downsampling, the
//! 10-NN outlier filter (mean + 2σ) and farthest point sampling, as the reference does.

use super::model::SplatModel;
use super::raster::{RasterSettings, render};
use super::train::FitTargets;
use crate::geometry::sampling::{farthest_point_sampling, remove_outliers};
use glam::Vec3;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::collections::HashMap;

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct ExtractSettings {
    /// Pixels whose rendered alpha exceeds this give a point.
    pub alpha_threshold: f32,
    /// A point counts as inside a view's mask within this many pixels of it.
    pub mask_dilation: u32,
    /// How many other views may see a point outside their mask before it is dropped.
    pub mask_disagreements: usize,
    /// Voxel edge for downsampling, normalised units (0: one pixel's footprint at the cameras).
    pub voxel: f32,
    pub outlier_neighbours: usize,
    pub outlier_sigmas: f32,
}

impl Default for ExtractSettings {
    fn default() -> Self {
        ExtractSettings {
            alpha_threshold: 0.5,
            mask_dilation: 1,
            mask_disagreements: 0,
            voxel: 0.0,
            outlier_neighbours: 10,
            outlier_sigmas: 2.0,
        }
    }
}

/// How many points each step left.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct ExtractCounts {
    pub unprojected: usize,
    pub inside_masks: usize,
    pub voxels: usize,
    pub inliers: usize,
    pub sampled: usize,
}

pub struct ExtractedCloud {
    pub points: Vec<Vec3>,
    pub counts: ExtractCounts,
}

/// Is pixel (x, y) of a `w`-wide mask inside it, within `r` pixels?
fn inside(mask: &[f32], w: usize, h: usize, x: isize, y: isize, r: isize) -> bool {
    for dy in -r..=r {
        for dx in -r..=r {
            let (xx, yy) = (x + dx, y + dy);
            if xx >= 0 && yy >= 0 && (xx as usize) < w && (yy as usize) < h && mask[yy as usize * w + xx as usize] > 0.5
            {
                return true;
            }
        }
    }
    false
}

/// The surface cloud of frame `frame` (the model evaluated at that frame's time), resampled to
/// `count` points.
pub(crate) fn extract_cloud(
    model: &SplatModel,
    targets: &FitTargets,
    frame: usize,
    count: usize,
    settings: &ExtractSettings,
) -> ExtractedCloud {
    let raster = RasterSettings::default();
    let (splats, _) = model.splats(Some(targets.times[frame]));
    let per_view: Vec<Vec<Vec3>> = targets
        .cameras
        .par_iter()
        .map(|cam| {
            let out = render(cam, &splats, &raster);
            let (w, h) = (cam.width as usize, cam.height as usize);
            let mut pts = Vec::new();
            for y in 0..h {
                for x in 0..w {
                    let i = y * w + x;
                    let d = out.median_depth[i];
                    if out.alpha[i] > settings.alpha_threshold && d > 0.0 {
                        let cx = (x as f32 + 0.5 - cam.cx) / cam.focal * d;
                        let cy = (y as f32 + 0.5 - cam.cy) / cam.focal * d;
                        // camera = R world + t  =>  world = Rᵀ (camera - t)
                        pts.push(cam.camera_from_world.transpose() * (Vec3::new(cx, cy, d) - cam.translation));
                    }
                }
            }
            pts
        })
        .collect();
    let mut counts = ExtractCounts { unprojected: per_view.iter().map(|p| p.len()).sum(), ..Default::default() };
    let r = settings.mask_dilation as isize;
    let kept: Vec<Vec3> = per_view
        .par_iter()
        .enumerate()
        .flat_map_iter(|(v, pts)| {
            pts.iter()
                .copied()
                .filter(move |&p| {
                    let mut disagree = 0;
                    for (u, cam) in targets.cameras.iter().enumerate() {
                        if u == v {
                            continue;
                        }
                        let Some((px, py)) = cam.project(p) else { continue };
                        let (w, h) = (cam.width as usize, cam.height as usize);
                        if px < 0.0 || py < 0.0 || px >= w as f32 || py >= h as f32 {
                            continue;
                        }
                        if !inside(&targets.masks[u][frame], w, h, px as isize, py as isize, r) {
                            disagree += 1;
                        }
                    }
                    disagree <= settings.mask_disagreements
                })
                .collect::<Vec<_>>()
        })
        .collect();
    counts.inside_masks = kept.len();
    let voxel = if settings.voxel > 0.0 {
        settings.voxel
    } else {
        targets.cameras.first().map_or(0.01, |c| {
            let distance = c.translation.length();
            distance / c.focal
        })
    };
    let mut cells: HashMap<[i32; 3], (Vec3, u32)> = HashMap::new();
    for p in &kept {
        let key = [(p.x / voxel).floor() as i32, (p.y / voxel).floor() as i32, (p.z / voxel).floor() as i32];
        let e = cells.entry(key).or_insert((Vec3::ZERO, 0));
        e.0 += *p;
        e.1 += 1;
    }
    let mut voxels: Vec<([i32; 3], Vec3)> = cells.into_iter().map(|(k, (s, n))| (k, s / n as f32)).collect();
    // A fixed order, so the same model always gives the same cloud.
    voxels.sort_by_key(|v| v.0);
    let voxels: Vec<Vec3> = voxels.into_iter().map(|v| v.1).collect();
    counts.voxels = voxels.len();
    let inliers: Vec<Vec3> = remove_outliers(&voxels, settings.outlier_neighbours, settings.outlier_sigmas)
        .into_iter()
        .map(|i| voxels[i])
        .collect();
    counts.inliers = inliers.len();
    let points: Vec<Vec3> = farthest_point_sampling(&inliers, count, 0).into_iter().map(|i| inliers[i]).collect();
    counts.sampled = points.len();
    ExtractedCloud { points, counts }
}

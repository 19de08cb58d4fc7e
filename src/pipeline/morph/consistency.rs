//! Multi-view consistency of a morph: how well one solid shape can explain every view's frame.
//!
//! Each view is morphed on its own (in 2-D), so nothing makes the 16 in-between silhouettes of a
//! frame the silhouettes of one shape. Per frame, the visual hull of the views' masks (the grid
//! cells whose centre falls inside every view's mask, or outside that view's image) is projected
//! back into each view, and its IoU with that view's own mask measured: about 1 when the masks
//! come from one shape (the end frames, which are renders), lower where the views disagree.
//! Every solid's silhouette in a view is a subset of the mask only if the solid lies inside the
//! hull, so this is, in practice, the ceiling of the mask IoU a 3-D fit (stage 3) can reach on
//! the frame, and it tells a fit that lost a part apart from a morph no shape can match.

use super::MorphResult;
use crate::pipeline::views::ViewCamera;
use glam::Vec3;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

/// One frame's consistency.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FrameConsistency {
    pub alpha: f32,
    /// Per view (in the morph's order): IoU of the hull's projection with the view's mask.
    pub iou: Vec<f32>,
    pub iou_min: f32,
    pub iou_mean: f32,
    /// Grid cells in the hull.
    pub hull_cells: usize,
}

/// Where a grid cell lands in one view: a pixel index, or outside the image.
const OUTSIDE: u32 = u32::MAX;

/// The consistency of every frame of `morph`, with the masks resized to `size`² and a grid of
/// `grid`³ cells over [-1, 1]³ (the views' normalised frame; only cells in the unit sphere,
/// where both shapes lie). A grid about as fine as a pixel at the origin (`grid` = `size` at the
/// views' 30° field of view and 3.5 radius) keeps the end frames' figures near 1.
pub fn morph_consistency(morph: &MorphResult, size: u32, grid: usize) -> Vec<FrameConsistency> {
    let size = size.max(1);
    let grid = grid.clamp(2, 1024);
    let step = 2.0 / grid as f32;
    let cells: Vec<Vec3> = (0..grid * grid * grid)
        .into_par_iter()
        .filter_map(|i| {
            let (x, y, z) = (i % grid, (i / grid) % grid, i / (grid * grid));
            let p = Vec3::new(x as f32 + 0.5, y as f32 + 0.5, z as f32 + 0.5) * step - Vec3::ONE;
            (p.length_squared() <= 1.0).then_some(p)
        })
        .collect();
    // Per view, where each cell projects (recomputed per frame rather than stored: 16 views of
    // a few million cells would hold hundreds of MB).
    let projectors: Vec<_> = morph
        .views
        .iter()
        .map(|view| {
            let cam = ViewCamera { width: size, height: size, ..view.camera };
            (cam.world_from_camera_cv().inverse(), cam.focal_px(), 0.5 * size as f32)
        })
        .collect();
    let pixel = |v: usize, p: Vec3| -> u32 {
        let (camera_from_world, f, c) = &projectors[v];
        let q = camera_from_world.transform_point3(p);
        if q.z <= 1e-6 {
            return OUTSIDE;
        }
        let (u, w) = (q.x / q.z * f + c, q.y / q.z * f + c);
        if u < 0.0 || w < 0.0 || u >= size as f32 || w >= size as f32 { OUTSIDE } else { w as u32 * size + u as u32 }
    };
    (0..morph.frame_count())
        .map(|f| {
            let masks: Vec<Vec<bool>> = morph
                .views
                .iter()
                .map(|view| match view.masks.get(f) {
                    Some(m) => super::at_size(m, size).pixels().map(|p| p.0[0] > 127).collect(),
                    None => vec![false; (size * size) as usize],
                })
                .collect();
            let hull: Vec<Vec3> = cells
                .par_iter()
                .copied()
                .filter(|&p| {
                    masks.iter().enumerate().all(|(v, m)| {
                        let px = pixel(v, p);
                        px == OUTSIDE || m[px as usize]
                    })
                })
                .collect();
            let iou: Vec<f32> = masks
                .iter()
                .enumerate()
                .map(|(v, m)| {
                    let mut covered = vec![false; m.len()];
                    for &p in &hull {
                        let px = pixel(v, p);
                        if px != OUTSIDE {
                            covered[px as usize] = true;
                        }
                    }
                    let (mut inter, mut union) = (0usize, 0usize);
                    for (a, b) in covered.iter().zip(m) {
                        inter += usize::from(*a && *b);
                        union += usize::from(*a || *b);
                    }
                    if union == 0 { 1.0 } else { inter as f32 / union as f32 }
                })
                .collect();
            let iou_min = iou.iter().copied().fold(1.0f32, f32::min);
            let iou_mean = iou.iter().sum::<f32>() / iou.len().max(1) as f32;
            FrameConsistency {
                alpha: morph.alphas.get(f).copied().unwrap_or(0.0),
                iou,
                iou_min,
                iou_mean,
                hull_cells: hull.len(),
            }
        })
        .collect()
}

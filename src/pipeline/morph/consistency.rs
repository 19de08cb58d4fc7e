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
    let (cells, _) = ball_cells(grid, 1.0);
    // Per view, where each cell projects (recomputed per frame rather than stored: 16 views of
    // a few million cells would hold hundreds of MB).
    let projectors = projectors(morph, size);
    let pixel = |v: usize, p: Vec3| -> u32 {
        match project(&projectors[v], p) {
            Some((u, w, _)) if u >= 0.0 && w >= 0.0 && u < size as f32 && w < size as f32 => w as u32 * size + u as u32,
            _ => OUTSIDE,
        }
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
                    mask_iou(&covered, m)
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

/// How the in-between frames are made to agree across views (stage 2, after the morpher).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Multiview {
    /// Each view's in-betweens as its morpher made them.
    None,
    /// Every in-between mask replaced by the projection of one solid: the cells that all views
    /// (or all but `tolerance` of them) see inside their masks. The frames' colours are kept inside
    /// the new masks (carried outward where a mask grew) and cleared outside.
    Hull,
}

/// Settings of the multi-view reconciliation (recorded in morph.json as `multiview`).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct MultiviewSettings {
    pub mode: Multiview,
    /// Views a hull cell may fall outside the mask of and still be kept (where at least four
    /// times as many see it): 0 is the strict visual hull (one view that lost a leg takes it
    /// from every view); 1 outvotes such a view but grows the hull by what only one view carves
    /// (about 3 % of the area at 16 views on the known answers, 10 % at 8).
    pub tolerance: usize,
    /// Cap on the hull grid's side (the grid is otherwise a little finer than a pixel).
    pub max_grid: usize,
    /// Pieces of a new mask smaller than this share of its largest piece are dropped.
    pub min_component: f32,
}

/// What stage 2 does after the classical and diffusion morphers unless told otherwise: nothing.
/// The hull makes the in-betweens consistent and, with the splat fit made for its in-betweens
/// (`stages::splats::FitSplats::reconciled_fit`), cow -> bull's fit reaches 30 dB and 0.95 mask
/// IoU on every frame, but the registration over the cross-category pairs was worse with it at
/// every setting measured: the strict hull by 8 %, the one outvoting two views by 1 % with the
/// plain fit and by more with the fit made for it, whose better warps pass the warp gate where
/// they mislead (BENCHMARKS.md, "One shape across views", sessions 30-32).
pub const DEFAULT_MULTIVIEW: Multiview = Multiview::None;

/// Views a hull cell may fall outside the mask of unless told (see [`MultiviewSettings::tolerance`]):
/// two, which kept the registration within the seeds' spread where the strict hull cost 8 %
/// (session 31).
pub const DEFAULT_HULL_TOLERANCE: usize = 2;

impl Default for MultiviewSettings {
    fn default() -> Self {
        MultiviewSettings {
            mode: DEFAULT_MULTIVIEW,
            tolerance: DEFAULT_HULL_TOLERANCE,
            max_grid: 256,
            min_component: 0.02,
        }
    }
}

impl MultiviewSettings {
    pub fn off() -> MultiviewSettings {
        MultiviewSettings { mode: Multiview::None, ..Default::default() }
    }
}

/// What the reconciliation changed, per in-between frame.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ReconcileReport {
    pub grid: usize,
    /// Per frame (end frames 1.0: renders are kept), the worst view's IoU of its new mask with
    /// the morpher's.
    pub kept_iou_min: Vec<f32>,
}

/// One view's camera from world, focal length and principal point, in pixels.
type Projector = (glam::Mat4, f32, f32);

/// Where `p` lands in a view: pixel coordinates (u right, r down) and depth, if in front of it.
fn project((camera_from_world, f, c): &Projector, p: Vec3) -> Option<(f32, f32, f32)> {
    let q = camera_from_world.transform_point3(p);
    (q.z > 1e-6).then(|| (q.x / q.z * f + c, q.y / q.z * f + c, q.z))
}

/// IoU of two masks of one size (1 when both are empty).
fn mask_iou(a: &[bool], b: &[bool]) -> f32 {
    let (mut inter, mut union) = (0usize, 0usize);
    for (x, y) in a.iter().zip(b) {
        inter += usize::from(*x && *y);
        union += usize::from(*x || *y);
    }
    if union == 0 { 1.0 } else { inter as f32 / union as f32 }
}

/// Per view: camera from world, focal length and principal point in pixels at `size`².
fn projectors(morph: &MorphResult, size: u32) -> Vec<Projector> {
    morph
        .views
        .iter()
        .map(|view| {
            let cam = ViewCamera { width: size, height: size, ..view.camera };
            (cam.world_from_camera_cv().inverse(), cam.focal_px(), 0.5 * size as f32)
        })
        .collect()
}

/// The hull cells (centres) of a `grid`³ lattice over [-r, r]³ inside the ball of radius r.
fn ball_cells(grid: usize, radius: f32) -> (Vec<Vec3>, f32) {
    let step = 2.0 * radius / grid as f32;
    let cells = (0..grid * grid * grid)
        .into_par_iter()
        .filter_map(|i| {
            let (x, y, z) = (i % grid, (i / grid) % grid, i / (grid * grid));
            let p = (Vec3::new(x as f32 + 0.5, y as f32 + 0.5, z as f32 + 0.5) * step) - Vec3::splat(radius);
            (p.length_squared() <= radius * radius).then_some(p)
        })
        .collect();
    (cells, step)
}

/// Make every in-between frame of `morph` the views of one solid (see [`Multiview::Hull`]).
/// The end frames are stage 1's renders and are left as they are. Records the settings in
/// `morph.settings["multiview"]`.
pub fn reconcile_morph(
    morph: &mut MorphResult,
    settings: &MultiviewSettings,
    cancel: &std::sync::atomic::AtomicBool,
) -> Result<Option<ReconcileReport>, super::MorphError> {
    if let Some(s) = morph.settings.as_object_mut() {
        s.insert("multiview".into(), serde_json::to_value(settings).unwrap_or_default());
    }
    if settings.mode == Multiview::None || morph.views.len() < 2 || morph.frame_count() < 3 {
        return Ok(None);
    }
    let [w, h] = morph.size;
    if w != h {
        return Err(super::MorphError::Invalid(format!("multi-view reconciliation needs square frames, not {w}x{h}")));
    }
    let size = w;
    let grid = (size as usize * 5 / 4).clamp(16, settings.max_grid.max(16));
    // A little past the unit ball: an in-between may bulge past both shapes' bounds.
    let (cells, step) = ball_cells(grid, 1.05);
    let projectors = projectors(morph, size);
    let n = (size * size) as usize;
    let frames = morph.frame_count();
    let mut kept = vec![1.0f32; frames];
    for f in 1..frames - 1 {
        if cancel.load(std::sync::atomic::Ordering::Relaxed) {
            return Err(super::MorphError::Cancelled);
        }
        let masks: Vec<Vec<bool>> = morph
            .views
            .iter()
            .map(|view| {
                view.masks.get(f).map(|m| m.pixels().map(|p| p.0[0] > 127).collect()).unwrap_or_else(|| vec![false; n])
            })
            .collect();
        // A cell is kept when at most `tolerance` of the views that see it put it outside
        // their mask, and at least one view sees it.
        let hull: Vec<Vec3> = cells
            .par_iter()
            .copied()
            .filter(|&p| {
                let (mut seen, mut misses) = (0usize, 0usize);
                for (v, projector) in projectors.iter().enumerate() {
                    let Some((u, r, _)) = project(projector, p) else { continue };
                    if u < 0.0 || r < 0.0 || u >= size as f32 || r >= size as f32 {
                        continue;
                    }
                    seen += 1;
                    if !masks[v][r as usize * size as usize + u as usize] {
                        misses += 1;
                    }
                }
                // The tolerance only where enough views see the cell to outvote one (near the
                // frame's edges few do, and a lone view's stray pixel would become a piece).
                seen > 0 && (misses == 0 || (misses <= settings.tolerance && misses * 4 <= seen))
            })
            .collect();
        // Each view's new mask: every hull cell drawn as the square its side covers on screen,
        // then pieces too small to be part of the shape dropped.
        let new_masks: Vec<Vec<bool>> = projectors
            .par_iter()
            .map(|projector| {
                let mut m = vec![false; n];
                for &p in &hull {
                    let Some((u, r, depth)) = project(projector, p) else { continue };
                    let half = 0.5 * step * projector.1 / depth;
                    // Pixel centres (x + 0.5) inside [u - half, u + half].
                    let x0 = (u - half - 0.5).ceil().max(0.0) as i64;
                    let x1 = (u + half - 0.5).floor().min(size as f32 - 1.0) as i64;
                    let y0 = (r - half - 0.5).ceil().max(0.0) as i64;
                    let y1 = (r + half - 0.5).floor().min(size as f32 - 1.0) as i64;
                    for y in y0..=y1 {
                        for x in x0..=x1 {
                            m[y as usize * size as usize + x as usize] = true;
                        }
                    }
                }
                super::classical::drop_small_components(&mut m, size as usize, size as usize, settings.min_component);
                m
            })
            .collect();
        let mut worst = 1.0f32;
        for (v, view) in morph.views.iter_mut().enumerate() {
            let (old, new) = (&masks[v], &new_masks[v]);
            worst = worst.min(mask_iou(old, new));
            if let Some(frame) = view.frames.get_mut(f) {
                *frame = recolour(frame, old, new, size as usize);
            }
            if let Some(mask) = view.masks.get_mut(f) {
                *mask = image::GrayImage::from_fn(size, size, |x, y| {
                    image::Luma([if new[(y * size + x) as usize] { 255 } else { 0 }])
                });
            }
        }
        kept[f] = worst;
    }
    let report = ReconcileReport { grid, kept_iou_min: kept };
    if let Some(s) = morph.settings.as_object_mut() {
        s.insert("multiview_kept_iou_min".into(), serde_json::to_value(&report.kept_iou_min).unwrap_or_default());
    }
    Ok(Some(report))
}

/// `frame` with its colours kept where both masks hold, carried outward (each new pixel the
/// mean of its already-coloured 4-neighbours, ring by ring) where only the new mask does, and
/// black outside the new mask.
fn recolour(frame: &image::RgbaImage, old: &[bool], new: &[bool], size: usize) -> image::RgbaImage {
    let mut colour: Vec<Option<[f32; 3]>> = (0..size * size)
        .map(|i| {
            (old[i] && new[i]).then(|| {
                let p = frame.get_pixel((i % size) as u32, (i / size) as u32).0;
                [p[0] as f32, p[1] as f32, p[2] as f32]
            })
        })
        .collect();
    let mut open: Vec<usize> = (0..size * size).filter(|&i| new[i] && colour[i].is_none()).collect();
    while !open.is_empty() {
        let mut filled = Vec::new();
        let mut still = Vec::new();
        for &i in &open {
            let (x, y) = (i % size, i / size);
            let mut sum = [0.0f32; 3];
            let mut k = 0.0f32;
            let mut add = |j: usize| {
                if let Some(c) = colour[j] {
                    for (s, v) in sum.iter_mut().zip(c) {
                        *s += v;
                    }
                    k += 1.0;
                }
            };
            if x > 0 {
                add(i - 1);
            }
            if x + 1 < size {
                add(i + 1);
            }
            if y > 0 {
                add(i - size);
            }
            if y + 1 < size {
                add(i + size);
            }
            if k > 0.0 { filled.push((i, sum.map(|s| s / k))) } else { still.push(i) }
        }
        if filled.is_empty() {
            // A new piece with no old colour anywhere near: the frame's mean colour.
            let (mut sum, mut k) = ([0.0f32; 3], 0.0f32);
            for c in colour.iter().flatten() {
                for (s, v) in sum.iter_mut().zip(c) {
                    *s += v;
                }
                k += 1.0;
            }
            let mean = if k > 0.0 { sum.map(|s| s / k) } else { [128.0; 3] };
            for &i in &still {
                colour[i] = Some(mean);
            }
            break;
        }
        for (i, c) in filled {
            colour[i] = Some(c);
        }
        open = still;
    }
    image::RgbaImage::from_fn(size as u32, size as u32, |x, y| {
        let i = y as usize * size + x as usize;
        match colour[i].filter(|_| new[i]) {
            Some(c) => image::Rgba([c[0].round() as u8, c[1].round() as u8, c[2].round() as u8, 255]),
            None => image::Rgba([0, 0, 0, 255]),
        }
    })
}

//! The classical morpher: dense correspondence in both directions ([`super::flow2d`]), then one
//! in-between per alpha. The default *coherent* blend makes that in-between a single shape:
//! both flows are inverted at the in-between frame and merged into one map (each trusted where
//! it is consistent and where its inversion converged), the silhouette is the zero set of the two
//! signed distances interpolated along that map, and the colour is taken from both images along
//! the same map. The older *splat* blend (both images forward-splatted along their own flows and
//! averaged) is kept for comparison: where the flows disagree it shows both shapes as ghosts.
//! Deterministic; views run in parallel.

use super::flow2d::{
    FlowField, FlowParams, bilinear, estimate_flow, features, fill_inconsistent, foreground, inconsistent,
    invertible_inverse, signed_distance, silhouette_affine,
};
use super::{MorphError, MorphFrames, Morpher, ViewPair};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};

/// How the in-between frame is composed from the two flows.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Blend {
    /// One map for the frame; the silhouette interpolated as a shape (signed distances).
    #[default]
    Coherent,
    /// Both images forward-splatted along their own flows and averaged (the first morpher).
    Splat,
}

/// What the classical morpher runs with (all of it recorded in morph.json).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct ClassicalMorpher {
    #[serde(flatten)]
    pub params: FlowParams,
    pub blend: Blend,
    /// Mask pieces smaller than this share of the largest piece are dropped (the silhouette of
    /// one connected surface is connected; 0 keeps every piece).
    pub min_component: f32,
}

impl Default for ClassicalMorpher {
    fn default() -> Self {
        ClassicalMorpher { params: FlowParams::default(), blend: Blend::Coherent, min_component: 0.02 }
    }
}

/// Both directions' flows of one view pair, made consistent, and where each was not.
pub(crate) struct PairFlows {
    pub ab: FlowField,
    pub ba: FlowField,
    pub bad_ab: Vec<bool>,
    pub bad_ba: Vec<bool>,
}

/// Both directions' flows of one view pair, made consistent.
pub(crate) fn pair_flows(
    a: &image::RgbaImage,
    b: &image::RgbaImage,
    params: &FlowParams,
    cancel: &AtomicBool,
) -> Option<PairFlows> {
    let (ma, mb) = (foreground(a), foreground(b));
    let (fa, fb) = (features(a, &ma, params.edge_is_boundary), features(b, &mb, params.edge_is_boundary));
    let start = if params.affine_start { silhouette_affine(&fa, &fb, &ma, &mb) } else { None };
    let back = start.as_ref().and_then(invertible_inverse);
    let mut ab = estimate_flow(&fa, &fb, params, start.as_ref(), cancel)?;
    let mut ba = estimate_flow(&fb, &fa, params, back.as_ref(), cancel)?;
    let bad_ab = inconsistent(&ab, &ba, params);
    let bad_ba = inconsistent(&ba, &ab, params);
    fill_inconsistent(&mut ab, &bad_ab, 60);
    fill_inconsistent(&mut ba, &bad_ba, 60);
    Some(PairFlows { ab, ba, bad_ab, bad_ba })
}

/// Each pixel of `img` (and its mask value) pushed `t` of the way along `flow`, spread
/// bilinearly: accumulated colour x weight, mask x weight, and weight per pixel.
fn splat(img: &image::RgbaImage, mask: &[bool], flow: &FlowField, t: f32, share: f32, acc: &mut [[f32; 5]]) {
    let (w, h) = (flow.width, flow.height);
    for y in 0..h {
        for x in 0..w {
            let i = y * w + x;
            let px = x as f32 + t * flow.u[i];
            let py = y as f32 + t * flow.v[i];
            let (x0, y0) = (px.floor(), py.floor());
            let (fx, fy) = (px - x0, py - y0);
            let c = img.get_pixel(x as u32, y as u32).0;
            let m = if mask[i] { 1.0 } else { 0.0 };
            for (dx, dy, wgt) in
                [(0, 0, (1.0 - fx) * (1.0 - fy)), (1, 0, fx * (1.0 - fy)), (0, 1, (1.0 - fx) * fy), (1, 1, fx * fy)]
            {
                let (tx, ty) = (x0 as i64 + dx, y0 as i64 + dy);
                if wgt <= 1e-6 || tx < 0 || ty < 0 || tx >= w as i64 || ty >= h as i64 {
                    continue;
                }
                let k = share * wgt;
                let a = &mut acc[ty as usize * w + tx as usize];
                a[0] += k * c[0] as f32;
                a[1] += k * c[1] as f32;
                a[2] += k * c[2] as f32;
                a[3] += k * m;
                a[4] += k;
            }
        }
    }
}

/// The splat blend's in-between image at `alpha` and its mask: both images forward-splatted
/// along their own flows and averaged.
fn splat_blend_at(
    a: &image::RgbaImage,
    b: &image::RgbaImage,
    ab: &FlowField,
    ba: &FlowField,
    alpha: f32,
) -> (image::RgbaImage, image::GrayImage) {
    let (w, h) = (ab.width, ab.height);
    let (ma, mb) = (foreground(a), foreground(b));
    let mut acc = vec![[0.0f32; 5]; w * h];
    splat(a, &ma, ab, alpha, 1.0 - alpha, &mut acc);
    splat(b, &mb, ba, 1.0 - alpha, alpha, &mut acc);
    // Holes (stretched regions) take their neighbours' average until none is left.
    let mut filled: Vec<Option<[f32; 4]>> =
        acc.iter().map(|a| (a[4] > 1e-3).then(|| [a[0] / a[4], a[1] / a[4], a[2] / a[4], a[3] / a[4]])).collect();
    for _ in 0..(w + h) {
        let holes: Vec<usize> = (0..w * h).filter(|&i| filled[i].is_none()).collect();
        if holes.is_empty() {
            break;
        }
        let mut updates = Vec::new();
        for &i in &holes {
            let (x, y) = (i % w, i / w);
            let mut s = [0.0f32; 4];
            let mut n = 0.0;
            for (nx, ny) in [(x.wrapping_sub(1), y), (x + 1, y), (x, y.wrapping_sub(1)), (x, y + 1)] {
                if nx < w
                    && ny < h
                    && let Some(v) = filled[ny * w + nx]
                {
                    for k in 0..4 {
                        s[k] += v[k];
                    }
                    n += 1.0;
                }
            }
            if n > 0.0 {
                updates.push((i, s.map(|v| v / n)));
            }
        }
        if updates.is_empty() {
            break;
        }
        for (i, v) in updates {
            filled[i] = Some(v);
        }
    }
    let mut img = image::RgbaImage::new(w as u32, h as u32);
    let mut mask = image::GrayImage::new(w as u32, h as u32);
    for (i, v) in filled.iter().enumerate() {
        let v = v.unwrap_or([0.0; 4]);
        let on = v[3] > 0.5;
        // Outside the mask the image is the background, as the renders are.
        let rgb = if on { [v[0], v[1], v[2]].map(|c| c.round().clamp(0.0, 255.0) as u8) } else { [0, 0, 0] };
        img.put_pixel((i % w) as u32, (i / w) as u32, image::Rgba([rgb[0], rgb[1], rgb[2], 255]));
        mask.put_pixel((i % w) as u32, (i / w) as u32, image::Luma([if on { 255 } else { 0 }]));
    }
    (img, mask)
}

/// One image's planes for the coherent blend: its silhouette's signed distance, and its colours
/// carried outward past the silhouette (each outside pixel takes the colour of an interior pixel
/// it is reached from by breadth-first growth), so a sample that lands just outside the shape
/// still has the shape's colour rather than the background's.
pub(crate) struct ShapePlanes {
    pub width: usize,
    pub height: usize,
    pub sdf: Vec<f32>,
    pub rgb: [Vec<f32>; 3],
}

impl ShapePlanes {
    pub fn new(img: &image::RgbaImage, edge_is_boundary: bool) -> ShapePlanes {
        let (w, h) = (img.width() as usize, img.height() as usize);
        let mask = foreground(img);
        let sdf = signed_distance(&mask, w, h, edge_is_boundary);
        let mut rgb = [vec![0.0f32; w * h], vec![0.0f32; w * h], vec![0.0f32; w * h]];
        let mut done = vec![false; w * h];
        let mut queue = std::collections::VecDeque::new();
        // Seeds: pixels a pixel inside the silhouette, so the antialiased (darkened) rim is
        // recoloured from the interior too; a silhouette too thin for that seeds with all of it.
        let interior: Vec<usize> = (0..w * h).filter(|&i| sdf[i] >= 1.0).collect();
        let seeds = if interior.is_empty() { (0..w * h).filter(|&i| mask[i]).collect() } else { interior };
        let c = img.as_raw();
        for i in seeds {
            for k in 0..3 {
                rgb[k][i] = c[4 * i + k] as f32;
            }
            done[i] = true;
            queue.push_back(i);
        }
        while let Some(i) = queue.pop_front() {
            let (x, y) = ((i % w) as isize, (i / w) as isize);
            for (dx, dy) in [(-1, 0), (1, 0), (0, -1), (0, 1), (-1, -1), (1, -1), (-1, 1), (1, 1)] {
                let (nx, ny) = (x + dx, y + dy);
                if nx < 0 || ny < 0 || nx >= w as isize || ny >= h as isize {
                    continue;
                }
                let j = ny as usize * w + nx as usize;
                if !done[j] {
                    done[j] = true;
                    for plane in rgb.iter_mut() {
                        plane[j] = plane[i];
                    }
                    queue.push_back(j);
                }
            }
        }
        ShapePlanes { width: w, height: h, sdf, rgb }
    }
}

/// The point x with x + share * flow(x) = p, by fixed-point iteration from p, and how far (pixels)
/// the last iterate still is from satisfying it.
fn invert_flow(flow: &FlowField, share: f32, px: f32, py: f32) -> (f32, f32, f32) {
    let (mut x, mut y) = (px, py);
    let mut best = (px, py, f32::INFINITY);
    for _ in 0..40 {
        let (u, v) = flow.sample(x, y);
        let (nx, ny) = (px - share * u, py - share * v);
        let residual = ((nx - x).powi(2) + (ny - y).powi(2)).sqrt();
        // Keep the best iterate: where the map folds the iteration can cycle instead of converge.
        if residual < best.2 {
            best = (x, y, residual);
        }
        if residual < 0.01 {
            break;
        }
        (x, y) = (nx, ny);
    }
    best
}

fn flag_at(flags: &[bool], w: usize, h: usize, x: f32, y: f32) -> bool {
    let xi = (x.round().max(0.0) as usize).min(w - 1);
    let yi = (y.round().max(0.0) as usize).min(h - 1);
    flags[yi * w + xi]
}

/// 8-connected pieces of a mask: a label per pixel (0 = off) and each piece's area (label k's
/// area at index k - 1).
pub fn mask_components(mask: &[bool], w: usize, h: usize) -> (Vec<u32>, Vec<usize>) {
    let mut labels = vec![0u32; w * h];
    let mut areas = Vec::new();
    let mut stack = Vec::new();
    for start in 0..w * h {
        if !mask[start] || labels[start] != 0 {
            continue;
        }
        let label = areas.len() as u32 + 1;
        labels[start] = label;
        stack.push(start);
        let mut area = 0;
        while let Some(i) = stack.pop() {
            area += 1;
            let (x, y) = ((i % w) as isize, (i / w) as isize);
            for dy in -1..=1 {
                for dx in -1..=1 {
                    let (nx, ny) = (x + dx, y + dy);
                    if nx < 0 || ny < 0 || nx >= w as isize || ny >= h as isize {
                        continue;
                    }
                    let j = ny as usize * w + nx as usize;
                    if mask[j] && labels[j] == 0 {
                        labels[j] = label;
                        stack.push(j);
                    }
                }
            }
        }
        areas.push(area);
    }
    (labels, areas)
}

/// Pieces smaller than `min_share` of the largest piece switched off.
pub fn drop_small_components(mask: &mut [bool], w: usize, h: usize, min_share: f32) {
    if min_share <= 0.0 {
        return;
    }
    let (labels, areas) = mask_components(mask, w, h);
    let largest = areas.iter().copied().max().unwrap_or(0) as f32;
    for (m, &l) in mask.iter_mut().zip(&labels) {
        if l > 0 && (areas[l as usize - 1] as f32) < min_share * largest {
            *m = false;
        }
    }
}

/// The coherent blend's in-between at `alpha`. Per pixel p of the frame, both flows are inverted
/// (the point of A that the forward flow carries to p at alpha, and the point of B that the
/// backward flow carries there) and their two A-to-B displacements merged into one, each weighted
/// by its side's share (1 - alpha, alpha) and by how far it can be trusted (its inversion
/// converged, its pixel passed the forward-backward check). Along that single map the two signed
/// distances are interpolated (the frame's silhouette is their zero set, so a correspondence that
/// is slightly off still gives one shape instead of two overlapping ones) and so are the colours.
fn coherent_blend_at(
    a: &ShapePlanes,
    b: &ShapePlanes,
    flows: &PairFlows,
    alpha: f32,
    min_component: f32,
) -> (image::RgbaImage, image::GrayImage) {
    let (w, h) = (a.width, a.height);
    let (ab, ba) = (&flows.ab, &flows.ba);
    let samples: Vec<(f32, [f32; 3])> = (0..w * h)
        .into_par_iter()
        .map(|i| {
            let (px, py) = ((i % w) as f32, (i / w) as f32);
            let (xa, ya, ra) = invert_flow(ab, alpha, px, py);
            let (ua, va) = ab.sample(xa, ya);
            let (xb, yb, rb) = invert_flow(ba, 1.0 - alpha, px, py);
            let (ub, vb) = ba.sample(xb, yb);
            let trust = |residual: f32, bad: bool| (if bad { 0.1 } else { 1.0 }) / (1.0 + residual * residual);
            let wa = (1.0 - alpha) * trust(ra, flag_at(&flows.bad_ab, w, h, xa, ya)) + 1e-6;
            let wb = alpha * trust(rb, flag_at(&flows.bad_ba, w, h, xb, yb)) + 1e-6;
            // The A-to-B displacement of the point passing through p: ab at its A end, -ba at its B end.
            let u = (wa * ua - wb * ub) / (wa + wb);
            let v = (wa * va - wb * vb) / (wa + wb);
            let (qax, qay) = (px - alpha * u, py - alpha * v);
            let (qbx, qby) = (px + (1.0 - alpha) * u, py + (1.0 - alpha) * v);
            let sdf = (1.0 - alpha) * bilinear(&a.sdf, w, h, qax, qay) + alpha * bilinear(&b.sdf, w, h, qbx, qby);
            let rgb = [0, 1, 2].map(|k| {
                (1.0 - alpha) * bilinear(&a.rgb[k], w, h, qax, qay) + alpha * bilinear(&b.rgb[k], w, h, qbx, qby)
            });
            (sdf, rgb)
        })
        .collect();
    let mut mask: Vec<bool> = samples.iter().map(|s| s.0 > 0.0).collect();
    drop_small_components(&mut mask, w, h, min_component);
    let mut img = image::RgbaImage::new(w as u32, h as u32);
    let mut out_mask = image::GrayImage::new(w as u32, h as u32);
    for (i, ((_, rgb), &on)) in samples.iter().zip(&mask).enumerate() {
        // Outside the mask the image is the background, as the renders are; inside, never so
        // dark that the frame's own foreground test would call it background.
        let c = if on { rgb.map(|c| c.round().clamp(0.0, 255.0) as u8) } else { [0, 0, 0] };
        let c = if on && (c[0] as u32 + c[1] as u32 + c[2] as u32) <= 6 { [3, 3, 3] } else { c };
        img.put_pixel((i % w) as u32, (i / w) as u32, image::Rgba([c[0], c[1], c[2], 255]));
        out_mask.put_pixel((i % w) as u32, (i / w) as u32, image::Luma([if on { 255 } else { 0 }]));
    }
    (img, out_mask)
}

impl ClassicalMorpher {
    /// The morpher before issue #28: the splat blend, silhouettes bounded by the background in
    /// the frame only, the flow started from zero.
    pub fn first_morpher() -> ClassicalMorpher {
        ClassicalMorpher {
            blend: Blend::Splat,
            params: FlowParams { edge_is_boundary: false, affine_start: false, ..FlowParams::default() },
            ..ClassicalMorpher::default()
        }
    }

    /// Every frame of one view pair at `alphas` (the ends are the renders themselves when their
    /// alphas are 0 and 1).
    pub fn morph_pair(&self, pair: &ViewPair, alphas: &[f32], cancel: &AtomicBool) -> Option<MorphFrames> {
        let flows = pair_flows(&pair.source, &pair.target, &self.params, cancel)?;
        let planes = match self.blend {
            Blend::Coherent => Some((
                ShapePlanes::new(&pair.source, self.params.edge_is_boundary),
                ShapePlanes::new(&pair.target, self.params.edge_is_boundary),
            )),
            Blend::Splat => None,
        };
        let last = alphas.len().saturating_sub(1);
        let mut frames = Vec::with_capacity(alphas.len());
        let mut masks = Vec::with_capacity(alphas.len());
        for (j, &alpha) in alphas.iter().enumerate() {
            let (img, mask) = if j == 0 && alpha == 0.0 {
                (pair.source.clone(), super::mask_of(&pair.source))
            } else if j == last && alpha == 1.0 {
                (pair.target.clone(), super::mask_of(&pair.target))
            } else if let Some((pa, pb)) = &planes {
                coherent_blend_at(pa, pb, &flows, alpha, self.min_component)
            } else {
                splat_blend_at(&pair.source, &pair.target, &flows.ab, &flows.ba, alpha)
            };
            frames.push(img);
            masks.push(mask);
        }
        Some(MorphFrames { camera: pair.camera, frames, masks })
    }
}

impl Morpher for ClassicalMorpher {
    fn name(&self) -> &'static str {
        "classical"
    }

    fn settings(&self) -> serde_json::Value {
        serde_json::to_value(self).unwrap_or_default()
    }

    fn morph(
        &self,
        pairs: &[ViewPair],
        alphas: &[f32],
        progress: &(dyn Fn(usize, usize) + Sync),
        cancel: &AtomicBool,
    ) -> Result<Vec<MorphFrames>, MorphError> {
        let done = AtomicUsize::new(0);
        let out: Vec<Option<MorphFrames>> = pairs
            .par_iter()
            .map(|pair| {
                if cancel.load(Ordering::Relaxed) {
                    return None;
                }
                let frames = self.morph_pair(pair, alphas, cancel)?;
                progress(done.fetch_add(1, Ordering::Relaxed) + 1, pairs.len());
                Some(frames)
            })
            .collect();
        if cancel.load(Ordering::Relaxed) {
            return Err(MorphError::Cancelled);
        }
        out.into_iter().map(|f| f.ok_or(MorphError::Cancelled)).collect()
    }
}

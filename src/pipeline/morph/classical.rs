//! The classical morpher: dense correspondence in both directions ([`super::flow2d`]), then for
//! each alpha both images are forward-splatted part of the way along their flows and blended,
//! so silhouettes and features move instead of fading. Deterministic; views run in parallel.

use super::flow2d::{FlowField, FlowParams, estimate_flow, features, fill_inconsistent, foreground, inconsistent};
use super::{MorphError, MorphFrames, Morpher, ViewPair};
use rayon::prelude::*;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};

#[derive(Clone, Copy, Debug, Default)]
pub struct ClassicalMorpher {
    pub params: FlowParams,
}

/// Both directions' flows of one view pair, made consistent.
pub fn pair_flows(a: &image::RgbaImage, b: &image::RgbaImage, params: &FlowParams, cancel: &AtomicBool) -> Option<(FlowField, FlowField)> {
    let (ma, mb) = (foreground(a), foreground(b));
    let (fa, fb) = (features(a, &ma), features(b, &mb));
    let mut ab = estimate_flow(&fa, &fb, params, cancel)?;
    let mut ba = estimate_flow(&fb, &fa, params, cancel)?;
    let bad_ab = inconsistent(&ab, &ba, params);
    let bad_ba = inconsistent(&ba, &ab, params);
    fill_inconsistent(&mut ab, &bad_ab, 60);
    fill_inconsistent(&mut ba, &bad_ba, 60);
    Some((ab, ba))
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
            for (dx, dy, wgt) in [(0, 0, (1.0 - fx) * (1.0 - fy)), (1, 0, fx * (1.0 - fy)), (0, 1, (1.0 - fx) * fy), (1, 1, fx * fy)] {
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

/// The in-between image at `alpha` and its mask.
pub fn blend_at(a: &image::RgbaImage, b: &image::RgbaImage, ab: &FlowField, ba: &FlowField, alpha: f32) -> (image::RgbaImage, image::GrayImage) {
    let (w, h) = (ab.width, ab.height);
    let (ma, mb) = (foreground(a), foreground(b));
    let mut acc = vec![[0.0f32; 5]; w * h];
    splat(a, &ma, ab, alpha, 1.0 - alpha, &mut acc);
    splat(b, &mb, ba, 1.0 - alpha, alpha, &mut acc);
    // Holes (stretched regions) take their neighbours' average until none is left.
    let mut filled: Vec<Option<[f32; 4]>> = acc.iter().map(|a| (a[4] > 1e-3).then(|| [a[0] / a[4], a[1] / a[4], a[2] / a[4], a[3] / a[4]])).collect();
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

impl Morpher for ClassicalMorpher {
    fn name(&self) -> &'static str {
        "classical"
    }

    fn settings(&self) -> serde_json::Value {
        serde_json::to_value(self.params).unwrap_or_default()
    }

    fn morph(&self, pairs: &[ViewPair], alphas: &[f32], progress: &(dyn Fn(usize, usize) + Sync), cancel: &AtomicBool) -> Result<Vec<MorphFrames>, MorphError> {
        let done = AtomicUsize::new(0);
        let out: Vec<Option<MorphFrames>> = pairs
            .par_iter()
            .map(|pair| {
                if cancel.load(Ordering::Relaxed) {
                    return None;
                }
                let (ab, ba) = pair_flows(&pair.source, &pair.target, &self.params, cancel)?;
                let last = alphas.len().saturating_sub(1);
                let mut frames = Vec::with_capacity(alphas.len());
                let mut masks = Vec::with_capacity(alphas.len());
                for (j, &alpha) in alphas.iter().enumerate() {
                    // The ends are the renders themselves, bit for bit.
                    let (img, mask) = if j == 0 && alpha == 0.0 {
                        (pair.source.clone(), super::mask_of(&pair.source))
                    } else if j == last && alpha == 1.0 {
                        (pair.target.clone(), super::mask_of(&pair.target))
                    } else {
                        blend_at(&pair.source, &pair.target, &ab, &ba, alpha)
                    };
                    frames.push(img);
                    masks.push(mask);
                }
                progress(done.fetch_add(1, Ordering::Relaxed) + 1, pairs.len());
                Some(MorphFrames { camera: pair.camera, frames, masks })
            })
            .collect();
        if cancel.load(Ordering::Relaxed) {
            return Err(MorphError::Cancelled);
        }
        out.into_iter().map(|f| f.ok_or(MorphError::Cancelled)).collect()
    }
}

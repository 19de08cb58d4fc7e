//! A differentiable tile-based Gaussian splatting rasteriser on the CPU (rayon over tiles).
//!
//! Forward: each Gaussian is projected with the EWA approximation (the Jacobian of the
//! perspective map at its mean), binned to 16×16 tiles, sorted by depth and composited front to
//! back. Backward: the exact gradient of that forward (alpha thresholds and the early stop are
//! treated as constants, as every 3DGS rasteriser does), walking each pixel's contributors back
//! to front from the final transmittance.

use crate::pipeline::views::ViewCamera;
use glam::{Mat3, Vec3};
use rayon::prelude::*;

pub(crate) const TILE: u32 = 16;
/// Composited alpha never exceeds this, so the backward pass can divide by 1 - alpha.
const ALPHA_MAX: f32 = 0.99;
/// Stop compositing a pixel when its transmittance falls below this.
const T_MIN: f32 = 1e-4;

/// One Gaussian as the rasteriser sees it (world space, activations applied).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Splat {
    pub mean: Vec3,
    /// Standard deviations along the Gaussian's own axes.
    pub scale: Vec3,
    /// World from Gaussian axes.
    pub rotation: Mat3,
    pub opacity: f32,
    pub color: Vec3,
}

/// dLoss/d(each input of a [`Splat`]); `rotation` is the gradient with respect to the matrix.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct SplatGrad {
    pub mean: Vec3,
    pub scale: Vec3,
    pub rotation: Mat3,
    pub opacity: f32,
    pub color: Vec3,
    /// dLoss/d(the projected centre, pixels): what 3DGS's densification accumulates.
    pub screen: [f32; 2],
}

#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RasterSettings {
    /// Contributions below this alpha are skipped (3DGS: 1/255).
    pub alpha_min: f32,
    /// Footprint radius in standard deviations.
    pub sigma_cutoff: f32,
    /// Gaussians nearer than this (camera z) are culled.
    pub near: f32,
    /// Added to the 2-D covariance's diagonal (pixels²): the anti-aliasing low-pass of 3DGS.
    pub dilation: f32,
    /// The transmittance at which a pixel's depth is taken: ½ gives the median depth; the
    /// cloud extraction may take it nearer the front. The CPU rasteriser's alone (the GPU one
    /// takes ½; the fit never changes it).
    pub depth_at: f32,
    /// Sum each pixel's depth distortion in the forward pass ([`RenderOutput::distortion`]), which
    /// [`backward_with_distortion`] needs: off unless a fit weighs that term, so a render that
    /// does not weigh it pays nothing for it (summed always, the forward of `srif bench --splats --quick`
    /// measured about a tenth slower, near its noise). CPU rasteriser only.
    pub track_distortion: bool,
}

impl Default for RasterSettings {
    fn default() -> Self {
        RasterSettings {
            alpha_min: 1.0 / 255.0,
            sigma_cutoff: 3.0,
            near: 0.2,
            dilation: 0.3,
            depth_at: 0.5,
            track_distortion: false,
        }
    }
}

/// A pinhole camera in OpenCV convention (+z forward, +y down), as the views stage records it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RasterCamera {
    pub camera_from_world: Mat3,
    pub translation: Vec3,
    pub focal: f32,
    pub cx: f32,
    pub cy: f32,
    pub width: u32,
    pub height: u32,
}

impl RasterCamera {
    /// The views stage's camera, rendered at `width`×`height` (focal scaled accordingly).
    pub fn from_view(cam: &ViewCamera, width: u32, height: u32) -> RasterCamera {
        let scaled = ViewCamera { width, height, ..*cam };
        let cam_from_world = scaled.world_from_camera_cv().inverse();
        RasterCamera {
            camera_from_world: Mat3::from_mat4(cam_from_world),
            translation: cam_from_world.w_axis.truncate(),
            focal: scaled.focal_px(),
            cx: 0.5 * width as f32,
            cy: 0.5 * height as f32,
            width,
            height,
        }
    }
    /// Pixel coordinates (x right, y down; pixel centres at +0.5) of a world point in front of
    /// the camera.
    pub fn project(&self, p: Vec3) -> Option<(f32, f32)> {
        let c = self.camera_from_world * p + self.translation;
        (c.z > 0.0).then(|| (self.focal * c.x / c.z + self.cx, self.focal * c.y / c.z + self.cy))
    }
    fn tan_half_fov(&self) -> (f32, f32) {
        (0.5 * self.width as f32 / self.focal, 0.5 * self.height as f32 / self.focal)
    }
}

/// A Gaussian after projection.
#[derive(Clone, Copy, Debug)]
struct Projected {
    center: [f32; 2],
    /// Inverse 2-D covariance (a, b, c): power = -½(a dx² + c dy²) - b dx dy.
    conic: [f32; 3],
    depth: f32,
    /// Tile rectangle [x0, x1) × [y0, y1).
    tiles: [u32; 4],
}

/// A render and what the backward pass needs of it.
pub struct RenderOutput {
    pub width: u32,
    pub height: u32,
    /// Row-major RGB (black background).
    pub color: Vec<[f32; 3]>,
    /// 1 - final transmittance.
    pub alpha: Vec<f32>,
    /// Camera z of the Gaussian at which transmittance first fell below ½ (0: never).
    pub median_depth: Vec<f32>,
    /// Index (into the rendered splats) of that Gaussian; `u32::MAX` where there is none.
    pub median_splat: Vec<u32>,
    /// Per pixel, the depth distortion of its contributors: Σᵢ Σⱼ wᵢ wⱼ |zᵢ - zⱼ| over their
    /// compositing weights w and camera depths z (2DGS's distortion loss, here on the depths of
    /// the Gaussians' centres): zero where one Gaussian, or one depth, makes the pixel. Empty
    /// unless [`RasterSettings::track_distortion`].
    pub distortion: Vec<f32>,
    /// Per pixel, Σ w z (what the distortion's backward pass needs besides the final alpha);
    /// empty unless tracked.
    depth_sum: Vec<f32>,
    final_t: Vec<f32>,
    /// Per pixel: how many entries of its tile's list it went through.
    last: Vec<u32>,
    /// Per tile: Gaussian indices, front to back.
    tile_lists: Vec<Vec<u32>>,
    projected: Vec<Option<Projected>>,
}

impl RenderOutput {
    /// How many Gaussians were in view.
    #[cfg(test)]
    pub(crate) fn visible(&self) -> usize {
        self.projected.iter().filter(|p| p.is_some()).count()
    }
    /// Whether Gaussian i was in view (projected in front of the camera, inside the frame).
    pub(crate) fn is_visible(&self, i: usize) -> bool {
        self.projected.get(i).is_some_and(|p| p.is_some())
    }
}

/// Rotation matrix entry R[i][j].
#[inline]
fn at(m: &Mat3, i: usize, j: usize) -> f32 {
    m.col(j)[i]
}

/// The projection Jacobian rows (2×3, in camera space) and their clamp flags.
struct Jacobian {
    r0: Vec3,
    r1: Vec3,
    ratio: [f32; 2],
    clamped: [bool; 2],
}

fn jacobian(cam: &RasterCamera, t: Vec3) -> Jacobian {
    let (tx, ty) = cam.tan_half_fov();
    // Like 3DGS, the Jacobian of Gaussians far outside the frustum uses a clamped direction,
    // which keeps their footprints bounded.
    let (limx, limy) = (1.3 * tx, 1.3 * ty);
    let (rx, ry) = (t.x / t.z, t.y / t.z);
    let ratio = [rx.clamp(-limx, limx), ry.clamp(-limy, limy)];
    let f = cam.focal;
    Jacobian {
        r0: Vec3::new(f / t.z, 0.0, -f * ratio[0] / t.z),
        r1: Vec3::new(0.0, f / t.z, -f * ratio[1] / t.z),
        ratio,
        clamped: [rx != ratio[0], ry != ratio[1]],
    }
}

fn covariance3(s: &Splat) -> Mat3 {
    let m = s.rotation * Mat3::from_diagonal(s.scale);
    m * m.transpose()
}

/// The EWA projection of one Gaussian, shared by the forward and the backward pass: its
/// camera-space mean, the Jacobian there, the rows of T = J W, its 3-D covariance and the
/// dilated 2-D covariance (x, y; y, z).
struct Footprint {
    t: Vec3,
    j: Jacobian,
    t0: Vec3,
    t1: Vec3,
    sigma: Mat3,
    x: f32,
    y: f32,
    z: f32,
}

fn footprint(cam: &RasterCamera, s: &Splat, settings: &RasterSettings) -> Footprint {
    let t = cam.camera_from_world * s.mean + cam.translation;
    let j = jacobian(cam, t);
    let wt = cam.camera_from_world.transpose();
    let (t0, t1) = (wt * j.r0, wt * j.r1);
    let sigma = covariance3(s);
    let (x, y, z) =
        (t0.dot(sigma * t0) + settings.dilation, t0.dot(sigma * t1), t1.dot(sigma * t1) + settings.dilation);
    Footprint { t, j, t0, t1, sigma, x, y, z }
}

fn project(cam: &RasterCamera, s: &Splat, settings: &RasterSettings) -> Option<Projected> {
    let Footprint { t, x, y, z, .. } = footprint(cam, s, settings);
    if t.z < settings.near || !t.is_finite() {
        return None;
    }
    let det = x * z - y * y;
    if det <= 0.0 || !det.is_finite() {
        return None;
    }
    let conic = [z / det, -y / det, x / det];
    let mid = 0.5 * (x + z);
    let lambda = mid + (mid * mid - det).max(0.1).sqrt();
    let radius = (settings.sigma_cutoff * lambda.sqrt()).ceil();
    let u = cam.focal * t.x / t.z + cam.cx;
    let v = cam.focal * t.y / t.z + cam.cy;
    let (tiles_x, tiles_y) = (cam.width.div_ceil(TILE) as f32, cam.height.div_ceil(TILE) as f32);
    let x0 = ((u - radius) / TILE as f32).floor().clamp(0.0, tiles_x) as u32;
    let x1 = ((u + radius) / TILE as f32).ceil().clamp(0.0, tiles_x) as u32;
    let y0 = ((v - radius) / TILE as f32).floor().clamp(0.0, tiles_y) as u32;
    let y1 = ((v + radius) / TILE as f32).ceil().clamp(0.0, tiles_y) as u32;
    if x0 >= x1 || y0 >= y1 {
        return None;
    }
    Some(Projected { center: [u, v], conic, depth: t.z, tiles: [x0, x1, y0, y1] })
}

/// What the per-pixel loops read of one Gaussian, packed per tile so they walk memory in order.
#[derive(Clone, Copy)]
struct Packed {
    cx: f32,
    cy: f32,
    a: f32,
    b: f32,
    c: f32,
    opacity: f32,
    /// Below this power the alpha is under `alpha_min`: skipped without an exp.
    power_min: f32,
    depth: f32,
    color: Vec3,
}

fn pack(
    list: &[u32],
    projected: &[Option<Projected>],
    splats: &[Splat],
    settings: &RasterSettings,
) -> Vec<Option<Packed>> {
    list.iter()
        .map(|&gi| {
            let p = projected[gi as usize].as_ref()?;
            let s = &splats[gi as usize];
            let power_min = if settings.alpha_min > 0.0 && s.opacity > 0.0 {
                (settings.alpha_min / s.opacity).ln()
            } else {
                f32::NEG_INFINITY
            };
            Some(Packed {
                cx: p.center[0],
                cy: p.center[1],
                a: p.conic[0],
                b: p.conic[1],
                c: p.conic[2],
                opacity: s.opacity,
                power_min,
                depth: p.depth,
                color: s.color,
            })
        })
        .collect()
}

#[inline]
fn packed_power(p: &Packed, px: f32, py: f32) -> (f32, f32, f32) {
    let dx = px - p.cx;
    let dy = py - p.cy;
    (-0.5 * (p.a * dx * dx + p.c * dy * dy) - p.b * dx * dy, dx, dy)
}

/// Project every Gaussian and list, per 16×16 tile, the ones whose footprint touches it,
/// nearest first (ties by index, so the order is the same on every run and device).
fn bin(cam: &RasterCamera, splats: &[Splat], settings: &RasterSettings) -> (Vec<Option<Projected>>, Vec<Vec<u32>>) {
    let projected: Vec<Option<Projected>> = splats.par_iter().map(|s| project(cam, s, settings)).collect();
    let tiles_x = cam.width.div_ceil(TILE);
    let tiles_y = cam.height.div_ceil(TILE);
    let mut binned: Vec<Vec<(f32, u32)>> = vec![Vec::new(); (tiles_x * tiles_y) as usize];
    for (i, p) in projected.iter().enumerate() {
        let Some(p) = p else { continue };
        for ty in p.tiles[2]..p.tiles[3] {
            for tx in p.tiles[0]..p.tiles[1] {
                binned[(ty * tiles_x + tx) as usize].push((p.depth, i as u32));
            }
        }
    }
    let tile_lists: Vec<Vec<u32>> = binned
        .into_par_iter()
        .map(|mut list| {
            list.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
            list.into_iter().map(|(_, i)| i).collect()
        })
        .collect();
    (projected, tile_lists)
}

/// One Gaussian as a compositing pass on another device reads it, twelve 32-bit words: centre
/// (x, y), conic (a, b, c), opacity, the power below which it is skipped, camera depth, colour
/// (r, g, b) and its index among the splats (as bits).
pub(crate) type CompositeEntry = [u32; 12];

/// What compositing needs, every tile's Gaussians nearest first: tile t's entries are
/// `entries[tile_start[t]..tile_start[t + 1]]`, tiles row-major, `tiles_x` to a row.
pub struct CompositeInputs {
    pub tiles_x: u32,
    pub tiles_y: u32,
    pub tile_start: Vec<u32>,
    pub entries: Vec<CompositeEntry>,
}

/// The forward pass up to compositing, as [`render`] does it (projection, the low-pass, culling,
/// binning, the depth sort, the alpha floor), flattened for a compositing pass elsewhere.
pub fn composite_inputs(cam: &RasterCamera, splats: &[Splat], settings: &RasterSettings) -> CompositeInputs {
    let (projected, tile_lists) = bin(cam, splats, settings);
    let mut tile_start = Vec::with_capacity(tile_lists.len() + 1);
    let mut entries = Vec::new();
    for list in &tile_lists {
        tile_start.push(entries.len() as u32);
        for (&gi, p) in list.iter().zip(pack(list, &projected, splats, settings)) {
            let Some(p) = p else { continue };
            // A device may not carry an infinity through a buffer: "never skipped" is a power
            // no Gaussian reaches.
            let power_min = if p.power_min.is_finite() { p.power_min } else { -1e30 };
            let words = [p.cx, p.cy, p.a, p.b, p.c, p.opacity, power_min, p.depth, p.color.x, p.color.y, p.color.z];
            let mut entry = [0u32; 12];
            for (e, w) in entry.iter_mut().zip(words) {
                *e = w.to_bits();
            }
            entry[11] = gi;
            entries.push(entry);
        }
    }
    tile_start.push(entries.len() as u32);
    CompositeInputs { tiles_x: cam.width.div_ceil(TILE), tiles_y: cam.height.div_ceil(TILE), tile_start, entries }
}

/// Render `splats` from `cam`.
pub fn render(cam: &RasterCamera, splats: &[Splat], settings: &RasterSettings) -> RenderOutput {
    let (projected, tile_lists) = bin(cam, splats, settings);
    let tiles_x = cam.width.div_ceil(TILE);
    let (w, h) = (cam.width as usize, cam.height as usize);
    /// One pixel: its index, colour, final transmittance, (median depth, median Gaussian),
    /// how many of its tile's entries it walked, and (Σ w z, the depth distortion).
    type PixelOut = (usize, [f32; 3], f32, (f32, u32), u32, (f32, f32));
    struct TileOut {
        pixels: Vec<PixelOut>,
    }
    let per_tile: Vec<TileOut> = tile_lists
        .par_iter()
        .enumerate()
        .map(|(tile, list)| {
            let (tx, ty) = (tile as u32 % tiles_x, tile as u32 / tiles_x);
            let mut pixels = Vec::with_capacity((TILE * TILE) as usize);
            let packed = pack(list, &projected, splats, settings);
            for y in ty * TILE..((ty + 1) * TILE).min(cam.height) {
                for x in tx * TILE..((tx + 1) * TILE).min(cam.width) {
                    let (px, py) = (x as f32 + 0.5, y as f32 + 0.5);
                    let mut t = 1.0f32;
                    let mut c = [0.0f32; 3];
                    let mut median = (0.0f32, u32::MAX);
                    let mut last = 0u32;
                    // Σ w and Σ w z of the contributors so far, and the distortion: each new
                    // contributor i (depths ascend) adds 2 wᵢ Σⱼ₍ⱼ₍ᵢ₎ wⱼ (zᵢ - zⱼ).
                    let (mut weight_sum, mut depth_sum, mut distortion) = (0.0f32, 0.0f32, 0.0f32);
                    for (k, p) in packed.iter().enumerate() {
                        let Some(p) = p else { continue };
                        let (power, _, _) = packed_power(p, px, py);
                        if power > 0.0 || power < p.power_min {
                            continue;
                        }
                        let alpha = (p.opacity * power.exp()).min(ALPHA_MAX);
                        let next_t = t * (1.0 - alpha);
                        if next_t < T_MIN {
                            break;
                        }
                        let weight = alpha * t;
                        c[0] += weight * p.color.x;
                        c[1] += weight * p.color.y;
                        c[2] += weight * p.color.z;
                        if t >= settings.depth_at && next_t < settings.depth_at {
                            median = (p.depth, list[k]);
                        }
                        if settings.track_distortion {
                            distortion += 2.0 * weight * (p.depth * weight_sum - depth_sum);
                            weight_sum += weight;
                            depth_sum += weight * p.depth;
                        }
                        t = next_t;
                        last = k as u32 + 1;
                    }
                    pixels.push((y as usize * w + x as usize, c, t, median, last, (depth_sum, distortion)));
                }
            }
            TileOut { pixels }
        })
        .collect();
    let mut out = RenderOutput {
        width: cam.width,
        height: cam.height,
        color: vec![[0.0; 3]; w * h],
        alpha: vec![0.0; w * h],
        median_depth: vec![0.0; w * h],
        median_splat: vec![u32::MAX; w * h],
        distortion: if settings.track_distortion { vec![0.0; w * h] } else { Vec::new() },
        depth_sum: if settings.track_distortion { vec![0.0; w * h] } else { Vec::new() },
        final_t: vec![1.0; w * h],
        last: vec![0; w * h],
        tile_lists,
        projected,
    };
    for tile in per_tile {
        for (i, c, t, m, last, (depth_sum, distortion)) in tile.pixels {
            out.color[i] = c;
            if settings.track_distortion {
                out.depth_sum[i] = depth_sum;
                out.distortion[i] = distortion;
            }
            out.alpha[i] = 1.0 - t;
            out.final_t[i] = t;
            (out.median_depth[i], out.median_splat[i]) = m;
            out.last[i] = last;
        }
    }
    out
}

/// Gradients in image space of one Gaussian: centre, conic, opacity, colour, camera depth.
#[derive(Clone, Copy, Default)]
struct Grad2d {
    center: [f32; 2],
    conic: [f32; 3],
    opacity: f32,
    color: Vec3,
    depth: f32,
}

/// Back-propagate dLoss/d(colour) and dLoss/d(alpha) per pixel to every Gaussian.
pub fn backward(
    cam: &RasterCamera,
    splats: &[Splat],
    settings: &RasterSettings,
    out: &RenderOutput,
    d_color: &[[f32; 3]],
    d_alpha: &[f32],
) -> Vec<SplatGrad> {
    backward_with_distortion(cam, splats, settings, out, d_color, d_alpha, 0.0)
}

/// [`backward`] of a loss that also holds `distortion` × Σ over pixels of
/// [`RenderOutput::distortion`]: the term pulls each pixel's contributors together in depth (its
/// gradient moves their centres along the ray and their weights towards the dominant one), so
/// a surface is made by one thin layer of Gaussians rather than a shell. The render must have
/// tracked it ([`RasterSettings::track_distortion`]) for a weight other than 0.
pub(crate) fn backward_with_distortion(
    cam: &RasterCamera,
    splats: &[Splat],
    settings: &RasterSettings,
    out: &RenderOutput,
    d_color: &[[f32; 3]],
    d_alpha: &[f32],
    distortion: f32,
) -> Vec<SplatGrad> {
    debug_assert!(
        distortion == 0.0 || !out.depth_sum.is_empty(),
        "a distortion weight on a render that did not track it"
    );
    // A render that did not track the distortion has no sums to read: the term is left out.
    let distortion = if out.depth_sum.is_empty() { 0.0 } else { distortion };
    let tiles_x = cam.width.div_ceil(TILE);
    let w = cam.width as usize;
    // Per tile: a gradient for each entry of its list, summed per Gaussian afterwards.
    let per_tile: Vec<Vec<Grad2d>> = out
        .tile_lists
        .par_iter()
        .enumerate()
        .map(|(tile, list)| {
            let mut grads = vec![Grad2d::default(); list.len()];
            if list.is_empty() {
                return grads;
            }
            let (tx, ty) = (tile as u32 % tiles_x, tile as u32 / tiles_x);
            let packed = pack(list, &out.projected, splats, settings);
            for y in ty * TILE..((ty + 1) * TILE).min(cam.height) {
                for x in tx * TILE..((tx + 1) * TILE).min(cam.width) {
                    let pix = y as usize * w + x as usize;
                    let (px, py) = (x as f32 + 0.5, y as f32 + 0.5);
                    let dc = Vec3::from(d_color[pix]);
                    let da = d_alpha[pix];
                    let t_final = out.final_t[pix];
                    let mut t = t_final;
                    // Σ over contributors behind the current one of colour × weight.
                    let mut behind = Vec3::ZERO;
                    // The distortion's sums over the contributors behind: Σ w, Σ w z, and
                    // Σ (dL/dw) w (what a weight's change does to those behind it, as `behind`
                    // does for colour). Those in front follow from the forward's totals.
                    let front_weight_total = 1.0 - t_final;
                    let front_depth_total = out.depth_sum.get(pix).copied().unwrap_or(0.0);
                    let (mut w_behind, mut wz_behind, mut gw_behind) = (0.0f32, 0.0f32, 0.0f32);
                    for k in (0..out.last[pix] as usize).rev() {
                        let Some(p) = &packed[k] else { continue };
                        let (power, dx, dy) = packed_power(p, px, py);
                        if power > 0.0 || power < p.power_min {
                            continue;
                        }
                        let g = power.exp();
                        let raw = p.opacity * g;
                        let alpha = raw.min(ALPHA_MAX);
                        t /= 1.0 - alpha;
                        let weight = alpha * t;
                        grads[k].color += dc * weight;
                        let mut d_alpha_k = dc.dot(p.color * t - behind / (1.0 - alpha)) + da * t_final / (1.0 - alpha);
                        behind += p.color * weight;
                        if distortion != 0.0 {
                            let z = p.depth;
                            let w_front = front_weight_total - w_behind - weight;
                            let wz_front = front_depth_total - wz_behind - weight * z;
                            // dL/dwₖ = 2 Σⱼ wⱼ |zₖ - zⱼ|, split into the ones in front and behind.
                            let d_weight = 2.0 * (z * w_front - wz_front + wz_behind - z * w_behind);
                            d_alpha_k += distortion * (d_weight * t - gw_behind / (1.0 - alpha));
                            grads[k].depth += distortion * 2.0 * weight * (w_front - w_behind);
                            w_behind += weight;
                            wz_behind += weight * z;
                            gw_behind += d_weight * weight;
                        }
                        let entry = &mut grads[k];
                        if raw >= ALPHA_MAX {
                            continue;
                        }
                        entry.opacity += d_alpha_k * g;
                        let d_power = d_alpha_k * p.opacity * g;
                        let (a, b, c) = (p.a, p.b, p.c);
                        entry.center[0] += d_power * (a * dx + b * dy);
                        entry.center[1] += d_power * (b * dx + c * dy);
                        entry.conic[0] += d_power * (-0.5 * dx * dx);
                        entry.conic[1] += d_power * (-dx * dy);
                        entry.conic[2] += d_power * (-0.5 * dy * dy);
                    }
                }
            }
            grads
        })
        .collect();
    let mut sums = vec![Grad2d::default(); splats.len()];
    for (list, grads) in out.tile_lists.iter().zip(&per_tile) {
        for (&gi, g) in list.iter().zip(grads) {
            let s = &mut sums[gi as usize];
            s.center[0] += g.center[0];
            s.center[1] += g.center[1];
            for k in 0..3 {
                s.conic[k] += g.conic[k];
            }
            s.opacity += g.opacity;
            s.color += g.color;
            s.depth += g.depth;
        }
    }
    splats
        .par_iter()
        .zip(sums.par_iter())
        .zip(out.projected.par_iter())
        .map(|((s, g), p)| match p {
            Some(_) => backward_projection(cam, s, settings, g),
            None => SplatGrad::default(),
        })
        .collect()
}

/// The image-space gradient of one tile entry as another device returns it: centre (x, y), conic
/// (a, b, c), opacity, colour (r, g, b), in [`CompositeInputs::entries`]' order.
pub(crate) type EntryGrad = [f32; 9];

/// The backward pass's last part, from every tile entry's image-space gradient (what the
/// per-pixel walk of [`backward`] sums per entry) to each Gaussian's parameters: the entries of
/// one Gaussian summed, then through its EWA projection.
pub(crate) fn backward_from_entries(
    cam: &RasterCamera,
    splats: &[Splat],
    settings: &RasterSettings,
    inputs: &CompositeInputs,
    entry_grads: &[EntryGrad],
) -> Vec<SplatGrad> {
    let mut sums = vec![Grad2d::default(); splats.len()];
    let mut seen = vec![false; splats.len()];
    for (e, g) in inputs.entries.iter().zip(entry_grads) {
        let gi = e[11] as usize;
        let Some(s) = sums.get_mut(gi) else { continue };
        seen[gi] = true;
        s.center[0] += g[0];
        s.center[1] += g[1];
        for k in 0..3 {
            s.conic[k] += g[2 + k];
        }
        s.opacity += g[5];
        s.color += Vec3::new(g[6], g[7], g[8]);
    }
    splats
        .par_iter()
        .zip(sums.par_iter())
        .zip(seen.par_iter())
        .map(|((s, g), &seen)| if seen { backward_projection(cam, s, settings, g) } else { SplatGrad::default() })
        .collect()
}

/// From image-space gradients to the Gaussian's parameters, through the EWA projection.
fn backward_projection(cam: &RasterCamera, s: &Splat, settings: &RasterSettings, g: &Grad2d) -> SplatGrad {
    let w = cam.camera_from_world;
    let wt = w.transpose();
    let Footprint { t, j, t0, t1, sigma, x, y, z } = footprint(cam, s, settings);
    let det = x * z - y * y;
    let (qa, qb, qc) = (z / det, -y / det, x / det);
    // Conic gradient as a symmetric matrix (b appears twice in dᵀQd), then dΣ2 = -Q dQ Q.
    let (ga, gb, gc) = (g.conic[0], 0.5 * g.conic[1], g.conic[2]);
    // Q G
    let m00 = qa * ga + qb * gb;
    let m01 = qa * gb + qb * gc;
    let m10 = qb * ga + qc * gb;
    let m11 = qb * gb + qc * gc;
    // -(Q G) Q
    let s00 = -(m00 * qa + m01 * qb);
    let s01 = -(m00 * qb + m01 * qc);
    let s11 = -(m10 * qb + m11 * qc);
    // dΣ3 = Tᵀ M T; dT rows = 2 (M T Σ3).
    let d_sigma3 = s00 * outer(t0, t0) + s01 * (outer(t0, t1) + outer(t1, t0)) + s11 * outer(t1, t1);
    let d_t0 = 2.0 * (s00 * (sigma * t0) + s01 * (sigma * t1));
    let d_t1 = 2.0 * (s01 * (sigma * t0) + s11 * (sigma * t1));
    // T rows = Wᵀ J rows, so dJ row = W dT row.
    let d_j0 = w * d_t0;
    let d_j1 = w * d_t1;
    let f = cam.focal;
    let mut d_cam = Vec3::ZERO;
    // J00 = f/z, J02 = -f·ratio_x/z (ratio_x = x/z unless clamped); same for row 1.
    d_cam.z += d_j0.x * (-f / (t.z * t.z)) + d_j1.y * (-f / (t.z * t.z));
    for (axis, d_j) in [(0usize, d_j0.z), (1usize, d_j1.z)] {
        if j.clamped[axis] {
            d_cam.z += d_j * f * j.ratio[axis] / (t.z * t.z);
        } else {
            let tc = if axis == 0 { t.x } else { t.y };
            d_cam[axis] += d_j * (-f / (t.z * t.z));
            d_cam.z += d_j * 2.0 * f * tc / (t.z * t.z * t.z);
        }
    }
    // The depth the distortion term reads is the centre's camera z.
    d_cam.z += g.depth;
    // Centre: u = f x/z + cx.
    d_cam.x += g.center[0] * f / t.z;
    d_cam.y += g.center[1] * f / t.z;
    d_cam.z += -(g.center[0] * f * t.x + g.center[1] * f * t.y) / (t.z * t.z);
    let d_mean = wt * d_cam;
    // Σ3 = M Mᵀ with M = R diag(s): dM = 2 dΣ3 M.
    let m = s.rotation * Mat3::from_diagonal(s.scale);
    let d_m = 2.0 * d_sigma3 * m;
    let mut d_scale = Vec3::ZERO;
    let mut cols = [Vec3::ZERO; 3];
    for k in 0..3 {
        d_scale[k] = d_m.col(k).dot(s.rotation.col(k));
        cols[k] = d_m.col(k) * s.scale[k];
    }
    SplatGrad {
        mean: d_mean,
        scale: d_scale,
        rotation: Mat3::from_cols(cols[0], cols[1], cols[2]),
        opacity: g.opacity,
        color: g.color,
        screen: g.center,
    }
}

fn outer(a: Vec3, b: Vec3) -> Mat3 {
    Mat3::from_cols(a * b.x, a * b.y, a * b.z)
}

/// Rotation matrix of a unit quaternion (w, x, y, z).
pub fn quat_to_mat(q: [f32; 4]) -> Mat3 {
    let [w, x, y, z] = q;
    Mat3::from_cols(
        Vec3::new(1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y + w * z), 2.0 * (x * z - w * y)),
        Vec3::new(2.0 * (x * y - w * z), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z + w * x)),
        Vec3::new(2.0 * (x * z + w * y), 2.0 * (y * z - w * x), 1.0 - 2.0 * (x * x + y * y)),
    )
}

/// dLoss/dq of [`quat_to_mat`] given dLoss/dR (q treated as unconstrained).
pub(crate) fn quat_to_mat_backward(q: [f32; 4], g: &Mat3) -> [f32; 4] {
    let [w, x, y, z] = q;
    let e = |i, j| at(g, i, j);
    [
        2.0 * (-z * e(0, 1) + y * e(0, 2) + z * e(1, 0) - x * e(1, 2) - y * e(2, 0) + x * e(2, 1)),
        2.0 * (y * e(0, 1) + z * e(0, 2) + y * e(1, 0) - 2.0 * x * e(1, 1) - w * e(1, 2) + z * e(2, 0) + w * e(2, 1)
            - 2.0 * x * e(2, 2)),
        2.0 * (-2.0 * y * e(0, 0) + x * e(0, 1) + w * e(0, 2) + x * e(1, 0) + z * e(1, 2) - w * e(2, 0) + z * e(2, 1)
            - 2.0 * y * e(2, 2)),
        2.0 * (-2.0 * z * e(0, 0) - w * e(0, 1) + x * e(0, 2) + w * e(1, 0) - 2.0 * z * e(1, 1)
            + y * e(1, 2)
            + x * e(2, 0)
            + y * e(2, 1)),
    ]
}

/// q / |q| (identity for a zero quaternion).
pub fn normalize_quat(q: [f32; 4]) -> [f32; 4] {
    let n = (q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]).sqrt();
    if n < 1e-12 { [1.0, 0.0, 0.0, 0.0] } else { [q[0] / n, q[1] / n, q[2] / n, q[3] / n] }
}

/// dLoss/d(raw) of q = raw/|raw| given dLoss/dq.
pub(crate) fn normalize_quat_backward(raw: [f32; 4], d_unit: [f32; 4]) -> [f32; 4] {
    let n = (raw[0] * raw[0] + raw[1] * raw[1] + raw[2] * raw[2] + raw[3] * raw[3]).sqrt().max(1e-12);
    let q = [raw[0] / n, raw[1] / n, raw[2] / n, raw[3] / n];
    let dot = q[0] * d_unit[0] + q[1] * d_unit[1] + q[2] * d_unit[2] + q[3] * d_unit[3];
    [
        (d_unit[0] - q[0] * dot) / n,
        (d_unit[1] - q[1] * dot) / n,
        (d_unit[2] - q[2] * dot) / n,
        (d_unit[3] - q[3] * dot) / n,
    ]
}

//! A differentiable tile-based Gaussian splatting rasteriser on the CPU (rayon over tiles).
//!
//! Forward: each Gaussian is projected with the EWA approximation (the Jacobian of the
//! perspective map at its mean), binned to 16×16 tiles, sorted by depth and composited front to
//! back. Backward: the exact gradient of that forward (alpha thresholds and the early stop are
//! treated as constants, as every 3DGS rasteriser does), walking each pixel's contributors back
//! to front from the final transmittance.

use crate::pipeline::views::ViewCamera;
use glam::{Mat3, Vec3, Vec4};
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
    /// [`power_floor`] of the Gaussian.
    power_min: f32,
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
    /// Per tile: the Gaussians that reach it, front to back.
    tiles: Vec<Vec<TileEntry>>,
    /// Per tile: where each of its entries contributed (what the backward pass replays).
    contributions: Vec<TileContributions>,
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
    Some(Projected { center: [u, v], conic, depth: t.z, tiles: [x0, x1, y0, y1], power_min: power_floor(s, settings) })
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

/// One tile's pixels: columns `x0..x1`, rows `y0..y1`.
#[derive(Clone, Copy)]
struct TileRect {
    x0: u32,
    x1: u32,
    y0: u32,
    y1: u32,
}

impl TileRect {
    fn of(cam: &RasterCamera, tile: usize) -> TileRect {
        let tiles_x = cam.width.div_ceil(TILE);
        let (tx, ty) = (tile as u32 % tiles_x, tile as u32 / tiles_x);
        TileRect {
            x0: tx * TILE,
            x1: ((tx + 1) * TILE).min(cam.width),
            y0: ty * TILE,
            y1: ((ty + 1) * TILE).min(cam.height),
        }
    }
    fn width(&self) -> usize {
        (self.x1 - self.x0) as usize
    }
    fn pixels(&self) -> usize {
        self.width() * (self.y1 - self.y0) as usize
    }
    /// Index of pixel (x, y) among the tile's, row-major.
    fn local(&self, x: u32, y: u32) -> usize {
        (y - self.y0) as usize * self.width() + (x - self.x0) as usize
    }
}

/// One entry of a tile's list as the compositing loops read it: which Gaussian, what the loops
/// read of it, and the part of the tile it can reach.
///
/// The binning lists a Gaussian on every tile its bounding square touches, and a pixel used to
/// test every entry of its tile until it was opaque: most of those tests were of Gaussians
/// whose ellipse is nowhere near the pixel (a profile of the fit: the compositing was most of
/// its time). The binning now lists a Gaussian only on the tiles it can reach
/// ([`tile_reach`]), each entry carries the rows, and per row the columns, where its alpha can
/// reach the floor, and the loops visit only those pixels, entry by entry, nearest first
/// forward and farthest first backward, so each pixel still meets its Gaussians in the same
/// order. The reach is a superset of the pixels the per-pixel test passes (computed in f64 with
/// a margin well above the f32 rounding of the per-pixel power), and that test still decides:
/// the render and its gradient keep their bits.
#[derive(Clone, Copy)]
struct TileEntry {
    /// Index of the Gaussian among the rendered splats.
    splat: u32,
    p: Packed,
    /// The quadratic form dᵀ conic d at or below which the per-pixel test can pass (power =
    /// -½ the form); infinite where every pixel must be tried.
    reach: f64,
    /// The tile's rows the entry can reach: `rows[0]..rows[1]`.
    rows: [u32; 2],
}

/// One pixel an entry contributed to in the forward pass: the pixel (row-major within its tile)
/// and the Gaussian's value there, exp(power).
#[derive(Clone, Copy)]
struct Contribution {
    pixel: u16,
    gaussian: f32,
}

/// A tile's contributions, entry by entry: entry j's are `list[start[j]..start[j + 1]]`, in
/// the order the forward met them (rows down, columns right). The backward pass replays them
/// back to front instead of testing every pixel an entry reaches again; the values are the
/// forward's own, so its gradient is the same bits.
struct TileContributions {
    start: Vec<u32>,
    list: Vec<Contribution>,
}

/// Below this power a Gaussian's alpha is under the floor: the per-pixel test skips it there
/// (no floor: -∞).
fn power_floor(s: &Splat, settings: &RasterSettings) -> f32 {
    if settings.alpha_min > 0.0 && s.opacity > 0.0 { (settings.alpha_min / s.opacity).ln() } else { f32::NEG_INFINITY }
}

/// Where in one tile a Gaussian (centre, conic, power floor) can pass the per-pixel test: the
/// bound on its quadratic form and the rows; `None` where it can reach no pixel of the tile.
fn tile_reach(center: [f32; 2], conic: [f32; 3], power_min: f32, rect: &TileRect) -> Option<(f64, [u32; 2])> {
    let (a, b, c) = (conic[0] as f64, conic[1] as f64, conic[2] as f64);
    let det = a * c - b * b;
    // No alpha floor, or a conic that is not positive definite (which projection never gives):
    // every pixel is tried, as before.
    if !(power_min.is_finite() && a > 0.0 && c > 0.0 && det > 0.0) {
        return Some((f64::INFINITY, [rect.y0, rect.y1]));
    }
    let (cx, cy) = (center[0] as f64, center[1] as f64);
    // The pixel centres span [x0 + ½, x1 - ½] × [y0 + ½, y1 - ½], offsets from the centre:
    let dx = [rect.x0 as f64 + 0.5 - cx, rect.x1 as f64 - 0.5 - cx];
    let dy = [rect.y0 as f64 + 0.5 - cy, rect.y1 as f64 - 0.5 - cy];
    // The largest magnitude the per-pixel sum's terms reach in the tile bounds its rounding.
    let (mx, my) = (dx[0].abs().max(dx[1].abs()), dy[0].abs().max(dy[1].abs()));
    let magnitude = a * mx * mx + c * my * my + 2.0 * b.abs() * mx * my;
    let margin = 0.01 + 1e-5 * magnitude;
    let reach = 2.0 * (margin - power_min as f64);
    if reach <= 0.0 {
        return None;
    }
    let form = |dx: f64, dy: f64| a * dx * dx + 2.0 * b * dx * dy + c * dy * dy;
    let inside = dx[0] <= 0.0 && dx[1] >= 0.0 && dy[0] <= 0.0 && dy[1] >= 0.0;
    if !inside {
        // With the centre outside, the (convex) form's least value over the rectangle is on an
        // edge: along each edge, its minimum clamped to the edge.
        let mut least = f64::INFINITY;
        for x in dx {
            least = least.min(form(x, (-b * x / c).clamp(dy[0], dy[1])));
        }
        for y in dy {
            least = least.min(form((-b * y / a).clamp(dx[0], dx[1]), y));
        }
        if least > reach {
            return None;
        }
    }
    // Over a row at dy the form's least value is dy² det / a.
    let dy_max = (a * reach / det).sqrt();
    let first = ceil_within(cy - dy_max - 0.5, rect.y0, rect.y1);
    let end = floor_within(cy + dy_max - 0.5, rect.y0, rect.y1 - 1) + 1;
    (first < end).then_some((reach, [first, end]))
}

/// The bits of `v` as an unsigned integer that orders as [`f32::total_cmp`] orders the floats.
fn ordered_bits(v: f32) -> u32 {
    let b = v.to_bits();
    if b >> 31 == 1 { !b } else { b | 0x8000_0000 }
}

/// ⌈v⌉ clamped to `lo..=hi` (without libm's `ceil`: this runs for every tile entry).
#[inline]
fn ceil_within(v: f64, lo: u32, hi: u32) -> u32 {
    // max before min: a NaN becomes `lo`.
    let v = v.max(lo as f64).min(hi as f64);
    let i = v as u32;
    if (i as f64) < v { i + 1 } else { i }
}

/// ⌊v⌋ clamped to `lo..=hi`.
#[inline]
fn floor_within(v: f64, lo: u32, hi: u32) -> u32 {
    v.max(lo as f64).min(hi as f64) as u32
}

impl TileEntry {
    /// The columns `x0..x1` of row `y` the entry can reach.
    #[inline]
    fn columns(&self, y: u32, rect: &TileRect) -> (u32, u32) {
        if !self.reach.is_finite() {
            return (rect.x0, rect.x1);
        }
        let p = &self.p;
        let (a, b, c) = (p.a as f64, p.b as f64, p.c as f64);
        let dy = y as f64 + 0.5 - p.cy as f64;
        // a dx² + 2 b dy dx + c dy² <= reach between the roots.
        let disc = a * self.reach - dy * dy * (a * c - b * b);
        if disc < 0.0 {
            return (rect.x0, rect.x0);
        }
        let root = disc.sqrt();
        let (lo, hi) = ((-b * dy - root) / a, (-b * dy + root) / a);
        let first = ceil_within(p.cx as f64 + lo - 0.5, rect.x0, rect.x1);
        // A root left of the tile clamps to its first column; that column is then in reach
        // only if the other root is inside.
        if p.cx as f64 + hi - 0.5 < rect.x0 as f64 {
            return (rect.x0, rect.x0);
        }
        let end = floor_within(p.cx as f64 + hi - 0.5, rect.x0, rect.x1 - 1) + 1;
        (first, end.max(first))
    }
}

/// The Gaussian's power (log of its value) at offset (dx, dy) from its centre.
#[inline]
fn packed_power(p: &Packed, dx: f32, dy: f32) -> f32 {
    -0.5 * (p.a * dx * dx + p.c * dy * dy) - p.b * dx * dy
}

/// Pixel (x, y)'s centre less the Gaussian's: the one offset the forward tests and the backward
/// differentiates at, so the replayed gradient is taken where the forward was.
#[inline]
fn pixel_offset(p: &Packed, x: u32, y: u32) -> (f32, f32) {
    (x as f32 + 0.5 - p.cx, y as f32 + 0.5 - p.cy)
}

/// Project every Gaussian and list, per 16×16 tile, the ones that can reach its pixels
/// ([`tile_reach`]), nearest first (ties by index, so the order is the same on every run and
/// device).
fn bin(
    cam: &RasterCamera,
    splats: &[Splat],
    settings: &RasterSettings,
) -> (Vec<Option<Projected>>, Vec<Vec<TileEntry>>) {
    let projected: Vec<Option<Projected>> = splats.par_iter().map(|s| project(cam, s, settings)).collect();
    let tiles_x = cam.width.div_ceil(TILE);
    let tiles = (tiles_x * cam.height.div_ceil(TILE)) as usize;
    // Every (tile, Gaussian) pair in reach, then one sort by tile, depth and index (the key sort
    // of GPU rasterisers): both run on every core, where a per-tile push ran on one.
    // The key is the tile above the depth's bits (as `total_cmp` orders them), the index
    // breaks ties.
    type Pair = (u64, u32, f64, [u32; 2]);
    let mut pairs: Vec<Pair> = projected
        .par_iter()
        .enumerate()
        .flat_map_iter(|(i, p)| {
            p.iter().flat_map(move |p| {
                (p.tiles[2]..p.tiles[3]).flat_map(move |ty| {
                    (p.tiles[0]..p.tiles[1]).filter_map(move |tx| {
                        let tile = ty * tiles_x + tx;
                        let (reach, rows) =
                            tile_reach(p.center, p.conic, p.power_min, &TileRect::of(cam, tile as usize))?;
                        Some(((tile as u64) << 32 | ordered_bits(p.depth) as u64, i as u32, reach, rows))
                    })
                })
            })
        })
        .collect();
    pairs.par_sort_unstable_by_key(|pair| (pair.0, pair.1));
    let mut start = vec![0usize; tiles + 1];
    for pair in &pairs {
        start[(pair.0 >> 32) as usize + 1] += 1;
    }
    for t in 0..tiles {
        start[t + 1] += start[t];
    }
    let lists: Vec<Vec<TileEntry>> = (0..tiles)
        .into_par_iter()
        .map(|t| {
            pairs[start[t]..start[t + 1]]
                .iter()
                .filter_map(|&(_, i, reach, rows)| {
                    let p = projected[i as usize].as_ref()?;
                    let s = &splats[i as usize];
                    let packed = Packed {
                        cx: p.center[0],
                        cy: p.center[1],
                        a: p.conic[0],
                        b: p.conic[1],
                        c: p.conic[2],
                        opacity: s.opacity,
                        power_min: p.power_min,
                        depth: p.depth,
                        color: s.color,
                    };
                    Some(TileEntry { splat: i, p: packed, reach, rows })
                })
                .collect()
        })
        .collect();
    (projected, lists)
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
    let (_, tiles) = bin(cam, splats, settings);
    let mut tile_start = Vec::with_capacity(tiles.len() + 1);
    let mut entries = Vec::new();
    for list in &tiles {
        tile_start.push(entries.len() as u32);
        for &TileEntry { splat: gi, p, .. } in list {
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
    let (projected, tiles) = bin(cam, splats, settings);
    let (w, h) = (cam.width as usize, cam.height as usize);
    /// One pixel: its index, colour, final transmittance, (median depth, median Gaussian),
    /// and (Σ w z, the depth distortion).
    type PixelOut = (usize, [f32; 3], f32, (f32, u32), (f32, f32));
    struct TileOut {
        pixels: Vec<PixelOut>,
        contributions: TileContributions,
    }
    let per_tile: Vec<TileOut> = tiles
        .par_iter()
        .enumerate()
        .map(|(tile, entries)| {
            let rect = TileRect::of(cam, tile);
            let n = rect.pixels();
            let mut t = vec![1.0f32; n];
            let mut c = vec![[0.0f32; 3]; n];
            let mut median = vec![(0.0f32, u32::MAX); n];
            let mut done = vec![false; n];
            let mut contributions =
                TileContributions { start: Vec::with_capacity(entries.len() + 1), list: Vec::new() };
            // Σ w and Σ w z of each pixel's contributors so far, and its distortion: each new
            // contributor i (depths ascend) adds 2 wᵢ Σⱼ₍ⱼ₍ᵢ₎ wⱼ (zᵢ - zⱼ).
            let mut weight_sum = vec![0.0f32; n];
            let mut depth_sum = vec![0.0f32; n];
            let mut distortion = vec![0.0f32; n];
            let mut open = n;
            for e in entries {
                contributions.start.push(contributions.list.len() as u32);
                if open == 0 {
                    break;
                }
                let p = &e.p;
                for y in e.rows[0]..e.rows[1] {
                    let (x0, x1) = e.columns(y, &rect);
                    for x in x0..x1 {
                        let i = rect.local(x, y);
                        if done[i] {
                            continue;
                        }
                        let (dx, dy) = pixel_offset(p, x, y);
                        let power = packed_power(p, dx, dy);
                        if power > 0.0 || power < p.power_min {
                            continue;
                        }
                        let gaussian = power.exp();
                        let alpha = (p.opacity * gaussian).min(ALPHA_MAX);
                        let next_t = t[i] * (1.0 - alpha);
                        if next_t < T_MIN {
                            done[i] = true;
                            open -= 1;
                            continue;
                        }
                        let weight = alpha * t[i];
                        c[i][0] += weight * p.color.x;
                        c[i][1] += weight * p.color.y;
                        c[i][2] += weight * p.color.z;
                        if t[i] >= settings.depth_at && next_t < settings.depth_at {
                            median[i] = (p.depth, e.splat);
                        }
                        if settings.track_distortion {
                            distortion[i] += 2.0 * weight * (p.depth * weight_sum[i] - depth_sum[i]);
                            weight_sum[i] += weight;
                            depth_sum[i] += weight * p.depth;
                        }
                        t[i] = next_t;
                        contributions.list.push(Contribution { pixel: i as u16, gaussian });
                    }
                }
            }
            contributions.start.resize(entries.len() + 1, contributions.list.len() as u32);
            let mut pixels = Vec::with_capacity(n);
            for y in rect.y0..rect.y1 {
                for x in rect.x0..rect.x1 {
                    let i = rect.local(x, y);
                    pixels.push((y as usize * w + x as usize, c[i], t[i], median[i], (depth_sum[i], distortion[i])));
                }
            }
            TileOut { pixels, contributions }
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
        tiles,
        contributions: Vec::with_capacity(per_tile.len()),
        projected,
    };
    for tile in per_tile {
        out.contributions.push(tile.contributions);
        for (i, c, t, m, (depth_sum, distortion)) in tile.pixels {
            out.color[i] = c;
            if settings.track_distortion {
                out.depth_sum[i] = depth_sum;
                out.distortion[i] = distortion;
            }
            out.alpha[i] = 1.0 - t;
            out.final_t[i] = t;
            (out.median_depth[i], out.median_splat[i]) = m;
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
    let w = cam.width as usize;
    // Per tile: a gradient for each entry of its list, summed per Gaussian afterwards.
    let per_tile: Vec<Vec<Grad2d>> = out
        .tiles
        .par_iter()
        .enumerate()
        .map(|(tile, entries)| {
            let mut grads = vec![Grad2d::default(); entries.len()];
            if entries.is_empty() {
                return grads;
            }
            let rect = TileRect::of(cam, tile);
            let n = rect.pixels();
            let width = rect.width();
            let record = &out.contributions[tile];
            // Each pixel's walk, back to front from its final transmittance: its transmittance,
            // Σ over the contributors behind the current one of colour × weight, and the
            // distortion's sums over them: Σ w, Σ w z, and Σ (dL/dw) w (what a weight's change
            // does to those behind it, as `behind` does for colour). Those in front follow from
            // the forward's totals.
            let mut t = vec![0.0f32; n];
            for y in rect.y0..rect.y1 {
                for x in rect.x0..rect.x1 {
                    t[rect.local(x, y)] = out.final_t[y as usize * w + x as usize];
                }
            }
            let mut behind = vec![Vec3::ZERO; n];
            let mut w_behind = vec![0.0f32; n];
            let mut wz_behind = vec![0.0f32; n];
            let mut gw_behind = vec![0.0f32; n];
            for (k, e) in entries.iter().enumerate().rev() {
                let p = &e.p;
                let (first, end) = (record.start[k] as usize, record.start[k + 1] as usize);
                for &Contribution { pixel, gaussian: g } in &record.list[first..end] {
                    let i = pixel as usize;
                    let (x, y) = (rect.x0 + (i % width) as u32, rect.y0 + (i / width) as u32);
                    let (dx, dy) = pixel_offset(p, x, y);
                    let pix = y as usize * w + x as usize;
                    let dc = Vec3::from(d_color[pix]);
                    let da = d_alpha[pix];
                    let t_final = out.final_t[pix];
                    let raw = p.opacity * g;
                    let alpha = raw.min(ALPHA_MAX);
                    // The four divisions by 1 - alpha in one (each lane is its own IEEE division).
                    let over = Vec4::new(t[i], behind[i].x, behind[i].y, behind[i].z) / Vec4::splat(1.0 - alpha);
                    t[i] = over.x;
                    let behind_over = Vec3::new(over.y, over.z, over.w);
                    let weight = alpha * t[i];
                    grads[k].color += dc * weight;
                    let mut d_alpha_k = dc.dot(p.color * t[i] - behind_over) + da * t_final / (1.0 - alpha);
                    behind[i] += p.color * weight;
                    if distortion != 0.0 {
                        let z = p.depth;
                        let front_weight_total = 1.0 - t_final;
                        let front_depth_total = out.depth_sum.get(pix).copied().unwrap_or(0.0);
                        let w_front = front_weight_total - w_behind[i] - weight;
                        let wz_front = front_depth_total - wz_behind[i] - weight * z;
                        // dL/dwₖ = 2 Σⱼ wⱼ |zₖ - zⱼ|, split into the ones in front and behind.
                        let d_weight = 2.0 * (z * w_front - wz_front + wz_behind[i] - z * w_behind[i]);
                        d_alpha_k += distortion * (d_weight * t[i] - gw_behind[i] / (1.0 - alpha));
                        grads[k].depth += distortion * 2.0 * weight * (w_front - w_behind[i]);
                        w_behind[i] += weight;
                        wz_behind[i] += weight * z;
                        gw_behind[i] += d_weight * weight;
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
            grads
        })
        .collect();
    let mut sums = vec![Grad2d::default(); splats.len()];
    for (entries, grads) in out.tiles.iter().zip(&per_tile) {
        for (e, g) in entries.iter().zip(grads) {
            let s = &mut sums[e.splat as usize];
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pipeline::flow::net::SeededRng;
    use crate::pipeline::views::ViewCamera;

    /// Many Gaussians of every shape the fit makes: round and needle-thin, faint (some under the
    /// alpha floor, one transparent) and opaque, inside the frame and across its edges.
    fn crowd(n: usize) -> Vec<Splat> {
        let mut rng = SeededRng::new(11);
        (0..n)
            .map(|i| {
                let q = normalize_quat([rng.uniform(1.0), rng.uniform(1.0), rng.uniform(1.0), rng.uniform(1.0)]);
                let thin = if i % 3 == 0 { 0.02 } else { 1.0 };
                let base = 0.01 + 0.08 * rng.next_f32();
                Splat {
                    mean: Vec3::new(rng.uniform(0.5), rng.uniform(0.4), rng.uniform(0.4)),
                    scale: Vec3::new(base, base * (0.3 + rng.next_f32()), base * thin),
                    rotation: quat_to_mat(q),
                    opacity: match i % 7 {
                        0 => 0.002,
                        1 if i == 1 => 0.0,
                        _ => rng.next_f32(),
                    },
                    color: Vec3::new(rng.next_f32(), rng.next_f32(), rng.next_f32()),
                }
            })
            .collect()
    }

    /// Compositing as it was before the reach: every pixel tests, front to back, every Gaussian
    /// whose bounding square touches its tile. Returns the colour, final transmittance and median
    /// (depth, Gaussian) of each pixel, and its contributors front to back, which the reference
    /// backward walks.
    #[allow(clippy::type_complexity)]
    fn every_pixel_every_entry(
        cam: &RasterCamera,
        splats: &[Splat],
        settings: &RasterSettings,
    ) -> (Vec<[f32; 3]>, Vec<f32>, Vec<(f32, u32)>, Vec<Vec<usize>>) {
        let projected: Vec<Option<Projected>> = splats.iter().map(|s| project(cam, s, settings)).collect();
        let n = (cam.width * cam.height) as usize;
        let (mut color, mut final_t, mut median, mut contributors) =
            (vec![[0.0f32; 3]; n], vec![1.0f32; n], vec![(0.0f32, u32::MAX); n], vec![Vec::new(); n]);
        for y in 0..cam.height {
            for x in 0..cam.width {
                let (tx, ty) = (x / TILE, y / TILE);
                let mut list: Vec<usize> = (0..splats.len())
                    .filter(|&i| {
                        projected[i].as_ref().is_some_and(|p| {
                            (p.tiles[0]..p.tiles[1]).contains(&tx) && (p.tiles[2]..p.tiles[3]).contains(&ty)
                        })
                    })
                    .collect();
                list.sort_by(|&a, &b| {
                    let (pa, pb) = (projected[a].unwrap(), projected[b].unwrap());
                    pa.depth.total_cmp(&pb.depth).then(a.cmp(&b))
                });
                let pix = (y * cam.width + x) as usize;
                let (px, py) = (x as f32 + 0.5, y as f32 + 0.5);
                let mut t = 1.0f32;
                for i in list {
                    let p = projected[i].unwrap();
                    let (dx, dy) = (px - p.center[0], py - p.center[1]);
                    let power = -0.5 * (p.conic[0] * dx * dx + p.conic[2] * dy * dy) - p.conic[1] * dx * dy;
                    if power > 0.0 || power < power_floor(&splats[i], settings) {
                        continue;
                    }
                    let alpha = (splats[i].opacity * power.exp()).min(ALPHA_MAX);
                    let next_t = t * (1.0 - alpha);
                    if next_t < T_MIN {
                        break;
                    }
                    let weight = alpha * t;
                    for c in 0..3 {
                        color[pix][c] += weight * splats[i].color[c];
                    }
                    if t >= settings.depth_at && next_t < settings.depth_at {
                        median[pix] = (p.depth, i as u32);
                    }
                    contributors[pix].push(i);
                    t = next_t;
                }
                final_t[pix] = t;
            }
        }
        (color, final_t, median, contributors)
    }

    #[test]
    fn depth_keys_order_as_total_cmp_does() {
        let values = [f32::NEG_INFINITY, -3.5, -1e-30, -0.0, 0.0, 1e-30, 0.2, 0.2000001, 7.0, f32::INFINITY];
        for a in values {
            for b in values {
                assert_eq!(ordered_bits(a).cmp(&ordered_bits(b)), a.total_cmp(&b), "{a} against {b}");
            }
        }
    }

    #[test]
    fn compositing_only_where_a_gaussian_reaches_changes_no_bit_of_the_render_or_its_gradient() {
        // Ragged tiles on two sides; a camera near enough that footprints span several tiles.
        let (w, h) = (70, 45);
        let cam = RasterCamera::from_view(&ViewCamera::fibonacci(3, w, h), w, h);
        let splats = crowd(400);
        let settings = RasterSettings::default();
        let out = render(&cam, &splats, &settings);
        let (color, final_t, median, contributors) = every_pixel_every_entry(&cam, &splats, &settings);
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        let flat = |v: &[[f32; 3]]| v.iter().flatten().copied().collect::<Vec<f32>>();
        assert_eq!(bits(&flat(&out.color)), bits(&flat(&color)), "colour");
        assert_eq!(bits(&out.final_t), bits(&final_t), "transmittance");
        assert_eq!(out.median_splat, median.iter().map(|m| m.1).collect::<Vec<_>>(), "median Gaussian");
        // The scene exercises the reach: most listed (tile, Gaussian) pairs touch few pixels.
        let covered = out.alpha.iter().filter(|&&a| a > 0.5).count();
        assert!(covered > 300 && covered < (w * h) as usize, "{covered} opaque pixels of {}", w * h);
        let listed: usize = out.tiles.iter().map(|t| t.len()).sum();
        let in_square: usize = out
            .projected
            .iter()
            .flatten()
            .map(|p| ((p.tiles[1] - p.tiles[0]) * (p.tiles[3] - p.tiles[2])) as usize)
            .sum();
        assert!(listed < in_square, "the reach culled no tile entry ({listed} of {in_square})");

        // The backward pass against the same walk, pixel by pixel, back to front.
        let mut rng = SeededRng::new(5);
        let n = (w * h) as usize;
        let d_color: Vec<[f32; 3]> = (0..n).map(|_| [rng.uniform(1.0), rng.uniform(1.0), rng.uniform(1.0)]).collect();
        let d_alpha: Vec<f32> = (0..n).map(|_| rng.uniform(1.0)).collect();
        let grads = backward(&cam, &splats, &settings, &out, &d_color, &d_alpha);
        let mut sums = vec![Grad2d::default(); splats.len()];
        for pix in 0..n {
            let (x, y) = ((pix as u32 % w) as f32 + 0.5, (pix as u32 / w) as f32 + 0.5);
            let dc = Vec3::from(d_color[pix]);
            let mut t = final_t[pix];
            let mut behind = Vec3::ZERO;
            for &i in contributors[pix].iter().rev() {
                let p = out.projected[i].unwrap();
                let s = &splats[i];
                let (dx, dy) = (x - p.center[0], y - p.center[1]);
                let power = -0.5 * (p.conic[0] * dx * dx + p.conic[2] * dy * dy) - p.conic[1] * dx * dy;
                let g = power.exp();
                let raw = s.opacity * g;
                let alpha = raw.min(ALPHA_MAX);
                t /= 1.0 - alpha;
                let weight = alpha * t;
                sums[i].color += dc * weight;
                let d_alpha_i =
                    dc.dot(s.color * t - behind / (1.0 - alpha)) + d_alpha[pix] * final_t[pix] / (1.0 - alpha);
                behind += s.color * weight;
                if raw >= ALPHA_MAX {
                    continue;
                }
                let d_power = d_alpha_i * s.opacity * g;
                sums[i].opacity += d_alpha_i * g;
                sums[i].center[0] += d_power * (p.conic[0] * dx + p.conic[1] * dy);
                sums[i].center[1] += d_power * (p.conic[1] * dx + p.conic[2] * dy);
                sums[i].conic[0] += d_power * (-0.5 * dx * dx);
                sums[i].conic[1] += d_power * (-dx * dy);
                sums[i].conic[2] += d_power * (-0.5 * dy * dy);
            }
        }
        let reference: Vec<SplatGrad> = splats
            .iter()
            .zip(&sums)
            .zip(&out.projected)
            .map(
                |((s, g), p)| {
                    if p.is_some() { backward_projection(&cam, s, &settings, g) } else { SplatGrad::default() }
                },
            )
            .collect();
        // The sums add the same terms in another order (pixel by pixel here, tile by tile
        // there), so they agree to rounding, not bits.
        let largest = |f: &dyn Fn(&SplatGrad) -> f32| reference.iter().map(f).fold(0.0f32, f32::max);
        let (mean_scale, colour_scale, opacity_scale) = (
            largest(&|g| g.mean.abs().max_element()),
            largest(&|g| g.color.abs().max_element()),
            largest(&|g| g.opacity.abs()),
        );
        assert!(mean_scale > 0.0 && colour_scale > 0.0 && opacity_scale > 0.0);
        for (i, (a, b)) in grads.iter().zip(&reference).enumerate() {
            assert!(
                (a.mean - b.mean).abs().max_element() <= 1e-4 * mean_scale,
                "mean of {i}: {} vs {}",
                a.mean,
                b.mean
            );
            assert!((a.color - b.color).abs().max_element() <= 1e-4 * colour_scale, "colour of {i}");
            assert!((a.opacity - b.opacity).abs() <= 1e-4 * opacity_scale, "opacity of {i}");
        }
    }
}

//! Dense 2-D correspondence between two renders of one view: coarse-to-fine variational
//! optical flow (Horn–Schunck's quadratic data and smoothness terms, linearised around the
//! current flow and re-warped at every level) on several feature channels at once:
//! the silhouette's signed distance (which gives every pixel, inside or out, a gradient that
//! points across the boundary, so silhouettes that barely overlap still match), the colour
//! code's coarse height channel and the shading. A forward-backward check marks pixels where
//! the two directions disagree; those are filled smoothly from their consistent neighbours.

use glam::{Affine2, Mat2, Vec2};

/// A flow field: per pixel, where it lands in the other image, minus where it is.
#[derive(Clone, Debug)]
pub struct FlowField {
    pub width: usize,
    pub height: usize,
    pub u: Vec<f32>,
    pub v: Vec<f32>,
}

impl FlowField {
    pub(crate) fn zeros(width: usize, height: usize) -> FlowField {
        FlowField { width, height, u: vec![0.0; width * height], v: vec![0.0; width * height] }
    }

    /// Bilinear sample at a real position (clamped to the border).
    pub fn sample(&self, x: f32, y: f32) -> (f32, f32) {
        (bilinear(&self.u, self.width, self.height, x, y), bilinear(&self.v, self.width, self.height, x, y))
    }
}

/// Feature planes of one image, all of one size.
#[derive(Clone, Debug)]
pub(crate) struct Features {
    pub width: usize,
    pub height: usize,
    /// Each plane row-major, with the weight its data term gets.
    pub planes: Vec<(Vec<f32>, f32)>,
}

/// How the flow is estimated.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default)]
pub struct FlowParams {
    /// Smoothness weight (larger: smoother fields).
    pub smoothness: f32,
    /// Linearisations per pyramid level.
    pub warps: usize,
    /// Jacobi sweeps per linearisation.
    pub iterations: usize,
    /// The coarsest level's shorter side, in pixels.
    pub coarsest: usize,
    /// Forward-backward disagreement (pixels, plus this share of the flow's length) above
    /// which a pixel's flow is replaced by its neighbours'.
    pub consistency_px: f32,
    /// Silhouettes cut by the frame end at its edge (see [`signed_distance`]); false: the
    /// first morpher's distances, bounded by the background in the frame only.
    pub edge_is_boundary: bool,
    /// Start the coarsest level from a global affine map between the two silhouettes (their
    /// centroids and second moments; the rotation chosen by the feature match), instead of
    /// from zero: coarse-to-fine linearisation alone falls short of large moves.
    pub affine_start: bool,
}

impl Default for FlowParams {
    fn default() -> Self {
        FlowParams {
            smoothness: 3.0,
            warps: 3,
            iterations: 40,
            coarsest: 12,
            consistency_px: 1.0,
            edge_is_boundary: true,
            affine_start: true,
        }
    }
}

pub(crate) fn bilinear(plane: &[f32], w: usize, h: usize, x: f32, y: f32) -> f32 {
    let x = x.clamp(0.0, (w - 1) as f32);
    let y = y.clamp(0.0, (h - 1) as f32);
    let (x0, y0) = (x.floor() as usize, y.floor() as usize);
    let (x1, y1) = ((x0 + 1).min(w - 1), (y0 + 1).min(h - 1));
    let (fx, fy) = (x - x0 as f32, y - y0 as f32);
    let a = plane[y0 * w + x0] * (1.0 - fx) + plane[y0 * w + x1] * fx;
    let b = plane[y1 * w + x0] * (1.0 - fx) + plane[y1 * w + x1] * fx;
    a * (1.0 - fy) + b * fy
}

/// Exact squared Euclidean distance transform in one dimension (Felzenszwalb & Huttenlocher).
fn edt_1d(f: &[f32], out: &mut [f32], v: &mut [usize], z: &mut [f32]) {
    let n = f.len();
    let mut k = 0usize;
    v[0] = 0;
    z[0] = f32::NEG_INFINITY;
    z[1] = f32::INFINITY;
    let meet = |q: usize, p: usize| ((f[q] + (q * q) as f32) - (f[p] + (p * p) as f32)) / (2.0 * (q as f32 - p as f32));
    for q in 1..n {
        let mut s = meet(q, v[k]);
        // z[0] is -inf, so this stops at k = 0.
        while s <= z[k] {
            k -= 1;
            s = meet(q, v[k]);
        }
        k += 1;
        v[k] = q;
        z[k] = s;
        z[k + 1] = f32::INFINITY;
    }
    k = 0;
    for (q, o) in out.iter_mut().enumerate().take(n) {
        while z[k + 1] < q as f32 {
            k += 1;
        }
        let p = v[k];
        let d = q as f32 - p as f32;
        *o = d * d + f[p];
    }
}

/// Distance (pixels) from every pixel to the nearest pixel where `inside` is true
/// (0 on them; a large value everywhere when there are none).
fn distance_to(inside: &[bool], w: usize, h: usize) -> Vec<f32> {
    let big = ((w * w + h * h) as f32) * 4.0;
    let mut grid: Vec<f32> = inside.iter().map(|&b| if b { 0.0 } else { big }).collect();
    let n = w.max(h);
    let (mut f, mut out, mut v, mut z) = (vec![0.0; n], vec![0.0; n], vec![0usize; n], vec![0.0; n + 1]);
    for x in 0..w {
        for y in 0..h {
            f[y] = grid[y * w + x];
        }
        edt_1d(&f[..h], &mut out[..h], &mut v, &mut z);
        for y in 0..h {
            grid[y * w + x] = out[y];
        }
    }
    for y in 0..h {
        f[..w].copy_from_slice(&grid[y * w..(y + 1) * w]);
        edt_1d(&f[..w], &mut out[..w], &mut v, &mut z);
        grid[y * w..(y + 1) * w].copy_from_slice(&out[..w]);
    }
    grid.into_iter().map(|d| d.min(big).sqrt()).collect()
}

/// Signed distance to the silhouette's boundary: positive inside, negative outside (pixels).
/// `edge_is_boundary`: a silhouette cut by the frame ends at the frame's edge (its inside
/// distances count to the edge as well as to the background); otherwise only the background
/// pixels in the frame bound it, and a shape that fills the frame has its deepest inside at the
/// edges, far from where its boundary really is.
pub(crate) fn signed_distance(mask: &[bool], w: usize, h: usize, edge_is_boundary: bool) -> Vec<f32> {
    if !mask.iter().any(|&m| m) {
        return vec![-((w + h) as f32); w * h];
    }
    let outside: Vec<bool> = mask.iter().map(|&m| !m).collect();
    let to_inside = distance_to(mask, w, h);
    let to_outside = distance_to(&outside, w, h);
    (0..w * h)
        .map(|i| {
            let (a, mut b) = (to_inside[i], to_outside[i]);
            if edge_is_boundary && b > 0.0 {
                // The first pixel beyond the frame is one step past the edge pixel.
                let (x, y) = (i % w, i / w);
                b = b.min((x + 1).min(w - x).min(y + 1).min(h - y) as f32);
            }
            if b > 0.0 { b - 0.5 } else { -(a - 0.5) }
        })
        .collect()
}

/// A pixel is foreground when it is not (almost) black.
pub(crate) fn foreground(rgba: &image::RgbaImage) -> Vec<bool> {
    rgba.pixels().map(|p| p.0[0] as u32 + p.0[1] as u32 + p.0[2] as u32 > 6).collect()
}

/// The feature planes the flow matches: signed distance (weight 1, pixel units), the height
/// code's coarse channel and the luminance (scaled so a shape's range of values spans about
/// as much as its size in pixels).
pub(crate) fn features(rgba: &image::RgbaImage, mask: &[bool], edge_is_boundary: bool) -> Features {
    let (w, h) = (rgba.width() as usize, rgba.height() as usize);
    let sdf = signed_distance(mask, w, h, edge_is_boundary);
    let scale = 0.25 * w.min(h) as f32;
    let red: Vec<f32> = rgba.pixels().map(|p| p.0[0] as f32 / 255.0 * scale).collect();
    let luma: Vec<f32> = rgba
        .pixels()
        .map(|p| (0.299 * p.0[0] as f32 + 0.587 * p.0[1] as f32 + 0.114 * p.0[2] as f32) / 255.0 * scale)
        .collect();
    Features { width: w, height: h, planes: vec![(sdf, 1.0), (red, 0.5), (luma, 0.5)] }
}

/// Half the size, averaging 2x2 blocks; pixel-unit planes (the signed distance) are halved too.
fn downsample(f: &Features) -> Features {
    let (w, h) = (f.width.div_ceil(2), f.height.div_ceil(2));
    let planes = f
        .planes
        .iter()
        .map(|(p, weight)| {
            let mut out = vec![0.0; w * h];
            for y in 0..h {
                for x in 0..w {
                    let mut s = 0.0;
                    let mut n = 0.0;
                    for (dx, dy) in [(0, 0), (1, 0), (0, 1), (1, 1)] {
                        let (sx, sy) = (2 * x + dx, 2 * y + dy);
                        if sx < f.width && sy < f.height {
                            s += p[sy * f.width + sx];
                            n += 1.0;
                        }
                    }
                    // Every plane is in pixel-like units: halving keeps its gradients in scale.
                    out[y * w + x] = 0.5 * s / n;
                }
            }
            (out, *weight)
        })
        .collect();
    Features { width: w, height: h, planes }
}

/// The flow from `a` to `b`: pixel x of `a` corresponds to x + flow(x) in `b`.
/// `start`: a map from `a` to `b` the coarsest level starts from (zero flow without one).
pub(crate) fn estimate_flow(
    a: &Features,
    b: &Features,
    params: &FlowParams,
    start: Option<&Affine2>,
    cancel: &std::sync::atomic::AtomicBool,
) -> Option<FlowField> {
    assert_eq!((a.width, a.height), (b.width, b.height));
    let mut pyramid = vec![(a.clone(), b.clone())];
    while pyramid.last().is_some_and(|(p, _)| p.width.min(p.height) / 2 >= params.coarsest) {
        let (pa, pb) = pyramid.last().map(|(x, y)| (downsample(x), downsample(y)))?;
        pyramid.push((pa, pb));
    }
    let mut flow: Option<FlowField> = None;
    for (fa, fb) in pyramid.iter().rev() {
        if cancel.load(std::sync::atomic::Ordering::Relaxed) {
            return None;
        }
        let (w, h) = (fa.width, fa.height);
        let mut f = match (flow, start) {
            (None, None) => FlowField::zeros(w, h),
            (None, Some(map)) => affine_flow_field(map, w, h, a.width as f32 / w as f32, a.height as f32 / h as f32),
            (Some(prev), _) => upsample(&prev, w, h),
        };
        for _ in 0..params.warps {
            refine_level(fa, fb, &mut f, params);
        }
        flow = Some(f);
    }
    flow
}

fn upsample(f: &FlowField, w: usize, h: usize) -> FlowField {
    let mut out = FlowField::zeros(w, h);
    let (sx, sy) = (f.width as f32 / w as f32, f.height as f32 / h as f32);
    for y in 0..h {
        for x in 0..w {
            let (u, v) = f.sample((x as f32 + 0.5) * sx - 0.5, (y as f32 + 0.5) * sy - 0.5);
            out.u[y * w + x] = u / sx;
            out.v[y * w + x] = v / sy;
        }
    }
    out
}

/// One linearisation: warp `b` by the current flow, then Jacobi sweeps of the per-pixel 2x2
/// normal equations of data + smoothness.
fn refine_level(a: &Features, b: &Features, flow: &mut FlowField, params: &FlowParams) {
    let (w, h) = (a.width, a.height);
    let n = w * h;
    // Structure tensor and right-hand side, summed over the planes.
    let (mut jxx, mut jxy, mut jyy, mut jxt, mut jyt) =
        (vec![0.0f32; n], vec![0.0f32; n], vec![0.0f32; n], vec![0.0f32; n], vec![0.0f32; n]);
    for ((pa, weight), (pb, _)) in a.planes.iter().zip(&b.planes) {
        let mut warped = vec![0.0f32; n];
        for y in 0..h {
            for x in 0..w {
                let i = y * w + x;
                warped[i] = bilinear(pb, w, h, x as f32 + flow.u[i], y as f32 + flow.v[i]);
            }
        }
        for y in 0..h {
            for x in 0..w {
                let i = y * w + x;
                let (xl, xr) = (x.saturating_sub(1), (x + 1).min(w - 1));
                let (yu, yd) = (y.saturating_sub(1), (y + 1).min(h - 1));
                let dxs = (xr - xl).max(1) as f32;
                let dys = (yd - yu).max(1) as f32;
                // Gradients of the average of both images: better conditioned than either.
                let gx = 0.5 * ((warped[y * w + xr] - warped[y * w + xl]) + (pa[y * w + xr] - pa[y * w + xl])) / dxs;
                let gy = 0.5 * ((warped[yd * w + x] - warped[yu * w + x]) + (pa[yd * w + x] - pa[yu * w + x])) / dys;
                let it = warped[i] - pa[i] - gx * flow.u[i] - gy * flow.v[i];
                jxx[i] += weight * gx * gx;
                jxy[i] += weight * gx * gy;
                jyy[i] += weight * gy * gy;
                jxt[i] += weight * gx * it;
                jyt[i] += weight * gy * it;
            }
        }
    }
    let lambda = params.smoothness;
    let (mut u, mut v) = (flow.u.clone(), flow.v.clone());
    let (mut nu, mut nv) = (u.clone(), v.clone());
    for _ in 0..params.iterations {
        for y in 0..h {
            for x in 0..w {
                let i = y * w + x;
                let mut su = 0.0;
                let mut sv = 0.0;
                let mut k = 0.0;
                for (nx, ny) in [(x.wrapping_sub(1), y), (x + 1, y), (x, y.wrapping_sub(1)), (x, y + 1)] {
                    if nx < w && ny < h {
                        su += u[ny * w + nx];
                        sv += v[ny * w + nx];
                        k += 1.0;
                    }
                }
                let (ubar, vbar) = (su / k, sv / k);
                let l = lambda * k / 4.0;
                // [jxx + l, jxy; jxy, jyy + l] [U V] = [l ubar - jxt, l vbar - jyt]
                let (a11, a12, a22) = (jxx[i] + l, jxy[i], jyy[i] + l);
                let (r1, r2) = (l * ubar - jxt[i], l * vbar - jyt[i]);
                let det = a11 * a22 - a12 * a12;
                if det.abs() > 1e-12 {
                    nu[i] = (a22 * r1 - a12 * r2) / det;
                    nv[i] = (a11 * r2 - a12 * r1) / det;
                } else {
                    nu[i] = ubar;
                    nv[i] = vbar;
                }
            }
        }
        std::mem::swap(&mut u, &mut nu);
        std::mem::swap(&mut v, &mut nv);
    }
    flow.u = u;
    flow.v = v;
}

/// Where the forward and backward flows disagree (true: inconsistent).
pub(crate) fn inconsistent(forward: &FlowField, backward: &FlowField, params: &FlowParams) -> Vec<bool> {
    let (w, h) = (forward.width, forward.height);
    (0..w * h)
        .map(|i| {
            let (x, y) = ((i % w) as f32, (i / w) as f32);
            let (u, v) = (forward.u[i], forward.v[i]);
            let (bu, bv) = backward.sample(x + u, y + v);
            let err = ((u + bu).powi(2) + (v + bv).powi(2)).sqrt();
            err > params.consistency_px + 0.05 * (u * u + v * v).sqrt()
        })
        .collect()
}

/// Replace the flow at `bad` pixels by a smooth fill from the good ones (membrane
/// interpolation: Jacobi sweeps with the good pixels held fixed).
pub(crate) fn fill_inconsistent(flow: &mut FlowField, bad: &[bool], sweeps: usize) {
    let (w, h) = (flow.width, flow.height);
    if !bad.iter().any(|&b| b) || bad.iter().all(|&b| b) {
        return;
    }
    for _ in 0..sweeps {
        for y in 0..h {
            for x in 0..w {
                let i = y * w + x;
                if !bad[i] {
                    continue;
                }
                let (mut su, mut sv, mut k) = (0.0, 0.0, 0.0);
                for (nx, ny) in [(x.wrapping_sub(1), y), (x + 1, y), (x, y.wrapping_sub(1)), (x, y + 1)] {
                    if nx < w && ny < h {
                        su += flow.u[ny * w + nx];
                        sv += flow.v[ny * w + nx];
                        k += 1.0;
                    }
                }
                // Gauss-Seidel: in place, so the fill travels across a region in one sweep.
                flow.u[i] = su / k;
                flow.v[i] = sv / k;
            }
        }
    }
}

/// A plane affine map (pixel coordinates) as a flow field at a level `scale_x`, `scale_y`
/// times coarser than the full image (pixel centres mapped to full-resolution coordinates and
/// back).
fn affine_flow_field(map: &Affine2, w: usize, h: usize, scale_x: f32, scale_y: f32) -> FlowField {
    let mut f = FlowField::zeros(w, h);
    for y in 0..h {
        for x in 0..w {
            let full = Vec2::new((x as f32 + 0.5) * scale_x - 0.5, (y as f32 + 0.5) * scale_y - 0.5);
            let d = map.transform_point2(full) - full;
            f.u[y * w + x] = d.x / scale_x;
            f.v[y * w + x] = d.y / scale_y;
        }
    }
    f
}

/// The inverse of a map whose linear part is far from singular.
pub(crate) fn invertible_inverse(map: &Affine2) -> Option<Affine2> {
    let det = map.matrix2.determinant();
    if det.abs() < 1e-12 || !det.is_finite() {
        return None;
    }
    let inverse = inverse_by_division(map.matrix2, det);
    Some(Affine2::from_mat2_translation(inverse, -(inverse * map.translation)))
}

/// The adjugate divided by the determinant (not multiplied by its reciprocal, as
/// `Mat2::inverse` does): the rounding the figures in BENCHMARKS.md were made with.
fn inverse_by_division(m: Mat2, det: f32) -> Mat2 {
    Mat2::from_cols(Vec2::new(m.y_axis.y / det, -m.x_axis.y / det), Vec2::new(-m.y_axis.x / det, m.x_axis.x / det))
}

/// The square root of a symmetric positive definite 2x2 matrix (closed form).
fn sqrt_spd2(c: Mat2) -> Option<Mat2> {
    let det = c.determinant();
    if det <= 0.0 || !det.is_finite() {
        return None;
    }
    let s = det.sqrt();
    let t = (c.x_axis.x + c.y_axis.y + 2.0 * s).sqrt();
    Some(Mat2::from_cols(Vec2::new(c.x_axis.x + s, c.x_axis.y) / t, Vec2::new(c.y_axis.x, c.y_axis.y + s) / t))
}

/// Centroid and covariance of a silhouette's pixels (None for under 3 pixels).
fn moments(mask: &[bool], w: usize) -> Option<(Vec2, Mat2)> {
    let (mut n, mut sx, mut sy) = (0f64, 0f64, 0f64);
    for (i, _) in mask.iter().enumerate().filter(|(_, m)| **m) {
        n += 1.0;
        sx += (i % w) as f64;
        sy += (i / w) as f64;
    }
    if n < 3.0 {
        return None;
    }
    let (cx, cy) = (sx / n, sy / n);
    let (mut xx, mut xy, mut yy) = (0f64, 0f64, 0f64);
    for (i, _) in mask.iter().enumerate().filter(|(_, m)| **m) {
        let (dx, dy) = ((i % w) as f64 - cx, (i / w) as f64 - cy);
        xx += dx * dx;
        xy += dx * dy;
        yy += dy * dy;
    }
    // A pixel's own extent (1/12 each way) keeps a one-pixel-wide line invertible.
    let c = Mat2::from_cols(
        Vec2::new((xx / n + 1.0 / 12.0) as f32, (xy / n) as f32),
        Vec2::new((xy / n) as f32, (yy / n + 1.0 / 12.0) as f32),
    );
    Some((Vec2::new(cx as f32, cy as f32), c))
}

/// How badly `b` warped by `map` matches `a` on `a`'s silhouette (weighted squared feature
/// differences, every other pixel; the background says little about which way a shape turned).
fn match_cost(a: &Features, b: &Features, mask_a: &[bool], map: &Affine2) -> f64 {
    let (w, h) = (a.width, a.height);
    let mut cost = 0f64;
    for y in (0..h).step_by(2) {
        for x in (0..w).step_by(2) {
            if !mask_a[y * w + x] {
                continue;
            }
            let m = map.transform_point2(Vec2::new(x as f32, y as f32));
            for ((pa, weight), (pb, _)) in a.planes.iter().zip(&b.planes) {
                let d = bilinear(pb, w, h, m.x, m.y) - pa[y * w + x];
                cost += (weight * d * d) as f64;
            }
        }
    }
    cost
}

/// A global map from silhouette `mask_a` to `mask_b`: centroid to centroid, A's second moments
/// to B's (m = B^1/2 R A^-1/2 for covariances A and B), the rotation R chosen in 10-degree steps
/// within a quarter turn either way (the views of a pre-aligned pair never turn over) by the
/// feature match on A's silhouette, a larger turn paying a little so ties go to the smaller one.
/// None when the identity matches better or a silhouette is empty.
pub(crate) fn silhouette_affine(a: &Features, b: &Features, mask_a: &[bool], mask_b: &[bool]) -> Option<Affine2> {
    let w = a.width;
    let (ca, cov_a) = moments(mask_a, w)?;
    let (cb, cov_b) = moments(mask_b, w)?;
    let sqrt_a = sqrt_spd2(cov_a)?;
    let sqrt_b = sqrt_spd2(cov_b)?;
    let inv_sqrt_a = inverse_by_division(sqrt_a, sqrt_a.determinant());
    let mut best: Option<(f64, Affine2)> = None;
    for step in -9i32..=9 {
        let m = sqrt_b * Mat2::from_angle(step as f32 * 10f32.to_radians()) * inv_sqrt_a;
        let map = Affine2::from_mat2_translation(m, cb - m * ca);
        let cost = match_cost(a, b, mask_a, &map) * (1.0 + 0.02 * step.unsigned_abs() as f64);
        if best.as_ref().is_none_or(|(c, _)| cost < *c) {
            best = Some((cost, map));
        }
    }
    let (cost, map) = best?;
    (cost < match_cost(a, b, mask_a, &Affine2::IDENTITY)).then_some(map)
}

//! Surface clouds from the fitted Gaussians: per frame, the median depth of every view where the
//! render is opaque, unprojected; points that fall outside the other views' masks are dropped
//! (each view was morphed on its own, so the views disagree), then voxel downsampling, the
//! 10-NN outlier filter (mean + 2σ) and farthest point sampling, as the reference does.

use super::model::SplatModel;
use super::raster::{RasterCamera, RasterSettings, render};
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
    /// Move each sampled point onto the plane fitted to its this many nearest inliers (a
    /// moving-least-squares step; 0: off). Left out of the settings' record when off, so
    /// keys made before it stay current.
    #[serde(skip_serializing_if = "is_zero")]
    pub smooth_neighbours: usize,
    /// Free-space check (0: off): a point lying more than this (normalised units) in front of
    /// the surface another view's render shows where it projects would float in what that view
    /// sees as empty, so it counts against the point. Left out of the record when off.
    #[serde(skip_serializing_if = "is_zero_f32")]
    pub depth_tolerance: f32,
    /// With the free-space check: how many other views may see a point in front of their
    /// surface before it is dropped.
    #[serde(skip_serializing_if = "is_zero")]
    pub depth_disagreements: usize,
    /// The transmittance at which each pixel's depth is taken (0: the median, ½, as before
    /// session 20; higher takes the front of the fitted shell of Gaussians, which lies nearer
    /// the true surface: BENCHMARKS.md "Stage 3, session 20"). Left out of the record when 0,
    /// and a record without it reads as 0 (what it was made with).
    #[serde(skip_serializing_if = "is_zero_f32", default)]
    pub depth_transmittance: f32,
    /// Take each pixel's depth where the chosen Gaussian's density peaks along the pixel's ray
    /// (its intersection with the ray, as 2DGS and RaDe-GS take theirs) rather than at the
    /// camera depth of its centre: a Gaussian lying tilted on the surface then gives the
    /// surface's depth across its footprint, not one depth for all of it. Off: left out of the
    /// record, and a record without it reads as off.
    #[serde(skip_serializing_if = "is_false", default)]
    pub ray_depth: bool,
    /// Before a frame's cloud is taken, fit that frame's Gaussians (as the warp puts them) this
    /// many more steps to its views alone, each free of the warp (see `splats::polish`): the
    /// cloud is read where the frame's views put the surface, not where the warp could reach.
    /// The model, its tracks and renders stay as fitted. 0: off, left out of the record.
    #[serde(skip_serializing_if = "is_zero", default)]
    pub polish_iterations: usize,
}

fn is_false(b: &bool) -> bool {
    !*b
}

/// The extraction's default [`ExtractSettings::depth_transmittance`].
pub(crate) const DEFAULT_DEPTH_TRANSMITTANCE: f32 = 0.85;

fn is_zero(n: &usize) -> bool {
    *n == 0
}

fn is_zero_f32(x: &f32) -> bool {
    *x == 0.0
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
            smooth_neighbours: 0,
            depth_tolerance: 0.0,
            depth_disagreements: 0,
            depth_transmittance: DEFAULT_DEPTH_TRANSMITTANCE,
            ray_depth: false,
            polish_iterations: 0,
        }
    }
}

impl crate::pipeline::settings::Describe for ExtractSettings {
    /// What the app offers of the extraction (the rest stays at the defaults `srif splats`
    /// flags change); named apart from the fit's settings, beside which the app lists them.
    const SETTINGS: &'static [crate::pipeline::settings::Setting<Self>] = {
        use crate::pipeline::settings::{Setting, SettingInfo, setting};
        &[
            setting!(
                SettingInfo::count(
                    "cloud polish",
                    "Steps fitting each frame's Gaussians to its views alone before its cloud is taken (0: off)",
                    0.0,
                    1e6
                ),
                polish_iterations as usize
            ),
            setting!(
                SettingInfo::real(
                    "cloud depth transmittance",
                    "Transmittance at which each pixel's depth is read (0: the median)",
                    0.0,
                    0.99
                )
                .advanced(),
                depth_transmittance as f32
            ),
        ]
    };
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
/// `count` points. `polish` carries the polish from one frame to the next (None before the
/// first): what this frame's polish changed is left there for the next one to start from.
pub(crate) fn extract_cloud(
    model: &SplatModel,
    targets: &FitTargets,
    frame: usize,
    count: usize,
    settings: &ExtractSettings,
    polish: &mut Option<super::polish::PolishOffsets>,
) -> ExtractedCloud {
    let raster = if settings.depth_transmittance > 0.0 {
        RasterSettings { depth_at: settings.depth_transmittance, ..Default::default() }
    } else {
        RasterSettings::default()
    };
    let (splats, _) = model.splats(Some(targets.times[frame]));
    let (splats, offsets) =
        super::polish::polish_frame(&splats, targets, frame, settings.polish_iterations, polish.as_ref());
    *polish = Some(offsets);
    // Each view's points, and (for the free-space check) its render's depth where opaque.
    let per_view: Vec<(Vec<Vec3>, Vec<f32>)> = targets
        .cameras
        .par_iter()
        .map(|cam| {
            let out = render(cam, &splats, &raster);
            let (w, h) = (cam.width as usize, cam.height as usize);
            let mut pts = Vec::new();
            for y in 0..h {
                for x in 0..w {
                    let i = y * w + x;
                    let mut d = out.median_depth[i];
                    if settings.ray_depth && d > 0.0 {
                        let chosen = splats.get(out.median_splat[i] as usize);
                        d = chosen.and_then(|s| peak_depth_on_ray(cam, s, x as f32 + 0.5, y as f32 + 0.5)).unwrap_or(d);
                    }
                    if out.alpha[i] > settings.alpha_threshold && d > 0.0 {
                        let cx = (x as f32 + 0.5 - cam.cx) / cam.focal * d;
                        let cy = (y as f32 + 0.5 - cam.cy) / cam.focal * d;
                        // camera = R world + t  =>  world = Rᵀ (camera - t)
                        pts.push(cam.camera_from_world.transpose() * (Vec3::new(cx, cy, d) - cam.translation));
                    }
                }
            }
            let surface: Vec<f32> = if settings.depth_tolerance > 0.0 {
                out.median_depth
                    .iter()
                    .zip(&out.alpha)
                    .map(|(&d, &a)| if a > settings.alpha_threshold && d > 0.0 { d } else { 0.0 })
                    .collect()
            } else {
                Vec::new()
            };
            (pts, surface)
        })
        .collect();
    let mut counts = ExtractCounts { unprojected: per_view.iter().map(|p| p.0.len()).sum(), ..Default::default() };
    let r = settings.mask_dilation as isize;
    let per_view = &per_view;
    let kept: Vec<Vec3> = per_view
        .par_iter()
        .enumerate()
        .flat_map_iter(|(v, (pts, _))| {
            pts.iter()
                .copied()
                .filter(move |&p| {
                    let (mut disagree, mut in_front) = (0, 0);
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
                        if settings.depth_tolerance > 0.0
                            && floats_in_front(p, cam, &per_view[u].1, settings.depth_tolerance)
                        {
                            in_front += 1;
                        }
                    }
                    disagree <= settings.mask_disagreements
                        && (settings.depth_tolerance <= 0.0 || in_front <= settings.depth_disagreements)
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
    let mut points: Vec<Vec3> = farthest_point_sampling(&inliers, count, 0).into_iter().map(|i| inliers[i]).collect();
    counts.sampled = points.len();
    if settings.smooth_neighbours >= 3 {
        points = project_to_local_planes(&points, &inliers, settings.smooth_neighbours);
    }
    ExtractedCloud { points, counts }
}

/// The camera depth at which `splat`'s density peaks along the ray through pixel (`px`, `py`)
/// (pixel units, centres at +0.5): the ray's point nearest the Gaussian's centre in the metric
/// of its covariance. None where that is not defined, or lies more than three of its largest
/// standard deviations from its centre's depth (a ray grazing a flat Gaussian).
pub(crate) fn peak_depth_on_ray(cam: &RasterCamera, splat: &super::raster::Splat, px: f32, py: f32) -> Option<f32> {
    // The ray in camera space is z·r with r.z = 1, so its parameter is the camera depth.
    let r = Vec3::new((px - cam.cx) / cam.focal, (py - cam.cy) / cam.focal, 1.0);
    let to_camera = cam.camera_from_world;
    let centre = to_camera * splat.mean + cam.translation;
    // Both in the Gaussian's own axes, each axis weighted by its inverse variance.
    let axes = to_camera * splat.rotation;
    let (a, b) = (axes.transpose() * r, axes.transpose() * centre);
    let inverse_variance = Vec3::ONE / (splat.scale * splat.scale).max(Vec3::splat(1e-12));
    let (num, den) = ((a * b * inverse_variance).element_sum(), (a * a * inverse_variance).element_sum());
    let depth = num / den;
    let reach = 3.0 * splat.scale.max_element();
    (depth.is_finite() && depth > 0.0 && (depth - centre.z).abs() <= reach).then_some(depth)
}

/// Whether `p` lies more than `tolerance` in front of the surface `cam`'s render shows at the
/// pixel it projects to (`surface`: that render's depth per pixel, 0 where it shows nothing): a
/// point there would float in what the view sees as empty space.
fn floats_in_front(p: Vec3, cam: &RasterCamera, surface: &[f32], tolerance: f32) -> bool {
    let Some((px, py)) = cam.project(p) else { return false };
    let (w, h) = (cam.width as usize, cam.height as usize);
    if px < 0.0 || py < 0.0 || px >= w as f32 || py >= h as f32 {
        return false;
    }
    let seen = surface.get(py as usize * w + px as usize).copied().unwrap_or(0.0);
    let depth = (cam.camera_from_world * p + cam.translation).z;
    seen > 0.0 && depth < seen - tolerance
}

/// Each point moved along the normal of the plane that best fits its `k` nearest points of
/// `support` onto that plane: what the unprojected depths scatter across the surface goes, the
/// points' spacing along it stays (farthest point sampling picked them for that).
fn project_to_local_planes(points: &[Vec3], support: &[Vec3], k: usize) -> Vec<Vec3> {
    let Some(index) = crate::geometry::spatial::PointIndex::new(support) else { return points.to_vec() };
    points
        .par_iter()
        .map(|&p| {
            let near: Vec<Vec3> = index.nearest_k(p, k).into_iter().map(|i| support[i]).collect();
            if near.len() < 3 {
                return p;
            }
            let centre = near.iter().copied().sum::<Vec3>() / near.len() as f32;
            let mut cov = glam::Mat3::ZERO;
            for q in &near {
                let d = *q - centre;
                cov += glam::Mat3::from_cols(d * d.x, d * d.y, d * d.z);
            }
            match smallest_eigenvector(cov) {
                Some(normal) => p - normal * normal.dot(p - centre),
                None => p,
            }
        })
        .collect()
}

/// The unit eigenvector of a symmetric 3x3 matrix's smallest eigenvalue, by inverse iteration
/// (None for a neighbourhood without spread, or one whose matrix does not invert).
fn smallest_eigenvector(m: glam::Mat3) -> Option<Vec3> {
    let trace = m.x_axis.x + m.y_axis.y + m.z_axis.z;
    if trace.is_nan() || trace <= 0.0 {
        return None;
    }
    // A small shift keeps the inverse finite when the neighbourhood is exactly planar.
    let inverse = (m + glam::Mat3::from_diagonal(Vec3::splat(1e-6 * trace))).inverse();
    if !inverse.is_finite() {
        return None;
    }
    let mut v = Vec3::new(0.577, 0.577, 0.577);
    for _ in 0..12 {
        v = (inverse * v).try_normalize()?;
    }
    Some(v)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_depth_is_taken_at_the_front_by_default_and_a_record_from_before_reads_as_the_median() {
        assert_eq!(ExtractSettings::default().depth_transmittance, DEFAULT_DEPTH_TRANSMITTANCE);
        let before: ExtractSettings = serde_json::from_str(r#"{"alpha_threshold": 0.5}"#).expect("a record");
        assert_eq!(before.depth_transmittance, 0.0, "made with the median depth");
        assert_eq!(before.outlier_neighbours, 10, "the rest at the defaults");
        // Off, it is left out of the record (so keys made before stay what they were).
        let off = ExtractSettings { depth_transmittance: 0.0, ..Default::default() };
        assert!(serde_json::to_value(&off).expect("json").get("depth_transmittance").is_none());
        // So are the ray depth and the polish when off (their defaults), and they read back off.
        let record = serde_json::to_value(ExtractSettings::default()).expect("json");
        assert!(record.get("ray_depth").is_none() && record.get("polish_iterations").is_none(), "{record}");
        assert!(!before.ray_depth && before.polish_iterations == 0);
        let on = ExtractSettings { polish_iterations: 300, ..Default::default() };
        let back: ExtractSettings = serde_json::from_value(serde_json::to_value(&on).expect("json")).expect("read");
        assert_eq!(back, on);
    }

    #[test]
    fn a_ray_meets_a_tilted_flat_gaussian_on_its_plane_and_a_round_one_at_its_centre() {
        // A camera at the origin looking down +z (world = camera), 64x64 pixels.
        let cam = RasterCamera {
            width: 64,
            height: 64,
            focal: 64.0,
            cx: 32.0,
            cy: 32.0,
            camera_from_world: glam::Mat3::IDENTITY,
            translation: Vec3::ZERO,
        };
        // A flat disc at depth 3, its normal tilted 45° about y: the plane z = 3 + x.
        let normal = Vec3::new(-1.0, 0.0, 1.0).normalize();
        let along = Vec3::new(1.0, 0.0, 1.0).normalize();
        let disc = super::super::raster::Splat {
            mean: Vec3::new(0.0, 0.0, 3.0),
            scale: Vec3::new(0.2, 0.2, 1e-4),
            rotation: glam::Mat3::from_cols(along, Vec3::Y, normal),
            opacity: 1.0,
            color: Vec3::ONE,
        };
        for px in [28.5f32, 32.5, 36.5] {
            let d = peak_depth_on_ray(&cam, &disc, px, 32.5).expect("the ray meets the disc");
            // The ray (u z, v z, z) with u = (px - 32) / 64 meets z = 3 + x at z = 3 / (1 - u).
            let u = (px - 32.0) / 64.0;
            assert!((d - 3.0 / (1.0 - u)).abs() < 1e-3, "pixel {px}: {d} against {}", 3.0 / (1.0 - u));
        }
        // Its centre's depth would be 3 everywhere: off by about 0.2 at the footprint's side.
        assert!((peak_depth_on_ray(&cam, &disc, 36.5, 32.5).unwrap_or(3.0) - 3.0).abs() > 0.15);
        // A round Gaussian peaks where the ray passes nearest its centre: about its depth.
        let ball = super::super::raster::Splat { scale: Vec3::splat(0.05), rotation: glam::Mat3::IDENTITY, ..disc };
        let d = peak_depth_on_ray(&cam, &ball, 33.5, 32.5).expect("near the centre");
        // (the point of the ray nearest (0, 0, 3): 3 / (1 + u² + v²), 2.998 here)
        assert!((d - 3.0).abs() < 5e-3, "{d}");
        // A disc seen edge on: the ray runs along the plane; refused rather than made up.
        let edge_on =
            super::super::raster::Splat { rotation: glam::Mat3::from_cols(Vec3::Z, Vec3::Y, Vec3::X), ..disc };
        assert!(peak_depth_on_ray(&cam, &edge_on, 40.5, 32.5).is_none());
    }

    #[test]
    fn a_point_in_front_of_what_another_view_sees_floats_and_one_on_or_behind_it_does_not() {
        // A camera at the origin looking down +z (world = camera), 8x8 pixels, a surface 3 away
        // everywhere but the top-left pixel, which shows nothing.
        let cam = RasterCamera {
            width: 8,
            height: 8,
            focal: 8.0,
            cx: 4.0,
            cy: 4.0,
            camera_from_world: glam::Mat3::IDENTITY,
            translation: Vec3::ZERO,
        };
        let mut surface = vec![3.0; 64];
        surface[0] = 0.0;
        let on_axis = |z: f32| Vec3::new(0.0, 0.0, z);
        assert!(floats_in_front(on_axis(2.0), &cam, &surface, 0.05), "a metre in front");
        assert!(!floats_in_front(on_axis(2.97), &cam, &surface, 0.05), "within the tolerance");
        assert!(!floats_in_front(on_axis(4.0), &cam, &surface, 0.05), "behind: hidden, not floating");
        // Where the view shows nothing, or outside it, or behind the camera: no evidence.
        let top_left = Vec3::new(-3.5 / 8.0 * 2.0, -3.5 / 8.0 * 2.0, 2.0);
        assert_eq!(cam.project(top_left).map(|(x, y)| (x as usize, y as usize)), Some((0, 0)));
        assert!(!floats_in_front(top_left, &cam, &surface, 0.05));
        assert!(!floats_in_front(Vec3::new(10.0, 0.0, 2.0), &cam, &surface, 0.05));
        assert!(!floats_in_front(on_axis(-2.0), &cam, &surface, 0.05));
    }

    #[test]
    fn points_scattered_across_a_plane_are_moved_onto_it_and_not_along_it() {
        // A grid on z = 0 with depth noise, and the points to project lifted off it.
        let mut state = 7u32;
        let mut noise = || {
            state = state.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
            (state >> 8) as f32 / (1u32 << 24) as f32 - 0.5
        };
        let support: Vec<Vec3> =
            (0..400).map(|i| Vec3::new((i % 20) as f32 * 0.01, (i / 20) as f32 * 0.01, 0.002 * noise())).collect();
        let points = [Vec3::new(0.1, 0.1, 0.004), Vec3::new(0.05, 0.12, -0.003)];
        let moved = project_to_local_planes(&points, &support, 24);
        for (p, q) in points.iter().zip(&moved) {
            assert!(q.z.abs() < 0.001, "{q} still off the plane");
            assert!((p.truncate() - q.truncate()).length() < 0.001, "{p} -> {q} moved along the plane");
        }
    }

    #[test]
    fn the_normal_of_a_flat_neighbourhood_is_found_and_an_empty_one_has_none() {
        let flat = glam::Mat3::from_diagonal(Vec3::new(2.0, 1.0, 0.0));
        let n = smallest_eigenvector(flat).expect("a plane has a normal");
        assert!(n.z.abs() > 0.999, "{n}");
        assert!(smallest_eigenvector(glam::Mat3::ZERO).is_none());
    }
}

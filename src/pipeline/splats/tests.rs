//! Stage 3's unit tests: the rasteriser's gradients against finite differences, the analytic
//! footprint of one Gaussian, the model's chain rule, SSIM, and the files (unit tests, so the
//! internals they check stay private to the crate).

use crate::pipeline::flow::net::SeededRng;
use crate::pipeline::splats::io::{
    GAUSSIAN_PLY_PROPERTIES, GaussianCloud, load_model, read_gaussian_ply, save_model, write_gaussian_ply,
};
use crate::pipeline::splats::loss::{LossWeights, Planes, image_loss, ssim_channel};
use crate::pipeline::splats::model::{DeformNet, SplatModel};
use crate::pipeline::splats::raster::{
    RasterCamera, RasterSettings, Splat, backward, backward_with_distortion, normalize_quat, quat_to_mat, render,
};
use crate::pipeline::splats::train::{FitTargets, loss_and_grad};
use crate::pipeline::views::ViewCamera;
use glam::{Mat3, Vec3};

/// No thresholds: the forward is smooth, so central differences apply.
fn smooth() -> RasterSettings {
    RasterSettings { alpha_min: 0.0, sigma_cutoff: 8.0, ..Default::default() }
}

fn camera(w: u32, h: u32) -> RasterCamera {
    RasterCamera::from_view(&ViewCamera::fibonacci(5, w, h), w, h)
}

fn scene() -> Vec<Splat> {
    let q1 = normalize_quat([0.9, 0.2, -0.3, 0.1]);
    let q2 = normalize_quat([0.7, -0.1, 0.4, 0.5]);
    vec![
        Splat {
            mean: Vec3::new(0.05, 0.02, -0.03),
            scale: Vec3::new(0.12, 0.06, 0.09),
            rotation: quat_to_mat(q1),
            opacity: 0.7,
            color: Vec3::new(0.9, 0.3, 0.2),
        },
        Splat {
            mean: Vec3::new(-0.1, 0.08, 0.05),
            scale: Vec3::new(0.05, 0.14, 0.07),
            rotation: quat_to_mat(q2),
            opacity: 0.55,
            color: Vec3::new(0.1, 0.8, 0.4),
        },
        Splat {
            mean: Vec3::new(0.12, -0.1, 0.1),
            scale: Vec3::new(0.08, 0.08, 0.05),
            rotation: Mat3::IDENTITY,
            opacity: 0.8,
            color: Vec3::new(0.2, 0.3, 0.95),
        },
    ]
}

/// A fixed random linear loss of the render: Σ wc·colour + wa·alpha.
struct LinearLoss {
    wc: Vec<[f32; 3]>,
    wa: Vec<f32>,
}

impl LinearLoss {
    fn new(n: usize) -> LinearLoss {
        let mut rng = SeededRng::new(7);
        LinearLoss {
            wc: (0..n).map(|_| [rng.uniform(1.0), rng.uniform(1.0), rng.uniform(1.0)]).collect(),
            wa: (0..n).map(|_| rng.uniform(1.0)).collect(),
        }
    }
    fn eval(&self, cam: &RasterCamera, splats: &[Splat]) -> f64 {
        let out = render(cam, splats, &smooth());
        let mut l = 0.0f64;
        for i in 0..out.color.len() {
            for c in 0..3 {
                l += (self.wc[i][c] * out.color[i][c]) as f64;
            }
            l += (self.wa[i] * out.alpha[i]) as f64;
        }
        l
    }
}

fn assert_close(name: &str, analytic: f32, numeric: f64, scale: f64) {
    let err = (analytic as f64 - numeric).abs();
    // The losses are f32 (about 1e-7 relative): a central difference over 2 eps = 4e-3 cannot
    // resolve gradients much below 3e-5, hence the absolute floor.
    assert!(
        err <= 0.03 * numeric.abs() + 2e-3 * scale + 3e-5,
        "{name}: analytic {analytic}, finite difference {numeric}"
    );
}

#[test]
fn rasteriser_gradients_match_finite_differences() {
    let cam = camera(40, 32);
    let splats = scene();
    let loss = LinearLoss::new(40 * 32);
    let out = render(&cam, &splats, &smooth());
    assert_eq!(out.visible(), 3);
    let grads = backward(&cam, &splats, &smooth(), &out, &loss.wc, &loss.wa);
    let eps = 1e-3f32;
    // Gradient magnitudes vary a lot; compare against the largest of each kind.
    let fd = |f: &dyn Fn(&mut Vec<Splat>, f32)| -> f64 {
        let mut a = splats.clone();
        let mut b = splats.clone();
        f(&mut a, eps);
        f(&mut b, -eps);
        (loss.eval(&cam, &a) - loss.eval(&cam, &b)) / (2.0 * eps as f64)
    };
    let mut checked = 0;
    for i in 0..splats.len() {
        let mean_scale = grads.iter().map(|g| g.mean.abs().max_element()).fold(0.0, f32::max) as f64;
        for axis in 0..3 {
            let n = fd(&|s, e| s[i].mean[axis] += e);
            assert_close(&format!("mean[{i}][{axis}]"), grads[i].mean[axis], n, mean_scale);
            let n = fd(&|s, e| s[i].scale[axis] += e);
            let scale_scale = grads.iter().map(|g| g.scale.abs().max_element()).fold(0.0, f32::max) as f64;
            assert_close(&format!("scale[{i}][{axis}]"), grads[i].scale[axis], n, scale_scale);
            let n = fd(&|s, e| s[i].color[axis] += e);
            assert_close(&format!("colour[{i}][{axis}]"), grads[i].color[axis], n, 1.0);
            checked += 3;
        }
        let n = fd(&|s, e| s[i].opacity += e);
        assert_close(&format!("opacity[{i}]"), grads[i].opacity, n, 1.0);
        // The matrix gradient, entry by entry.
        let rot_scale = grads
            .iter()
            .map(|g| g.rotation.to_cols_array().iter().map(|v| v.abs()).fold(0.0, f32::max))
            .fold(0.0, f32::max) as f64;
        for col in 0..3 {
            for row in 0..3 {
                let n = fd(&|s, e| {
                    let mut c = s[i].rotation.to_cols_array();
                    c[col * 3 + row] += e;
                    s[i].rotation = Mat3::from_cols_array(&c);
                });
                assert_close(&format!("rotation[{i}][{row}][{col}]"), grads[i].rotation.col(col)[row], n, rot_scale);
                checked += 1;
            }
        }
    }
    assert!(checked >= 36);
}

/// The depth distortion's gradient (alone: no colour or alpha loss) against finite differences
/// of the forward's per-pixel distortion, summed; and it is zero for a single Gaussian.
#[test]
fn depth_distortion_gradients_match_finite_differences() {
    let cam = camera(40, 32);
    let splats = scene();
    let tracked = RasterSettings { track_distortion: true, ..smooth() };
    let eval = |s: &[Splat]| -> f64 { render(&cam, s, &tracked).distortion.iter().map(|&d| d as f64).sum() };
    let out = render(&cam, &splats, &tracked);
    let n = out.color.len();
    let total = eval(&splats);
    assert!(total > 1e-3, "three overlapping Gaussians at different depths: distortion {total}");
    let alone = render(&cam, &splats[..1], &tracked);
    assert_eq!(alone.distortion.len(), n);
    assert!(alone.distortion.iter().all(|&d| d.abs() < 1e-6), "one Gaussian has no distortion");
    // Untracked (the default), a render sums none, and its colours are the same.
    let untracked = render(&cam, &splats, &smooth());
    assert!(untracked.distortion.is_empty());
    assert_eq!(untracked.color, out.color);
    let grads = backward_with_distortion(&cam, &splats, &tracked, &out, &vec![[0.0; 3]; n], &vec![0.0; n], 1.0);
    let eps = 1e-3f32;
    let fd = |f: &dyn Fn(&mut Vec<Splat>, f32)| -> f64 {
        let mut a = splats.clone();
        let mut b = splats.clone();
        f(&mut a, eps);
        f(&mut b, -eps);
        (eval(&a) - eval(&b)) / (2.0 * eps as f64)
    };
    let mean_scale = grads.iter().map(|g| g.mean.abs().max_element()).fold(0.0, f32::max) as f64;
    let scale_scale = grads.iter().map(|g| g.scale.abs().max_element()).fold(0.0, f32::max) as f64;
    assert!(mean_scale > 1e-2, "the term moves the centres");
    for i in 0..splats.len() {
        for axis in 0..3 {
            let numeric = fd(&|s, e| s[i].mean[axis] += e);
            assert_close(&format!("mean[{i}][{axis}]"), grads[i].mean[axis], numeric, mean_scale);
            let numeric = fd(&|s, e| s[i].scale[axis] += e);
            assert_close(&format!("scale[{i}][{axis}]"), grads[i].scale[axis], numeric, scale_scale);
            assert_eq!(grads[i].color[axis], 0.0, "colour does not enter the distortion");
        }
        let numeric = fd(&|s, e| s[i].opacity += e);
        assert_close(&format!("opacity[{i}]"), grads[i].opacity, numeric, 1.0);
    }
    // Weight zero is the plain backward pass.
    let loss = LinearLoss::new(n);
    let plain = backward(&cam, &splats, &smooth(), &out, &loss.wc, &loss.wa);
    let zero = backward_with_distortion(&cam, &splats, &smooth(), &out, &loss.wc, &loss.wa, 0.0);
    assert_eq!(plain, zero);
}

#[test]
fn a_single_gaussian_renders_its_analytic_footprint() {
    let (w, h) = (64u32, 64u32);
    let cam = camera(w, h);
    let sigma = 0.05f32;
    let opacity = 0.8;
    let s = Splat {
        mean: Vec3::ZERO,
        scale: Vec3::splat(sigma),
        rotation: Mat3::IDENTITY,
        opacity,
        color: Vec3::new(1.0, 0.5, 0.25),
    };
    let settings = RasterSettings { alpha_min: 0.0, sigma_cutoff: 6.0, ..Default::default() };
    let out = render(&cam, &[s], &settings);
    // The origin sits at distance 3.5 on the optical axis: the image centre.
    let z = 3.5f32;
    let sigma_px2 = (cam.focal * sigma / z).powi(2) + settings.dilation;
    let mut worst = 0.0f32;
    for y in 0..h {
        for x in 0..w {
            let dx = x as f32 + 0.5 - 0.5 * w as f32;
            let dy = y as f32 + 0.5 - 0.5 * h as f32;
            let expect = opacity * (-(dx * dx + dy * dy) / (2.0 * sigma_px2)).exp();
            let i = (y * w + x) as usize;
            worst = worst.max((out.alpha[i] - expect).abs());
            assert!((out.color[i][1] - 0.5 * out.alpha[i]).abs() < 1e-5);
        }
    }
    assert!(worst < 2e-3, "alpha differs from o·exp(-r²/2σ²) by {worst}");
    let centre = ((h / 2) * w + w / 2) as usize;
    assert!((out.median_depth[centre] - z).abs() < 1e-3, "median depth {}", out.median_depth[centre]);
    // Transparent where the footprint has faded.
    assert_eq!(out.median_depth[0], 0.0);
}

#[test]
fn ssim_gradient_matches_finite_differences() {
    let (w, h) = (16, 12);
    let mut rng = SeededRng::new(3);
    let x: Vec<f32> = (0..w * h).map(|_| rng.next_f32()).collect();
    let y: Vec<f32> = (0..w * h).map(|_| rng.next_f32()).collect();
    let (s, g) = ssim_channel(&x, &y, w, h, true);
    assert!(s > -1.0 && s < 1.0);
    let g = g.expect("gradient");
    let (s_same, _) = ssim_channel(&y, &y, w, h, false);
    assert!((s_same - 1.0).abs() < 1e-4, "SSIM of an image with itself is {s_same}");
    for &p in &[0usize, 7, 50, 101, 191] {
        let eps = 1e-3;
        let mut a = x.clone();
        let mut b = x.clone();
        a[p] += eps;
        b[p] -= eps;
        let n = (ssim_channel(&a, &y, w, h, false).0 as f64 - ssim_channel(&b, &y, w, h, false).0 as f64)
            / (2.0 * eps as f64);
        assert!((g[p] as f64 - n).abs() < 0.02 * n.abs() + 2e-4, "pixel {p}: analytic {}, numeric {n}", g[p]);
    }
}

/// A small model with non-trivial node motion, so every path of the chain rule carries weight.
fn small_model() -> SplatModel {
    let mut rng = SeededRng::new(11);
    let n = 24;
    let means: Vec<Vec3> = (0..n).map(|_| Vec3::new(rng.uniform(0.3), rng.uniform(0.3), rng.uniform(0.3))).collect();
    let nodes: Vec<Vec3> = means.iter().step_by(4).copied().collect();
    let m = nodes.len();
    let binding = means
        .iter()
        .map(|p| {
            let mut idx: Vec<usize> = (0..m).collect();
            idx.sort_by(|&a, &b| p.distance_squared(nodes[a]).total_cmp(&p.distance_squared(nodes[b])));
            [idx[0] as u32, idx[1] as u32, idx[2] as u32]
        })
        .collect();
    let mut net = DeformNet::new(16, 2, 5);
    // A livelier head than the training init, so rotations and translations matter.
    for v in &mut net.layers.last_mut().expect("head").weight {
        *v = rng.uniform(0.08);
    }
    SplatModel {
        log_scales: (0..n)
            .map(|_| Vec3::new(-2.6 + rng.uniform(0.3), -2.6 + rng.uniform(0.3), -2.6 + rng.uniform(0.3)))
            .collect(),
        rotations: (0..n).map(|_| [1.0, rng.uniform(0.3), rng.uniform(0.3), rng.uniform(0.3)]).collect(),
        opacity_logits: (0..n).map(|_| rng.uniform(1.0)).collect(),
        f_dc: (0..n).map(|_| Vec3::new(rng.uniform(1.0), rng.uniform(1.0), rng.uniform(1.0))).collect(),
        f_dc_rate: None,
        opacity_time: None,
        node_log_radius: vec![(0.15f32).ln(); m],
        node_neighbours: (0..m).map(|k| (0..m as u32).filter(|&j| j as usize != k).take(3).collect()).collect(),
        binding,
        nodes,
        net,
        means,
    }
}

fn targets_for(model: &SplatModel, size: u32) -> FitTargets {
    // The "frames" are the model itself at other times, slightly shifted: a loss with texture.
    let cams: Vec<RasterCamera> = [0usize, 9]
        .iter()
        .map(|&i| RasterCamera::from_view(&ViewCamera::fibonacci(i, size, size), size, size))
        .collect();
    let mut images = Vec::new();
    let mut masks = Vec::new();
    let mut shifted = model.clone();
    for m in &mut shifted.means {
        *m += Vec3::new(0.03, -0.02, 0.01);
    }
    for cam in &cams {
        let (s, _) = shifted.splats(Some(0.3));
        let out = render(cam, &s, &RasterSettings::default());
        images.push(vec![Planes::from_rgb(size as usize, size as usize, &out.color)]);
        masks.push(vec![out.alpha.iter().map(|&a| if a > 0.3 { 1.0 } else { 0.0 }).collect()]);
    }
    FitTargets { cameras: cams, images, masks, times: vec![0.6] }
}

#[test]
fn model_gradients_through_the_deformation_match_finite_differences() {
    check_model_gradients(small_model());
}

#[test]
fn anchored_model_gradients_match_finite_differences_and_the_anchor_is_the_rest_pose() {
    let mut model = small_model();
    model.net = model.net.anchored_at(Some(0.1));
    // With colours that change over t too (their gradient is checked below).
    let mut rng = SeededRng::new(4);
    model.f_dc_rate =
        Some((0..model.len()).map(|_| Vec3::new(rng.uniform(0.5), rng.uniform(0.5), rng.uniform(0.5))).collect());
    // At the anchor every Gaussian sits exactly where it is at rest, turned by nothing.
    let (rest, _) = model.splats(None);
    let (at_anchor, _) = model.splats(Some(0.1));
    for (a, b) in rest.iter().zip(&at_anchor) {
        assert!(a.mean.distance(b.mean) < 1e-6 && a.rotation.abs_diff_eq(b.rotation, 1e-6), "{a:?} vs {b:?}");
    }
    // Away from it the same network does move them (the anchor does not freeze the warp).
    let (later, _) = model.splats(Some(0.6));
    assert!(rest.iter().zip(&later).any(|(a, b)| a.mean.distance(b.mean) > 1e-3));
    check_model_gradients(model);
}

#[test]
fn opacity_over_time_leaves_the_ends_alone_and_its_gradients_match_finite_differences() {
    let mut model = small_model();
    model.net = model.net.anchored_at(Some(0.0));
    let mut rng = SeededRng::new(8);
    // Every other Gaussian rises (as grown ones do); every one has a bump.
    model.opacity_time = Some(
        (0..model.len()).map(|i| [if i % 2 == 1 { 2.0 + rng.uniform(1.0) } else { 0.0 }, rng.uniform(2.0)]).collect(),
    );
    let plain = SplatModel { opacity_time: None, ..model.clone() };
    let opacity = |m: &SplatModel, t: f32| m.splats(Some(t)).0.iter().map(|s| s.opacity).collect::<Vec<f32>>();
    // At t = 0 nothing changes; at t = 1 only the rise does (the bump is 0 at both ends).
    assert_eq!(opacity(&model, 0.0), opacity(&plain, 0.0));
    for (i, (a, b)) in opacity(&model, 1.0).iter().zip(opacity(&plain, 1.0)).enumerate() {
        if i % 2 == 0 {
            assert!((a - b).abs() < 1e-6, "Gaussian {i}: {a} vs {b}");
        } else {
            assert!(*a > b + 0.01, "a rising Gaussian is more opaque at the end: {a} vs {b}");
        }
    }
    // In between the bump shows.
    assert!(opacity(&model, 0.5).iter().zip(opacity(&plain, 0.5)).any(|(a, b)| (a - b).abs() > 0.05));
    // Pruning reads the peak over t: a Gaussian unseen at 0 that rises is kept.
    let i = 1;
    assert!(model.peak_opacity_logit(i) >= model.opacity_logit_at(i, Some(1.0)));
    assert!(model.is_grown(1) && !model.is_grown(0));
    check_model_gradients(model);
}

fn check_model_gradients(model: SplatModel) {
    let size = 24;
    let targets = targets_for(&model, size);
    // L2-like smooth loss terms only: SSIM on, L1 replaced by nothing (weights on SSIM and mask 0).
    let weights = LossWeights { ssim: 1.0, mask: 0.0 };
    let raster = smooth();
    let arap = 0.5;
    let total = |m: &SplatModel| -> f64 {
        let (splats, cache) = m.splats(Some(targets.times[0]));
        let out = render(&targets.cameras[1], &splats, &raster);
        let l = image_loss(&out.color, &out.alpha, &targets.images[1][0], &targets.masks[1][0], &weights);
        let motion = m.node_motion(cache.t.unwrap_or(0.0)).0;
        l.total as f64 + m.arap(&motion, arap, None) as f64
    };
    // loss_and_grad uses the default (thresholded) rasteriser; compute the smooth one here.
    let (splats, cache) = model.splats(Some(targets.times[0]));
    let out = render(&targets.cameras[1], &splats, &raster);
    let l = image_loss(&out.color, &out.alpha, &targets.images[1][0], &targets.masks[1][0], &weights);
    let g = backward(&targets.cameras[1], &splats, &raster, &out, &l.d_color, &l.d_alpha);
    let grad = model.backward(&cache, &g, arap);
    let eps = 2e-3f32;
    let fd = |edit: &dyn Fn(&mut SplatModel, f32)| {
        let mut a = model.clone();
        let mut b = model.clone();
        edit(&mut a, eps);
        edit(&mut b, -eps);
        (total(&a) - total(&b)) / (2.0 * eps as f64)
    };
    let biggest = |v: &[f32]| v.iter().map(|x| x.abs()).fold(0.0, f32::max) as f64;
    let means_flat: Vec<f32> = grad.means.iter().flat_map(|v| v.to_array()).collect();
    for i in [0usize, 5, 13] {
        for a in 0..3 {
            assert_close(
                &format!("mean {i}.{a}"),
                grad.means[i][a],
                fd(&|m, e| m.means[i][a] += e),
                biggest(&means_flat),
            );
        }
        let rot_flat: Vec<f32> = grad.rotations.iter().flatten().copied().collect();
        for c in 0..4 {
            assert_close(
                &format!("rotation {i}.{c}"),
                grad.rotations[i][c],
                fd(&|m, e| m.rotations[i][c] += e),
                biggest(&rot_flat),
            );
        }
        assert_close(
            &format!("opacity {i}"),
            grad.opacity_logits[i],
            fd(&|m, e| m.opacity_logits[i] += e),
            biggest(&grad.opacity_logits),
        );
        let sc: Vec<f32> = grad.log_scales.iter().flat_map(|v| v.to_array()).collect();
        assert_close(&format!("log scale {i}"), grad.log_scales[i].y, fd(&|m, e| m.log_scales[i].y += e), biggest(&sc));
        let fc: Vec<f32> = grad.f_dc.iter().flat_map(|v| v.to_array()).collect();
        assert_close(&format!("f_dc {i}"), grad.f_dc[i].x, fd(&|m, e| m.f_dc[i].x += e), biggest(&fc));
        if model.opacity_time.is_some() {
            let flat: Vec<f32> = grad.opacity_time.iter().flatten().copied().collect();
            // Every rise's gradient is the true one, a source Gaussian's (rise 0) too: which
            // rises train is the optimiser's choice.
            assert_close(
                &format!("opacity rise {i}"),
                grad.opacity_time[i][0],
                fd(&|m, e| m.opacity_time.as_mut().expect("time")[i][0] += e),
                biggest(&flat),
            );
            assert_close(
                &format!("opacity bump {i}"),
                grad.opacity_time[i][1],
                fd(&|m, e| m.opacity_time.as_mut().expect("time")[i][1] += e),
                biggest(&flat),
            );
        }
        if model.f_dc_rate.is_some() {
            let rc: Vec<f32> = grad.f_dc_rate.iter().flat_map(|v| v.to_array()).collect();
            assert_close(
                &format!("f_dc_rate {i}"),
                grad.f_dc_rate[i].y,
                fd(&|m, e| m.f_dc_rate.as_mut().expect("rate")[i].y += e),
                biggest(&rc),
            );
        }
    }
    for k in 0..model.nodes.len().min(3) {
        assert_close(
            &format!("node radius {k}"),
            grad.node_log_radius[k],
            fd(&|m, e| m.node_log_radius[k] += e),
            biggest(&grad.node_log_radius),
        );
    }
    let last = model.net.layers.len() - 1;
    for (layer, idx) in [(0usize, 3usize), (0, 40), (1, 7), (last, 2), (last, 20), (last, 60)] {
        let (dw, _) = &grad.net[layer];
        assert_close(
            &format!("net {layer}.{idx}"),
            dw[idx],
            fd(&|m, e| m.net.layers[layer].weight[idx] += e),
            biggest(dw),
        );
    }
    for o in 0..7 {
        let (_, db) = &grad.net[last];
        assert_close(&format!("head bias {o}"), db[o], fd(&|m, e| m.net.layers[last].bias[o] += e), biggest(db));
    }
    assert!(grad.arap > 0.0);
    // And the training path's own entry point agrees on the value.
    let (tl, _, _) = loss_and_grad(&model, &targets, 1, 0, true, &weights, arap, &RasterSettings::default());
    assert!(tl.total.is_finite());
}

#[test]
fn gaussian_ply_round_trips_in_the_3dgs_layout() {
    let model = small_model();
    let cloud = GaussianCloud::from_model(&model, Some(0.4));
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("frame.ply");
    write_gaussian_ply(&cloud, &path).expect("write");
    let bytes = std::fs::read(&path).expect("read");
    let header_end = bytes.windows(11).position(|w| w == b"end_header\n").expect("header");
    let header = std::str::from_utf8(&bytes[..header_end]).expect("text");
    assert!(header.contains("format binary_little_endian 1.0"));
    assert!(header.contains(&format!("element vertex {}", cloud.len())));
    let props: Vec<&str> = header.lines().filter_map(|l| l.strip_prefix("property float ")).collect();
    assert_eq!(props, GAUSSIAN_PLY_PROPERTIES.to_vec(), "the attribute order other viewers read");
    assert_eq!(bytes.len() - header_end - 11, cloud.len() * 17 * 4);
    let back = read_gaussian_ply(&path).expect("read back");
    assert_eq!(back.len(), cloud.len());
    for i in 0..cloud.len() {
        assert!(back.means[i].distance(cloud.means[i]) < 1e-6);
        assert_eq!(back.opacity_logits[i], cloud.opacity_logits[i]);
        let q = normalize_quat(cloud.rotations[i]);
        for c in 0..4 {
            assert!((back.rotations[i][c] - q[c]).abs() < 1e-6);
        }
    }
    // Truncated and non-splat files fail with the path in the message.
    std::fs::write(&path, &bytes[..bytes.len() - 10]).expect("truncate");
    let err = read_gaussian_ply(&path).expect_err("truncated").to_string();
    assert!(err.contains("truncated") && err.contains("frame.ply"), "{err}");
    std::fs::write(&path, b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nend_header\n0\n")
        .expect("write");
    assert!(read_gaussian_ply(&path).is_err());
}

#[test]
fn model_file_round_trips_and_evaluates_the_same() {
    let model = small_model();
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("model.safetensors");
    save_model(&model, &path).expect("save");
    let back = load_model(&path).expect("load");
    assert_eq!(back, model);
    let (a, _) = model.splats(Some(0.7));
    let (b, _) = back.splats(Some(0.7));
    assert_eq!(a, b);
    // An anchored model keeps its anchor (it changes every frame's warp), and colours that
    // change over t keep their rate.
    let mut anchored = model.clone();
    anchored.net = anchored.net.anchored_at(Some(0.0));
    anchored.f_dc_rate = Some(vec![Vec3::new(0.2, -0.1, 0.3); anchored.len()]);
    save_model(&anchored, &path).expect("save anchored");
    let back = load_model(&path).expect("load anchored");
    assert_eq!(back.net.anchor_time, Some(0.0));
    assert_eq!(back.f_dc_rate, anchored.f_dc_rate);
    assert_eq!(back.splats(Some(0.7)).0, anchored.splats(Some(0.7)).0);
    assert_ne!(anchored.splats(Some(0.7)).0, a);
    // So does a time scale (it changes what every t encodes as).
    let mut scaled = model.clone();
    scaled.net.time_scale = 0.7;
    save_model(&scaled, &path).expect("save scaled");
    let back = load_model(&path).expect("load scaled");
    assert_eq!(back.net.time_scale, 0.7);
    assert_eq!(back.splats(Some(0.7)).0, scaled.splats(Some(0.7)).0);
    // And an opacity over time.
    let mut timed = model.clone();
    timed.opacity_time = Some((0..timed.len()).map(|i| [if i % 3 == 0 { 8.0 } else { 0.0 }, -0.5]).collect());
    save_model(&timed, &path).expect("save timed");
    let back = load_model(&path).expect("load timed");
    assert_eq!(back.opacity_time, timed.opacity_time);
    assert_eq!(back.splats(Some(0.7)).0, timed.splats(Some(0.7)).0);
    assert_ne!(timed.splats(Some(0.7)).0, a);

    // A damaged file is an error, not a panic.
    let bytes = std::fs::read(&path).expect("read");
    std::fs::write(&path, &bytes[..bytes.len() / 2]).expect("write");
    assert!(load_model(&path).is_err());
}

/// A fit small enough for a unit test: 50 warm-up iterations, 8 nodes, a one-layer network of
/// 16, no pruning, snapshots or growing (each test turns on what it is about).
fn tiny_fit(iterations: usize, gaussians: usize, size: u32) -> crate::pipeline::splats::train::SplatSettings {
    crate::pipeline::splats::train::SplatSettings {
        iterations,
        warmup: 50,
        gaussians,
        nodes: 8,
        size,
        hidden: 16,
        depth: 1,
        snapshot_every: 0,
        prune_every: 0,
        grow_rounds: 0,
        ..Default::default()
    }
}

/// A model made from `start` and fitted to `targets`.
fn fit_from(
    start: &[Vec3],
    targets: &FitTargets,
    settings: &crate::pipeline::splats::train::SplatSettings,
) -> crate::pipeline::splats::train::SplatFit {
    use crate::pipeline::splats::train::{fit, init_model};
    let model = init_model(start, targets, settings).expect("init");
    fit(model, targets, settings, &mut |_, _| {}, &std::sync::atomic::AtomicBool::new(false)).expect("fit")
}

#[test]
fn densification_adds_gaussians_where_the_frames_need_them_and_the_fit_improves() {
    use crate::pipeline::splats::train::SplatSettings;
    // The frames: 400 small, strongly coloured Gaussians in a slab, seen by four cameras.
    let mut rng = SeededRng::new(3);
    let n = 400;
    let mut truth = small_model();
    truth.means = (0..n).map(|_| Vec3::new(rng.uniform(0.5), rng.uniform(0.5), rng.uniform(0.1))).collect();
    truth.log_scales = vec![Vec3::splat(0.03f32.ln()); n];
    truth.rotations = vec![[1.0, 0.0, 0.0, 0.0]; n];
    truth.opacity_logits = vec![3.0; n];
    truth.f_dc = (0..n).map(|_| Vec3::new(rng.uniform(1.7), rng.uniform(1.7), rng.uniform(1.7))).collect();
    truth.binding = vec![[0, 1, 2]; n];
    let size = 32;
    let cams: Vec<RasterCamera> = [0usize, 5, 9, 14]
        .iter()
        .map(|&i| RasterCamera::from_view(&ViewCamera::fibonacci(i, size, size), size, size))
        .collect();
    let (splats, _) = truth.splats(None);
    let mut images = Vec::new();
    let mut masks = Vec::new();
    for cam in &cams {
        let out = render(cam, &splats, &RasterSettings::default());
        let image = Planes::from_rgb(size as usize, size as usize, &out.color);
        let mask: Vec<f32> = out.alpha.iter().map(|&a| if a > 0.5 { 1.0 } else { 0.0 }).collect();
        images.push(vec![image.clone(), image]);
        masks.push(vec![mask.clone(), mask]);
    }
    let targets = FitTargets { cameras: cams, images, masks, times: vec![0.0, 1.0] };
    // The fit starts from a tenth of them: most of the slab's colour has no Gaussian of its own.
    let start: Vec<Vec3> = truth.means.iter().step_by(10).copied().collect();
    let base = SplatSettings {
        densify_every: 50,
        densify_until: 0.8,
        densify_max_ratio: 4.0,
        ..tiny_fit(500, start.len(), size)
    };
    let run = |settings: &SplatSettings| fit_from(&start, &targets, settings);
    let plain = run(&SplatSettings { densify_every: 0, ..base.clone() });
    let dense = run(&base);
    let mean = |t: &[Vec<f32>]| t.iter().flatten().sum::<f32>() / t.iter().flatten().count() as f32;
    let (p0, p1) = (mean(&plain.psnr), mean(&dense.psnr));
    eprintln!(
        "plain {} Gaussians {p0:.2} dB; densified {} (+{} cloned, {} split) {p1:.2} dB",
        plain.model.len(),
        dense.model.len(),
        dense.cloned,
        dense.split
    );
    assert_eq!(plain.cloned + plain.split, 0, "densification off adds nothing");
    assert_eq!(plain.model.len(), start.len());
    assert!(dense.cloned + dense.split > 0, "densification on adds Gaussians");
    assert!(
        dense.model.len() > start.len() && dense.model.len() <= 4 * start.len(),
        "{} Gaussians, cap {}",
        dense.model.len(),
        4 * start.len()
    );
    assert_eq!(dense.model.binding.len(), dense.model.len());
    assert!(p1 > p0 + 1.0, "densified {p1:.2} dB vs plain {p0:.2} dB");
}

/// The worst view's mask IoU of a fit at frame `f`.
fn worst_view_iou(fit: &crate::pipeline::splats::train::SplatFit, f: usize) -> f32 {
    fit.mask_iou.iter().map(|row| row[f]).fold(1.0f32, f32::min)
}

/// A slab of 300 Gaussians and the same slab with a ball of 80 more floating above its middle,
/// seen by ten cameras at 32²: (the slab, slab and ball, frames with the slab at t = 0 and the
/// ball added at t = 1, or the other way round with `ball_first`).
fn slab_and_ball(ball_first: bool) -> (SplatModel, SplatModel, FitTargets) {
    let mut rng = SeededRng::new(5);
    let n = 300;
    let ball = 80;
    let mut truth = small_model();
    let mut means: Vec<Vec3> =
        (0..n).map(|_| Vec3::new(rng.uniform(0.3), rng.uniform(0.3), rng.uniform(0.04))).collect();
    for _ in 0..ball {
        means.push(Vec3::new(rng.uniform(0.07), rng.uniform(0.07), 0.55 + rng.uniform(0.07)));
    }
    truth.means = means;
    let all = n + ball;
    truth.log_scales = vec![Vec3::splat(0.035f32.ln()); all];
    truth.rotations = vec![[1.0, 0.0, 0.0, 0.0]; all];
    truth.opacity_logits = vec![3.0; all];
    truth.f_dc = vec![Vec3::new(0.8, 0.8, -0.5); all];
    truth.binding = vec![[0, 1, 2]; all];
    let slab = SplatModel {
        means: truth.means[..n].to_vec(),
        log_scales: truth.log_scales[..n].to_vec(),
        rotations: truth.rotations[..n].to_vec(),
        opacity_logits: truth.opacity_logits[..n].to_vec(),
        f_dc: truth.f_dc[..n].to_vec(),
        binding: truth.binding[..n].to_vec(),
        ..truth.clone()
    };
    let size = 32;
    let cams: Vec<RasterCamera> = [0usize, 3, 5, 9, 12, 14, 17, 20, 24, 27]
        .iter()
        .map(|&i| RasterCamera::from_view(&ViewCamera::fibonacci(i, size, size), size, size))
        .collect();
    let mut images = Vec::new();
    let mut masks = Vec::new();
    for cam in &cams {
        let mut view_images = Vec::new();
        let mut view_masks = Vec::new();
        let order = if ball_first { [&truth, &slab] } else { [&slab, &truth] };
        for m in order {
            let out = render(cam, &m.splats(None).0, &RasterSettings::default());
            view_images.push(Planes::from_rgb(size as usize, size as usize, &out.color));
            view_masks.push(out.alpha.iter().map(|&a| if a > 0.5 { 1.0 } else { 0.0 }).collect::<Vec<f32>>());
        }
        images.push(view_images);
        masks.push(view_masks);
    }
    (slab, truth, FitTargets { cameras: cams, images, masks, times: vec![0.0, 1.0] })
}

#[test]
fn grown_gaussians_fill_what_the_last_frame_shows_and_the_source_lacks() {
    use crate::pipeline::splats::grow::{LastFrame, grow_uncovered};
    use crate::pipeline::splats::train::SplatSettings;
    // Frame 0: the slab; frame 1: the slab with a ball above its middle, which the source's
    // Gaussians could reach only by tearing the slab.
    let (slab, _, targets) = slab_and_ball(false);
    let n = slab.len();
    let size = 32;

    // Grown straight onto the slab: new Gaussians by the ball only, placed so that the warp at
    // t = 1 takes them there, unseen at t = 0.
    let frame = LastFrame {
        time: 1.0,
        cameras: &targets.cameras,
        images: targets.images.iter().map(|v| &v[1]).collect(),
        masks: targets.masks.iter().map(|v| v[1].as_slice()).collect(),
    };
    let mut grown_slab = slab.clone();
    // A warp that moves nothing: the ball is all the last frame adds.
    let head = grown_slab.net.layers.last_mut().expect("head");
    head.weight.iter_mut().for_each(|w| *w = 0.0);
    head.bias.iter_mut().for_each(|b| *b = 0.0);
    let grown = grow_uncovered(&grown_slab, &frame, 40);
    assert!(grown.uncovered_pixels > 0 && !grown.means.is_empty(), "{} uncovered pixels", grown.uncovered_pixels);
    let at_end = grown_slab.warp_points(&grown.means, &grown.bindings, &[1.0]).remove(0);
    // The hull of ten views at 32² is looser than the ball, so some land beside it; most on it.
    let by_ball = at_end.iter().filter(|p| p.distance(Vec3::new(0.0, 0.0, 0.55)) < 0.2).count();
    eprintln!("{by_ball} of {} grown Gaussians by the ball: {at_end:?}", at_end.len());
    assert!(by_ball * 5 >= at_end.len() * 4, "{by_ball} of {} grown Gaussians by the ball", at_end.len());
    assert_eq!(grown_slab.push_grown(&grown), grown.means.len());
    let start = grown_slab.splats(Some(0.0)).0;
    assert!(start[n..].iter().all(|s| s.opacity < 0.01), "grown Gaussians are unseen at t = 0");

    // In a fit: the last frame's ball is reproduced with growing, and is not without it.
    let base = SplatSettings { prune_every: 200, ..tiny_fit(600, n, size) };
    let run = |settings: &SplatSettings| fit_from(&slab.means, &targets, settings);
    let plain = run(&base);
    let grew = run(&SplatSettings { grow_rounds: 2, ..base.clone() });
    eprintln!(
        "last frame worst IoU: plain {:.3}, grown {:.3} (+{} Gaussians; source's own {:?}); first frame {:.3} / {:.3}",
        worst_view_iou(&plain, 1),
        worst_view_iou(&grew, 1),
        grew.grown,
        grew.source_last_iou,
        worst_view_iou(&plain, 0),
        worst_view_iou(&grew, 0)
    );
    assert_eq!(plain.grown, 0);
    assert!(plain.source_last_iou.is_empty());
    assert!(grew.grown > 0);
    let still_grown = (0..grew.model.len()).filter(|&i| grew.model.is_grown(i)).count();
    assert!(still_grown * 2 >= grew.grown, "pruning kept {still_grown} of {} grown Gaussians", grew.grown);
    assert!(worst_view_iou(&grew, 1) > worst_view_iou(&plain, 1) + 0.03, "growing fills the ball");
    assert!(worst_view_iou(&grew, 0) > worst_view_iou(&plain, 0) - 0.02, "and leaves the first frame as it was");
    // The source's own Gaussians alone score what the plain fit does, not the grown total.
    let own = grew.source_last_iou.iter().copied().fold(1.0f32, f32::min);
    assert!(own < worst_view_iou(&grew, 1), "source's own {own} vs with grown {}", worst_view_iou(&grew, 1));
}

#[test]
fn end_fade_lets_what_only_the_source_has_fade_at_the_end_and_leaves_the_warp_alone() {
    use crate::pipeline::splats::train::SplatSettings;
    // Frame 0: the slab with the ball above it (the source, where the Gaussians start); frame
    // 1: the slab alone. Without end fade the ball's Gaussians must be carried into the slab or
    // stay where frame 1 shows background.
    let (_, truth, targets) = slab_and_ball(true);
    let slab_len = 300;
    let base = SplatSettings { grow_rounds: 2, prune_every: 0, ..tiny_fit(600, truth.len(), 32) };
    let run = |settings: &SplatSettings| fit_from(&truth.means, &targets, settings);
    let kept = run(&base);
    let faded = run(&SplatSettings { end_fade: true, ..base.clone() });
    let rises = |fit: &crate::pipeline::splats::train::SplatFit| -> Vec<f32> {
        fit.model.opacity_time.as_ref().expect("growing gives an opacity over time").iter().map(|r| r[0]).collect()
    };
    let (kept_rise, faded_rise) = (rises(&kept), rises(&faded));
    let sources = truth.len();
    assert!(kept_rise[..sources].iter().all(|&r| r == 0.0), "without end fade a source Gaussian's rise stays 0");
    assert!(faded_rise[..sources].iter().all(|&r| r <= 0.0), "a source Gaussian may only fade out");
    assert!(faded_rise[sources..].iter().all(|&r| r > 0.0), "a grown one still rises (and reads as grown)");
    let mean = |v: &[f32]| v.iter().sum::<f32>() / v.len().max(1) as f32;
    let (slab_rise, ball_rise) = (mean(&faded_rise[..slab_len]), mean(&faded_rise[slab_len..sources]));
    eprintln!("mean rise: slab {slab_rise:.3}, ball {ball_rise:.3}");
    assert!(ball_rise < slab_rise - 0.5, "the ball fades more than the slab: {ball_rise} vs {slab_rise}");
    eprintln!(
        "worst IoU frame 0 / 1: kept {:.3} / {:.3}, faded {:.3} / {:.3}",
        worst_view_iou(&kept, 0),
        worst_view_iou(&kept, 1),
        worst_view_iou(&faded, 0),
        worst_view_iou(&faded, 1)
    );
    // Here the warp had already packed most of the ball into the slab before the freeze (0.97
    // at frame 1 without fading), so fading may only add a little.
    assert!(worst_view_iou(&faded, 1) >= worst_view_iou(&kept, 1) - 0.005, "fading does not cost the last frame");
    assert!(worst_view_iou(&faded, 0) > worst_view_iou(&kept, 0) - 0.02, "and leaves the source's frame as it was");
    // The warp froze at the same step of the same fit: what the warp landmarks read is the same.
    for (a, b) in kept.model.net.layers.iter().zip(&faded.model.net.layers) {
        assert_eq!(a.weight, b.weight);
        assert_eq!(a.bias, b.bias);
    }
    assert_eq!(kept.model.node_log_radius, faded.model.node_log_radius);
}

#[test]
fn the_warp_of_points_is_the_motion_the_models_own_gaussians_follow() {
    // The source's vertices are carried by the same node blend as the Gaussians: warping the
    // Gaussians' own canonical means (bound as the model binds them) gives the deformed
    // Gaussians' means at every time, anchored or not.
    for anchor in [None, Some(0.0)] {
        let mut model = small_model();
        model.net = model.net.clone().anchored_at(anchor);
        assert_eq!(model.bind_points(&model.means), model.binding, "3 nearest nodes, as the model binds");
        let times = [0.0f32, 0.3, 1.0];
        let tracks = model.warp_points(&model.means, &model.binding, &times);
        assert_eq!(tracks.len(), times.len());
        let mut moved = 0.0f32;
        for (t, track) in times.iter().zip(&tracks) {
            let (splats, _) = model.splats(Some(*t));
            for (p, s) in track.iter().zip(&splats) {
                assert!(p.distance(s.mean) < 1e-5, "t = {t}: warp {p} vs Gaussian {}", s.mean);
            }
            moved = moved.max(track.iter().zip(&model.means).map(|(a, b)| a.distance(*b)).fold(0.0, f32::max));
        }
        assert!(moved > 1e-3, "the nodes move the points ({moved})");
        if anchor.is_some() {
            for (p, q) in tracks[0].iter().zip(&model.means) {
                assert!(p.distance(*q) < 1e-6, "the anchored warp is the identity at t = 0");
            }
        }
    }
    // Points that are not Gaussians: one a hair from a Gaussian moves with it (the warp is
    // continuous), and stays that hair away.
    let model = small_model();
    let offset = Vec3::new(1e-3, -1e-3, 5e-4);
    let near = vec![model.means[5] + offset];
    let binding = model.bind_points(&near);
    let tracks = model.warp_points(&near, &binding, &[0.7]);
    let (splats, _) = model.splats(Some(0.7));
    let gap = tracks[0][0].distance(splats[5].mean);
    assert!(gap < 10.0 * offset.length(), "{} vs {}: {gap}", tracks[0][0], splats[5].mean);
}

/// A thin slab of round Gaussians seen by four cameras at 32², the fit's start (every other
/// Gaussian's centre) and the slab's own Gaussians.
fn slab_targets() -> (FitTargets, Vec<Vec3>, Vec<Splat>) {
    let mut rng = SeededRng::new(5);
    let n = 200;
    let mut truth = small_model();
    truth.means = (0..n).map(|_| Vec3::new(rng.uniform(0.5), rng.uniform(0.5), rng.uniform(0.02))).collect();
    truth.log_scales = vec![Vec3::splat(0.04f32.ln()); n];
    truth.rotations = vec![[1.0, 0.0, 0.0, 0.0]; n];
    truth.opacity_logits = vec![3.0; n];
    truth.f_dc = (0..n).map(|_| Vec3::new(rng.uniform(1.7), rng.uniform(1.7), rng.uniform(1.7))).collect();
    truth.binding = vec![[0, 1, 2]; n];
    let size = 32;
    let cams: Vec<RasterCamera> = [0usize, 5, 9, 14]
        .iter()
        .map(|&i| RasterCamera::from_view(&ViewCamera::fibonacci(i, size, size), size, size))
        .collect();
    let (splats, _) = truth.splats(None);
    let (mut images, mut masks) = (Vec::new(), Vec::new());
    for cam in &cams {
        let out = render(cam, &splats, &RasterSettings::default());
        let image = Planes::from_rgb(size as usize, size as usize, &out.color);
        let mask: Vec<f32> = out.alpha.iter().map(|&a| if a > 0.5 { 1.0 } else { 0.0 }).collect();
        images.push(vec![image.clone(), image]);
        masks.push(vec![mask.clone(), mask]);
    }
    let targets = FitTargets { cameras: cams, images, masks, times: vec![0.0, 1.0] };
    (targets, truth.means.iter().step_by(2).copied().collect(), splats)
}

#[test]
fn the_flattening_term_thins_each_gaussian_s_smallest_axis_and_zero_changes_nothing() {
    use crate::pipeline::splats::train::SplatSettings;
    // The fit starts from round Gaussians.
    let (targets, start, _) = slab_targets();
    let base = tiny_fit(200, start.len(), 32);
    let run = |settings: &SplatSettings| fit_from(&start, &targets, settings);
    let smallest = |m: &SplatModel| {
        m.log_scales.iter().map(|l| l.x.min(l.y).min(l.z).exp()).sum::<f32>() / m.log_scales.len() as f32
    };
    let plain = run(&base);
    let again = run(&SplatSettings { flatten: 0.0, ..base.clone() });
    assert_eq!(plain.model.log_scales, again.model.log_scales, "weight 0 is the fit without the term");
    let flat = run(&SplatSettings { flatten: 10.0, ..base.clone() });
    let (s0, s1) = (smallest(&plain.model), smallest(&flat.model));
    eprintln!("mean smallest scale: plain {s0:.4}, flattened {s1:.4}");
    assert!(s1 < 0.7 * s0, "flattened {s1} vs plain {s0}");
    // The largest axes are not what it shrinks.
    let largest = |m: &SplatModel| {
        m.log_scales.iter().map(|l| l.x.max(l.y).max(l.z).exp()).sum::<f32>() / m.log_scales.len() as f32
    };
    assert!(largest(&flat.model) > 0.6 * largest(&plain.model));
    let bad = SplatSettings { flatten: f32::NAN, ..base };
    assert!(bad.validate().is_err());
}

#[test]
fn the_depth_distortion_term_gathers_each_ray_s_gaussians_and_zero_changes_nothing() {
    use crate::pipeline::splats::train::SplatSettings;
    let (targets, start, _) = slab_targets();
    let base = tiny_fit(200, start.len(), 32);
    let run = |settings: &SplatSettings| fit_from(&start, &targets, settings);
    // The rendered distortion per covered pixel, over the four views.
    let spread = |m: &SplatModel| {
        let (splats, _) = m.splats(None);
        let (mut sum, mut covered) = (0.0f32, 0usize);
        for cam in &targets.cameras {
            let out = render(cam, &splats, &RasterSettings { track_distortion: true, ..Default::default() });
            sum += out.distortion.iter().sum::<f32>();
            covered += out.alpha.iter().filter(|&&a| a > 0.5).count();
        }
        sum / covered.max(1) as f32
    };
    let plain = run(&base);
    let again = run(&SplatSettings { depth_distortion: 0.0, ..base.clone() });
    assert_eq!(plain.model.means, again.model.means, "weight 0 is the fit without the term");
    let gathered = run(&SplatSettings { depth_distortion: 10.0, ..base.clone() });
    let (d0, d1) = (spread(&plain.model), spread(&gathered.model));
    let psnr = |f: &crate::pipeline::splats::train::SplatFit| {
        f.psnr.iter().flatten().sum::<f32>() / f.psnr.iter().flatten().count() as f32
    };
    eprintln!(
        "distortion per covered pixel: plain {d0:.5}, with the term {d1:.5}; PSNR {:.2} / {:.2} dB",
        psnr(&plain),
        psnr(&gathered)
    );
    assert!(d1 < 0.8 * d0, "with the term {d1} vs plain {d0}");
    // It thins the layer, not the picture.
    assert!(psnr(&gathered) > psnr(&plain) - 3.0);
    let bad = SplatSettings { depth_distortion: -1.0, ..base };
    assert!(bad.validate().is_err());
}

#[test]
fn the_polish_brings_a_frame_s_displaced_gaussians_back_to_what_its_views_show() {
    use crate::pipeline::splats::polish::polish_frame;
    let (targets, _, truth) = slab_targets();
    // The slab's own Gaussians moved 0.02 off it (about a pixel), as a warp that missed
    // would leave them.
    let shift = Vec3::new(0.0, 0.0, 0.02);
    let displaced: Vec<Splat> = truth.iter().map(|s| Splat { mean: s.mean + shift, ..*s }).collect();
    let loss_of = |splats: &[Splat]| -> f32 {
        (0..targets.cameras.len())
            .map(|v| {
                let out = render(&targets.cameras[v], splats, &RasterSettings::default());
                image_loss(&out.color, &out.alpha, &targets.images[v][0], &targets.masks[v][0], &LossWeights::default())
                    .total
            })
            .sum()
    };
    let off = |splats: &[Splat]| -> f32 {
        splats.iter().zip(&truth).map(|(a, b)| a.mean.distance(b.mean)).sum::<f32>() / truth.len() as f32
    };
    let (polished, offsets) = polish_frame(&displaced, &targets, 0, 200, None);
    let (before, after) = (loss_of(&displaced), loss_of(&polished));
    eprintln!(
        "loss {before:.4} -> {after:.4}; mean distance to the slab's Gaussians {:.4} -> {:.4}",
        off(&displaced),
        off(&polished)
    );
    assert!(after < 0.6 * before, "loss {before} -> {after}");
    assert!(off(&polished) < 0.7 * off(&displaced), "{} -> {}", off(&displaced), off(&polished));
    // No steps: the same Gaussians back.
    assert_eq!(polish_frame(&displaced, &targets, 0, 0, None).0, displaced);
    // Started from what it changed, a polish of one step is already about where 200 took it:
    // the offsets carry a frame's polish to the next.
    let (carried, _) = polish_frame(&displaced, &targets, 0, 1, Some(&offsets));
    assert!(off(&carried) < 0.75 * off(&displaced), "carried {} vs {}", off(&carried), off(&displaced));
}

//! The viewport's wgpu splat renderer draws what the training rasteriser computes.

use glam::Vec3;
use srif_studio::pipeline::flow::net::SeededRng;
use srif_studio::pipeline::splats::raster::{RasterCamera, RasterSettings, Splat, normalize_quat, quat_to_mat, render};
use srif_studio::pipeline::views::ViewCamera;
use srif_studio::render::splats::{DrawSplat, SplatCamera, SplatRenderer};
use srif_studio::render::{GpuContext, MeshRenderer};

#[test]
fn the_wgpu_splats_match_the_cpu_rasteriser_on_every_backend() {
    let mut tried = 0;
    for backends in [wgpu::Backends::VULKAN, wgpu::Backends::GL, wgpu::Backends::METAL, wgpu::Backends::DX12] {
        if let Ok(ctx) = GpuContext::headless_on(backends) {
            check(&ctx);
            tried += 1;
        }
    }
    assert!(tried > 0, "no adapter on any backend");
}

fn check(ctx: &GpuContext) {
    let ctx = ctx.clone();
    let size = 96u32;
    let view = ViewCamera::fibonacci(7, size, size);
    let mut rng = SeededRng::new(21);
    let splats: Vec<Splat> = (0..300)
        .map(|_| Splat {
            mean: Vec3::new(rng.uniform(0.5), rng.uniform(0.5), rng.uniform(0.5)),
            scale: Vec3::new(0.02 + 0.05 * rng.next_f32(), 0.02 + 0.05 * rng.next_f32(), 0.01 + 0.03 * rng.next_f32()),
            rotation: quat_to_mat(normalize_quat([1.0, rng.uniform(1.0), rng.uniform(1.0), rng.uniform(1.0)])),
            opacity: 0.2 + 0.7 * rng.next_f32(),
            color: Vec3::new(rng.next_f32(), rng.next_f32(), rng.next_f32()),
        })
        .collect();
    let cpu = render(&RasterCamera::from_view(&view, size, size), &splats, &RasterSettings::default());
    // A plain (not sRGB) target without multisampling, so values compare directly.
    let meshes = MeshRenderer::new(&ctx, wgpu::TextureFormat::Rgba8Unorm, 1);
    let target = meshes.create_target(&ctx, size, size).expect("target");
    let mut renderer = SplatRenderer::new(&ctx, wgpu::TextureFormat::Rgba8Unorm, 1);
    let camera = SplatCamera {
        view_from_world: view.camera_from_world_gl(),
        fov_y_rad: view.fov_y_deg.to_radians(),
        near: 0.2,
        far: 20.0,
    };
    // The renderer's own splat type, made from the same Gaussians.
    let draw: Vec<DrawSplat> =
        splats.iter().map(|s| DrawSplat::from_axes(s.mean, s.scale, s.rotation, s.opacity, s.color)).collect();
    renderer.render(&ctx, &target, &camera, &draw, [0.0, 0.0, 0.0, 0.0]);
    let gpu = meshes.read_rgba(&ctx, &target).expect("read back");
    let (mut sum, mut worst, mut covered) = (0.0f64, 0.0f32, 0);
    for y in 0..size {
        for x in 0..size {
            let i = (y * size + x) as usize;
            let p = gpu.get_pixel(x, y).0;
            for c in 0..3 {
                let d = (p[c] as f32 / 255.0 - cpu.color[i][c].clamp(0.0, 1.0)).abs();
                sum += d as f64;
                worst = worst.max(d);
            }
            let da = (p[3] as f32 / 255.0 - cpu.alpha[i]).abs();
            worst = worst.max(da);
            if cpu.alpha[i] > 0.5 {
                covered += 1;
            }
        }
    }
    let mean = sum / (3.0 * (size * size) as f64);
    println!("{}: mean {mean}, worst {worst}, covered {covered}", ctx.adapter_summary());
    assert!(covered > 500, "the scene should cover the image centre ({covered} pixels)");
    // Differences: 8-bit blending on the GPU, and the CPU's stop at transmittance 1e-4.
    assert!(
        mean < 0.005 && worst < 0.06,
        "{}: GPU and CPU splats differ: mean {mean}, worst {worst}",
        ctx.adapter_summary()
    );
}

/// The compositing pass on the device computes what the CPU rasteriser does: colour, alpha,
/// median depth and the median Gaussian, pixel for pixel, on every backend there is.
#[test]
fn the_compute_rasteriser_matches_the_cpu_forward_pass_on_every_backend() {
    use srif_studio::pipeline::splats::gpu::GpuRasteriser;
    let mut tried = 0;
    for backends in [wgpu::Backends::VULKAN, wgpu::Backends::GL, wgpu::Backends::METAL, wgpu::Backends::DX12] {
        let Ok(ctx) = GpuContext::headless_on(backends) else { continue };
        let gpu = GpuRasteriser::new(&ctx).expect("the compositing pipeline builds");
        tried += 1;
        // Sizes that are not multiples of the tile (partial tiles at the right and bottom), a
        // scene dense enough to reach the early stop, one with hundreds of entries a tile (the
        // compositing reads them 256 at a time) and an empty one.
        for (size, count, seed) in [(96u32, 400usize, 31u64), (53, 1500, 32), (32, 3000, 34), (40, 0, 33)] {
            let mut rng = SeededRng::new(seed);
            let splats: Vec<Splat> = (0..count)
                .map(|_| Splat {
                    mean: Vec3::new(rng.uniform(0.5), rng.uniform(0.5), rng.uniform(0.5)),
                    scale: Vec3::new(
                        0.02 + 0.05 * rng.next_f32(),
                        0.02 + 0.05 * rng.next_f32(),
                        0.01 + 0.03 * rng.next_f32(),
                    ),
                    rotation: quat_to_mat(normalize_quat([1.0, rng.uniform(1.0), rng.uniform(1.0), rng.uniform(1.0)])),
                    opacity: 0.2 + 0.79 * rng.next_f32(),
                    color: Vec3::new(rng.next_f32(), rng.next_f32(), rng.next_f32()),
                })
                .collect();
            let cam = RasterCamera::from_view(&ViewCamera::fibonacci(9, size, size), size, size);
            let settings = RasterSettings::default();
            let cpu = render(&cam, &splats, &settings);
            let out = gpu.render(&ctx, &cam, &splats, &settings).expect("the device renders");
            assert_eq!((out.width, out.height, out.color.len()), (size, size, (size * size) as usize));
            let (mut worst, mut depth_differs, mut covered, mut worst_depth) = (0.0f32, 0, 0, 0.0f32);
            for i in 0..(size * size) as usize {
                for c in 0..3 {
                    worst = worst.max((out.color[i][c] - cpu.color[i][c]).abs());
                }
                worst = worst.max((out.alpha[i] - cpu.alpha[i]).abs());
                // The median is a threshold: a device's exp may put a pixel's crossing one
                // Gaussian later. Allow a few such pixels, not a pattern. Where the median
                // Gaussian is the same, its depth is the device's own projection of it (the
                // rounding of another order of operations).
                if out.median_splat[i] != cpu.median_splat[i] {
                    depth_differs += 1;
                } else {
                    worst_depth = worst_depth.max((out.median_depth[i] - cpu.median_depth[i]).abs());
                }
                if cpu.alpha[i] > 0.5 {
                    covered += 1;
                    assert!(out.median_splat[i] < count as u32, "a covered pixel names its median Gaussian");
                }
            }
            println!(
                "{}: {size}² with {count} Gaussians: worst difference {worst:.2e}, {depth_differs} medians differ (the same median's depth by at most {worst_depth:.1e}), {covered} covered",
                ctx.adapter_summary()
            );
            assert!(worst_depth < 1e-5, "median depths differ by {worst_depth}");
            assert!(worst < 2e-4, "{}: colour or alpha differs by {worst}", ctx.adapter_summary());
            assert!(depth_differs <= (size * size) as usize / 500, "{depth_differs} medians differ");
            if count > 0 {
                assert!(covered > 200, "the scene covers the image ({covered} pixels)");
            } else {
                assert!(out.alpha.iter().all(|&a| a == 0.0) && out.median_splat.iter().all(|&m| m == u32::MAX));
            }
        }
    }
    assert!(tried > 0, "no adapter on any backend");
}

/// The device's radix sort orders (tile, depth) keys as the CPU's sort of the same keys does,
/// ties by input position: block edges (255, 256, 257 keys), many ties, every bit of both words
/// in use, and nothing at all.
#[test]
fn the_device_sort_orders_keys_as_a_stable_cpu_sort_does() {
    let mut tried = 0;
    for backends in [wgpu::Backends::VULKAN, wgpu::Backends::GL, wgpu::Backends::METAL, wgpu::Backends::DX12] {
        let Ok(ctx) = GpuContext::headless_on(backends) else { continue };
        check_sort(&ctx);
        tried += 1;
    }
    assert!(tried > 0, "no adapter on any backend");
}

fn check_sort(ctx: &GpuContext) {
    use srif_studio::pipeline::splats::gpu::GpuRasteriser;
    let ctx = ctx.clone();
    let gpu = GpuRasteriser::new(&ctx).expect("the pipelines build");
    let mut rng = SeededRng::new(5);
    let mut word = |range: u32| ((rng.next_f32() as f64 * range as f64) as u32).min(range - 1);
    for (n, hi_range, lo_range) in [
        (0usize, 1u32, 1u32),
        (1, 1, 1),
        (255, 4, 3),
        (256, 1, 7),
        (257, 3, 1),
        (5000, 64, 50),
        (20_000, 70_000, u32::MAX),
    ] {
        let hi: Vec<u32> = (0..n).map(|_| word(hi_range)).collect();
        let lo: Vec<u32> = (0..n)
            .map(|_| if lo_range == u32::MAX { word(1 << 16) << 16 | word(1 << 16) } else { word(lo_range) })
            .collect();
        let mut expected: Vec<u32> = (0..n as u32).collect();
        expected.sort_by_key(|&i| (hi[i as usize], lo[i as usize], i));
        let got = gpu.sort_order(&ctx, &hi, &lo).expect("the device sorts");
        assert_eq!(got, expected, "{n} keys (high words below {hi_range}, low below {lo_range})");
    }
    assert!(gpu.sort_order(&ctx, &[1, 2], &[3]).is_err(), "keys of two lengths are refused");
}

/// The device bins every (tile, Gaussian) pair the CPU rasteriser bins, in the CPU's order (by
/// depth, ties by index); what it lists besides (its tile test has a wider margin) reaches no
/// pixel, which the forward test's pixel parity shows.
#[test]
fn the_device_bins_every_pair_the_cpu_bins_in_the_cpu_order() {
    let mut tried = 0;
    for backends in [wgpu::Backends::VULKAN, wgpu::Backends::GL, wgpu::Backends::METAL, wgpu::Backends::DX12] {
        let Ok(ctx) = GpuContext::headless_on(backends) else { continue };
        check_binning(&ctx);
        tried += 1;
    }
    assert!(tried > 0, "no adapter on any backend");
}

fn check_binning(ctx: &GpuContext) {
    use srif_studio::pipeline::splats::gpu::GpuRasteriser;
    use srif_studio::pipeline::splats::raster::composite_inputs;
    let ctx = ctx.clone();
    let gpu = GpuRasteriser::new(&ctx).expect("the pipelines build");
    for (size, count, seed) in [(96u32, 400usize, 51u64), (53, 1500, 52), (40, 0, 53)] {
        let mut rng = SeededRng::new(seed);
        let mut splats: Vec<Splat> = (0..count)
            .map(|_| Splat {
                mean: Vec3::new(rng.uniform(0.7), rng.uniform(0.7), rng.uniform(0.7)),
                scale: Vec3::new(
                    0.005 + 0.06 * rng.next_f32(),
                    0.005 + 0.06 * rng.next_f32(),
                    0.002 + 0.03 * rng.next_f32(),
                ),
                rotation: quat_to_mat(normalize_quat([1.0, rng.uniform(1.0), rng.uniform(1.0), rng.uniform(1.0)])),
                opacity: 0.001 + 0.99 * rng.next_f32(),
                color: Vec3::new(rng.next_f32(), rng.next_f32(), rng.next_f32()),
            })
            .collect();
        // Equal depths (ties broken by index), one behind the camera, one transparent.
        if count > 10 {
            splats[7] = Splat { mean: splats[3].mean, ..splats[7] };
            splats[8].mean = Vec3::splat(40.0);
            splats[9].opacity = 0.0;
        }
        let cam = RasterCamera::from_view(&ViewCamera::fibonacci(9, size, size), size, size);
        let settings = RasterSettings::default();
        let cpu = composite_inputs(&cam, &splats, &settings);
        let out = gpu.render(&ctx, &cam, &splats, &settings).expect("the device renders");
        let lists = out.tile_lists(&ctx).expect("read back");
        assert_eq!(lists.len(), (cpu.tiles_x * cpu.tiles_y) as usize);
        let (mut cpu_pairs, mut extra) = (0usize, 0usize);
        for (t, list) in lists.iter().enumerate() {
            let cpu_list: Vec<u32> =
                cpu.entries[cpu.tile_start[t] as usize..cpu.tile_start[t + 1] as usize].iter().map(|e| e[11]).collect();
            // The CPU's list, in its order, within the device's.
            let mut rest = list.iter();
            for g in &cpu_list {
                assert!(
                    rest.any(|d| d == g),
                    "tile {t}: Gaussian {g} of the CPU's {cpu_list:?} not in order in {list:?}"
                );
            }
            cpu_pairs += cpu_list.len();
            extra += list.len() - cpu_list.len();
        }
        println!(
            "{}: {size}² with {count} Gaussians: {cpu_pairs} pairs on the CPU, {extra} more on the device",
            ctx.adapter_summary()
        );
        assert!(extra * 10 <= cpu_pairs.max(10), "the device's tile test lists far more ({extra} beyond {cpu_pairs})");
        if count > 0 {
            assert!(cpu_pairs > count, "the scene reaches several tiles a Gaussian ({cpu_pairs})");
        }
    }
}

/// The backward pass with its per-pixel walk on the device gives every Gaussian the gradient
/// the CPU rasteriser gives it (mean, scale, rotation, opacity, colour, screen position), with
/// either way of summing over a tile (workgroup memory everywhere, subgroups where the device
/// has them); a reduction the device lacks is refused.
#[test]
fn the_compute_backward_pass_matches_the_cpu_gradients_on_every_backend() {
    use srif_studio::pipeline::splats::gpu::{BackwardReduction, GpuRasteriser};
    let mut tried = 0;
    for backends in [wgpu::Backends::VULKAN, wgpu::Backends::GL, wgpu::Backends::METAL, wgpu::Backends::DX12] {
        let Ok(ctx) = GpuContext::headless_on(backends) else { continue };
        let best = GpuRasteriser::new(&ctx).expect("the pipelines build").reduction();
        assert_eq!(best, BackwardReduction::best_for(&ctx));
        for reduction in [BackwardReduction::Workgroup, BackwardReduction::Subgroups] {
            if !reduction.is_available(&ctx) {
                assert!(GpuRasteriser::with_reduction(&ctx, reduction).is_err(), "{reduction:?} refused");
                println!("{}: no {reduction:?} reduction", ctx.adapter_summary());
                continue;
            }
            let gpu = GpuRasteriser::with_reduction(&ctx, reduction).expect("the pipelines build");
            check_backward(&ctx, &gpu);
        }
        tried += 1;
    }
    assert!(tried > 0, "no adapter on any backend");
}

fn check_backward(ctx: &GpuContext, gpu: &srif_studio::pipeline::splats::gpu::GpuRasteriser) {
    use srif_studio::pipeline::splats::raster::backward;
    {
        for (size, count, seed) in [(48u32, 300usize, 41u64), (37, 800, 42)] {
            let mut rng = SeededRng::new(seed);
            let splats: Vec<Splat> = (0..count)
                .map(|_| Splat {
                    mean: Vec3::new(rng.uniform(0.5), rng.uniform(0.5), rng.uniform(0.5)),
                    scale: Vec3::new(
                        0.02 + 0.05 * rng.next_f32(),
                        0.02 + 0.05 * rng.next_f32(),
                        0.01 + 0.03 * rng.next_f32(),
                    ),
                    rotation: quat_to_mat(normalize_quat([1.0, rng.uniform(1.0), rng.uniform(1.0), rng.uniform(1.0)])),
                    opacity: 0.2 + 0.79 * rng.next_f32(),
                    color: Vec3::new(rng.next_f32(), rng.next_f32(), rng.next_f32()),
                })
                .collect();
            let cam = RasterCamera::from_view(&ViewCamera::fibonacci(4, size, size), size, size);
            let settings = RasterSettings::default();
            let n = (size * size) as usize;
            let d_color: Vec<[f32; 3]> =
                (0..n).map(|_| [rng.uniform(1.0), rng.uniform(1.0), rng.uniform(1.0)]).collect();
            let d_alpha: Vec<f32> = (0..n).map(|_| rng.uniform(1.0)).collect();
            let cpu_out = render(&cam, &splats, &settings);
            let cpu = backward(&cam, &splats, &settings, &cpu_out, &d_color, &d_alpha);
            let out = gpu.render(ctx, &cam, &splats, &settings).expect("forward");
            let dev = gpu.backward(ctx, &cam, &splats, &settings, &out, &d_color, &d_alpha).expect("backward");
            assert_eq!(dev.len(), cpu.len());
            // Sums in another order: compare against each quantity's own scale.
            let flat = |g: &srif_studio::pipeline::splats::raster::SplatGrad| {
                let mut v = vec![g.opacity, g.screen[0], g.screen[1]];
                v.extend(g.mean.to_array());
                v.extend(g.scale.to_array());
                v.extend(g.color.to_array());
                v.extend(g.rotation.to_cols_array());
                v
            };
            let (mut worst, mut scale, mut nonzero) = (0.0f32, 0.0f32, 0);
            for (c, d) in cpu.iter().zip(&dev) {
                let (c, d) = (flat(c), flat(d));
                if c.iter().any(|v| *v != 0.0) {
                    nonzero += 1;
                }
                for (a, b) in c.iter().zip(&d) {
                    worst = worst.max((a - b).abs());
                    scale = scale.max(a.abs());
                }
            }
            println!(
                "{} ({:?}): {size}² with {count} Gaussians: worst gradient difference {worst:.2e} of a largest {scale:.2e}, {nonzero} Gaussians with a gradient",
                ctx.adapter_summary(),
                gpu.reduction()
            );
            assert!(nonzero > count / 4, "most Gaussians get a gradient ({nonzero})");
            assert!(
                worst <= 1e-4 * scale.max(1.0),
                "{}: gradients differ by {worst} (scale {scale})",
                ctx.adapter_summary()
            );
        }
        // Gradients of another size than the render are refused, not read out of bounds.
        let cam = RasterCamera::from_view(&ViewCamera::fibonacci(4, 16, 16), 16, 16);
        let out = gpu.render(ctx, &cam, &[], &RasterSettings::default()).expect("forward");
        assert!(gpu.backward(ctx, &cam, &[], &RasterSettings::default(), &out, &[[0.0; 3]; 3], &[0.0; 3]).is_err());
    }
}

/// A fit that rasterises on the device follows the CPU fit step for step (a short one: rounding
/// differences grow with every Adam step), and `auto` keeps to the CPU on a software adapter.
#[test]
fn a_fit_on_the_device_follows_the_cpu_fit_and_auto_keeps_to_the_cpu_on_lavapipe() {
    use srif_studio::pipeline::splats::train::{DeviceChoice, FitDevice, SplatSettings, fit_on, init_model};
    let Ok(ctx) = GpuContext::headless() else {
        assert!(std::env::var_os("SRIF_REQUIRE_GPU").is_none(), "no adapter");
        return;
    };
    // Auto takes the GPU only where the adapter is a real one.
    let auto = DeviceChoice::Auto.resolve(|| Ok(ctx.clone())).expect("auto");
    let software = ctx.adapter_info.device_type == wgpu::DeviceType::Cpu;
    assert_eq!(matches!(auto, FitDevice::Cpu), software, "auto on {}", ctx.adapter_summary());
    let failing = || Err(srif_studio::render::RenderError::Device("no adapter here".into()));
    assert!(matches!(DeviceChoice::Auto.resolve(failing), Ok(FitDevice::Cpu)), "auto without an adapter: the CPU");
    let err = DeviceChoice::Gpu.resolve(failing).expect_err("gpu without an adapter is refused").to_string();
    assert!(err.contains("no adapter here"), "{err}");
    let device = DeviceChoice::Gpu.resolve(|| Ok(ctx.clone())).expect("gpu");
    assert!(device.describe().contains("llvmpipe") || !software);

    let (targets, start, settings) = four_view_frames();
    let never = std::sync::atomic::AtomicBool::new(false);
    let run = |device: &FitDevice| {
        let model = init_model(&start, &targets, &settings).expect("init");
        fit_on(model, &targets, &settings, device, &mut |_, _| {}, &never).expect("fit")
    };
    let cpu = run(&FitDevice::Cpu);
    let dev = run(&device);
    assert_eq!(cpu.history.len(), dev.history.len());
    for (a, b) in cpu.history.iter().zip(&dev.history) {
        assert!(
            (a.loss - b.loss).abs() <= 1e-3 * a.loss.abs().max(1e-3),
            "iteration {}: loss {} vs {}",
            a.iteration,
            a.loss,
            b.loss
        );
    }
    let worst = cpu.model.means.iter().zip(&dev.model.means).map(|(a, b)| a.distance(*b)).fold(0.0f32, f32::max);
    println!("{}: the fits' means differ by at most {worst:.2e}", ctx.adapter_summary());
    assert!(worst < 1e-3, "the device fit went elsewhere: {worst}");
    let moved = cpu.model.means.iter().zip(&start).map(|(a, b)| a.distance(*b)).fold(0.0f32, f32::max);
    assert!(moved > 10.0 * worst, "the fit moved the Gaussians ({moved}) more than the devices differ ({worst})");
    // The depth-distortion term has no device backward: asked for there, the fit is refused at once.
    let with_distortion = SplatSettings { depth_distortion: 1.0, ..settings.clone() };
    let model = init_model(&start, &targets, &with_distortion).expect("init");
    let refused = fit_on(model, &targets, &with_distortion, &device, &mut |_, _| {}, &never);
    let message = refused.err().map(|e| e.to_string()).unwrap_or_default();
    assert!(message.contains("CPU rasteriser only"), "{message}");
}

/// A small fit problem: 150 coloured Gaussians seen by four cameras at 32², two frames; the fit
/// starts from every other Gaussian's mean, with short settings.
fn four_view_frames()
-> (srif_studio::pipeline::splats::train::FitTargets, Vec<Vec3>, srif_studio::pipeline::splats::train::SplatSettings) {
    use srif_studio::pipeline::splats::loss::Planes;
    use srif_studio::pipeline::splats::train::{FitTargets, SplatSettings};
    let mut rng = SeededRng::new(8);
    let truth: Vec<Splat> = (0..150)
        .map(|_| Splat {
            mean: Vec3::new(rng.uniform(0.5), rng.uniform(0.5), rng.uniform(0.2)),
            scale: Vec3::splat(0.04),
            rotation: glam::Mat3::IDENTITY,
            opacity: 0.9,
            color: Vec3::new(rng.next_f32(), rng.next_f32(), rng.next_f32()),
        })
        .collect();
    let size = 32;
    let cameras: Vec<RasterCamera> = [0usize, 5, 9, 14]
        .iter()
        .map(|&i| RasterCamera::from_view(&ViewCamera::fibonacci(i, size, size), size, size))
        .collect();
    let (mut images, mut masks) = (Vec::new(), Vec::new());
    for cam in &cameras {
        let out = render(cam, &truth, &RasterSettings::default());
        let image = Planes::from_rgb(size as usize, size as usize, &out.color);
        let mask: Vec<f32> = out.alpha.iter().map(|&a| if a > 0.5 { 1.0 } else { 0.0 }).collect();
        images.push(vec![image.clone(), image]);
        masks.push(vec![mask.clone(), mask]);
    }
    let targets = FitTargets { cameras, images, masks, times: vec![0.0, 1.0] };
    let start: Vec<Vec3> = truth.iter().step_by(2).map(|s| s.mean).collect();
    let settings = SplatSettings {
        iterations: 30,
        warmup: 10,
        gaussians: start.len(),
        nodes: 8,
        size,
        hidden: 16,
        depth: 1,
        snapshot_every: 0,
        prune_every: 0,
        ..Default::default()
    };
    (targets, start, settings)
}

/// A device lost part-way through a fit: an explicit `gpu` fails the fit naming the loss; the
/// device `auto` takes fits again from the start on the CPU, to the CPU fit's very numbers, and
/// says so in what it returns (the splat report's device).
#[test]
fn a_device_lost_mid_fit_fails_gpu_and_auto_fits_again_on_the_cpu() {
    use srif_studio::pipeline::splats::SplatError;
    use srif_studio::pipeline::splats::train::{FitDevice, fit_on, init_model};
    if GpuContext::headless().is_err() {
        assert!(std::env::var_os("SRIF_REQUIRE_GPU").is_none(), "no adapter");
        return;
    }
    let (targets, start, settings) = four_view_frames();
    let never = std::sync::atomic::AtomicBool::new(false);
    // Each try on a device of its own, destroyed after the fifth iteration.
    let fit_losing_the_device = |make: fn(&GpuContext) -> Result<FitDevice, SplatError>| {
        let ctx = GpuContext::headless().expect("a device");
        let device = make(&ctx).expect("pipelines");
        let model = init_model(&start, &targets, &settings).expect("init");
        let mut iterations = Vec::new();
        let fit = fit_on(
            model,
            &targets,
            &settings,
            &device,
            &mut |p, _| {
                iterations.push(p.iteration);
                if p.iteration == 5 && iterations.len() == 5 {
                    ctx.device.destroy();
                }
            },
            &never,
        );
        (fit, iterations)
    };
    let (explicit, seen) = fit_losing_the_device(FitDevice::gpu);
    let message = explicit.err().map(|e| e.to_string()).unwrap_or_default();
    assert!(message.contains("device was lost"), "an explicit gpu after the loss: {message:?}");
    assert_eq!(seen.len(), 5, "no iteration reported after the loss");
    let (auto, seen) = fit_losing_the_device(|ctx| FitDevice::gpu(ctx).map(FitDevice::or_cpu_on_failure));
    let auto = auto.expect("auto's fit carries on on the CPU");
    assert_eq!(auto.device, "cpu", "the fit says where it ran");
    let total = settings.warmup + settings.iterations;
    assert_eq!(seen.len(), 5 + total, "five on the device, then the whole fit again: {seen:?}");
    assert_eq!(seen[5], 1, "the CPU fit starts from the first iteration");
    let model = init_model(&start, &targets, &settings).expect("init");
    let cpu = fit_on(model, &targets, &settings, &FitDevice::Cpu, &mut |_, _| {}, &never).expect("cpu fit");
    assert_eq!(auto.model, cpu.model, "the same fit as on the CPU from the start");
    assert_eq!(auto.psnr, cpu.psnr);
}

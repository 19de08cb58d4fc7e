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
        // scene dense enough to reach the early stop, and an empty one.
        for (size, count, seed) in [(96u32, 400usize, 31u64), (53, 1500, 32), (40, 0, 33)] {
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
            let (mut worst, mut depth_differs, mut covered) = (0.0f32, 0, 0);
            for i in 0..(size * size) as usize {
                for c in 0..3 {
                    worst = worst.max((out.color[i][c] - cpu.color[i][c]).abs());
                }
                worst = worst.max((out.alpha[i] - cpu.alpha[i]).abs());
                // The median is a threshold: a device's exp may put a pixel's crossing one
                // Gaussian later. Allow a few such pixels, not a pattern.
                if out.median_depth[i] != cpu.median_depth[i] || out.median_splat[i] != cpu.median_splat[i] {
                    depth_differs += 1;
                }
                if cpu.alpha[i] > 0.5 {
                    covered += 1;
                    assert!(out.median_splat[i] < count as u32, "a covered pixel names its median Gaussian");
                }
            }
            println!(
                "{}: {size}² with {count} Gaussians: worst difference {worst:.2e}, {depth_differs} medians differ, {covered} covered",
                ctx.adapter_summary()
            );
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

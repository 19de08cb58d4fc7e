//! The render paths on every backend this machine offers (lavapipe's Vulkan and Mesa's GL in
//! CI): stage 1's colour, depth maps and masks and the splat renderer agree across backends.
//! On GL, R32Float is not renderable, so depth maps go through the RGBA8-packed path.

mod common;

use srif_studio::geometry::io::{LoadOptions, load_mesh};
use srif_studio::geometry::transform::{CenterMode, NormalizedMesh};
use srif_studio::pipeline::views::{ViewsSettings, render_views};
use srif_studio::render::GpuContext;
use std::path::Path;
use std::sync::atomic::AtomicBool;

#[test]
fn views_render_the_same_on_every_backend() {
    let mesh = load_mesh(
        &Path::new(env!("CARGO_MANIFEST_DIR")).join("assets/teapot_a.obj"),
        &LoadOptions { weld: true, weld_tolerance: 0.0 },
    )
    .expect("teapot")
    .mesh;
    let mesh = NormalizedMesh::new(&mesh, CenterMode::BoundingBox).expect("normalise").mesh;
    let settings = ViewsSettings { views: 4, size: 64, ..Default::default() };
    let mut results = Vec::new();
    for (name, backends) in [
        ("Vulkan", wgpu::Backends::VULKAN),
        ("GL", wgpu::Backends::GL),
        ("Metal", wgpu::Backends::METAL),
        ("DX12", wgpu::Backends::DX12),
    ] {
        let Ok(ctx) = GpuContext::headless_on(backends) else {
            println!("{name}: no adapter here");
            continue;
        };
        println!("{name}: {} (float render targets: {})", ctx.adapter_summary(), ctx.float_targets);
        let r = render_views(&ctx, &mesh, &mesh, &settings, &mut |_, _| {}, &AtomicBool::new(false))
            .unwrap_or_else(|e| panic!("{name}: {e}"));
        results.push((name, r));
    }
    assert!(!results.is_empty(), "no backend at all");
    let (base_name, base) = &results[0];
    for (name, r) in &results[1..] {
        for v in 0..base.cameras.len() {
            let (a, b) = (&base.source.depth[v], &r.source.depth[v]);
            let both = a.iter().zip(b).filter(|(x, y)| **x > 0.0 && **y > 0.0).count();
            let either = a.iter().zip(b).filter(|(x, y)| **x > 0.0 || **y > 0.0).count();
            assert!(
                both as f32 >= 0.98 * either as f32,
                "view {v}: {name} and {base_name} cover different pixels ({both} of {either})"
            );
            let worst =
                a.iter().zip(b).filter(|(x, y)| **x > 0.0 && **y > 0.0).map(|(x, y)| (x - y).abs()).fold(0.0, f32::max);
            assert!(worst < 1e-3, "view {v}: depth differs by {worst} between {name} and {base_name}");
            let (ca, cb) = (&base.source.color[v], &r.source.color[v]);
            let diff: f64 =
                ca.as_raw().iter().zip(cb.as_raw()).map(|(x, y)| (*x as f64 - *y as f64).abs()).sum::<f64>()
                    / ca.as_raw().len() as f64;
            assert!(
                diff < 3.0,
                "view {v}: colours differ by {diff:.2} levels on average between {name} and {base_name}"
            );
        }
    }
}

#[test]
fn a_wgpu_error_is_an_error_not_a_panic() {
    if !common::have_gpu() {
        return;
    }
    let ctx = GpuContext::headless().expect("a wgpu adapter (lavapipe in CI)");
    let huge = || {
        ctx.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("too big"),
            size: 1 << 62,
            usage: wgpu::BufferUsages::VERTEX,
            mapped_at_creation: false,
        })
    };
    // Inside a scope: the call's error, naming what went wrong.
    let r = srif_studio::render::gpu_scope(&ctx, || {
        let _ = huge();
        Ok::<(), srif_studio::render::RenderError>(())
    });
    let e = r.expect_err("a buffer over the device's limit").to_string();
    assert!(e.contains("GPU reported an error"), "{e}");
    // Outside one: logged by the handler every context installs, and the device still works.
    let _ = huge();
    let after = srif_studio::render::gpu_scope(&ctx, || {
        let _ = ctx.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("fine"),
            size: 256,
            usage: wgpu::BufferUsages::VERTEX,
            mapped_at_creation: false,
        });
        Ok::<(), srif_studio::render::RenderError>(())
    });
    assert!(after.is_ok(), "{after:?}");
}

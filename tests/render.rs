//! Offscreen rendering on the adapter at hand (lavapipe in CI): read back and measure.

mod common;

use glam::{Mat4, Vec3};
use srif_studio::geometry::Mesh;
use srif_studio::geometry::primitives::icosphere;
use srif_studio::render::camera::{CameraMatrices, clip_from_view, view_from_world};
use srif_studio::render::{DrawItem, DrawStyle, GpuContext, GpuMesh, MeshRenderer, RenderError, Shading};

const FORMAT: wgpu::TextureFormat = wgpu::TextureFormat::Rgba8Unorm;

fn quad(z: f32, half: f32, color: [f32; 3]) -> Mesh {
    Mesh {
        positions: vec![
            Vec3::new(-half, -half, z),
            Vec3::new(half, -half, z),
            Vec3::new(half, half, z),
            Vec3::new(-half, half, z),
        ],
        faces: vec![[0, 1, 2], [0, 2, 3]],
        colors: Some(vec![color; 4]),
        ..Default::default()
    }
}

fn camera(eye: Vec3, fov_deg: f32, aspect: f32) -> CameraMatrices {
    CameraMatrices {
        clip_from_world: clip_from_view(fov_deg.to_radians(), aspect, 0.1, 100.0)
            * view_from_world(eye, Vec3::ZERO, Vec3::Y),
        eye,
    }
}

fn unlit() -> DrawStyle {
    DrawStyle { shading: Shading::Unlit, ..Default::default() }
}

#[test]
fn background_colour_is_exact() {
    if !common::have_gpu() {
        return;
    }
    let ctx = GpuContext::headless().expect("a wgpu adapter (lavapipe in CI)");
    let r = MeshRenderer::new(&ctx, FORMAT, 4);
    let target = r.create_target(&ctx, 64, 48).unwrap();
    r.render(&ctx, &target, &camera(Vec3::Z * 3.0, 30.0, 64.0 / 48.0), &[], [0.2, 0.4, 0.6, 1.0]);
    let img = r.read_rgba(&ctx, &target).unwrap();
    assert_eq!((img.width(), img.height()), (64, 48));
    assert!(img.pixels().all(|p| p.0 == [51, 102, 153, 255]), "first pixel {:?}", img.get_pixel(0, 0));
}

#[test]
fn sphere_silhouette_area_matches_analytic_value() {
    let Some(ctx) = common::gpu() else { return };
    let r = MeshRenderer::new(&ctx, FORMAT, 4);
    let (w, h) = (256u32, 256u32);
    let target = r.create_target(&ctx, w, h).unwrap();
    let mut sphere = icosphere(4);
    sphere.colors = Some(vec![[1.0, 1.0, 1.0]; sphere.positions.len()]);
    let gm = GpuMesh::new(&ctx, &sphere).unwrap();
    let (d, fov) = (5.0f32, 30f32);
    r.render(
        &ctx,
        &target,
        &camera(Vec3::new(0.0, 0.0, d), fov, 1.0),
        &[DrawItem { mesh: &gm, world_from_model: Mat4::IDENTITY, style: unlit(), texture: None }],
        [0.0, 0.0, 0.0, 1.0],
    );
    let img = r.read_rgba(&ctx, &target).unwrap();
    // MSAA edge pixels count by coverage.
    let covered: f64 = img.pixels().map(|p| p.0[0] as f64 / 255.0).sum();
    // A unit sphere seen from distance d subtends asin(1/d); its outline is a circle.
    let radius_px = (1.0 / d).asin().tan() / (0.5 * fov.to_radians()).tan() * (h as f32 / 2.0);
    let analytic = std::f64::consts::PI * (radius_px as f64).powi(2);
    let rel = (covered - analytic).abs() / analytic;
    assert!(rel < 0.01, "covered {covered:.1} px, analytic {analytic:.1} px ({:.2}% off)", rel * 100.0);
}

#[test]
fn nearer_triangle_occludes_farther_whatever_the_draw_order() {
    let Some(ctx) = common::gpu() else { return };
    let r = MeshRenderer::new(&ctx, FORMAT, 1);
    let target = r.create_target(&ctx, 32, 32).unwrap();
    let near = GpuMesh::new(&ctx, &quad(0.5, 0.2, [1.0, 0.0, 0.0])).unwrap();
    let far = GpuMesh::new(&ctx, &quad(-0.5, 0.6, [0.0, 1.0, 0.0])).unwrap();
    let cam = camera(Vec3::new(0.0, 0.0, 4.0), 30.0, 1.0);
    for order in [[&near, &far], [&far, &near]] {
        let items: Vec<DrawItem> = order
            .iter()
            .map(|m| DrawItem { mesh: m, world_from_model: Mat4::IDENTITY, style: unlit(), texture: None })
            .collect();
        r.render(&ctx, &target, &cam, &items, [0.0, 0.0, 0.0, 1.0]);
        let img = r.read_rgba(&ctx, &target).unwrap();
        assert_eq!(img.get_pixel(16, 16).0, [255, 0, 0, 255], "centre shows the near red quad");
        assert_eq!(img.get_pixel(16, 10).0, [0, 255, 0, 255], "outside the near quad the far green one shows");
        assert_eq!(img.get_pixel(0, 0).0, [0, 0, 0, 255], "corner is background");
    }
}

#[test]
fn model_transform_and_points_mode_draw_where_expected() {
    let Some(ctx) = common::gpu() else { return };
    let r = MeshRenderer::new(&ctx, FORMAT, 1);
    let target = r.create_target(&ctx, 64, 64).unwrap();
    let q = GpuMesh::new(&ctx, &quad(0.0, 0.2, [0.0, 0.0, 1.0])).unwrap();
    let cam = camera(Vec3::new(0.0, 0.0, 4.0), 30.0, 1.0);
    // Move the quad to the right: the centre becomes background, the right half blue.
    let moved = Mat4::from_translation(Vec3::new(0.6, 0.0, 0.0));
    r.render(
        &ctx,
        &target,
        &cam,
        &[DrawItem { mesh: &q, world_from_model: moved, style: unlit(), texture: None }],
        [0.0, 0.0, 0.0, 1.0],
    );
    let img = r.read_rgba(&ctx, &target).unwrap();
    assert_eq!(img.get_pixel(32, 32).0, [0, 0, 0, 255]);
    let blue_right =
        (0..64).flat_map(|y| (40..64).map(move |x| (x, y))).filter(|&(x, y)| img.get_pixel(x, y).0[2] > 200).count();
    assert!(blue_right > 20, "{blue_right}");
    // Points: four discs, one per vertex, nothing between them.
    let style = DrawStyle { as_points: true, point_radius_px: 3.0, ..unlit() };
    r.render(
        &ctx,
        &target,
        &cam,
        &[DrawItem { mesh: &q, world_from_model: Mat4::IDENTITY, style, texture: None }],
        [0.0, 0.0, 0.0, 1.0],
    );
    let img = r.read_rgba(&ctx, &target).unwrap();
    assert_eq!(img.get_pixel(32, 32).0, [0, 0, 0, 255], "no fill between the points");
    let lit = img.pixels().filter(|p| p.0[2] > 0).count();
    assert!((4 * 16..=4 * 40).contains(&lit), "four discs of radius 3: {lit} pixels");
}

#[test]
fn bad_target_sizes_are_errors() {
    let Some(ctx) = common::gpu() else { return };
    let r = MeshRenderer::new(&ctx, FORMAT, 4);
    assert!(matches!(r.create_target(&ctx, 0, 10), Err(RenderError::BadSize { .. })));
    assert!(matches!(r.create_target(&ctx, 1_000_000, 10), Err(RenderError::BadSize { .. })));
}

/// Textured and checker shading read the UV carried in the vertex colour, per fragment.
#[test]
fn textured_and_checker_shading_sample_per_fragment() {
    let Some(ctx) = common::gpu() else { return };
    let r = MeshRenderer::new(&ctx, FORMAT, 1);
    let (w, h) = (64u32, 64u32);
    let target = r.create_target(&ctx, w, h).unwrap();
    // A quad filling the view, UV (0,0) bottom-left to (1,1) top-right, facing the camera.
    let mut q = quad(0.0, 1.0, [0.0; 3]);
    q.colors = Some(vec![[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [1.0, 1.0, 0.0], [0.0, 1.0, 0.0]]);
    let gm = GpuMesh::new(&ctx, &q).unwrap();
    // 2x2 texture: top row red | green, bottom row blue | white (image row 0 is the top).
    let mut img = image::RgbaImage::new(2, 2);
    img.put_pixel(0, 0, image::Rgba([255, 0, 0, 255]));
    img.put_pixel(1, 0, image::Rgba([0, 255, 0, 255]));
    img.put_pixel(0, 1, image::Rgba([0, 0, 255, 255]));
    img.put_pixel(1, 1, image::Rgba([255, 255, 255, 255]));
    let tex = r.create_texture(&ctx, &img).unwrap();
    // Distance so that the quad (2 wide) fills the 30 degree view.
    let d = 1.0 / (15f32.to_radians().tan());
    let cam = camera(Vec3::new(0.0, 0.0, d), 30.0, 1.0);
    let style = DrawStyle { shading: Shading::Textured, ..Default::default() };
    r.render(
        &ctx,
        &target,
        &cam,
        &[DrawItem { mesh: &gm, world_from_model: Mat4::IDENTITY, style, texture: Some(&tex) }],
        [0.0, 0.0, 0.0, 1.0],
    );
    let out = r.read_rgba(&ctx, &target).unwrap();
    let dominant = |x: u32, y: u32| {
        let p = out.get_pixel(x, y).0;
        let m = p[0].max(p[1]).max(p[2]);
        [p[0] as f32 / m as f32 > 0.8, p[1] as f32 / m as f32 > 0.8, p[2] as f32 / m as f32 > 0.8]
    };
    assert_eq!(dominant(8, 8), [true, false, false], "top left is red: {:?}", out.get_pixel(8, 8));
    assert_eq!(dominant(56, 8), [false, true, false], "top right is green");
    assert_eq!(dominant(8, 56), [false, false, true], "bottom left is blue");
    assert_eq!(dominant(56, 56), [true, true, true], "bottom right is white");
    // Without a texture the same draw samples plain white: lit grey, no colour.
    r.render(
        &ctx,
        &target,
        &cam,
        &[DrawItem { mesh: &gm, world_from_model: Mat4::IDENTITY, style, texture: None }],
        [0.0, 0.0, 0.0, 1.0],
    );
    let plain = r.read_rgba(&ctx, &target).unwrap();
    let p = plain.get_pixel(32, 32).0;
    assert!(p[0] > 100 && p[0] == p[1] && p[1] == p[2], "{p:?}");

    // Checker: 10 cells per UV unit, alternating; neighbouring cells differ, diagonal ones match.
    let style = DrawStyle { shading: Shading::Checker, ..Default::default() };
    r.render(
        &ctx,
        &target,
        &cam,
        &[DrawItem { mesh: &gm, world_from_model: Mat4::IDENTITY, style, texture: None }],
        [0.0, 0.0, 0.0, 1.0],
    );
    let c = r.read_rgba(&ctx, &target).unwrap();
    let cell = 64.0 / 10.0;
    let at = |i: u32, j: u32| c.get_pixel(((i as f32 + 0.5) * cell) as u32, ((j as f32 + 0.5) * cell) as u32).0;
    let blue = |p: [u8; 4]| p[2] as i32 > p[0] as i32 + 40;
    assert_ne!(blue(at(3, 3)), blue(at(4, 3)));
    assert_ne!(blue(at(3, 3)), blue(at(3, 4)));
    assert_eq!(blue(at(3, 3)), blue(at(4, 4)));
    let blues = (0..10).flat_map(|i| (0..10).map(move |j| (i, j))).filter(|&(i, j)| blue(at(i, j))).count();
    assert_eq!(blues, 50, "half the cells are blue");
}

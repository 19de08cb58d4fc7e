//! Offscreen rendering on the adapter at hand (lavapipe in CI): read back and measure.

use glam::{Mat4, Vec3};
use srif_studio::geometry::Mesh;
use srif_studio::geometry::primitives::icosphere;
use srif_studio::render::camera::{CameraMatrices, clip_from_view, view_from_world};
use srif_studio::render::{DrawItem, DrawStyle, GpuContext, GpuMesh, MeshRenderer, RenderError, Shading};

const FORMAT: wgpu::TextureFormat = wgpu::TextureFormat::Rgba8Unorm;

fn quad(z: f32, half: f32, color: [f32; 3]) -> Mesh {
    Mesh {
        positions: vec![Vec3::new(-half, -half, z), Vec3::new(half, -half, z), Vec3::new(half, half, z), Vec3::new(-half, half, z)],
        faces: vec![[0, 1, 2], [0, 2, 3]],
        colors: Some(vec![color; 4]),
        ..Default::default()
    }
}

fn camera(eye: Vec3, fov_deg: f32, aspect: f32) -> CameraMatrices {
    CameraMatrices { clip_from_world: clip_from_view(fov_deg.to_radians(), aspect, 0.1, 100.0) * view_from_world(eye, Vec3::ZERO, Vec3::Y), eye }
}

fn unlit() -> DrawStyle {
    DrawStyle { shading: Shading::Unlit, ..Default::default() }
}

#[test]
fn background_colour_is_exact() {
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
    let ctx = GpuContext::headless().unwrap();
    let r = MeshRenderer::new(&ctx, FORMAT, 4);
    let (w, h) = (256u32, 256u32);
    let target = r.create_target(&ctx, w, h).unwrap();
    let mut sphere = icosphere(4);
    sphere.colors = Some(vec![[1.0, 1.0, 1.0]; sphere.positions.len()]);
    let gm = GpuMesh::new(&ctx, &sphere).unwrap();
    let (d, fov) = (5.0f32, 30f32);
    r.render(&ctx, &target, &camera(Vec3::new(0.0, 0.0, d), fov, 1.0), &[DrawItem { mesh: &gm, world_from_model: Mat4::IDENTITY, style: unlit() }], [0.0, 0.0, 0.0, 1.0]);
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
    let ctx = GpuContext::headless().unwrap();
    let r = MeshRenderer::new(&ctx, FORMAT, 1);
    let target = r.create_target(&ctx, 32, 32).unwrap();
    let near = GpuMesh::new(&ctx, &quad(0.5, 0.2, [1.0, 0.0, 0.0])).unwrap();
    let far = GpuMesh::new(&ctx, &quad(-0.5, 0.6, [0.0, 1.0, 0.0])).unwrap();
    let cam = camera(Vec3::new(0.0, 0.0, 4.0), 30.0, 1.0);
    for order in [[&near, &far], [&far, &near]] {
        let items: Vec<DrawItem> = order.iter().map(|m| DrawItem { mesh: m, world_from_model: Mat4::IDENTITY, style: unlit() }).collect();
        r.render(&ctx, &target, &cam, &items, [0.0, 0.0, 0.0, 1.0]);
        let img = r.read_rgba(&ctx, &target).unwrap();
        assert_eq!(img.get_pixel(16, 16).0, [255, 0, 0, 255], "centre shows the near red quad");
        assert_eq!(img.get_pixel(16, 10).0, [0, 255, 0, 255], "outside the near quad the far green one shows");
        assert_eq!(img.get_pixel(0, 0).0, [0, 0, 0, 255], "corner is background");
    }
}

#[test]
fn model_transform_and_points_mode_draw_where_expected() {
    let ctx = GpuContext::headless().unwrap();
    let r = MeshRenderer::new(&ctx, FORMAT, 1);
    let target = r.create_target(&ctx, 64, 64).unwrap();
    let q = GpuMesh::new(&ctx, &quad(0.0, 0.2, [0.0, 0.0, 1.0])).unwrap();
    let cam = camera(Vec3::new(0.0, 0.0, 4.0), 30.0, 1.0);
    // Move the quad to the right: the centre becomes background, the right half blue.
    let moved = Mat4::from_translation(Vec3::new(0.6, 0.0, 0.0));
    r.render(&ctx, &target, &cam, &[DrawItem { mesh: &q, world_from_model: moved, style: unlit() }], [0.0, 0.0, 0.0, 1.0]);
    let img = r.read_rgba(&ctx, &target).unwrap();
    assert_eq!(img.get_pixel(32, 32).0, [0, 0, 0, 255]);
    let blue_right = (0..64).flat_map(|y| (40..64).map(move |x| (x, y))).filter(|&(x, y)| img.get_pixel(x, y).0[2] > 200).count();
    assert!(blue_right > 20, "{blue_right}");
    // Points: four discs, one per vertex, nothing between them.
    let style = DrawStyle { as_points: true, point_radius_px: 3.0, ..unlit() };
    r.render(&ctx, &target, &cam, &[DrawItem { mesh: &q, world_from_model: Mat4::IDENTITY, style }], [0.0, 0.0, 0.0, 1.0]);
    let img = r.read_rgba(&ctx, &target).unwrap();
    assert_eq!(img.get_pixel(32, 32).0, [0, 0, 0, 255], "no fill between the points");
    let lit = img.pixels().filter(|p| p.0[2] > 0).count();
    assert!((4 * 16..=4 * 40).contains(&lit), "four discs of radius 3: {lit} pixels");
}

#[test]
fn bad_target_sizes_are_errors() {
    let ctx = GpuContext::headless().unwrap();
    let r = MeshRenderer::new(&ctx, FORMAT, 4);
    assert!(matches!(r.create_target(&ctx, 0, 10), Err(RenderError::BadSize { .. })));
    assert!(matches!(r.create_target(&ctx, 1_000_000, 10), Err(RenderError::BadSize { .. })));
}

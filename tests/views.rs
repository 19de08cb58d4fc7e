//! Stage 1: cameras, the height colour code, and renders checked against geometry.

mod common;

use glam::Vec3;
use srif_studio::geometry::Mesh;
use srif_studio::geometry::io::{LoadOptions, load_mesh};
use srif_studio::geometry::spatial::PointIndex;
use srif_studio::geometry::transform::{CenterMode, NormalizedMesh, Similarity};
use srif_studio::pipeline::views::*;
use srif_studio::render::GpuContext;
use std::path::Path;
use std::sync::atomic::AtomicBool;

fn teapot() -> Mesh {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("assets/teapot_b.obj");
    let m = load_mesh(&path, &LoadOptions { weld: true, weld_tolerance: 0.0 }).unwrap().mesh;
    NormalizedMesh::new(&m, CenterMode::BoundingBox).unwrap().mesh
}

#[test]
fn height_code_is_bit_exact() {
    // Direct evaluation of d = floor(t * 65535), R = G = floor(d / 256), B = d - 256 floor(d / 256).
    let direct = |t: f64| {
        let d = (t * 65535.0).floor() as u32;
        [(d / 256) as u8, (d / 256) as u8, (d - 256 * (d / 256)) as u8]
    };
    let (zmin, zmax) = (-0.75f32, 1.25f32);
    for t in [0.0, 0.25, 0.5, 0.123_456, 0.999_99, 1.0] {
        let z = zmin + t as f32 * (zmax - zmin);
        let t_exact = ((z - zmin) / (zmax - zmin)) as f64;
        assert_eq!(HeightCode::Paper.encode(z, zmin, zmax), direct(t_exact), "t = {t}");
    }
    assert_eq!(HeightCode::Paper.encode(zmax, zmin, zmax), [255, 255, 255], "z = zmax gives d = 65535");
    assert_eq!(HeightCode::Paper.encode(zmin, zmin, zmax), [0, 0, 0]);
    assert_eq!(HeightCode::Paper.encode(0.5, 0.0, 1.0), [127, 127, 255], "d = 32767");
    assert_eq!(HeightCode::Paper.encode(9.0, 0.0, 1.0), [255, 255, 255], "clamped above");
    // The reference's divisor 255: d = 65535 gives R = 257, clamped to 255, and B = 0.
    assert_eq!(HeightCode::Reference.encode(1.0, 0.0, 1.0), [255, 255, 0]);
    assert_eq!(HeightCode::Reference.encode(0.5, 0.0, 1.0), [128, 128, 127], "32767 = 128 * 255 + 127");
    // Decoding an exact code returns the height to within one code step.
    for z in [0.0f32, 0.3, 0.77, 1.0] {
        let back = HeightCode::Paper.decode(HeightCode::Paper.encode(z, 0.0, 1.0), 0.0, 1.0);
        assert!((back - z).abs() <= 1.0 / 65535.0 + 1e-7, "{z} -> {back}");
    }
}

#[test]
fn cameras_follow_the_fibonacci_formula_and_look_at_the_origin() {
    for i in 0..FIBONACCI_VIEWS {
        let k = i as f64 + 0.5;
        let phi = (1.0 - 2.0 * k / 32.0).acos();
        let theta = std::f64::consts::PI * (1.0 + 5f64.sqrt()) * k;
        let expected =
            3.5 * Vec3::new((theta.cos() * phi.sin()) as f32, (theta.sin() * phi.sin()) as f32, phi.cos() as f32);
        let cam = ViewCamera::fibonacci(i, 512, 512);
        assert!(cam.eye.distance(expected) < 1e-5, "camera {i}");
        // OpenGL: -Z is the viewing direction; OpenCV: +Z.
        let forward_gl = -cam.world_from_camera_gl().z_axis.truncate();
        let forward_cv = cam.world_from_camera_cv().z_axis.truncate();
        let to_origin = (-cam.eye).normalize();
        assert!(
            forward_gl.distance(to_origin) < 1e-5 && forward_cv.distance(to_origin) < 1e-5,
            "camera {i} looks at the origin"
        );
        assert!(cam.world_from_camera_cv().y_axis.truncate().dot(Vec3::Y) <= 1e-6, "OpenCV +y points down-ish");
        // The origin projects to the principal point.
        let (u, v, d) = cam.project(Vec3::ZERO);
        assert!((u - 256.0).abs() < 1e-3 && (v - 256.0).abs() < 1e-3 && (d - 3.5).abs() < 1e-5);
    }
    assert!(
        (ViewCamera::fibonacci(0, 512, 512).focal_px() - 955.405).abs() < 0.01,
        "the reference's SC-GS focal length"
    );
}

#[test]
fn every_camera_sees_the_whole_inscribed_sphere() {
    // With r = 3.5 and 30 degrees the frustum holds a sphere of radius 3.5 sin 15° = 0.906.
    // (The unit sphere subtends asin(1/3.5) = 16.6° > 15°: its rim can fall outside the frame.)
    let r = 3.5 * 15f32.to_radians().sin() - 1e-3;
    let dirs: Vec<Vec3> = (0..2000)
        .map(|i| {
            let z = 1.0 - 2.0 * (i as f32 + 0.5) / 2000.0;
            let a = i as f32 * 2.399_963;
            Vec3::new((1.0 - z * z).sqrt() * a.cos(), (1.0 - z * z).sqrt() * a.sin(), z)
        })
        .collect();
    for k in [4, 8, 16, 32] {
        for &i in &view_subset(k).unwrap() {
            let cam = ViewCamera::fibonacci(i, 512, 512);
            // The sphere's silhouette is where the view rays are tangent; points on it are the
            // farthest from the optical axis in angle.
            for d in &dirs {
                let (u, v, depth) = cam.project(*d * r);
                assert!(
                    depth > 0.0 && (0.0..=512.0).contains(&u) && (0.0..=512.0).contains(&v),
                    "camera {i} misses {d}"
                );
            }
        }
    }
}

#[test]
fn view_subsets_are_nested_and_spread() {
    let s4 = view_subset(4).unwrap();
    let s8 = view_subset(8).unwrap();
    let s16 = view_subset(16).unwrap();
    assert_eq!(s16, SRIF_SUBSET_16.to_vec());
    assert_eq!(s8.len(), 8);
    assert!(s4.iter().all(|i| s8.contains(i)) && s8.iter().all(|i| s16.contains(i)));
    let min_angle = |s: &[usize]| {
        let mut m = f32::MAX;
        for (a, &i) in s.iter().enumerate() {
            for &j in &s[a + 1..] {
                m = m.min(fibonacci_eye(i).angle_between(fibonacci_eye(j)));
            }
        }
        m.to_degrees()
    };
    assert!(min_angle(&s4) > 70.0, "4 views spread: {}", min_angle(&s4));
    assert!(view_subset(5).is_err());
}

fn render(settings: ViewsSettings) -> (Mesh, ViewsResult) {
    let ctx = GpuContext::headless().unwrap();
    let mesh = teapot();
    let mut calls = 0;
    let result = render_views(&ctx, &mesh, &mesh, &settings, &mut |_, _| calls += 1, &AtomicBool::new(false)).unwrap();
    assert_eq!(calls, 2 * settings.views, "progress after every image");
    (mesh, result)
}

#[test]
fn unlit_render_decodes_to_the_height_of_the_surface_hit() {
    if !common::have_gpu() {
        return;
    }
    let settings = ViewsSettings { views: 4, size: 192, shading: ViewShading::Unlit, ..Default::default() };
    let (_, result) = render(settings);
    let (zmin, zmax) = result.source.z_range;
    let mut checked = 0usize;
    let mut worst = 0f32;
    let mut sum = 0f64;
    let n = settings.size as i32;
    for (v, cam) in result.cameras.iter().enumerate() {
        let depth = &result.source.depth[v];
        let at = |x: i32, y: i32| if x < 0 || y < 0 || x >= n || y >= n { 0.0 } else { depth[(y * n + x) as usize] };
        for y in 0..n {
            for x in 0..n {
                let d = at(x, y);
                // Inner pixels only: at silhouettes MSAA mixes in the black background, and
                // across depth jumps it mixes two surfaces.
                let inner = (-1..=1).all(|dy| {
                    (-1..=1).all(|dx| {
                        let e = at(x + dx, y + dy);
                        e > 0.0 && (e - d).abs() < 0.01
                    })
                });
                if !inner {
                    continue;
                }
                let p = cam.unproject(x as f32 + 0.5, y as f32 + 0.5, d);
                let rgb = result.source.color[v].get_pixel(x as u32, y as u32).0;
                let z = HeightCode::Paper.decode([rgb[0], rgb[1], rgb[2]], zmin, zmax);
                let err = (z - p.z).abs() / (zmax - zmin);
                worst = worst.max(err);
                sum += err as f64;
                checked += 1;
            }
        }
    }
    assert!(checked > 4 * 3000, "{checked} pixels checked");
    let mean = sum / checked as f64;
    eprintln!("decoded {checked} pixels: mean error {mean:.5}, worst {worst:.5} of the height range");
    // 8-bit rounding of the coarse channel after interpolation costs up to 128/65535 of the range.
    assert!(mean < 0.002, "mean decode error {mean} of the height range");
    assert!(worst < 0.01, "worst decode error {worst} of the height range");
}

#[test]
fn depth_maps_unproject_onto_the_mesh_surface() {
    if !common::have_gpu() {
        return;
    }
    let settings = ViewsSettings { views: 16, size: 128, shading: ViewShading::Lit, ..Default::default() };
    let (mesh, result) = render(settings);
    let mut cloud = Vec::new();
    for (v, cam) in result.cameras.iter().enumerate() {
        for (i, &d) in result.target.depth[v].iter().enumerate() {
            if d > 0.0 {
                let (x, y) = ((i as u32 % cam.width) as f32 + 0.5, (i as u32 / cam.width) as f32 + 0.5);
                cloud.push(cam.unproject(x, y, d));
            }
        }
    }
    // A dense, area-uniform sample of the surface stands in for the exact surface.
    let samples = sample_surface(&mesh, 400_000);
    let index = PointIndex::new(&samples).unwrap();
    let dists: Vec<f32> = index.nearest_all(&cloud).iter().map(|&(_, d2)| d2.sqrt()).collect();
    let mean = dists.iter().sum::<f32>() / dists.len() as f32;
    eprintln!("{} unprojected points, mean distance to the surface {mean:.5}", cloud.len());
    assert!(cloud.len() > 16 * 1500, "{} points", cloud.len());
    assert!(mean < 0.004, "mean distance to the surface {mean}");
    // And the views see most of the surface.
    let cloud_index = PointIndex::new(&cloud).unwrap();
    let probe = sample_surface(&mesh, 5000);
    let seen = cloud_index.nearest_all(&probe).iter().filter(|&&(_, d2)| d2.sqrt() < 0.03).count();
    eprintln!("{seen} of {} surface samples seen", probe.len());
    assert!(seen as f32 > 0.85 * probe.len() as f32, "{seen} of {} surface samples seen", probe.len());
}

fn sample_surface(mesh: &Mesh, n: usize) -> Vec<Vec3> {
    let areas: Vec<f32> = mesh
        .faces
        .iter()
        .map(|f| {
            let [a, b, c] = f.map(|i| mesh.positions[i as usize]);
            0.5 * (b - a).cross(c - a).length()
        })
        .collect();
    let total: f32 = areas.iter().sum();
    let mut out = Vec::with_capacity(n);
    let mut state = 0x2545_f491_4f6c_dd1du64;
    let mut rnd = || {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        (state >> 40) as f32 / (1u64 << 24) as f32
    };
    for (f, &a) in mesh.faces.iter().zip(&areas) {
        let k = (a / total * n as f32).ceil() as usize;
        let [p, q, r] = f.map(|i| mesh.positions[i as usize]);
        for _ in 0..k {
            let (mut s, mut t) = (rnd(), rnd());
            if s + t > 1.0 {
                (s, t) = (1.0 - s, 1.0 - t);
            }
            out.push(p + s * (q - p) + t * (r - p));
        }
    }
    out
}

#[test]
fn stage_directory_holds_images_depths_masks_and_cameras() {
    if !common::have_gpu() {
        return;
    }
    let settings = ViewsSettings { views: 4, size: 64, ..Default::default() };
    let (_, result) = render(settings);
    let dir = tempfile::tempdir().unwrap();
    let frame = ShapeFrame { path: None, normalization: Similarity::default(), alignment: None };
    write_views(&result, dir.path(), &frame, &frame).unwrap();
    for cam in &result.cameras {
        for prefix in ["src", "tgt"] {
            for kind in ["view", "depth", "mask"] {
                assert!(dir.path().join(format!("{prefix}_{kind}{:02}.png", cam.index)).is_file());
            }
        }
    }
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("cameras.json")).unwrap()).unwrap();
    let views = json["views"].as_array().unwrap();
    assert_eq!(views.len(), 4);
    let k = &views[0]["intrinsics"];
    assert!((k[0][0].as_f64().unwrap() - result.cameras[0].focal_px() as f64).abs() < 1e-3);
    assert_eq!(k[0][2].as_f64().unwrap(), 32.0);
    // Depth PNGs read back to the rendered depths within the quantisation step.
    let (w, h, d) = read_depth_png(&dir.path().join(format!("src_depth{:02}.png", result.cameras[1].index))).unwrap();
    assert_eq!((w, h), (64, 64));
    let max_err = d.iter().zip(&result.source.depth[1]).map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max);
    assert!(max_err <= 0.5 / DEPTH_SCALE + 1e-6, "{max_err}");
    // Background is black in colour, 0 in depth and mask.
    let img = image::open(dir.path().join(format!("src_view{:02}.png", result.cameras[0].index))).unwrap().to_rgba8();
    assert_eq!(img.get_pixel(0, 0).0, [0, 0, 0, 255]);
    // The whole directory reads back (what sessions do instead of rendering again).
    let (back, _) = srif_studio::pipeline::views::read_views(dir.path()).unwrap();
    assert_eq!(back.cameras, result.cameras);
    assert_eq!(back.settings, result.settings);
    assert_eq!(back.source.color, result.source.color, "colour images bit for bit");
    assert_eq!(back.target.z_range, result.target.z_range);
    let worst = back
        .target
        .depth
        .iter()
        .flatten()
        .zip(result.target.depth.iter().flatten())
        .map(|(a, b)| (a - b).abs())
        .fold(0.0f32, f32::max);
    assert!(worst <= 0.5 / DEPTH_SCALE + 1e-6, "{worst}");
    std::fs::remove_file(dir.path().join(format!("tgt_depth{:02}.png", result.cameras[2].index))).unwrap();
    let err = srif_studio::pipeline::views::read_views(dir.path()).unwrap_err().to_string();
    assert!(err.contains("tgt_depth"), "{err}");
}

#[test]
fn bad_settings_and_cancel_are_errors() {
    let Some(ctx) = common::gpu() else { return };
    let mesh = teapot();
    let never = AtomicBool::new(false);
    let too_big = ViewsSettings { size: 4096, ..Default::default() };
    assert!(matches!(
        render_views(&ctx, &mesh, &mesh, &too_big, &mut |_, _| {}, &never),
        Err(ViewsError::BadSettings(_))
    ));
    let cancelled = AtomicBool::new(true);
    let small = ViewsSettings { views: 4, size: 32, ..Default::default() };
    assert!(matches!(render_views(&ctx, &mesh, &mesh, &small, &mut |_, _| {}, &cancelled), Err(ViewsError::Cancelled)));
}

#[test]
fn render_command_applies_alignment_flags_and_writes_the_stage() {
    if !common::have_gpu() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_srif"))
        .args(["render"])
        .arg(root.join("assets/teapot_a.obj"))
        .arg(root.join("assets/teapot_b.obj"))
        .args(["--views", "4", "--size", "64", "--rotate", "0,90,0", "--flip", "x", "--out"])
        .arg(dir.path())
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("cameras.json")).unwrap()).unwrap();
    assert_eq!(json["views"].as_array().unwrap().len(), 4);
    assert_eq!(json["target"]["alignment"]["euler_deg"][1].as_f64(), Some(90.0));
    assert_eq!(json["target"]["alignment"]["flip"][0].as_bool(), Some(true));
    assert!(json["source"]["alignment"].is_null());
    // The target rendered rotated: its views differ from the source's, which an unaligned
    // render of this near-identical pair would not show.
    let a = image::open(dir.path().join("src_mask00.png")).unwrap().to_luma8();
    let b = image::open(dir.path().join("tgt_mask00.png")).unwrap().to_luma8();
    let differing = a.pixels().zip(b.pixels()).filter(|(p, q)| p.0 != q.0).count();
    assert!(differing > 200, "{differing} mask pixels differ");
    // Bad input is a clear error, not a crash.
    let bad = std::process::Command::new(env!("CARGO_BIN_EXE_srif"))
        .args(["render"])
        .arg(root.join("tests/data/nan.obj"))
        .arg(root.join("assets/teapot_b.obj"))
        .arg("--out")
        .arg(dir.path().join("bad"))
        .output()
        .unwrap();
    assert!(!bad.status.success());
    let err = String::from_utf8_lossy(&bad.stderr);
    assert!(err.contains("nan.obj") && err.contains("non-finite"), "{err}");
}

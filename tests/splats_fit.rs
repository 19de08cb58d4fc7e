//! Stage 3 end to end on a known answer: views rendered (by stage 1's renderer) from known
//! intermediate meshes (a vertex lerp between two poses of Wuson), fitted, and each frame's
//! extracted cloud compared with the true mesh at that time; then the flow with and without
//! those clouds as guidance.

mod common;

use glam::Vec3;
use srif_studio::geometry::Mesh;
use srif_studio::geometry::io::{LoadOptions, load_mesh};
use srif_studio::geometry::spatial::chamfer_squared;
use srif_studio::geometry::transform::{CenterMode, NormalizedMesh};
use srif_studio::pipeline::flow::{FlowSettings, GuidanceCloud, train_flow};
use srif_studio::pipeline::morph::{MorphFrames, MorphResult, default_alphas, mask_of};
use srif_studio::pipeline::splats::extract::ExtractSettings;
use srif_studio::pipeline::splats::io::read_gaussian_ply;
use srif_studio::pipeline::splats::run_splats;
use srif_studio::pipeline::splats::train::SplatSettings;
use srif_studio::pipeline::views::{ViewsSettings, render_views};
use srif_studio::render::GpuContext;
use std::path::PathBuf;
use std::sync::atomic::AtomicBool;

const FRAMES: usize = 10;

fn data(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/data/gt-dev").join(name)
}

/// The true shapes: pose t00 to pose t01 by vertex lerp, all in t00's normalised frame.
fn sequence() -> Vec<Mesh> {
    let a = load_mesh(&data("wuson_anim0_t00.obj"), &LoadOptions::default()).expect("t00").mesh;
    let b = load_mesh(&data("wuson_anim0_t01.obj"), &LoadOptions::default()).expect("t01").mesh;
    assert_eq!(a.vertex_count(), b.vertex_count());
    let norm = NormalizedMesh::new(&a, CenterMode::BoundingBox).expect("normalise").normalization;
    (0..FRAMES)
        .map(|f| {
            let s = f as f32 / (FRAMES - 1) as f32;
            let positions = a.positions.iter().zip(&b.positions).map(|(p, q)| norm.apply(p.lerp(*q, s))).collect();
            Mesh { name: format!("frame{f}"), positions, faces: a.faces.clone(), ..Default::default() }
        })
        .collect()
}

/// Dense points on a mesh's surface: the same barycentric samples on the same faces for every
/// frame (they share faces), so distances between frames measure motion only.
fn surface(mesh: &Mesh, count: usize) -> Vec<Vec3> {
    let mut rng = srif_studio::pipeline::flow::net::SeededRng::new(1);
    let areas: Vec<f32> = mesh
        .faces
        .iter()
        .map(|f| {
            let [a, b, c] = f.map(|i| mesh.positions[i as usize]);
            0.5 * (b - a).cross(c - a).length()
        })
        .collect();
    let total: f32 = areas.iter().sum();
    let mut out = Vec::with_capacity(count);
    for (f, area) in mesh.faces.iter().zip(&areas) {
        let n = (area / total * count as f32).round() as usize;
        let [a, b, c] = f.map(|i| mesh.positions[i as usize]);
        for _ in 0..n {
            let (mut u, mut v) = (rng.next_f32(), rng.next_f32());
            if u + v > 1.0 {
                (u, v) = (1.0 - u, 1.0 - v);
            }
            out.push(a + u * (b - a) + v * (c - a));
        }
    }
    out
}

#[test]
fn a_known_motion_is_reconstructed_frame_by_frame_and_guides_the_flow() {
    if !common::have_gpu() {
        return;
    }
    let truth = sequence();
    let ctx = GpuContext::headless().expect("a wgpu adapter (lavapipe in CI)");
    let size = 64;
    let views = ViewsSettings { views: 8, size, ..Default::default() };
    let mut per_view: Vec<MorphFrames> = Vec::new();
    for (f, mesh) in truth.iter().enumerate() {
        let r = render_views(&ctx, mesh, mesh, &views, &mut |_, _| {}, &AtomicBool::new(false)).expect("render");
        for (v, cam) in r.cameras.iter().enumerate() {
            if f == 0 {
                per_view.push(MorphFrames { camera: *cam, frames: Vec::new(), masks: Vec::new() });
            }
            per_view[v].masks.push(mask_of(&r.source.color[v]));
            per_view[v].frames.push(r.source.color[v].clone());
        }
    }
    let morph = MorphResult {
        views: per_view,
        alphas: default_alphas(FRAMES).expect("alphas"),
        morpher: "truth".into(),
        settings: serde_json::json!({}),
        size: [size, size],
    };
    {
        use srif_studio::pipeline::splats::raster::RasterCamera;
        for v in 0..2 {
            let cam = RasterCamera::from_view(&morph.views[v].camera, size, size);
            let (mut inside, mut total) = (0, 0);
            for p in &truth[0].positions {
                let c = cam.camera_from_world * *p + cam.translation;
                let (u, w) = (cam.focal * c.x / c.z + cam.cx, cam.focal * c.y / c.z + cam.cy);
                total += 1;
                if u >= 0.0
                    && w >= 0.0
                    && (u as u32) < size
                    && (w as u32) < size
                    && morph.views[v].masks[0].get_pixel(u as u32, w as u32).0[0] > 0
                {
                    inside += 1;
                }
            }
            // The rasteriser's cameras agree with the renderer's: the vertices land on the mask.
            assert!(
                inside as f32 > 0.95 * total as f32,
                "view {v}: only {inside}/{total} vertices project inside the mask"
            );
        }
    }
    let settings = SplatSettings {
        iterations: 900,
        warmup: 150,
        gaussians: 3000,
        nodes: 96,
        size,
        hidden: 32,
        depth: 2,
        snapshot_every: 0,
        ..Default::default()
    };
    let dir = tempfile::tempdir().expect("tempdir");
    let source = &truth[0];
    let result = run_splats(
        &morph,
        &source.positions,
        &source.faces,
        &settings,
        &ExtractSettings::default(),
        Some(dir.path()),
        &mut |_, _| {},
        &AtomicBool::new(false),
    )
    .expect("fit");
    if let Some(keep) = std::env::var_os("SRIF_KEEP_TEST_OUTPUT") {
        srif_studio::pipeline::morph::write_morph(&morph, &PathBuf::from(&keep).join("morph"), None)
            .expect("write morph");
        srif_studio::pipeline::splats::write_splats(&result, &PathBuf::from(&keep).join("splats"))
            .expect("write splats");
    }
    let report = &result.report;
    let psnr = report.psnr_mean;
    println!("mean PSNR {psnr:.2} dB, {} Gaussians", result.model.len());
    assert!(psnr > 20.0, "the fit does not reproduce its frames: {psnr} dB");
    // The report scores every frame's silhouette too (the worst view per frame).
    let iou = &report.mask_iou_min_per_frame;
    println!("mask IoU, worst view per frame: {iou:.3?}");
    assert_eq!(iou.len(), FRAMES);
    assert!(iou.iter().all(|&x| x > 0.8 && x <= 1.0), "a frame's silhouette is lost: {iou:?}");
    assert_eq!(report.mask_iou.len(), morph.views.len());
    assert_eq!(report.psnr_mean_per_frame.len(), FRAMES);
    // The frames are renders of one shape each, so the morph itself is consistent: its hull
    // explains every view (the ceiling the fit's IoU is read against).
    let ceiling = &report.morph_consistency_min_per_frame;
    println!("morph consistency, worst view per frame: {ceiling:.3?}");
    assert!(ceiling.len() == FRAMES && ceiling.iter().all(|&c| c > 0.9), "{ceiling:?}");

    // Each frame's cloud sits on that frame's true surface (sampled densely), and the later
    // frames' clouds are nearer their own frame than the source's shape: the motion is there.
    let one_sided = |a: &[Vec3], b: &[Vec3]| {
        let idx = srif_studio::geometry::spatial::PointIndex::new(b).expect("index");
        a.iter().map(|&p| idx.nearest(p).1).sum::<f32>() / a.len() as f32
    };
    let source_surface = surface(&truth[0], 20_000);
    for f in 0..FRAMES {
        let cloud = &result.clouds[f];
        assert_eq!(cloud.len(), source.vertex_count(), "frame {f}: clouds are resampled to the source's vertex count");
        let true_surface = surface(&truth[f], 20_000);
        let cd = chamfer_squared(cloud, &true_surface).expect("chamfer");
        let accuracy = one_sided(cloud, &true_surface);
        let to_source = chamfer_squared(cloud, &source_surface).expect("chamfer");
        let motion = chamfer_squared(&source_surface, &true_surface).expect("chamfer");
        println!(
            "frame {f}: Chamfer {cd:.5} (cloud to surface {accuracy:.5}); the cloud to the source {to_source:.5}; true motion {motion:.5}"
        );
        // RMS 0.055 from the surface: under two pixels' footprint at 64² (0.029 units a pixel).
        assert!(accuracy < 3e-3, "frame {f}: cloud points are {accuracy} (mean squared) off the true surface");
        assert!(cd < 8e-3, "frame {f}: Chamfer {cd} to the true shape");
        if f >= 6 {
            assert!(
                cd < to_source,
                "frame {f}: the cloud is nearer the source ({to_source}) than its own frame ({cd})"
            );
        }
    }
    // Extracting again from the fitted model without a refit gives the same clouds at the same
    // settings, and smoothed ones that stay on the surface.
    let again = srif_studio::pipeline::splats::extract_clouds(
        &result.model,
        &morph,
        settings.size,
        source.vertex_count(),
        &ExtractSettings::default(),
    );
    assert!(again.iter().zip(&result.clouds).all(|(a, c)| a.points == *c), "a re-extraction differs");
    let smooth = ExtractSettings { smooth_neighbours: 16, ..Default::default() };
    let smoothed = srif_studio::pipeline::splats::extract_clouds(
        &result.model,
        &morph,
        settings.size,
        source.vertex_count(),
        &smooth,
    );
    for (f, c) in smoothed.iter().enumerate() {
        let accuracy = one_sided(&c.points, &surface(&truth[f], 20_000));
        assert!(c.points.len() == source.vertex_count() && accuracy < 3e-3, "frame {f}: smoothed {accuracy}");
    }

    // Files: every frame as 3DGS PLY, the interior frames as guidance.
    let splat = read_gaussian_ply(&dir.path().join("splats/frame05.ply")).expect("3DGS PLY");
    assert_eq!(splat.len(), result.model.len());
    let guidance: Vec<_> = std::fs::read_dir(dir.path().join("guidance")).expect("guidance").collect();
    assert_eq!(guidance.len(), FRAMES - 2);
    assert!(dir.path().join("model.safetensors").is_file() && dir.path().join("report.json").is_file());

    // The flow through those clouds passes nearer the true in-between shapes than without them.
    let flow = FlowSettings { steps: 250, points: 400, hidden: 48, preview_every: 0, ..Default::default() };
    let target = &truth[FRAMES - 1];
    let guidance: Vec<GuidanceCloud> = (1..FRAMES - 1)
        .map(|f| GuidanceCloud { time: result.times[f], points: result.clouds[f].clone(), track: None })
        .collect();
    let cancel = AtomicBool::new(false);
    let times: Vec<f32> = (1..FRAMES - 1).map(|f| result.times[f]).collect();
    let error = |g: &[GuidanceCloud]| -> f32 {
        let out = train_flow(&source.positions, &source.faces, &target.positions, g, &flow, &mut |_, _| {}, &cancel)
            .expect("flow");
        let traj = out.weights.trajectory(&source.positions, &times, 16);
        traj.iter()
            .zip(1..FRAMES - 1)
            .map(|(pts, f)| chamfer_squared(pts, &truth[f].positions).expect("chamfer"))
            .sum::<f32>()
            / times.len() as f32
    };
    let guided = error(&guidance);
    let unguided = error(&[]);
    println!("in-between Chamfer: guided {guided:.5}, unguided {unguided:.5}");
    assert!(guided < unguided, "guidance did not bring the flow nearer the true in-betweens ({guided} vs {unguided})");
}

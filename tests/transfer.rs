//! Texture transfer: UVs and colours carried from source to target through the maps, and
//! per-vertex error against a ground truth.

use glam::{Vec2, Vec3};
use srif_studio::geometry::io::{LoadOptions, load_mesh};
use srif_studio::geometry::primitives::grid;
use srif_studio::pipeline::transfer::*;

fn gt_dev(name: &str) -> srif_studio::geometry::Mesh {
    let p = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/gt-dev").join(name);
    load_mesh(&p, &LoadOptions::default()).unwrap().mesh
}

#[test]
fn identity_map_on_a_gt_pair_reproduces_the_source_uvs_exactly() {
    let source = gt_dev("wuson_anim0_bind.obj");
    let target = gt_dev("wuson_anim0_t02.obj");
    assert_eq!(source.vertex_count(), target.vertex_count());
    let (uvs, own) = source_uvs(&source);
    assert!(!own, "Wuson has no UVs: principal-axis UVs");
    let identity: Vec<usize> = (0..target.vertex_count()).collect();
    let pulled = pull_back(&identity, &uvs, Vec2::splat(-1.0));
    assert_eq!(pulled, uvs, "bit for bit");
    // The same with UVs of the mesh's own (a grid's), and with colours.
    let mut g = grid(9);
    g.uvs = Some(g.positions.iter().map(|p| Vec2::new(p.x * 0.5 + 0.25, p.y * 0.25)).collect());
    let (own_uvs, own) = source_uvs(&g);
    assert!(own);
    let id: Vec<usize> = (0..g.vertex_count()).collect();
    assert_eq!(pull_back(&id, &own_uvs, Vec2::ZERO), *g.uvs.as_ref().unwrap());
    let colors = position_colors(&source.positions);
    assert_eq!(pull_back(&identity, &colors, [0.0; 3]), colors);
    // And its error is zero everywhere.
    assert!(target_errors(&target, &identity, &identity).iter().all(|&e| e == 0.0));
}

#[test]
fn principal_axis_uvs_span_the_unit_square_along_the_longest_axis() {
    // A box 4 x 2 x 1: u runs along x (the longest axis), v along y, square cells.
    let pts: Vec<Vec3> = (0..=8)
        .flat_map(|i| {
            (0..=4).flat_map(move |j| (0..=2).map(move |k| Vec3::new(i as f32 * 0.5, j as f32 * 0.5, k as f32 * 0.5)))
        })
        .collect();
    let uv = principal_axis_uvs(&pts);
    let (umin, umax) = uv.iter().fold((f32::MAX, f32::MIN), |(a, b), t| (a.min(t.x), b.max(t.x)));
    let (vmin, vmax) = uv.iter().fold((f32::MAX, f32::MIN), |(a, b), t| (a.min(t.y), b.max(t.y)));
    assert!((umin - 0.0).abs() < 1e-5 && (umax - 1.0).abs() < 1e-5, "{umin} {umax}");
    assert!((vmin - 0.0).abs() < 1e-5 && (vmax - 0.5).abs() < 1e-5, "v spans half: {vmin} {vmax}");
    // u follows x: moving along x changes u and not v.
    let a = pts.iter().position(|p| *p == Vec3::new(0.0, 0.0, 0.0)).unwrap();
    let b = pts.iter().position(|p| *p == Vec3::new(1.0, 0.0, 0.0)).unwrap();
    assert!(((uv[b].x - uv[a].x).abs() - 0.25).abs() < 1e-5);
    assert!((uv[b].y - uv[a].y).abs() < 1e-5);
}

#[test]
fn target_errors_of_a_wrong_map_are_the_distances_to_the_truth() {
    let m = grid(5);
    let n = m.vertex_count();
    let truth: Vec<usize> = (0..n).collect();
    // Every target vertex claims source vertex 0, whose truth is target vertex 0.
    let t2s = vec![0usize; n];
    let e = target_errors(&m, &t2s, &truth);
    let norm = m.area().sqrt();
    for (j, &ej) in e.iter().enumerate() {
        assert!((ej - m.positions[j].distance(m.positions[0]) / norm).abs() < 1e-6);
    }
    assert!(target_errors(&m, &[n + 5], &truth)[0].is_nan(), "out of range: no error value");
}

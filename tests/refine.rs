//! The refinement after the flow: closest points on surfaces, ARAP-ICP on the mesh, and the
//! sliding case of issue #17 (a rope slid along its own curve), which the deformation graph
//! does not recover and ARAP-ICP does.

use glam::{Quat, Vec3};
use srif_studio::app::load_shape;
use srif_studio::geometry::Mesh;
use srif_studio::geometry::primitives::icosphere;
use srif_studio::geometry::spatial::{SurfaceIndex, closest_point_on_triangle};
use srif_studio::pipeline::refine::arap_icp::{ArapIcpSettings, RefineProblem, arap_icp, mesh_edges};
use srif_studio::pipeline::refine::{RefineMethod, RefineSettings, refine, refine_mesh};
use std::path::PathBuf;
use std::sync::atomic::AtomicBool;

fn data(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/data").join(name)
}

fn mean_distance(a: &[Vec3], b: &[Vec3]) -> f32 {
    a.iter().zip(b).map(|(p, q)| p.distance(*q)).sum::<f32>() / a.len() as f32
}

#[test]
fn closest_points_on_a_triangle_in_every_region() {
    let (a, b, c) = (Vec3::ZERO, Vec3::X, Vec3::Y);
    let cases = [
        (Vec3::new(0.2, 0.2, 1.0), Vec3::new(0.2, 0.2, 0.0)), // above the face
        (Vec3::new(-1.0, -1.0, 0.5), a),                      // beyond vertex a
        (Vec3::new(2.0, -0.5, 0.0), b),                       // beyond vertex b
        (Vec3::new(-0.5, 3.0, 0.0), c),                       // beyond vertex c
        (Vec3::new(0.5, -1.0, 0.0), Vec3::new(0.5, 0.0, 0.0)), // beyond edge ab
        (Vec3::new(-1.0, 0.3, 0.0), Vec3::new(0.0, 0.3, 0.0)), // beyond edge ac
        (Vec3::new(1.0, 1.0, 0.0), Vec3::new(0.5, 0.5, 0.0)), // beyond edge bc
    ];
    for (p, want) in cases {
        let (got, w) = closest_point_on_triangle(p, a, b, c);
        assert!(got.distance(want) < 1e-6, "{p}: {got} != {want}");
        let from_weights = a * w[0] + b * w[1] + c * w[2];
        assert!(
            from_weights.distance(got) < 1e-6
                && (w.iter().sum::<f32>() - 1.0).abs() < 1e-6
                && w.iter().all(|&x| x >= -1e-6),
            "{w:?}"
        );
    }
    // A degenerate (zero-area) triangle gives one of its points, not NaN.
    let (got, w) = closest_point_on_triangle(Vec3::new(0.3, 1.0, 0.0), a, Vec3::X, Vec3::X * 2.0);
    assert!(got.is_finite() && w.iter().all(|x| x.is_finite()));
}

#[test]
fn surface_index_matches_brute_force_on_a_sphere() {
    let sphere = icosphere(3);
    let index = SurfaceIndex::new(&sphere.positions, &sphere.faces).unwrap();
    let mut rng = 12345u64;
    let mut next = || {
        rng = rng.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        ((rng >> 33) as f32 / (1u64 << 31) as f32) * 2.0 - 1.0
    };
    let mut vertex_gap = 0.0f32;
    for _ in 0..300 {
        let q = Vec3::new(next(), next(), next()).normalize_or(Vec3::X) * (0.9 + 0.2 * next().abs());
        let got = index.closest(q);
        let brute = sphere
            .faces
            .iter()
            .map(|f| {
                closest_point_on_triangle(
                    q,
                    sphere.positions[f[0] as usize],
                    sphere.positions[f[1] as usize],
                    sphere.positions[f[2] as usize],
                )
                .0
            })
            .min_by(|x, y| x.distance_squared(q).total_cmp(&y.distance_squared(q)))
            .unwrap();
        assert!(
            (got.point.distance(q) - brute.distance(q)).abs() < 1e-5,
            "{q}: {} vs {}",
            got.point.distance(q),
            brute.distance(q)
        );
        let w = got.weights;
        let from_weights: Vec3 = (0..3).map(|k| sphere.positions[got.vertices[k]] * w[k]).sum();
        assert!(from_weights.distance(got.point) < 1e-5);
        let nearest_vertex = sphere.positions.iter().map(|p| p.distance(q)).fold(f32::MAX, f32::min);
        vertex_gap += nearest_vertex - got.point.distance(q);
    }
    assert!(vertex_gap > 0.0, "the surface is closer than the vertex grid");
    // Without faces the index is the nearest vertex.
    let cloud = SurfaceIndex::new(&sphere.positions, &[]).unwrap();
    let p = cloud.closest(Vec3::new(0.0, 0.0, 2.0));
    assert_eq!(p.weights, [1.0, 0.0, 0.0]);
    assert!(sphere.positions.contains(&p.point));
}

#[test]
fn mesh_edges_are_unique_and_undirected() {
    let edges = mesh_edges(4, &[[0, 1, 2], [2, 1, 3], [3, 3, 1], [0, 9, 1]]);
    assert_eq!(edges, vec![(0, 1), (0, 2), (1, 2), (1, 3), (2, 3)]);
}

/// A rigid motion costs ARAP nothing, so ARAP-ICP must find one that is small enough for
/// closest points to see it; and a mesh already on its target stays there.
#[test]
fn arap_icp_recovers_a_small_rigid_motion_and_keeps_a_perfect_fit() {
    let sphere = icosphere(3);
    let squashed: Vec<Vec3> = sphere.positions.iter().map(|p| *p * Vec3::new(1.0, 0.6, 0.8)).collect();
    let motion = |p: Vec3| Quat::from_rotation_z(0.12) * p + Vec3::new(0.05, -0.03, 0.02);
    let target: Vec<Vec3> = squashed.iter().map(|&p| motion(p)).collect();
    let cancel = AtomicBool::new(false);
    let problem = RefineProblem::new(&squashed, &sphere.faces, &squashed, &target, &sphere.faces);
    let out = arap_icp(&problem, &ArapIcpSettings::default(), &cancel).unwrap();
    let before = mean_distance(&squashed, &target);
    let after = mean_distance(&out.positions, &target);
    eprintln!("rigid motion: per-vertex error {before:.4} -> {after:.5} in {} rounds", out.iterations);
    assert!(after < 0.05 * before, "{before} -> {after}");
    let on_target = RefineProblem::new(&target, &sphere.faces, &target, &target, &sphere.faces);
    let still = arap_icp(&on_target, &ArapIcpSettings::default(), &cancel).unwrap();
    assert!(mean_distance(&still.positions, &target) < 1e-5);
    // A cancelled run stops before its first round and says so.
    let cancelled = arap_icp(&problem, &ArapIcpSettings::default(), &AtomicBool::new(true)).unwrap();
    assert!(cancelled.cancelled && cancelled.iterations == 0);
}

/// A sphere turned about its axis is the same surface, so closest points cannot see the turn:
/// without landmarks ARAP-ICP leaves it in place; four landmark pulls (vertices to where the
/// turn takes them) turn the whole sphere, and the refinement passes them on alike.
#[test]
fn landmark_pulls_turn_a_sphere_that_closest_points_cannot_see_turned() {
    let sphere = icosphere(3);
    let turn = Quat::from_rotation_z(0.3);
    let turned: Vec<Vec3> = sphere.positions.iter().map(|&p| turn * p).collect();
    let cancel = AtomicBool::new(false);
    let problem = RefineProblem::new(&sphere.positions, &sphere.faces, &sphere.positions, &turned, &sphere.faces);
    let still = arap_icp(&problem, &ArapIcpSettings::default(), &cancel).expect("a solve");
    let moved = mean_distance(&still.positions, &sphere.positions);
    assert!(moved < 0.01, "no pull sees the turn: moved {moved}");
    // Four vertices spread over the sphere, each pulled to its turned place.
    let n = sphere.positions.len();
    let landmarks: Vec<(usize, Vec3)> = [0, n / 4, n / 2, 3 * n / 4].iter().map(|&i| (i, turned[i])).collect();
    let with = problem.with_landmarks(&landmarks);
    let out = arap_icp(&with, &ArapIcpSettings::default(), &cancel).expect("a solve");
    let error = mean_distance(&out.positions, &turned);
    let before = mean_distance(&sphere.positions, &turned);
    eprintln!("landmarks: per-vertex error to the turned sphere {before:.4} -> {error:.4}");
    assert!(error < 0.2 * before, "the landmarks turn it: {before} -> {error}");
    let refined = refine_mesh(&with, &RefineSettings::default(), &cancel).expect("a refinement");
    let refined_error = mean_distance(&refined.positions, &turned);
    assert!(refined_error < 0.2 * before, "refine_mesh keeps the landmarks: {before} -> {refined_error}");
    // A landmark on a vertex that does not exist, or at a point that is not one, is skipped.
    let bad = [(n + 7, Vec3::ZERO), (1, Vec3::NAN)];
    let skipped = arap_icp(&problem.with_landmarks(&bad), &ArapIcpSettings::default(), &cancel).expect("a solve");
    assert!(skipped.positions.iter().all(|p| p.is_finite()));
    assert!(mean_distance(&skipped.positions, &sphere.positions) < 0.01);
}

/// Parts that nothing pulls (a far component of the source with no target near it, an
/// isolated vertex) stay finite and in place: pulls longer than `max_pull` are dropped and the
/// damping keeps the system definite.
#[test]
fn arap_icp_keeps_unmatched_parts_finite() {
    let sphere = icosphere(2);
    let n = sphere.positions.len() as u32;
    let mut positions = sphere.positions.clone();
    positions.extend(sphere.positions.iter().map(|p| *p + Vec3::new(10.0, 0.0, 0.0)));
    positions.push(Vec3::new(0.0, 50.0, 0.0));
    let mut faces = sphere.faces.clone();
    faces.extend(sphere.faces.iter().map(|f| f.map(|i| i + n)));
    let target: Vec<Vec3> = sphere.positions.iter().map(|p| *p * 1.1).collect();
    let problem = RefineProblem::new(&positions, &faces, &positions, &target, &sphere.faces);
    let out = arap_icp(&problem, &ArapIcpSettings::default(), &AtomicBool::new(false)).unwrap();
    assert!(out.positions.iter().all(|p| p.is_finite()));
    assert!(
        out.positions.last().unwrap().distance(Vec3::new(0.0, 50.0, 0.0)) < 1e-3,
        "{}",
        out.positions.last().unwrap()
    );
    let far_moved = mean_distance(&out.positions[n as usize..2 * n as usize], &positions[n as usize..2 * n as usize]);
    assert!(far_moved < 1e-3, "the far sphere stays: {far_moved}");
    let near = mean_distance(&out.positions[..n as usize], &target);
    assert!(near < 0.01, "the near sphere reaches the target: {near}");
    let nothing = RefineProblem::new(&[], &[], &[], &target, &[]);
    assert!(arap_icp(&nothing, &ArapIcpSettings::default(), &AtomicBool::new(false)).is_none());
}

/// Issue #17's sliding case, reproduced: a rope slid 4 % of its length along its own curve
/// (tests/data/gt-synth, same vertex order). Started from the source itself, the deformation
/// graph (the refinement before ARAP-ICP) leaves the rope where it was, stretched at the ends;
/// ARAP-ICP slides it.
#[test]
fn the_slid_rope_is_recovered_by_arap_icp_and_not_by_the_graph() {
    let source = load_shape(&data("gt-synth/rope_a.obj"), true).unwrap();
    let target = load_shape(&data("gt-synth/rope_slid.obj"), true).unwrap();
    let (s, t): (&Mesh, Mesh) = (&source.normalized.mesh, target.aligned(&Default::default()));
    assert_eq!(s.vertex_count(), t.vertex_count());
    let cancel = AtomicBool::new(false);
    let start = mean_distance(&s.positions, &t.positions);
    let icp = refine_mesh(
        &RefineProblem::new(&s.positions, &s.faces, &s.positions, &t.positions, &t.faces),
        &RefineSettings::default(),
        &cancel,
    )
    .unwrap();
    let graph = refine(
        &s.positions,
        &t.positions,
        &RefineSettings { method: RefineMethod::Graph, ..Default::default() },
        &cancel,
    )
    .unwrap();
    let (icp_err, graph_err) =
        (mean_distance(&icp.positions, &t.positions), mean_distance(&graph.positions, &t.positions));
    eprintln!("rope: per-vertex error {start:.4} at the start, graph {graph_err:.4}, ARAP-ICP {icp_err:.4}");
    assert!(icp_err < 0.004, "ARAP-ICP slides the rope: {start} -> {icp_err}");
    assert!(graph_err > 0.01, "the graph does not: {start} -> {graph_err}");
    assert!(icp.chamfer_after < icp.chamfer_before);
}

/// The whole registration at small settings on the rope, scored by `srif eval` with the
/// paper's metric (mean geodesic error over sqrt(area)): it stays under 0.01 (the graph
/// refinement gave 0.064 to 0.098 at the bench settings; pyFM 0.0021, NICP 0.025).
#[test]
fn srif_eval_keeps_the_slid_rope_under_a_hundredth() {
    let dir = tempfile::tempdir().unwrap();
    let list = dir.path().join("pairs.txt");
    std::fs::write(
        &list,
        format!("{} {}\n", data("gt-synth/rope_a.obj").display(), data("gt-synth/rope_slid.obj").display()),
    )
    .unwrap();
    let out = dir.path().join("eval");
    let status = std::process::Command::new(env!("CARGO_BIN_EXE_srif"))
        .args(["eval", list.to_str().unwrap(), "--out", out.to_str().unwrap()])
        .args(["--steps", "150", "--points", "300", "--hidden", "32", "--samples", "100"])
        .status()
        .unwrap();
    assert!(status.success());
    let csv = std::fs::read_to_string(out.join("results.csv")).unwrap();
    let row: Vec<&str> = csv.lines().nth(1).unwrap().split(',').collect();
    assert_eq!(row[0], "srif", "{csv}");
    let error: f64 = row[4].parse().unwrap();
    eprintln!("rope, srif eval at 150 steps: mean geodesic error {error:.4}");
    assert!(error < 0.01, "{csv}");
}

/// A square sheet of `n` x `n` vertices over [-1, 1]^2 at height `z`, its normals along `up`
/// (+z when true) by its winding.
fn sheet(n: usize, z: f32, up: bool) -> (Vec<Vec3>, Vec<[u32; 3]>) {
    let at = |i: usize| -1.0 + 2.0 * i as f32 / (n - 1) as f32;
    let positions = (0..n * n).map(|k| Vec3::new(at(k % n), at(k / n), z)).collect();
    let mut faces = Vec::new();
    for y in 0..n - 1 {
        for x in 0..n - 1 {
            let v = |dx: usize, dy: usize| ((y + dy) * n + x + dx) as u32;
            let (a, b, c, d) = (v(0, 0), v(1, 0), v(1, 1), v(0, 1));
            if up {
                faces.extend([[a, b, c], [a, c, d]]);
            } else {
                faces.extend([[a, c, b], [a, d, c]]);
            }
        }
    }
    (positions, faces)
}

#[test]
fn the_normal_test_keeps_a_sheet_off_the_back_face_it_is_nearest() {
    // The target is a thin shell: a top sheet facing up at z = 1 and a bottom sheet facing down
    // at z = 0.95. The source sheet faces up and sits at 0.97, nearer the bottom sheet's back.
    // Closest points alone pull it onto the face that looks away from it; with the normal test
    // only the up-facing top sheet pulls, and it lands there.
    let (source, source_faces) = sheet(11, 0.97, true);
    let (top, top_faces) = sheet(11, 1.0, true);
    let (bottom, bottom_faces) = sheet(11, 0.95, false);
    let offset = top.len() as u32;
    let target: Vec<Vec3> = top.iter().chain(&bottom).copied().collect();
    let target_faces: Vec<[u32; 3]> =
        top_faces.iter().copied().chain(bottom_faces.iter().map(|f| f.map(|i| i + offset))).collect();
    let cancel = AtomicBool::new(false);
    let mean_height = |settings: &ArapIcpSettings| {
        let problem = RefineProblem::new(&source, &source_faces, &source, &target, &target_faces);
        let out = arap_icp(&problem, settings, &cancel).expect("a solve");
        out.positions.iter().map(|p| p.z).sum::<f32>() / out.positions.len() as f32
    };
    let off = ArapIcpSettings::default();
    assert!(off.max_normal_angle >= 180.0, "off by default");
    let without = mean_height(&off);
    let with = mean_height(&ArapIcpSettings { max_normal_angle: 60.0, ..off });
    assert!(without < 0.97, "closest points pull the sheet onto the back face: {without}");
    assert!((with - 1.0).abs() < 0.003, "the normal test leaves it on the facing sheet: {with}");
    // The target stored inside out (every face's winding flipped) is turned back by its volume.
    let flipped_faces: Vec<[u32; 3]> = target_faces.iter().map(|&[a, b, c]| [a, c, b]).collect();
    let inside_out = RefineProblem::new(&source, &source_faces, &source, &target, &flipped_faces);
    let out = arap_icp(&inside_out, &ArapIcpSettings { max_normal_angle: 60.0, ..off }, &cancel).expect("a solve");
    let flipped = out.positions.iter().map(|p| p.z).sum::<f32>() / out.positions.len() as f32;
    assert!((flipped - with).abs() < 1e-4, "an inside-out target reads as the right one: {flipped} vs {with}");
}

#[test]
fn an_arap_icp_record_without_the_normal_test_reads_as_off() {
    let off = ArapIcpSettings::default();
    let record = serde_json::to_value(off).expect("json");
    assert!(record.get("max_normal_angle").is_none(), "off is left out of the record: {record}");
    let on = ArapIcpSettings { max_normal_angle: 60.0, ..off };
    let record = serde_json::to_value(on).expect("json");
    assert_eq!(record.get("max_normal_angle").and_then(|v| v.as_f64()), Some(60.0));
    let read: ArapIcpSettings = serde_json::from_value(record).expect("read");
    assert_eq!(read, on);
    let mut old = serde_json::to_value(on).expect("json");
    old.as_object_mut().expect("an object").remove("max_normal_angle");
    let read: ArapIcpSettings = serde_json::from_value(old).expect("read");
    assert_eq!(read, off);
}

/// A tail the closest-point pull cannot carry is carried by the extremity matching: the source
/// is a body with four legs, a head and a tail straight back (spikes on a sphere), the target
/// the same body with its tail bent up, as a cow's hanging tail and a bull's raised one. The
/// flow has done nothing (it starts from the source), so the first pass leaves the tail where
/// no target surface is near enough to pull it; the second pulls its tip to the tail tip the
/// legs' distances single out.
#[test]
fn extremity_matching_carries_a_tail_the_closest_point_pull_leaves_behind() {
    let legs = [
        Vec3::new(1.0, -1.0, 0.6),
        Vec3::new(1.0, -1.0, -0.6),
        Vec3::new(-1.0, -1.0, 0.6),
        Vec3::new(-1.0, -1.0, -0.6),
    ];
    let head = Vec3::new(1.0, 0.4, 0.0).normalize();
    let back = Vec3::new(-1.0, 0.0, 0.0);
    let spikes: Vec<(Vec3, f32)> =
        legs.iter().map(|&d| (d.normalize(), 1.5)).chain([(head, 0.8), (back, 1.2)]).collect();
    let sphere = icosphere(4);
    let rest: Vec<Vec3> = sphere
        .positions
        .iter()
        .map(|&p| {
            let n = p.normalize();
            n * (1.0 + spikes.iter().map(|&(d, l)| l * ((n.dot(d) - 0.9) / 0.1).max(0.0).powf(1.5)).sum::<f32>())
        })
        .collect();
    let faces = sphere.faces.clone();
    // The target's tail bent up about its root, the more the further out (its distances to the
    // legs change little).
    let root = back;
    let target: Vec<Vec3> = rest
        .iter()
        .map(|&p| {
            let out = (p.length() - 1.0).max(0.0) / 1.2;
            if p.normalize().dot(back) <= 0.9 || out == 0.0 {
                return p;
            }
            root + Quat::from_axis_angle(Vec3::Z, -100f32.to_radians() * out) * (p - root)
        })
        .collect();
    let extreme = |points: &[Vec3], d: Vec3| {
        (0..points.len()).max_by(|&a, &b| points[a].dot(d).total_cmp(&points[b].dot(d))).expect("vertices")
    };
    // The same vertex on both: the target is the source bent.
    let tip = extreme(&rest, back);
    let target_tip = tip;
    let cancel = AtomicBool::new(false);
    let refined = |settings: &RefineSettings| {
        refine_mesh(&RefineProblem::new(&rest, &faces, &rest, &target, &faces), settings, &cancel)
            .expect("a refinement")
    };
    let one_pass = refined(&RefineSettings { extremities: None, ..RefineSettings::default() });
    let matched = refined(&RefineSettings::default());
    let found = matched.extremities.as_ref().expect("the matching ran");
    let off = |r: &srif_studio::pipeline::refine::RefineOutcome| r.positions[tip].distance(target[target_tip]);
    eprintln!(
        "tail tip off by {:.3} after one pass, {:.3} with the matching; {found:?}",
        off(&one_pass),
        off(&matched)
    );
    assert!(off(&one_pass) > 0.5, "one pass leaves the tail behind");
    // One match: the source's tail tip with a vertex of the target's outer tail (the target is
    // the source bent, so its vertex order is the ground truth), and the second pass takes the
    // tip there. (The bend stretches the curl's outer side, so the target's most extreme vertex
    // is one of the tip's neighbours there, not the tip's own.)
    let &[(s, t, _)] = &found.matched[..] else { panic!("one match: {found:?}") };
    assert!(found.anchors.len() >= 4, "{found:?}");
    assert_eq!(s, tip);
    assert!(rest[t].normalize().dot(back) > 0.9 && rest[t].length() > 1.8, "{}", rest[t]);
    assert!(matched.positions[tip].distance(target[t]) < 0.05);
    assert!(off(&matched) < off(&one_pass) - 0.3);
    // The feet stay on the feet.
    for d in legs {
        let (foot, target_foot) = (extreme(&rest, d), extreme(&target, d));
        assert!(matched.positions[foot].distance(target[target_foot]) < 0.1);
    }
}

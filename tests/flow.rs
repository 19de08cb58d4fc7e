//! Stage 4: Chamfer, solvers, gradients, weights, guidance input and training on real data.

use burn::prelude::*;
use burn::tensor::TensorData;
use glam::{Quat, Vec3};
use srif_studio::geometry::Mesh;
use srif_studio::geometry::align::icp_align;
use srif_studio::geometry::io::{LoadOptions, PlyEncoding, load_mesh, save_ply};
use srif_studio::geometry::transform::{Alignment, CenterMode, NormalizedMesh};
use srif_studio::pipeline::flow::loss::{CloudTarget, Neighbourhood, arap_energy, chamfer, points_tensor};
use srif_studio::pipeline::flow::net::{FlowNet, SeededRng};
use srif_studio::pipeline::flow::ode::{Solver, integrate};
use srif_studio::pipeline::flow::weights::FlowWeights;
use srif_studio::pipeline::flow::*;
use srif_studio::pipeline::refine::{RefineSettings, refine};
use srif_studio::pipeline::register::{frame_number, load_guidance, read_map};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn normalized(path: &Path) -> Mesh {
    let m = load_mesh(path, &LoadOptions::default()).unwrap().mesh;
    NormalizedMesh::new(&m, CenterMode::BoundingBox).unwrap().mesh
}

fn random_points(n: usize, seed: u64) -> Vec<Vec3> {
    let mut r = SeededRng::new(seed);
    (0..n).map(|_| Vec3::new(r.uniform(1.0), r.uniform(1.0), r.uniform(1.0))).collect()
}

fn device() -> Device {
    Device::default().autodiff()
}

fn scalar(t: Tensor<1>) -> f32 {
    t.into_data().try_to_vec::<f32>().unwrap()[0]
}

#[test]
fn chamfer_matches_brute_force_and_finite_differences() {
    let dev = device();
    let pred = random_points(40, 1);
    let target = random_points(30, 2);
    let brute = |a: &[Vec3], b: &[Vec3]| {
        a.iter().map(|p| b.iter().map(|q| p.distance_squared(*q)).fold(f32::MAX, f32::min)).sum::<f32>()
            / a.len() as f32
    };
    let expected = brute(&pred, &target) + brute(&target, &pred);
    let tgt = CloudTarget::new(target.clone(), &dev).unwrap();
    let x = points_tensor(&pred, &dev).require_grad();
    let loss = chamfer(x.clone(), &tgt);
    assert!((scalar(loss.clone()) - expected).abs() < 1e-5, "{} vs {expected}", scalar(loss.clone()));
    let grads = loss.backward();
    let g: Vec<f32> = x.grad(&grads).unwrap().into_data().try_to_vec::<f32>().unwrap();
    let eps = 1e-3f32;
    for k in [0usize, 7, 31, 64, 100, 119] {
        let (i, c) = (k / 3, k % 3);
        let mut plus = pred.clone();
        plus[i][c] += eps;
        let mut minus = pred.clone();
        minus[i][c] -= eps;
        let fd = ((brute(&plus, &target) + brute(&target, &plus)) - (brute(&minus, &target) + brute(&target, &minus)))
            / (2.0 * eps);
        assert!(
            (fd - g[k]).abs() < 2e-3 + 0.02 * fd.abs(),
            "coordinate {k}: autodiff {} vs finite differences {fd}",
            g[k]
        );
    }
}

/// y' = A y with A a rotation about z plus a decay along z: y(s) = exp(A s) y0 in closed form.
#[test]
fn solvers_integrate_a_linear_ode_to_its_closed_form() {
    let dev = device();
    // Rows of A^T, so that x A^T = (A x^T)^T.
    let a_t =
        Tensor::<2>::from_data(TensorData::new(vec![0.0f32, 1.0, 0.0, -1.0, 0.0, 0.0, 0.0, 0.0, -0.5], [3, 3]), &dev);
    let f = |x: Tensor<2>, _s: f32| x.matmul(a_t.clone());
    let y0 = vec![Vec3::new(1.0, 0.0, 1.0), Vec3::new(0.3, -0.7, 2.0)];
    let closed = |p: Vec3, s: f32| {
        Vec3::new(p.x * s.cos() - p.y * s.sin(), p.x * s.sin() + p.y * s.cos(), p.z * (-0.5 * s).exp())
    };
    let times = [0.0f32, 0.5, 1.0, 2.0];
    for (solver, tol) in
        [(Solver::Rk4 { steps_per_unit: 8 }, 2e-5), (Solver::Dopri5 { atol: 1e-6, rtol: 1e-6, max_steps: 500 }, 2e-5)]
    {
        let (states, stats) = integrate(&f, points_tensor(&y0, &dev), &times, &solver).unwrap();
        for (state, &t) in states.iter().zip(&times) {
            let got = srif_studio::pipeline::flow::loss::tensor_points(state);
            for (g, p) in got.iter().zip(&y0) {
                assert!(g.distance(closed(*p, t)) < tol, "{solver:?} at s = {t}: {g} vs {}", closed(*p, t));
            }
        }
        assert!(stats.accepted > 0);
    }
    assert!(integrate(&f, points_tensor(&y0, &dev), &[0.5, 0.2], &Solver::default()).is_err(), "times must ascend");
}

#[test]
fn the_flow_is_invertible_and_the_plain_evaluator_matches_the_training_graph() {
    let net = FlowNet::new(16, 4, 7, &device());
    let w = net.snapshot();
    let pts = random_points(50, 3);
    let mut x: Vec<Vec3> = pts.iter().map(|&p| w.to_flow_space(p)).collect();
    w.integrate_flow_space(&mut x, 0.0, 1.0, 32);
    let moved = x.clone();
    w.integrate_flow_space(&mut x, 1.0, 0.0, 32);
    let back: Vec<Vec3> = x.iter().map(|&p| w.from_flow_space(p)).collect();
    let err = back.iter().zip(&pts).map(|(a, b)| a.distance(*b)).fold(0.0f32, f32::max);
    let travel = moved.iter().zip(&pts).map(|(a, b)| a.distance(*b)).fold(0.0f32, f32::max);
    assert!(travel > 0.01, "the random flow moves points ({travel})");
    assert!(err < 1e-5, "forward then backward returns the start: {err}");
    let times = [0.0, 0.4, 1.0];
    let plain = w.trajectory(&pts, &times, 8);
    let burn_side = states_with_net(&net, &pts, &times, &Solver::Rk4 { steps_per_unit: 8 }).unwrap();
    for (a, b) in plain.iter().flatten().zip(burn_side.iter().flatten()) {
        assert!(a.distance(*b) < 1e-5, "{a} vs {b}");
    }
}

/// The training loss as a function of the network (no backward), for finite differences.
fn loss_of(net: &FlowNet, src: &[Vec3], tgt: &CloudTarget, nb: &Neighbourhood) -> Tensor<1> {
    let dev = device();
    let end = net.end_time();
    let end2 = end.clone().unsqueeze_dim::<2>(0);
    let f = |x: Tensor<2>, s: f32| net.velocity(x, end.clone() * s) * end2.clone();
    let (states, _) =
        integrate(&f, net.to_flow_space(points_tensor(src, &dev)), &[0.0, 1.0], &Solver::Rk4 { steps_per_unit: 4 })
            .unwrap();
    let y = net.from_flow_space(states[1].clone());
    chamfer(y.clone(), tgt) * 10.0 + arap_energy(y, nb) * 2.0
}

#[test]
fn loss_gradient_matches_finite_differences_on_a_tiny_network() {
    let dev = device();
    let src = random_points(24, 4);
    let tgt_pts: Vec<Vec3> = src.iter().map(|p| *p * 1.2 + Vec3::new(0.1, 0.0, -0.05)).collect();
    let tgt = CloudTarget::new(tgt_pts, &dev).unwrap();
    let nb = Neighbourhood::knn(&src, 6, &dev);
    let net = FlowNet::new(4, 3, 11, &dev);
    let loss = loss_of(&net, &src, &tgt, &nb);
    let w0 = net.layer_weight(0).unwrap();
    let grads = loss.backward();
    let g: Vec<f32> = w0.grad(&grads).unwrap().into_data().try_to_vec::<f32>().unwrap();
    let base = net.snapshot();
    let eps = 2e-3f32;
    let mut checked = 0;
    for k in 0..base.layers[0].w.len() {
        let eval = |delta: f32| {
            let mut w = base.clone();
            w.layers[0].w[k] += delta;
            scalar(loss_of(&FlowNet::from_weights(&w, &dev), &src, &tgt, &nb))
        };
        let fd = (eval(eps) - eval(-eps)) / (2.0 * eps);
        if fd.abs() < 1e-3 {
            continue;
        }
        checked += 1;
        assert!((fd - g[k]).abs() < 0.05 * fd.abs() + 1e-3, "weight {k}: autodiff {} vs finite differences {fd}", g[k]);
    }
    assert!(checked >= 6, "{checked} weights with a measurable gradient");
}

#[test]
fn weights_round_trip_through_safetensors_and_bad_files_are_errors() {
    let dir = tempfile::tempdir().unwrap();
    let w = FlowNet::new(8, 4, 5, &device()).snapshot();
    let (wp, cp) = (dir.path().join("flow.safetensors"), dir.path().join("flow.json"));
    w.save(&wp, &cp).unwrap();
    assert_eq!(FlowWeights::load(&wp).unwrap(), w);
    let config: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&cp).unwrap()).unwrap();
    assert_eq!(config["hidden"], 8);
    std::fs::write(dir.path().join("bad.safetensors"), b"not a tensor file").unwrap();
    assert!(FlowWeights::load(&dir.path().join("bad.safetensors")).is_err());
    assert!(FlowWeights::load(&dir.path().join("missing.safetensors")).is_err());
}

#[test]
fn guidance_folder_is_read_in_frame_order_and_cleaned() {
    assert_eq!(frame_number("inter_12.ply"), Some(12));
    assert_eq!(frame_number("frame7b.ply"), Some(7));
    assert_eq!(frame_number("cloud.ply"), None);
    let dir = tempfile::tempdir().unwrap();
    // Directory order and name order both differ from frame order: 1, 2, 10.
    for (frame, x) in [(10, 3.0f32), (2, 2.0), (1, 1.0)] {
        let mut pts = random_points(300, frame as u64);
        for p in &mut pts {
            p.x += x * 10.0;
        }
        pts.push(Vec3::new(x * 10.0 + 50.0, 40.0, 40.0)); // a far outlier
        let m = Mesh { positions: pts, ..Default::default() };
        save_ply(&m, &dir.path().join(format!("inter_{frame}.ply")), PlyEncoding::BinaryLittleEndian).unwrap();
    }
    let g = load_guidance(dir.path(), 100).unwrap();
    assert_eq!(g.len(), 3);
    assert_eq!(g.iter().map(|c| c.time).collect::<Vec<_>>(), vec![0.25, 0.5, 0.75]);
    for (k, cloud) in g.iter().enumerate() {
        assert_eq!(cloud.points.len(), 100, "resampled to the requested count");
        let mean_x = cloud.points.iter().map(|p| p.x).sum::<f32>() / 100.0;
        assert!((mean_x - (k as f32 + 1.0) * 10.0).abs() < 1.0, "cloud {k} is frame {}", k + 1);
        assert!(cloud.points.iter().all(|p| p.y < 2.0), "the outlier was removed");
    }
}

fn mean_error(a: &[Vec3], b: &[Vec3]) -> f32 {
    a.iter().zip(b).map(|(p, q)| p.distance(*q)).sum::<f32>() / a.len() as f32
}

fn quick_settings(steps: usize, points: usize) -> FlowSettings {
    FlowSettings { steps, points, hidden: 48, decay_every: steps * 3 / 4, preview_every: 0, ..Default::default() }
}

#[test]
fn training_registers_a_twisted_copy_of_a_real_mesh() {
    let src = normalized(&root().join("assets/teapot_b.obj"));
    // A smooth twist about y plus a bend, applied in part at the guidance times: same vertex
    // order throughout, so the answer is known.
    let warp = |p: Vec3, a: f32| {
        let twisted = Quat::from_rotation_y(0.6 * a * p.y) * p;
        twisted + Vec3::new(0.0, 0.15 * a * twisted.x * twisted.x, 0.0)
    };
    let tgt: Vec<Vec3> = src.positions.iter().map(|&p| warp(p, 1.0)).collect();
    let guidance: Vec<GuidanceCloud> = [0.25f32, 0.5, 0.75]
        .iter()
        .map(|&s| GuidanceCloud { time: s, points: src.positions.iter().map(|&p| warp(p, s)).collect(), track: None })
        .collect();
    let before = mean_error(&src.positions, &tgt);
    let settings = FlowSettings { learning_rate: 5e-3, ..quick_settings(150, 300) };
    let mut results = Vec::new();
    for g in [&[][..], &guidance[..]] {
        let out = train_flow(&src.positions, &src.faces, &tgt, g, &settings, &mut |_, _| {}, &AtomicBool::new(false))
            .unwrap();
        let first = out.history.first().unwrap().chamfer_target;
        let last = out.history.last().unwrap().chamfer_target;
        let after = mean_error(&out.weights.deform(&src.positions, 1.0, 16), &tgt);
        let halfway = mean_error(&out.weights.deform(&src.positions, 0.5, 16), &guidance[1].points);
        eprintln!(
            "twist with {} guidance clouds: Chamfer {first:.5} -> {last:.5}, vertex error {before:.4} -> {after:.4}, at s = 0.5 {halfway:.4} ({:.1} s)",
            g.len(),
            out.seconds
        );
        assert!(last < 0.5 * first, "Chamfer to the target drops: {first} -> {last}");
        assert!(after < 0.9 * before, "vertices move towards their true positions: {before} -> {after}");
        results.push((after, halfway));
    }
    assert!(
        results[1].1 < results[0].1,
        "guidance clouds pull the middle of the morph onto the half-way shape: {results:?}"
    );
}

#[test]
fn training_on_the_wuson_pose_pair_beats_rigid_registration() {
    let src = normalized(&root().join("tests/data/gt-dev/wuson_anim0_bind.obj"));
    let tgt = normalized(&root().join("tests/data/gt-dev/wuson_anim0_t02.obj"));
    let identity = mean_error(&src.positions, &tgt.positions);
    // Without a flow, the best a rigid motion does (ICP, source onto target).
    let icp = icp_align(&tgt.positions, &src.positions, &Alignment::default(), 50, false).unwrap();
    let rigid: Vec<Vec3> = src.positions.iter().map(|&p| icp.alignment.apply(p)).collect();
    let rigid_err = mean_error(&rigid, &tgt.positions);
    let out = train_flow(
        &src.positions,
        &src.faces,
        &tgt.positions,
        &[],
        &quick_settings(150, 400),
        &mut |_, _| {},
        &AtomicBool::new(false),
    )
    .unwrap();
    let moved = out.weights.deform(&src.positions, 1.0, 16);
    let flow_err = mean_error(&moved, &tgt.positions);
    let (first, last) = (out.history[0].chamfer_target, out.history.last().unwrap().chamfer_target);
    eprintln!(
        "wuson: identity {identity:.4}, rigid ICP {rigid_err:.4}, flow {flow_err:.4}; Chamfer {first:.5} -> {last:.5} ({:.1} s)",
        out.seconds
    );
    assert!(last < 0.5 * first, "Chamfer drops: {first} -> {last}");
    assert!(flow_err < 0.9 * identity.min(rigid_err), "flow {flow_err} vs identity {identity} and rigid {rigid_err}");
    // Refinement after the flow, as `register` runs it.
    let refined = refine(&moved, &tgt.positions, &RefineSettings::default(), &AtomicBool::new(false)).unwrap();
    let refined_err = mean_error(&refined.positions, &tgt.positions);
    // And refinement alone, without the flow, from the source as it is.
    let alone = refine(&src.positions, &tgt.positions, &RefineSettings::default(), &AtomicBool::new(false)).unwrap();
    let alone_err = mean_error(&alone.positions, &tgt.positions);
    eprintln!("wuson: flow + refinement {refined_err:.4}, refinement alone {alone_err:.4}");
    assert!(refined_err < flow_err, "refinement improves on the flow: {flow_err} -> {refined_err}");
}

#[test]
fn training_reports_progress_and_cancels() {
    let src = random_points(60, 9);
    let tgt: Vec<Vec3> = src.iter().map(|p| *p + Vec3::X * 0.1).collect();
    let cancel = AtomicBool::new(false);
    let mut seen = Vec::new();
    let settings = FlowSettings { preview_every: 2, ..quick_settings(50, 60) };
    let out = train_flow(
        &src,
        &[],
        &tgt,
        &[],
        &settings,
        &mut |p, preview| {
            seen.push((p.step, preview.is_some()));
            if p.step == 5 {
                cancel.store(true, Ordering::Relaxed);
            }
        },
        &cancel,
    )
    .unwrap();
    assert!(out.cancelled);
    assert_eq!(out.history.len(), 5);
    assert_eq!(seen, vec![(1, false), (2, true), (3, false), (4, true), (5, false)]);
    // The same seed gives the same run.
    let a = train_flow(&src, &[], &tgt, &[], &quick_settings(3, 60), &mut |_, _| {}, &AtomicBool::new(false)).unwrap();
    let b = train_flow(&src, &[], &tgt, &[], &quick_settings(3, 60), &mut |_, _| {}, &AtomicBool::new(false)).unwrap();
    assert_eq!(a.weights, b.weights, "deterministic with a seed");
    let bad = [GuidanceCloud { time: 1.5, points: src.clone(), track: None }];
    assert!(
        train_flow(&src, &[], &tgt, &bad, &quick_settings(3, 60), &mut |_, _| {}, &AtomicBool::new(false)).is_err()
    );
}

#[test]
fn register_command_writes_the_stage_directory() {
    let dir = tempfile::tempdir().unwrap();
    let (a, b) =
        (root().join("tests/data/gt-dev/wuson_anim0_bind.obj"), root().join("tests/data/gt-dev/wuson_anim0_t01.obj"));
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_srif"))
        .arg("register")
        .arg(&a)
        .arg(&b)
        .args(["--steps", "4", "--points", "120", "--hidden", "16", "--no-weld", "--out"])
        .arg(dir.path())
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    for f in [
        "flow.safetensors",
        "flow.json",
        "registered.obj",
        "flow_result.ply",
        "registered.ply",
        "s2t.txt",
        "t2s.txt",
        "report.json",
        "trajectory_s000.ply",
        "trajectory_s100.ply",
    ] {
        assert!(dir.path().join(f).is_file(), "{f}");
    }
    let src = load_mesh(&a, &LoadOptions::default()).unwrap().mesh;
    let reg = load_mesh(&dir.path().join("registered.obj"), &LoadOptions::default()).unwrap().mesh;
    assert_eq!(reg.faces, src.faces, "the source's triangulation");
    assert_eq!(read_map(&dir.path().join("s2t.txt"), src.vertex_count()).unwrap().len(), src.vertex_count());
    assert_eq!(read_map(&dir.path().join("t2s.txt"), src.vertex_count()).unwrap().len(), src.vertex_count());
    // In the target's original frame: the trajectory's start is the source mapped into that
    // frame, so its bounding box is close to the target's (the shapes have similar extents).
    let tgt = load_mesh(&b, &LoadOptions::default()).unwrap().mesh;
    let (rb, tb) = (reg.bbox().unwrap(), tgt.bbox().unwrap());
    assert!(rb.center().distance(tb.center()) < 0.2 * tb.size().length(), "{rb:?} vs {tb:?}");
    let w = FlowWeights::load(&dir.path().join("flow.safetensors")).unwrap();
    assert_eq!(w.hidden(), 16);
}

#[test]
fn refinement_pulls_a_mesh_onto_the_target_and_keeps_it_smooth() {
    let src = normalized(&root().join("assets/teapot_b.obj"));
    let warp = |p: Vec3| {
        let twisted = Quat::from_rotation_y(0.5 * p.y) * p;
        twisted + Vec3::new(0.05, 0.1 * twisted.x * twisted.x, 0.0)
    };
    let tgt: Vec<Vec3> = src.positions.iter().map(|&p| warp(p)).collect();
    let before = mean_error(&src.positions, &tgt);
    let settings = RefineSettings { iterations: 200, ..Default::default() };
    let out = refine(&src.positions, &tgt, &settings, &AtomicBool::new(false)).unwrap();
    let after = mean_error(&out.positions, &tgt);
    // Edge lengths stay close to the source's: the graph deforms smoothly.
    let mut distortion = 0.0f32;
    let mut edges = 0;
    for f in &src.faces {
        for k in 0..3 {
            let (a, b) = (f[k] as usize, f[(k + 1) % 3] as usize);
            let l0 = src.positions[a].distance(src.positions[b]);
            if l0 > 1e-6 {
                distortion += (out.positions[a].distance(out.positions[b]) / l0 - 1.0).abs();
                edges += 1;
            }
        }
    }
    let distortion = distortion / edges as f32;
    eprintln!(
        "refine: Chamfer {:.5} -> {:.5}, vertex error {before:.4} -> {after:.4}, mean edge-length change {:.3}",
        out.chamfer_before, out.chamfer_after, distortion
    );
    assert!(out.chamfer_after < 0.3 * out.chamfer_before, "{} -> {}", out.chamfer_before, out.chamfer_after);
    assert!(after < 0.7 * before, "vertices approach their true positions: {before} -> {after}");
    assert!(distortion < 0.15, "edge lengths change by {distortion} on average");
    assert!(refine(&src.positions[..2], &tgt, &settings, &AtomicBool::new(false)).is_none(), "too few points");
}

#[test]
fn hermite_cached_trajectory_matches_exact_integration() {
    use srif_studio::pipeline::trajectory::TrajectoryCache;
    let net = FlowNet::new(32, 4, 21, &device());
    let mut w = net.snapshot();
    w.end_time = 1.5; // a flow that travels far enough to make interpolation matter
    let pts = normalized(&root().join("assets/teapot_b.obj")).positions;
    let cache = TrajectoryCache::build(&w, &pts, 17, 64);
    let mut rng = SeededRng::new(5);
    let mut worst = 0.0f32;
    let mut travel = 0.0f32;
    for _ in 0..6 {
        let s = rng.next_f32();
        let exact = w.deform(&pts, s, 256);
        let cached = cache.sample(s);
        worst = worst.max(exact.iter().zip(&cached).map(|(a, b)| a.distance(*b)).fold(0.0, f32::max));
        travel = travel.max(exact.iter().zip(&pts).map(|(a, b)| a.distance(*b)).fold(0.0, f32::max));
    }
    eprintln!("Hermite cache: worst error {worst:.2e} for a flow moving points up to {travel:.3}");
    assert!(travel > 0.05, "the flow moves points ({travel})");
    assert!(worst < 1e-3, "cached positions match exact integration: {worst}");
    // The ends are the cached samples themselves.
    assert_eq!(cache.sample(0.0), cache.positions[0]);
    assert_eq!(cache.sample(1.0), *cache.positions.last().unwrap());
}

/// The exp-based tanh of the network (faster than glibc's tanhf) is tanh, stays finite for any
/// input, and so does its gradient.
#[test]
fn tanh_via_exp_is_tanh_with_finite_gradients() {
    use burn::prelude::*;
    use burn::tensor::TensorData;
    use srif_studio::pipeline::flow::net;
    use srif_studio::pipeline::flow::weights;
    let xs: Vec<f32> = (-400..=400).map(|k| k as f32 * 0.05).chain([-1e30, -100.0, 44.5, 100.0, 1e30]).collect();
    for &x in &xs {
        assert!(
            (weights::tanh_via_exp(x) - x.tanh()).abs() < 2e-7,
            "{x}: {} vs {}",
            weights::tanh_via_exp(x),
            x.tanh()
        );
    }
    let device = Device::default().autodiff();
    let t = Tensor::<2>::from_data(TensorData::new(xs.clone(), [1, xs.len()]), &device).require_grad();
    let y = net::tanh_via_exp(t.clone());
    let out: Vec<f32> = y.clone().into_data().try_to_vec::<f32>().unwrap();
    let grads = y.sum().backward();
    let g: Vec<f32> = t.grad(&grads).unwrap().into_data().try_to_vec::<f32>().unwrap();
    for ((&x, &o), &d) in xs.iter().zip(&out).zip(&g) {
        assert!((o - x.tanh()).abs() < 2e-7, "{x}");
        let exact = 1.0 - x.tanh() * x.tanh();
        assert!(d.is_finite() && (d - exact).abs() < 1e-5, "d/dx at {x}: {d} vs {exact}");
    }
}

#[test]
fn the_stiff_start_falls_linearly_to_the_regulariser_weight() {
    let s = FlowSettings {
        steps: 100,
        regulariser_weight: 2.0,
        stiff_start: 10.0,
        stiff_fraction: 0.5,
        ..FlowSettings::default()
    };
    assert!((regulariser_weight(&s, 0) - 20.0).abs() < 1e-5);
    assert!((regulariser_weight(&s, 25) - 11.0).abs() < 1e-5, "{}", regulariser_weight(&s, 25));
    for step in [50, 51, 99] {
        assert!((regulariser_weight(&s, step) - 2.0).abs() < 1e-5);
    }
    let off = FlowSettings { steps: 100, ..FlowSettings::default() };
    assert!((0..100).all(|k| (regulariser_weight(&off, k) - off.regulariser_weight).abs() < 1e-6), "1 is off");
    // Both trainers train with it (a few steps each, finite and recorded).
    let src = random_points(60, 3);
    let tgt: Vec<Vec3> = src.iter().map(|p| *p * 1.1).collect();
    for trainer in [Trainer::Fast, Trainer::Burn] {
        let settings = FlowSettings {
            steps: 6,
            points: 60,
            hidden: 16,
            stiff_start: 50.0,
            trainer,
            preview_every: 0,
            ..FlowSettings::default()
        };
        let out = train_flow(&src, &[], &tgt, &[], &settings, &mut |_, _| {}, &AtomicBool::new(false)).expect("trains");
        assert_eq!(out.history.len(), 6);
        assert!(out.history.iter().all(|h| h.total.is_finite()));
    }
}

#[test]
fn tracks_through_known_in_betweens_give_the_turn_that_clouds_cannot_see() {
    // A sphere turned a quarter about y: every in-between surface is the same sphere, so the
    // clouds (and Chamfer to the target) say nothing about where each vertex goes; the known
    // in-between meshes do, vertex by vertex. Guidance with tracks must beat guidance without.
    let sphere = srif_studio::geometry::primitives::icosphere(2);
    let src = &sphere.positions;
    let turn = |p: Vec3, a: f32| Quat::from_rotation_y(a * std::f32::consts::FRAC_PI_2) * p;
    let truth: Vec<Vec3> = src.iter().map(|&p| turn(p, 1.0)).collect();
    let in_between = |a: f32| -> Vec<Vec3> { src.iter().map(|&p| turn(p, a)).collect() };
    let clouds: Vec<GuidanceCloud> =
        [0.25f32, 0.5, 0.75].iter().map(|&s| GuidanceCloud { time: s, points: in_between(s), track: None }).collect();
    let tracked: Vec<GuidanceCloud> =
        clouds.iter().map(|g| GuidanceCloud { track: Some(in_between(g.time)), ..g.clone() }).collect();
    let settings = FlowSettings { learning_rate: 5e-3, track_weight: 1.0, ..quick_settings(200, 400) };
    let error = |guidance: &[GuidanceCloud]| {
        let out = train_flow(src, &sphere.faces, &truth, guidance, &settings, &mut |_, _| {}, &AtomicBool::new(false))
            .unwrap();
        let last = out.history.last().copied().unwrap();
        (mean_error(&out.weights.deform(src, 1.0, 16), &truth), last.track)
    };
    let (without, track_without) = error(&clouds);
    let (with, track_with) = error(&tracked);
    eprintln!(
        "quarter turn: vertex error {without:.4} from clouds, {with:.4} with tracks (track term {track_with:.5})"
    );
    assert_eq!(track_without, 0.0, "no tracks, no track term");
    assert!(without > 0.5, "the clouds alone leave the sphere about where it was: {without}");
    assert!(with < 0.4 * without, "tracks carry the vertices round: {with} vs {without}");
}

/// `srif register --landmarks`: on a sphere turned a quarter about y the geometry says nothing
/// of the turn; four picked pairs do, and the vertices nobody picked follow (scored on every
/// other vertex, not the constrained ones). Files that do not match are refused by name.
#[test]
fn picked_landmarks_turn_the_registration_and_bad_files_are_refused() {
    use srif_studio::geometry::io::save_mesh;
    let dir = tempfile::tempdir().unwrap();
    let sphere = srif_studio::geometry::primitives::icosphere(2);
    let turn = Quat::from_rotation_y(std::f32::consts::FRAC_PI_2);
    let turned = Mesh { positions: sphere.positions.iter().map(|&p| turn * p).collect(), ..sphere.clone() };
    let (src, tgt) = (dir.path().join("a.obj"), dir.path().join("b.obj"));
    save_mesh(&sphere, &src).unwrap();
    save_mesh(&turned, &tgt).unwrap();
    // Four vertices spread round the equator and the poles; the truth is the same index.
    let picked = [0usize, 40, 90, 140];
    let lines: String = picked.iter().map(|i| format!("{i}\n")).collect();
    let (la, lb) = (dir.path().join("a.vts"), dir.path().join("b.vts"));
    std::fs::write(&la, &lines).unwrap();
    std::fs::write(&lb, &lines).unwrap();
    let register_with = |out: &str, extra: &[&std::path::Path], flags: &[&str]| {
        let mut c = std::process::Command::new(env!("CARGO_BIN_EXE_srif"));
        c.args(["register"]).arg(&src).arg(&tgt).arg("--out").arg(dir.path().join(out));
        c.args(["--steps", "300", "--hidden", "32", "--lr", "5e-3"]).args(flags);
        if !extra.is_empty() {
            c.arg("--landmarks").args(extra);
        }
        c.output().unwrap()
    };
    let register = |out: &str, extra: &[&std::path::Path]| register_with(out, extra, &[]);
    let error_off_landmarks = |out: &str| {
        let m = load_mesh(&dir.path().join(out).join("registered.obj"), &LoadOptions::default()).unwrap().mesh;
        let others: Vec<usize> = (0..m.positions.len()).filter(|i| !picked.contains(i)).collect();
        others.iter().map(|&i| m.positions[i].distance(turned.positions[i])).sum::<f32>() / others.len() as f32
    };
    let plain = register("plain", &[]);
    assert!(plain.status.success(), "{}", String::from_utf8_lossy(&plain.stderr));
    let with = register("picked", &[&la, &lb]);
    assert!(with.status.success(), "{}", String::from_utf8_lossy(&with.stderr));
    let (e_plain, e_picked) = (error_off_landmarks("plain"), error_off_landmarks("picked"));
    eprintln!("quarter turn, error on the vertices not picked: {e_plain:.4} without, {e_picked:.4} with 4 landmarks");
    assert!(e_picked < 0.5 * e_plain, "landmarks carry the rest along: {e_picked} vs {e_plain}");
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("picked/report.json")).unwrap()).unwrap();
    assert_eq!(report["landmarks"], 4);
    assert_eq!(report["user_landmarks_in_flow"], false);
    // By default the picked pairs act in the refinement alone: the flow is the plain run's, to
    // the bit (same seed, same clouds). With --user-landmarks-in-flow they hold its end too,
    // and the flow alone already turns.
    let flow_of = |out: &str| {
        load_mesh(&dir.path().join(out).join("flow_result.ply"), &LoadOptions::default()).unwrap().mesh.positions
    };
    assert_eq!(flow_of("picked"), flow_of("plain"), "the flow is not held to the user's landmarks by default");
    let in_flow = register_with("in_flow", &[&la, &lb], &["--user-landmarks-in-flow"]);
    assert!(in_flow.status.success(), "{}", String::from_utf8_lossy(&in_flow.stderr));
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("in_flow/report.json")).unwrap()).unwrap();
    assert_eq!(report["user_landmarks_in_flow"], true);
    let flow_error = |out: &str| {
        let p = flow_of(out);
        p.iter().zip(&turned.positions).map(|(a, b)| a.distance(*b)).sum::<f32>() / p.len() as f32
    };
    let (f_plain, f_in) = (flow_error("plain"), flow_error("in_flow"));
    assert!(f_in < 0.5 * f_plain, "held in the flow, the flow alone turns: {f_in} vs {f_plain}");
    assert!(error_off_landmarks("in_flow") < 0.5 * e_plain);

    let short = dir.path().join("short.vts");
    std::fs::write(&short, "0\n40\n").unwrap();
    let o = register("bad", &[&la, &short]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("short.vts") && err.contains("landmarks"), "{err}");
    let far = dir.path().join("far.vts");
    std::fs::write(&far, "0\n40\n90\n100000\n").unwrap();
    let o = register("bad", &[&la, &far]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("far.vts") && err.contains("out of range"), "{err}");
}

/// The splat warp's own correspondence as soft landmarks: the last track (highest frame number,
/// not the directory's order), at spread source vertices, snapped to the target's vertices.
#[test]
fn warp_landmarks_come_from_the_last_track_snapped_to_the_target() {
    use srif_studio::pipeline::register::warp_landmark_ends;
    let dir = tempfile::tempdir().unwrap();
    let sphere = srif_studio::geometry::primitives::icosphere(2);
    let src = sphere.positions.clone();
    let shifted =
        |d: f32| Mesh { positions: src.iter().map(|&p| p + Vec3::new(d, 0.0, 0.0)).collect(), ..sphere.clone() };
    // frame10 is the last (a name sort would put it before frame9); the target is the sphere
    // moved by 1, the last track nearly there.
    for (name, d) in [("frame00.ply", 0.0), ("frame9.ply", 0.5), ("frame10.ply", 0.98)] {
        save_ply(&shifted(d), &dir.path().join(name), PlyEncoding::BinaryLittleEndian).unwrap();
    }
    let target = shifted(1.0).positions;
    let pairs = warp_landmark_ends(dir.path(), &src, &target, 30).unwrap();
    assert_eq!(pairs.len(), 30);
    for &(i, q) in &pairs {
        assert!(target.contains(&q), "snapped to a target vertex");
        assert!(q.distance(target[i]) < 1e-6, "vertex {i}: its own moved copy, {q} vs {}", target[i]);
    }
    let mut seen: Vec<usize> = pairs.iter().map(|p| p.0).collect();
    seen.sort();
    seen.dedup();
    assert_eq!(seen.len(), 30, "spread over distinct vertices");
    // A track of the wrong size is refused by name; no tracks folder gives no pairs.
    save_ply(
        &Mesh { positions: src[..10].to_vec(), ..Default::default() },
        &dir.path().join("frame11.ply"),
        PlyEncoding::BinaryLittleEndian,
    )
    .unwrap();
    let err = warp_landmark_ends(dir.path(), &src, &target, 30).unwrap_err().to_string();
    assert!(err.contains("frame11.ply"), "{err}");
    assert!(warp_landmark_ends(&dir.path().join("none"), &src, &target, 30).unwrap().is_empty());
    // The gate reads the splat report beside the tracks folder: the last frame's worst view.
    use srif_studio::pipeline::register::last_frame_iou;
    let splats = tempfile::tempdir().unwrap();
    let tracks = splats.path().join("tracks");
    std::fs::create_dir_all(&tracks).unwrap();
    assert_eq!(last_frame_iou(&tracks), None, "no report: no gate");
    std::fs::write(splats.path().join("report.json"), r#"{"mask_iou_min_per_frame": [0.95, 0.8, 0.79]}"#).unwrap();
    assert_eq!(last_frame_iou(&tracks), None, "not a splat report: no gate");
    let report = r#"{"format": "srif-splats/1", "settings": {}, "views": [0, 5], "times": [0, 0.5, 1],
        "mask_iou_min_per_frame": [0.95, 0.8, 0.79]}"#;
    std::fs::write(splats.path().join("report.json"), report).unwrap();
    assert_eq!(last_frame_iou(&tracks), Some(0.79));
}

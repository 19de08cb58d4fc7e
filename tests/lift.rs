//! Correspondence lifted from the views' 2-D flows (issue #26), on a pair whose answer is known:
//! two poses of one animated character (the Wuson, same vertex order), whose arms, legs and
//! head move so that the nearest target point is often the wrong one.

mod common;

use glam::Vec3;
use srif_studio::geometry::spatial::PointIndex;
use srif_studio::pipeline::flow::FlowSettings;
use srif_studio::pipeline::inputs::load_shape;
use srif_studio::pipeline::morph::flow2d::FlowParams;
use srif_studio::pipeline::morph::lift::{
    LiftSettings, keep_cycle_consistent, lift_matches, lifted_landmarks, view_flows,
};
use srif_studio::pipeline::register::{RegisterOptions, register};
use srif_studio::pipeline::views::{ViewsSettings, render_and_write_views, render_views};
use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;

/// The bind pose and the pose three frames on (files in the repository).
fn pair_files() -> (PathBuf, PathBuf) {
    let d = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/gt-dev");
    (d.join("wuson_anim0_bind.obj"), d.join("wuson_anim0_t03.obj"))
}

fn mean_distance(a: &[Vec3], b: &[Vec3]) -> f32 {
    a.iter().zip(b).map(|(p, q)| p.distance(*q)).sum::<f32>() / a.len() as f32
}

#[test]
fn the_views_flows_lift_to_the_true_match_where_nearest_points_do_not() {
    let Some(ctx) = common::gpu() else { return };
    let (a, b) = pair_files();
    let (src, tgt) = (load_shape(&a, false).expect("source"), load_shape(&b, false).expect("target"));
    let (src, tgt) = (&src.normalized.mesh, &tgt.normalized.mesh);
    let settings = ViewsSettings { views: 16, size: 128, ..Default::default() };
    let views = render_views(&ctx, src, tgt, &settings, &mut |_, _| {}, &AtomicBool::new(false)).expect("render");
    let flows = view_flows(&views, &FlowParams::default(), &AtomicBool::new(false)).expect("not cancelled");
    let matches = lift_matches(&views, &flows, &src.positions, &LiftSettings::default());

    let matched: Vec<usize> = (0..matches.len()).filter(|&i| matches[i].is_some()).collect();
    assert!(
        matched.len() * 4 > src.positions.len(),
        "only {} of {} vertices matched",
        matched.len(),
        src.positions.len()
    );
    let lifted: Vec<Vec3> = matched.iter().filter_map(|&i| matches[i].map(|m| m.target)).collect();
    let truth: Vec<Vec3> = matched.iter().map(|&i| tgt.positions[i]).collect();
    let index = PointIndex::new(&tgt.positions).expect("target");
    let nearest: Vec<Vec3> = matched.iter().map(|&i| tgt.positions[index.nearest(src.positions[i]).0]).collect();
    let (lift_error, nearest_error) = (mean_distance(&lifted, &truth), mean_distance(&nearest, &truth));
    eprintln!("{} matched; lifted {lift_error:.4} from the truth, nearest points {nearest_error:.4}", matched.len());
    assert!(lift_error < 0.1, "lifted matches {lift_error} from the true vertices");
    assert!(lift_error < 0.5 * nearest_error, "lifted {lift_error} against nearest points {nearest_error}");
    for m in matches.iter().flatten() {
        assert!(m.views_agreeing >= 3 && m.views_agreeing <= m.views_seeing && m.spread <= 0.15);
    }

    // The cycle check keeps a subset, at least as near the truth, and drops a match planted on
    // the far side of the target (nothing there points back at its vertex).
    let mut checked = matches.clone();
    let planted = matched[matched.len() / 2];
    let far = (0..tgt.positions.len())
        .max_by(|&x, &y| {
            let d = |j: usize| tgt.positions[j].distance(tgt.positions[planted]);
            d(x).total_cmp(&d(y))
        })
        .expect("a target");
    if let Some(m) = checked[planted].as_mut() {
        m.target = tgt.positions[far];
    }
    let cycle = LiftSettings { cycle: 0.05, ..Default::default() };
    keep_cycle_consistent(&mut checked, &views, &flows, &src.positions, &tgt.positions, &cycle);
    assert!(checked[planted].is_none(), "the planted match survived the cycle check");
    let kept: Vec<usize> = (0..checked.len()).filter(|&i| checked[i].is_some()).collect();
    assert!(kept.iter().all(|&i| matches[i].is_some()) && !kept.is_empty() && kept.len() < matched.len());
    let kept_error = mean_distance(
        &kept.iter().filter_map(|&i| checked[i].map(|m| m.target)).collect::<Vec<_>>(),
        &kept.iter().map(|&i| tgt.positions[i]).collect::<Vec<_>>(),
    );
    eprintln!("cycle check kept {} of {}: {kept_error:.4} from the truth", kept.len(), matched.len());
    assert!(kept_error <= lift_error * 1.05, "kept {kept_error} against all {lift_error}");

    // Landmarks are spread over the matched vertices and snapped to target vertices.
    let landmarks = lifted_landmarks(&matches, &src.positions, &tgt.positions, 40);
    assert_eq!(landmarks.len(), 40);
    for (i, p) in &landmarks {
        assert!(matches[*i].is_some() && tgt.positions.contains(p));
    }
}

#[test]
fn lifted_landmarks_carry_the_flow_to_the_true_answer() {
    let Some(ctx) = common::gpu() else { return };
    let dir = tempfile::tempdir().expect("tempdir");
    let (a, b) = pair_files();
    let views_dir = dir.path().join("views");
    let settings = ViewsSettings { views: 16, size: 128, ..Default::default() };
    render_and_write_views(
        &ctx,
        &a,
        &b,
        &views_dir,
        &settings,
        Default::default(),
        false,
        &mut |_, _| {},
        &AtomicBool::new(false),
    )
    .expect("views");
    let (src, tgt) = (load_shape(&a, false).expect("source"), load_shape(&b, false).expect("target"));
    let steps = 400;
    let flow = FlowSettings {
        steps,
        points: 300,
        hidden: 48,
        decay_every: steps * 3 / 4,
        preview_every: 0,
        learning_rate: 5e-3,
        ..Default::default()
    };
    let run = |lift_landmarks: usize, out: &str| {
        let options = RegisterOptions {
            flow,
            views: Some(views_dir.clone()),
            lift_landmarks,
            // The flow's own answer: the refinement's pull to the nearest surface would blur
            // what the landmarks did.
            refine: None,
            ..Default::default()
        };
        let r = register(&src, &tgt, &options, &dir.path().join(out), &mut |_, _| {}, &AtomicBool::new(false))
            .expect("register");
        mean_distance(&r.deformed, &tgt.normalized.mesh.positions)
    };
    let (without, with) = (run(0, "without"), run(200, "with"));
    eprintln!("mean vertex error: without lifted landmarks {without:.4}, with {with:.4}");
    assert!(with < 0.95 * without, "with lifted landmarks {with}, without {without}");
    // The matches' own map is written beside the registration's, in the file's vertex order.
    let map = std::fs::read_to_string(dir.path().join("with/s2t_lift.txt")).expect("s2t_lift.txt");
    assert_eq!(map.lines().count(), src.loaded.mesh.positions.len());
    assert!(!dir.path().join("without/s2t_lift.txt").exists());
}

#[test]
fn srif_eval_scores_the_lifted_matches_beside_the_flow() {
    if !common::have_gpu() {
        return;
    }
    let dir = tempfile::tempdir().expect("tempdir");
    let (a, b) = pair_files();
    let list = dir.path().join("pairs.txt");
    std::fs::write(&list, format!("{} {}\n", a.display(), b.display())).expect("pair list");
    let out = dir.path().join("eval");
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_srif"))
        .args(["eval", list.to_str().expect("path"), "--out", out.to_str().expect("path"), "--samples", "40"])
        .args(["--steps", "15", "--points", "150", "--hidden", "16", "--lift-landmarks", "50"])
        .env("XDG_RUNTIME_DIR", std::env::var("XDG_RUNTIME_DIR").unwrap_or_else(|_| "/tmp".into()))
        .output()
        .expect("srif eval");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let run = out.join("runs/wuson_anim0_bind__wuson_anim0_t03");
    assert!(run.join("views/cameras.json").is_file() && run.join("s2t_lift.txt").is_file());
    let csv = std::fs::read_to_string(out.join("results.csv")).expect("results.csv");
    let error = |method: &str| -> f64 {
        let row =
            csv.lines().find(|l| l.starts_with(&format!("{method},"))).unwrap_or_else(|| panic!("{method}: {csv}"));
        row.split(',').nth(4).and_then(|e| e.parse().ok()).expect("mean error")
    };
    // The matches alone are a map of their own: on this pose pair well under the 15-step flow's.
    let (lifted, flow) = (error("srif (lifted matches alone)"), error("srif (before refinement)"));
    assert!(lifted.is_finite() && lifted < flow, "lifted matches {lifted}, the 15-step flow {flow}");
    // Lifted landmarks belong to the flow pipeline; the full one takes them through --run-flags.
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_srif"))
        .args(["eval", list.to_str().expect("path"), "--out", out.to_str().expect("path")])
        .args(["--pipeline", "full", "--lift-landmarks", "50"])
        .output()
        .expect("srif eval");
    assert!(!o.status.success() && String::from_utf8_lossy(&o.stderr).contains("--run-flags"));
}

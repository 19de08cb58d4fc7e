//! The real app in egui_kittest, rendered with wgpu (lavapipe in CI).

mod common;

use egui_kittest::kittest::Queryable;
use srif_studio::app::screenshot::app_harness;
use srif_studio::app::stage::Stage;
use srif_studio::app::stages::flow::FlowStage;
use srif_studio::app::stages::morph::MorphStage;
use srif_studio::app::stages::splats::SplatsStage;
use srif_studio::app::stages::views::ViewsStage;
use srif_studio::app::{AppOptions, Role};
use std::path::Path;

fn demo_options() -> AppOptions {
    AppOptions { blocking_load: true, ..Default::default() }
}

#[test]
fn app_opens_on_demo_pair_and_shows_panels() {
    if !common::have_gpu() {
        return;
    }
    let harness = app_harness(demo_options(), 1280.0, 800.0);
    for label in ["Inputs", "Alignment", "Source", "Target", "Side by side", "Overlay", "Wireframe"] {
        assert!(harness.query_by_label(label).is_some(), "no widget labelled {label}");
    }
    let app = harness.state();
    assert_eq!(app.source.as_ref().map(|s| s.loaded.mesh.vertex_count()), Some(2903), "welded cow");
    assert_eq!(app.target.as_ref().map(|s| s.loaded.mesh.vertex_count()), Some(6200), "bull");
    // The status bar names the adapter.
    assert!(harness.query_by_label_contains("GPU: ").is_some());
}

#[test]
fn alignment_slider_and_snap_change_the_target_transform() {
    if !common::have_gpu() {
        return;
    }
    let mut harness = app_harness(demo_options(), 1280.0, 800.0);
    let before = harness.state().target_transform();
    harness.get_by_role_and_label(egui::accesskit::Role::Slider, "Rotate X").set_value_accesskit(45.0);
    harness.run_steps(3);
    let app = harness.state();
    assert!((app.state.alignment.euler_deg[0] - 45.0).abs() < 1e-3, "{:?}", app.state.alignment.euler_deg);
    let after = app.target_transform();
    assert!(!after.abs_diff_eq(before, 1e-4), "transform changed");
    let expected = glam::Mat4::from_rotation_x(45f32.to_radians());
    assert!(after.abs_diff_eq(expected, 1e-5), "{after} vs {expected}");

    // The alignment panel may sit below the fold of the scrolling side panel.
    harness.get_by_label("Reset").scroll_to_me();
    harness.run_steps(2);
    harness.get_by_label("Reset").click_accesskit();
    harness.run_steps(2);
    assert!(harness.state().state.alignment.is_identity());
    harness.get_by_label("Y+").scroll_to_me();
    harness.run_steps(2);
    harness.get_by_label("Y+").click_accesskit();
    harness.run_steps(2);
    let t = harness.state().target_transform();
    assert!(t.transform_point3(glam::Vec3::X).abs_diff_eq(-glam::Vec3::Z, 1e-5), "+90 about Y maps x to -z");
}

#[test]
fn a_bad_file_keeps_the_loaded_shape_and_reports_the_error() {
    if !common::have_gpu() {
        return;
    }
    let mut harness = app_harness(demo_options(), 1280.0, 800.0);
    let bad = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/nan.obj");
    harness.state_mut().start_load(Role::Target, bad);
    for _ in 0..200 {
        harness.step();
        if !harness.state().is_busy() {
            break;
        }
        std::thread::sleep(std::time::Duration::from_millis(10));
    }
    harness.run_steps(2);
    let app = harness.state();
    assert_eq!(app.target.as_ref().map(|s| s.loaded.path.file_name().unwrap().to_str().unwrap()), Some("bull.obj"));
    let errors: Vec<&String> = app.messages.iter().filter(|(e, _)| *e).map(|(_, m)| m).collect();
    assert_eq!(errors.len(), 1, "{errors:?}");
    assert!(errors[0].contains("nan.obj") && errors[0].contains("non-finite"), "{}", errors[0]);
    assert!(harness.query_by_label_contains("non-finite").is_some(), "the error is on screen");
}

#[test]
fn main_window_snapshot() {
    if !common::have_gpu() {
        return;
    }
    // No background rendering: a stage's state must not depend on how fast this machine is.
    let options = AppOptions { views_auto: Some(false), ..demo_options() };
    let mut harness = app_harness(options, 1280.0, 800.0);
    harness.run_steps(2);
    // The status bar holds timings and absolute paths, which differ between runs and clones.
    let status = harness.query_by_label_contains("GPU: ").map(|n| n.rect());
    if let Some(r) = status {
        harness.mask(egui::Rect::from_min_max(egui::pos2(0.0, r.min.y - 4.0), egui::pos2(1280.0, 800.0)));
    }
    // llvmpipe shades a little differently on AVX2-only CPUs (AMD EPYC: 480 pixels past the default
    // 0.6 colour distance, 11 past 1.0, none past 2.0 against the AVX-512 machine that blessed the
    // picture), so pixels may differ by up to 1.0 and 64 may differ more; a changed word or panel
    // moves hundreds of pixels by far more than that.
    harness.snapshot_options("main_window", &egui_kittest::SnapshotOptions::new().threshold(1.0).max_failed_pixels(64));
}

#[test]
fn views_tab_renders_in_background_and_a_thumbnail_moves_the_camera() {
    if !common::have_gpu() {
        return;
    }
    use srif_studio::app::CentralTab;
    use srif_studio::app::screenshot::settle;
    use srif_studio::pipeline::views::{ViewsSettings, fibonacci_eye};
    let options = AppOptions {
        tab: Some(CentralTab::Views),
        views: Some(ViewsSettings { views: 4, size: 64, ..Default::default() }),
        ..demo_options()
    };
    let mut harness = app_harness(options, 1280.0, 800.0);
    settle(&mut harness, std::time::Duration::from_secs(60));
    let cams: Vec<usize> = harness.state().slot::<ViewsStage>().unwrap().cameras().iter().map(|c| c.index).collect();
    assert_eq!(cams.len(), 4, "four views rendered in the background");
    let key = ViewsStage::current_key(harness.state());
    assert!(!harness.state().slot::<ViewsStage>().unwrap().is_stale(key));

    let second = cams[1];
    harness.get_by_label(&format!("camera {second:02} target")).click_accesskit();
    harness.run_steps(3);
    let eye = harness.state().state.camera.eye();
    assert!(eye.distance(fibonacci_eye(second)) < 1e-3, "3D camera moved to view {second}: {eye}");
    assert!(harness.query_by_label(&format!("Camera {second:02}")).is_some(), "the enlarged pair opens");

    // A new alignment makes the views stale, and they are rendered again.
    harness.get_by_role_and_label(egui::accesskit::Role::Slider, "Rotate Y").set_value_accesskit(30.0);
    harness.run_steps(2);
    assert!(harness.state().slot::<ViewsStage>().unwrap().is_stale(ViewsStage::current_key(harness.state())));
    settle(&mut harness, std::time::Duration::from_secs(60));
    let app = harness.state();
    assert!(!app.slot::<ViewsStage>().unwrap().is_stale(ViewsStage::current_key(app)));
    assert_eq!(app.slot::<ViewsStage>().unwrap().result_key.unwrap().alignment.euler_deg[1], 30.0);
}

#[test]
fn pipeline_trains_a_flow_with_live_progress_and_the_timeline_moves_the_source() {
    if !common::have_gpu() {
        return;
    }
    use srif_studio::app::screenshot::settle;
    use srif_studio::pipeline::flow::FlowSettings;
    let tiny =
        // Long enough (about a second here) that a frame falls inside the run on a loaded machine.
        FlowSettings { steps: 200, points: 80, hidden: 8, preview_every: 5, decay_every: 0, ..Default::default() };
    let options = AppOptions { flow: Some(tiny), ..demo_options() };
    let mut harness = app_harness(options, 1400.0, 860.0);
    harness.get_by_label("Run flow").click_accesskit();
    // Live progress while it trains.
    let mut saw_progress = false;
    for _ in 0..2000 {
        harness.step();
        if harness.state().slot::<FlowStage>().unwrap().running.is_some()
            && harness.state().slot::<FlowStage>().unwrap().progress.is_some()
        {
            saw_progress = harness.query_by_label_contains("step ").is_some();
            if saw_progress {
                break;
            }
        }
        std::thread::sleep(std::time::Duration::from_millis(5));
    }
    assert!(saw_progress, "the pipeline panel shows progress while the flow trains");
    settle(&mut harness, std::time::Duration::from_secs(120));
    assert!(
        harness.state().slot::<FlowStage>().unwrap().finished
            && harness.state().slot::<FlowStage>().unwrap().cache.is_some(),
        "the flow finished"
    );

    // Scrubbing the timeline changes the displayed geometry.
    let (at0, at1) = shown_at_both_ends(&mut harness);
    let moved = at0.iter().zip(&at1).map(|(a, b)| a.distance(*b)).fold(0.0f32, f32::max);
    assert!(moved > 1e-3, "t = 1 shows another shape than t = 0 ({moved})");
    // What File -> Export deformed source writes: the source's faces at the shown positions.
    // The demo cow's OBJ repeats a vertex, which the app welds on load; the export is still in
    // the file's own vertex order (vertex i of the export is the file's vertex i).
    let exported = harness.state().deformed_source_mesh().expect("a deformed source to export");
    let loaded = &harness.state().source.as_ref().unwrap().loaded;
    let order = loaded.file_order.as_ref().expect("the demo cow has a repeated vertex");
    assert_eq!(order.file_vertices(), loaded.mesh.vertex_count() + 1);
    assert_eq!((exported.vertex_count(), &exported.faces), (order.file_vertices(), &order.file.faces));
    for (i, &w) in order.welded_of.iter().enumerate() {
        assert_eq!(
            exported.positions[i], exported.positions[order.first_file_vertex[w as usize] as usize],
            "file vertex {i} and its twin"
        );
    }
    // Play advances t.
    harness.get_by_role_and_label(egui::accesskit::Role::Slider, "t").set_value_accesskit(0.0);
    harness.run_steps(1);
    harness.get_by_label("Play").click_accesskit();
    harness.run_steps(10);
    assert!(harness.state().state.timeline.t > 0.0, "playing moves t");

    // Trained on the GPU (the panel's *Train on* choice; the app's lavapipe device here): the
    // CPU's flow within float rounding (20 steps each: lavapipe is slow).
    harness.state_mut().state.flow.steps = 20;
    harness.get_by_label("Run flow").click_accesskit();
    harness.run_steps(2);
    settle(&mut harness, std::time::Duration::from_secs(120));
    let cpu_weights = harness.state().slot::<FlowStage>().unwrap().weights.clone().expect("the CPU's weights");
    let source = harness.state().source.as_ref().unwrap().normalized.mesh.positions.clone();
    harness.get_by_label("GPU").click_accesskit();
    harness.run_steps(2);
    assert_eq!(harness.state().state.flow_device, srif_studio::pipeline::device::DeviceChoice::Gpu);
    harness.get_by_label("Run flow").click_accesskit();
    harness.run_steps(2);
    settle(&mut harness, std::time::Duration::from_secs(300));
    let gpu_weights = harness.state().slot::<FlowStage>().unwrap().weights.clone().expect("the device's weights");
    assert!(
        !std::sync::Arc::ptr_eq(&cpu_weights, &gpu_weights),
        "the flow trained again: {:?}",
        harness.state().messages
    );
    let end = |w: &srif_studio::pipeline::flow::weights::FlowWeights| w.trajectory(&source, &[1.0], 16).pop().unwrap();
    let (a, b) = (end(&cpu_weights), end(&gpu_weights));
    let worst = a.iter().zip(&b).map(|(p, q)| p.distance(*q)).fold(0.0f32, f32::max);
    assert!(worst < 1e-3, "the device's flow ends up to {worst} from the CPU's");
    // The log says where each ran: the CPU, then an adapter (the app's, or one of the flow's
    // own where the app's was made without room for compute).
    let trained: Vec<&String> =
        harness.state().messages.iter().filter(|(_, m)| m.starts_with("flow trained on ")).map(|(_, m)| m).collect();
    let [.., on_cpu, on_device] = trained.as_slice() else { panic!("two trainings logged: {trained:?}") };
    assert!(on_cpu.ends_with(" on cpu") && !on_device.ends_with(" on cpu"), "{trained:?}");
    harness.get_by_label("CPU").click_accesskit();
    harness.run_steps(2);

    // A long run is cancelled from the panel.
    harness.state_mut().state.flow.steps = 100_000;
    harness.get_by_label("Run flow").click_accesskit();
    for _ in 0..2000 {
        harness.step();
        if harness.state().slot::<FlowStage>().unwrap().progress.is_some_and(|p| p.steps == 100_000) {
            break;
        }
        std::thread::sleep(std::time::Duration::from_millis(5));
    }
    harness.get_by_label("Cancel flow").click_accesskit();
    settle(&mut harness, std::time::Duration::from_secs(60));
    let app = harness.state();
    assert!(
        app.slot::<FlowStage>().unwrap().running.is_none() && !app.slot::<FlowStage>().unwrap().finished,
        "cancel stops the run"
    );
    assert!(app.slot::<FlowStage>().unwrap().progress.is_some_and(|p| p.step < 100_000));
}

/// Lifted landmarks in the app, as `srif run --lift-landmarks` takes them: the flow waits for
/// the views, trains with the matches lifted from their flows and keeps them for the
/// refinement; the count and the views' result are part of the flow's key.
#[test]
fn the_flow_trains_with_landmarks_lifted_from_the_views() {
    if !common::have_gpu() {
        return;
    }
    use srif_studio::pipeline::flow::FlowSettings;
    let tiny =
        FlowSettings { steps: 20, points: 80, hidden: 8, preview_every: 0, decay_every: 0, ..Default::default() };
    let options = AppOptions { flow: Some(tiny), ..demo_options() };
    let mut harness = app_harness(options, 1400.0, 860.0);
    harness.state_mut().state.views.size = 96;
    harness.state_mut().state.refine_after_flow = false;
    harness.run_steps(2);
    // The views at the size just set (a render at the start size may come first).
    wait_until(&mut harness, "the views", |app| {
        app.slot::<ViewsStage>()
            .is_some_and(|v| v.running.is_none() && v.result.as_ref().is_some_and(|r| r.settings.size == 96))
    });
    let without = FlowStage::current_key(harness.state()).expect("a flow key");
    assert_eq!(without.lift, None, "off by default");
    harness.get_by_role_and_label(egui::accesskit::Role::SpinButton, "lifted landmarks").set_value_accesskit(40.0);
    harness.run_steps(2);
    assert_eq!(harness.state().state.lift_landmarks, 40);
    let with = FlowStage::current_key(harness.state()).expect("a flow key");
    assert!(with.lift.is_some_and(|(n, _)| n == 40) && with != without, "the count and the views are in the key");
    harness.get_by_label("Run flow").click_accesskit();
    wait_until(&mut harness, "the flow", |app| {
        app.slot::<FlowStage>().is_some_and(|f| (f.finished && f.running.is_none()) || f.error.is_some())
    });
    let flow = harness.state().slot::<FlowStage>().expect("flow");
    assert!(flow.finished && flow.result_key == Some(with), "the flow trained with its key: {:?}", flow.error);
    // No splats here, so the morph's landmarks are the lifted ones alone.
    let taken = flow.morph_landmarks.clone().expect("the flow's landmarks from the morph");
    assert_eq!(taken.len(), 40, "40 lifted landmarks");
    assert!(harness.query_by_label_contains("trained with 40 landmarks from the morph (40 lifted)").is_some());
    let source_vertices = harness.state().source.as_ref().expect("source").normalized.mesh.vertex_count();
    assert!(taken.iter().all(|(i, p)| *i < source_vertices && p.is_finite()));
}

/// The source as shown with the t slider moved to 0, then to 1.
fn shown_at_both_ends(
    harness: &mut egui_kittest::Harness<'static, srif_studio::app::StudioApp>,
) -> (Vec<glam::Vec3>, Vec<glam::Vec3>) {
    let mut at = |t: f64| {
        harness.get_by_role_and_label(egui::accesskit::Role::Slider, "t").set_value_accesskit(t);
        harness.run_steps(2);
        harness.state().shown_source.clone().expect("a posed source")
    };
    (at(0.0), at(1.0))
}

fn wait_until(
    harness: &mut egui_kittest::Harness<'static, srif_studio::app::StudioApp>,
    what: &str,
    done: impl Fn(&srif_studio::app::StudioApp) -> bool,
) {
    let start = std::time::Instant::now();
    while !done(harness.state()) {
        assert!(start.elapsed() < std::time::Duration::from_secs(180), "timed out waiting for {what}");
        harness.step();
        std::thread::sleep(std::time::Duration::from_millis(10));
    }
    harness.run_steps(2);
}

/// Save a session with a trained flow, open it in a fresh app (no retraining), scrub it, take
/// it away with `srif export`'s reader; then break it in the ways users do.
#[test]
fn sessions_round_trip_and_broken_sessions_open_with_clear_messages() {
    if !common::have_gpu() {
        return;
    }
    use srif_studio::pipeline::flow::FlowSettings;
    let dir = tempfile::tempdir().unwrap();
    // Inputs in a folder of our own, so one can be edited later.
    let (src, tgt) = common::teapot_pair(dir.path());
    let tiny =
        FlowSettings { steps: 25, points: 80, hidden: 8, preview_every: 0, decay_every: 12, ..Default::default() };
    let alignment = srif_studio::geometry::transform::Alignment { euler_deg: [10.0, 0.0, 0.0], ..Default::default() };
    let options = AppOptions {
        source: Some(src.clone()),
        target: Some(tgt.clone()),
        flow: Some(tiny),
        alignment: Some(alignment),
        views: Some(srif_studio::pipeline::views::ViewsSettings { views: 4, size: 64, ..Default::default() }),
        views_auto: Some(false),
        run_flow: true,
        ..demo_options()
    };
    let mut harness = app_harness(options, 1400.0, 860.0);
    harness.state_mut().update_views(true);
    wait_until(&mut harness, "the flow, its refinement and the views", |a| {
        a.slot::<FlowStage>().unwrap().finished
            && a.slot::<FlowStage>().unwrap().is_refined()
            && a.slot::<ViewsStage>().unwrap().result.is_some()
    });
    harness.state_mut().state.timeline.t = 0.3;
    let session = dir.path().join("session");
    harness.state_mut().save_session(session.clone(), false);
    wait_until(&mut harness, "the save", |a| !a.is_busy());
    assert!(
        harness.state().messages.iter().any(|(e, m)| !e && m.contains("session saved")),
        "{:?}",
        harness.state().messages
    );
    for f in [
        "session.json",
        "flow.safetensors",
        "flow.json",
        "report.json",
        "registered.ply",
        "flow_result.ply",
        "views/cameras.json",
        "views/src_view00.png",
    ] {
        assert!(session.join(f).is_file(), "{f}");
    }
    let trained = harness.state().slot::<FlowStage>().unwrap().weights.clone().unwrap();
    drop(harness);

    // Open: everything back, nothing retrained, and the slider moves the restored flow.
    let reopen = || AppOptions { session: Some(session.clone()), views_auto: Some(false), ..demo_options() };
    let mut harness = app_harness(reopen(), 1400.0, 860.0);
    wait_until(&mut harness, "the restored flow", |a| a.slot::<FlowStage>().unwrap().cache.is_some());
    {
        let app = harness.state();
        assert_eq!(app.state.alignment, alignment);
        assert_eq!(app.state.flow, tiny);
        assert!((app.state.timeline.t - 0.3).abs() < 1e-6);
        assert_eq!(app.state.source_path.as_deref(), Some(std::path::absolute(&src).unwrap().as_path()));
        assert_eq!(
            **app.slot::<FlowStage>().unwrap().weights.as_ref().unwrap(),
            *trained,
            "the same network, not a retrained one"
        );
        assert!(app.slot::<FlowStage>().unwrap().progress.is_none(), "no training ran");
        assert!(
            !app.slot::<FlowStage>().unwrap().is_stale(FlowStage::current_key(app)),
            "inputs unchanged: the flow is current"
        );
        assert!(app.slot::<FlowStage>().unwrap().is_refined(), "the refinement came back too");
        // The views come back from their files: automatic rendering is off and none ran.
        let views = app.slot::<ViewsStage>().unwrap().result.as_ref().expect("the views restored");
        assert_eq!(views.cameras.len(), 4);
        assert!(!app.slot::<ViewsStage>().unwrap().is_stale(ViewsStage::current_key(app)));
        assert!(app.messages.iter().any(|(_, m)| m.contains("views restored")), "{:?}", app.messages);
    }
    let (at0, at1) = shown_at_both_ends(&mut harness);
    assert!(
        at0.iter().zip(&at1).any(|(a, b)| a.distance(*b) > 1e-3),
        "moving the slider changes the displayed geometry"
    );
    drop(harness);
    // A session folder is a run directory for `srif export`.
    let run = srif_studio::pipeline::export::RunDir::open(&session).unwrap();
    // In the teapot file's own vertex order (792 vertices in the file, 529 once welded).
    assert_eq!(run.mesh_at(1.0).vertex_count(), 792);
    assert!(run.refinement_offset.is_some(), "srif export blends the session's refinement in");

    // An input that changed since saving: the flow comes back marked stale.
    let mut text = std::fs::read_to_string(&src).unwrap();
    text.push_str("\n# edited\n");
    std::fs::write(&src, text).unwrap();
    let mut harness = app_harness(reopen(), 1400.0, 860.0);
    wait_until(&mut harness, "the restored flow", |a| a.slot::<FlowStage>().unwrap().cache.is_some());
    let app = harness.state();
    assert!(app.slot::<FlowStage>().unwrap().is_stale(FlowStage::current_key(app)), "stale after the source changed");
    assert!(
        app.messages.iter().any(|(e, m)| *e && m.contains("changed since the session was saved")),
        "{:?}",
        app.messages
    );
    drop(harness);

    // A missing stage file: the rest loads, the flow is "not run", and the message says why.
    std::fs::remove_file(session.join("flow.safetensors")).unwrap();
    let json = std::fs::read_to_string(session.join("session.json")).unwrap();
    let mut v: serde_json::Value = serde_json::from_str(&json).unwrap();
    v["state"]["view"] = serde_json::json!("not a view");
    std::fs::write(session.join("session.json"), serde_json::to_string(&v).unwrap()).unwrap();
    let mut harness = app_harness(reopen(), 1400.0, 860.0);
    wait_until(&mut harness, "the inputs", |a| a.source.is_some() && a.target.is_some() && !a.is_busy());
    let app = harness.state();
    assert!(app.slot::<FlowStage>().unwrap().weights.is_none());
    let errors: Vec<&String> = app.messages.iter().filter(|(e, _)| *e).map(|(_, m)| m).collect();
    assert!(
        errors.iter().any(|m| m.contains("flow") && m.contains("flow.safetensors") && m.contains("run again")),
        "{errors:?}"
    );
    assert!(errors.iter().any(|m| m.contains("state.view")), "{errors:?}");
    assert_eq!(app.state.alignment, alignment, "valid fields still load");
    drop(harness);

    // Not a session at all: a clear error, and the app runs on.
    std::fs::write(session.join("session.json"), "{ not json").unwrap();
    let harness = app_harness(reopen(), 1400.0, 860.0);
    assert!(
        harness.state().messages.iter().any(|(e, m)| *e && m.contains("corrupt session file")),
        "{:?}",
        harness.state().messages
    );
}

/// *Run all into a folder*: the app drives `srif run`'s runner with its own settings (its
/// landmark pairs as the files `--landmarks` takes) into a run folder, off the UI thread, then
/// opens the folder with every stage done and current; `srif status` reads it as a run folder,
/// and a second run into it keeps every stage.
#[test]
fn the_app_runs_every_stage_into_a_run_folder_through_srif_runs_runner() {
    if !common::have_gpu() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let (src, tgt) = common::teapot_pair(dir.path());
    let options =
        AppOptions { source: Some(src.clone()), target: Some(tgt.clone()), views_auto: Some(false), ..demo_options() };
    let mut harness = app_harness(options, 1400.0, 860.0);
    {
        let state = &mut harness.state_mut().state;
        common::tiny_pipeline(state);
        state.landmarks = vec![srif_studio::app::state::LandmarkPair { source: 0, target: 0 }];
    }
    let out = dir.path().join("run");
    let statuses = |out: &Path| -> Vec<String> {
        let report: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap()).unwrap();
        report["stages"].as_array().unwrap().iter().map(|s| s["status"].as_str().unwrap().to_string()).collect()
    };
    harness.state_mut().execute(srif_studio::app::Command::RunIntoFolder(out.clone()));
    wait_until(&mut harness, "the run and the folder opened", |a| {
        a.slot::<FlowStage>().unwrap().cache.is_some() && !a.is_busy()
    });
    assert_eq!(statuses(&out), ["ran"; 4], "the runner ran every stage");
    {
        let app = harness.state();
        assert!(app.messages.iter().any(|(_, m)| m.contains("run folder")), "opened: {:?}", app.messages);
        for (stage, current) in [
            ("views", !app.slot::<ViewsStage>().unwrap().is_stale(ViewsStage::current_key(app))),
            ("morph", !app.slot::<MorphStage>().unwrap().is_stale(MorphStage::current_key(app))),
            ("splats", !app.slot::<SplatsStage>().unwrap().is_stale(SplatsStage::current_key(app))),
        ] {
            assert!(current, "{stage} is current after opening the run: {:?}", app.messages);
        }
        assert!(app.slot::<FlowStage>().unwrap().finished, "the run's flow came back");
        assert_eq!(app.state.morph.frames, 4, "the run's settings are the app's");
    }
    // The picked pair went in as the landmark files, recorded with the flow's settings.
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap()).unwrap();
    assert!(out.join("landmarks").join("landmarks_source.vts").is_file());
    assert!(report["settings"]["flow"]["landmarks"].is_array(), "{}", report["settings"]["flow"]);
    let status = std::process::Command::new(env!("CARGO_BIN_EXE_srif")).arg("status").arg(&out).output().unwrap();
    let text = String::from_utf8_lossy(&status.stdout);
    assert!(text.contains("srif run folder"), "{text}");
    for stage in ["views", "morph", "splats", "flow", "refine"] {
        let line = text.lines().find(|l| l.trim_start().starts_with(stage)).unwrap_or_else(|| panic!("{text}"));
        assert!(line.contains("done"), "{line}");
    }
    // The opened run brought its landmark pair back (from its files). Run into it again with the
    // same settings: every stage is current and kept.
    assert_eq!(harness.state().state.landmarks, [srif_studio::app::state::LandmarkPair { source: 0, target: 0 }]);
    harness.state_mut().execute(srif_studio::app::Command::RunIntoFolder(out.clone()));
    wait_until(&mut harness, "the second run", |a| {
        !a.is_busy() && a.messages.iter().filter(|(_, m)| m.contains("run into")).count() >= 2
    });
    assert_eq!(statuses(&out), ["skipped"; 4], "{:?}", harness.state().messages);
}

/// A `srif run` folder opens in the app as a session: every finished stage shown done and
/// current, nothing recomputed, the refinement in the welded order the app holds; the app
/// writes nothing into the run's folder; saved as a session, `srif run --resume` continues it
/// without redoing the stages the app had; an input changed since the run makes its stages stale.
#[test]
fn a_srif_run_folder_opens_in_the_app_with_every_stage_done() {
    if !common::have_gpu() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let (src, tgt) = common::teapot_pair(dir.path());
    let out = dir.path().join("run");
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_srif"))
        .arg("run")
        .arg(&src)
        .arg(&tgt)
        .arg("--out")
        .arg(&out)
        .args(["--views", "4", "--size", "48", "--frames", "4", "--splat-iterations", "40", "--splat-warmup", "10"])
        .args([
            "--gaussians",
            "300",
            "--nodes",
            "16",
            "--splat-size",
            "32",
            "--flow-steps",
            "12",
            "--flow-hidden",
            "16",
        ])
        .env("XDG_RUNTIME_DIR", std::env::var("XDG_RUNTIME_DIR").unwrap_or_else(|_| "/tmp".into()))
        .output()
        .expect("srif runs");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let before: Vec<_> = std::fs::read_dir(&out).unwrap().map(|e| e.unwrap().file_name()).collect();

    let reopen = || AppOptions { session: Some(out.clone()), views_auto: Some(false), ..demo_options() };
    let mut harness = app_harness(reopen(), 1400.0, 860.0);
    wait_until(&mut harness, "the restored run", |a| a.slot::<FlowStage>().unwrap().cache.is_some() && !a.is_busy());
    for _ in 0..5 {
        harness.step();
    }
    {
        let app = harness.state();
        let report: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap()).unwrap();
        let flow: srif_studio::pipeline::flow::FlowSettings =
            serde_json::from_value(report["settings"]["flow"]["flow"].clone()).unwrap();
        assert_eq!(app.state.flow, flow, "the run's flow settings are the app's");
        assert_eq!(app.state.views.views, 4);
        assert_eq!(app.state.morph.frames, 4);
        let views = app.slot::<ViewsStage>().unwrap().result.as_ref().expect("views restored");
        assert_eq!(views.cameras.len(), 4);
        assert!(!app.slot::<ViewsStage>().unwrap().is_stale(ViewsStage::current_key(app)), "views current");
        let morph = app.slot::<MorphStage>().unwrap().result.as_ref().expect("morph restored");
        assert_eq!(morph.frame_count(), 4);
        assert!(!app.slot::<MorphStage>().unwrap().is_stale(MorphStage::current_key(app)), "morph current");
        assert!(app.slot::<SplatsStage>().unwrap().result.is_some(), "splats restored");
        assert!(!app.slot::<SplatsStage>().unwrap().is_stale(SplatsStage::current_key(app)), "splats current");
        assert!(
            app.slot::<FlowStage>().unwrap().finished && app.slot::<FlowStage>().unwrap().progress.is_none(),
            "the flow came back, none trained"
        );
        assert!(
            !app.slot::<FlowStage>().unwrap().is_stale(FlowStage::current_key(app)),
            "the flow is current: {:?}",
            app.messages
        );
        assert!(
            app.slot::<FlowStage>().unwrap().is_refined(),
            "the refinement came back (792 file vertices as 529 welded)"
        );
        assert!(app.messages.iter().any(|(_, m)| m.contains("run folder")), "{:?}", app.messages);
        assert!(app.session_dir.is_none(), "the app does not save into a run folder");
    }
    // Saved as a session of its own, the folder is one `srif run --resume` continues: the
    // current stages the app saved are kept (their keys are the run's), the flow runs.
    let session = dir.path().join("session");
    harness.state_mut().save_session(session.clone(), false);
    wait_until(&mut harness, "the save", |a| !a.is_busy());
    drop(harness);
    // `srif screenshot --session` on the run folder: no error (its views settings are the run's,
    // not the command's defaults, so nothing turns stale), and still nothing written into it.
    let shot = dir.path().join("shot.png");
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_srif"))
        .args(["screenshot", "--session"])
        .arg(&out)
        .arg("--out")
        .arg(&shot)
        .env("XDG_RUNTIME_DIR", std::env::var("XDG_RUNTIME_DIR").unwrap_or_else(|_| "/tmp".into()))
        .output()
        .expect("srif screenshot runs");
    assert!(o.status.success() && shot.is_file(), "{}", String::from_utf8_lossy(&o.stderr));
    let after: Vec<_> = std::fs::read_dir(&out).unwrap().map(|e| e.unwrap().file_name()).collect();
    assert_eq!(before, after, "nothing written into the run folder");
    let resume = |folder: &Path| {
        let o = std::process::Command::new(env!("CARGO_BIN_EXE_srif"))
            .args(["run", "--resume"])
            .arg(folder)
            .env("XDG_RUNTIME_DIR", std::env::var("XDG_RUNTIME_DIR").unwrap_or_else(|_| "/tmp".into()))
            .output()
            .expect("srif runs");
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let report: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(folder.join("report.json")).unwrap()).unwrap();
        report["stages"]
            .as_array()
            .unwrap()
            .iter()
            .map(|s| format!("{}:{}", s["stage"].as_str().unwrap(), s["status"].as_str().unwrap()))
            .collect::<Vec<_>>()
    };
    let status = std::process::Command::new(env!("CARGO_BIN_EXE_srif")).arg("status").arg(&session).output().unwrap();
    let text = String::from_utf8_lossy(&status.stdout);
    for stage in ["views", "morph", "splats"] {
        let line = text.lines().find(|l| l.trim_start().starts_with(stage)).unwrap_or_else(|| panic!("{text}"));
        assert!(line.contains("saved") && line.contains("key "), "{line}");
    }
    let refine = text.lines().find(|l| l.trim_start().starts_with("refine")).unwrap_or_else(|| panic!("{text}"));
    assert!(refine.contains("saved (with the flow)"), "the run's refinement came with it: {refine}");
    assert_eq!(resume(&session), ["views:skipped", "morph:skipped", "splats:skipped", "flow:ran"]);
    assert!(session.join("register").join("registered.obj").is_file());
    assert!(session.join("session.json").is_file(), "still the app's session");
    // A run folder resumed: everything current.
    assert_eq!(resume(&out), ["views:skipped", "morph:skipped", "splats:skipped", "flow:skipped"]);

    // An input edited since the run: its stages come back stale, and the message says why.
    let mut text = std::fs::read_to_string(&src).unwrap();
    text.push_str("\n# edited\n");
    std::fs::write(&src, text).unwrap();
    let mut harness = app_harness(reopen(), 1400.0, 860.0);
    wait_until(&mut harness, "the restored run", |a| a.slot::<FlowStage>().unwrap().cache.is_some() && !a.is_busy());
    let app = harness.state();
    assert!(app.slot::<FlowStage>().unwrap().is_stale(FlowStage::current_key(app)), "stale after the source changed");
    assert!(app.messages.iter().any(|(e, m)| *e && m.contains("changed since the run")), "{:?}", app.messages);
}

/// The texture-transfer views on a ground-truth pair: the target wears the source's UVs
/// through the flow's T->S map, the error view measures against the truth, a click marks a
/// match, and File > Export writes the morph, the sweep and the maps.
#[test]
fn texture_transfer_views_picking_and_exports_from_the_app() {
    if !common::have_gpu() {
        return;
    }
    use srif_studio::app::FilePurpose;
    use srif_studio::app::viewport::ViewShading;
    use srif_studio::pipeline::flow::FlowSettings;
    use srif_studio::pipeline::transfer::{pull_back, source_uvs};
    let gt = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/gt-dev");
    let dir = tempfile::tempdir().unwrap();
    let identity = dir.path().join("identity.txt");
    std::fs::write(&identity, (0..2117).map(|i| format!("{i}\n")).collect::<String>()).unwrap();
    let options = AppOptions {
        source: Some(gt.join("wuson_anim0_bind.obj")),
        target: Some(gt.join("wuson_anim0_t01.obj")),
        weld: Some(false),
        flow: Some(FlowSettings {
            steps: 30,
            points: 150,
            hidden: 16,
            preview_every: 0,
            decay_every: 15,
            ..Default::default()
        }),
        views_auto: Some(false),
        run_flow: true,
        ..demo_options()
    };
    let mut harness = app_harness(options, 1400.0, 860.0);
    wait_until(&mut harness, "the flow", |a| a.slot::<FlowStage>().unwrap().finished);
    assert!(harness.query_by_label("5 Refine").is_some(), "stage 5 is listed");
    wait_until(&mut harness, "the refinement", |a| a.slot::<FlowStage>().unwrap().is_refined());
    // At t = 1 the source sits on the refined end state; the maps come from it.
    harness.get_by_role_and_label(egui::accesskit::Role::Slider, "t").set_value_accesskit(1.0);
    harness.run_steps(2);
    let refined = harness.state().slot::<FlowStage>().unwrap().refined.as_ref().unwrap().1.clone();
    let shown = harness.state().shown_source.clone().unwrap();
    assert!(shown.iter().zip(refined.iter()).all(|(a, b)| a.distance(*b) < 1e-5), "t = 1 shows the refined mesh");
    // Once t rests, the exact integration replaces the cache's interpolation.
    harness.get_by_role_and_label(egui::accesskit::Role::Slider, "t").set_value_accesskit(0.5);
    harness.run_steps(3);
    assert_eq!(harness.state().state.timeline.t, 0.5);
    let hermite = harness.state().shown_source.clone().unwrap();
    assert!(harness.state().exact_pose.is_none());
    wait_until(&mut harness, "the exact pose", |a| a.exact_pose.is_some());
    let app = harness.state();
    let points = &app.source.as_ref().unwrap().normalized.mesh.positions;
    let offset = app.slot::<FlowStage>().unwrap().refinement_offset().unwrap();
    let exact: Vec<glam::Vec3> = app
        .slot::<FlowStage>()
        .unwrap()
        .weights
        .as_ref()
        .unwrap()
        .deform(points, 0.5, 32)
        .iter()
        .zip(&offset)
        .map(|(p, d)| *p + 0.5 * *d)
        .collect();
    let shown = app.shown_source.as_ref().unwrap();
    assert!(shown.iter().zip(&exact).all(|(a, b)| a.distance(*b) < 1e-5), "the exact pose is shown");
    let gap = hermite.iter().zip(&exact).map(|(a, b)| a.distance(*b)).fold(0.0f32, f32::max);
    assert!(gap < 1e-3, "and the Hermite sample was close to it: {gap}");
    harness.get_by_role_and_label(egui::accesskit::Role::Slider, "t").set_value_accesskit(1.0);
    harness.run_steps(2);
    let (before, after, _) = harness.state().slot::<FlowStage>().unwrap().refine_report.unwrap();
    assert!(after < before, "refinement lowers the Chamfer distance: {before} -> {after}");
    // The extremity matching ran, and the pipeline panel says what it found.
    let found = harness.state().slot::<FlowStage>().unwrap().refine_extremities.clone().expect("the matching ran");
    let line = format!("Extremities {} / {}:", found.source_extremities, found.target_extremities);
    assert!(harness.query_by_label_contains(&line).is_some(), "{line}");
    harness.state_mut().load_ground_truth(&identity).unwrap();
    harness.state_mut().state.view.shading = ViewShading::TextureTransfer;
    harness.run_steps(3);
    let maps = harness.state_mut().transfer_maps().expect("maps from the flow");
    let display = harness.state_mut().transfer_display().expect("a transfer display");
    let src = harness.state().source.as_ref().unwrap().normalized.mesh.clone();
    let (uvs, own) = source_uvs(&src);
    assert!(!own);
    let expected = pull_back(&maps.1, &uvs, glam::Vec2::splat(-1.0));
    let shown: Vec<glam::Vec2> =
        display.target.colors.as_ref().unwrap().iter().map(|c| glam::Vec2::new(c[0], c[1])).collect();
    assert_eq!(shown, expected, "the target wears the source's UVs through T->S");
    assert!(harness.query_by_label_contains("pulled back through").is_none(), "captions are painted, not widgets");

    harness.state_mut().state.view.shading = ViewShading::GroundTruthError;
    harness.run_steps(2);
    let d = harness.state_mut().transfer_display().unwrap();
    let mean = d.mean_error.expect("an error with a ground truth");
    assert!(mean.is_finite() && mean > 0.0 && mean < 0.5, "{mean}");

    // Click the middle of the left pane: a source vertex, and its match on the target.
    let rect = harness.state().viewport_rect().expect("a viewport");
    let left_mid = egui::pos2(rect.min.x + rect.width() * 0.25, rect.center().y);
    harness.state_mut().click_viewport(left_mid);
    harness.run_steps(2);
    let pick = harness.state().picked.expect("the click hit the source");
    assert!(pick.on_source);
    assert_eq!(pick.target_vertex, maps.0[pick.source_vertex]);

    // File > Export, with the dialog's answer given directly.
    let glb = dir.path().join("morph.glb");
    let gif = dir.path().join("sweep.gif");
    let s2t = dir.path().join("maps.txt");
    harness.state_mut().file_picked(FilePurpose::ExportMorphGlb, glb.clone());
    harness.state_mut().file_picked(FilePurpose::ExportGif, gif.clone());
    harness.state_mut().file_picked(FilePurpose::ExportMaps, s2t.clone());
    wait_until(&mut harness, "the exports", |a| !a.is_busy());
    let errors: Vec<&String> = harness.state().messages.iter().filter(|(e, _)| *e).map(|(_, m)| m).collect();
    assert!(errors.is_empty(), "{errors:?}");
    let (doc, _, _) = gltf::import(&glb).unwrap();
    let mesh = doc.meshes().next().unwrap();
    assert_eq!(mesh.primitives().next().unwrap().morph_targets().count(), 23);
    let frames =
        image::codecs::gif::GifDecoder::new(std::io::BufReader::new(std::fs::File::open(&gif).unwrap())).unwrap();
    assert_eq!(image::AnimationDecoder::into_frames(frames).count(), 24);
    assert_eq!(std::fs::read_to_string(&s2t).unwrap().lines().count(), 2117);
    assert_eq!(std::fs::read_to_string(dir.path().join("maps_t2s.txt")).unwrap().lines().count(), 2117);

    // Another source (another vertex count) under the old flow: no maps, no panic on any view.
    let teapot = Path::new(env!("CARGO_MANIFEST_DIR")).join("assets/teapot_a.obj");
    harness.state_mut().start_load(Role::Source, teapot);
    wait_until(&mut harness, "the new source", |a| {
        a.source.as_ref().is_some_and(|s| s.loaded.mesh.name.contains("teapot")) && !a.is_busy()
    });
    for mode in [ViewShading::TextureTransfer, ViewShading::PositionTransfer, ViewShading::GroundTruthError] {
        harness.state_mut().state.view.shading = mode;
        harness.run_steps(2);
        assert!(harness.state_mut().transfer_maps().is_none(), "the old flow's maps are for another source");
        assert!(harness.state().deformed_source_mesh().is_none(), "nothing to export for this source");
        harness.state_mut().click_viewport(left_mid);
        harness.run_steps(2);
    }
}

/// Landmark pairs picked in the app: listed in the pipeline panel, drawn, kept in the session
/// (its state and a `.vts` pair in the file's own vertex order), read back from the files, and
/// left out of the flow's key (they constrain the refinement).
#[test]
fn landmark_pairs_are_picked_listed_saved_and_read_back() {
    if !common::have_gpu() {
        return;
    }
    use srif_studio::app::files::FilePurpose;
    use srif_studio::app::landmarks::{LandmarkCommand, LandmarkPair, SOURCE_FILE, TARGET_FILE};
    let dir = tempfile::tempdir().unwrap();
    let assets = Path::new(env!("CARGO_MANIFEST_DIR")).join("assets");
    let options = || AppOptions {
        source: Some(assets.join("teapot_a.obj")),
        target: Some(assets.join("teapot_b.obj")),
        views_auto: Some(false),
        ..demo_options()
    };
    let mut harness = app_harness(options(), 1400.0, 860.0);
    let key_before = FlowStage::current_key(harness.state());
    {
        let app = harness.state_mut();
        app.landmark_command(LandmarkCommand::SetPicking(true));
        app.landmark_click(None, Some(5));
        assert!(app.state.landmarks.is_empty(), "a target click without a source vertex places nothing");
        app.landmark_click(Some(10), None);
        assert_eq!(app.pending_landmark, Some(10));
        app.landmark_click(None, Some(20));
        app.landmark_click(Some(300), None);
        app.landmark_click(None, Some(400));
        assert_eq!(
            app.state.landmarks,
            [LandmarkPair { source: 10, target: 20 }, LandmarkPair { source: 300, target: 400 }]
        );
        let aligned = app.target.as_ref().unwrap().aligned(&app.state.alignment).positions;
        assert_eq!(app.landmark_ends(&aligned).len(), 2);
    }
    harness.run();
    assert!(harness.query_by_label("Landmarks (2)").is_some(), "the panel lists the pairs");
    assert!(harness.query_by_label_contains("1: source 10 -> target 20").is_some());
    // They constrain the refinement alone (its key has them: tests/app_structure.rs), so the
    // flow is not trained again for them.
    assert_eq!(FlowStage::current_key(harness.state()), key_before, "the flow's key is not the landmarks'");

    let session = dir.path().join("session");
    harness.state_mut().save_session(session.clone(), false);
    wait_until(&mut harness, "the save", |a| !a.is_busy());
    let source_vts = std::fs::read_to_string(session.join(SOURCE_FILE)).unwrap();
    let lines: Vec<usize> = source_vts.lines().filter(|l| !l.starts_with('#')).map(|l| l.parse().unwrap()).collect();
    // teapot_a has 792 file vertices and 529 welded: the file names each welded vertex by the
    // file vertex it came from.
    let order = harness.state().source.as_ref().unwrap().loaded.file_order.clone().expect("teapot_a is welded");
    assert_eq!(lines, [order.file_index(10), order.file_index(300)]);
    assert!(session.join(TARGET_FILE).is_file());
    drop(harness);

    // The session brings them back; a fresh app reads the .vts pair from the folder.
    let mut reopened = app_harness(AppOptions { session: Some(session.clone()), ..options() }, 1400.0, 860.0);
    wait_until(&mut reopened, "the session", |a| a.source.is_some() && a.target.is_some());
    assert_eq!(reopened.state().state.landmarks.len(), 2);
    drop(reopened);
    let mut fresh = app_harness(options(), 1400.0, 860.0);
    fresh.state_mut().file_picked(FilePurpose::LoadLandmarks, session.clone());
    assert_eq!(
        fresh.state().state.landmarks,
        [LandmarkPair { source: 10, target: 20 }, LandmarkPair { source: 300, target: 400 }]
    );
    fresh.state_mut().file_picked(FilePurpose::LoadLandmarks, dir.path().to_path_buf());
    assert!(
        fresh.state().messages.iter().any(|(e, m)| *e && m.contains("landmarks not read") && m.contains(SOURCE_FILE)),
        "{:?}",
        fresh.state().messages
    );
}

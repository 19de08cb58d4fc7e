//! Stage 3 in the app: Run all takes views -> morph -> splats -> flow in order, the splats
//! stream snapshots while fitting, the flow trains through the splats' clouds, the Splats tab
//! shows the Gaussians at t beside the morph frame, sessions keep the fit, and new settings
//! make it stale.

mod common;

use egui_kittest::kittest::Queryable;
use srif_studio::app::document::Command;
use srif_studio::app::screenshot::{app_harness, settle};
use srif_studio::app::stage::{Stage, StageStatus};
use srif_studio::app::stages::flow::FlowStage;
use srif_studio::app::stages::morph::MorphStage;
use srif_studio::app::stages::splats::SplatsStage;
use srif_studio::app::stages::views::ViewsStage;
use srif_studio::app::{AppOptions, CentralTab, StudioApp};
use srif_studio::pipeline::flow::FlowSettings;
use srif_studio::pipeline::splats::train::SplatSettings;
use srif_studio::pipeline::views::ViewsSettings;

fn splats_status(app: &StudioApp) -> StageStatus {
    app.slot::<SplatsStage>().unwrap().status(SplatsStage::current_key(&app.doc))
}

fn tiny_splats() -> SplatSettings {
    SplatSettings {
        iterations: 60,
        warmup: 10,
        gaussians: 300,
        nodes: 16,
        size: 32,
        snapshot_every: 10,
        ..SplatSettings::default()
    }
}

#[test]
fn run_all_fits_the_splats_between_morph_and_flow_and_sessions_keep_them() {
    if !common::have_gpu() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let options = AppOptions {
        tab: Some(CentralTab::Splats),
        views: Some(ViewsSettings { views: 4, size: 48, ..Default::default() }),
        views_auto: Some(false),
        flow: Some(FlowSettings { steps: 15, points: 100, hidden: 16, preview_every: 0, ..FlowSettings::default() }),
        refine_after_flow: Some(false),
        ..common::teapot_app(dir.path())
    };
    let mut harness = app_harness(options, 1400.0, 860.0);
    harness.state_mut().execute(Command::SetSplatSettings(tiny_splats()));
    let mut morph = harness.state().state.morph.clone();
    morph.frames = 4;
    harness.state_mut().execute(Command::SetMorphSettings(morph));
    harness.run_steps(2);
    assert!(harness.query_by_label_contains("No morph yet").is_some(), "the tab says what it waits for");
    harness.get_by_label("Run all").click_accesskit();
    harness.run_steps(2);
    settle(&mut harness, std::time::Duration::from_secs(300));
    harness.run_steps(3);
    let app = harness.state();
    assert_eq!(splats_status(app), StageStatus::Done, "{:?}", app.messages);
    let result = app.slot::<SplatsStage>().unwrap().result.clone().expect("a splat result");
    assert_eq!(result.clouds.len(), 4, "a cloud per morph frame");
    assert!(result.clouds.iter().all(|c| c.len() == app.source.as_ref().unwrap().normalized.mesh.vertex_count()));
    assert!(
        app.slot::<SplatsStage>().unwrap().generation > 3,
        "snapshots streamed while fitting (generation {})",
        app.slot::<SplatsStage>().unwrap().generation
    );
    assert!(app.slot::<SplatsStage>().unwrap().losses.len() >= 60, "the loss of every iteration reached the slot");
    // The flow ran after the splats, through their two interior clouds.
    let flow_key = app.slot::<FlowStage>().unwrap().result_key.expect("the flow ran");
    assert_eq!(flow_key.guidance, Some(app.slot::<SplatsStage>().unwrap().result_id));
    assert!(app.slot::<FlowStage>().unwrap().weights.is_some());
    // The tab: the morph frame and the splats at t, with the cloud on request.
    assert!(harness.query_by_label("morph frame at t").is_some() && harness.query_by_label("splats at t").is_some());
    assert!(
        harness.query_by_label_contains("300 Gaussians").is_some()
            || harness.query_by_label_contains(" Gaussians, 16 nodes").is_some()
    );
    harness.get_by_label("Surface cloud").click_accesskit();
    harness.run_steps(2);
    assert!(harness.query_by_label_contains("inside the other views' masks").is_some());

    // Saved and opened again: the same model, done, nothing recomputed.
    let session = dir.path().join("session");
    harness.state_mut().save_session(session.clone(), false);
    settle(&mut harness, std::time::Duration::from_secs(60));
    for f in
        ["splats/model.safetensors", "splats/report.json", "splats/splats/frame00.ply", "splats/guidance/frame01.ply"]
    {
        assert!(session.join(f).is_file(), "{f} missing from the session");
    }
    let saved = result.model.clone();
    assert_eq!(result.report.device, "cpu", "the app fits on the CPU rasteriser unless told");
    // The GPU choice in the tab: the fit runs on the app's wgpu device (lavapipe here), with the
    // same settings, and says so.
    harness.get_by_label("Where the fit rasterises").click_accesskit();
    harness.run_steps(1);
    harness.state_mut().execute(Command::SetSplatDevice(srif_studio::pipeline::splats::train::DeviceChoice::Gpu));
    harness.state_mut().execute(Command::RunStage("splats"));
    harness.run_steps(2);
    settle(&mut harness, std::time::Duration::from_secs(300));
    harness.run_steps(2);
    let on_device =
        harness.state().slot::<SplatsStage>().unwrap().result.clone().expect("a splat result from the device");
    assert!(on_device.report.device.contains('('), "{:?}: {:?}", on_device.report.device, harness.state().messages);
    assert_eq!(on_device.report.settings, result.report.settings);
    let (a, b) = (on_device.report.psnr_mean, result.report.psnr_mean);
    assert!((a - b).abs() < 0.5, "the device fit scores as the CPU fit does: {a} vs {b} dB");
    harness.state_mut().execute(Command::SetSplatDevice(srif_studio::pipeline::splats::train::DeviceChoice::Cpu));
    // Other splat settings make the fit stale.
    harness.state_mut().execute(Command::SetSplatSettings(SplatSettings { iterations: 61, ..tiny_splats() }));
    harness.run_steps(2);
    assert_eq!(splats_status(harness.state()), StageStatus::Stale);
    assert!(harness.query_by_label("Splats (stale)").is_some());
    settle(&mut harness, std::time::Duration::from_secs(60));
    // Autosave (every 10 s once a session folder is set) may have written the device's fit over
    // the one saved by hand when the fits took longer than that (a loaded machine): the folder
    // holds one of the two, and the app must open exactly that.
    let in_folder = srif_studio::pipeline::splats::io::load_model(&session.join("splats/model.safetensors"))
        .expect("the session's model");
    assert!(in_folder == saved || in_folder == on_device.model, "the session holds a model the app fitted");
    let saved = in_folder;
    drop(harness);

    let options =
        AppOptions { session: Some(session), views_auto: Some(false), blocking_load: true, ..Default::default() };
    let mut harness = app_harness(options, 1400.0, 860.0);
    settle(&mut harness, std::time::Duration::from_secs(60));
    let app = harness.state();
    assert!(app.messages.iter().any(|(_, m)| m.contains("splats restored")), "{:?}", app.messages);
    assert_eq!(splats_status(app), StageStatus::Done);
    assert_eq!(app.slot::<SplatsStage>().unwrap().result.as_ref().unwrap().model, saved);
    // Nothing refitted or retrained (the idle exact-pose job of the timeline may be running).
    let labels: Vec<&str> = app.jobs.running().iter().map(|j| j.label.as_str()).collect();
    assert!(
        app.slot::<SplatsStage>().unwrap().running.is_none()
            && app.slot::<FlowStage>().unwrap().running.is_none()
            && app.slot::<MorphStage>().unwrap().running.is_none()
            && app.slot::<ViewsStage>().unwrap().running.is_none(),
        "running: {labels:?}"
    );
    // How the clouds are taken is the stage's setting too (the pipeline panel's fields): a new
    // polish makes the fit stale, and the splat stage a saved session is keyed with and the one
    // a run into a folder plans extract so.
    assert_eq!(harness.state().state.splat_extract, Default::default());
    harness.state_mut().execute(Command::SetStageSetting { stage: "splats", name: "cloud polish", value: 3.0 });
    harness.run_steps(1);
    assert_eq!(harness.state().state.splat_extract.polish_iterations, 3);
    assert_eq!(splats_status(harness.state()), StageStatus::Stale);
    let key = SplatsStage::current_key(&harness.state().doc).expect("a key");
    assert_eq!(key.stage(Default::default()).extract.polish_iterations, 3);
    assert_eq!(harness.state().state.splat_stage().extract.polish_iterations, 3);
}

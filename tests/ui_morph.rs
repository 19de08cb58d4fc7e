//! Stage 2 in the app: the morph stage runs on the views, the Morph tab follows the timeline,
//! a thumbnail opens its filmstrip and moves the camera, sessions keep the morph, and new views
//! make it stale.

mod common;

use egui_kittest::kittest::Queryable;
use srif_studio::app::screenshot::{app_harness, settle};
use srif_studio::app::stage::{Stage, StageStatus};
use srif_studio::app::stages::morph::MorphStage;
use srif_studio::app::stages::views::ViewsStage;
use srif_studio::app::{AppOptions, CentralTab, StudioApp};
use srif_studio::pipeline::views::{ViewsSettings, fibonacci_eye};
use std::path::Path;

fn morph_status(app: &StudioApp) -> StageStatus {
    app.slot::<MorphStage>().unwrap().status(MorphStage::current_key(&app.doc))
}

fn set_t(harness: &mut egui_kittest::Harness<'static, StudioApp>, t: f64) {
    harness.get_by_role_and_label(egui::accesskit::Role::Slider, "t").set_value_accesskit(t);
    harness.run_steps(3);
}

#[test]
fn the_morph_tab_follows_the_timeline_and_sessions_keep_the_morph() {
    if !common::have_gpu() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let options = AppOptions {
        tab: Some(CentralTab::Morph),
        views: Some(ViewsSettings { views: 4, size: 64, ..Default::default() }),
        run_morph: true,
        ..common::teapot_app(dir.path())
    };
    let mut harness = app_harness(options, 1400.0, 860.0);
    settle(&mut harness, std::time::Duration::from_secs(120));
    assert_eq!(morph_status(harness.state()), StageStatus::Done, "{:?}", harness.state().messages);
    {
        let app = harness.state();
        let morph = app.slot::<MorphStage>().unwrap().result.clone().expect("a morph");
        let views = app.slot::<ViewsStage>().unwrap().result.clone().unwrap();
        assert_eq!((morph.views.len(), morph.frame_count()), (4, 10));
        for (v, m) in morph.views.iter().enumerate() {
            assert_eq!(m.frames[0], views.source.color[v], "frame 0 is the source render");
            assert_eq!(m.frames[9], views.target.color[v], "the last frame is the target render");
        }
    }
    // The timeline works without a flow and the tab shows the frame at t.
    set_t(&mut harness, 1.0);
    assert!(harness.query_by_label_contains("frame 9 of 10").is_some(), "t = 1 shows the last frame");
    set_t(&mut harness, 0.0);
    assert!(harness.query_by_label_contains("frame 0 of 10").is_some());
    set_t(&mut harness, 0.5);
    assert!(harness.query_by_label_contains("frame 4 of 10").is_some());
    // Blending the two neighbouring frames, as t moves (the same textures refilled).
    harness.get_by_label("Blend neighbouring frames").click_accesskit();
    harness.run_steps(2);
    assert!(harness.query_by_label_contains("frames 4 and 5 blended").is_some());
    set_t(&mut harness, 0.6);
    assert!(harness.query_by_label_contains("frames 5 and 6 blended").is_some());
    harness.get_by_label("Blend neighbouring frames").click_accesskit();
    set_t(&mut harness, 0.5);

    // The first morpher is one switch away, and back.
    use srif_studio::pipeline::morph::classical::ClassicalMorpher;
    assert_eq!(harness.state().state.morph.classical, ClassicalMorpher::default());
    harness.get_by_label("Coherent in-betweens").click_accesskit();
    harness.run_steps(2);
    assert_eq!(harness.state().state.morph.classical, ClassicalMorpher::first_morpher());
    assert_ne!(morph_status(harness.state()), StageStatus::Done, "new settings: the morph is not current");
    harness.get_by_label("Coherent in-betweens").click_accesskit();
    harness.run_steps(2);
    assert_eq!(harness.state().state.morph.classical, ClassicalMorpher::default());
    settle(&mut harness, std::time::Duration::from_secs(120));
    assert_eq!(morph_status(harness.state()), StageStatus::Done);

    // A thumbnail opens its filmstrip and moves the 3D camera to that view.
    let cam = harness.state().slot::<MorphStage>().unwrap().result.as_ref().unwrap().views[2].camera.index;
    harness.get_by_label(&format!("morph camera {cam:02}")).click_accesskit();
    harness.run_steps(3);
    assert!(harness.query_by_label(&format!("Filmstrip: camera {cam:02}")).is_some());
    assert!(harness.state().state.camera.eye().distance(fibonacci_eye(cam)) < 1e-3);

    // Saved and opened again: the same frames, done, nothing recomputed.
    let session = dir.path().join("session");
    harness.state_mut().save_session(session.clone(), false);
    settle(&mut harness, std::time::Duration::from_secs(60));
    assert!(session.join("morph/morph.json").is_file() && session.join("morph/cameras.json").is_file());
    let saved = harness.state().slot::<MorphStage>().unwrap().result.clone().unwrap();

    // New views (another alignment) make the morph stale.
    harness.get_by_role_and_label(egui::accesskit::Role::Slider, "Rotate Y").set_value_accesskit(30.0);
    harness.run_steps(2);
    assert!(matches!(morph_status(harness.state()), StageStatus::Stale));
    assert!(harness.query_by_label("Morph (stale)").is_some());
    drop(harness);

    let options =
        AppOptions { session: Some(session), views_auto: Some(false), blocking_load: true, ..Default::default() };
    let mut harness = app_harness(options, 1400.0, 860.0);
    settle(&mut harness, std::time::Duration::from_secs(60));
    let app = harness.state();
    assert!(app.messages.iter().any(|(_, m)| m.contains("morph restored")), "{:?}", app.messages);
    assert_eq!(morph_status(app), StageStatus::Done);
    let back = app.slot::<MorphStage>().unwrap().result.clone().unwrap();
    for (a, b) in back.views.iter().zip(&saved.views) {
        assert_eq!(a.frames, b.frames);
    }
    assert!(app.jobs.running().is_empty());
}

#[test]
fn the_diffusion_morpher_runs_in_the_app_on_a_tiny_model() {
    if !common::have_gpu() {
        return;
    }
    use srif_studio::app::document::Command;
    use srif_studio::app::files::FilePurpose;
    use srif_studio::app::stages::morph::MorpherChoice;
    let dir = tempfile::tempdir().unwrap();
    let model = dir.path().join("tiny-sd");
    srif_studio::pipeline::morph::diffusion::sd::tiny::write_tiny_model(&model, 7).unwrap();
    let assets = Path::new(env!("CARGO_MANIFEST_DIR")).join("assets");
    let options = AppOptions {
        source: Some(assets.join("teapot_a.obj")),
        target: Some(assets.join("teapot_b.obj")),
        blocking_load: true,
        tab: Some(CentralTab::Morph),
        views: Some(ViewsSettings { views: 4, size: 32, ..Default::default() }),
        ..Default::default()
    };
    let mut harness = app_harness(options, 1400.0, 860.0);
    settle(&mut harness, std::time::Duration::from_secs(60));
    // Picking the model folder selects the diffusion morpher without starting it.
    harness.state_mut().file_picked(FilePurpose::DiffusionModel, model.clone());
    harness.run_steps(3);
    let MorpherChoice::Diffusion(mut settings) = harness.state().state.morph.morpher.clone() else {
        panic!("the diffusion morpher is chosen")
    };
    assert_eq!(settings.model, model);
    assert!(harness.state().slot::<MorphStage>().unwrap().running.is_none());
    assert!(harness.query_by_label("source prompt").is_some(), "its settings are shown");
    // Small settings for the test, then Morph now.
    settings.lora_steps = 3;
    settings.inference_steps = 6;
    settings.lora_rank = 4;
    let mut morph = harness.state().state.morph.clone();
    morph.frames = 3;
    morph.morpher = MorpherChoice::Diffusion(settings);
    harness.state_mut().execute(Command::SetMorphSettings(morph));
    harness.get_by_label("Morph now").click_accesskit();
    harness.run_steps(2);
    settle(&mut harness, std::time::Duration::from_secs(120));
    let app = harness.state();
    assert_eq!(morph_status(app), StageStatus::Done, "{:?}", app.messages);
    let result = app.slot::<MorphStage>().unwrap().result.clone().unwrap();
    assert_eq!((result.morpher.as_str(), result.views.len(), result.frame_count()), ("diffusion", 4, 3));
    assert_eq!(result.views[0].frames[0], app.slot::<ViewsStage>().unwrap().result.as_ref().unwrap().source.color[0]);

    // A folder that is not a model: a clear message, no panic, the old result kept.
    let mut morph = app.state.morph.clone();
    morph.morpher = MorpherChoice::Diffusion(srif_studio::pipeline::morph::diffusion::morpher::DiffusionSettings {
        model: dir.path().join("nothing"),
        ..Default::default()
    });
    harness.state_mut().execute(Command::SetMorphSettings(morph));
    harness.get_by_label("Morph now").click_accesskit();
    harness.run_steps(2);
    settle(&mut harness, std::time::Duration::from_secs(30));
    let app = harness.state();
    assert!(
        app.messages.iter().any(|(_, m)| m.contains("diffusion morpher") && m.contains("no 'unet/' folder")),
        "{:?}",
        app.messages
    );
    assert!(app.slot::<MorphStage>().unwrap().result.is_some());
}

//! A lost GPU device (driver reset, GPU removed; here `Device::destroy`, which wgpu reports
//! through the same device-lost callback) fails the stage that was using it with a message
//! naming the loss, never a panic; the next stage run makes a new device; the app turns its
//! viewport off, says why, and keeps working.

mod common;

use srif_studio::app::screenshot::{app_harness, settle};
use srif_studio::app::stage::{Stage, StageStatus};
use srif_studio::app::stages::views::ViewsStage;
use srif_studio::app::{AppOptions, StudioApp};
use srif_studio::geometry::io::{LoadOptions, load_mesh};
use srif_studio::geometry::transform::{CenterMode, NormalizedMesh};
use srif_studio::pipeline::views::{ViewsSettings, render_views};
use srif_studio::render::RenderError;
use std::path::Path;
use std::sync::atomic::AtomicBool;

fn teapot() -> srif_studio::geometry::Mesh {
    let mesh = load_mesh(
        &Path::new(env!("CARGO_MANIFEST_DIR")).join("assets/teapot_a.obj"),
        &LoadOptions { weld: true, weld_tolerance: 0.0 },
    )
    .expect("teapot")
    .mesh;
    NormalizedMesh::new(&mesh, CenterMode::BoundingBox).expect("normalise").mesh
}

#[test]
fn a_lost_device_fails_the_stage_and_a_new_device_renders() {
    let Some(ctx) = common::gpu() else { return };
    let mesh = teapot();
    let settings = ViewsSettings { views: 4, size: 32, ..Default::default() };
    let no = AtomicBool::new(false);
    assert!(ctx.lost_reason().is_none());
    render_views(&ctx, &mesh, &mesh, &settings, &mut |_, _| {}, &no).expect("renders before the loss");
    ctx.device.destroy();
    assert_eq!(ctx.lost_reason().as_deref(), Some("destroyed"), "wgpu reported the loss");
    let clone = ctx.clone();
    assert!(clone.lost_reason().is_some(), "every clone sees the loss");
    let err =
        render_views(&clone, &mesh, &mesh, &settings, &mut |_, _| {}, &no).expect_err("a lost device cannot render");
    assert!(err.to_string().contains("device was lost"), "{err}");
    let err =
        srif_studio::render::gpu_scope(&ctx, || Ok::<_, RenderError>(())).expect_err("a scope on a lost device fails");
    assert!(matches!(err, RenderError::DeviceLost(_)), "{err}");
    let fresh = ctx.working_or_new().expect("a new device");
    assert!(fresh.lost_reason().is_none());
    let r = render_views(&fresh, &mesh, &mesh, &settings, &mut |_, _| {}, &no).expect("the new device renders");
    assert_eq!(r.cameras.len(), 4);
}

#[test]
fn the_app_turns_its_viewport_off_after_a_device_loss_and_the_views_still_render() {
    if !common::have_gpu() {
        return;
    }
    let dir = tempfile::tempdir().expect("tempdir");
    let assets = Path::new(env!("CARGO_MANIFEST_DIR")).join("assets");
    let (src, tgt) = (dir.path().join("a.obj"), dir.path().join("b.obj"));
    std::fs::copy(assets.join("teapot_a.obj"), &src).expect("copy");
    std::fs::copy(assets.join("teapot_b.obj"), &tgt).expect("copy");
    let options = AppOptions {
        source: Some(src),
        target: Some(tgt),
        blocking_load: true,
        views: Some(ViewsSettings { views: 4, size: 32, ..Default::default() }),
        views_auto: Some(false),
        ..Default::default()
    };
    let mut harness = app_harness(options, 1000.0, 700.0);
    settle(&mut harness, std::time::Duration::from_secs(60));
    let views_status = |app: &StudioApp| app.slot::<ViewsStage>().unwrap().status(ViewsStage::current_key(&app.doc));
    let gpu = harness.state().gpu().expect("the viewport's device").clone();
    gpu.device.destroy();
    // wgpu reports the loss once the work already queued has finished: a few frames.
    let start = std::time::Instant::now();
    while harness.state().gpu().is_some() && start.elapsed() < std::time::Duration::from_secs(20) {
        harness.step();
        std::thread::sleep(std::time::Duration::from_millis(10));
    }
    harness.run_steps(2);
    let app = harness.state();
    assert!(app.gpu().is_none(), "the viewport is off");
    let said: Vec<&String> =
        app.doc.messages.iter().filter(|(error, m)| *error && m.contains("device was lost")).map(|(_, m)| m).collect();
    assert_eq!(said.len(), 1, "one message about the loss: {:?}", app.doc.messages);
    // The views stage still runs, on a new device of its own.
    harness.state_mut().update_views(true);
    settle(&mut harness, std::time::Duration::from_secs(60));
    let app = harness.state();
    assert_eq!(views_status(app), StageStatus::Done, "{:?}", app.doc.messages);
    assert_eq!(app.slot::<ViewsStage>().unwrap().result.as_ref().map(|r| r.cameras.len()), Some(4));
    // And the window still draws (the viewport says why it is off).
    harness.run_steps(2);
}

//! Headless screenshots of the whole app window: the app runs inside egui_kittest's
//! harness on a wgpu device of its own (lavapipe where there is no GPU), so no display is
//! needed.

use super::{AppOptions, StudioApp};
use egui_kittest::Harness;

/// Build a harness around the real app. `steps` frames run before the caller looks.
pub fn app_harness(options: AppOptions, width: f32, height: f32) -> Harness<'static, StudioApp> {
    let mut harness = Harness::builder()
        .with_size(egui::vec2(width, height))
        .with_pixels_per_point(1.0)
        .with_render_cursor(false)
        .with_max_steps(200)
        .wgpu()
        .build_eframe(move |cc| StudioApp::new(cc, options));
    harness.run_steps(4);
    harness
}

/// Render the app's window to an image, with the error messages the app showed meanwhile (a
/// file that did not load, a stage that failed), so a script can tell a partial picture.
pub fn screenshot_with_errors(
    options: AppOptions,
    width: f32,
    height: f32,
) -> Result<(image::RgbaImage, Vec<String>), String> {
    // egui_kittest panics when it finds no adapter: ask first, with the error that says why.
    crate::render::GpuContext::headless().map_err(|e| e.to_string())?;
    let mut harness = app_harness(options, width, height);
    // Long enough for a demo-sized splat fit or flow; the jobs themselves are bounded by their settings.
    settle(&mut harness, std::time::Duration::from_secs(900));
    harness.run_steps(3);
    let errors = harness.state().doc.messages.iter().filter(|(error, _)| *error).map(|(_, m)| m.clone()).collect();
    Ok((harness.render()?, errors))
}

/// Render the app's window to an image (the errors it showed are dropped).
pub fn screenshot(options: AppOptions, width: f32, height: f32) -> Result<image::RgbaImage, String> {
    screenshot_with_errors(options, width, height).map(|(image, _)| image)
}

/// Step the app until no background work is left (or `limit` passes).
pub fn settle(harness: &mut Harness<'static, StudioApp>, limit: std::time::Duration) {
    let start = std::time::Instant::now();
    while harness.state().is_busy() && start.elapsed() < limit {
        std::thread::sleep(std::time::Duration::from_millis(20));
        harness.step();
    }
    harness.run_steps(2);
}

//! `srif` with no subcommand: the desktop app in a window.

use anyhow::{Result, bail};
use srif_studio::app::{AppOptions, StudioApp};
use std::path::PathBuf;

pub fn run_app(
    source: Option<PathBuf>,
    target: Option<PathBuf>,
    restore: bool,
    session: Option<PathBuf>,
) -> Result<()> {
    if source.is_some() != target.is_some() {
        bail!("give both SRC and TGT, or neither for the demo pair");
    }
    let options = AppOptions { source, target, restore_state: restore, session, ..Default::default() };
    let native = eframe::NativeOptions {
        viewport: egui::ViewportBuilder::default()
            .with_inner_size([1400.0, 860.0])
            .with_title("SRIF Studio")
            .with_drag_and_drop(true),
        renderer: eframe::Renderer::Wgpu,
        ..Default::default()
    };
    eframe::run_native("SRIF Studio", native, Box::new(move |cc| Ok(Box::new(StudioApp::new(cc, options)))))
        .map_err(|e| anyhow::anyhow!("the window could not be opened: {e}"))
}

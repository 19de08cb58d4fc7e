//! The menu bar: File (inputs, sessions, alignment files, ground truth, exports) and View.

use crate::app::document::{Command, Document};
use crate::app::files::FilePurpose;
use crate::app::stages::morph::MorphStage;
use crate::app::state::Role;
use crate::app::view::{Layout, ViewShading};

pub(crate) fn menu_bar(ui: &mut egui::Ui, doc: &Document, out: &mut Vec<Command>) {
    egui::MenuBar::new().ui(ui, |ui| {
        ui.menu_button("File", |ui| {
            item(ui, out, "Open source...", Command::PickFile(FilePurpose::Open(Role::Source)));
            item(ui, out, "Open target...", Command::PickFile(FilePurpose::Open(Role::Target)));
            item(ui, out, "Open demo pair", Command::LoadDemoPair);
            item(ui, out, "Open session...", Command::PickFile(FilePurpose::OpenSession));
            let save_label = match &doc.session_dir {
                Some(d) => format!(
                    "Save session ({})",
                    d.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default()
                ),
                None => "Save session".to_string(),
            };
            if ui.add_enabled(doc.session_dir.is_some(), egui::Button::new(save_label)).clicked() {
                if let Some(d) = doc.session_dir.clone() {
                    out.push(Command::SaveSession { dir: d, quiet: false });
                }
                ui.close();
            }
            item(ui, out, "Save session as...", Command::PickFile(FilePurpose::SaveSessionAs));
            if ui
                .button("Run all into a folder...")
                .on_hover_text(
                    "Every stage with these settings through srif run's runner, into a run folder \
                     (a folder with a run continues it), then opened here",
                )
                .clicked()
            {
                out.push(Command::PickFile(FilePurpose::RunIntoFolder));
                ui.close();
            }
            ui.separator();
            item(ui, out, "Swap source and target", Command::SwapInputs);
            ui.separator();
            item(ui, out, "Save alignment...", Command::PickFile(FilePurpose::SaveAlignment));
            item(ui, out, "Load alignment...", Command::PickFile(FilePurpose::LoadAlignment));
            if ui
                .button("Load ground-truth map...")
                .on_hover_text("A file of target vertex indices, one per source vertex")
                .clicked()
            {
                out.push(Command::PickFile(FilePurpose::LoadGroundTruth));
                ui.close();
            }
            item(ui, out, "Import morph folder...", Command::PickFile(FilePurpose::ImportMorph));
            item(ui, out, "Import morph .npy...", Command::PickFile(FilePurpose::ImportMorphNpy));
            if ui.button("Export aligned target...").clicked() {
                out.push(Command::PickFile(FilePurpose::ExportTarget));
                ui.close();
            }
            let has_flow = doc.shown_source.is_some();
            ui.menu_button("Export", |ui| {
                for (label, purpose) in [
                    ("Deformed source at t (OBJ/PLY/GLB)...", FilePurpose::ExportDeformed),
                    ("Whole morph as glTF (GLB, morph targets + animation)...", FilePurpose::ExportMorphGlb),
                    ("t-sweep as animated GIF...", FilePurpose::ExportGif),
                    ("t-sweep as PNG frames (folder)...", FilePurpose::ExportPngSweep),
                    ("Correspondence maps at t (s2t + t2s)...", FilePurpose::ExportMaps),
                ] {
                    if ui.add_enabled(has_flow, egui::Button::new(label)).clicked() {
                        out.push(Command::PickFile(purpose));
                        ui.close();
                    }
                }
                if !has_flow {
                    ui.label("Train the flow (Pipeline panel) to export the morph.");
                }
                ui.separator();
                let has_morph = doc.slot::<MorphStage>().is_some_and(|m| m.result.is_some());
                for (label, purpose) in [
                    ("Morph frames as a morph folder...", FilePurpose::SaveMorph),
                    ("Morph frames as an SC-GS dataset...", FilePurpose::ExportScgs),
                ] {
                    if ui.add_enabled(has_morph, egui::Button::new(label)).clicked() {
                        out.push(Command::PickFile(purpose));
                        ui.close();
                    }
                }
            });
            ui.separator();
            if ui.button("Quit").clicked() {
                ui.ctx().send_viewport_cmd(egui::ViewportCommand::Close);
            }
        });
        ui.menu_button("View", |ui| {
            let mut view = doc.state.view;
            ui.radio_value(&mut view.layout, Layout::SideBySide, "Side by side");
            ui.radio_value(&mut view.layout, Layout::Overlay, "Overlay");
            ui.separator();
            for s in ViewShading::ALL {
                ui.radio_value(&mut view.shading, s, s.label());
            }
            ui.checkbox(&mut view.wireframe, "Wireframe");
            if view != doc.state.view {
                out.push(Command::SetView(view));
            }
            ui.separator();
            if ui.button("Fit to view").clicked() {
                let mut camera = doc.state.camera;
                camera.fit(glam::Vec3::ZERO, 1.0);
                out.push(Command::SetCamera(camera));
                ui.close();
            }
        });
    });
}

/// A menu entry that sends `command` and closes the menu.
fn item(ui: &mut egui::Ui, out: &mut Vec<Command>, label: &str, command: Command) {
    if ui.button(label).clicked() {
        out.push(command);
        ui.close();
    }
}

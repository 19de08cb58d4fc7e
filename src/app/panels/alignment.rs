//! The alignment panel: the target relative to the source in normalised space (sliders, snaps,
//! flips, translation, scale) and the automatic starting points.

use crate::app::document::{Command, Document};
use crate::geometry::transform::Alignment;

pub(crate) fn alignment_panel(ui: &mut egui::Ui, doc: &Document, out: &mut Vec<Command>) {
    ui.heading("Alignment");
    ui.label("Target relative to source (normalised space)");
    let mut edited = doc.state.alignment;
    let a = &mut edited;
    for (k, axis) in ["X", "Y", "Z"].iter().enumerate() {
        ui.horizontal(|ui| {
            ui.add(egui::Slider::new(&mut a.euler_deg[k], -180.0..=180.0).suffix("°").text(format!("Rotate {axis}")));
        });
    }
    ui.horizontal(|ui| {
        ui.label("90° snaps:");
        for (k, axis) in ["X", "Y", "Z"].iter().enumerate() {
            if ui.small_button(format!("{axis}-")).on_hover_text(format!("-90° about world {axis}")).clicked() {
                a.snap_quarter_turn(k, false);
            }
            if ui.small_button(format!("{axis}+")).on_hover_text(format!("+90° about world {axis}")).clicked() {
                a.snap_quarter_turn(k, true);
            }
        }
    });
    ui.horizontal(|ui| {
        ui.label("Flip:");
        ui.checkbox(&mut a.flip[0], "X");
        ui.checkbox(&mut a.flip[1], "Y");
        ui.checkbox(&mut a.flip[2], "Z");
    });
    ui.horizontal(|ui| {
        ui.label("Translate");
        for (k, axis) in ["x", "y", "z"].iter().enumerate() {
            let label = ui.label(*axis);
            ui.add(egui::DragValue::new(&mut a.translation[k]).speed(0.005).max_decimals(3)).labelled_by(label.id);
        }
    });
    ui.add(egui::Slider::new(&mut a.scale, 0.1..=10.0).logarithmic(true).text("Scale"));
    let mut auto = None;
    let ready = doc.source.is_some() && doc.target.is_some();
    ui.horizontal(|ui| {
        if ui.button("Reset").clicked() {
            *a = Alignment::default();
        }
        if ui
            .add_enabled(ready, egui::Button::new("Auto: PCA"))
            .on_hover_text("Match principal axes, best of four sign choices")
            .clicked()
        {
            auto = Some(false);
        }
        if ui
            .add_enabled(ready, egui::Button::new("Auto: ICP"))
            .on_hover_text("Iterative closest point from the current alignment")
            .clicked()
        {
            auto = Some(true);
        }
    });
    if edited != doc.state.alignment {
        out.push(Command::SetAlignment(edited));
    }
    if let Some(icp) = auto {
        out.push(Command::AutoAlign { icp });
    }
}

//! The inputs panel: what each loaded shape is, its warnings, and welding.

use crate::app::document::{Command, Document};
use crate::app::state::Role;
use crate::app::view::{SOURCE_TINT, TARGET_TINT};

pub(crate) fn inputs_panel(ui: &mut egui::Ui, doc: &Document, out: &mut Vec<Command>) {
    ui.heading("Inputs");
    for role in [Role::Source, Role::Target] {
        let tint = match role {
            Role::Source => SOURCE_TINT,
            Role::Target => TARGET_TINT,
        };
        let color = egui::Color32::from_rgb((tint[0] * 255.0) as u8, (tint[1] * 255.0) as u8, (tint[2] * 255.0) as u8);
        egui::CollapsingHeader::new(egui::RichText::new(role.label()).color(color).strong())
            .id_salt(role.label())
            .default_open(true)
            .show(ui, |ui| match doc.shape(role) {
                None => {
                    ui.label("not loaded");
                }
                Some(shape) => {
                    let r = &shape.loaded.report;
                    egui::Grid::new(format!("{}-grid", role.label())).num_columns(2).show(ui, |ui| {
                        ui.label("name");
                        ui.label(&shape.loaded.mesh.name);
                        ui.end_row();
                        ui.label("file");
                        ui.label(shape.loaded.path.file_name().and_then(|n| n.to_str()).unwrap_or("?"))
                            .on_hover_text(shape.loaded.path.display().to_string());
                        ui.end_row();
                        ui.label("format");
                        ui.label(shape.loaded.format.name());
                        ui.end_row();
                        ui.label("vertices");
                        ui.label(r.vertices.to_string());
                        ui.end_row();
                        ui.label("faces");
                        ui.label(r.faces.to_string());
                        ui.end_row();
                        ui.label("components");
                        ui.label(r.components.to_string());
                        ui.end_row();
                        ui.label("bbox");
                        let [a, b] = [r.bbox_min, r.bbox_max];
                        ui.label(format!("{:.3} {:.3} {:.3}\n{:.3} {:.3} {:.3}", a[0], a[1], a[2], b[0], b[1], b[2]));
                        ui.end_row();
                        ui.label("attributes");
                        let mut attrs = Vec::new();
                        for (has, name) in [
                            (r.has_normals, "normals"),
                            (r.has_uvs, "UVs"),
                            (r.has_colors, "colours"),
                            (r.has_texture, "texture"),
                        ] {
                            if has {
                                attrs.push(name);
                            }
                        }
                        ui.label(if attrs.is_empty() { "none".to_string() } else { attrs.join(", ") });
                        ui.end_row();
                    });
                    for w in &r.warnings {
                        ui.colored_label(egui::Color32::from_rgb(240, 190, 80), format!("! {w}"));
                    }
                }
            });
    }
    let mut weld = doc.state.weld;
    if ui
        .checkbox(&mut weld, "Weld duplicate vertices")
        .on_hover_text("Merge vertices at identical positions (reloads both inputs)")
        .changed()
    {
        out.push(Command::SetWeld(weld));
    }
}

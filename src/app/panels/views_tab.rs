//! The Views tab: stage 1's K source and target renders as thumbnails (click one to enlarge
//! it and move the 3D camera there), the render settings, progress and staleness.

use crate::app::document::{Command, Document};
use crate::app::files::FilePurpose;
use crate::app::stage::{Stage, StageSlot};
use crate::app::stages::views::ViewsStage;
use crate::pipeline::views::{HeightCode, ViewShading};

/// The tab's own state: the thumbnails' textures (made once per result) and the selection.
#[derive(Default)]
pub struct ViewsTabState {
    textures: Vec<[egui::TextureHandle; 2]>,
    /// The result generation the textures were made from.
    generation: u64,
    pub selected: Option<usize>,
}

impl ViewsTabState {
    /// Make textures for a new result.
    pub fn sync(&mut self, ctx: &egui::Context, views: &StageSlot<ViewsStage>) {
        if self.generation == views.generation {
            return;
        }
        self.generation = views.generation;
        let Some(result) = &views.result else {
            self.textures.clear();
            return;
        };
        let to_texture = |name: String, img: &image::RgbaImage| {
            let size = [img.width() as usize, img.height() as usize];
            ctx.load_texture(
                name,
                egui::ColorImage::from_rgba_unmultiplied(size, img.as_raw()),
                egui::TextureOptions::LINEAR,
            )
        };
        self.textures = (0..result.cameras.len())
            .map(|v| {
                let idx = result.cameras[v].index;
                [
                    to_texture(format!("src_view{idx:02}"), &result.source.color[v]),
                    to_texture(format!("tgt_view{idx:02}"), &result.target.color[v]),
                ]
            })
            .collect();
        if self.selected.is_some_and(|s| s >= result.cameras.len()) {
            self.selected = None;
        }
    }
}

/// The tab's contents.
pub(crate) fn views_tab(
    ui: &mut egui::Ui,
    doc: &Document,
    tab: &mut ViewsTabState,
    progress: Option<f32>,
    out: &mut Vec<Command>,
) {
    let Some(views) = doc.slot::<ViewsStage>() else {
        ui.label("The views stage is not registered.");
        return;
    };
    tab.sync(ui.ctx(), views);
    let stale = views.is_stale(ViewsStage::current_key(doc));
    let mut settings = doc.state.views;
    let mut auto = doc.state.views_auto;
    ui.horizontal_wrapped(|ui| {
        egui::ComboBox::from_label("views").selected_text(settings.views.to_string()).show_ui(ui, |ui| {
            for k in [4, 8, 16, 32] {
                ui.selectable_value(&mut settings.views, k, k.to_string());
            }
        });
        egui::ComboBox::from_label("pixels").selected_text(settings.size.to_string()).show_ui(ui, |ui| {
            for s in [128, 256, 512, 1024, 2048] {
                ui.selectable_value(&mut settings.size, s, s.to_string());
            }
        });
        ui.separator();
        ui.radio_value(&mut settings.shading, ViewShading::Lit, "Lit");
        ui.radio_value(&mut settings.shading, ViewShading::Unlit, "Unlit (exact code)");
        ui.separator();
        ui.radio_value(&mut settings.code, HeightCode::Paper, "Code /256 (paper)")
            .on_hover_text("d = floor(t * 65535), R = G = floor(d / 256), B = d mod 256");
        ui.radio_value(&mut settings.code, HeightCode::Reference, "Code /255 (reference)")
            .on_hover_text("The reference code divides by 255: R reaches 257 at the top and clamps to 255");
        ui.separator();
        ui.checkbox(&mut auto, "Auto re-render");
        if ui.button("Render now").clicked() {
            out.push(Command::RunStage(ViewsStage::ID));
        }
        if ui.add_enabled(views.result.is_some(), egui::Button::new("Save views...")).clicked() {
            out.push(Command::PickFile(FilePurpose::SaveViews));
        }
    });
    if settings != doc.state.views || auto != doc.state.views_auto {
        out.push(Command::SetViewsSettings { settings, auto });
    }
    if let Some(p) = progress {
        ui.add(egui::ProgressBar::new(p).show_percentage().text(format!("rendering views {:.0}%", p * 100.0)));
    } else if stale {
        ui.colored_label(
            egui::Color32::from_rgb(240, 190, 80),
            "Stale: the inputs or the alignment changed since these views were rendered.",
        );
    }
    let Some(result) = views.result.clone() else {
        ui.label("No views yet: load a source and a target.");
        return;
    };
    ui.label(format!(
        "{} cameras at {}x{} px, {:?} shading; top row source, bottom row target. Click a pair to enlarge and to move the 3D camera there.",
        result.cameras.len(),
        result.settings.size,
        result.settings.size,
        result.settings.shading
    ));
    let thumb = 104.0;
    let columns = ((ui.available_width() / (thumb + 22.0)).floor() as usize).max(1);
    egui::ScrollArea::vertical().auto_shrink([false, false]).show(ui, |ui| {
        egui::Grid::new("views-grid").spacing([6.0, 6.0]).show(ui, |ui| {
            for (v, cam) in result.cameras.iter().enumerate() {
                if v > 0 && v % columns == 0 {
                    ui.end_row();
                }
                let Some([src, tgt]) = tab.textures.get(v) else { continue };
                let selected = tab.selected == Some(v);
                let frame = egui::Frame::group(ui.style()).stroke(if selected {
                    egui::Stroke::new(2.0, egui::Color32::from_rgb(255, 215, 50))
                } else {
                    ui.visuals().widgets.noninteractive.bg_stroke
                });
                frame.show(ui, |ui| {
                    ui.vertical(|ui| {
                        ui.label(format!("camera {:02}", cam.index));
                        let hover = format!(
                            "camera {:02}: eye ({:.2}, {:.2}, {:.2})",
                            cam.index, cam.eye.x, cam.eye.y, cam.eye.z
                        );
                        for (which, tex) in [("source", src), ("target", tgt)] {
                            let name = format!("camera {:02} {which}", cam.index);
                            let r = ui
                                .add(egui::Image::new((tex.id(), egui::vec2(thumb, thumb))).sense(egui::Sense::click()))
                                .on_hover_text(&hover);
                            r.widget_info(|| egui::WidgetInfo::labeled(egui::Role::Button, true, &name));
                            if r.clicked() {
                                tab.selected = Some(v);
                                out.push(Command::GoToView(v));
                            }
                        }
                    });
                });
            }
        });
    });
    if let Some(v) = tab.selected
        && let (Some(cam), Some([src, tgt])) = (result.cameras.get(v), tab.textures.get(v))
    {
        let mut open = true;
        egui::Window::new(format!("Camera {:02}", cam.index)).open(&mut open).resizable(false).show(ui.ctx(), |ui| {
            ui.horizontal(|ui| {
                for (label, tex) in [("source", src), ("target", tgt)] {
                    ui.vertical(|ui| {
                        ui.label(label);
                        ui.image((tex.id(), egui::vec2(320.0, 320.0)));
                    });
                }
            });
            ui.label(format!(
                "eye ({:.3}, {:.3}, {:.3}), focal {:.1} px",
                cam.eye.x,
                cam.eye.y,
                cam.eye.z,
                cam.focal_px()
            ));
        });
        if !open {
            tab.selected = None;
        }
    }
}

//! The Views tab: stage 1 of the pipeline in the app. The K source and target renders as
//! thumbnails, re-rendered in the background whenever the inputs or the alignment change.

use crate::geometry::Mesh;
use crate::geometry::transform::Alignment;
use crate::pipeline::views::{HeightCode, ViewCamera, ViewShading, ViewsResult, ViewsSettings};
use glam::Vec3;
use std::sync::Arc;
use std::time::{Duration, Instant};

/// What a views result was rendered from; a result whose key differs from the current one is stale.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ViewsKey {
    pub source_generation: u64,
    pub target_generation: u64,
    pub alignment: Alignment,
    pub settings: ViewsSettings,
}

/// Wait this long after the last change before re-rendering (dragging a slider changes the
/// alignment every frame).
const DEBOUNCE: Duration = Duration::from_millis(400);

/// App-side state of the views stage.
pub struct ViewsStage {
    pub result: Option<Arc<ViewsResult>>,
    pub result_key: Option<ViewsKey>,
    textures: Vec<[egui::TextureHandle; 2]>,
    pub selected: Option<usize>,
    /// The key of the job in flight, with its id.
    pub running: Option<(u64, ViewsKey)>,
    pending: Option<(ViewsKey, Instant)>,
    /// Bumped when the camera set or selection changes, for the viewport's frustum mesh.
    pub cameras_generation: u64,
}

/// What the stage wants the app to do this frame.
pub enum ViewsAction {
    None,
    Start(ViewsKey),
    CancelRunning(u64),
}

impl Default for ViewsStage {
    fn default() -> Self {
        ViewsStage { result: None, result_key: None, textures: Vec::new(), selected: None, running: None, pending: None, cameras_generation: 1 }
    }
}

impl ViewsStage {
    pub fn is_stale(&self, current: Option<ViewsKey>) -> bool {
        self.result.is_some() && self.result_key != current
    }

    /// Decide whether to start, cancel or wait. `auto` re-renders on changes; `force` now.
    pub fn plan(&mut self, current: Option<ViewsKey>, auto: bool, force: bool, now: Instant) -> ViewsAction {
        let Some(current) = current else { return ViewsAction::None };
        if let Some((id, key)) = self.running {
            // An outdated job is cancelled; its replacement starts once it has stopped.
            return if key != current && (auto || force) { ViewsAction::CancelRunning(id) } else { ViewsAction::None };
        }
        if force {
            self.pending = None;
            return ViewsAction::Start(current);
        }
        if !auto || self.result_key == Some(current) {
            self.pending = None;
            return ViewsAction::None;
        }
        match self.pending {
            Some((key, since)) if key == current => {
                if now.duration_since(since) >= DEBOUNCE {
                    self.pending = None;
                    ViewsAction::Start(current)
                } else {
                    ViewsAction::None
                }
            }
            _ => {
                self.pending = Some((current, now));
                ViewsAction::None
            }
        }
    }

    pub fn is_waiting(&self) -> bool {
        self.pending.is_some()
    }

    /// Take a finished result and make its textures.
    pub fn accept(&mut self, ctx: &egui::Context, key: ViewsKey, result: ViewsResult) {
        let to_texture = |name: String, img: &image::RgbaImage| {
            let size = [img.width() as usize, img.height() as usize];
            ctx.load_texture(name, egui::ColorImage::from_rgba_unmultiplied(size, img.as_raw()), egui::TextureOptions::LINEAR)
        };
        self.textures = (0..result.cameras.len())
            .map(|v| {
                let idx = result.cameras[v].index;
                [to_texture(format!("src_view{idx:02}"), &result.source.color[v]), to_texture(format!("tgt_view{idx:02}"), &result.target.color[v])]
            })
            .collect();
        if self.selected.is_some_and(|s| s >= result.cameras.len()) {
            self.selected = None;
        }
        self.result = Some(Arc::new(result));
        self.result_key = Some(key);
        self.cameras_generation += 1;
    }

    pub fn cameras(&self) -> &[ViewCamera] {
        self.result.as_ref().map_or(&[], |r| &r.cameras)
    }
}

/// A mesh of small pyramids, one per camera (apex at the eye), for drawing the camera set in
/// the 3D viewport. The selected one is yellow.
pub fn frustum_mesh(cameras: &[ViewCamera], selected: Option<usize>) -> Mesh {
    let mut m = Mesh { name: "cameras".into(), ..Default::default() };
    let mut colors = Vec::new();
    let length = 0.6f32;
    for (i, cam) in cameras.iter().enumerate() {
        let world = cam.world_from_camera_gl();
        let (right, up, forward) = (world.x_axis.truncate(), world.y_axis.truncate(), -world.z_axis.truncate());
        let half_h = length * (0.5 * cam.fov_y_deg.to_radians()).tan();
        let half_w = half_h * cam.width as f32 / cam.height as f32;
        let base = cam.eye + forward * length;
        let base_index = m.positions.len() as u32;
        m.positions.push(cam.eye);
        for (sx, sy) in [(-1.0, -1.0), (1.0, -1.0), (1.0, 1.0), (-1.0, 1.0)] {
            m.positions.push(base + right * (sx * half_w) + up * (sy * half_h));
        }
        for k in 0..4u32 {
            m.faces.push([base_index, base_index + 1 + k, base_index + 1 + (k + 1) % 4]);
        }
        m.faces.push([base_index + 1, base_index + 2, base_index + 3]);
        m.faces.push([base_index + 1, base_index + 3, base_index + 4]);
        let c = if selected == Some(i) { [1.0, 0.85, 0.2] } else { [0.75, 0.78, 0.85] };
        colors.extend(std::iter::repeat_n(c, 5));
    }
    m.normals = Some(vec![Vec3::Z; m.positions.len()]);
    m.colors = Some(colors);
    m
}

/// What the user did in the tab.
#[derive(Default)]
pub struct TabResponse {
    pub render_now: bool,
    pub save: bool,
    /// A thumbnail was clicked: move the 3D camera to this view.
    pub go_to_view: Option<usize>,
}

/// The tab's contents.
pub fn views_tab_ui(ui: &mut egui::Ui, stage: &mut ViewsStage, settings: &mut ViewsSettings, auto: &mut bool, stale: bool, progress: Option<f32>) -> TabResponse {
    let mut response = TabResponse::default();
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
        ui.checkbox(auto, "Auto re-render");
        if ui.button("Render now").clicked() {
            response.render_now = true;
        }
        if ui.add_enabled(stage.result.is_some(), egui::Button::new("Save views...")).clicked() {
            response.save = true;
        }
    });
    if let Some(p) = progress {
        ui.add(egui::ProgressBar::new(p).show_percentage().text(format!("rendering views {:.0}%", p * 100.0)));
    } else if stale {
        ui.colored_label(egui::Color32::from_rgb(240, 190, 80), "Stale: the inputs or the alignment changed since these views were rendered.");
    }
    let Some(result) = stage.result.clone() else {
        ui.label("No views yet: load a source and a target.");
        return response;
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
                let Some([src, tgt]) = stage.textures.get(v) else { continue };
                let selected = stage.selected == Some(v);
                let frame = egui::Frame::group(ui.style()).stroke(if selected {
                    egui::Stroke::new(2.0, egui::Color32::from_rgb(255, 215, 50))
                } else {
                    ui.visuals().widgets.noninteractive.bg_stroke
                });
                frame.show(ui, |ui| {
                    ui.vertical(|ui| {
                        ui.label(format!("camera {:02}", cam.index));
                        let hover = format!("camera {:02}: eye ({:.2}, {:.2}, {:.2})", cam.index, cam.eye.x, cam.eye.y, cam.eye.z);
                        for (which, tex) in [("source", src), ("target", tgt)] {
                            let name = format!("camera {:02} {which}", cam.index);
                            let r = ui.add(egui::Image::new((tex.id(), egui::vec2(thumb, thumb))).sense(egui::Sense::click())).on_hover_text(&hover);
                            r.widget_info(|| egui::WidgetInfo::labeled(egui::Role::Button, true, &name));
                            if r.clicked() {
                                stage.selected = Some(v);
                                stage.cameras_generation += 1;
                                response.go_to_view = Some(v);
                            }
                        }
                    });
                });
            }
        });
    });
    if let Some(v) = stage.selected
        && let (Some(cam), Some([src, tgt])) = (result.cameras.get(v), stage.textures.get(v))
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
            ui.label(format!("eye ({:.3}, {:.3}, {:.3}), focal {:.1} px", cam.eye.x, cam.eye.y, cam.eye.z, cam.focal_px()));
        });
        if !open {
            stage.selected = None;
            stage.cameras_generation += 1;
        }
    }
    response
}

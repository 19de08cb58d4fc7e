//! The 3D view: its toolbar, camera control (orbit, pan, zoom, fit), picking, and the scene
//! rendered offscreen by the viewport and composited as textures with captions and colour bars.

use crate::app::document::{Command, Document};
use crate::app::stages::flow::FlowStage;
use crate::app::stages::splats::SplatsStage;
use crate::app::stages::views::{ViewsStage, cameras, frustum_mesh};
use crate::app::transfer::TransferDisplay;
use crate::app::viewport::{Layout, SceneKey, Surface, ViewShading, Viewport, error_color, turbo};
use std::sync::Arc;

/// The 3D view's own state.
#[derive(Default)]
pub struct ViewportUi {
    /// Where the view was last laid out (window coordinates).
    pub rect: Option<egui::Rect>,
    /// A click to apply once the flow is there (start-up option, screenshots).
    pub pending_click: Option<(f32, f32)>,
    /// Why there is no viewport.
    pub gpu_error: Option<String>,
    /// The document's pose generation last uploaded.
    pose_generation: u64,
}

/// The pick command for a click at window position `pos` on a viewport laid out at `rect`.
pub(crate) fn pick_command(doc: &Document, pos: egui::Pos2, rect: egui::Rect) -> Command {
    let side = doc.state.view.layout == Layout::SideBySide;
    let pane_w = if side { rect.width() / 2.0 } else { rect.width() };
    let right_pane = side && pos.x >= rect.min.x + pane_w;
    let pane_min = egui::pos2(if right_pane { rect.min.x + pane_w } else { rect.min.x }, rect.min.y);
    let ndc =
        glam::Vec2::new(2.0 * (pos.x - pane_min.x) / pane_w - 1.0, 1.0 - 2.0 * (pos.y - pane_min.y) / rect.height());
    Command::Pick { ndc, aspect: pane_w / rect.height().max(1.0), right_pane }
}

pub(crate) fn view_toolbar(ui: &mut egui::Ui, doc: &Document, out: &mut Vec<Command>) {
    let mut view = doc.state.view;
    let mut camera = doc.state.camera;
    let mut show_cameras = doc.state.show_cameras;
    ui.horizontal_wrapped(|ui| {
        ui.selectable_value(&mut view.layout, Layout::SideBySide, "Side by side");
        ui.selectable_value(&mut view.layout, Layout::Overlay, "Overlay");
        ui.separator();
        egui::ComboBox::from_label("Shading").selected_text(view.shading.label()).show_ui(ui, |ui| {
            for s in ViewShading::ALL {
                ui.selectable_value(&mut view.shading, s, s.label());
            }
        });
        ui.checkbox(&mut view.wireframe, "Wireframe");
        if view.layout == Layout::Overlay {
            ui.add(egui::Slider::new(&mut view.target_opacity, 0.05..=1.0).text("Target opacity"));
        }
        let has_cameras = !cameras(doc).is_empty();
        let toggled = ui
            .add_enabled(has_cameras, egui::Checkbox::new(&mut show_cameras, "Cameras"))
            .on_hover_text("Draw the views stage's camera frustums")
            .changed();
        if toggled {
            out.push(Command::SetShowCameras(show_cameras));
        }
        if ui.button("Fit").clicked() {
            let radius = if show_cameras && has_cameras { 3.9 } else { 1.0 };
            camera.fit(glam::Vec3::ZERO, radius);
        }
    });
    if view != doc.state.view {
        out.push(Command::SetView(view));
    }
    if camera != doc.state.camera {
        out.push(Command::SetCamera(camera));
    }
}

pub(crate) fn viewport_panel(
    ui: &mut egui::Ui,
    doc: &Document,
    display: Option<Arc<TransferDisplay>>,
    vp: Option<&mut Viewport>,
    state: &mut ViewportUi,
    selected_view: Option<usize>,
    out: &mut Vec<Command>,
) {
    let mut camera = doc.state.camera;
    let rect = ui.available_rect_before_wrap();
    let response = ui.allocate_rect(rect, egui::Sense::click_and_drag());
    state.rect = Some(rect);
    // Camera: left-drag orbits, right/middle-drag (or shift) pans, scroll zooms, double-click fits.
    let shift = ui.input(|i| i.modifiers.shift);
    if response.dragged_by(egui::PointerButton::Primary) && !shift {
        let d = response.drag_delta();
        camera.orbit(d.x, d.y);
    } else if response.dragged_by(egui::PointerButton::Secondary)
        || response.dragged_by(egui::PointerButton::Middle)
        || (response.dragged_by(egui::PointerButton::Primary) && shift)
    {
        let d = response.drag_delta();
        camera.pan(d.x, d.y, rect.height());
    }
    if response.hovered() {
        let scroll = ui.input(|i| i.smooth_scroll_delta.y);
        if scroll != 0.0 {
            camera.zoom((-scroll * 0.002).exp());
        }
    }
    if response.double_clicked() {
        camera.fit(glam::Vec3::ZERO, 1.0);
    } else if response.clicked()
        && let Some(pos) = response.interact_pointer_pos()
    {
        out.push(pick_command(doc, pos, rect));
    }
    if let Some((x, y)) = state.pending_click
        && doc.slot::<FlowStage>().is_some_and(|f| f.finished)
    {
        state.pending_click = None;
        out.push(pick_command(doc, egui::pos2(x, y), rect));
    }
    if camera != doc.state.camera {
        out.push(Command::SetCamera(camera));
    }
    let painter = ui.painter_at(rect);
    painter.rect_filled(rect, 0.0, egui::Color32::from_rgb(14, 15, 19));
    let height_range = doc.height_range();
    let Some(vp) = vp else {
        let msg = state.gpu_error.clone().unwrap_or_default();
        painter.text(
            rect.center(),
            egui::Align2::CENTER_CENTER,
            msg,
            egui::FontId::proportional(16.0),
            egui::Color32::LIGHT_RED,
        );
        return;
    };
    let mut upload_errors = Vec::new();
    let display_key = doc.transfer_display_key();
    match &display {
        Some(d) => {
            for (is_source, mesh) in [(true, &d.source), (false, &d.target)] {
                if let Err(e) = vp.sync_mesh(is_source, display_key, Some(mesh)) {
                    upload_errors.push(e.to_string());
                }
            }
        }
        None => {
            for (is_source, shape) in [(true, doc.source.as_ref()), (false, doc.target.as_ref())] {
                if let Err(e) =
                    vp.sync_mesh(is_source, shape.map_or(0, |s| s.generation), shape.map(|s| &s.normalized.mesh))
                {
                    upload_errors.push(e.to_string());
                }
            }
        }
    }
    if let Err(e) = vp.sync_texture(display_key, display.as_ref().and_then(|d| d.texture.as_ref())) {
        upload_errors.push(e.to_string());
    }
    // Markers: the last pick and its match, every landmark pair, and a landmark waiting for its
    // target (source side only).
    let markers_generation = match (&doc.source, &doc.target) {
        (Some(s), Some(t)) => {
            let source_at = |i: usize| {
                doc.shown_source.as_ref().and_then(|v| v.get(i)).or_else(|| s.normalized.mesh.positions.get(i)).copied()
            };
            let target_at = |j: usize| t.normalized.mesh.positions.get(j).copied();
            let mut on_source = Vec::new();
            let mut on_target = Vec::new();
            let pairs = doc
                .picked
                .map(|p| (p.source_vertex, p.target_vertex))
                .into_iter()
                .chain(doc.valid_landmarks().into_iter().map(|l| (l.source, l.target)));
            for (i, j) in pairs {
                if let (Some(a), Some(b)) = (source_at(i), target_at(j)) {
                    on_source.push(a);
                    on_target.push(b);
                }
            }
            if let Some(a) = doc.pending_landmark.and_then(source_at) {
                on_source.push(a);
            }
            if on_source.is_empty() && on_target.is_empty() {
                0
            } else {
                // Changes with the marked vertices and with the pose the source markers sit on.
                use std::hash::{Hash, Hasher};
                let mut h = std::collections::hash_map::DefaultHasher::new();
                for p in on_source.iter().chain(&on_target) {
                    p.to_array().map(f32::to_bits).hash(&mut h);
                }
                on_source.len().hash(&mut h);
                let g = h.finish() | 1;
                if let Err(e) = vp.sync_markers(g, Some((&on_source, &on_target))) {
                    upload_errors.push(e.to_string());
                }
                g
            }
        }
        _ => 0,
    };
    if state.pose_generation != doc.pose_generation {
        state.pose_generation = doc.pose_generation;
        vp.invalidate_source_pose();
    }
    if let (Some(pts), Some(s)) = (&doc.shown_source, &doc.source) {
        vp.pose_source(pts, &s.normalized.mesh.faces);
    }
    let views_generation = doc.slot::<ViewsStage>().map_or(0, |v| v.generation);
    let cameras_generation = if doc.state.show_cameras && !cameras(doc).is_empty() {
        // Changes with the camera set and with the selection.
        views_generation * 1024 + selected_view.map_or(0, |s| s as u64 + 1)
    } else {
        0
    };
    if cameras_generation != 0 {
        let mesh = frustum_mesh(cameras(doc), selected_view);
        if let Err(e) = vp.sync_cameras(cameras_generation, Some(&mesh)) {
            upload_errors.push(e.to_string());
        }
    } else if let Err(e) = vp.sync_cameras(0, None) {
        upload_errors.push(e.to_string());
    }
    // On the Splats tab the source pane shows stage 3's Gaussians at the timeline's t (live
    // while the fit runs); the target pane stays the target.
    let splats = doc.slot::<SplatsStage>();
    let splats_generation = match (doc.state.tab, splats.and_then(|s| s.model())) {
        (crate::app::state::CentralTab::Splats, Some(model)) => {
            let generation = splats.map_or(0, |s| s.generation);
            let g = 1 + (generation << 32) + doc.state.timeline.t.to_bits() as u64 % (1 << 31);
            vp.sync_splats(g, || {
                let splats = model.splats(Some(doc.state.timeline.t)).0;
                splats
                    .iter()
                    .map(|s| {
                        crate::render::splats::DrawSplat::from_axes(s.mean, s.scale, s.rotation, s.opacity, s.color)
                    })
                    .collect()
            });
            g
        }
        _ => 0,
    };
    let ppp = ui.ctx().pixels_per_point();
    let panes = if doc.state.view.layout == Layout::SideBySide { 2.0 } else { 1.0 };
    let pane_w = rect.width() / panes;
    let size_px =
        [((pane_w * ppp).round() as u32).clamp(1, 4096), ((rect.height() * ppp).round() as u32).clamp(1, 4096)];
    let key = SceneKey {
        camera,
        target_from_model: glam::Mat4::from(doc.state.alignment.to_affine()),
        settings: doc.state.view,
        source_generation: doc.source.as_ref().map_or(0, |s| s.generation),
        target_generation: doc.target.as_ref().map_or(0, |s| s.generation),
        size_px,
        height_range,
        cameras_generation,
        surface: display.as_ref().map_or(Surface::Role, |d| d.surface),
        texture_generation: display_key,
        markers_generation,
        splats_generation,
    };
    match vp.frame(key) {
        Ok(textures) => {
            let uv = egui::Rect::from_min_max(egui::pos2(0.0, 0.0), egui::pos2(1.0, 1.0));
            for (i, tex) in textures.iter().enumerate() {
                let pane = egui::Rect::from_min_size(
                    rect.min + egui::vec2(i as f32 * pane_w, 0.0),
                    egui::vec2(pane_w, rect.height()),
                );
                painter.image(*tex, pane, uv, egui::Color32::WHITE);
            }
            let caption = egui::FontId::proportional(14.0);
            let grey = egui::Color32::from_gray(200);
            let (source_caption, target_caption) = match &display {
                Some(d) => (d.source_caption.as_str(), d.target_caption.as_str()),
                None => ("Source", "Target (aligned)"),
            };
            if doc.state.view.layout == Layout::SideBySide {
                painter.text(
                    rect.min + egui::vec2(10.0, 8.0),
                    egui::Align2::LEFT_TOP,
                    source_caption,
                    caption.clone(),
                    grey,
                );
                painter.text(
                    rect.min + egui::vec2(pane_w + 10.0, 8.0),
                    egui::Align2::LEFT_TOP,
                    target_caption,
                    caption.clone(),
                    grey,
                );
                painter.vline(
                    rect.min.x + pane_w,
                    rect.y_range(),
                    egui::Stroke::new(1.0, egui::Color32::from_gray(60)),
                );
            } else {
                painter.text(
                    rect.min + egui::vec2(10.0, 8.0),
                    egui::Align2::LEFT_TOP,
                    "Source + target (overlay)",
                    caption.clone(),
                    grey,
                );
            }
            if doc.state.view.shading == ViewShading::Height {
                color_bar(&painter, rect, height_range, "z", turbo);
            }
            if let Some(max) = display.as_ref().and_then(|d| d.error_max) {
                color_bar(&painter, rect, (0.0, max), "err", error_color);
            }
        }
        Err(e) => upload_errors.push(e.to_string()),
    }
    for e in upload_errors {
        painter.text(
            rect.center(),
            egui::Align2::CENTER_CENTER,
            &e,
            egui::FontId::proportional(14.0),
            egui::Color32::LIGHT_RED,
        );
    }
}

/// A vertical turbo colour bar with the z range, at the viewport's right edge.
fn color_bar(
    painter: &egui::Painter,
    rect: egui::Rect,
    (lo, hi): (f32, f32),
    quantity: &str,
    map: fn(f32) -> egui::Color32,
) {
    let bar = egui::Rect::from_min_size(
        egui::pos2(rect.max.x - 38.0, rect.min.y + 40.0),
        egui::vec2(14.0, (rect.height() - 80.0).max(20.0)),
    );
    let mut mesh = egui::Mesh::default();
    let steps = 32;
    for i in 0..=steps {
        let t = i as f32 / steps as f32;
        let y = bar.max.y - t * bar.height();
        let c = map(t);
        mesh.colored_vertex(egui::pos2(bar.min.x, y), c);
        mesh.colored_vertex(egui::pos2(bar.max.x, y), c);
        if i > 0 {
            let k = (2 * i) as u32;
            mesh.add_triangle(k - 2, k - 1, k);
            mesh.add_triangle(k - 1, k + 1, k);
        }
    }
    painter.add(egui::Shape::mesh(mesh));
    let font = egui::FontId::monospace(11.0);
    let c = egui::Color32::from_gray(210);
    painter.text(
        bar.center_top() - egui::vec2(8.0, 4.0),
        egui::Align2::CENTER_BOTTOM,
        format!("{quantity} {hi:.2}"),
        font.clone(),
        c,
    );
    painter.text(
        bar.center_bottom() + egui::vec2(-8.0, 4.0),
        egui::Align2::CENTER_TOP,
        format!("{quantity} {lo:.2}"),
        font,
        c,
    );
}

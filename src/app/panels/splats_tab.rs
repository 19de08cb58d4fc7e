//! The Splats tab: stage 3's Gaussians from one of the morph's cameras at the timeline's t,
//! beside the morph frame they were fitted to, with that frame's extracted surface cloud drawn
//! over them; live while the fit runs (the trainer streams snapshots). The stage's settings,
//! run and progress, and the fit's PSNR for the view and frame shown.

use crate::app::document::{Command, Document};
use crate::app::stage::Stage;
use crate::app::stages::morph::MorphStage;
use crate::app::stages::splats::SplatsStage;
use crate::pipeline::splats::raster::{RasterCamera, RasterSettings};
use crate::pipeline::splats::render_image;

#[derive(Default)]
pub struct SplatsTabState {
    /// Index into the morph's views.
    pub view: usize,
    pub show_cloud: bool,
    splat_texture: Option<egui::TextureHandle>,
    morph_texture: Option<egui::TextureHandle>,
    /// (splat generation, t bits, view) the textures were made for.
    made_for: Option<(u64, u32, usize, u64)>,
}

fn texture(
    ctx: &egui::Context,
    slot: &mut Option<egui::TextureHandle>,
    name: &str,
    img: &image::RgbaImage,
) -> egui::TextureId {
    let color = egui::ColorImage::from_rgba_unmultiplied([img.width() as usize, img.height() as usize], img.as_raw());
    match slot {
        Some(t) => {
            t.set(color, egui::TextureOptions::LINEAR);
            t.id()
        }
        None => {
            let t = ctx.load_texture(name, color, egui::TextureOptions::LINEAR);
            let id = t.id();
            *slot = Some(t);
            id
        }
    }
}

pub(crate) fn splats_tab(
    ui: &mut egui::Ui,
    doc: &Document,
    tab: &mut SplatsTabState,
    progress: Option<f32>,
    out: &mut Vec<Command>,
) {
    let (Some(splats), Some(morph_slot)) = (doc.slot::<SplatsStage>(), doc.slot::<MorphStage>()) else {
        ui.label("The splats stage is not registered.");
        return;
    };
    let mut settings = doc.state.splats.clone();
    let mut extract = doc.state.splat_extract.clone();
    ui.horizontal_wrapped(|ui| {
        super::settings::edit_settings_row(ui, &mut settings);
        super::settings::edit_settings_row(ui, &mut extract);
        ui.separator();
        let running = splats.running.is_some();
        if ui.add_enabled(!running, egui::Button::new("Fit splats")).clicked() {
            out.push(Command::RunStage(SplatsStage::ID));
        }
        if ui.add_enabled(running, egui::Button::new("Stop fit")).clicked() {
            out.push(Command::CancelStage(SplatsStage::ID));
        }
        ui.checkbox(&mut tab.show_cloud, "Surface cloud");
        use crate::pipeline::splats::train::DeviceChoice;
        let mut device = doc.state.splat_device;
        egui::ComboBox::from_id_salt("splat-device")
            .selected_text(match device {
                DeviceChoice::Cpu => "CPU",
                DeviceChoice::Gpu => "GPU",
                DeviceChoice::Auto => "auto",
            })
            .show_ui(ui, |ui| {
                ui.selectable_value(&mut device, DeviceChoice::Cpu, "CPU").on_hover_text("The reference rasteriser");
                ui.selectable_value(&mut device, DeviceChoice::Gpu, "GPU")
                    .on_hover_text("Compute shaders on the app's wgpu device, whatever it is");
                ui.selectable_value(&mut device, DeviceChoice::Auto, "auto")
                    .on_hover_text("The GPU when the adapter is a real one, the CPU on a software one");
            })
            .response
            .on_hover_text("Where the fit rasterises");
        if device != doc.state.splat_device {
            out.push(Command::SetSplatDevice(device));
        }
    });
    if settings != doc.state.splats {
        out.push(Command::SetSplatSettings(settings));
    }
    if extract != doc.state.splat_extract {
        out.push(Command::SetSplatExtract(extract));
    }
    if let Some(p) = progress {
        let text = splats
            .progress
            .as_ref()
            .and_then(SplatsStage::progress_text)
            .unwrap_or_else(|| format!("{:.0}%", p * 100.0));
        ui.add(egui::ProgressBar::new(p).text(text));
    } else if splats.is_stale(SplatsStage::current_key(doc)) {
        ui.colored_label(
            egui::Color32::from_rgb(240, 190, 80),
            "Stale: the morph or the splat settings changed since this fit.",
        );
    }
    let Some(morph) = morph_slot.result.clone() else {
        ui.label("No morph yet: the splats are fitted to the morph's frames (Morph tab).");
        return;
    };
    let Some(model) = splats.model() else {
        ui.label("No splats yet: Fit splats (or Run splats in the pipeline panel).");
        return;
    };
    if tab.view >= morph.views.len() {
        tab.view = 0;
    }
    egui::ComboBox::from_label("camera")
        .selected_text(format!("camera {:02}", morph.views[tab.view].camera.index))
        .show_ui(ui, |ui| {
            for (v, view) in morph.views.iter().enumerate() {
                ui.selectable_value(&mut tab.view, v, format!("camera {:02}", view.camera.index));
            }
        });
    let t = doc.state.timeline.t;
    let frame = morph.nearest_frame(t);
    let size = splats
        .result
        .as_ref()
        .map_or(doc.state.splats.size, |r| r.cameras.first().map_or(doc.state.splats.size, |c| c.width));
    let cam = RasterCamera::from_view(&morph.views[tab.view].camera, size, size);
    let key = (splats.generation, t.to_bits(), tab.view, morph_slot.generation);
    if tab.made_for != Some(key) || tab.splat_texture.is_none() {
        tab.made_for = Some(key);
        let (splats, _) = model.splats(Some(t));
        let img = render_image(&cam, &splats, &RasterSettings::default());
        // Shown on black like the frames.
        let flat = image::RgbaImage::from_fn(img.width(), img.height(), |x, y| {
            let p = img.get_pixel(x, y).0;
            image::Rgba([p[0], p[1], p[2], 255])
        });
        texture(ui.ctx(), &mut tab.splat_texture, "splats_render", &flat);
        texture(ui.ctx(), &mut tab.morph_texture, "splats_morph_frame", &morph.views[tab.view].frames[frame]);
    }
    let psnr = splats.result.as_ref().and_then(|r| r.psnr.get(tab.view)?.get(frame).copied());
    ui.label(format!(
        "t = {t:.2}: frame {frame} of {} · {} Gaussians, {} nodes{}",
        morph.frame_count(),
        model.len(),
        model.nodes.len(),
        psnr.map(|p| format!(" · PSNR {p:.1} dB at this view and frame")).unwrap_or_default()
    ));
    let side = ((ui.available_width() - 24.0) / 2.0).clamp(96.0, 512.0);
    ui.horizontal(|ui| {
        for (title, tex) in [("Morph frame", &tab.morph_texture), ("Splats", &tab.splat_texture)] {
            let Some(tex) = tex else { continue };
            ui.vertical(|ui| {
                ui.label(title);
                let r = ui.image((tex.id(), egui::vec2(side, side)));
                let name = format!("{} at t", title.to_lowercase());
                r.widget_info(|| egui::WidgetInfo::labeled(egui::Role::Image, true, &name));
                if title == "Splats"
                    && tab.show_cloud
                    && let Some(result) = &splats.result
                    && let Some(cloud) = result.clouds.get(frame)
                {
                    let painter = ui.painter_at(r.rect);
                    let scale = side / size as f32;
                    for (u, v) in cloud.iter().filter_map(|&p| cam.project(p)) {
                        painter.circle_filled(
                            r.rect.min + egui::vec2(u * scale, v * scale),
                            1.2,
                            egui::Color32::from_rgb(80, 230, 255),
                        );
                    }
                }
            });
        }
    });
    if let Some(r) = &splats.result
        && let Some(c) = r.counts.get(frame)
    {
        ui.label(format!(
            "cloud of frame {frame}: {} unprojected -> {} inside the other views' masks -> {} voxels -> {} inliers -> {} points",
            c.unprojected, c.inside_masks, c.voxels, c.inliers, c.sampled
        ));
    }
}

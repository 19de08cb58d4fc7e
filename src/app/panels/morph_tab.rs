//! The Morph tab: stage 2's K views at the timeline's t (the nearest frame, or a blend of the
//! two neighbouring frames), hover for the camera and frame, click a view for its filmstrip of
//! all F frames (and to move the 3D camera there); the stage's settings, run and progress.

use crate::app::document::{Command, Document};
use crate::app::files::FilePurpose;
use crate::app::stage::{Stage, StageSlot};
use crate::app::stages::morph::{MorphStage, MorpherChoice};
use crate::app::stages::views::ViewsStage;
use crate::pipeline::morph::MorphResult;
use crate::pipeline::morph::classical::{Blend, ClassicalMorpher};
use crate::pipeline::morph::consistency::Multiview;
use crate::pipeline::morph::diffusion::morpher::DiffusionSettings;
use crate::pipeline::morph::diffusion::scheduler::Sampler;

/// The tab's own state: textures per view and frame (made once per result), the blended
/// textures for the current t, the selection.
#[derive(Default)]
pub struct MorphTabState {
    generation: u64,
    frames: Vec<Vec<egui::TextureHandle>>,
    blended: Vec<egui::TextureHandle>,
    blended_at: Option<(u64, u32)>,
    /// Show a blend of the two frames around t instead of the nearest one.
    pub blend: bool,
    pub selected: Option<usize>,
}

/// Which frames (and weight of the second) show at `t`.
fn frames_at(result: &MorphResult, t: f32, blend: bool) -> (usize, usize, f32) {
    if !blend {
        let j = result.nearest_frame(t);
        return (j, j, 0.0);
    }
    let a = &result.alphas;
    let k = a.iter().rposition(|&x| x <= t).unwrap_or(0).min(a.len().saturating_sub(2));
    let span = (a[k + 1] - a[k]).max(1e-6);
    (k, k + 1, ((t - a[k]) / span).clamp(0.0, 1.0))
}

impl MorphTabState {
    fn sync(&mut self, ctx: &egui::Context, morph: &StageSlot<MorphStage>) {
        if self.generation == morph.generation {
            return;
        }
        self.generation = morph.generation;
        self.blended_at = None;
        self.blended.clear();
        let Some(result) = &morph.result else {
            self.frames.clear();
            return;
        };
        self.frames = result
            .views
            .iter()
            .map(|v| {
                v.frames
                    .iter()
                    .enumerate()
                    .map(|(j, img)| {
                        let size = [img.width() as usize, img.height() as usize];
                        ctx.load_texture(
                            format!("morph_view{:02}_frame{j:02}", v.camera.index),
                            egui::ColorImage::from_rgba_unmultiplied(size, img.as_raw()),
                            egui::TextureOptions::LINEAR,
                        )
                    })
                    .collect()
            })
            .collect();
        if self.selected.is_some_and(|s| s >= result.views.len()) {
            self.selected = None;
        }
    }

    /// The blended images at t (made when t or the result changes).
    fn blend_textures(&mut self, ctx: &egui::Context, result: &MorphResult, t: f32) {
        let key = (self.generation, t.to_bits());
        if self.blended_at == Some(key) {
            return;
        }
        self.blended_at = Some(key);
        let (a, b, w) = frames_at(result, t, true);
        let images: Vec<(usize, egui::ColorImage)> = result
            .views
            .iter()
            .map(|v| {
                let (fa, fb) = (&v.frames[a], &v.frames[b]);
                let img = image::RgbaImage::from_fn(fa.width(), fa.height(), |x, y| {
                    let (p, q) = (fa.get_pixel(x, y).0, fb.get_pixel(x, y).0);
                    image::Rgba([0, 1, 2, 3].map(|k| ((1.0 - w) * p[k] as f32 + w * q[k] as f32).round() as u8))
                });
                (
                    v.camera.index,
                    egui::ColorImage::from_rgba_unmultiplied(
                        [img.width() as usize, img.height() as usize],
                        img.as_raw(),
                    ),
                )
            })
            .collect();
        // Scrubbing changes t every frame: refill the textures there are rather than make new ones.
        if self.blended.len() == images.len() {
            for (tex, (_, img)) in self.blended.iter_mut().zip(images) {
                tex.set(img, egui::TextureOptions::LINEAR);
            }
        } else {
            self.blended = images
                .into_iter()
                .map(|(index, img)| {
                    ctx.load_texture(format!("morph_blend{index:02}"), img, egui::TextureOptions::LINEAR)
                })
                .collect();
        }
    }
}

/// The diffusion morpher's settings: model folder, prompts, sampler, step counts.
fn diffusion_controls(ui: &mut egui::Ui, d: &mut DiffusionSettings, out: &mut Vec<Command>) {
    ui.horizontal_wrapped(|ui| {
        ui.label(format!("model: {}", d.model.display()));
        if ui.button("Change...").clicked() {
            out.push(Command::PickFile(FilePurpose::DiffusionModel));
        }
        ui.separator();
        let l = ui.label("source prompt");
        ui.add(egui::TextEdit::singleline(&mut d.prompt_source).desired_width(140.0)).labelled_by(l.id);
        let l = ui.label("target prompt");
        ui.add(egui::TextEdit::singleline(&mut d.prompt_target).desired_width(140.0)).labelled_by(l.id);
    });
    ui.horizontal_wrapped(|ui| {
        egui::ComboBox::from_label("sampler")
            .selected_text(match d.sampler {
                Sampler::Pndm => "PNDM (reference)",
                Sampler::Ddim => "DDIM (paper)",
            })
            .show_ui(ui, |ui| {
                ui.selectable_value(&mut d.sampler, Sampler::Pndm, "PNDM (reference)");
                ui.selectable_value(&mut d.sampler, Sampler::Ddim, "DDIM (paper)");
            });
        super::settings::edit_settings_row(ui, d);
        ui.checkbox(&mut d.adain, "AdaIN");
        ui.checkbox(&mut d.reschedule, "reschedule").on_hover_text(
            "A second pass at alphas that spread the change between frames evenly (MSE in place of LPIPS)",
        );
    });
}

pub(crate) fn morph_tab(
    ui: &mut egui::Ui,
    doc: &Document,
    tab: &mut MorphTabState,
    progress: Option<f32>,
    out: &mut Vec<Command>,
) {
    let (Some(morph), Some(views)) = (doc.slot::<MorphStage>(), doc.slot::<ViewsStage>()) else {
        ui.label("The morph stage is not registered.");
        return;
    };
    tab.sync(ui.ctx(), morph);
    let mut settings = doc.state.morph.clone();
    ui.horizontal_wrapped(|ui| {
        let frames = crate::pipeline::morph::FRAMES;
        if let Some(v) = super::settings::setting_field(ui, &frames, settings.frames as f64) {
            settings.frames = v as usize;
        }
        ui.separator();
        if ui.radio(settings.morpher == MorpherChoice::Classical, "Classical (optical flow)").clicked() {
            settings.morpher = MorpherChoice::Classical;
        }
        let import_label = match &settings.morpher {
            MorpherChoice::Import(p) => format!("Import: {}", p.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default()),
            _ => "Import...".to_string(),
        };
        if ui.radio(matches!(settings.morpher, MorpherChoice::Import(_)), import_label).on_hover_text("A morph folder (File > Import morph...) or the reference's .npy").clicked() {
            out.push(Command::PickFile(FilePurpose::ImportMorph));
        }
        let diffusion = matches!(settings.morpher, MorpherChoice::Diffusion(_));
        if ui
            .radio(diffusion, "Diffusion (DiffMorpher)...")
            .on_hover_text("Stable Diffusion + LoRA, as the paper: pick a diffusers model folder (e.g. stable-diffusion-2-1-base). Slow without a GPU.")
            .clicked()
            && !diffusion
        {
            out.push(Command::PickFile(FilePurpose::DiffusionModel));
        }
        ui.separator();
        let running = morph.running.is_some();
        if ui.add_enabled(!running, egui::Button::new("Morph now")).clicked() {
            out.push(Command::RunStage(MorphStage::ID));
        }
        if ui.add_enabled(running, egui::Button::new("Stop morph")).clicked() {
            out.push(Command::CancelStage(MorphStage::ID));
        }
        ui.checkbox(&mut tab.blend, "Blend neighbouring frames");
        if settings.morpher == MorpherChoice::Classical {
            // One switch between today's in-betweens and the first morpher's, for comparison.
            let mut coherent = settings.classical.blend == Blend::Coherent;
            if ui.checkbox(&mut coherent, "Coherent in-betweens").on_hover_text("One map per frame and the silhouette interpolated as a shape (off: the first morpher's average of both renders splatted along their own flows, which shows both shapes where the flows disagree)").changed() {
                settings.classical = if coherent { ClassicalMorpher::default() } else { ClassicalMorpher::first_morpher() };
            }
        }
        if !matches!(settings.morpher, MorpherChoice::Import(_)) {
            let mut hull = settings.multiview.mode == Multiview::Hull;
            if ui.checkbox(&mut hull, "One shape across views").on_hover_text("Each in-between frame's masks made the views of one solid (the views' visual hull, outvoting two views; the splat fit is then the one made for such in-betweens), so the splats are not asked for a shape no solid has (off: each view as the morpher made it)").changed() {
                settings.multiview.mode = if hull { Multiview::Hull } else { Multiview::None };
                // The splat fit follows the kind of in-betweens it will be given.
                let fit = crate::pipeline::stages::splats::FitSplats::with_behaviour_for(
                    doc.state.splats.clone(),
                    settings.multiview.mode,
                );
                if fit != doc.state.splats {
                    out.push(Command::SetSplatSettings(fit));
                }
            }
        }
    });
    if let MorpherChoice::Diffusion(d) = &mut settings.morpher {
        diffusion_controls(ui, d, out);
    }
    // Frames and the diffusion settings change here; the import source only through its dialog.
    if settings != doc.state.morph && !matches!(settings.morpher, MorpherChoice::Import(_)) {
        out.push(Command::SetMorphSettings(settings));
    }
    if let Some(p) = progress {
        ui.add(egui::ProgressBar::new(p).show_percentage().text(format!("morphing {:.0}%", p * 100.0)));
    } else if morph.is_stale(MorphStage::current_key(doc)) {
        ui.colored_label(
            egui::Color32::from_rgb(240, 190, 80),
            "Stale: the views or the morph settings changed since this morph was made.",
        );
    }
    let Some(result) = morph.result.clone() else {
        ui.label(if views.result.is_some() {
            "No morph yet: Morph now (or Run morph in the pipeline panel)."
        } else {
            "No morph yet: render the views first (Views tab)."
        });
        return;
    };
    let t = doc.state.timeline.t;
    let (a, b, w) = frames_at(&result, t, tab.blend);
    if tab.blend {
        tab.blend_textures(ui.ctx(), &result, t);
    }
    ui.label(if tab.blend && a != b {
        format!(
            "t = {t:.2}: frames {a} and {b} blended ({:.0} % of {b}); {} views x {} frames, {}",
            w * 100.0,
            result.views.len(),
            result.frame_count(),
            result.morpher
        )
    } else {
        format!(
            "t = {t:.2}: frame {a} of {} (alpha {:.2}); {} views, {}",
            result.frame_count(),
            result.alphas[a],
            result.views.len(),
            result.morpher
        )
    });
    let thumb = 104.0;
    let columns = ((ui.available_width() / (thumb + 16.0)).floor() as usize).max(1);
    egui::ScrollArea::vertical().auto_shrink([false, false]).id_salt("morph-grid").show(ui, |ui| {
        egui::Grid::new("morph-grid").spacing([6.0, 6.0]).show(ui, |ui| {
            for (v, view) in result.views.iter().enumerate() {
                if v > 0 && v % columns == 0 {
                    ui.end_row();
                }
                let tex = if tab.blend { tab.blended.get(v) } else { tab.frames.get(v).and_then(|f| f.get(a)) };
                let Some(tex) = tex else { continue };
                let selected = tab.selected == Some(v);
                let stroke = if selected {
                    egui::Stroke::new(2.0, egui::Color32::from_rgb(255, 215, 50))
                } else {
                    ui.visuals().widgets.noninteractive.bg_stroke
                };
                egui::Frame::group(ui.style()).stroke(stroke).show(ui, |ui| {
                    ui.vertical(|ui| {
                        ui.label(format!("camera {:02}", view.camera.index));
                        let name = format!("morph camera {:02}", view.camera.index);
                        let hover = format!(
                            "camera {:02}, frame {a} of {} (alpha {:.2})",
                            view.camera.index,
                            result.frame_count(),
                            result.alphas[a]
                        );
                        let r = ui
                            .add(egui::Image::new((tex.id(), egui::vec2(thumb, thumb))).sense(egui::Sense::click()))
                            .on_hover_text(hover);
                        r.widget_info(|| egui::WidgetInfo::labeled(egui::Role::Button, true, &name));
                        if r.clicked() {
                            tab.selected = Some(v);
                            // The morph's camera v is the views stage's camera v (same order).
                            if let Some(k) = views.cameras().iter().position(|c| c.index == view.camera.index) {
                                out.push(Command::GoToView(k));
                            }
                        }
                    });
                });
            }
        });
    });
    if let Some(v) = tab.selected
        && let (Some(view), Some(textures)) = (result.views.get(v), tab.frames.get(v))
    {
        let mut open = true;
        egui::Window::new(format!("Filmstrip: camera {:02}", view.camera.index))
            .open(&mut open)
            .resizable(true)
            .default_width(640.0)
            .show(ui.ctx(), |ui| {
                egui::ScrollArea::horizontal().show(ui, |ui| {
                    ui.horizontal(|ui| {
                        for (j, tex) in textures.iter().enumerate() {
                            ui.vertical(|ui| {
                                let current = j == a || (tab.blend && j == b);
                                let text = egui::RichText::new(format!("{j}: {:.2}", result.alphas[j]));
                                ui.label(if current {
                                    text.strong().color(egui::Color32::from_rgb(255, 215, 50))
                                } else {
                                    text
                                });
                                ui.image((tex.id(), egui::vec2(120.0, 120.0)));
                            });
                        }
                    });
                });
            });
        if !open {
            tab.selected = None;
        }
    }
}

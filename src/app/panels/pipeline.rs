//! The pipeline panel: every stage's slot with its state (listed generically, so a stage
//! added through the slot API shows up with its progress and cancel), then the flow's
//! settings, run/cancel, progress and loss curve, and the refinement.

use crate::app::document::{Command, Document};
use crate::app::files::FilePurpose;
use crate::app::jobs::JobRunner;
use crate::app::stage::{Stage, StageHost, StageStatus};
use crate::app::stages::flow::FlowStage;
use crate::app::stages::morph::{MorphStage, MorpherChoice};
use crate::app::stages::refine::RefineStage;
use crate::app::stages::views::ViewsStage;
use crate::pipeline::flow::Regulariser;
use crate::pipeline::flow::ode::Solver;

const AMBER: egui::Color32 = egui::Color32::from_rgb(240, 190, 80);

fn status_color(status: &StageStatus) -> egui::Color32 {
    match status {
        StageStatus::NotRun => egui::Color32::GRAY,
        StageStatus::Running => egui::Color32::LIGHT_BLUE,
        StageStatus::Done => egui::Color32::LIGHT_GREEN,
        StageStatus::Stale | StageStatus::Cancelled => AMBER,
        StageStatus::Failed(_) => egui::Color32::LIGHT_RED,
    }
}

fn stage_row(ui: &mut egui::Ui, name: &str, state: &str, color: egui::Color32) -> egui::Response {
    ui.horizontal(|ui| {
        ui.label(egui::RichText::new(name).strong());
        ui.with_layout(egui::Layout::right_to_left(egui::Align::Center), |ui| ui.colored_label(color, state));
    })
    .response
}

/// The library's three run presets as buttons; the one the settings match is selected.
fn presets(ui: &mut egui::Ui, doc: &Document, out: &mut Vec<Command>) {
    use crate::pipeline::run_folder::RunSettings;
    let current = RunSettings {
        views: doc.state.views,
        frames: doc.state.morph.frames,
        splats: doc.state.splats.clone(),
        flow: doc.state.flow,
    };
    ui.horizontal(|ui| {
        ui.label("Settings");
        let presets = [
            ("Default", RunSettings::default(), "srif run's: 16 views at 256², 800 flow steps (about ten minutes)"),
            ("Preview", RunSettings::preview(), "A quick look: a shorter splat fit, a smaller flow on fewer points"),
            ("Paper", RunSettings::paper(), "The method's scale (srif run --full): 512² views, 4000 flow steps; hours"),
        ];
        for (name, mut preset, hint) in presets {
            // How often the viewer gets a snapshot changes no result: a preset keeps the current
            // cadence, so choosing one never makes a finished stage stale for that alone.
            preset.flow.preview_every = current.flow.preview_every;
            preset.splats.snapshot_every = current.splats.snapshot_every;
            if ui.selectable_label(current == preset, name).on_hover_text(hint).clicked() && current != preset {
                out.push(Command::ApplyRunSettings(Box::new(preset)));
            }
        }
    });
}

pub(crate) fn pipeline_panel(ui: &mut egui::Ui, doc: &Document, jobs: &JobRunner<Document>, out: &mut Vec<Command>) {
    ui.heading("Pipeline");
    let busy = doc.any_stage_running() || !doc.run_when_ready.is_empty();
    if ui
        .add_enabled(!busy, egui::Button::new("Run all"))
        .on_hover_text("Views, morph, splats and flow in order, each when the one before is done")
        .clicked()
    {
        out.push(Command::RunAll);
    }
    presets(ui, doc, out);
    let rows = doc.stage_rows();
    for (id, label, status, job, progress_text) in rows.iter() {
        let row = stage_row(ui, label, status.label(), status_color(status));
        if let StageStatus::Failed(e) = status {
            row.on_hover_text(e.as_str());
        }
        if let Some(figures) = doc.any_stage(id).and_then(|s| s.figures()) {
            ui.label(egui::RichText::new(figures).small()).on_hover_text("Its figures, as its folder holds them");
        }
        // The views are set in their tab and the flow and refinement have their own section
        // below; every other stage, built-in or added, gets its described settings here.
        if [ViewsStage::ID, FlowStage::ID, RefineStage::ID].contains(id) {
            continue;
        }
        // Under a collapsed header each, so the panel stays one screen tall.
        let values = doc.any_stage(id).map(|s| s.settings(doc)).unwrap_or_default();
        if !values.is_empty() {
            egui::CollapsingHeader::new("settings")
                .id_salt((id, "settings"))
                .show(ui, |ui| super::settings::stage_settings_grid(ui, id, &values, out));
        }
        if *id == MorphStage::ID {
            morpher_choice(ui, doc, out);
        }
        ui.horizontal(|ui| {
            if ui.add_enabled(job.is_none(), egui::Button::new(format!("Run {id}"))).clicked() {
                out.push(Command::RunStage(id));
            }
            if ui.add_enabled(job.is_some(), egui::Button::new(format!("Cancel {id}"))).clicked() {
                out.push(Command::CancelStage(id));
            }
        });
        if let Some(p) = job.and_then(|j| jobs.progress(j)) {
            let text = progress_text.clone().unwrap_or_else(|| format!("{label} {:.0}%", p * 100.0));
            ui.add(egui::ProgressBar::new(p).text(text));
        }
    }
    let mut settings = doc.state.flow;
    ui.separator();
    ui.label(egui::RichText::new("Flow settings").strong());
    super::settings::stage_settings_grid(ui, FlowStage::ID, &FlowStage::settings(doc), out);
    ui.horizontal(|ui| {
        ui.radio_value(&mut settings.regulariser, Regulariser::Arap, "ARAP");
        ui.radio_value(&mut settings.regulariser, Regulariser::Edge, "Edge (reference)");
    });
    ui.horizontal(|ui| {
        let rk4 = matches!(settings.solver, Solver::Rk4 { .. });
        if ui.radio(rk4, "RK4").clicked() {
            settings.solver = Solver::Rk4 { steps_per_unit: 8 };
        }
        if ui.radio(!rk4, "Dormand-Prince").clicked() {
            settings.solver = Solver::Dopri5 { atol: 1e-5, rtol: 1e-5, max_steps: 1000 };
        }
    });
    if settings != doc.state.flow {
        out.push(Command::SetFlowSettings(settings));
    }
    use crate::pipeline::device::DeviceChoice;
    let mut device = doc.state.flow_device;
    ui.horizontal(|ui| {
        ui.label("Train on");
        ui.radio_value(&mut device, DeviceChoice::Cpu, "CPU").on_hover_text("The reference sweeps, every core");
        ui.radio_value(&mut device, DeviceChoice::Gpu, "GPU")
            .on_hover_text("Compute shaders on the app's wgpu device, whatever it is (RK4 only)");
        ui.radio_value(&mut device, DeviceChoice::Auto, "auto")
            .on_hover_text("The GPU when the adapter is a real one, the CPU on a software one");
    });
    if device != doc.state.flow_device {
        out.push(Command::SetFlowDevice(device));
    }
    let Some(flow) = doc.slot::<FlowStage>() else { return };
    ui.horizontal(|ui| {
        if ui.add_enabled(flow.running.is_none(), egui::Button::new("Run flow")).clicked() {
            out.push(Command::RunStage(FlowStage::ID));
        }
        if ui.add_enabled(flow.running.is_some(), egui::Button::new("Cancel flow")).clicked() {
            out.push(Command::CancelStage(FlowStage::ID));
        }
        if ui.button("Render views").clicked() {
            out.push(Command::RunStage(ViewsStage::ID));
        }
    });
    if let Some(p) = &flow.progress {
        let frac = p.step as f32 / p.steps.max(1) as f32;
        ui.add(egui::ProgressBar::new(frac).text(format!("step {}/{}", p.step, p.steps)));
        ui.label(format!(
            "loss {:.5}\nChamfer: target {:.5}, source {:.5}, intermediates {:.5}\nregulariser {:.5}, T {:.3}, lr {:.1e}",
            p.total, p.chamfer_target, p.chamfer_source, p.chamfer_intermediate, p.regulariser, p.end_time, p.learning_rate
        ));
    }
    if flow.losses.len() > 1 {
        loss_plot(ui, &flow.losses);
    }
    let mut lift = doc.state.lift_landmarks;
    ui.horizontal(|ui| {
        let l = ui.label("lifted landmarks");
        let r = ui.add(egui::DragValue::new(&mut lift).range(0..=5000)).labelled_by(l.id).on_hover_text(
            "Matches lifted from the views' 2-D flows taken as soft landmarks of the flow and the refinement (0: off)",
        );
        if r.changed() {
            out.push(Command::SetLiftLandmarks(lift));
        }
    });
    // What the shown flow took from the morph: the splat warp's landmarks (or those the lift
    // agreed with) and the lifted ones asked for.
    let asked = flow.result_key.and_then(|k| k.lift).map(|(n, _)| n);
    match (flow.morph_landmarks.as_ref().map(Vec::len), asked) {
        (Some(taken), Some(asked)) => {
            ui.label(format!("trained with {taken} landmarks from the morph ({asked} lifted)"));
        }
        (Some(taken), None) if taken > 0 => {
            ui.label(format!("trained with {taken} landmarks from the morph"));
        }
        _ => {}
    }
    ui.separator();
    ui.label(egui::RichText::new("Refinement").strong());
    let mut refine_after = doc.state.refine_after_flow;
    if ui.checkbox(&mut refine_after, "Refine after the flow").changed() {
        out.push(Command::SetRefineAfterFlow(refine_after));
    }
    let refining = doc.slot::<RefineStage>().is_some_and(|r| r.running.is_some());
    ui.horizontal(|ui| {
        let can = flow.finished && flow.running.is_none() && !refining;
        if ui.add_enabled(can, egui::Button::new("Run refinement")).clicked() {
            out.push(Command::RunStage(RefineStage::ID));
        }
        if ui.add_enabled(refining, egui::Button::new("Cancel refinement")).clicked() {
            out.push(Command::CancelStage(RefineStage::ID));
        }
        if refining {
            ui.spinner();
        }
    });
    if let Some((before, after, iterations)) = flow.refine_report {
        ui.label(format!("Chamfer {before:.5} -> {after:.5} ({iterations} iterations)"));
    }
    if let Some(x) = &flow.refine_extremities {
        ui.label(format!(
            "Extremities {} / {}: {} anchored, {} matched",
            x.source_extremities,
            x.target_extremities,
            x.anchors.len(),
            x.matched.len()
        ))
        .on_hover_text(
            "Tips of limbs, tails and heads on the source / the target; those the refinement's map takes to each other anchor the rest, which are matched by their distances to the anchors and pull a second pass",
        );
    }
    ui.separator();
    landmarks_section(ui, doc, out);
}

/// The user's landmark pairs: picking on or off, the list (each removable), files.
fn landmarks_section(ui: &mut egui::Ui, doc: &Document, out: &mut Vec<Command>) {
    use crate::app::files::FilePurpose;
    use crate::app::landmarks::LandmarkCommand;
    let pairs = &doc.state.landmarks;
    ui.label(egui::RichText::new(format!("Landmarks ({})", pairs.len())).strong())
        .on_hover_text("Corresponding points you pick: soft constraints of the refinement (srif run --landmarks takes them the same way)");
    let mut picking = doc.landmark_picking;
    if ui
        .checkbox(&mut picking, "Pick landmarks")
        .on_hover_text("Click a point on the source, then its match on the target")
        .changed()
    {
        out.push(Command::Landmarks(LandmarkCommand::SetPicking(picking)));
    }
    if let Some(i) = doc.pending_landmark {
        ui.label(format!("source vertex {i}: now click its match on the target"));
    }
    let valid = doc.valid_landmarks();
    egui::ScrollArea::vertical().id_salt("landmarks").max_height(120.0).show(ui, |ui| {
        for (k, p) in pairs.iter().enumerate() {
            ui.horizontal(|ui| {
                let text = format!("{}: source {} -> target {}", k + 1, p.source, p.target);
                if valid.contains(p) {
                    ui.label(text)
                } else {
                    ui.weak(format!("{text} (not on these meshes)"))
                };
                if ui.small_button("x").on_hover_text("Remove this pair").clicked() {
                    out.push(Command::Landmarks(LandmarkCommand::Remove(k)));
                }
            });
        }
    });
    ui.horizontal(|ui| {
        if ui.add_enabled(!pairs.is_empty(), egui::Button::new("Clear")).clicked() {
            out.push(Command::Landmarks(LandmarkCommand::Clear));
        }
        if ui
            .add_enabled(!valid.is_empty(), egui::Button::new("Save .vts…"))
            .on_hover_text("A folder for landmarks_source.vts and landmarks_target.vts (the files' vertex order)")
            .clicked()
        {
            out.push(Command::PickFile(FilePurpose::SaveLandmarks));
        }
        if ui.add_enabled(doc.source.is_some() && doc.target.is_some(), egui::Button::new("Load .vts…")).clicked() {
            out.push(Command::PickFile(FilePurpose::LoadLandmarks));
        }
    });
}

/// Total loss against step, log scale.
fn loss_plot(ui: &mut egui::Ui, losses: &[(usize, f32)]) {
    let (rect, _) = ui.allocate_exact_size(egui::vec2(ui.available_width(), 90.0), egui::Sense::hover());
    let painter = ui.painter_at(rect);
    painter.rect_filled(rect, 2.0, ui.visuals().extreme_bg_color);
    let logs: Vec<f32> = losses.iter().map(|&(_, l)| l.max(1e-12).log10()).collect();
    let (lo, hi) = logs.iter().fold((f32::INFINITY, f32::NEG_INFINITY), |(a, b), &v| (a.min(v), b.max(v)));
    let span = (hi - lo).max(1e-3);
    let last_step = losses.last().map_or(1, |l| l.0).max(1) as f32;
    let pts: Vec<egui::Pos2> = losses
        .iter()
        .zip(&logs)
        .map(|(&(s, _), &v)| {
            egui::pos2(
                rect.min.x + rect.width() * s as f32 / last_step,
                rect.max.y - 4.0 - (rect.height() - 8.0) * (v - lo) / span,
            )
        })
        .collect();
    painter.add(egui::Shape::line(pts, egui::Stroke::new(1.5, egui::Color32::from_rgb(120, 200, 255))));
    let font = egui::FontId::monospace(10.0);
    painter.text(
        rect.left_top() + egui::vec2(4.0, 2.0),
        egui::Align2::LEFT_TOP,
        format!("{:.1e}", 10f32.powf(hi)),
        font.clone(),
        egui::Color32::GRAY,
    );
    painter.text(
        rect.left_bottom() + egui::vec2(4.0, -2.0),
        egui::Align2::LEFT_BOTTOM,
        format!("{:.1e}  (loss, log scale)", 10f32.powf(lo)),
        font,
        egui::Color32::GRAY,
    );
}

/// Row 2's morpher (the import one asks for its source).
fn morpher_choice(ui: &mut egui::Ui, doc: &Document, out: &mut Vec<Command>) {
    let mut settings = doc.state.morph.clone();
    ui.horizontal(|ui| {
        let name = match settings.morpher {
            MorpherChoice::Classical => "classical",
            MorpherChoice::Import(_) => "import",
            MorpherChoice::Diffusion(_) => "diffusion",
        };
        egui::ComboBox::from_label("morpher").selected_text(name).show_ui(ui, |ui| {
            if ui.selectable_label(name == "classical", "classical").clicked() {
                settings.morpher = MorpherChoice::Classical;
            }
            if ui.selectable_label(name == "diffusion", "diffusion (SD folder)...").clicked() && name != "diffusion" {
                out.push(Command::PickFile(FilePurpose::DiffusionModel));
            }
            if ui.selectable_label(name == "import", "import...").clicked() {
                out.push(Command::PickFile(FilePurpose::ImportMorph));
            }
        });
    });
    if settings != doc.state.morph {
        out.push(Command::SetMorphSettings(settings));
    }
}

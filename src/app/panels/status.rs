//! The status bar: the GPU, frame times, the running jobs with progress and cancel, and the
//! latest message (an error stays until dismissed).

use crate::app::document::{Command, Document};
use crate::app::jobs::JobRunner;

pub(crate) fn status_bar(
    ui: &mut egui::Ui,
    doc: &Document,
    jobs: &JobRunner<Document>,
    gpu: Result<String, String>,
    frame_ms: f32,
    render_ms: f32,
    out: &mut Vec<Command>,
) {
    ui.horizontal(|ui| {
        match gpu {
            Ok(summary) => ui.label(format!("GPU: {summary}")),
            Err(e) => ui.colored_label(egui::Color32::LIGHT_RED, e),
        };
        ui.separator();
        ui.label(format!("frame {frame_ms:.1} ms, render {render_ms:.1} ms"));
        let running = jobs.running();
        if !running.is_empty() {
            ui.separator();
            ui.spinner();
            let labels: Vec<&str> = running.iter().map(|j| j.label.as_str()).collect();
            ui.label(labels.join("; "));
            if let Some(p) = running.iter().map(|j| j.ctl.progress()).find(|&p| p > 0.0) {
                ui.add(egui::ProgressBar::new(p).desired_width(120.0).show_percentage());
            }
            if ui.small_button("Cancel").clicked() {
                out.push(Command::CancelAllJobs);
            }
        }
        let shown = doc.messages.iter().rposition(|(e, _)| *e).or(doc.messages.len().checked_sub(1));
        if let Some(i) = shown {
            let (is_error, msg) = doc.messages[i].clone();
            ui.separator();
            let color = if is_error { egui::Color32::LIGHT_RED } else { ui.visuals().text_color() };
            ui.colored_label(color, msg);
            if is_error && ui.small_button("x").on_hover_text("Dismiss").clicked() {
                out.push(Command::DismissMessage(i));
            }
        }
    });
}

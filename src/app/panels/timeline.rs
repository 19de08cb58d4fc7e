//! The timeline bar: play/pause, loop, speed, step, ends, and the t slider. Every change of t
//! is a command; the document applies them once per frame.

use crate::app::document::{Command, Document};
use crate::app::stages::{flow::FlowStage, morph::MorphStage};
use crate::app::timeline::TimeCommand;

pub(crate) fn timeline_bar(ui: &mut egui::Ui, doc: &Document, out: &mut Vec<Command>) {
    let timeline = &doc.state.timeline;
    // The flow moves the source over t; the morph tab shows its frames at t.
    let available = doc.slot::<FlowStage>().is_some_and(|f| f.cache.is_some())
        || doc.slot::<MorphStage>().is_some_and(|m| m.result.is_some());
    ui.add_enabled_ui(available, |ui| {
        ui.horizontal(|ui| {
            let mut time = |c: TimeCommand| out.push(Command::Time(c));
            if ui.button("|<").on_hover_text("t = 0").clicked() {
                time(TimeCommand::Set(0.0));
            }
            if ui.button("<").on_hover_text("Step back").clicked() {
                time(TimeCommand::Step(-1));
            }
            if ui.button(if timeline.playing { "Pause" } else { "Play" }).clicked() {
                time(TimeCommand::TogglePlay);
            }
            if ui.button(">").on_hover_text("Step forward").clicked() {
                time(TimeCommand::Step(1));
            }
            if ui.button(">|").on_hover_text("t = 1").clicked() {
                time(TimeCommand::Set(1.0));
            }
            let (mut looping, mut speed) = (timeline.looping, timeline.speed);
            ui.checkbox(&mut looping, "Loop");
            ui.add(egui::Slider::new(&mut speed, 0.05..=2.0).logarithmic(true).text("speed"));
            if (looping, speed) != (timeline.looping, timeline.speed) {
                out.push(Command::SetTimelineOptions { looping, speed });
            }
            ui.separator();
            let mut t = timeline.t;
            ui.spacing_mut().slider_width = (ui.available_width() - 80.0).max(100.0);
            if ui.add(egui::Slider::new(&mut t, 0.0..=1.0).text("t")).changed() {
                out.push(Command::Time(TimeCommand::Set(t)));
            }
        });
    });
    if !available {
        ui.label("The timeline needs a morph or a trained flow: run them in the pipeline panel.");
    }
}

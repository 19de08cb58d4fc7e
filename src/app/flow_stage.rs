//! The flow stage in the app and the timeline: training runs on a worker that streams loss
//! terms and preview snapshots (with a coarse trajectory cache) over a channel the UI drains
//! every frame; the timeline's time changes only through commands, applied once per frame.

use crate::geometry::transform::Alignment;
use crate::pipeline::flow::weights::FlowWeights;
use crate::pipeline::flow::{FlowSettings, Regulariser, TrainProgress};
use crate::pipeline::flow::ode::Solver;
use crate::pipeline::trajectory::TrajectoryCache;
use serde::{Deserialize, Serialize};
use std::sync::Arc;
use std::sync::mpsc::{Receiver, Sender, channel};

/// A change of the timeline's time, queued and applied once per frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum TimeCommand {
    Set(f32),
    /// Move by this many steps of 1/100.
    Step(i32),
    TogglePlay,
    Play(bool),
}

/// One time t in [0, 1] for every time-dependent view.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(default)]
pub struct Timeline {
    pub t: f32,
    pub playing: bool,
    pub looping: bool,
    /// Units of t per second.
    pub speed: f32,
    #[serde(skip)]
    queue: Vec<TimeCommand>,
}

impl Default for Timeline {
    fn default() -> Self {
        Timeline { t: 0.0, playing: false, looping: true, speed: 0.25, queue: Vec::new() }
    }
}

impl Timeline {
    pub fn command(&mut self, c: TimeCommand) {
        self.queue.push(c);
    }
    /// Apply queued commands, then advance by `dt` seconds when playing. True if t changed.
    pub fn apply(&mut self, dt: f32) -> bool {
        let before = self.t;
        for c in std::mem::take(&mut self.queue) {
            match c {
                TimeCommand::Set(t) => {
                    self.t = t.clamp(0.0, 1.0);
                    self.playing = false;
                }
                TimeCommand::Step(n) => {
                    self.t = (self.t + n as f32 * 0.01).clamp(0.0, 1.0);
                    self.playing = false;
                }
                TimeCommand::TogglePlay => self.playing = !self.playing,
                TimeCommand::Play(p) => self.playing = p,
            }
        }
        if self.playing {
            let mut t = self.t + dt.max(0.0) * self.speed;
            if t > 1.0 {
                if self.looping {
                    t = t.fract();
                } else {
                    t = 1.0;
                    self.playing = false;
                }
            }
            self.t = t;
        }
        self.t != before
    }
}

/// What a flow result was trained from.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FlowKey {
    pub source_generation: u64,
    pub target_generation: u64,
    pub alignment: Alignment,
    pub settings: FlowSettings,
}

/// Streamed from the training worker.
pub enum FlowMessage {
    Progress(TrainProgress),
    Preview(Arc<FlowWeights>, Arc<TrajectoryCache>),
}

/// App-side state of the flow stage.
pub struct FlowStage {
    pub weights: Option<Arc<FlowWeights>>,
    pub cache: Option<Arc<TrajectoryCache>>,
    /// Bumped whenever `cache` changes.
    pub cache_generation: u64,
    pub key: Option<FlowKey>,
    /// True once a run finished (false while only previews exist).
    pub finished: bool,
    pub running: Option<(u64, FlowKey)>,
    pub progress: Option<TrainProgress>,
    pub losses: Vec<(usize, f32)>,
    pub tx: Sender<FlowMessage>,
    rx: Receiver<FlowMessage>,
    /// Stage 5: the flow's end state refined onto the target (normalised, aligned frame), and
    /// the cache generation it was computed from (stale once the flow changes).
    pub refined: Option<(u64, Arc<Vec<glam::Vec3>>)>,
    /// Job id of a running refinement.
    pub refine_running: Option<u64>,
    /// Chamfer before and after, iterations of the last refinement.
    pub refine_report: Option<(f32, f32, usize)>,
}

impl Default for FlowStage {
    fn default() -> Self {
        let (tx, rx) = channel();
        FlowStage {
            weights: None,
            cache: None,
            cache_generation: 0,
            key: None,
            finished: false,
            running: None,
            progress: None,
            losses: Vec::new(),
            tx,
            rx,
            refined: None,
            refine_running: None,
            refine_report: None,
        }
    }
}

impl FlowStage {
    /// Take everything the worker sent since the last frame.
    pub fn drain(&mut self) {
        while let Ok(m) = self.rx.try_recv() {
            match m {
                FlowMessage::Progress(p) => {
                    self.losses.push((p.step, p.total));
                    self.progress = Some(p);
                }
                FlowMessage::Preview(w, c) => {
                    // Previews of a run that was replaced are dropped with it.
                    if self.running.is_some() {
                        self.weights = Some(w);
                        self.cache = Some(c);
                        self.cache_generation += 1;
                    }
                }
            }
        }
    }

    pub fn accept(&mut self, key: FlowKey, weights: FlowWeights, cache: TrajectoryCache) {
        self.weights = Some(Arc::new(weights));
        self.cache = Some(Arc::new(cache));
        self.cache_generation += 1;
        self.key = Some(key);
        self.finished = true;
    }

    pub fn start(&mut self, id: u64, key: FlowKey) {
        self.running = Some((id, key));
        self.losses.clear();
        self.progress = None;
        self.finished = false;
    }

    pub fn is_stale(&self, current: Option<FlowKey>) -> bool {
        self.finished && self.key != current
    }

    /// The refinement's correction at t = 1 (refined minus the flow's end), when it belongs to
    /// the current flow: the morph blends it in linearly over t, as `srif export` does.
    pub fn refinement_offset(&self) -> Option<Vec<glam::Vec3>> {
        let (generation, refined) = self.refined.as_ref()?;
        let cache = self.cache.as_ref()?;
        if *generation != self.cache_generation || refined.len() != cache.vertex_count() {
            return None;
        }
        Some(refined.iter().zip(cache.sample(1.0)).map(|(r, f)| *r - f).collect())
    }

    /// The end state the correspondences come from: refined when that is current.
    pub fn end_positions(&self) -> Option<Vec<glam::Vec3>> {
        match &self.refined {
            Some((g, r)) if *g == self.cache_generation && self.cache.as_ref().is_some_and(|c| c.vertex_count() == r.len()) => Some(r.to_vec()),
            _ => self.cache.as_ref().map(|c| c.sample(1.0)),
        }
    }

    /// Changes whenever the shown result does: a new flow cache, or its refinement arriving.
    pub fn result_generation(&self) -> u64 {
        self.cache_generation * 2 + u64::from(self.is_refined())
    }

    /// Whether the current flow has its refinement.
    pub fn is_refined(&self) -> bool {
        self.refined.as_ref().is_some_and(|(g, _)| *g == self.cache_generation)
    }
}

/// What the user asked for in the pipeline panel.
#[derive(Default)]
pub struct PipelineResponse {
    pub run_flow: bool,
    pub cancel_flow: bool,
    pub run_views: bool,
    pub run_refine: bool,
    pub cancel_refine: bool,
}

fn stage_row(ui: &mut egui::Ui, name: &str, state: &str, color: egui::Color32) {
    ui.horizontal(|ui| {
        ui.label(egui::RichText::new(name).strong());
        ui.with_layout(egui::Layout::right_to_left(egui::Align::Center), |ui| ui.colored_label(color, state));
    });
}

/// The pipeline panel: every stage with its state; the flow's settings, run/cancel, progress
/// and loss curve.
pub fn pipeline_ui(
    ui: &mut egui::Ui,
    stage: &FlowStage,
    settings: &mut FlowSettings,
    refine_after_flow: &mut bool,
    views_state: (&str, egui::Color32),
    flow_state: (&str, egui::Color32),
) -> PipelineResponse {
    let mut r = PipelineResponse::default();
    ui.heading("Pipeline");
    stage_row(ui, "1 Views", views_state.0, views_state.1);
    stage_row(ui, "2 Morph", "not built yet", egui::Color32::GRAY);
    stage_row(ui, "3 Splats", "not built yet", egui::Color32::GRAY);
    stage_row(ui, "4 Flow", flow_state.0, flow_state.1);
    let refine_state = if stage.refine_running.is_some() {
        ("running", egui::Color32::LIGHT_BLUE)
    } else if stage.is_refined() {
        ("done", egui::Color32::LIGHT_GREEN)
    } else if stage.refined.is_some() {
        ("stale", egui::Color32::from_rgb(240, 190, 80))
    } else {
        ("not run", egui::Color32::GRAY)
    };
    stage_row(ui, "5 Refine", refine_state.0, refine_state.1);
    ui.separator();
    ui.label(egui::RichText::new("Flow settings").strong());
    egui::Grid::new("flow-settings").num_columns(2).show(ui, |ui| {
        let l = ui.label("steps");
        ui.add(egui::DragValue::new(&mut settings.steps).range(1..=20000)).labelled_by(l.id);
        ui.end_row();
        let l = ui.label("training points");
        ui.add(egui::DragValue::new(&mut settings.points).range(16..=20000)).labelled_by(l.id);
        ui.end_row();
        let l = ui.label("hidden width");
        ui.add(egui::DragValue::new(&mut settings.hidden).range(4..=1024)).labelled_by(l.id);
        ui.end_row();
        let l = ui.label("learning rate");
        ui.add(egui::DragValue::new(&mut settings.learning_rate).range(1e-5..=1e-1).speed(1e-4)).labelled_by(l.id);
        ui.end_row();
        let l = ui.label("seed");
        ui.add(egui::DragValue::new(&mut settings.seed)).labelled_by(l.id);
        ui.end_row();
    });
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
    settings.decay_every = settings.steps / 2;
    ui.horizontal(|ui| {
        if ui.add_enabled(stage.running.is_none(), egui::Button::new("Run flow")).clicked() {
            r.run_flow = true;
        }
        if ui.add_enabled(stage.running.is_some(), egui::Button::new("Cancel flow")).clicked() {
            r.cancel_flow = true;
        }
        if ui.button("Render views").clicked() {
            r.run_views = true;
        }
    });
    if let Some(p) = &stage.progress {
        let frac = p.step as f32 / p.steps.max(1) as f32;
        ui.add(egui::ProgressBar::new(frac).text(format!("step {}/{}", p.step, p.steps)));
        ui.label(format!(
            "loss {:.5}\nChamfer: target {:.5}, source {:.5}, intermediates {:.5}\nregulariser {:.5}, T {:.3}, lr {:.1e}",
            p.total, p.chamfer_target, p.chamfer_source, p.chamfer_intermediate, p.regulariser, p.end_time, p.learning_rate
        ));
    }
    if stage.losses.len() > 1 {
        loss_plot(ui, &stage.losses);
    }
    ui.separator();
    ui.label(egui::RichText::new("Refinement").strong());
    ui.checkbox(refine_after_flow, "Refine after the flow");
    ui.horizontal(|ui| {
        let can = stage.finished && stage.running.is_none() && stage.refine_running.is_none();
        if ui.add_enabled(can, egui::Button::new("Run refinement")).clicked() {
            r.run_refine = true;
        }
        if ui.add_enabled(stage.refine_running.is_some(), egui::Button::new("Cancel refinement")).clicked() {
            r.cancel_refine = true;
        }
        if stage.refine_running.is_some() {
            ui.spinner();
        }
    });
    if let Some((before, after, iterations)) = stage.refine_report {
        ui.label(format!("Chamfer {before:.5} -> {after:.5} ({iterations} iterations)"));
    }
    r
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
        .map(|(&(s, _), &v)| egui::pos2(rect.min.x + rect.width() * s as f32 / last_step, rect.max.y - 4.0 - (rect.height() - 8.0) * (v - lo) / span))
        .collect();
    painter.add(egui::Shape::line(pts, egui::Stroke::new(1.5, egui::Color32::from_rgb(120, 200, 255))));
    let font = egui::FontId::monospace(10.0);
    painter.text(rect.left_top() + egui::vec2(4.0, 2.0), egui::Align2::LEFT_TOP, format!("{:.1e}", 10f32.powf(hi)), font.clone(), egui::Color32::GRAY);
    painter.text(rect.left_bottom() + egui::vec2(4.0, -2.0), egui::Align2::LEFT_BOTTOM, format!("{:.1e}  (loss, log scale)", 10f32.powf(lo)), font, egui::Color32::GRAY);
}

/// The timeline bar.
pub fn timeline_ui(ui: &mut egui::Ui, timeline: &mut Timeline, available: bool) {
    ui.add_enabled_ui(available, |ui| {
        ui.horizontal(|ui| {
            if ui.button("|<").on_hover_text("t = 0").clicked() {
                timeline.command(TimeCommand::Set(0.0));
            }
            if ui.button("<").on_hover_text("Step back").clicked() {
                timeline.command(TimeCommand::Step(-1));
            }
            if ui.button(if timeline.playing { "Pause" } else { "Play" }).clicked() {
                timeline.command(TimeCommand::TogglePlay);
            }
            if ui.button(">").on_hover_text("Step forward").clicked() {
                timeline.command(TimeCommand::Step(1));
            }
            if ui.button(">|").on_hover_text("t = 1").clicked() {
                timeline.command(TimeCommand::Set(1.0));
            }
            ui.checkbox(&mut timeline.looping, "Loop");
            ui.add(egui::Slider::new(&mut timeline.speed, 0.05..=2.0).logarithmic(true).text("speed"));
            ui.separator();
            let mut t = timeline.t;
            ui.spacing_mut().slider_width = (ui.available_width() - 80.0).max(100.0);
            if ui.add(egui::Slider::new(&mut t, 0.0..=1.0).text("t")).changed() {
                timeline.command(TimeCommand::Set(t));
            }
        });
    });
    if !available {
        ui.label("The timeline needs a trained flow: run the flow stage in the pipeline panel.");
    }
}

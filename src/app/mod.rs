//! The SRIF Studio desktop application (egui + eframe, wgpu).
//!
//! Structure: [`document::Document`] holds everything the app is about (inputs, every stage's
//! slot, the timeline, sessions) and knows nothing of egui; the panels in [`panels`] read it
//! and return [`document::Command`]s; long work runs through one [`jobs::JobRunner`] whose
//! finished jobs are applied once per frame; [`viewport::Viewport`] owns the GPU side of the
//! 3D view. [`StudioApp`] holds those four and nothing per stage. It dereferences to the
//! document so scripts and tests can read (and, as a test hook, poke) it directly.

pub mod commands;
pub mod document;
pub mod document_session;
pub mod files;
pub mod jobs;
pub mod landmarks;
pub mod panels;
pub mod pose;
pub mod screenshot;
pub mod session;
pub mod stage;
pub mod stages;
pub mod state;
pub mod timeline;
pub mod transfer;
pub mod view;
pub mod viewport;

use crate::geometry::transform::Alignment;
use crate::pipeline::flow::FlowSettings;
pub use crate::pipeline::inputs::{Shape, load_shape};
use crate::pipeline::views::ViewsSettings;
use crate::render::GpuContext;
pub use document::{Command, Document, Pick};
pub use files::{FilePurpose, load_alignment, save_alignment};
use jobs::JobRunner;
use panels::viewport3d::ViewportUi;
use panels::views_tab::ViewsTabState;
use stage::{Stage, StageHost};
pub use state::{CentralTab, MorphSettings, MorpherChoice, Role, StudioState};
use std::path::{Path, PathBuf};
use std::sync::Arc;
pub use transfer::{TransferDisplay, ray_nearest_vertex};
use viewport::Viewport;

/// How the app starts.
#[derive(Clone, Debug, Default)]
pub struct AppOptions {
    pub source: Option<PathBuf>,
    pub target: Option<PathBuf>,
    /// Restore the last session's state from eframe storage.
    pub restore_state: bool,
    /// Load the inputs before the first frame (screenshots, tests) instead of in the background.
    pub blocking_load: bool,
    /// Overrides for the view (screenshots).
    pub view: Option<view::ViewSettings>,
    pub alignment: Option<Alignment>,
    pub tab: Option<CentralTab>,
    pub views: Option<ViewsSettings>,
    pub show_cameras: bool,
    pub flow: Option<FlowSettings>,
    /// Override the views stage's automatic re-rendering.
    pub views_auto: Option<bool>,
    /// Run the morph stage as soon as current views exist (screenshots of the Morph tab).
    pub run_morph: bool,
    /// Fit the splats with these settings once the morph is there (runs the morph too).
    pub run_splats: Option<crate::pipeline::splats::train::SplatSettings>,
    /// Start training the flow right away (screenshots of the timeline).
    pub run_flow: bool,
    /// The timeline's starting t.
    pub time: Option<f32>,
    /// Open this session folder (its state replaces the restored one).
    pub session: Option<PathBuf>,
    /// A ground-truth map to load once the shapes are in.
    pub ground_truth: Option<PathBuf>,
    /// Override welding of the inputs.
    pub weld: Option<bool>,
    /// Click the viewport at this window position once the flow is trained (screenshots).
    pub click: Option<(f32, f32)>,
    /// Override whether the refinement runs after the flow.
    pub refine_after_flow: Option<bool>,
    /// Landmark pairs to read once the shapes are in (two `.vts` files, the source's first).
    pub landmarks: Option<(PathBuf, PathBuf)>,
    /// Override the morph's multi-view reconciliation.
    pub multiview: Option<crate::pipeline::morph::consistency::Multiview>,
}

/// What the start-up options change in the state (screenshots, tests, the command line).
fn apply_options(state: &mut StudioState, options: &AppOptions) {
    if let Some(v) = options.view {
        state.view = v;
    }
    if let Some(a) = options.alignment {
        state.alignment = a;
    }
    if let Some(t) = options.tab {
        state.tab = t;
    }
    if let Some(v) = options.views {
        state.views = v;
    }
    if let Some(f) = options.flow {
        state.flow = f;
    }
    if let Some(a) = options.views_auto {
        state.views_auto = a;
    }
    if let Some(w) = options.weld {
        state.weld = w;
    }
    if let Some(r) = options.refine_after_flow {
        state.refine_after_flow = r;
    }
    if let Some(m) = options.multiview {
        state.morph.multiview.mode = m;
    }
    if let Some(t) = options.time {
        state.timeline.t = t.clamp(0.0, 1.0);
        state.timeline.playing = false;
    }
    if options.show_cameras {
        state.show_cameras = true;
        state.camera.fit(glam::Vec3::ZERO, 3.9);
    }
    if options.source.is_some() || options.target.is_some() {
        state.source_path = options.source.clone();
        state.target_path = options.target.clone();
    }
    if state.source_path.is_none()
        && state.target_path.is_none()
        && let Some((a, b)) = demo_pair()
    {
        state.source_path = Some(a);
        state.target_path = Some(b);
    }
}

/// The bundled demo pair: a cow and a bull (CGAL's demo meshes, CC0; see assets/README.md),
/// two different shapes so every stage has something to show.
pub fn demo_pair() -> Option<(PathBuf, PathBuf)> {
    let candidates = [
        std::env::var_os("SRIF_ASSETS").map(PathBuf::from),
        std::env::current_exe().ok().and_then(|e| e.parent().map(|d| d.join("assets"))),
        std::env::current_exe().ok().and_then(|e| e.parent()?.parent()?.parent().map(|d| d.join("assets"))),
        Some(PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("assets")),
        Some(PathBuf::from("assets")),
    ];
    candidates.into_iter().flatten().find_map(|dir| {
        let (a, b) = (dir.join("cow.obj"), dir.join("bull.obj"));
        (a.is_file() && b.is_file()).then_some((a, b))
    })
}

/// What only the UI keeps: layout rectangles, frame timing, thumbnails, the click to replay.
#[derive(Default)]
pub struct UiState {
    pub viewport: ViewportUi,
    pub splats_tab: panels::splats_tab::SplatsTabState,
    pub views_tab: ViewsTabState,
    pub morph_tab: panels::morph_tab::MorphTabState,
    /// Smoothed milliseconds spent building a frame (UI, commands, viewport render).
    frame_ms: f32,
}

/// The application: the document, the UI state, the job runner and the GPU viewport.
pub struct StudioApp {
    pub doc: Document,
    pub ui: UiState,
    pub jobs: JobRunner<Document>,
    viewport: Option<Viewport>,
}

impl std::ops::Deref for StudioApp {
    type Target = Document;
    fn deref(&self) -> &Document {
        &self.doc
    }
}

/// Direct access for tests and scripts; the app itself changes the document only through
/// commands and job completions.
impl std::ops::DerefMut for StudioApp {
    fn deref_mut(&mut self) -> &mut Document {
        &mut self.doc
    }
}

impl StudioApp {
    pub fn new(cc: &eframe::CreationContext<'_>, options: AppOptions) -> StudioApp {
        let state = if options.restore_state {
            cc.storage.and_then(|s| eframe::get_value::<StudioState>(s, eframe::APP_KEY)).unwrap_or_default()
        } else {
            StudioState::default()
        };
        let (viewport, gpu_error) = match &cc.wgpu_render_state {
            Some(rs) => (Some(Viewport::new(rs)), None),
            None => (None, Some("no wgpu device: the 3D viewport is off".to_string())),
        };
        let gpu = viewport.as_ref().map(|v| v.gpu.clone());
        let mut app = StudioApp {
            doc: Document::new(state, options.blocking_load, gpu, stages::builtin_registry()),
            ui: UiState::default(),
            jobs: JobRunner::new(Document::panic_completion),
            viewport,
        };
        app.ui.viewport.gpu_error = gpu_error;
        // A stage of the run registry that no slot shows gets the slot every such stage shares.
        stages::folder::add_folder_slots(&mut app.doc);
        // A session's state replaces the restored one; the options override both.
        if let Some(dir) = &options.session {
            match session::read_session(dir) {
                Ok(ls) => app.doc.adopt_session(dir.clone(), ls),
                Err(e) => app.doc.error(e),
            }
        }
        apply_options(&mut app.doc.state, &options);
        for role in [Role::Source, Role::Target] {
            if let Some(path) = app.doc.path_of(role).cloned() {
                app.start_load(role, path);
            }
        }
        app.doc.restore_when_ready(&mut app.jobs);
        if options.run_morph || options.run_splats.is_some() {
            app.doc.run_when_ready.push(stages::morph::MorphStage::ID);
        }
        if let Some(s) = &options.run_splats {
            app.doc.state.splats = s.clone();
            app.doc.run_when_ready.push(stages::splats::SplatsStage::ID);
        }
        if let (Some((a, b)), Some(s), Some(t)) = (&options.landmarks, &app.doc.source, &app.doc.target) {
            match landmarks::read_vts_files(s, t, a, b) {
                Ok(pairs) => app.doc.state.landmarks = pairs,
                Err(e) => app.doc.error(format!("landmarks not read: {e}")),
            }
        }
        if options.run_flow {
            app.execute(Command::RunStage(stages::flow::FlowStage::ID));
        }
        if let Some(p) = &options.ground_truth
            && let Err(e) = app.doc.load_ground_truth(p)
        {
            app.doc.error(e);
        }
        app.ui.viewport.pending_click = options.click;
        app
    }

    /// The viewport's GPU device (eframe's), while the viewport is on.
    pub fn gpu(&self) -> Option<&GpuContext> {
        self.viewport.as_ref().map(|v| &v.gpu)
    }

    /// After a device loss the viewport's resources are gone: turn the viewport off and say
    /// so, once. Stages that need a GPU make a new device of their own
    /// ([`GpuContext::working_or_new`]); the lost one cannot come back in this process.
    fn check_device(&mut self) {
        let Some(reason) = self.viewport.as_ref().and_then(|v| v.gpu.lost_reason()) else { return };
        self.viewport = None;
        let msg = format!(
            "the GPU device was lost ({reason}): the 3D view is off until SRIF Studio restarts; stages render on a new device"
        );
        self.ui.viewport.gpu_error = Some(msg.clone());
        self.doc.error(msg);
    }

    /// Apply a command now (what the panels' commands go through once per frame).
    pub fn execute(&mut self, command: Command) {
        self.doc.apply(command, &mut self.jobs);
    }

    /// Add a stage through the public slot API (see [`stage::Stage`]).
    pub fn add_stage<S: stage::Stage<Host = Document>>(&mut self) {
        self.doc.add_stage::<S>();
    }

    /// Add a stage of the run folder with no slot of its own (see
    /// [`stages::folder::add_folder_stage`]).
    pub fn add_folder_stage(&mut self, entry: crate::pipeline::stages::RunStage) {
        stages::folder::add_folder_stage(&mut self.doc, entry);
    }

    pub fn start_load(&mut self, role: Role, path: PathBuf) {
        self.execute(Command::Load(role, path));
    }

    /// Start, cancel or wait for the background views render (`force`: now).
    pub fn update_views(&mut self, force: bool) {
        stages::views::update_views(&mut self.doc, &mut self.jobs, force);
    }

    /// Save the session to `dir` on a worker (quiet: an autosave, no message on success).
    pub fn save_session(&mut self, dir: PathBuf, quiet: bool) {
        self.execute(Command::SaveSession { dir, quiet });
    }

    /// Open a session folder: its state, its inputs (loaded anew) and its stage results.
    pub fn open_session(&mut self, dir: PathBuf) {
        self.execute(Command::OpenSession(dir));
    }

    /// What happens when a file dialog returns `path` (tests and scripts call it directly).
    pub fn file_picked(&mut self, purpose: FilePurpose, path: PathBuf) {
        self.execute(Command::FilePicked(purpose, path));
    }

    pub fn load_ground_truth(&mut self, path: &Path) -> Result<(), String> {
        self.doc.load_ground_truth(path)
    }

    /// Work in flight or about to start (a debounced re-render).
    pub fn is_busy(&self) -> bool {
        self.doc.is_busy(&self.jobs)
    }

    /// Where the viewport was last laid out (window coordinates).
    pub fn viewport_rect(&self) -> Option<egui::Rect> {
        self.ui.viewport.rect
    }

    /// A click in the viewport at a window position (what a mouse click does).
    pub fn click_viewport(&mut self, pos: egui::Pos2) {
        if let Some(rect) = self.ui.viewport.rect {
            let command = panels::viewport3d::pick_command(&self.doc, pos, rect);
            self.execute(command);
        }
    }

    fn handle_dropped_files(&mut self, ctx: &egui::Context, out: &mut Vec<Command>) {
        let (dropped, pointer) = ctx.input(|i| (i.raw.dropped_files.clone(), i.pointer.latest_pos()));
        let paths: Vec<PathBuf> =
            dropped.iter().map(|f| f.path().to_path_buf()).filter(|p| !p.as_os_str().is_empty()).collect();
        match paths.as_slice() {
            [] => {}
            [one] => {
                // Empty slot first; else the half of the viewport it was dropped on.
                let role = if self.doc.source.is_none() {
                    Role::Source
                } else if self.doc.target.is_none() {
                    Role::Target
                } else {
                    match (pointer, self.ui.viewport.rect) {
                        (Some(p), Some(r)) if p.x < r.center().x => Role::Source,
                        _ => Role::Target,
                    }
                };
                out.push(Command::Load(role, one.clone()));
            }
            [a, b, ..] => {
                out.push(Command::Load(Role::Source, a.clone()));
                out.push(Command::Load(Role::Target, b.clone()));
            }
        }
    }

    /// The 3D view with its toolbar, in `ui`.
    fn view_3d(&mut self, ui: &mut egui::Ui, display: &Option<Arc<TransferDisplay>>, out: &mut Vec<Command>) {
        panels::viewport3d::view_toolbar(ui, &self.doc, out);
        let selected = self.ui.views_tab.selected;
        panels::viewport3d::viewport_panel(
            ui,
            &self.doc,
            display.clone(),
            self.viewport.as_mut(),
            &mut self.ui.viewport,
            selected,
            out,
        );
    }
}

impl eframe::App for StudioApp {
    fn ui(&mut self, ui: &mut egui::Ui, _frame: &mut eframe::Frame) {
        // What a frame costs: the time spent building it (measured below, shown next frame),
        // not the interval between repaints, which an idle app stretches to seconds.
        let frame_started = std::time::Instant::now();
        let ctx = ui.ctx().clone();
        self.check_device();
        let dt = ctx.input(|i| i.stable_dt).min(0.1);
        if let Some(wait) = self.doc.tick(&mut self.jobs, dt) {
            ctx.request_repaint_after(wait);
        }
        if self.doc.state.timeline.playing {
            ctx.request_repaint();
        }
        let mut out = Vec::new();
        self.handle_dropped_files(&ctx, &mut out);
        // Derived data the panels show (memoised in the document).
        let display = self.doc.transfer_display();
        egui::Panel::top("menu").show(ui, |ui| panels::menu::menu_bar(ui, &self.doc, &mut out));
        let gpu = match &self.viewport {
            Some(vp) => Ok(vp.gpu.adapter_summary()),
            None => Err(self.ui.viewport.gpu_error.clone().unwrap_or_default()),
        };
        let render_ms = self.viewport.as_ref().map_or(0.0, |v| v.last_render_ms);
        egui::Panel::bottom("status").show(ui, |ui| {
            panels::status::status_bar(ui, &self.doc, &self.jobs, gpu, self.ui.frame_ms, render_ms, &mut out)
        });
        egui::Panel::bottom("timeline").show(ui, |ui| panels::timeline::timeline_bar(ui, &self.doc, &mut out));
        egui::Panel::right("pipeline").resizable(true).default_size(260.0).show(ui, |ui| {
            egui::ScrollArea::vertical()
                .show(ui, |ui| panels::pipeline::pipeline_panel(ui, &self.doc, &self.jobs, &mut out));
        });
        egui::Panel::left("inputs").resizable(true).default_size(300.0).show(ui, |ui| {
            egui::ScrollArea::vertical().show(ui, |ui| {
                panels::inputs::inputs_panel(ui, &self.doc, &mut out);
                ui.separator();
                panels::alignment::alignment_panel(ui, &self.doc, &mut out);
            });
        });
        egui::CentralPanel::default().show(ui, |ui| {
            let mut tab = self.doc.state.tab;
            ui.horizontal(|ui| {
                ui.selectable_value(&mut tab, CentralTab::Viewport, "3D view");
                let stale =
                    |id: &str| self.doc.any_stage(id).is_some_and(|s| s.status(&self.doc) == stage::StageStatus::Stale);
                for (t, id, label, stale_label) in [
                    (CentralTab::Views, stages::views::ViewsStage::ID, "Views", "Views (stale)"),
                    (CentralTab::Morph, stages::morph::MorphStage::ID, "Morph", "Morph (stale)"),
                    (CentralTab::Splats, stages::splats::SplatsStage::ID, "Splats", "Splats (stale)"),
                ] {
                    ui.selectable_value(&mut tab, t, if stale(id) { stale_label } else { label });
                }
            });
            if tab != self.doc.state.tab {
                out.push(Command::SetTab(tab));
            }
            ui.separator();
            match self.doc.state.tab {
                CentralTab::Viewport => self.view_3d(ui, &display, &mut out),
                CentralTab::Views | CentralTab::Morph | CentralTab::Splats => {
                    let id = match self.doc.state.tab {
                        CentralTab::Views => stages::views::ViewsStage::ID,
                        CentralTab::Morph => stages::morph::MorphStage::ID,
                        _ => stages::splats::SplatsStage::ID,
                    };
                    let job = self.doc.any_stage(id).and_then(|s| s.job());
                    let progress = job.and_then(|id| self.jobs.progress(id));
                    // Thumbnails on the left, the 3D view on the right, so a click on a
                    // thumbnail visibly moves the camera.
                    let full = ui.available_rect_before_wrap();
                    let split = full.min.x + full.width() * 0.55;
                    let left = egui::Rect::from_min_max(full.min, egui::pos2(split - 4.0, full.max.y));
                    let right = egui::Rect::from_min_max(egui::pos2(split + 4.0, full.min.y), full.max);
                    ui.scope_builder(egui::UiBuilder::new().max_rect(left), |ui| match self.doc.state.tab {
                        CentralTab::Views => {
                            panels::views_tab::views_tab(ui, &self.doc, &mut self.ui.views_tab, progress, &mut out)
                        }
                        CentralTab::Morph => {
                            panels::morph_tab::morph_tab(ui, &self.doc, &mut self.ui.morph_tab, progress, &mut out)
                        }
                        _ => panels::splats_tab::splats_tab(ui, &self.doc, &mut self.ui.splats_tab, progress, &mut out),
                    });
                    ui.scope_builder(egui::UiBuilder::new().max_rect(right), |ui| self.view_3d(ui, &display, &mut out));
                }
            }
        });
        for command in out {
            self.execute(command);
        }
        if self.doc.stage_waiting() {
            ctx.request_repaint_after(std::time::Duration::from_millis(100));
        }
        if self.is_busy() {
            ctx.request_repaint_after(std::time::Duration::from_millis(50));
        }
        let spent = frame_started.elapsed().as_secs_f32() * 1000.0;
        self.ui.frame_ms = if self.ui.frame_ms == 0.0 { spent } else { 0.9 * self.ui.frame_ms + 0.1 * spent };
    }

    fn save(&mut self, storage: &mut dyn eframe::Storage) {
        eframe::set_value(storage, eframe::APP_KEY, &self.doc.state);
    }
}

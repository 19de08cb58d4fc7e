//! The SRIF Studio desktop application (egui + eframe, wgpu).
//!
//! Long work (loading, automatic alignment, file dialogs) runs on worker threads that send
//! one message back; the UI drains the channel every frame and never blocks.

pub mod flow_stage;
pub mod screenshot;
pub mod session;
pub mod viewport;
pub mod views_tab;

use crate::geometry::align::{icp_align, pca_align};
use crate::geometry::io::save_mesh;
pub use crate::pipeline::inputs::{Shape, load_shape};
use crate::geometry::transform::Alignment;
use crate::render::camera::OrbitCamera;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{Receiver, Sender, channel};
use std::sync::Arc;
use crate::pipeline::views::{ShapeFrame, ViewsResult, ViewsSettings, render_views, write_views};
use crate::render::GpuContext;
use viewport::{Layout, SceneKey, ViewSettings, ViewShading, Viewport};
use views_tab::{ViewsAction, ViewsKey, ViewsStage};
use crate::pipeline::flow::weights::FlowWeights;
use crate::pipeline::flow::{FlowSettings, train_flow};
use crate::pipeline::trajectory::TrajectoryCache;
use flow_stage::{FlowKey, FlowMessage, FlowStage, Timeline};

/// Which input a thing belongs to.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum Role {
    Source,
    Target,
}

impl Role {
    pub fn label(self) -> &'static str {
        match self {
            Role::Source => "Source",
            Role::Target => "Target",
        }
    }
}

/// What persists between runs (eframe storage) and goes into alignment files.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(default)]
pub struct StudioState {
    pub source_path: Option<PathBuf>,
    pub target_path: Option<PathBuf>,
    pub alignment: Alignment,
    pub view: ViewSettings,
    pub camera: OrbitCamera,
    pub weld: bool,
    pub views: ViewsSettings,
    pub views_auto: bool,
    pub show_cameras: bool,
    pub tab: CentralTab,
    pub flow: FlowSettings,
    pub timeline: Timeline,
    /// Run stage 5 (non-rigid refinement onto the target) when the flow finishes.
    pub refine_after_flow: bool,
}

/// Flow settings sized for interactive use on a CPU (the method's 4000 steps on 1000 points
/// take about half an hour on two cores; the panel changes them).
pub fn interactive_flow_settings() -> FlowSettings {
    FlowSettings { steps: 600, points: 400, hidden: 64, decay_every: 300, preview_every: 25, ..FlowSettings::default() }
}

/// What the central area shows.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
pub enum CentralTab {
    #[default]
    Viewport,
    Views,
}

impl Default for StudioState {
    fn default() -> Self {
        StudioState {
            source_path: None,
            target_path: None,
            alignment: Alignment::default(),
            view: ViewSettings::default(),
            camera: OrbitCamera::default(),
            weld: true,
            views: ViewsSettings::default(),
            views_auto: true,
            show_cameras: false,
            tab: CentralTab::Viewport,
            flow: interactive_flow_settings(),
            timeline: Timeline::default(),
            refine_after_flow: true,
        }
    }
}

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
    pub view: Option<ViewSettings>,
    pub alignment: Option<Alignment>,
    pub tab: Option<CentralTab>,
    pub views: Option<ViewsSettings>,
    pub show_cameras: bool,
    pub flow: Option<FlowSettings>,
    /// Override the views stage's automatic re-rendering.
    pub views_auto: Option<bool>,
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

/// The bundled demo pair: two teapots from different packages (see assets/README.md).
pub fn demo_pair() -> Option<(PathBuf, PathBuf)> {
    let candidates = [
        std::env::var_os("SRIF_ASSETS").map(PathBuf::from),
        std::env::current_exe().ok().and_then(|e| e.parent().map(|d| d.join("assets"))),
        std::env::current_exe().ok().and_then(|e| e.parent()?.parent()?.parent().map(|d| d.join("assets"))),
        Some(PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("assets")),
        Some(PathBuf::from("assets")),
    ];
    candidates.into_iter().flatten().find_map(|dir| {
        let (a, b) = (dir.join("teapot_a.obj"), dir.join("teapot_b.obj"));
        (a.is_file() && b.is_file()).then_some((a, b))
    })
}

enum JobResult {
    Loaded { role: Role, path: PathBuf, result: Result<Shape, String> },
    AutoAlign { method: &'static str, result: Result<(Alignment, String), String> },
    PickedFile { purpose: FilePurpose, path: Option<PathBuf> },
    Saved { what: String, result: Result<(), String> },
    Views { key: ViewsKey, result: Result<ViewsResult, String> },
    Flow { key: FlowKey, result: Result<(FlowWeights, TrajectoryCache, bool), String> },
    /// A flow read from a session, with its trajectory cache (finished = training completed).
    RestoredFlow { key: FlowKey, result: Result<(FlowWeights, TrajectoryCache, bool), String> },
    SessionSaved { dir: PathBuf, quiet: bool, result: Result<String, String> },
    /// The exact (integrated) pose for a shown pose, replacing its Hermite approximation.
    ExactPose { pose: (u64, u64, f32, bool), positions: Vec<glam::Vec3> },
    /// Stage 5 finished for the flow with this cache generation.
    Refined { generation: u64, result: Option<crate::pipeline::refine::RefineOutcome> },
    Exported { what: String, result: Result<String, String> },
}

#[derive(Clone, Copy, Debug)]
pub enum FilePurpose {
    Open(Role),
    SaveAlignment,
    LoadAlignment,
    ExportTarget,
    SaveViews,
    ExportDeformed,
    OpenSession,
    SaveSessionAs,
    ExportMorphGlb,
    ExportGif,
    ExportPngSweep,
    ExportMaps,
    LoadGroundTruth,
}

struct RunningJob {
    id: u64,
    label: String,
    ctl: JobCtl,
}

/// What a worker sees of its job: the cancel flag and where to report progress.
#[derive(Clone, Default)]
pub struct JobCtl {
    cancelled: Arc<AtomicBool>,
    /// Progress in millionths of the whole.
    progress: Arc<std::sync::atomic::AtomicU32>,
}

impl JobCtl {
    pub fn cancel_flag(&self) -> &AtomicBool {
        &self.cancelled
    }
    pub fn is_cancelled(&self) -> bool {
        self.cancelled.load(Ordering::Relaxed)
    }
    pub fn set_progress(&self, fraction: f32) {
        self.progress.store((fraction.clamp(0.0, 1.0) * 1e6) as u32, Ordering::Relaxed);
    }
    pub fn progress(&self) -> f32 {
        self.progress.load(Ordering::Relaxed) as f32 / 1e6
    }
}

/// The application.
pub struct StudioApp {
    pub state: StudioState,
    pub source: Option<Shape>,
    pub target: Option<Shape>,
    viewport: Option<Viewport>,
    gpu_error: Option<String>,
    jobs_tx: Sender<(u64, JobResult)>,
    jobs_rx: Receiver<(u64, JobResult)>,
    running: Vec<RunningJob>,
    next_job: u64,
    /// Messages for the user, newest last; errors stay until dismissed.
    pub messages: Vec<(bool, String)>,
    pub views: ViewsStage,
    pub flow: FlowStage,
    /// The source as shown: deformed by the flow at the timeline's t (None: at rest).
    pub shown_source: Option<Vec<glam::Vec3>>,
    shown_pose: Option<(u64, u64, f32, bool)>,
    viewport_rect: Option<egui::Rect>,
    frame_ms: f32,
    last_frame: Option<std::time::Instant>,
    /// The session folder that Save and autosave write to.
    pub session_dir: Option<PathBuf>,
    /// A flow read from a session, waiting for both inputs to load (current = not stale).
    pending_flow: Option<(FlowWeights, session::FlowRecord, bool)>,
    /// The refined end state that came with it (the target's original frame).
    pending_refined: Option<Vec<glam::Vec3>>,
    /// Views read from a session, shown once both inputs are in (no re-render).
    pending_views: Option<crate::pipeline::views::ViewsResult>,
    /// What the last session save wrote (state JSON, flow cache generation) and when.
    autosaved: Option<(String, u64)>,
    last_autosave: std::time::Instant,
    saving_session: bool,
    blocking: bool,
    /// Nearest-vertex maps (s2t, t2s) of the flow's end state, and what they were made from.
    transfer_maps: Option<(TransferKey, Arc<(Vec<usize>, Vec<usize>)>)>,
    /// Meshes coloured for the transfer views, memoised by what they depend on.
    transfer_display: Option<(u64, Arc<TransferDisplay>)>,
    /// A ground-truth map loaded by the user: target vertex of every source vertex.
    pub ground_truth: Option<(PathBuf, Vec<usize>)>,
    /// The vertex clicked last: (on the source?, vertex), and its match on the other shape.
    pub picked: Option<Pick>,
    /// A click to apply once the flow is there (AppOptions::click).
    pending_click: Option<(f32, f32)>,
    /// The pose whose exact positions are shown (None: the Hermite sample is shown), when the
    /// shown pose last changed, and whether an exact evaluation is running.
    pub exact_pose: Option<(u64, u64, f32, bool)>,
    pose_changed_at: std::time::Instant,
    exact_running: bool,
}

/// What the transfer maps were computed from.
type TransferKey = (u64, u64, Alignment);

/// A clicked vertex and its match through the current maps.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Pick {
    pub on_source: bool,
    pub source_vertex: usize,
    pub target_vertex: usize,
}

/// Source and target coloured for a transfer view.
pub struct TransferDisplay {
    pub source: crate::geometry::Mesh,
    pub target: crate::geometry::Mesh,
    pub surface: viewport::Surface,
    pub texture: Option<image::RgbaImage>,
    pub source_caption: String,
    pub target_caption: String,
    /// The error colour bar's top value, in the error view.
    pub error_max: Option<f32>,
    /// Mean target error, in the error view with a map.
    pub mean_error: Option<f32>,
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
        let (jobs_tx, jobs_rx) = channel();
        let mut app = StudioApp {
            state,
            source: None,
            target: None,
            viewport,
            gpu_error,
            jobs_tx,
            jobs_rx,
            running: Vec::new(),
            next_job: 1,
            messages: Vec::new(),
            views: ViewsStage::default(),
            flow: FlowStage::default(),
            shown_source: None,
            shown_pose: None,
            viewport_rect: None,
            frame_ms: 0.0,
            last_frame: None,
            session_dir: None,
            pending_flow: None,
            pending_refined: None,
            pending_views: None,
            autosaved: None,
            last_autosave: std::time::Instant::now(),
            saving_session: false,
            blocking: options.blocking_load,
            transfer_maps: None,
            transfer_display: None,
            ground_truth: None,
            picked: None,
            pending_click: None,
            exact_pose: None,
            pose_changed_at: std::time::Instant::now(),
            exact_running: false,
        };
        // A session's state replaces the restored one; the options override both.
        if let Some(dir) = &options.session {
            match session::read_session(dir) {
                Ok(ls) => app.adopt_session(dir.clone(), ls),
                Err(e) => app.error(e),
            }
        }
        apply_options(&mut app.state, &options);
        for role in [Role::Source, Role::Target] {
            if let Some(path) = app.path_of(role).cloned() {
                if options.blocking_load {
                    let result = load_shape(&path, app.state.weld);
                    app.apply_loaded(role, path, result);
                } else {
                    app.start_load(role, path);
                }
            }
        }
        app.restore_pending_flow();
        if options.run_flow {
            app.start_flow();
        }
        if let Some(p) = &options.ground_truth
            && let Err(e) = app.load_ground_truth(p)
        {
            app.error(e);
        }
        app.pending_click = options.click;
        app
    }

    /// Once both inputs are in, turn a flow read from a session into the flow stage's result
    /// (the trajectory cache is built on a worker unless loading blocks).
    fn restore_pending_flow(&mut self) {
        if self.pending_flow.is_none() || self.source.is_none() || self.target.is_none() {
            return;
        }
        let Some((weights, record, current)) = self.pending_flow.take() else { return };
        let Some(mut key) = self.flow_key() else { return };
        if !current {
            // A key no input has: the stage shows the flow, marked stale.
            key.source_generation = 0;
            key.settings = record.settings;
            key.alignment = record.alignment;
        }
        let Some(s) = &self.source else { return };
        let points = s.normalized.mesh.positions.clone();
        let finished = record.finished;
        let build = move || {
            let cache = TrajectoryCache::build(&weights, &points, 33, 32);
            (weights, cache, finished)
        };
        if self.blocking {
            let (w, cache, finished) = build();
            self.accept_restored_flow(key, w, cache, finished);
        } else {
            self.spawn_job("Restoring the flow", move |_| JobResult::RestoredFlow { key, result: Ok(build()) });
        }
    }

    fn accept_restored_flow(&mut self, key: FlowKey, w: FlowWeights, cache: TrajectoryCache, finished: bool) {
        self.flow.accept(key, w, cache);
        self.flow.finished = finished;
        if let (Some(refined), Some(t)) = (self.pending_refined.take(), &self.target) {
            let aligned_from_original = t.original_from_aligned(&self.state.alignment).inverse();
            let r: Vec<glam::Vec3> = refined.iter().map(|&p| aligned_from_original.transform_point3(p)).collect();
            if self.flow.cache.as_ref().is_some_and(|c| c.vertex_count() == r.len()) {
                self.flow.refined = Some((self.flow.cache_generation, Arc::new(r)));
            }
        }
        let stale = self.flow.is_stale(self.flow_key());
        self.info(if stale { "flow restored from the session (stale: its inputs or settings changed)" } else { "flow restored from the session" });
    }

    /// Save the session to `dir` on a worker (quiet: an autosave, no message on success).
    pub fn save_session(&mut self, dir: PathBuf, quiet: bool) {
        if self.saving_session {
            return;
        }
        let state = self.state.clone();
        let flow = match (&self.flow.weights, self.flow.key) {
            (Some(w), Some(k)) if self.flow.running.is_none() => Some((w.clone(), k.settings, k.alignment, self.flow.finished)),
            _ => None,
        };
        let (source_welded, source_vertices) = self.source.as_ref().map_or((false, 0), |s| {
            (s.loaded.report.was_welded(), s.normalized.mesh.vertex_count())
        });
        let original_from_aligned = self.target.as_ref().map_or(glam::Affine3A::IDENTITY, |t| {
            t.original_from_aligned(&self.state.alignment)
        });
        let frame = |sh: &Shape, a: Option<Alignment>| ShapeFrame { path: Some(sh.loaded.path.clone()), normalization: sh.normalized.normalization, alignment: a };
        let views = match (self.views.result.clone(), &self.source, &self.target) {
            (Some(r), Some(s), Some(t)) => Some((r, frame(s, None), frame(t, Some(self.views.result_key.map(|k| k.alignment).unwrap_or(self.state.alignment))))),
            _ => None,
        };
        let refined = match (&self.flow.refined, &self.flow.cache, &self.source) {
            (Some((_, r)), Some(c), Some(s)) if self.flow.is_refined() => Some((r.to_vec(), c.sample(1.0), s.normalized.mesh.faces.clone())),
            _ => None,
        };
        self.saving_session = true;
        self.autosaved = Some((serde_json::to_string(&self.state).unwrap_or_default(), self.flow.result_generation()));
        self.last_autosave = std::time::Instant::now();
        self.spawn_job(if quiet { "Autosaving the session" } else { "Saving the session" }, move |_| {
            let outputs = session::SessionOutputs {
                flow: flow.as_ref().map(|(w, s, a, f)| (&**w, *s, *a, *f)),
                source_welded,
                source_vertices,
                original_from_aligned,
                views: views.as_ref().map(|(r, s, t)| (&**r, s.clone(), t.clone())),
                refined,
            };
            let result = session::save_session(&dir, &state, &outputs).map(|f| {
                format!("{} (flow {}, views {})", dir.display(), if f.flow.is_some() { "saved" } else { "none" }, if f.views.is_some() { "saved" } else { "none" })
            });
            JobResult::SessionSaved { dir, quiet, result }
        });
    }

    /// Autosave every 10 s while a session folder is set and something changed.
    fn autosave(&mut self) {
        let Some(dir) = self.session_dir.clone() else { return };
        if self.last_autosave.elapsed() < std::time::Duration::from_secs(10) || self.flow.running.is_some() || self.saving_session {
            return;
        }
        let now = (serde_json::to_string(&self.state).unwrap_or_default(), self.flow.result_generation());
        if self.flow.refine_running.is_some() {
            return;
        }
        if self.autosaved.as_ref() != Some(&now) {
            self.save_session(dir, true);
        } else {
            self.last_autosave = std::time::Instant::now();
        }
    }

    /// Take what a session held: its state, the stage results that wait for the inputs, its
    /// folder for saving; what could not be restored becomes messages.
    fn adopt_session(&mut self, dir: PathBuf, ls: session::LoadedSession) {
        let current = ls.flow_is_current();
        for p in &ls.problems {
            self.error(format!("session: {p}"));
        }
        self.state = ls.state;
        self.pending_flow = ls.flow.map(|(w, r)| (w, r, current));
        self.pending_refined = ls.refined.filter(|_| current);
        self.pending_views = ls.views;
        self.info(format!("session {} opened", dir.display()));
        self.session_dir = Some(dir);
    }

    /// Open a session folder: its state, its inputs (loaded anew) and its flow.
    pub fn open_session(&mut self, dir: PathBuf) {
        match session::read_session(&dir) {
            Ok(ls) => {
                self.flow = FlowStage::default();
                self.views = ViewsStage::default();
                self.shown_source = None;
                self.source = None;
                self.target = None;
                self.adopt_session(dir, ls);
                for role in [Role::Source, Role::Target] {
                    if let Some(p) = self.path_of(role).cloned() {
                        self.start_load(role, p);
                    }
                }
                self.autosaved = Some((serde_json::to_string(&self.state).unwrap_or_default(), 0));
            }
            Err(e) => self.error(e),
        }
    }

    /// The current flow as a run, for the exporters (the source is read again from its file).
    fn current_run(&self) -> Result<crate::pipeline::export::RunDir, String> {
        let (Some(w), Some(s), Some(t)) = (&self.flow.weights, &self.source, &self.target) else {
            return Err("nothing to export: train the flow first".into());
        };
        let original_from_aligned = t.original_from_aligned(&self.state.alignment);
        let source = load_shape(&s.loaded.path, self.state.weld)?;
        // The refinement's correction, as a vector field in the target's original frame.
        let refinement_offset = self.flow.refinement_offset().map(|off| off.iter().map(|&d| original_from_aligned.transform_vector3(d)).collect());
        Ok(crate::pipeline::export::RunDir {
            dir: PathBuf::new(),
            source,
            weights: (**w).clone(),
            original_from_aligned,
            refinement_offset,
            steps_per_unit: 16,
        })
    }

    fn path_of(&self, role: Role) -> Option<&PathBuf> {
        match role {
            Role::Source => self.state.source_path.as_ref(),
            Role::Target => self.state.target_path.as_ref(),
        }
    }

    pub fn shape(&self, role: Role) -> Option<&Shape> {
        match role {
            Role::Source => self.source.as_ref(),
            Role::Target => self.target.as_ref(),
        }
    }

    /// The target's current world-from-normalised transform.
    pub fn target_transform(&self) -> glam::Mat4 {
        glam::Mat4::from(self.state.alignment.to_affine())
    }

    /// Work in flight or about to start (a debounced re-render).
    pub fn is_busy(&self) -> bool {
        !self.running.is_empty() || self.views.is_waiting()
    }

    fn info(&mut self, msg: impl Into<String>) {
        self.messages.push((false, msg.into()));
    }
    fn error(&mut self, msg: impl Into<String>) {
        let msg = msg.into();
        log::error!("{msg}");
        self.messages.push((true, msg));
    }

    /// Run `work` on a worker thread; a panic inside becomes an error message, not a crash.
    fn spawn_job<F>(&mut self, label: impl Into<String>, work: F)
    where
        F: FnOnce(&JobCtl) -> JobResult + Send + 'static,
    {
        let id = self.next_job;
        self.next_job += 1;
        let ctl = JobCtl::default();
        let label = label.into();
        self.running.push(RunningJob { id, label: label.clone(), ctl: ctl.clone() });
        let tx = self.jobs_tx.clone();
        let spawned = std::thread::Builder::new().name(format!("job-{id}")).spawn(move || {
            let outcome = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| work(&ctl)));
            let result = outcome.unwrap_or_else(|panic| {
                let text = panic
                    .downcast_ref::<String>()
                    .cloned()
                    .or_else(|| panic.downcast_ref::<&str>().map(|s| s.to_string()))
                    .unwrap_or_else(|| "unknown".into());
                JobResult::Saved { what: label, result: Err(format!("internal error: {text}")) }
            });
            let _ = tx.send((id, result));
        });
        if let Err(e) = spawned {
            self.running.retain(|j| j.id != id);
            self.error(format!("cannot start a worker thread: {e}"));
        }
    }

    pub fn start_load(&mut self, role: Role, path: PathBuf) {
        let weld = self.state.weld;
        let label = format!("Loading {} {}", role.label().to_lowercase(), path.display());
        self.spawn_job(label, move |_| {
            let result = load_shape(&path, weld);
            JobResult::Loaded { role, path, result }
        });
    }

    fn apply_loaded(&mut self, role: Role, path: PathBuf, result: Result<Shape, String>) {
        match result {
            Ok(shape) => {
                let r = &shape.loaded.report;
                self.info(format!("{}: {} ({} vertices, {} faces)", role.label(), path.display(), r.vertices, r.faces));
                match role {
                    Role::Source => {
                        self.state.source_path = Some(path);
                        self.source = Some(shape);
                    }
                    Role::Target => {
                        self.state.target_path = Some(path);
                        self.target = Some(shape);
                    }
                }
            }
            // The shape that was there stays: a bad file loses nothing.
            Err(e) => self.error(e),
        }
    }

    fn drain_jobs(&mut self, ctx: &egui::Context) {
        while let Ok((id, result)) = self.jobs_rx.try_recv() {
            let Some(pos) = self.running.iter().position(|j| j.id == id) else { continue };
            let job = self.running.remove(pos);
            if self.views.running.is_some_and(|(vid, _)| vid == id) {
                self.views.running = None;
            }
            if self.flow.running.is_some_and(|(fid, _)| fid == id) {
                self.flow.running = None;
            }
            if let JobResult::Flow { key, result } = result {
                match result {
                    Ok((w, cache, cancelled)) => {
                        self.flow.accept(key, w, cache);
                        if cancelled {
                            self.flow.finished = false;
                            self.info("flow: cancelled; showing the network as it was");
                        } else {
                            self.info("flow trained");
                            if self.state.refine_after_flow {
                                self.start_refine();
                            }
                        }
                    }
                    Err(e) => self.error(format!("flow: {e}")),
                }
                continue;
            }
            if let JobResult::ExactPose { pose, positions } = result {
                self.exact_running = false;
                if self.shown_pose == Some(pose) && self.shown_source.as_ref().is_some_and(|p| p.len() == positions.len()) {
                    self.shown_source = Some(positions);
                    self.exact_pose = Some(pose);
                    if let Some(vp) = self.viewport.as_mut() {
                        vp.invalidate_source_pose();
                    }
                }
                continue;
            }
            if let JobResult::Refined { generation, result } = result {
                self.flow.refine_running = None;
                match result {
                    Some(r) if !r.cancelled => {
                        self.flow.refine_report = Some((r.chamfer_before, r.chamfer_after, r.iterations));
                        self.info(format!("refinement: Chamfer {:.5} -> {:.5} in {} iterations", r.chamfer_before, r.chamfer_after, r.iterations));
                        self.flow.refined = Some((generation, Arc::new(r.positions)));
                        self.shown_pose = None;
                    }
                    Some(_) => self.info("refinement: cancelled"),
                    None => self.error("refinement: the shapes are too small to refine"),
                }
                continue;
            }
            if let JobResult::RestoredFlow { key, result } = result {
                match result {
                    Ok((w, cache, finished)) => self.accept_restored_flow(key, w, cache, finished),
                    Err(e) => self.error(format!("flow: {e}")),
                }
                continue;
            }
            if let JobResult::SessionSaved { dir, quiet, result } = result {
                self.saving_session = false;
                match result {
                    Ok(summary) => {
                        if !quiet {
                            self.info(format!("session saved: {summary}"));
                        }
                        self.session_dir = Some(dir);
                    }
                    Err(e) => self.error(format!("session not saved: {e}")),
                }
                continue;
            }
            if let JobResult::Views { key, result } = result {
                match result {
                    Ok(r) if !job.ctl.is_cancelled() => {
                        let n = r.cameras.len();
                        self.views.accept(ctx, key, r);
                        self.info(format!("rendered {n} views of both shapes"));
                    }
                    Ok(_) => {}
                    Err(e) if !job.ctl.is_cancelled() => self.error(format!("views: {e}")),
                    Err(_) => {}
                }
                continue;
            }
            if job.ctl.is_cancelled() {
                self.info(format!("{}: cancelled", job.label));
                continue;
            }
            match result {
                JobResult::Loaded { role, path, result } => self.apply_loaded(role, path, result),
                JobResult::AutoAlign { method, result } => match result {
                    Ok((a, summary)) => {
                        self.state.alignment = a;
                        self.info(format!("{method}: {summary}"));
                    }
                    Err(e) => self.error(format!("{method}: {e}")),
                },
                JobResult::PickedFile { purpose, path: Some(path) } => self.file_picked(purpose, path),
                JobResult::PickedFile { path: None, .. } => {}
                JobResult::Saved { what, result } => match result {
                    Ok(()) => self.info(format!("saved {what}")),
                    Err(e) => self.error(format!("{what}: {e}")),
                },
                JobResult::Exported { what, result } => match result {
                    Ok(summary) => self.info(format!("{what}: {summary}")),
                    Err(e) => self.error(format!("{what}: {e}")),
                },
                JobResult::Views { .. } | JobResult::Flow { .. } | JobResult::RestoredFlow { .. } | JobResult::SessionSaved { .. } | JobResult::Refined { .. } | JobResult::ExactPose { .. } => {}
            }
        }
    }

    fn cancel_jobs(&mut self) {
        for j in &self.running {
            j.ctl.cancelled.store(true, Ordering::Relaxed);
        }
    }

    fn pick_file(&mut self, purpose: FilePurpose) {
        let save = matches!(
            purpose,
            FilePurpose::SaveAlignment | FilePurpose::ExportTarget | FilePurpose::ExportDeformed | FilePurpose::ExportMorphGlb | FilePurpose::ExportGif | FilePurpose::ExportMaps
        );
        let folder = matches!(purpose, FilePurpose::SaveViews | FilePurpose::OpenSession | FilePurpose::SaveSessionAs | FilePurpose::ExportPngSweep);
        self.spawn_job("File dialog", move |_| {
            let mut dialog = rfd::FileDialog::new();
            dialog = match purpose {
                FilePurpose::Open(_) => dialog.add_filter("Meshes", &["obj", "ply", "off", "glb", "gltf"]),
                FilePurpose::SaveAlignment | FilePurpose::LoadAlignment => dialog.add_filter("Alignment", &["json"]),
                FilePurpose::ExportTarget | FilePurpose::ExportDeformed => dialog.add_filter("Meshes", &["obj", "ply", "off", "glb"]),
                FilePurpose::ExportMorphGlb => dialog.add_filter("glTF binary", &["glb"]),
                FilePurpose::ExportGif => dialog.add_filter("Animated GIF", &["gif"]),
                FilePurpose::ExportMaps | FilePurpose::LoadGroundTruth => dialog.add_filter("Map (one index per line)", &["txt"]),
                FilePurpose::SaveViews | FilePurpose::OpenSession | FilePurpose::SaveSessionAs | FilePurpose::ExportPngSweep => dialog,
            };
            let path = if folder {
                dialog.pick_folder()
            } else if save {
                dialog.save_file()
            } else {
                dialog.pick_file()
            };
            JobResult::PickedFile { purpose, path }
        });
    }

    /// What happens when a file dialog returns `path` (tests and scripts call it directly).
    pub fn file_picked(&mut self, purpose: FilePurpose, path: PathBuf) {
        match purpose {
            FilePurpose::Open(role) => self.start_load(role, path),
            FilePurpose::SaveAlignment => {
                let alignment = self.state.alignment;
                self.spawn_job("Saving alignment", move |_| JobResult::Saved {
                    what: path.display().to_string(),
                    result: save_alignment(&path, &alignment),
                });
            }
            FilePurpose::LoadAlignment => match load_alignment(&path) {
                Ok(a) => {
                    self.state.alignment = a;
                    self.info(format!("alignment read from {}", path.display()));
                }
                Err(e) => self.error(e),
            },
            FilePurpose::SaveViews => {
                let (Some(result), Some(s), Some(t)) = (self.views.result.clone(), &self.source, &self.target) else {
                    self.error("no views to save");
                    return;
                };
                let frame = |sh: &Shape, a: Option<Alignment>| ShapeFrame {
                    path: Some(sh.loaded.path.clone()),
                    normalization: sh.normalized.normalization,
                    alignment: a,
                };
                let alignment = self.views.result_key.map(|k| k.alignment).unwrap_or(self.state.alignment);
                let (sf, tf) = (frame(s, None), frame(t, Some(alignment)));
                self.spawn_job("Saving views", move |_| JobResult::Saved {
                    what: path.display().to_string(),
                    result: write_views(&result, &path, &sf, &tf).map_err(|e| e.to_string()),
                });
            }
            FilePurpose::ExportDeformed => match self.deformed_source_mesh() {
                Some(mesh) => {
                    self.spawn_job("Exporting the deformed source", move |_| JobResult::Saved {
                        what: path.display().to_string(),
                        result: save_mesh(&mesh, &path).map_err(|e| e.to_string()),
                    });
                }
                None => self.error("nothing to export: train the flow first"),
            },
            FilePurpose::OpenSession => self.open_session(path),
            FilePurpose::LoadGroundTruth => {
                if let Err(e) = self.load_ground_truth(&path) {
                    self.error(e);
                }
            }
            FilePurpose::SaveSessionAs => self.save_session(path, false),
            FilePurpose::ExportMorphGlb | FilePurpose::ExportGif | FilePurpose::ExportPngSweep => {
                let run = match self.current_run() {
                    Ok(r) => r,
                    Err(e) => return self.error(e),
                };
                let what = path.display().to_string();
                self.spawn_job(format!("Exporting {what}"), move |ctl| {
                    use crate::pipeline::export::{render_sweep, write_gif, write_morph_glb};
                    let frames = 24;
                    let result = (|| -> Result<String, String> {
                        match purpose {
                            FilePurpose::ExportMorphGlb => {
                                write_morph_glb(&run, &path, frames, 3.0).map_err(|e| e.to_string())?;
                                Ok(format!("{} morph targets, 3 s animation", frames - 1))
                            }
                            _ => {
                                ctl.set_progress(0.1);
                                let images = render_sweep(&run, frames, 480, 480).map_err(|e| e.to_string())?;
                                ctl.set_progress(0.8);
                                if matches!(purpose, FilePurpose::ExportGif) {
                                    write_gif(&images, &path, 3000 / frames as u32).map_err(|e| e.to_string())?;
                                } else {
                                    std::fs::create_dir_all(&path).map_err(|e| e.to_string())?;
                                    for (k, img) in images.iter().enumerate() {
                                        let p = path.join(format!("frame_{k:03}.png"));
                                        crate::geometry::io::atomic_write(&p, |w| img.write_to(w, image::ImageFormat::Png).map_err(|e| std::io::Error::other(e.to_string())))
                                            .map_err(|e| format!("{}: {e}", p.display()))?;
                                    }
                                }
                                Ok(format!("{} frames", images.len()))
                            }
                        }
                    })();
                    JobResult::Exported { what, result }
                });
            }
            FilePurpose::ExportMaps => {
                let (Some(shown), Some(t)) = (&self.shown_source, &self.target) else {
                    return self.error("no maps yet: train the flow first");
                };
                let deformed = shown.clone();
                let target = t.aligned(&self.state.alignment).positions;
                let what = path.display().to_string();
                self.spawn_job("Exporting the maps", move |_| {
                    let result = (|| -> Result<String, String> {
                        let (s2t, t2s) = crate::pipeline::register::correspondence(&deformed, &target).ok_or("empty shapes")?;
                        let t2s_path = path.with_file_name(format!("{}_t2s.txt", path.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default()));
                        crate::pipeline::register::write_map(&path, &s2t).map_err(|e| e.to_string())?;
                        crate::pipeline::register::write_map(&t2s_path, &t2s).map_err(|e| e.to_string())?;
                        Ok(format!("source-to-target ({} lines) and {} ({} lines), nearest vertices at the current t", s2t.len(), t2s_path.display(), t2s.len()))
                    })();
                    JobResult::Exported { what, result }
                });
            }
            FilePurpose::ExportTarget => {
                let Some(t) = &self.target else {
                    self.error("no target to export");
                    return;
                };
                let mesh = self.state.alignment.apply_to_mesh(&t.normalized.mesh);
                self.spawn_job("Exporting target", move |_| JobResult::Saved {
                    what: path.display().to_string(),
                    result: save_mesh(&mesh, &path).map_err(|e| e.to_string()),
                });
            }
        }
    }

    fn start_auto_align(&mut self, icp: bool) {
        let (Some(s), Some(t)) = (&self.source, &self.target) else {
            self.error("automatic alignment needs both a source and a target");
            return;
        };
        let src = s.normalized.mesh.positions.clone();
        let tgt = t.normalized.mesh.positions.clone();
        let current = self.state.alignment;
        let method = if icp { "ICP" } else { "PCA" };
        self.spawn_job(format!("{method} alignment"), move |_| {
            let result = if icp {
                icp_align(&src, &tgt, &current, 60, false)
                    .map(|r| (r.alignment, format!("RMS {:.4} -> {:.4} in {} iterations", r.rms_before, r.rms_after, r.iterations)))
                    .ok_or_else(|| "not enough points".to_string())
            } else {
                pca_align(&src, &tgt, &current).map(|a| (a, "principal axes matched".to_string())).ok_or_else(|| "not enough points".to_string())
            };
            JobResult::AutoAlign { method, result }
        });
    }

    fn handle_dropped_files(&mut self, ctx: &egui::Context) {
        let (dropped, pointer) = ctx.input(|i| (i.raw.dropped_files.clone(), i.pointer.latest_pos()));
        let paths: Vec<PathBuf> = dropped
            .iter()
            .map(|f| f.path().to_path_buf())
            .filter(|p| !p.as_os_str().is_empty())
            .collect();
        match paths.as_slice() {
            [] => {}
            [one] => {
                // Empty slot first; else the half of the viewport it was dropped on.
                let role = if self.source.is_none() {
                    Role::Source
                } else if self.target.is_none() {
                    Role::Target
                } else {
                    match (pointer, self.viewport_rect) {
                        (Some(p), Some(r)) if p.x < r.center().x => Role::Source,
                        _ => Role::Target,
                    }
                };
                self.start_load(role, one.clone());
            }
            [a, b, ..] => {
                self.start_load(Role::Source, a.clone());
                self.start_load(Role::Target, b.clone());
            }
        }
    }

    fn height_range(&self) -> (f32, f32) {
        let affine = self.state.alignment.to_affine();
        let mut lo = f32::INFINITY;
        let mut hi = f32::NEG_INFINITY;
        if let Some(s) = &self.source {
            for p in &s.normalized.mesh.positions {
                lo = lo.min(p.z);
                hi = hi.max(p.z);
            }
        }
        if let Some(t) = &self.target {
            for p in &t.normalized.mesh.positions {
                let z = affine.transform_point3(*p).z;
                lo = lo.min(z);
                hi = hi.max(z);
            }
        }
        if lo < hi { (lo, hi) } else { (-1.0, 1.0) }
    }

    /// What the views stage would be rendered from now (None until both inputs are loaded).
    pub fn views_key(&self) -> Option<ViewsKey> {
        let (s, t) = (self.source.as_ref()?, self.target.as_ref()?);
        Some(ViewsKey { source_generation: s.generation, target_generation: t.generation, alignment: self.state.alignment, settings: self.state.views })
    }

    /// Start, cancel or wait for the background views render.
    pub fn update_views(&mut self, force: bool) {
        let key = self.views_key();
        match self.views.plan(key, self.state.views_auto, force, std::time::Instant::now()) {
            ViewsAction::None => {}
            ViewsAction::CancelRunning(id) => {
                if let Some(j) = self.running.iter().find(|j| j.id == id) {
                    j.ctl.cancelled.store(true, Ordering::Relaxed);
                }
            }
            ViewsAction::Start(key) => {
                let (Some(s), Some(t)) = (&self.source, &self.target) else { return };
                let source = s.normalized.mesh.clone();
                let target = t.aligned(&key.alignment);
                // The viewport's device when there is one: one device for the whole app.
                let gpu = self.viewport.as_ref().map(|v| v.gpu.clone());
                let id = self.next_job;
                self.spawn_job(format!("Rendering {} views", key.settings.views), move |ctl| {
                    let result = (|| {
                        let gpu = match gpu {
                            Some(g) => g,
                            None => GpuContext::headless().map_err(|e| e.to_string())?,
                        };
                        render_views(&gpu, &source, &target, &key.settings, &mut |done, total| ctl.set_progress(done as f32 / total as f32), ctl.cancel_flag())
                            .map_err(|e| e.to_string())
                    })();
                    JobResult::Views { key, result }
                });
                self.views.running = Some((id, key));
            }
        }
    }

    pub fn flow_key(&self) -> Option<FlowKey> {
        let (s, t) = (self.source.as_ref()?, self.target.as_ref()?);
        Some(FlowKey { source_generation: s.generation, target_generation: t.generation, alignment: self.state.alignment, settings: self.state.flow })
    }

    /// Train the flow on a worker; losses and previews stream back through the stage's channel.
    pub fn start_flow(&mut self) {
        let Some(key) = self.flow_key() else {
            self.error("the flow needs a source and a target");
            return;
        };
        if self.flow.running.is_some() {
            return;
        }
        let (Some(s), Some(t)) = (&self.source, &self.target) else { return };
        let source = s.normalized.mesh.clone();
        let target = t.aligned(&key.alignment).positions;
        let tx = self.flow.tx.clone();
        let id = self.next_job;
        self.spawn_job("Training the flow", move |ctl| {
            let mut on_progress = |p: &crate::pipeline::flow::TrainProgress, preview: Option<&FlowWeights>| {
                ctl.set_progress(p.step as f32 / p.steps.max(1) as f32);
                let _ = tx.send(FlowMessage::Progress(*p));
                if let Some(w) = preview {
                    // A coarse cache is enough to watch the flow take shape.
                    let cache = TrajectoryCache::build(w, &source.positions, 5, 16);
                    let _ = tx.send(FlowMessage::Preview(Arc::new(w.clone()), Arc::new(cache)));
                }
            };
            let result = train_flow(&source.positions, &source.faces, &target, &[], &key.settings, &mut on_progress, ctl.cancel_flag())
                .map(|out| {
                    let cache = TrajectoryCache::build(&out.weights, &source.positions, 33, 32);
                    (out.weights, cache, out.cancelled)
                })
                .map_err(|e| e.to_string());
            JobResult::Flow { key, result }
        });
        self.flow.start(id, key);
    }

    /// Stage 5 on a worker: the flow's end state refined onto the aligned target.
    pub fn start_refine(&mut self) {
        let (Some(cache), Some(t)) = (self.flow.cache.clone(), &self.target) else {
            self.error("the refinement needs a trained flow");
            return;
        };
        if self.flow.refine_running.is_some() {
            return;
        }
        let generation = self.flow.cache_generation;
        let target = t.aligned(&self.state.alignment).positions;
        let id = self.next_job;
        self.spawn_job("Refining onto the target", move |ctl| {
            let end = cache.sample(1.0);
            let result = crate::pipeline::refine::refine(&end, &target, &crate::pipeline::refine::RefineSettings::default(), ctl.cancel_flag());
            JobResult::Refined { generation, result }
        });
        self.flow.refine_running = Some(id);
    }

    pub fn cancel_flow(&mut self) {
        if let Some((id, _)) = self.flow.running
            && let Some(j) = self.running.iter().find(|j| j.id == id)
        {
            j.ctl.cancelled.store(true, Ordering::Relaxed);
        }
    }

    /// Deform the shown source to the timeline's t when the cache or t changed.
    fn update_pose(&mut self) {
        let (Some(cache), Some(s)) = (self.flow.cache.clone(), self.source.as_ref()) else {
            self.shown_source = None;
            self.shown_pose = None;
            return;
        };
        if cache.vertex_count() != s.normalized.mesh.vertex_count() {
            // A flow trained on another source: nothing of it can be shown on this one.
            self.shown_source = None;
            self.shown_pose = None;
            return;
        }
        let pose = (self.flow.cache_generation, s.generation, self.state.timeline.t, self.flow.is_refined());
        if self.shown_pose == Some(pose) {
            return;
        }
        let t = self.state.timeline.t;
        let mut positions = cache.sample(t);
        if let Some(offset) = self.flow.refinement_offset() {
            for (p, d) in positions.iter_mut().zip(offset) {
                *p += t * d;
            }
        }
        self.shown_source = Some(positions);
        self.shown_pose = Some(pose);
        self.exact_pose = None;
        self.pose_changed_at = std::time::Instant::now();
        if let Some(vp) = self.viewport.as_mut() {
            vp.invalidate_source_pose();
        }
    }

    /// Once t has rested for a moment (not playing, not scrubbing), integrate the flow exactly
    /// to t on a worker and show that instead of the cache's interpolation.
    fn refine_pose_when_idle(&mut self, ctx: &egui::Context) {
        let Some(pose) = self.shown_pose else { return };
        if self.exact_pose == Some(pose) || self.exact_running || self.state.timeline.playing || self.flow.running.is_some() {
            return;
        }
        let rest = std::time::Duration::from_millis(150);
        if self.pose_changed_at.elapsed() < rest {
            ctx.request_repaint_after(rest);
            return;
        }
        let (Some(w), Some(s)) = (self.flow.weights.clone(), &self.source) else { return };
        let points = s.normalized.mesh.positions.clone();
        let offset = self.flow.refinement_offset();
        let t = pose.2;
        self.exact_running = true;
        self.spawn_job("Exact pose", move |_| {
            let mut positions = w.deform(&points, t, 32);
            if let Some(off) = offset {
                for (p, d) in positions.iter_mut().zip(off) {
                    *p += t * d;
                }
            }
            JobResult::ExactPose { pose, positions }
        });
    }

    /// The source's mesh at the timeline's t, in the target's original frame (None without a flow).
    pub fn deformed_source_mesh(&self) -> Option<crate::geometry::Mesh> {
        let (pts, s, t) = (self.shown_source.as_ref()?, self.source.as_ref()?, self.target.as_ref()?);
        let original_from_aligned = t.original_from_aligned(&self.state.alignment);
        let src = &s.loaded.mesh;
        Some(crate::geometry::Mesh {
            name: format!("{}_t{:03}", src.name, (self.state.timeline.t * 100.0).round() as i32),
            positions: pts.iter().map(|&p| original_from_aligned.transform_point3(p)).collect(),
            faces: src.faces.clone(),
            uvs: src.uvs.clone().filter(|u| u.len() == pts.len()),
            texture: src.texture.clone(),
            ..Default::default()
        })
    }

    /// Read a ground-truth map (target vertex of every source vertex) for the error view.
    pub fn load_ground_truth(&mut self, path: &Path) -> Result<(), String> {
        let (Some(s), Some(t)) = (&self.source, &self.target) else { return Err("load both shapes before a ground-truth map".into()) };
        let map = crate::pipeline::register::read_map(path, t.normalized.mesh.vertex_count()).map_err(|e| e.to_string())?;
        if map.len() != s.normalized.mesh.vertex_count() {
            return Err(format!(
                "{}: {} entries, but the source has {} vertices{}",
                path.display(),
                map.len(),
                s.normalized.mesh.vertex_count(),
                if self.state.weld { " (welding changed the vertex count: turn welding off for ground-truth work)" } else { "" }
            ));
        }
        self.info(format!("ground truth: {} ({} entries)", path.display(), map.len()));
        self.ground_truth = Some((path.to_path_buf(), map));
        self.state.view.shading = ViewShading::GroundTruthError;
        Ok(())
    }

    /// The maps of the flow's end state (None without a flow).
    pub fn transfer_maps(&mut self) -> Option<Arc<(Vec<usize>, Vec<usize>)>> {
        let (s, t) = (self.source.as_ref()?, self.target.as_ref()?);
        // A flow of another source (reloaded since) has no maps for this one.
        if self.flow.cache.as_ref()?.vertex_count() != s.normalized.mesh.vertex_count() {
            return None;
        }
        let key = (self.flow.result_generation(), s.generation * 1_000_003 + t.generation, self.state.alignment);
        if let Some((k, m)) = &self.transfer_maps
            && *k == key
        {
            return Some(m.clone());
        }
        let deformed = self.flow.end_positions()?;
        let maps = Arc::new(crate::pipeline::register::correspondence(&deformed, &t.aligned(&self.state.alignment).positions)?);
        self.transfer_maps = Some((key, maps.clone()));
        Some(maps)
    }

    /// The coloured meshes of the current transfer view (None in the other views).
    pub fn transfer_display(&mut self) -> Option<Arc<TransferDisplay>> {
        use crate::pipeline::transfer::{position_colors, pull_back, source_uvs, target_errors};
        use std::hash::{Hash, Hasher};
        let mode = self.state.view.shading;
        if !mode.is_transfer() {
            return None;
        }
        let maps = self.transfer_maps();
        let (s, t) = (self.source.as_ref()?, self.target.as_ref()?);
        let mut h = std::collections::hash_map::DefaultHasher::new();
        let maps_key = maps.as_ref().and(self.transfer_maps.as_ref().map(|(k, _)| k.0));
        (mode as u8, s.generation, t.generation, maps_key, self.ground_truth.as_ref().map(|g| g.0.clone())).hash(&mut h);
        // High bit set: never equal to a plain shape generation.
        let key = h.finish() | (1 << 63);
        if let Some((k, d)) = &self.transfer_display
            && *k == key
        {
            return Some(d.clone());
        }
        let src = &s.normalized.mesh;
        let tgt = &t.normalized.mesh;
        let grey = [0.55f32; 3];
        let with_colors = |m: &crate::geometry::Mesh, c: Vec<[f32; 3]>| crate::geometry::Mesh { colors: Some(c), ..m.clone() };
        let (t2s, s2t) = match &maps {
            Some(m) => (Some(&m.1), Some(&m.0)),
            None => (None, None),
        };
        let no_map = "Target: train the flow to see the transfer".to_string();
        let display = match mode {
            ViewShading::TextureTransfer => {
                let (uvs, own) = source_uvs(src);
                let texture = if own { s.loaded.mesh.texture.as_ref().map(|t| t.image.clone()) } else { None };
                let surface = if texture.is_some() { viewport::Surface::Textured } else { viewport::Surface::Checker };
                let as_color = |uv: &[glam::Vec2]| uv.iter().map(|u| [u.x, u.y, 0.0]).collect::<Vec<_>>();
                let target_uv = t2s.map(|m| pull_back(m, &uvs, glam::Vec2::new(-1.0, -1.0)));
                TransferDisplay {
                    source: with_colors(src, as_color(&uvs)),
                    target: with_colors(tgt, target_uv.as_deref().map_or_else(|| vec![[0.05, 0.05, 0.0]; tgt.vertex_count()], as_color)),
                    surface,
                    texture,
                    source_caption: format!("Source: {}", if own { "its own UVs" } else { "checker on principal-axis UVs" }),
                    target_caption: if t2s.is_some() { "Target: pulled back through T->S".into() } else { no_map },
                    error_max: None,
                    mean_error: None,
                }
            }
            ViewShading::PositionTransfer => {
                let colors = position_colors(&src.positions);
                TransferDisplay {
                    target: with_colors(tgt, t2s.map_or_else(|| vec![grey; tgt.vertex_count()], |m| pull_back(m, &colors, grey))),
                    source: with_colors(src, colors),
                    surface: viewport::Surface::Colors,
                    texture: None,
                    source_caption: "Source: colour by position".into(),
                    target_caption: if t2s.is_some() { "Target: pulled back through T->S".into() } else { no_map },
                    error_max: None,
                    mean_error: None,
                }
            }
            _ => {
                let to_color = |e: f32, max: f32| {
                    if e.is_finite() {
                        let c = viewport::error_color(e / max);
                        [c.r(), c.g(), c.b()].map(|v| (v as f32 / 255.0).powf(2.2))
                    } else {
                        grey
                    }
                };
                let gt = self.ground_truth.as_ref().map(|g| &g.1);
                let (target_colors, source_colors, mean, caption, error_max) = match (gt, t2s, s2t) {
                    (Some(gt), Some(t2s), Some(s2t)) => {
                        let aligned = t.aligned(&self.state.alignment);
                        let e = target_errors(&aligned, t2s, gt);
                        // The source's own view of it: where each source vertex's match lands vs its truth.
                        let norm = aligned.area().sqrt().max(1e-30);
                        let es: Vec<f32> = s2t
                            .iter()
                            .zip(gt)
                            .map(|(&a, &b)| match (aligned.positions.get(a), aligned.positions.get(b)) {
                                (Some(p), Some(q)) => p.distance(*q) / norm,
                                _ => f32::NAN,
                            })
                            .collect();
                        let mut finite: Vec<f32> = e.iter().copied().filter(|v| v.is_finite()).collect();
                        let mean = finite.iter().sum::<f32>() / finite.len().max(1) as f32;
                        // The colour bar spans a round number just above the 98th percentile, so
                        // the usual errors spread over the colours and outliers saturate.
                        finite.sort_by(f32::total_cmp);
                        let p98 = finite.get(finite.len() * 98 / 100).copied().unwrap_or(0.0);
                        let max = [0.01f32, 0.02, 0.05, 0.1, 0.25, 0.5, 1.0].into_iter().find(|&m| m >= p98).unwrap_or(1.0);
                        (
                            e.into_iter().map(|v| to_color(v, max)).collect(),
                            es.into_iter().map(|v| to_color(v, max)).collect(),
                            Some(mean),
                            format!("Target: error vs ground truth (mean {mean:.4})"),
                            max,
                        )
                    }
                    (None, _, _) => (vec![grey; tgt.vertex_count()], vec![grey; src.vertex_count()], None, "Load a ground-truth map (File menu)".to_string(), 0.25),
                    _ => (vec![grey; tgt.vertex_count()], vec![grey; src.vertex_count()], None, no_map, 0.25),
                };
                TransferDisplay {
                    source: with_colors(src, source_colors),
                    target: with_colors(tgt, target_colors),
                    surface: viewport::Surface::Colors,
                    texture: None,
                    source_caption: "Source: error of its match".into(),
                    target_caption: caption,
                    error_max: Some(error_max),
                    mean_error: mean,
                }
            }
        };
        let d = Arc::new(display);
        self.transfer_display = Some((key, d.clone()));
        Some(d)
    }

    /// A click in the viewport at `pos`: the nearest vertex of the surface under it, and its
    /// match on the other shape through the current maps.
    fn pick_at(&mut self, pos: egui::Pos2, rect: egui::Rect) {
        let Some(maps) = self.transfer_maps() else {
            self.info("train the flow to see matches");
            return;
        };
        let (Some(s), Some(t)) = (&self.source, &self.target) else { return };
        let side = self.state.view.layout == Layout::SideBySide;
        let pane_w = if side { rect.width() / 2.0 } else { rect.width() };
        let in_right = side && pos.x >= rect.min.x + pane_w;
        let pane_min = egui::pos2(if in_right { rect.min.x + pane_w } else { rect.min.x }, rect.min.y);
        let ndc = glam::Vec2::new(2.0 * (pos.x - pane_min.x) / pane_w - 1.0, 1.0 - 2.0 * (pos.y - pane_min.y) / rect.height());
        let cam = self.state.camera.matrices(pane_w / rect.height().max(1.0));
        let world_from_clip = cam.clip_from_world.inverse();
        let near = world_from_clip.project_point3(ndc.extend(0.0));
        let far = world_from_clip.project_point3(ndc.extend(1.0));
        let dir = (far - near).normalize_or_zero();
        let source_positions = self.shown_source.clone().unwrap_or_else(|| s.normalized.mesh.positions.clone());
        let target_positions = t.aligned(&self.state.alignment).positions;
        let hit_source = (!in_right).then(|| ray_nearest_vertex(near, dir, &source_positions, &s.normalized.mesh.faces)).flatten();
        let hit_target = (in_right || !side).then(|| ray_nearest_vertex(near, dir, &target_positions, &t.normalized.mesh.faces)).flatten();
        let from_source = |i: usize| maps.0.get(i).map(|&j| Pick { on_source: true, source_vertex: i, target_vertex: j });
        let from_target = |j: usize| maps.1.get(j).map(|&i| Pick { on_source: false, source_vertex: i, target_vertex: j });
        let pick = match (hit_source, hit_target) {
            (Some((ds, i)), Some((dt, _))) if ds <= dt => from_source(i),
            (Some((_, i)), None) => from_source(i),
            (_, Some((_, j))) => from_target(j),
            (None, None) => None,
        };
        self.picked = pick;
        if let Some(p) = pick {
            self.info(format!(
                "picked {} vertex {}: matches {} vertex {}",
                if p.on_source { "source" } else { "target" },
                if p.on_source { p.source_vertex } else { p.target_vertex },
                if p.on_source { "target" } else { "source" },
                if p.on_source { p.target_vertex } else { p.source_vertex }
            ));
        }
    }

    /// Where the viewport was last laid out (window coordinates).
    pub fn viewport_rect(&self) -> Option<egui::Rect> {
        self.viewport_rect
    }

    /// A click in the viewport at a window position (what a mouse click does).
    pub fn click_viewport(&mut self, pos: egui::Pos2) {
        if let Some(rect) = self.viewport_rect {
            self.pick_at(pos, rect);
        }
    }

    /// Put the 3D camera where view `v` of the last render was.
    pub fn go_to_view(&mut self, v: usize) {
        let Some(cam) = self.views.cameras().get(v).copied() else { return };
        let r = cam.eye.length();
        let c = &mut self.state.camera;
        c.target = glam::Vec3::ZERO;
        c.distance = r;
        c.pitch = (cam.eye.y / r).clamp(-1.0, 1.0).asin();
        c.yaw = cam.eye.x.atan2(cam.eye.z);
        c.fov_y_deg = cam.fov_y_deg;
    }

    fn menu_bar(&mut self, ui: &mut egui::Ui) {
        egui::MenuBar::new().ui(ui, |ui| {
            ui.menu_button("File", |ui| {
                if ui.button("Open source...").clicked() {
                    self.pick_file(FilePurpose::Open(Role::Source));
                    ui.close();
                }
                if ui.button("Open target...").clicked() {
                    self.pick_file(FilePurpose::Open(Role::Target));
                    ui.close();
                }
                if ui.button("Open demo pair").clicked() {
                    match demo_pair() {
                        Some((a, b)) => {
                            self.start_load(Role::Source, a);
                            self.start_load(Role::Target, b);
                        }
                        None => self.error("demo meshes not found (set SRIF_ASSETS to the assets folder)"),
                    }
                    ui.close();
                }
                if ui.button("Open session...").clicked() {
                    self.pick_file(FilePurpose::OpenSession);
                    ui.close();
                }
                let save_label = match &self.session_dir {
                    Some(d) => format!("Save session ({})", d.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default()),
                    None => "Save session".to_string(),
                };
                if ui.add_enabled(self.session_dir.is_some(), egui::Button::new(save_label)).clicked() {
                    if let Some(d) = self.session_dir.clone() {
                        self.save_session(d, false);
                    }
                    ui.close();
                }
                if ui.button("Save session as...").clicked() {
                    self.pick_file(FilePurpose::SaveSessionAs);
                    ui.close();
                }
                ui.separator();
                if ui.button("Swap source and target").clicked() {
                    std::mem::swap(&mut self.source, &mut self.target);
                    std::mem::swap(&mut self.state.source_path, &mut self.state.target_path);
                    self.state.alignment = Alignment::default();
                    ui.close();
                }
                ui.separator();
                if ui.button("Save alignment...").clicked() {
                    self.pick_file(FilePurpose::SaveAlignment);
                    ui.close();
                }
                if ui.button("Load alignment...").clicked() {
                    self.pick_file(FilePurpose::LoadAlignment);
                    ui.close();
                }
                if ui.button("Load ground-truth map...").on_hover_text("A file of target vertex indices, one per source vertex").clicked() {
                    self.pick_file(FilePurpose::LoadGroundTruth);
                    ui.close();
                }
                if ui.button("Export aligned target...").clicked() {
                    self.pick_file(FilePurpose::ExportTarget);
                    ui.close();
                }
                let has_flow = self.shown_source.is_some();
                ui.menu_button("Export", |ui| {
                    for (label, purpose) in [
                        ("Deformed source at t (OBJ/PLY/GLB)...", FilePurpose::ExportDeformed),
                        ("Whole morph as glTF (GLB, morph targets + animation)...", FilePurpose::ExportMorphGlb),
                        ("t-sweep as animated GIF...", FilePurpose::ExportGif),
                        ("t-sweep as PNG frames (folder)...", FilePurpose::ExportPngSweep),
                        ("Correspondence maps at t (s2t + t2s)...", FilePurpose::ExportMaps),
                    ] {
                        if ui.add_enabled(has_flow, egui::Button::new(label)).clicked() {
                            self.pick_file(purpose);
                            ui.close();
                        }
                    }
                    if !has_flow {
                        ui.label("Train the flow (Pipeline panel) to export the morph.");
                    }
                });
                ui.separator();
                if ui.button("Quit").clicked() {
                    ui.ctx().send_viewport_cmd(egui::ViewportCommand::Close);
                }
            });
            ui.menu_button("View", |ui| {
                ui.radio_value(&mut self.state.view.layout, Layout::SideBySide, "Side by side");
                ui.radio_value(&mut self.state.view.layout, Layout::Overlay, "Overlay");
                ui.separator();
                for s in ViewShading::ALL {
                    ui.radio_value(&mut self.state.view.shading, s, s.label());
                }
                ui.checkbox(&mut self.state.view.wireframe, "Wireframe");
                ui.separator();
                if ui.button("Fit to view").clicked() {
                    self.state.camera.fit(glam::Vec3::ZERO, 1.0);
                    ui.close();
                }
            });
        });
    }

    fn inputs_panel(&mut self, ui: &mut egui::Ui) {
        ui.heading("Inputs");
        for role in [Role::Source, Role::Target] {
            let tint = match role {
                Role::Source => viewport::SOURCE_TINT,
                Role::Target => viewport::TARGET_TINT,
            };
            let color = egui::Color32::from_rgb((tint[0] * 255.0) as u8, (tint[1] * 255.0) as u8, (tint[2] * 255.0) as u8);
            egui::CollapsingHeader::new(egui::RichText::new(role.label()).color(color).strong())
                .id_salt(role.label())
                .default_open(true)
                .show(ui, |ui| match self.shape(role) {
                    None => {
                        ui.label("not loaded");
                    }
                    Some(shape) => {
                        let r = &shape.loaded.report;
                        egui::Grid::new(format!("{}-grid", role.label())).num_columns(2).show(ui, |ui| {
                            ui.label("name");
                            ui.label(&shape.loaded.mesh.name);
                            ui.end_row();
                            ui.label("file");
                            ui.label(shape.loaded.path.file_name().and_then(|n| n.to_str()).unwrap_or("?"))
                                .on_hover_text(shape.loaded.path.display().to_string());
                            ui.end_row();
                            ui.label("format");
                            ui.label(shape.loaded.format.name());
                            ui.end_row();
                            ui.label("vertices");
                            ui.label(r.vertices.to_string());
                            ui.end_row();
                            ui.label("faces");
                            ui.label(r.faces.to_string());
                            ui.end_row();
                            ui.label("components");
                            ui.label(r.components.to_string());
                            ui.end_row();
                            ui.label("bbox");
                            let [a, b] = [r.bbox_min, r.bbox_max];
                            ui.label(format!("{:.3} {:.3} {:.3}\n{:.3} {:.3} {:.3}", a[0], a[1], a[2], b[0], b[1], b[2]));
                            ui.end_row();
                            ui.label("attributes");
                            let mut attrs = Vec::new();
                            for (has, name) in [(r.has_normals, "normals"), (r.has_uvs, "UVs"), (r.has_colors, "colours"), (r.has_texture, "texture")] {
                                if has {
                                    attrs.push(name);
                                }
                            }
                            ui.label(if attrs.is_empty() { "none".to_string() } else { attrs.join(", ") });
                            ui.end_row();
                        });
                        for w in &r.warnings {
                            ui.colored_label(egui::Color32::from_rgb(240, 190, 80), format!("! {w}"));
                        }
                    }
                });
        }
        let mut weld = self.state.weld;
        if ui.checkbox(&mut weld, "Weld duplicate vertices").on_hover_text("Merge vertices at identical positions (reloads both inputs)").changed() {
            self.state.weld = weld;
            for role in [Role::Source, Role::Target] {
                if let Some(p) = self.path_of(role).cloned() {
                    self.start_load(role, p);
                }
            }
        }
    }

    fn alignment_panel(&mut self, ui: &mut egui::Ui) {
        ui.heading("Alignment");
        ui.label("Target relative to source (normalised space)");
        let a = &mut self.state.alignment;
        for (k, axis) in ["X", "Y", "Z"].iter().enumerate() {
            ui.horizontal(|ui| {
                ui.add(egui::Slider::new(&mut a.euler_deg[k], -180.0..=180.0).suffix("°").text(format!("Rotate {axis}")));
            });
        }
        ui.horizontal(|ui| {
            ui.label("90° snaps:");
            for (k, axis) in ["X", "Y", "Z"].iter().enumerate() {
                if ui.small_button(format!("{axis}-")).on_hover_text(format!("-90° about world {axis}")).clicked() {
                    a.snap_quarter_turn(k, false);
                }
                if ui.small_button(format!("{axis}+")).on_hover_text(format!("+90° about world {axis}")).clicked() {
                    a.snap_quarter_turn(k, true);
                }
            }
        });
        ui.horizontal(|ui| {
            ui.label("Flip:");
            ui.checkbox(&mut a.flip[0], "X");
            ui.checkbox(&mut a.flip[1], "Y");
            ui.checkbox(&mut a.flip[2], "Z");
        });
        ui.horizontal(|ui| {
            ui.label("Translate");
            for (k, axis) in ["x", "y", "z"].iter().enumerate() {
                let label = ui.label(*axis);
                ui.add(egui::DragValue::new(&mut a.translation[k]).speed(0.005).max_decimals(3)).labelled_by(label.id);
            }
        });
        ui.add(egui::Slider::new(&mut a.scale, 0.1..=10.0).logarithmic(true).text("Scale"));
        let mut auto = None;
        let ready = self.source.is_some() && self.target.is_some();
        ui.horizontal(|ui| {
            if ui.button("Reset").clicked() {
                *a = Alignment::default();
            }
            if ui.add_enabled(ready, egui::Button::new("Auto: PCA")).on_hover_text("Match principal axes, best of four sign choices").clicked() {
                auto = Some(false);
            }
            if ui.add_enabled(ready, egui::Button::new("Auto: ICP")).on_hover_text("Iterative closest point from the current alignment").clicked() {
                auto = Some(true);
            }
        });
        if let Some(icp) = auto {
            self.start_auto_align(icp);
        }
    }

    fn view_toolbar(&mut self, ui: &mut egui::Ui) {
        ui.horizontal_wrapped(|ui| {
            ui.selectable_value(&mut self.state.view.layout, Layout::SideBySide, "Side by side");
            ui.selectable_value(&mut self.state.view.layout, Layout::Overlay, "Overlay");
            ui.separator();
            egui::ComboBox::from_label("Shading")
                .selected_text(self.state.view.shading.label())
                .show_ui(ui, |ui| {
                    for s in ViewShading::ALL {
                        ui.selectable_value(&mut self.state.view.shading, s, s.label());
                    }
                });
            ui.checkbox(&mut self.state.view.wireframe, "Wireframe");
            if self.state.view.layout == Layout::Overlay {
                ui.add(egui::Slider::new(&mut self.state.view.target_opacity, 0.05..=1.0).text("Target opacity"));
            }
            let has_cameras = !self.views.cameras().is_empty();
            let toggled = ui
                .add_enabled(has_cameras, egui::Checkbox::new(&mut self.state.show_cameras, "Cameras"))
                .on_hover_text("Draw the views stage's camera frustums")
                .changed();
            if toggled && self.state.show_cameras {
                self.state.camera.fit(glam::Vec3::ZERO, 3.9);
            }
            if ui.button("Fit").clicked() {
                let radius = if self.state.show_cameras && has_cameras { 3.9 } else { 1.0 };
                self.state.camera.fit(glam::Vec3::ZERO, radius);
            }
        });
    }

    fn viewport_ui(&mut self, ui: &mut egui::Ui) {
        let rect = ui.available_rect_before_wrap();
        let response = ui.allocate_rect(rect, egui::Sense::click_and_drag());
        self.viewport_rect = Some(rect);
        // Camera: left-drag orbits, right/middle-drag (or shift) pans, scroll zooms, double-click fits.
        let shift = ui.input(|i| i.modifiers.shift);
        if response.dragged_by(egui::PointerButton::Primary) && !shift {
            let d = response.drag_delta();
            self.state.camera.orbit(d.x, d.y);
        } else if response.dragged_by(egui::PointerButton::Secondary)
            || response.dragged_by(egui::PointerButton::Middle)
            || (response.dragged_by(egui::PointerButton::Primary) && shift)
        {
            let d = response.drag_delta();
            self.state.camera.pan(d.x, d.y, rect.height());
        }
        if response.hovered() {
            let scroll = ui.input(|i| i.smooth_scroll_delta.y);
            if scroll != 0.0 {
                self.state.camera.zoom((-scroll * 0.002).exp());
            }
        }
        if response.double_clicked() {
            self.state.camera.fit(glam::Vec3::ZERO, 1.0);
        } else if response.clicked()
            && let Some(pos) = response.interact_pointer_pos()
        {
            self.pick_at(pos, rect);
        }
        if let Some((x, y)) = self.pending_click
            && self.flow.finished
        {
            self.pending_click = None;
            self.pick_at(egui::pos2(x, y), rect);
        }
        let display = self.transfer_display();
        let painter = ui.painter_at(rect);
        painter.rect_filled(rect, 0.0, egui::Color32::from_rgb(14, 15, 19));
        let height_range = self.height_range();
        let Some(vp) = self.viewport.as_mut() else {
            let msg = self.gpu_error.clone().unwrap_or_default();
            painter.text(rect.center(), egui::Align2::CENTER_CENTER, msg, egui::FontId::proportional(16.0), egui::Color32::LIGHT_RED);
            return;
        };
        let mut upload_errors = Vec::new();
        let display_key = self.transfer_display.as_ref().map_or(0, |(k, _)| *k);
        match &display {
            Some(d) => {
                for (is_source, mesh) in [(true, &d.source), (false, &d.target)] {
                    if let Err(e) = vp.sync_mesh(is_source, display_key, Some(mesh)) {
                        upload_errors.push(e.to_string());
                    }
                }
            }
            None => {
                for (is_source, shape) in [(true, self.source.as_ref()), (false, self.target.as_ref())] {
                    if let Err(e) = vp.sync_mesh(is_source, shape.map_or(0, |s| s.generation), shape.map(|s| &s.normalized.mesh)) {
                        upload_errors.push(e.to_string());
                    }
                }
            }
        }
        if let Err(e) = vp.sync_texture(display_key, display.as_ref().and_then(|d| d.texture.as_ref())) {
            upload_errors.push(e.to_string());
        }
        let markers_generation = match (self.picked, &self.source, &self.target) {
            (Some(p), Some(s), Some(t)) => {
                let sp = self.shown_source.as_ref().and_then(|v| v.get(p.source_vertex)).or_else(|| s.normalized.mesh.positions.get(p.source_vertex)).copied();
                let tp = t.normalized.mesh.positions.get(p.target_vertex).copied();
                match (sp, tp) {
                    (Some(sp), Some(tp)) => {
                        // Changes with the pick and with the pose the source marker sits on.
                        let g = 1 + (p.source_vertex as u64) * 1_000_003 + p.target_vertex as u64 + ((sp.x.to_bits() as u64) << 20);
                        if let Err(e) = vp.sync_markers(g, Some((&[sp], &[tp]))) {
                            upload_errors.push(e.to_string());
                        }
                        g
                    }
                    _ => 0,
                }
            }
            _ => 0,
        };
        if let (Some(pts), Some(s)) = (&self.shown_source, &self.source) {
            vp.pose_source(pts, &s.normalized.mesh.faces);
        }
        let cameras_generation = if self.state.show_cameras && !self.views.cameras().is_empty() { self.views.cameras_generation } else { 0 };
        if cameras_generation != 0 {
            let mesh = views_tab::frustum_mesh(self.views.cameras(), self.views.selected);
            if let Err(e) = vp.sync_cameras(cameras_generation, Some(&mesh)) {
                upload_errors.push(e.to_string());
            }
        } else if let Err(e) = vp.sync_cameras(0, None) {
            upload_errors.push(e.to_string());
        }
        let ppp = ui.ctx().pixels_per_point();
        let panes = if self.state.view.layout == Layout::SideBySide { 2.0 } else { 1.0 };
        let pane_w = rect.width() / panes;
        let size_px = [((pane_w * ppp).round() as u32).clamp(1, 4096), ((rect.height() * ppp).round() as u32).clamp(1, 4096)];
        let key = SceneKey {
            camera: self.state.camera,
            target_from_model: glam::Mat4::from(self.state.alignment.to_affine()),
            settings: self.state.view,
            source_generation: self.source.as_ref().map_or(0, |s| s.generation),
            target_generation: self.target.as_ref().map_or(0, |s| s.generation),
            size_px,
            height_range,
            cameras_generation,
            surface: display.as_ref().map_or(viewport::Surface::Role, |d| d.surface),
            texture_generation: display_key,
            markers_generation,
        };
        match vp.frame(key) {
            Ok(textures) => {
                let uv = egui::Rect::from_min_max(egui::pos2(0.0, 0.0), egui::pos2(1.0, 1.0));
                for (i, tex) in textures.iter().enumerate() {
                    let pane = egui::Rect::from_min_size(rect.min + egui::vec2(i as f32 * pane_w, 0.0), egui::vec2(pane_w, rect.height()));
                    painter.image(*tex, pane, uv, egui::Color32::WHITE);
                }
                let caption = egui::FontId::proportional(14.0);
                let grey = egui::Color32::from_gray(200);
                let (source_caption, target_caption) = match &display {
                    Some(d) => (d.source_caption.as_str(), d.target_caption.as_str()),
                    None => ("Source", "Target (aligned)"),
                };
                if self.state.view.layout == Layout::SideBySide {
                    painter.text(rect.min + egui::vec2(10.0, 8.0), egui::Align2::LEFT_TOP, source_caption, caption.clone(), grey);
                    painter.text(rect.min + egui::vec2(pane_w + 10.0, 8.0), egui::Align2::LEFT_TOP, target_caption, caption.clone(), grey);
                    painter.vline(rect.min.x + pane_w, rect.y_range(), egui::Stroke::new(1.0, egui::Color32::from_gray(60)));
                } else {
                    painter.text(rect.min + egui::vec2(10.0, 8.0), egui::Align2::LEFT_TOP, "Source + target (overlay)", caption.clone(), grey);
                }
                if self.state.view.shading == ViewShading::Height {
                    color_bar(&painter, rect, height_range, "z", viewport::turbo);
                }
                if let Some(max) = display.as_ref().and_then(|d| d.error_max) {
                    color_bar(&painter, rect, (0.0, max), "err", viewport::error_color);
                }
            }
            Err(e) => upload_errors.push(e.to_string()),
        }
        for e in upload_errors {
            painter.text(rect.center(), egui::Align2::CENTER_CENTER, &e, egui::FontId::proportional(14.0), egui::Color32::LIGHT_RED);
        }
    }

    fn status_bar(&mut self, ui: &mut egui::Ui) {
        ui.horizontal(|ui| {
            match &self.viewport {
                Some(vp) => ui.label(format!("GPU: {}", vp.gpu.adapter_summary())),
                None => ui.colored_label(egui::Color32::LIGHT_RED, self.gpu_error.clone().unwrap_or_default()),
            };
            ui.separator();
            let render_ms = self.viewport.as_ref().map_or(0.0, |v| v.last_render_ms);
            ui.label(format!("frame {:.1} ms, render {:.1} ms", self.frame_ms, render_ms));
            if !self.running.is_empty() {
                ui.separator();
                ui.spinner();
                let labels: Vec<&str> = self.running.iter().map(|j| j.label.as_str()).collect();
                ui.label(labels.join("; "));
                if let Some(p) = self.running.iter().map(|j| j.ctl.progress()).find(|&p| p > 0.0) {
                    ui.add(egui::ProgressBar::new(p).desired_width(120.0).show_percentage());
                }
                if ui.small_button("Cancel").clicked() {
                    self.cancel_jobs();
                }
            }
            // An error stays in view until dismissed, even when later news arrives.
            let shown = self.messages.iter().rposition(|(e, _)| *e).or(self.messages.len().checked_sub(1));
            if let Some(i) = shown {
                let (is_error, msg) = self.messages[i].clone();
                ui.separator();
                let color = if is_error { egui::Color32::LIGHT_RED } else { ui.visuals().text_color() };
                ui.colored_label(color, msg);
                if is_error && ui.small_button("x").on_hover_text("Dismiss").clicked() {
                    self.messages[i].0 = false;
                }
            }
        });
    }
}

/// A vertical turbo colour bar with the z range, at the viewport's right edge.
fn color_bar(painter: &egui::Painter, rect: egui::Rect, (lo, hi): (f32, f32), quantity: &str, map: fn(f32) -> egui::Color32) {
    let bar = egui::Rect::from_min_size(egui::pos2(rect.max.x - 38.0, rect.min.y + 40.0), egui::vec2(14.0, (rect.height() - 80.0).max(20.0)));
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
    painter.text(bar.center_top() - egui::vec2(8.0, 4.0), egui::Align2::CENTER_BOTTOM, format!("{quantity} {hi:.2}"), font.clone(), c);
    painter.text(bar.center_bottom() + egui::vec2(-8.0, 4.0), egui::Align2::CENTER_TOP, format!("{quantity} {lo:.2}"), font, c);
}

/// The vertex nearest to where a ray first hits the mesh: (distance along the ray, vertex).
/// Brute force over the faces (Moller-Trumbore): a click is rare, and this stays well under a
/// frame for meshes of a few hundred thousand faces.
pub fn ray_nearest_vertex(origin: glam::Vec3, dir: glam::Vec3, positions: &[glam::Vec3], faces: &[[u32; 3]]) -> Option<(f32, usize)> {
    let mut best: Option<(f32, [u32; 3], f32, f32)> = None;
    for f in faces {
        let (Some(&a), Some(&b), Some(&c)) = (positions.get(f[0] as usize), positions.get(f[1] as usize), positions.get(f[2] as usize)) else { continue };
        let (e1, e2) = (b - a, c - a);
        let p = dir.cross(e2);
        let det = e1.dot(p);
        if det.abs() < 1e-12 {
            continue;
        }
        let inv = 1.0 / det;
        let s = origin - a;
        let u = s.dot(p) * inv;
        if !(0.0..=1.0).contains(&u) {
            continue;
        }
        let q = s.cross(e1);
        let v = dir.dot(q) * inv;
        if v < 0.0 || u + v > 1.0 {
            continue;
        }
        let d = e2.dot(q) * inv;
        if d > 0.0 && best.is_none_or(|(bd, ..)| d < bd) {
            best = Some((d, *f, u, v));
        }
    }
    let (d, f, u, v) = best?;
    // The corner with the largest barycentric weight.
    let w = [1.0 - u - v, u, v];
    let k = (0..3).max_by(|&i, &j| w[i].total_cmp(&w[j])).unwrap_or(0);
    Some((d, f[k] as usize))
}

/// Write an alignment as JSON (atomically).
pub fn save_alignment(path: &Path, alignment: &Alignment) -> Result<(), String> {
    let json = serde_json::to_string_pretty(alignment).map_err(|e| e.to_string())?;
    crate::geometry::io::atomic_write(path, |w| std::io::Write::write_all(w, json.as_bytes()))
        .map_err(|e| format!("{}: {e}", path.display()))
}

/// Read an alignment written by [`save_alignment`].
pub fn load_alignment(path: &Path) -> Result<Alignment, String> {
    let text = std::fs::read_to_string(path).map_err(|e| format!("{}: {e}", path.display()))?;
    let a: Alignment = serde_json::from_str(&text).map_err(|e| format!("{}: not an alignment file: {e}", path.display()))?;
    let finite = a.euler_deg.iter().chain(&a.translation).all(|v| v.is_finite()) && a.scale.is_finite() && a.scale > 0.0;
    if !finite {
        return Err(format!("{}: alignment has non-finite values or a non-positive scale", path.display()));
    }
    Ok(a)
}

impl eframe::App for StudioApp {
    fn ui(&mut self, ui: &mut egui::Ui, _frame: &mut eframe::Frame) {
        let now = std::time::Instant::now();
        if let Some(prev) = self.last_frame {
            self.frame_ms = 0.9 * self.frame_ms + 0.1 * (now - prev).as_secs_f32() * 1000.0;
        }
        self.last_frame = Some(now);
        let ctx = ui.ctx().clone();
        self.drain_jobs(&ctx);
        self.restore_pending_flow();
        if self.pending_views.is_some()
            && let Some(key) = self.views_key()
            && let Some(result) = self.pending_views.take()
        {
            self.views.accept(&ctx, key, result);
            self.info("views restored from the session");
        }
        self.autosave();
        self.flow.drain();
        self.update_views(false);
        let dt = ctx.input(|i| i.stable_dt).min(0.1);
        self.state.timeline.apply(dt);
        if self.state.timeline.playing {
            ctx.request_repaint();
        }
        self.update_pose();
        self.refine_pose_when_idle(&ctx);
        self.handle_dropped_files(&ctx);
        egui::Panel::top("menu").show(ui, |ui| self.menu_bar(ui));
        egui::Panel::bottom("status").show(ui, |ui| self.status_bar(ui));
        egui::Panel::bottom("timeline").show(ui, |ui| {
            let available = self.flow.cache.is_some();
            flow_stage::timeline_ui(ui, &mut self.state.timeline, available);
        });
        let views_state = if self.views.running.is_some() {
            ("running", egui::Color32::LIGHT_BLUE)
        } else if self.views.result.is_none() {
            ("not run", egui::Color32::GRAY)
        } else if self.views.is_stale(self.views_key()) {
            ("stale", egui::Color32::from_rgb(240, 190, 80))
        } else {
            ("done", egui::Color32::LIGHT_GREEN)
        };
        let flow_state = if self.flow.running.is_some() {
            ("running", egui::Color32::LIGHT_BLUE)
        } else if self.flow.weights.is_none() {
            ("not run", egui::Color32::GRAY)
        } else if !self.flow.finished {
            ("cancelled", egui::Color32::from_rgb(240, 190, 80))
        } else if self.flow.is_stale(self.flow_key()) {
            ("stale", egui::Color32::from_rgb(240, 190, 80))
        } else {
            ("done", egui::Color32::LIGHT_GREEN)
        };
        let mut flow_settings = self.state.flow;
        let mut refine_after = self.state.refine_after_flow;
        let pr = egui::Panel::right("pipeline").resizable(true).default_size(260.0).show(ui, |ui| {
            egui::ScrollArea::vertical().show(ui, |ui| flow_stage::pipeline_ui(ui, &self.flow, &mut flow_settings, &mut refine_after, views_state, flow_state)).inner
        });
        self.state.flow = flow_settings;
        self.state.refine_after_flow = refine_after;
        if pr.inner.run_refine {
            self.start_refine();
        }
        if pr.inner.cancel_refine
            && let Some(id) = self.flow.refine_running
            && let Some(j) = self.running.iter().find(|j| j.id == id)
        {
            j.ctl.cancelled.store(true, Ordering::Relaxed);
        }
        if pr.inner.run_flow {
            self.start_flow();
        }
        if pr.inner.cancel_flow {
            self.cancel_flow();
        }
        if pr.inner.run_views {
            self.update_views(true);
        }
        egui::Panel::left("inputs").resizable(true).default_size(300.0).show(ui, |ui| {
            egui::ScrollArea::vertical().show(ui, |ui| {
                self.inputs_panel(ui);
                ui.separator();
                self.alignment_panel(ui);
            });
        });
        egui::CentralPanel::default().show(ui, |ui| {
            ui.horizontal(|ui| {
                ui.selectable_value(&mut self.state.tab, CentralTab::Viewport, "3D view");
                let stale = self.views.is_stale(self.views_key());
                let views_label = if stale { "Views (stale)" } else { "Views" };
                ui.selectable_value(&mut self.state.tab, CentralTab::Views, views_label);
            });
            ui.separator();
            match self.state.tab {
                CentralTab::Viewport => {
                    self.view_toolbar(ui);
                    self.viewport_ui(ui);
                }
                CentralTab::Views => {
                    let stale = self.views.is_stale(self.views_key());
                    let progress = self.views.running.and_then(|(id, _)| self.running.iter().find(|j| j.id == id)).map(|j| j.ctl.progress());
                    // Thumbnails on the left, the 3D view on the right, so a click on a
                    // thumbnail visibly moves the camera.
                    let full = ui.available_rect_before_wrap();
                    let split = full.min.x + full.width() * 0.55;
                    let left = egui::Rect::from_min_max(full.min, egui::pos2(split - 4.0, full.max.y));
                    let right = egui::Rect::from_min_max(egui::pos2(split + 4.0, full.min.y), full.max);
                    let mut settings = self.state.views;
                    let mut auto = self.state.views_auto;
                    let resp = ui
                        .scope_builder(egui::UiBuilder::new().max_rect(left), |ui| {
                            views_tab::views_tab_ui(ui, &mut self.views, &mut settings, &mut auto, stale, progress)
                        })
                        .inner;
                    self.state.views = settings;
                    self.state.views_auto = auto;
                    ui.scope_builder(egui::UiBuilder::new().max_rect(right), |ui| {
                        self.view_toolbar(ui);
                        self.viewport_ui(ui);
                    });
                    if resp.render_now {
                        self.update_views(true);
                    }
                    if resp.save {
                        self.pick_file(FilePurpose::SaveViews);
                    }
                    if let Some(v) = resp.go_to_view {
                        self.state.show_cameras = true;
                        self.go_to_view(v);
                    }
                }
            }
        });
        if self.views.is_waiting() {
            ctx.request_repaint_after(std::time::Duration::from_millis(100));
        }
        if self.is_busy() {
            ctx.request_repaint_after(std::time::Duration::from_millis(50));
        }
    }

    fn save(&mut self, storage: &mut dyn eframe::Storage) {
        eframe::set_value(storage, eframe::APP_KEY, &self.state);
    }
}

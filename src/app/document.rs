//! The document: everything the app is about, without egui. The inputs (paths, loaded shapes,
//! alignment), every stage's slot, the timeline and the posed source, the transfer maps, the
//! session folder, the messages. The UI reads it and sends [`Command`]s; the commands and the
//! completions of the jobs they start are what change it.

use super::jobs::{Completion, JobEnd, JobId, JobRunner, completion};
use super::session;
use super::stage::{AnyStage, Stage, StageHost, StageSlot, StageStatus, ready_to_start};
use super::state::{CentralTab, Role, StudioState};
use super::timeline::TimeCommand;
use crate::geometry::align::{icp_align, pca_align};
use crate::geometry::transform::Alignment;
pub use crate::pipeline::inputs::{Shape, load_shape};
use crate::render::GpuContext;
use crate::render::camera::OrbitCamera;
use std::path::PathBuf;
use std::sync::Arc;

/// A clicked vertex and its match through the current maps.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Pick {
    pub on_source: bool,
    pub source_vertex: usize,
    pub target_vertex: usize,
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
    RunIntoFolder,
    ExportMorphGlb,
    ExportGif,
    ExportPngSweep,
    ExportMaps,
    LoadGroundTruth,
    /// A morph folder for the import morpher.
    ImportMorph,
    /// The reference's .npy for the import morpher.
    ImportMorphNpy,
    SaveMorph,
    ExportScgs,
    /// A diffusers Stable Diffusion folder for the diffusion morpher.
    DiffusionModel,
    /// A folder for the landmark pair's two `.vts` files, to write or to read.
    SaveLandmarks,
    LoadLandmarks,
}

pub use super::state::LandmarkPair;

/// What the landmark panel asks for.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum LandmarkCommand {
    /// Clicks place landmarks (on) or show matches (off).
    SetPicking(bool),
    Remove(usize),
    Clear,
}

/// What the transfer maps were computed from.
pub type TransferKey = (u64, u64, Alignment);

/// Source and target coloured for a transfer view.
pub struct TransferDisplay {
    pub source: crate::geometry::Mesh,
    pub target: crate::geometry::Mesh,
    pub surface: super::view::Surface,
    pub texture: Option<image::RgbaImage>,
    pub source_caption: String,
    pub target_caption: String,
    /// The error colour bar's top value, in the error view.
    pub error_max: Option<f32>,
    /// Mean target error, in the error view with a map.
    pub mean_error: Option<f32>,
}

/// What the UI asks the document to do. Applied once per frame, in order.
#[derive(Clone, Debug)]
pub enum Command {
    Load(Role, PathBuf),
    LoadDemoPair,
    SetAlignment(Alignment),
    AutoAlign {
        icp: bool,
    },
    SetWeld(bool),
    SwapInputs,
    /// Run a stage by its id (views re-render at once, whatever the debounce says).
    RunStage(&'static str),
    CancelStage(&'static str),
    CancelAllJobs,
    Time(TimeCommand),
    SetTimelineOptions {
        looping: bool,
        speed: f32,
    },
    SetView(super::view::ViewSettings),
    SetCamera(OrbitCamera),
    SetShowCameras(bool),
    SetTab(CentralTab),
    SetViewsSettings {
        settings: crate::pipeline::views::ViewsSettings,
        auto: bool,
    },
    SetFlowSettings(crate::pipeline::flow::FlowSettings),
    /// One described setting of a stage (`Stage::settings`), by the stage's id and its name.
    SetStageSetting {
        stage: &'static str,
        name: &'static str,
        value: f64,
    },
    SetRefineAfterFlow(bool),
    /// How many matches lifted from the views guide the flow (0: off).
    SetLiftLandmarks(usize),
    SetMorphSettings(super::state::MorphSettings),
    SetSplatSettings(crate::pipeline::splats::train::SplatSettings),
    SetSplatDevice(crate::pipeline::splats::train::DeviceChoice),
    SetFlowDevice(crate::pipeline::device::DeviceChoice),
    SetSplatExtract(crate::pipeline::splats::extract::ExtractSettings),
    /// One of the library's run presets (`RunSettings::default()`, `preview()`, `paper()`):
    /// the views', the morph's frame count, the splats' and the flow's settings at once.
    ApplyRunSettings(Box<crate::pipeline::run_folder::RunSettings>),
    /// Run views, morph, splats and flow in order (each waits for the one before).
    RunAll,
    /// Put the 3D camera where view `v` of the last render was (and show the frustums).
    GoToView(usize),
    /// A click on the viewport: pane-relative NDC and which pane (see [`Document::pick`]).
    Pick {
        ndc: glam::Vec2,
        aspect: f32,
        right_pane: bool,
    },
    PickFile(FilePurpose),
    FilePicked(FilePurpose, PathBuf),
    OpenSession(PathBuf),
    /// Every stage through the run folder's runner into this folder, then opened as a session.
    RunIntoFolder(PathBuf),
    SaveSession {
        dir: PathBuf,
        quiet: bool,
    },
    DismissMessage(usize),
    Landmarks(LandmarkCommand),
}

/// Source-to-target and target-to-source vertex maps, shared with the worker that made them.
pub(crate) type TransferMaps = (Vec<usize>, Vec<usize>);

/// One row of the pipeline panel: stage name, its label, status, its running job, a detail.
pub(crate) type StageRow = (&'static str, &'static str, StageStatus, Option<JobId>, Option<String>);

/// The app's document.
pub struct Document {
    /// Paths, alignment, stage settings and the UI layout: what sessions and eframe persist.
    pub state: StudioState,
    pub source: Option<Shape>,
    pub target: Option<Shape>,
    /// Messages for the user, newest last; errors stay until dismissed.
    pub messages: Vec<(bool, String)>,
    /// The registry: every stage's slot in pipeline order, the built-in ones
    /// (`app/stages/mod.rs`) first, then those added through [`Document::add_stage`]. A stage
    /// is found by its type ([`Document::slot`]) or its id, never by a field.
    stages: Vec<Box<dyn AnyStage<Document>>>,
    /// The source as shown: deformed by the flow at the timeline's t (None: at rest).
    pub shown_source: Option<Vec<glam::Vec3>>,
    /// The pose `shown_source` holds: (flow cache generation, source generation, t, refined).
    pub shown_pose: Option<(u64, u64, f32, bool)>,
    /// The pose whose exact positions are shown (None: the Hermite sample is shown).
    pub exact_pose: Option<(u64, u64, f32, bool)>,
    pub(crate) pose_changed_at: std::time::Instant,
    pub(crate) exact_running: bool,
    /// Bumped whenever `shown_source` changes, so the viewport re-uploads it.
    pub pose_generation: u64,
    /// A ground-truth map loaded by the user: target vertex of every source vertex.
    pub ground_truth: Option<(PathBuf, Vec<usize>)>,
    /// The vertex clicked last and its match on the other shape.
    pub picked: Option<Pick>,
    /// Clicks place landmark pairs instead of showing matches.
    pub landmark_picking: bool,
    /// The source vertex of a landmark pair waiting for its target.
    pub pending_landmark: Option<usize>,
    pub(crate) transfer_maps: Option<(TransferKey, Arc<TransferMaps>)>,
    pub(crate) transfer_display: Option<(u64, Arc<TransferDisplay>)>,
    /// The session folder that Save and autosave write to.
    pub session_dir: Option<PathBuf>,
    /// The `srif run` folder opened last (the app reads it and saves elsewhere); the stages
    /// of [`Document::run_registry`] without a slot of their own run in it when no session
    /// folder is set.
    pub run_folder: Option<PathBuf>,
    /// The run folder's stages as this document plans them: the library's registry
    /// (`pipeline::stages::registry::RUN_REGISTRY`) and those added at run time
    /// (`app::stages::folder::add_folder_stage`).
    pub(crate) run_registry: Vec<crate::pipeline::stages::RunStage>,
    /// A session whose stage results wait for both inputs to load.
    pub(crate) restoring: Option<session::LoadedSession>,
    /// What the last session save wrote (state JSON, flow result generation) and when.
    pub(crate) autosaved: Option<(String, u64)>,
    pub(crate) last_autosave: std::time::Instant,
    pub(crate) saving_session: bool,
    /// Load and restore on the calling thread (screenshots, tests).
    pub blocking: bool,
    /// The device stages render with (the viewport's, so the app has one device); None
    /// makes a headless one per job.
    pub gpu: Option<GpuContext>,
    /// Stages to start as soon as their inputs are there (start-up options).
    pub run_when_ready: Vec<&'static str>,
    /// Commands raised by completions (e.g. "refine after the flow"), run next frame.
    pub(crate) queued: Vec<Command>,
}

impl StageHost for Document {
    fn stage_slots(&self) -> &[Box<dyn AnyStage<Document>>] {
        &self.stages
    }
    fn stage_slots_mut(&mut self) -> &mut [Box<dyn AnyStage<Document>>] {
        &mut self.stages
    }
    fn queued_stages(&self) -> &[&'static str] {
        &self.run_when_ready
    }
    fn report_info(&mut self, message: String) {
        self.info(message)
    }
    fn report_error(&mut self, message: String) {
        self.error(message)
    }
}

impl Document {
    /// A document holding the stages of `registry`, in its order.
    pub fn new(
        state: StudioState,
        blocking: bool,
        gpu: Option<GpuContext>,
        registry: Vec<Box<dyn AnyStage<Document>>>,
    ) -> Document {
        Document {
            state,
            source: None,
            target: None,
            messages: Vec::new(),
            stages: registry,
            shown_source: None,
            shown_pose: None,
            exact_pose: None,
            pose_changed_at: std::time::Instant::now(),
            exact_running: false,
            pose_generation: 0,
            ground_truth: None,
            picked: None,
            landmark_picking: false,
            pending_landmark: None,
            transfer_maps: None,
            transfer_display: None,
            session_dir: None,
            run_folder: None,
            run_registry: crate::pipeline::stages::registry::RUN_REGISTRY.to_vec(),
            restoring: None,
            autosaved: None,
            last_autosave: std::time::Instant::now(),
            saving_session: false,
            blocking,
            gpu,
            queued: Vec::new(),
            run_when_ready: Vec::new(),
        }
    }

    /// The pairs whose vertices exist on the shapes now loaded (a reloaded mesh may have fewer).
    pub(crate) fn valid_landmarks(&self) -> Vec<LandmarkPair> {
        let (Some(s), Some(t)) = (&self.source, &self.target) else { return Vec::new() };
        let (ns, nt) = (s.normalized.mesh.vertex_count(), t.normalized.mesh.vertex_count());
        self.state.landmarks.iter().copied().filter(|p| p.source < ns && p.target < nt).collect()
    }

    /// (source vertex, its target point) for the flow and the refinement; `aligned` is the
    /// target's positions under the alignment they train with.
    pub fn landmark_ends(&self, aligned: &[glam::Vec3]) -> Vec<(usize, glam::Vec3)> {
        self.valid_landmarks().into_iter().filter_map(|p| aligned.get(p.target).map(|&q| (p.source, q))).collect()
    }

    pub fn info(&mut self, msg: impl Into<String>) {
        self.messages.push((false, msg.into()));
    }

    pub fn error(&mut self, msg: impl Into<String>) {
        let msg = msg.into();
        log::error!("{msg}");
        self.messages.push((true, msg));
    }

    /// What a panicking job becomes.
    pub(crate) fn panic_completion(message: String) -> Completion<Document> {
        completion(move |doc: &mut Document, _| doc.error(message))
    }

    pub(crate) fn path_of(&self, role: Role) -> Option<&PathBuf> {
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

    /// Add a stage to the registry, after those there; it is listed in the pipeline panel
    /// and runs like them. A stage already there is not added twice.
    pub fn add_stage<S: Stage<Host = Document>>(&mut self) {
        if S::slot(self).is_none() {
            self.stages.push(Box::new(StageSlot::<S>::default()));
        }
    }

    /// Add a slot to the registry, after those there (see [`Document::add_stage`]).
    pub(crate) fn push_stage(&mut self, slot: Box<dyn AnyStage<Document>>) {
        self.stages.push(slot);
    }

    /// A stage's slot, found by its type (None: not registered).
    pub fn slot<S: Stage<Host = Document>>(&self) -> Option<&StageSlot<S>> {
        S::slot(self)
    }

    pub fn slot_mut<S: Stage<Host = Document>>(&mut self) -> Option<&mut StageSlot<S>> {
        S::slot_mut(self)
    }

    /// Every stage for the pipeline panel: id, label, status, job.
    pub fn stage_rows(&self) -> Vec<StageRow> {
        self.stages.iter().map(|s| (s.id(), s.label(), s.status(self), s.job(), s.progress_text())).collect()
    }

    /// Forget every stage's results (another document is opened).
    pub(crate) fn clear_stages(&mut self) {
        self.stages.iter_mut().for_each(|s| s.clear());
    }

    /// Take what the running stages streamed since the last frame.
    pub(crate) fn drain_stage_messages(&mut self) {
        self.stages.iter_mut().for_each(|s| s.drain());
    }

    /// A stage's run is planned and waits on time (a debounced re-render).
    pub(crate) fn stage_waiting(&self) -> bool {
        self.stages.iter().any(|s| s.is_waiting())
    }

    /// Work in flight or about to start (a debounced re-render).
    pub fn is_busy(&self, jobs: &JobRunner<Document>) -> bool {
        !jobs.is_idle() || self.stage_waiting() || !self.queued.is_empty() || !self.run_when_ready.is_empty()
    }

    /// Spawn a job; a thread that cannot start becomes an error message.
    pub fn spawn<F>(&mut self, jobs: &mut JobRunner<Document>, label: impl Into<String>, work: F) -> Option<JobId>
    where
        F: FnOnce(&super::jobs::JobCtl) -> Completion<Document> + Send + 'static,
    {
        match jobs.spawn(label, work) {
            Ok(id) => Some(id),
            Err(e) => {
                self.error(e);
                None
            }
        }
    }

    /// Start a stage by id (each stage says what "now" means: [`Stage::run_now`]).
    pub(crate) fn run_stage(&mut self, jobs: &mut JobRunner<Document>, id: &str) {
        // A stage already running answers with its job (see `start_stage`).
        let result = match self.any_stage(id).map(|s| (s.starter(), s.id())) {
            Some((start, id)) => start(self, jobs, id),
            None => Err(format!("no stage named {id}")),
        };
        if let Err(e) = result {
            self.error(e);
        }
    }

    pub fn start_load(&mut self, jobs: &mut JobRunner<Document>, role: Role, path: PathBuf) {
        let weld = self.state.weld;
        if self.blocking {
            let result = load_shape(&path, weld);
            self.apply_loaded(role, path, result);
            return;
        }
        let label = format!("Loading {} {}", role.label().to_lowercase(), path.display());
        self.spawn(jobs, label, move |_| {
            let result = load_shape(&path, weld);
            completion(move |doc: &mut Document, end: &JobEnd| {
                if end.cancelled {
                    doc.info(format!("{}: cancelled", end.label));
                } else {
                    doc.apply_loaded(role, path, result);
                }
            })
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

    pub(crate) fn start_auto_align(&mut self, jobs: &mut JobRunner<Document>, icp: bool) {
        let (Some(s), Some(t)) = (&self.source, &self.target) else {
            self.error("automatic alignment needs both a source and a target");
            return;
        };
        let src = s.normalized.mesh.positions.clone();
        let tgt = t.normalized.mesh.positions.clone();
        let current = self.state.alignment;
        let method = if icp { "ICP" } else { "PCA" };
        self.spawn(jobs, format!("{method} alignment"), move |_| {
            let result = if icp {
                icp_align(&src, &tgt, &current, 60, false)
                    .map(|r| {
                        (
                            r.alignment,
                            format!("RMS {:.4} -> {:.4} in {} iterations", r.rms_before, r.rms_after, r.iterations),
                        )
                    })
                    .ok_or_else(|| "not enough points".to_string())
            } else {
                pca_align(&src, &tgt, &current)
                    .map(|a| (a, "principal axes matched".to_string()))
                    .ok_or_else(|| "not enough points".to_string())
            };
            completion(move |doc: &mut Document, end: &JobEnd| match result {
                _ if end.cancelled => doc.info(format!("{}: cancelled", end.label)),
                Ok((a, summary)) => {
                    doc.state.alignment = a;
                    doc.info(format!("{method}: {summary}"));
                }
                Err(e) => doc.error(format!("{method}: {e}")),
            })
        });
    }

    /// The z range of both shapes (the target aligned), for the height colour map.
    pub(crate) fn height_range(&self) -> (f32, f32) {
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

    /// The source's mesh at the timeline's t, in the target's original frame (None without a flow).
    pub fn deformed_source_mesh(&self) -> Option<crate::geometry::Mesh> {
        let (pts, s, t) = (self.shown_source.as_ref()?, self.source.as_ref()?, self.target.as_ref()?);
        let original_from_aligned = t.original_from_aligned(&self.state.alignment);
        let name = format!("{}_t{:03}", s.loaded.mesh.name, (self.state.timeline.t * 100.0).round() as i32);
        let positions: Vec<glam::Vec3> = pts.iter().map(|&p| original_from_aligned.transform_point3(p)).collect();
        // In the source file's own vertex order (the app welds on load).
        Some(s.loaded.with_positions(&name, &positions))
    }

    /// Start the stages waiting in `run_when_ready` that are ready (see [`ready_to_start`]).
    pub(crate) fn start_when_ready(&mut self, jobs: &mut JobRunner<Document>) {
        let waiting = std::mem::take(&mut self.run_when_ready);
        for id in waiting {
            // The stages put back so far, still waiting, hold those that read them.
            let ready = self.any_stage(id).is_none_or(|s| ready_to_start(self, s));
            if ready {
                self.run_stage(jobs, id);
            } else {
                self.run_when_ready.push(id);
            }
        }
    }
}

//! The document's side of sessions: saving and autosaving it, opening one, restoring each
//! stage from it once the inputs are in, and the stage keys a save writes for `srif run
//! --resume`. The session folder's format itself is [`super::session`].

use super::session::{LoadedSession, SessionSaver, read_session, save_session};
use crate::pipeline::run_folder::sha256_hex;
use std::path::PathBuf;

/// Writes `stage.json` into the session's `views/`, `morph/` and `splats/` with the keys
/// `srif run` gives them (`pipeline::run_folder`), for each stage whose result is current and
/// finished, in a chain (a stage is keyed only when the one before it is): `srif run --resume`
/// then skips them instead of recomputing. The flow is not keyed: the app trains it with its
/// own settings and keeps it at the folder's root, and `srif run` trains its own in `register/`.
pub(crate) fn stage_keys_saver(doc: &super::document::Document) -> Option<SessionSaver> {
    use super::stage::Stage;
    use super::stages::morph::MorphStage;
    use super::stages::splats::SplatsStage;
    use super::stages::views::ViewsStage;
    use crate::pipeline::stages::{FolderStage, RunInputs};
    // The library's stages with the settings the app's results were made with: their keys are
    // the ones `srif run` gives its folders.
    let slot = doc.slot::<ViewsStage>()?;
    let views = slot.current_result_key(ViewsStage::current_key(doc)).filter(|_| slot.result.is_some())?;
    let (alignment, weld) = (views.alignment, doc.state.weld);
    let views = views.stage();
    // `srif run` does not import: an imported morph has no run key.
    let morph = doc
        .slot::<MorphStage>()
        .and_then(|m| m.current_result_key(MorphStage::current_key(doc)).filter(|_| m.result.is_some()))
        .and_then(|k| k.stage());
    let splats = doc
        .slot::<SplatsStage>()
        .and_then(|sp| sp.current_result_key(SplatsStage::current_key(doc)).filter(|_| sp.result.is_some()))
        .map(|k| k.stage(Default::default()));
    Some(Box::new(move |ctx| {
        use crate::pipeline::run_folder::write_stage_record;
        let (Some(src), Some(tgt)) = (ctx.source, ctx.target) else { return Ok(None) };
        let inputs = RunInputs::read(&src.path, &tgt.path, alignment, weld, ctx.dir)?;
        // The bytes keyed must be the ones the stages were made from.
        if sha256_hex(&inputs.source_bytes) != src.sha256 || sha256_hex(&inputs.target_bytes) != tgt.sha256 {
            return Ok(None);
        }
        // Each stage keyed after the one before it, as the runner does; a folder that is not
        // there is not keyed.
        let mut key = String::new();
        let chain: [Option<&dyn FolderStage>; 3] =
            [Some(&views), morph.as_ref().map(|m| m as _), splats.as_ref().map(|s| s as _)];
        for stage in chain.into_iter().map_while(|s| s) {
            key = stage.key(&inputs, &key)?;
            let dir = inputs.folder(&stage.info());
            if dir.is_dir() {
                write_stage_record(&dir, &key, 0.0).map_err(|e| format!("{}: {e}", dir.display()))?;
            }
        }
        Ok(None)
    }))
}

use super::document::Document;
use super::jobs::{JobRunner, completion};

impl Document {
    /// Save the session to `dir` on a worker (quiet: an autosave, no message on success).
    pub fn save_session(&mut self, jobs: &mut JobRunner<Document>, dir: PathBuf, quiet: bool) {
        if self.saving_session {
            return;
        }
        let state = self.state.clone();
        let savers = self.session_savers();
        self.saving_session = true;
        self.autosaved = Some((serde_json::to_string(&self.state).unwrap_or_default(), self.results_generation()));
        self.last_autosave = std::time::Instant::now();
        let started =
            self.spawn(jobs, if quiet { "Autosaving the session" } else { "Saving the session" }, move |_| {
                let result = save_session(&dir, &state, savers).map(|f| {
                    let kept: Vec<&str> = f.stages.keys().map(|k| k.as_str()).collect();
                    format!(
                        "{} ({})",
                        dir.display(),
                        if kept.is_empty() { "no stage results".to_string() } else { kept.join(", ") }
                    )
                });
                completion(move |doc: &mut Document, _| {
                    doc.saving_session = false;
                    match result {
                        Ok(summary) => {
                            if !quiet {
                                doc.info(format!("session saved: {summary}"));
                            }
                            doc.session_dir = Some(dir);
                        }
                        Err(e) => doc.error(format!("session not saved: {e}")),
                    }
                })
            });
        if started.is_none() {
            self.saving_session = false;
        }
    }

    /// Changes whenever a result a session holds does: the flow's (with its refinement) or
    /// the morph's.
    fn results_generation(&self) -> u64 {
        use super::stages::{flow::FlowStage, morph::MorphStage};
        let flow = self.slot::<FlowStage>().map_or(0, |f| f.result_generation());
        flow + (self.slot::<MorphStage>().map_or(0, |m| m.generation) << 32)
    }

    /// Autosave every 10 s while a session folder is set and something changed (never while
    /// a stage is running: its result is about to change).
    pub(crate) fn autosave(&mut self, jobs: &mut JobRunner<Document>) {
        use super::stage::StageHost;
        let Some(dir) = self.session_dir.clone() else { return };
        if self.last_autosave.elapsed() < std::time::Duration::from_secs(10)
            || self.any_stage_running()
            || self.saving_session
        {
            return;
        }
        let now = (serde_json::to_string(&self.state).unwrap_or_default(), self.results_generation());
        if self.autosaved.as_ref() != Some(&now) {
            self.save_session(jobs, dir, true);
        } else {
            self.last_autosave = std::time::Instant::now();
        }
    }

    /// Take what a session held: its state, its stage results (restored once the inputs are
    /// in), its folder for saving; what could not be restored becomes messages.
    pub(crate) fn adopt_session(&mut self, dir: PathBuf, ls: LoadedSession) {
        for p in &ls.problems {
            self.error(format!("session: {p}"));
        }
        for n in &ls.notes {
            self.info(format!("session: {n}"));
        }
        self.state = ls.state.clone();
        let run_folder = ls.run_folder;
        self.restoring = Some(ls);
        self.run_folder = run_folder.then(|| dir.clone());
        if run_folder {
            // A run folder belongs to `srif run` (its stage keys vouch for its files): the app
            // reads it and saves elsewhere.
            self.info(format!("run folder {} opened (Save session writes a session folder of its own)", dir.display()));
            self.session_dir = None;
        } else {
            self.info(format!("session {} opened", dir.display()));
            self.session_dir = Some(dir);
        }
    }

    /// Open a session folder: its state, its inputs (loaded anew) and its stage results.
    pub(crate) fn open_session(&mut self, jobs: &mut JobRunner<Document>, dir: PathBuf) {
        match read_session(&dir) {
            Ok(ls) => {
                self.clear_stages();
                self.shown_source = None;
                self.source = None;
                self.target = None;
                self.adopt_session(dir, ls);
                for role in [super::state::Role::Source, super::state::Role::Target] {
                    if let Some(p) = self.path_of(role).cloned() {
                        self.start_load(jobs, role, p);
                    }
                }
                self.autosaved = Some((serde_json::to_string(&self.state).unwrap_or_default(), 0));
            }
            Err(e) => self.error(e),
        }
    }

    /// Once both inputs are in, every stage takes its result from the session being restored:
    /// done if its key still matches, stale otherwise, not run if its files were missing.
    pub(crate) fn restore_when_ready(&mut self, jobs: &mut JobRunner<Document>) {
        if self.restoring.is_none() || self.source.is_none() || self.target.is_none() {
            return;
        }
        let Some(ls) = self.restoring.take() else { return };
        // Before the flow keys itself: the run's landmark pairs are part of its key.
        use crate::pipeline::stages::{recorded_stage, register::FlowAndRefine};
        let landmark_files = ls.run_stages.as_ref().and_then(recorded_stage::<FlowAndRefine>).and_then(|f| f.landmarks);
        if let (Some([a, b]), Some(s), Some(t)) = (&landmark_files, &self.source, &self.target) {
            match super::landmarks::read_vts_files(s, t, a, b) {
                Ok(pairs) => self.state.landmarks = pairs,
                Err(e) => self.error(format!("the run's landmarks not restored: {e}")),
            }
        }
        use super::stage::StageHost;
        // In pipeline order: each stage keys its result to those before it.
        let restorers: Vec<_> = self.stage_slots().iter().map(|s| (s.restorer(), s.id())).collect();
        for (restore, id) in restorers {
            restore(self, jobs, &ls, id);
        }
    }
}

/// A run's inputs and settings, before its folder: what `srif run` takes from its flags, or,
/// for `--resume DIR`, what a run folder or an app session holds, read as the app reads them
/// (what does not parse is in `problems`).
pub struct PlannedRun {
    pub source: PathBuf,
    pub target: PathBuf,
    pub settings: crate::pipeline::run_folder::RunSettings,
    pub morpher: crate::pipeline::stages::morph::MorpherSpec,
    pub multiview: crate::pipeline::morph::consistency::MultiviewSettings,
    pub alignment: crate::geometry::transform::Alignment,
    pub weld: bool,
    pub problems: Vec<String>,
}

impl PlannedRun {
    /// What the app is set to, as a run (`folder` names where it came from in errors): its
    /// inputs, the built-in stages' settings, the morpher, the alignment and welding. Refused
    /// when it names no input or its morph is imported (`srif run` morphs itself).
    pub(crate) fn of_state(
        state: super::state::StudioState,
        folder: &str,
        problems: Vec<String>,
    ) -> Result<PlannedRun, String> {
        use crate::app::stages::morph::MorpherChoice;
        let input = |p: Option<PathBuf>, role: &str| p.ok_or_else(|| format!("{folder}: no {role} mesh file"));
        if let MorpherChoice::Import(p) = &state.morph.morpher {
            return Err(format!(
                "{folder}: its morph was imported from {}; srif run morphs itself (import with `srif morph --morpher import`)",
                p.display()
            ));
        }
        let morpher = state.morph.morpher_spec().ok_or_else(|| format!("{folder}: no morpher chosen"))?;
        Ok(PlannedRun {
            source: input(state.source_path, "source")?,
            target: input(state.target_path, "target")?,
            settings: crate::pipeline::run_folder::RunSettings {
                views: state.views,
                frames: state.morph.frames,
                splats: state.splats,
                flow: state.flow,
            },
            morpher,
            multiview: state.morph.multiview,
            alignment: state.alignment,
            weld: state.weld,
            problems,
        })
    }

    /// The run into `out`: the built-in stages from these settings (the flow stage's other
    /// options, landmarks and lift, from `register`; the splat stage's extraction and device
    /// from `splats`, its fit from these settings), and every other stage of the registry from
    /// what `recorded` holds for it (a resumed folder's report) or at its defaults. `srif run`
    /// and the app's *Run into folder* both plan so.
    pub fn into_plan(
        self,
        out: PathBuf,
        register: crate::pipeline::stages::register::FlowAndRefine,
        splats: crate::pipeline::stages::splats::FitSplats,
        recorded: Option<&crate::pipeline::stages::StageSettings>,
    ) -> Result<crate::pipeline::run_folder::runner::RunPlan, String> {
        self.into_plan_of(&crate::pipeline::stages::registry::RUN_REGISTRY, out, register, splats, recorded)
    }

    /// [`PlannedRun::into_plan`] with the stages of `registry` (the app's: the run registry and
    /// the stages added to it at run time).
    pub fn into_plan_of(
        self,
        registry: &[crate::pipeline::stages::RunStage],
        out: PathBuf,
        register: crate::pipeline::stages::register::FlowAndRefine,
        splats: crate::pipeline::stages::splats::FitSplats,
        recorded: Option<&crate::pipeline::stages::StageSettings>,
    ) -> Result<crate::pipeline::run_folder::runner::RunPlan, String> {
        use crate::pipeline::run_folder::runner::RunPlan;
        use crate::pipeline::stages::{
            FolderStage, morph::MorphViews, register::FlowAndRefine, splats::FitSplats, views::RenderViews,
        };
        let PlannedRun { source, target, settings, morpher, multiview, alignment, weld, .. } = self;
        let given: Vec<Box<dyn FolderStage>> = vec![
            Box::new(RenderViews { settings: settings.views }),
            Box::new(MorphViews { frames: settings.frames, morpher, multiview }),
            Box::new(FitSplats { fit: settings.splats, ..splats }),
            Box::new(FlowAndRefine { flow: settings.flow, ..register }),
        ];
        Ok(RunPlan {
            source,
            target,
            out,
            alignment,
            weld,
            full_settings: false,
            force: false,
            stages: RunPlan::stages_of(registry, given, recorded).map_err(|e| e.to_string())?,
        })
    }
}

impl super::session::LoadedSession {
    /// The run this folder continues; refused when it names no input or its morph was imported
    /// (`srif run` morphs itself).
    pub fn resume_plan(self) -> Result<PlannedRun, String> {
        let dir = self.dir.display().to_string();
        PlannedRun::of_state(self.state, &dir, self.problems)
    }
}

/// The landmark files a run into a folder writes first: where, and their two texts.
pub(crate) type LandmarkFiles = Option<(PathBuf, (String, String))>;

impl super::document::Document {
    /// The run the app is set to, into `dir`, through the document's run registry: the flow
    /// stage as the app's flow slot runs it (the landmark pairs picked here go in as the files
    /// `srif run --landmarks` takes, to be written into the folder first: the second value), the
    /// splat stage as its slot runs it.
    pub(crate) fn folder_plan(
        &self,
        dir: &std::path::Path,
    ) -> Result<(crate::pipeline::run_folder::runner::RunPlan, LandmarkFiles), String> {
        let folder = dir.display().to_string();
        let planned = PlannedRun::of_state(self.state.clone(), &folder, Vec::new())?;
        let pairs = self.valid_landmarks();
        let landmarks_dir = dir.join("landmarks");
        let landmark_files = match (&self.source, &self.target) {
            (Some(s), Some(t)) if !pairs.is_empty() => {
                Some((landmarks_dir.clone(), super::landmarks::vts_texts(s, t, &pairs)))
            }
            _ => None,
        };
        let register = crate::pipeline::stages::register::FlowAndRefine {
            lift_landmarks: self.state.lift_landmarks,
            landmarks: landmark_files.as_ref().map(|_| {
                [landmarks_dir.join(super::landmarks::SOURCE_FILE), landmarks_dir.join(super::landmarks::TARGET_FILE)]
            }),
            device: self.state.flow_device,
            ..crate::pipeline::stages::register::FlowAndRefine::with_flow(self.state.flow)
        };
        // The splat stage as the app's splat slot runs it (`SplatsKey::stage`).
        let splats = self.state.splat_stage();
        let plan = planned.into_plan_of(&self.run_registry, dir.to_path_buf(), register, splats, None)?;
        Ok((plan, landmark_files))
    }

    /// *Run into folder*: every stage with what the app is set to, through the run folder's
    /// runner (`srif run`'s), into `dir`, off the UI thread with progress and cancel; the folder
    /// is then opened as a session, every stage done. A folder holding a run already is
    /// continued (its current stages kept), as `srif run --resume` would.
    pub(crate) fn run_into_folder(&mut self, jobs: &mut super::jobs::JobRunner<Document>, dir: PathBuf) {
        use crate::pipeline::run_folder::runner::{RunEvent, run_pipeline};
        let folder = dir.display().to_string();
        let (plan, landmark_files) = match self.folder_plan(&dir) {
            Ok(p) => p,
            Err(e) => return self.error(format!("run into folder: {e}")),
        };
        self.spawn(jobs, format!("Running every stage into {folder}"), move |ctl| {
            if let Some((landmarks_dir, texts)) = &landmark_files
                && let Err(e) = super::landmarks::write_vts(landmarks_dir, texts)
            {
                return super::jobs::completion(move |doc: &mut Document, _| {
                    doc.error(format!("run into folder: {e}"))
                });
            }
            let events = |e: RunEvent| {
                if let Some(fraction) = plan.fraction_done(&e) {
                    ctl.set_progress(fraction)
                }
            };
            let result = run_pipeline(&plan, &events, ctl.cancel_flag());
            super::jobs::completion(move |doc: &mut Document, end| match result {
                _ if end.cancelled => doc.info(format!("{}: cancelled (what finished is kept)", end.label)),
                Ok(report) => {
                    doc.info(format!("run into {folder}: done in {:.1} s", report.seconds.unwrap_or(0.0)));
                    doc.queued.push(super::document::Command::OpenSession(dir));
                }
                Err(e) => doc.error(format!("run into {folder}: {e}")),
            })
        });
    }
}

//! The slot of a run-folder stage that has no slot of its own in the app: a stage written once,
//! as a [`crate::pipeline::stages::FolderStage`] in the library with its line in the run
//! registry, is listed in the pipeline panel, run and checked here with no app code of its own.
//!
//! Such a stage keeps its results in its folder, not in memory, so it runs where a folder is:
//! the session's folder, or the `srif run` folder the app opened. Its Run goes through the run
//! folder's runner (`run_folder::runner::run_stages`, the loop `srif run` drives) on the plan
//! the app is set to, up to and including the stage: the stages before it are kept where that
//! folder holds them current and run otherwise, exactly as `srif run --resume` would. Whether its
//! folder is current is read from the folder (its `stage.json` key against the plan's, and its
//! files read back) when a session or run folder is restored and when a run ends; between those
//! the slot compares a fingerprint of what the plan is made from (the inputs as loaded, every
//! stage's settings, the folder), so a change of settings or inputs shows as stale at once.

use crate::app::document::Document;
use crate::app::document_session::LandmarkFiles;
use crate::app::jobs::{JobEnd, JobId, JobRunner, completion};
use crate::app::session::{LoadedSession, SessionSaver};
use crate::app::stage::{AnyStage, Restorer, ResultEvent, StageHost, StageStatus, Starter};
use crate::pipeline::run_folder::runner::{RunEvent, RunPlan, record_in_report, run_stages, stage_keys};
use crate::pipeline::run_folder::{read_stage_record, sha256_hex};
use crate::pipeline::settings::SettingInfo;
use crate::pipeline::stages::RunStage;
use std::any::Any;
use std::path::PathBuf;

/// What the stage's folder held, as last read or run.
#[derive(Clone, Debug, PartialEq)]
pub enum FolderFound {
    /// A complete result for the key the plan gives the stage, and its figures.
    Current(serde_json::Value),
    /// A result made from other inputs or settings.
    Other,
    /// No result (or one whose files do not read back).
    Absent,
}

/// The slot such a stage lives in (see the module's doc).
pub struct FolderSlot {
    entry: RunStage,
    /// What its folder held, with the fingerprint of the plan it was read or run for.
    found: Option<(String, FolderFound)>,
    running: Option<JobId>,
    error: Option<String>,
    cancelled: bool,
}

impl FolderSlot {
    pub(crate) fn new(entry: RunStage) -> FolderSlot {
        FolderSlot { entry, found: None, running: None, error: None, cancelled: false }
    }
}

/// Add a stage of the run folder (a [`crate::pipeline::stages::FolderStage`]) to the
/// document's run registry, after those there, as a line in `RUN_REGISTRY` adds it: *Run into
/// folder* runs it, and the pipeline panel lists it in a [`FolderSlot`] (unless a slot of its
/// own is there). A stage already there is not added twice.
pub fn add_folder_stage(doc: &mut Document, entry: RunStage) {
    if !doc.run_registry.iter().any(|e| e.info.id == entry.info.id) {
        doc.run_registry.push(entry);
    }
    add_folder_slots(doc);
}

/// A shared slot for every stage of the document's run registry that no slot shows.
pub(crate) fn add_folder_slots(doc: &mut Document) {
    for entry in doc.run_registry.clone() {
        if doc.any_stage(entry.info.id).is_none() {
            doc.push_stage(Box::new(FolderSlot::new(entry)));
        }
    }
}

/// The folder the stages without a slot of their own run in: the session's, else the opened
/// `srif run` folder's.
fn working_folder(doc: &Document) -> Option<PathBuf> {
    doc.session_dir.clone().or_else(|| doc.run_folder.clone())
}

/// The plan up to and including stage `id`, the landmark files it writes first, its folder.
fn plan_until(doc: &Document, id: &str) -> Result<(RunPlan, LandmarkFiles), String> {
    let dir = working_folder(doc).ok_or(
        "it keeps its results in a run folder: save the session to a folder (or open a srif run folder) first",
    )?;
    if doc.source.is_none() || doc.target.is_none() {
        return Err("its inputs are not there yet".into());
    }
    let (mut plan, landmarks) = doc.folder_plan(&dir)?;
    let at = plan.stages.iter().position(|s| s.info().id == id).ok_or("it is not in the run registry")?;
    plan.stages.truncate(at + 1);
    Ok((plan, landmarks))
}

/// What `plan` (the document's, see [`plan_until`]) is made from, hashed: its settings, its
/// inputs as loaded (a reload is a new generation) and its folder.
fn fingerprint(doc: &Document, plan: &RunPlan) -> Option<String> {
    let generations = (doc.source.as_ref()?.generation, doc.target.as_ref()?.generation);
    let made_of = (plan.settings(), &plan.out, &plan.source, &plan.target, plan.alignment, plan.weld, generations);
    Some(sha256_hex(serde_json::to_string(&made_of).ok()?.as_bytes()))
}

fn folder_slot<'d>(doc: &'d Document, id: &str) -> Option<&'d FolderSlot> {
    doc.any_stage(id)?.as_any().downcast_ref::<FolderSlot>()
}

fn folder_slot_mut<'d>(doc: &'d mut Document, id: &str) -> Option<&'d mut FolderSlot> {
    doc.stage_slots_mut().iter_mut().find(|s| s.id() == id)?.as_any_mut().downcast_mut::<FolderSlot>()
}

/// Read what the plan's last stage has in its folder (worker side).
fn read_folder(plan: &RunPlan) -> Result<FolderFound, String> {
    let inputs = plan.inputs()?;
    let keys = stage_keys(plan, &inputs).map_err(|e| e.to_string())?;
    let (Some(stage), Some(key)) = (plan.stages.last(), keys.last()) else { return Ok(FolderFound::Absent) };
    let dir = inputs.folder(&stage.info());
    Ok(match read_stage_record(&dir) {
        Some(record) if &record.key == key => match stage.read_back(&inputs, &dir) {
            Ok(figures) => FolderFound::Current(figures),
            Err(_) => FolderFound::Absent,
        },
        Some(_) => FolderFound::Other,
        None => FolderFound::Absent,
    })
}

/// Look at the folder of stage `id` again, as a session or run folder comes in (off the UI
/// thread unless the document loads on its own, as screenshots and tests do).
fn check(doc: &mut Document, jobs: &mut JobRunner<Document>, _session: &LoadedSession, id: &'static str) {
    let planned = plan_until(doc, id).ok().and_then(|(plan, _)| Some((fingerprint(doc, &plan)?, plan)));
    let Some((fingerprint, plan)) = planned else {
        if let Some(slot) = folder_slot_mut(doc, id) {
            slot.found = None;
        }
        return;
    };
    let take = move |doc: &mut Document, found: Result<FolderFound, String>| {
        let Some(slot) = folder_slot_mut(doc, id) else { return };
        match found {
            Ok(found) => slot.found = Some((fingerprint, found)),
            Err(e) => {
                slot.found = None;
                doc.error(format!("{id}: its folder: {e}"));
            }
        }
    };
    if doc.blocking {
        let found = read_folder(&plan);
        take(doc, found);
        return;
    }
    doc.spawn(jobs, format!("Checking {id}'s folder"), move |_| {
        let found = read_folder(&plan);
        completion(move |doc: &mut Document, _| take(doc, found))
    });
}

/// Run stage `id` through the runner into the working folder, with progress and cancel.
fn start(doc: &mut Document, jobs: &mut JobRunner<Document>, id: &'static str) -> Result<(), String> {
    let slot = folder_slot(doc, id).ok_or_else(|| format!("{id}: no such stage"))?;
    if slot.running.is_some() {
        return Ok(());
    }
    let label = slot.entry.info.label;
    let (plan, landmark_files) = plan_until(doc, id).map_err(|e| {
        let e = format!("{label}: {e}");
        if let Some(slot) = folder_slot_mut(doc, id) {
            slot.error = Some(e.clone());
        }
        e
    })?;
    let fingerprint = fingerprint(doc, &plan).unwrap_or_default();
    // In a `srif run` folder the run's report is brought up to date (in a session folder the
    // report is the app's, and session.json records the settings).
    let in_run_folder = doc.session_dir.is_none();
    let folder = plan.out.display().to_string();
    let job = doc.spawn(jobs, format!("Running {label} in {folder}"), move |ctl| {
        let events = |e: RunEvent| {
            if let Some(fraction) = plan.fraction_done(&e) {
                ctl.set_progress(fraction)
            }
        };
        let result = (|| -> Result<FolderFound, String> {
            if let Some((dir, texts)) = &landmark_files {
                crate::app::landmarks::write_vts(dir, texts)?;
            }
            let inputs = plan.inputs()?;
            let outcomes = run_stages(&plan, &inputs, &events, ctl.cancel_flag()).map_err(|e| e.to_string())?;
            let figures = outcomes.last().map(|o| o.figures.clone()).unwrap_or_default();
            if in_run_folder {
                record_in_report(&plan, outcomes).map_err(|e| e.to_string())?;
            }
            Ok(FolderFound::Current(figures))
        })();
        completion(move |doc: &mut Document, end: &JobEnd| {
            let Some(slot) = folder_slot_mut(doc, id) else { return };
            if slot.running == Some(end.id) {
                slot.running = None;
            }
            match result {
                _ if end.cancelled => {
                    slot.cancelled = true;
                    doc.info(format!("{label}: cancelled (the stages that finished are kept in {folder})"));
                }
                Ok(found) => {
                    slot.found = Some((fingerprint, found));
                    doc.info(format!("{label}: done in {folder}"));
                }
                Err(e) => {
                    slot.error = Some(e.clone());
                    doc.error(format!("{label}: {e}"));
                }
            }
        })
    });
    if let Some(slot) = folder_slot_mut(doc, id) {
        slot.running = job;
        slot.error = None;
        slot.cancelled = false;
    }
    Ok(())
}

impl AnyStage<Document> for FolderSlot {
    fn id(&self) -> &'static str {
        self.entry.info.id
    }
    fn label(&self) -> &'static str {
        self.entry.info.label
    }
    fn reads(&self) -> &'static [&'static str] {
        self.entry.info.reads
    }
    fn status(&self, doc: &Document) -> StageStatus {
        if self.running.is_some() {
            return StageStatus::Running;
        }
        if let Some(e) = &self.error {
            return StageStatus::Failed(e.clone());
        }
        if self.cancelled {
            return StageStatus::Cancelled;
        }
        match &self.found {
            None | Some((_, FolderFound::Absent)) => StageStatus::NotRun,
            Some((_, FolderFound::Other)) => StageStatus::Stale,
            Some((made_of, FolderFound::Current(_))) => {
                let now = plan_until(doc, self.id()).ok().and_then(|(plan, _)| fingerprint(doc, &plan));
                if now.as_ref() == Some(made_of) { StageStatus::Done } else { StageStatus::Stale }
            }
        }
    }
    fn has_key(&self, doc: &Document) -> bool {
        plan_until(doc, self.id()).is_ok()
    }
    fn job(&self) -> Option<JobId> {
        self.running
    }
    fn progress_text(&self) -> Option<String> {
        None
    }
    fn figures(&self) -> Option<String> {
        let Some((_, FolderFound::Current(figures))) = &self.found else { return None };
        let text = figures.to_string();
        // One line of the panel: long figures are cut (the folder has them whole).
        Some(match text.char_indices().nth(120) {
            Some((at, _)) => format!("{}…", &text[..at]),
            None => text,
        })
    }
    fn drain(&mut self) {}
    fn is_waiting(&self) -> bool {
        false
    }
    fn clear(&mut self) {
        *self = FolderSlot::new(self.entry);
    }
    fn saver(&self, _doc: &Document) -> Option<SessionSaver> {
        // Its results are its folder's files, already in the session folder.
        None
    }
    fn restorer(&self) -> Restorer<Document> {
        check
    }
    fn starter(&self) -> Starter<Document> {
        start
    }
    fn result_listener(&self) -> fn(&mut Document, &'static str, ResultEvent) {
        |_, _, _| {}
    }
    fn settings(&self, _doc: &Document) -> Vec<(SettingInfo, f64)> {
        Vec::new()
    }
    fn setting_setter(&self) -> fn(&mut Document, &str, f64) {
        |_, _, _| {}
    }
    fn as_any(&self) -> &dyn Any {
        self
    }
    fn as_any_mut(&mut self) -> &mut dyn Any {
        self
    }
}

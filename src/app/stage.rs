//! One slot type for every pipeline stage. A stage is a type implementing [`Stage`] (one file
//! under `app/stages/`): how to read its key from the document, how to start its work, how to
//! take its result, and what it keeps in a session. [`StageSlot`] does the bookkeeping every
//! stage shares: the key the result was made from (so "stale" is computed, never tracked by
//! hand), the job in flight, streamed progress, the last error. The pipeline panel lists the
//! slots through [`AnyStage`] without knowing what they are.

use super::document::Document;
use super::jobs::{JobCtl, JobEnd, JobId, JobRunner, completion};
use super::session::{LoadedSession, SessionSaver};
use std::any::Any;
use std::sync::mpsc::{Receiver, Sender, channel};

/// Where a stage stands, computed from its slot and the document's current key.
#[derive(Clone, Debug, PartialEq)]
pub enum StageStatus {
    NotRun,
    Running,
    Done,
    /// The result was made from other inputs or settings than the current ones.
    Stale,
    /// The last run was cancelled; a partial result may be shown.
    Cancelled,
    Failed(String),
}

impl StageStatus {
    pub fn label(&self) -> &str {
        match self {
            StageStatus::NotRun => "not run",
            StageStatus::Running => "running",
            StageStatus::Done => "done",
            StageStatus::Stale => "stale",
            StageStatus::Cancelled => "cancelled",
            StageStatus::Failed(_) => "failed",
        }
    }
}

/// The work a stage's run does on its worker, with everything it needs moved in.
pub type StageWork<S> = Box<dyn FnOnce(&JobCtl) -> Result<<S as Stage>::Output, String> + Send>;

/// What became of a finished run's output.
pub enum Accepted {
    /// A complete result, now the stage's.
    Complete,
    /// A partial result (cancelled part-way) that the stage keeps and shows.
    Partial,
    /// Nothing was kept (cancelled, or a result for something that is gone).
    Discarded,
}

/// A pipeline stage. Implemented once per stage; the slot and the runner do the rest.
pub trait Stage: Default + Send + 'static {
    /// What a result is made from: input generations, alignment, settings.
    type Key: Clone + PartialEq + std::fmt::Debug + Send + 'static;
    /// What a finished run hands back.
    type Output: Send + 'static;
    /// What a running job streams to the UI (progress details, previews).
    type Message: Send + 'static;
    /// Streamed progress as the panel shows it (the last one received).
    type Progress: Clone + Send + 'static;
    /// Stable identifier (commands, sessions).
    const ID: &'static str;
    /// The pipeline panel's row label.
    const LABEL: &'static str;

    /// What the status bar calls a running job of this stage.
    fn job_label(_key: &Self::Key) -> String {
        format!("Running {}", Self::LABEL)
    }
    /// The key a run would have now; None while its inputs are missing.
    fn current_key(doc: &Document) -> Option<Self::Key>;
    /// The slot in the document (built-in stages are fields; added ones live in `extra`).
    fn slot(doc: &Document) -> Option<&StageSlot<Self>> {
        doc.extra.iter().find_map(|s| s.as_any().downcast_ref::<StageSlot<Self>>())
    }
    fn slot_mut(doc: &mut Document) -> Option<&mut StageSlot<Self>> {
        doc.extra.iter_mut().find_map(|s| s.as_any_mut().downcast_mut::<StageSlot<Self>>())
    }
    /// Copy out of the document what the run needs; `events` streams to the slot.
    fn prepare(doc: &Document, key: &Self::Key, events: Sender<Self::Message>) -> Result<StageWork<Self>, String>;
    /// Take a finished run's output into the document.
    fn accept(doc: &mut Document, key: &Self::Key, output: Self::Output, end: &JobEnd) -> Accepted;
    /// A run is starting (reset what belongs to the last run).
    fn on_start(_slot: &mut StageSlot<Self>) {}
    /// One streamed message (called once per frame for each).
    fn receive(_slot: &mut StageSlot<Self>, _message: Self::Message) {}
    /// This stage's part of a session save: made from the document now, run on the saving
    /// worker (files into the folder, a record for `session.json`). None: nothing to keep.
    fn session_save(_doc: &Document) -> Option<SessionSaver> {
        None
    }
    /// Take this stage's result back from a session once the inputs are in: done if the key
    /// it was made from still matches, stale otherwise; a problem becomes a message.
    fn session_restore(_doc: &mut Document, _jobs: &mut JobRunner<Document>, _session: &LoadedSession) {}
    /// A one-line summary of the streamed progress for the panel.
    fn progress_text(_progress: &Self::Progress) -> Option<String> {
        None
    }
}

/// A stage's state in the document: its data (results), the key they were made from, its job.
pub struct StageSlot<S: Stage> {
    /// The stage's own results (the slot dereferences to it).
    pub data: S,
    /// The key of the result in `data`; None while there is none.
    pub result_key: Option<S::Key>,
    /// The result is complete (false: a partial result of a cancelled run).
    pub finished: bool,
    /// The job in flight and the key it runs for.
    pub running: Option<(JobId, S::Key)>,
    /// The last streamed progress of the current (or last) run.
    pub progress: Option<S::Progress>,
    /// Why the last run failed.
    pub error: Option<String>,
    /// The last run was cancelled and left no result of its own.
    pub cancelled: bool,
    pub tx: Sender<S::Message>,
    rx: Receiver<S::Message>,
}

impl<S: Stage> Default for StageSlot<S> {
    fn default() -> Self {
        let (tx, rx) = channel();
        StageSlot {
            data: S::default(),
            result_key: None,
            finished: false,
            running: None,
            progress: None,
            error: None,
            cancelled: false,
            tx,
            rx,
        }
    }
}

impl<S: Stage> std::ops::Deref for StageSlot<S> {
    type Target = S;
    fn deref(&self) -> &S {
        &self.data
    }
}

impl<S: Stage> std::ops::DerefMut for StageSlot<S> {
    fn deref_mut(&mut self) -> &mut S {
        &mut self.data
    }
}

impl<S: Stage> StageSlot<S> {
    /// A result exists, is complete, and was made from something other than `current`.
    pub fn is_stale(&self, current: Option<S::Key>) -> bool {
        self.result_key.is_some() && self.finished && self.result_key != current
    }

    /// The key of a complete result made from `current` (what the document would give the
    /// stage now): the result is current and may be built on or keyed by what follows it.
    pub fn current_result_key(&self, current: Option<S::Key>) -> Option<S::Key> {
        self.result_key.clone().filter(|k| self.finished && current.as_ref() == Some(k))
    }

    pub fn status(&self, current: Option<S::Key>) -> StageStatus {
        if self.running.is_some() {
            StageStatus::Running
        } else if let Some(e) = &self.error {
            StageStatus::Failed(e.clone())
        } else if self.cancelled {
            StageStatus::Cancelled
        } else if self.result_key.is_none() {
            StageStatus::NotRun
        } else if !self.finished {
            StageStatus::Cancelled
        } else if self.result_key != current {
            StageStatus::Stale
        } else {
            StageStatus::Done
        }
    }

    /// Take a result that did not come from a run (a session): done if its key is current.
    pub fn restore(&mut self, key: S::Key, finished: bool) {
        self.result_key = Some(key);
        self.finished = finished;
        self.error = None;
        self.cancelled = false;
    }

    /// Take every message the worker streamed since the last frame.
    pub fn drain(&mut self) {
        while let Ok(m) = self.rx.try_recv() {
            S::receive(self, m);
        }
    }

    pub fn job(&self) -> Option<JobId> {
        self.running.as_ref().map(|(id, _)| *id)
    }
}

/// Start a stage's run on a worker for the document's current key. Returns the job, or why
/// it could not start (the slot's error says so too).
pub fn start_stage<S: Stage>(doc: &mut Document, jobs: &mut JobRunner<Document>) -> Result<JobId, String> {
    let Some(slot) = S::slot(doc) else { return Err(format!("{}: no such stage", S::ID)) };
    // A run in flight is the answer to a second start, whatever its inputs are doing now.
    if let Some(id) = slot.job() {
        return Ok(id);
    }
    let Some(key) = S::current_key(doc) else {
        return Err(format!("{}: its inputs are not there yet", S::LABEL));
    };
    let Some(slot) = S::slot(doc) else { return Err(format!("{}: no such stage", S::ID)) };
    let work = S::prepare(doc, &key, slot.tx.clone())?;
    let job_key = key.clone();
    let id = jobs.spawn(S::job_label(&key), move |ctl| {
        let output = work(ctl);
        completion(move |doc: &mut Document, end: &JobEnd| finish_stage::<S>(doc, job_key, output, end))
    })?;
    if let Some(slot) = S::slot_mut(doc) {
        slot.running = Some((id, key));
        slot.progress = None;
        slot.error = None;
        slot.cancelled = false;
        S::on_start(slot);
    }
    Ok(id)
}

/// The shared part of every stage's completion.
fn finish_stage<S: Stage>(doc: &mut Document, key: S::Key, output: Result<S::Output, String>, end: &JobEnd) {
    // Messages streamed before the end belong to this run.
    if let Some(slot) = S::slot_mut(doc) {
        slot.drain();
        if slot.job() == Some(end.id) {
            slot.running = None;
        }
    }
    match output {
        Ok(output) => {
            let accepted = S::accept(doc, &key, output, end);
            if let Some(slot) = S::slot_mut(doc) {
                match accepted {
                    Accepted::Complete => slot.restore(key, true),
                    Accepted::Partial => slot.restore(key, false),
                    Accepted::Discarded => slot.cancelled = end.cancelled,
                }
            }
        }
        Err(e) if !end.cancelled => {
            doc.error(format!("{}: {e}", S::LABEL));
            if let Some(slot) = S::slot_mut(doc) {
                slot.error = Some(e);
            }
        }
        Err(_) => {
            doc.info(format!("{}: cancelled", S::LABEL));
            if let Some(slot) = S::slot_mut(doc) {
                slot.cancelled = true;
            }
        }
    }
}

/// A stage as the pipeline panel and the command loop see it, whatever its type.
pub trait AnyStage: Send {
    fn id(&self) -> &'static str;
    fn label(&self) -> &'static str;
    fn status(&self, doc: &Document) -> StageStatus;
    fn job(&self) -> Option<JobId>;
    fn progress_text(&self) -> Option<String>;
    fn drain(&mut self);
    /// This stage's session saver (see [`Stage::session_save`]).
    fn saver(&self, doc: &Document) -> Option<SessionSaver>;
    /// This stage's session restore (see [`Stage::session_restore`]).
    fn restorer(&self) -> fn(&mut Document, &mut JobRunner<Document>, &LoadedSession);
    /// Start this stage (a function of the document, so it can borrow it whole).
    fn starter(&self) -> fn(&mut Document, &mut JobRunner<Document>) -> Result<JobId, String>;
    fn as_any(&self) -> &dyn Any;
    fn as_any_mut(&mut self) -> &mut dyn Any;
}

impl<S: Stage> AnyStage for StageSlot<S> {
    fn id(&self) -> &'static str {
        S::ID
    }
    fn label(&self) -> &'static str {
        S::LABEL
    }
    fn status(&self, doc: &Document) -> StageStatus {
        StageSlot::status(self, S::current_key(doc))
    }
    fn job(&self) -> Option<JobId> {
        StageSlot::job(self)
    }
    fn progress_text(&self) -> Option<String> {
        self.progress.as_ref().and_then(S::progress_text)
    }
    fn drain(&mut self) {
        StageSlot::drain(self)
    }
    fn starter(&self) -> fn(&mut Document, &mut JobRunner<Document>) -> Result<JobId, String> {
        start_stage::<S>
    }
    fn saver(&self, doc: &Document) -> Option<SessionSaver> {
        S::session_save(doc)
    }
    fn restorer(&self) -> fn(&mut Document, &mut JobRunner<Document>, &LoadedSession) {
        S::session_restore
    }
    fn as_any(&self) -> &dyn Any {
        self
    }
    fn as_any_mut(&mut self) -> &mut dyn Any {
        self
    }
}

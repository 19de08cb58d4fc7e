//! One slot type for every pipeline stage. A stage is a type implementing [`Stage`] (one file
//! under `app/stages/`): how to read its key from the document, how to start its work, how to
//! take its result, and what it keeps in a session. [`StageSlot`] does the bookkeeping every
//! stage shares: the key the result was made from (so "stale" is computed, never tracked by
//! hand), the job in flight, streamed progress, the last error. The pipeline panel lists the
//! slots through [`AnyStage`] without knowing what they are.
//!
//! This file knows no document: a stage names the [`StageHost`] it lives in (the app's
//! `Document`), which holds the registry, the slots in pipeline order. Built-in stages are
//! registered exactly as added ones are (`app/stages/mod.rs`), and a stage finds the slots it
//! reads by type ([`Stage::slot`]), so nothing lists the stages but the registry.

use super::jobs::{JobCtl, JobEnd, JobId, JobRunner, completion};
use super::session::{LoadedSession, SessionSaver};
use crate::pipeline::settings::SettingInfo;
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

/// What holds the stages: the registry, in pipeline order, and where messages go.
pub trait StageHost: Sized + 'static {
    fn stage_slots(&self) -> &[Box<dyn AnyStage<Self>>];
    fn stage_slots_mut(&mut self) -> &mut [Box<dyn AnyStage<Self>>];
    /// Stages asked to start as soon as the ones they read are done (see [`ready_to_start`]).
    fn queued_stages(&self) -> &[&'static str];
    fn report_info(&mut self, message: String);
    fn report_error(&mut self, message: String);

    /// A stage found by its id.
    fn any_stage(&self, id: &str) -> Option<&dyn AnyStage<Self>> {
        self.stage_slots().iter().find(|s| s.id() == id).map(|s| &**s)
    }

    /// Some stage has a job in flight.
    fn any_stage_running(&self) -> bool {
        self.stage_slots().iter().any(|s| s.job().is_some())
    }
}

/// What happened to a stage's result, as the stages after it hear it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ResultEvent {
    /// A run finished with a complete result.
    Completed,
    /// A result came back from a session.
    Restored,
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
    /// The document the stage lives in.
    type Host: StageHost;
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
    /// The stages whose results this one is made from (their ids): a queued run waits for
    /// them, and their new results are announced to it ([`Stage::upstream_result`]).
    const READS: &'static [&'static str] = &[];

    /// What the status bar calls a running job of this stage.
    fn job_label(_key: &Self::Key) -> String {
        format!("Running {}", Self::LABEL)
    }
    /// The key a run would have now; None while its inputs are missing.
    fn current_key(doc: &Self::Host) -> Option<Self::Key>;
    /// The stage's slot in the registry (None: the stage is not registered).
    fn slot(doc: &Self::Host) -> Option<&StageSlot<Self>> {
        doc.stage_slots().iter().find_map(|s| s.as_any().downcast_ref::<StageSlot<Self>>())
    }
    fn slot_mut(doc: &mut Self::Host) -> Option<&mut StageSlot<Self>> {
        doc.stage_slots_mut().iter_mut().find_map(|s| s.as_any_mut().downcast_mut::<StageSlot<Self>>())
    }
    /// Copy out of the document what the run needs; `events` streams to the slot.
    fn prepare(doc: &Self::Host, key: &Self::Key, events: Sender<Self::Message>) -> Result<StageWork<Self>, String>;
    /// Take a finished run's output into the document.
    fn accept(doc: &mut Self::Host, key: &Self::Key, output: Self::Output, end: &JobEnd) -> Accepted;
    /// The stage's numeric settings with their values, as the library describes them
    /// (`pipeline::settings`): the panels draw its fields from this, whatever the stage. Empty:
    /// none to set.
    fn settings(_doc: &Self::Host) -> Vec<(SettingInfo, f64)> {
        Vec::new()
    }
    /// Set one of [`Stage::settings`] by name (a panel's field changed).
    fn set_setting(_doc: &mut Self::Host, _name: &str, _value: f64) {}
    /// Run now, as the Run button asks (a stage with its own schedule overrides it).
    fn run_now(doc: &mut Self::Host, jobs: &mut JobRunner<Self::Host>) -> Result<(), String> {
        start_stage::<Self>(doc, jobs).map(|_| ())
    }
    /// A run is planned but waits on time (a debounce): the document is not idle.
    fn is_waiting(_slot: &StageSlot<Self>) -> bool {
        false
    }
    /// A stage this one reads has a new result (`stage` is its id).
    fn upstream_result(_doc: &mut Self::Host, _stage: &'static str, _event: ResultEvent) {}
    /// A run is starting (reset what belongs to the last run).
    fn on_start(_slot: &mut StageSlot<Self>) {}
    /// One streamed message (called once per frame for each).
    fn receive(_slot: &mut StageSlot<Self>, _message: Self::Message) {}
    /// This stage's part of a session save: made from the document now, run on the saving
    /// worker (files into the folder, a record for `session.json`). None: nothing to keep.
    fn session_save(_doc: &Self::Host) -> Option<SessionSaver> {
        None
    }
    /// Take this stage's result back from a session once the inputs are in: done if the key
    /// it was made from still matches, stale otherwise; a problem becomes a message.
    fn session_restore(_doc: &mut Self::Host, _jobs: &mut JobRunner<Self::Host>, _session: &LoadedSession) {}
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
    pub(crate) fn current_result_key(&self, current: Option<S::Key>) -> Option<S::Key> {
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
    pub(crate) fn drain(&mut self) {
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
pub(crate) fn start_stage<S: Stage>(doc: &mut S::Host, jobs: &mut JobRunner<S::Host>) -> Result<JobId, String> {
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
        completion(move |doc: &mut S::Host, end: &JobEnd| finish_stage::<S>(doc, job_key, output, end))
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
fn finish_stage<S: Stage>(doc: &mut S::Host, key: S::Key, output: Result<S::Output, String>, end: &JobEnd) {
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
            if matches!(accepted, Accepted::Complete) {
                announce_result(doc, S::ID, ResultEvent::Completed);
            }
        }
        Err(e) if !end.cancelled => {
            doc.report_error(format!("{}: {e}", S::LABEL));
            if let Some(slot) = S::slot_mut(doc) {
                slot.error = Some(e);
            }
        }
        Err(_) => {
            doc.report_info(format!("{}: cancelled", S::LABEL));
            if let Some(slot) = S::slot_mut(doc) {
                slot.cancelled = true;
            }
        }
    }
}

/// Tell every stage that reads `stage` that it has a new result (a stage's `READS`).
pub(crate) fn announce_result<H: StageHost>(doc: &mut H, stage: &'static str, event: ResultEvent) {
    let listeners: Vec<_> =
        doc.stage_slots().iter().filter(|s| s.reads().contains(&stage)).map(|s| s.result_listener()).collect();
    for listen in listeners {
        listen(doc, stage, event);
    }
}

/// Whether a queued stage may start now: its inputs are there, and none of the stages it
/// reads is running or queued (their results would make its own stale at once).
pub(crate) fn ready_to_start<H: StageHost>(doc: &H, stage: &dyn AnyStage<H>) -> bool {
    stage.has_key(doc)
        && stage
            .reads()
            .iter()
            .all(|id| !doc.queued_stages().contains(id) && doc.any_stage(id).is_none_or(|s| s.job().is_none()))
}

/// How a slot starts its stage: on the document, its job runner and the stage's id.
pub type Starter<H> = fn(&mut H, &mut JobRunner<H>, &'static str) -> Result<(), String>;

/// How a slot takes its result back from a session: on the document, its job runner, the
/// session and the stage's id.
pub type Restorer<H> = fn(&mut H, &mut JobRunner<H>, &LoadedSession, &'static str);

/// A stage as the pipeline panel and the command loop see it, whatever its type.
pub trait AnyStage<H>: Send {
    fn id(&self) -> &'static str;
    fn label(&self) -> &'static str;
    /// The ids of the stages it reads (see [`Stage::READS`]).
    fn reads(&self) -> &'static [&'static str];
    fn status(&self, doc: &H) -> StageStatus;
    /// Its inputs are there: a run would have a key.
    fn has_key(&self, doc: &H) -> bool;
    fn job(&self) -> Option<JobId>;
    fn progress_text(&self) -> Option<String>;
    /// What its last result's figures say, for a line under its row (None: no such line; the
    /// built-in stages show theirs in their own panels).
    fn figures(&self) -> Option<String> {
        None
    }
    fn drain(&mut self);
    fn is_waiting(&self) -> bool;
    /// Forget every result, error and job (another document is opened).
    fn clear(&mut self);
    /// This stage's session saver (see [`Stage::session_save`]).
    fn saver(&self, doc: &H) -> Option<SessionSaver>;
    /// This stage's session restore (see [`Stage::session_restore`]; handed the stage's id, as
    /// the starter is).
    fn restorer(&self) -> Restorer<H>;
    /// Run this stage now (a function of the document, so it can borrow it whole; it is handed
    /// the stage's id, so one function can serve slots of one type).
    fn starter(&self) -> Starter<H>;
    /// What it does when a stage it reads has a new result (see [`Stage::upstream_result`]).
    fn result_listener(&self) -> fn(&mut H, &'static str, ResultEvent);
    /// Its described settings and their values (see [`Stage::settings`]).
    fn settings(&self, doc: &H) -> Vec<(SettingInfo, f64)>;
    /// Set one of them (see [`Stage::set_setting`]).
    fn setting_setter(&self) -> fn(&mut H, &str, f64);
    fn as_any(&self) -> &dyn Any;
    fn as_any_mut(&mut self) -> &mut dyn Any;
}

impl<S: Stage> AnyStage<S::Host> for StageSlot<S> {
    fn id(&self) -> &'static str {
        S::ID
    }
    fn label(&self) -> &'static str {
        S::LABEL
    }
    fn reads(&self) -> &'static [&'static str] {
        S::READS
    }
    fn status(&self, doc: &S::Host) -> StageStatus {
        StageSlot::status(self, S::current_key(doc))
    }
    fn has_key(&self, doc: &S::Host) -> bool {
        S::current_key(doc).is_some()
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
    fn is_waiting(&self) -> bool {
        S::is_waiting(self)
    }
    fn clear(&mut self) {
        *self = StageSlot::default();
    }
    fn starter(&self) -> Starter<S::Host> {
        |doc, jobs, _id| S::run_now(doc, jobs)
    }
    fn saver(&self, doc: &S::Host) -> Option<SessionSaver> {
        S::session_save(doc)
    }
    fn restorer(&self) -> Restorer<S::Host> {
        |doc, jobs, session, _id| S::session_restore(doc, jobs, session)
    }
    fn result_listener(&self) -> fn(&mut S::Host, &'static str, ResultEvent) {
        S::upstream_result
    }
    fn settings(&self, doc: &S::Host) -> Vec<(SettingInfo, f64)> {
        S::settings(doc)
    }
    fn setting_setter(&self) -> fn(&mut S::Host, &str, f64) {
        S::set_setting
    }
    fn as_any(&self) -> &dyn Any {
        self
    }
    fn as_any_mut(&mut self) -> &mut dyn Any {
        self
    }
}

#[cfg(test)]
mod tests {
    //! The slot machinery on a host of its own: nothing here needs the app's document.
    use super::*;

    #[derive(Default)]
    struct Host {
        slots: Vec<Box<dyn AnyStage<Host>>>,
        queued: Vec<&'static str>,
        inputs: bool,
        heard: Vec<(&'static str, ResultEvent)>,
        messages: Vec<String>,
    }

    impl StageHost for Host {
        fn stage_slots(&self) -> &[Box<dyn AnyStage<Host>>] {
            &self.slots
        }
        fn stage_slots_mut(&mut self) -> &mut [Box<dyn AnyStage<Host>>] {
            &mut self.slots
        }
        fn queued_stages(&self) -> &[&'static str] {
            &self.queued
        }
        fn report_info(&mut self, message: String) {
            self.messages.push(message);
        }
        fn report_error(&mut self, message: String) {
            self.messages.push(message);
        }
    }

    #[derive(Default)]
    struct First;
    #[derive(Default)]
    struct Second;

    impl Stage for First {
        type Host = Host;
        type Key = ();
        type Output = ();
        type Message = ();
        type Progress = ();
        const ID: &'static str = "first";
        const LABEL: &'static str = "First";
        fn current_key(doc: &Host) -> Option<()> {
            doc.inputs.then_some(())
        }
        fn prepare(_: &Host, _: &(), _: Sender<()>) -> Result<StageWork<Self>, String> {
            Ok(Box::new(|_| Ok(())))
        }
        fn accept(_: &mut Host, _: &(), _: (), _: &JobEnd) -> Accepted {
            Accepted::Complete
        }
    }

    impl Stage for Second {
        type Host = Host;
        type Key = ();
        type Output = ();
        type Message = ();
        type Progress = ();
        const ID: &'static str = "second";
        const LABEL: &'static str = "Second";
        const READS: &'static [&'static str] = &[First::ID];
        fn current_key(doc: &Host) -> Option<()> {
            doc.inputs.then_some(())
        }
        fn prepare(_: &Host, _: &(), _: Sender<()>) -> Result<StageWork<Self>, String> {
            Ok(Box::new(|_| Ok(())))
        }
        fn accept(_: &mut Host, _: &(), _: (), _: &JobEnd) -> Accepted {
            Accepted::Complete
        }
        fn upstream_result(doc: &mut Host, stage: &'static str, event: ResultEvent) {
            doc.heard.push((stage, event));
        }
    }

    fn host() -> Host {
        Host {
            slots: vec![Box::new(StageSlot::<First>::default()), Box::new(StageSlot::<Second>::default())],
            ..Default::default()
        }
    }

    #[test]
    fn a_queued_stage_waits_for_its_inputs_and_for_the_stages_it_reads() {
        let mut doc = host();
        let second = |doc: &Host| doc.slots.iter().position(|s| s.id() == Second::ID).unwrap();
        assert!(!ready_to_start(&doc, &*doc.slots[second(&doc)]), "no inputs: no key");
        doc.inputs = true;
        assert!(ready_to_start(&doc, &*doc.slots[second(&doc)]));
        doc.queued.push(First::ID);
        assert!(!ready_to_start(&doc, &*doc.slots[second(&doc)]), "what it reads is queued");
        doc.queued.clear();
        First::slot_mut(&mut doc).unwrap().running = Some((7, ()));
        assert!(!ready_to_start(&doc, &*doc.slots[second(&doc)]), "what it reads is running");
        // The first reads nothing: only its inputs hold it.
        assert!(ready_to_start(&doc, &*doc.slots[0]));
    }

    #[test]
    fn a_finished_run_is_announced_to_the_stages_that_read_it_and_only_to_them() {
        let mut doc = host();
        doc.inputs = true;
        let end = JobEnd { id: 1, label: "first".into(), cancelled: false };
        First::slot_mut(&mut doc).unwrap().running = Some((1, ()));
        finish_stage::<First>(&mut doc, (), Ok(()), &end);
        assert_eq!(doc.heard, [(First::ID, ResultEvent::Completed)]);
        assert_eq!(First::slot(&doc).unwrap().status(Some(())), StageStatus::Done);
        // The second's own result is heard by nobody (nothing reads it), a failure by nobody.
        finish_stage::<Second>(&mut doc, (), Ok(()), &JobEnd { id: 2, ..end.clone() });
        finish_stage::<First>(&mut doc, (), Err("broken".into()), &JobEnd { id: 3, ..end });
        assert_eq!(doc.heard.len(), 1);
        assert_eq!(First::slot(&doc).unwrap().status(Some(())), StageStatus::Failed("broken".into()));
        assert!(doc.messages.iter().any(|m| m.contains("First: broken")), "{:?}", doc.messages);
        announce_result(&mut doc, First::ID, ResultEvent::Restored);
        assert_eq!(doc.heard.last(), Some(&(First::ID, ResultEvent::Restored)));
    }
}

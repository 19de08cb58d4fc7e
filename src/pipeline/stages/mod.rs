//! The pipeline's stages as the library names and runs them. [`StageInfo`] gives each one's id,
//! label, run-folder folder and the stages it reads, in pipeline order ([`PIPELINE`]); the app's
//! stage slots take their ids, order and dependencies from it. [`FolderStage`] is a stage as a
//! run folder holds it: one type per stage, its fields its settings, with its key (its inputs,
//! its settings and the key of the stage before it), the check that its folder reads back, and
//! its work ([`views::RenderViews`], [`morph::MorphViews`], [`splats::FitSplats`],
//! [`register::FlowAndRefine`]). The run folder's runner (`srif run`, `srif eval --pipeline
//! full`) drives them in order. The app's stage slots run the same values: each stage's work is
//! a method of its type on results in memory (`RenderViews::render`, `MorphViews::morph`,
//! `FitSplats::fit`, `FlowAndRefine::train` and `refine_end`), streaming the stage's own typed
//! progress, which [`FolderStage::run`] calls on what the run folder holds before it writes the
//! stage's folder; the app keeps its results in memory and keys the folders of a saved session
//! through the same values, so either continues the other's folder.

use crate::geometry::transform::Alignment;
use serde::Serialize;
use serde::de::DeserializeOwned;
use sha2::{Digest, Sha256};
use std::any::Any;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;

pub mod morph;
pub mod register;
pub mod registry;
pub mod splats;
pub mod views;

/// What names a stage and places it in the pipeline.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct StageInfo {
    /// Stable identifier (commands, sessions, run reports).
    pub id: &'static str,
    /// How the app's pipeline panel lists it.
    pub label: &'static str,
    /// Its folder in a run folder (the flow and its refinement share `register/`).
    pub folder: &'static str,
    /// The ids of the stages whose results it is made from.
    pub reads: &'static [&'static str],
}

pub(crate) const VIEWS: StageInfo = StageInfo { id: "views", label: "1 Views", folder: "views", reads: &[] };
pub(crate) const MORPH: StageInfo = StageInfo { id: "morph", label: "2 Morph", folder: "morph", reads: &[VIEWS.id] };
pub(crate) const SPLATS: StageInfo =
    StageInfo { id: "splats", label: "3 Splats", folder: "splats", reads: &[MORPH.id] };
/// Guided by the splats' clouds when they are there, and by matches lifted from the views when
/// asked; the flow runs without either too.
pub const FLOW: StageInfo =
    StageInfo { id: "flow", label: "4 Flow", folder: "register", reads: &[VIEWS.id, SPLATS.id] };
pub const REFINE: StageInfo = StageInfo { id: "refine", label: "5 Refine", folder: "register", reads: &[FLOW.id] };

/// Every stage in pipeline order: each reads only stages before it.
pub const PIPELINE: [StageInfo; 5] = [VIEWS, MORPH, SPLATS, FLOW, REFINE];

/// What every stage of a run is made from: the two input files (their bytes read once, so every
/// key is of the same bytes) and how they are read, and the run folder, in which a stage finds
/// what it reads in the folders of the stages before it.
#[derive(Clone, Debug)]
pub struct RunInputs {
    pub source: PathBuf,
    pub target: PathBuf,
    pub source_bytes: Vec<u8>,
    pub target_bytes: Vec<u8>,
    pub alignment: Alignment,
    pub weld: bool,
    pub out: PathBuf,
}

impl RunInputs {
    /// The inputs' bytes read; a file that does not read is named.
    pub fn read(source: &Path, target: &Path, alignment: Alignment, weld: bool, out: &Path) -> Result<Self, String> {
        let read = |p: &Path| std::fs::read(p).map_err(|e| format!("{}: {e}", p.display()));
        Ok(RunInputs {
            source: source.to_path_buf(),
            target: target.to_path_buf(),
            source_bytes: read(source)?,
            target_bytes: read(target)?,
            alignment,
            weld,
            out: out.to_path_buf(),
        })
    }
    /// The folder of a stage in this run.
    pub fn folder(&self, stage: &StageInfo) -> PathBuf {
        self.out.join(stage.folder)
    }
}

/// A stage's work advanced: `done` of `total` `unit`s (the total may grow), with a line to show.
#[derive(Clone, Debug)]
pub struct Advance<'a> {
    pub unit: &'a str,
    pub done: u64,
    pub total: u64,
    pub message: Option<String>,
}

/// Where a stage reports its advances.
pub type Progress<'p> = &'p (dyn Fn(Advance) + Sync);

/// A stage as a run folder holds it. The runner keys each stage with [`FolderStage::key`] and
/// keeps its folder when the key recorded there matches and [`FolderStage::read_back`] reads
/// it; otherwise it calls [`FolderStage::run`] into the emptied-of-its-record folder. Both
/// return the stage's figures for the run report.
pub trait FolderStage: Any + Send + Sync {
    fn info(&self) -> StageInfo;
    /// Everything the stage runs with, as the run report records it under the stage's id (and
    /// [`RunStage::from_settings`] reads it back for `srif run --resume`).
    fn settings(&self) -> serde_json::Value;
    /// A SHA-256 over the stage's inputs and settings and `before`, the key of the stage before
    /// it (empty for the first): a change anywhere upstream changes every key after it.
    fn key(&self, inputs: &RunInputs, before: &str) -> Result<String, String>;
    /// The figures of a complete folder, or why it is not one.
    fn read_back(&self, inputs: &RunInputs, dir: &Path) -> Result<serde_json::Value, String>;
    /// Do the stage's work into `dir`; its figures.
    fn run(
        &self,
        inputs: &RunInputs,
        dir: &Path,
        progress: Progress,
        cancel: &AtomicBool,
    ) -> Result<serde_json::Value, String>;
}

/// What a run report records of its stages' settings: each stage's [`FolderStage::settings`]
/// under its id.
pub(crate) type StageSettings = BTreeMap<String, serde_json::Value>;

/// A stage of a run folder as the registry holds it: its place in the pipeline, and how a run
/// gets it from the settings a report recorded for it (none recorded: its defaults, the run's).
#[derive(Clone, Copy)]
pub struct RunStage {
    pub info: StageInfo,
    pub from_settings: StageFromSettings,
}

/// How the registry makes a stage from its recorded settings (see [`RunStage`]).
pub(crate) type StageFromSettings = fn(Option<&serde_json::Value>) -> Result<Box<dyn FolderStage>, String>;

impl RunStage {
    /// The registry's entry for a stage type: its `Default` is the run's defaults, and its serde
    /// form (missing fields at their defaults) is what it records.
    pub const fn of<S: FolderStage + Default + DeserializeOwned>(info: StageInfo) -> RunStage {
        RunStage { info, from_settings: stage_from_settings::<S> }
    }
}

fn stage_from_settings<S: FolderStage + Default + DeserializeOwned>(
    recorded: Option<&serde_json::Value>,
) -> Result<Box<dyn FolderStage>, String> {
    match recorded {
        None => Ok(Box::new(S::default())),
        Some(v) => match serde_json::from_value::<S>(v.clone()) {
            Ok(stage) => Ok(Box::new(stage)),
            Err(e) => Err(format!("the settings of stage {}: {e}", S::default().info().id)),
        },
    }
}

/// Stage `S` as `settings` record it, when they hold a record of it that reads.
pub fn recorded_stage<S: FolderStage + Default + DeserializeOwned>(settings: &StageSettings) -> Option<S> {
    serde_json::from_value(settings.get(S::default().info().id)?.clone()).ok()
}

/// A stage's settings as it records them.
fn recorded<T: Serialize>(stage: &T) -> serde_json::Value {
    serde_json::to_value(stage).unwrap_or_default()
}

/// SHA-256 over length-prefixed parts, hex.
fn key_of(parts: &[&[u8]]) -> String {
    let mut h = Sha256::new();
    for p in parts {
        h.update((p.len() as u64).to_le_bytes());
        h.update(p);
    }
    format!("{:x}", h.finalize())
}

fn json_bytes<T: Serialize>(v: &T) -> Vec<u8> {
    serde_json::to_vec(v).unwrap_or_default()
}

fn text<E: std::fmt::Display>(e: E) -> String {
    e.to_string()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_stage_reads_only_stages_before_it() {
        for (i, stage) in PIPELINE.iter().enumerate() {
            for read in stage.reads {
                let at = PIPELINE.iter().position(|s| s.id == *read);
                assert!(at.is_some_and(|at| at < i), "{} reads {read}", stage.id);
            }
        }
    }
}

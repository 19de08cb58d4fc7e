//! The one runner of a run folder: views -> morph -> splats -> flow and refinement, each stage
//! into its folder, skipped when its `stage.json` key matches and its files read back, redone
//! (with everything after it) otherwise. `srif run`, `srif run --resume` and `srif eval
//! --pipeline full` drive it; what it does is streamed as [`RunEvent`]s for the caller to show.

use super::{RUN_FORMAT, RunReport, RunSettings, STAGE_FILE, read_stage_record, write_stage_record};
use crate::geometry::transform::Alignment;
use crate::pipeline::stages::morph::MorphViews;
pub use crate::pipeline::stages::morph::MorpherSpec;
use crate::pipeline::stages::register::FlowAndRefine;
use crate::pipeline::stages::splats::FitSplats;
use crate::pipeline::stages::views::RenderViews;
use crate::pipeline::stages::{FLOW, FolderStage, MORPH, RunInputs, SPLATS, StageInfo, VIEWS};
use serde::Serialize;
use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;
use std::time::Instant;

/// Why a run stopped.
#[derive(Debug, thiserror::Error)]
pub enum RunError {
    #[error("{}: {message}", path.display())]
    File { path: PathBuf, message: String },
    #[error("stage {stage}: {message}")]
    Stage { stage: &'static str, message: String },
    #[error("{0}")]
    Invalid(String),
}

/// Everything a run needs: its inputs, and its stages with their settings.
#[derive(Clone, Debug)]
pub struct RunPlan {
    pub source: PathBuf,
    pub target: PathBuf,
    pub out: PathBuf,
    pub alignment: Alignment,
    pub weld: bool,
    /// Whether the settings are the method's full ones (recorded in the report).
    pub full_settings: bool,
    /// Redo every stage even when its folder is current.
    pub force: bool,
    pub views: RenderViews,
    pub morph: MorphViews,
    pub splats: FitSplats,
    pub register: FlowAndRefine,
}

impl RunPlan {
    /// The stages in pipeline order: what the runner runs, one after the other.
    pub fn stages(&self) -> [&dyn FolderStage; 4] {
        [&self.views, &self.morph, &self.splats, &self.register]
    }
    /// The settings the report records.
    pub fn settings(&self) -> RunSettings {
        RunSettings {
            views: self.views.settings,
            frames: self.morph.frames,
            splats: self.splats.fit.clone(),
            flow: self.register.flow,
        }
    }
}

/// What a run is doing, for the caller to show (a progress bar per stage in `srif run`).
#[derive(Clone, Debug)]
pub enum RunEvent<'a> {
    /// The stage's folder is current: kept.
    Skipped { stage: &'static str, dir: &'a Path },
    /// The stage had a folder that is not current, and why.
    Redoing { stage: &'static str, reason: &'a str },
    /// The stage's work advanced: `done` of `total` `unit`s (the total may grow), with a line.
    Progress { stage: &'static str, unit: &'a str, done: u64, total: u64, message: Option<String> },
    /// The stage finished its work.
    Done { stage: &'static str, seconds: f64 },
}

/// What happened to one stage (the run report's `stages`).
#[derive(Clone, Debug, Serialize)]
pub(crate) struct StageOutcome {
    pub stage: &'static str,
    pub folder: PathBuf,
    /// "ran", or "skipped" (up to date).
    pub status: &'static str,
    /// Why a stage that had a folder ran again.
    pub reason: Option<String>,
    pub seconds: f64,
    pub figures: serde_json::Value,
}

/// The stages a run folder holds, in pipeline order (the refinement runs inside the flow's
/// folder): those of [`RunPlan::stages`].
pub const RUN_STAGES: [StageInfo; 4] = [VIEWS, MORPH, SPLATS, FLOW];

type Events<'e> = &'e (dyn Fn(RunEvent) + Sync);

/// Run `stage` into its folder unless the folder holds a complete result for `key` that the
/// stage reads back.
fn run_stage(
    stage: &dyn FolderStage,
    inputs: &RunInputs,
    key: &str,
    force: bool,
    events: Events,
    cancel: &AtomicBool,
) -> Result<StageOutcome, RunError> {
    let name = stage.info().id;
    let dir = &inputs.folder(&stage.info());
    let mut reason = None;
    if !force && let Some(found) = read_stage_record(dir) {
        if found.key == key {
            match stage.read_back(inputs, dir) {
                Ok(figures) => {
                    events(RunEvent::Skipped { stage: name, dir });
                    return Ok(StageOutcome {
                        stage: name,
                        folder: dir.to_path_buf(),
                        status: "skipped",
                        reason: None,
                        seconds: 0.0,
                        figures,
                    });
                }
                Err(e) => reason = Some(format!("its files do not read back: {e}")),
            }
        } else {
            reason = Some("inputs or settings changed".into());
        }
    }
    if let Some(r) = &reason {
        events(RunEvent::Redoing { stage: name, reason: r });
    }
    let file = |path: &Path, e: std::io::Error| RunError::File { path: path.to_path_buf(), message: e.to_string() };
    // A stale stage.json must not vouch for a half-rewritten folder.
    let _ = std::fs::remove_file(dir.join(STAGE_FILE));
    std::fs::create_dir_all(dir).map_err(|e| file(dir, e))?;
    let started = Instant::now();
    let progress = |a: crate::pipeline::stages::Advance| {
        events(RunEvent::Progress { stage: name, unit: a.unit, done: a.done, total: a.total, message: a.message })
    };
    let figures =
        stage.run(inputs, dir, &progress, cancel).map_err(|message| RunError::Stage { stage: name, message })?;
    let seconds = started.elapsed().as_secs_f64();
    write_stage_record(dir, key, seconds).map_err(|e| file(&dir.join(STAGE_FILE), e))?;
    events(RunEvent::Done { stage: name, seconds });
    Ok(StageOutcome { stage: name, folder: dir.to_path_buf(), status: "ran", reason, seconds, figures })
}

/// Run every stage of `plan` into `plan.out` (see the module's doc). The report is written
/// first without stages (so a run stopped part-way is still a folder the app opens) and again,
/// complete, at the end; it is returned.
pub fn run_pipeline(plan: &RunPlan, events: Events, cancel: &AtomicBool) -> Result<RunReport, RunError> {
    let out = &plan.out;
    let inputs =
        RunInputs::read(&plan.source, &plan.target, plan.alignment, plan.weld, out).map_err(RunError::Invalid)?;
    let started = Instant::now();
    let write_report = |stages: Vec<serde_json::Value>, seconds: Option<f64>| -> Result<RunReport, RunError> {
        let report = RunReport {
            format: RUN_FORMAT.into(),
            // Absolute, with their hashes: the app opens a run folder as a session and checks them.
            source: std::path::absolute(&plan.source).unwrap_or_else(|_| plan.source.clone()),
            target: std::path::absolute(&plan.target).unwrap_or_else(|_| plan.target.clone()),
            source_sha256: Some(super::sha256_hex(&inputs.source_bytes)),
            target_sha256: Some(super::sha256_hex(&inputs.target_bytes)),
            weld: plan.weld,
            full_settings: plan.full_settings,
            settings: plan.settings(),
            stages,
            finished: seconds.is_some(),
            seconds,
            result: Some(out.join(FLOW.folder).join("registered.obj")),
        };
        let fail = |e: std::io::Error| RunError::File { path: out.join(super::RUN_REPORT), message: e.to_string() };
        std::fs::create_dir_all(out).map_err(fail)?;
        report.write(out).map_err(fail)?;
        Ok(report)
    };
    write_report(Vec::new(), None)?;
    let mut outcomes = Vec::new();
    // Each key covers the one before it: a change upstream redoes every stage after it.
    let mut key = String::new();
    for stage in plan.stages() {
        let info = stage.info();
        key = stage.key(&inputs, &key).map_err(|message| RunError::Stage { stage: info.id, message })?;
        outcomes.push(run_stage(stage, &inputs, &key, plan.force, events, cancel)?);
    }
    let stages = outcomes.iter().map(|o| serde_json::to_value(o).unwrap_or_default()).collect();
    write_report(stages, Some(started.elapsed().as_secs_f64()))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pipeline::morph::classical::ClassicalMorpher;

    fn plan() -> RunPlan {
        let settings = RunSettings::default();
        RunPlan {
            source: "s.obj".into(),
            target: "t.obj".into(),
            out: "run".into(),
            alignment: Alignment::default(),
            weld: true,
            full_settings: false,
            force: false,
            views: RenderViews { settings: settings.views },
            morph: MorphViews {
                frames: settings.frames,
                morpher: MorpherSpec::Classical(ClassicalMorpher::default()),
                multiview: Default::default(),
            },
            splats: FitSplats { fit: settings.splats, extract: Default::default(), device: Default::default() },
            register: FlowAndRefine {
                flow: settings.flow,
                refine: Default::default(),
                landmarks: None,
                warp_landmarks: 200,
                warp_min_iou: 0.85,
                lift_landmarks: 0,
                lift: Default::default(),
            },
        }
    }

    /// The keys of a plan's stages in order, each chained to the one before it.
    fn keys(plan: &RunPlan, source_bytes: &[u8]) -> Vec<String> {
        let inputs = RunInputs {
            source: plan.source.clone(),
            target: plan.target.clone(),
            source_bytes: source_bytes.to_vec(),
            target_bytes: b"target".to_vec(),
            alignment: plan.alignment,
            weld: plan.weld,
            out: plan.out.clone(),
        };
        let mut key = String::new();
        plan.stages()
            .iter()
            .map(|s| {
                key = s.key(&inputs, &key).unwrap_or_default();
                key.clone()
            })
            .collect()
    }

    #[test]
    fn the_plans_stages_are_the_run_folders_in_pipeline_order() {
        let infos: Vec<StageInfo> = plan().stages().iter().map(|s| s.info()).collect();
        assert_eq!(infos, RUN_STAGES);
        assert_eq!(plan().settings(), RunSettings::default());
    }

    #[test]
    fn a_change_redoes_its_stage_and_every_stage_after_it_and_no_stage_before() {
        let base = plan();
        let before = keys(&base, b"source");
        assert!(before.iter().all(|k| k.len() == 64));
        // Which of the four keys change, for a change at each stage.
        let changed = |after: Vec<String>| -> Vec<bool> { before.iter().zip(&after).map(|(a, b)| a != b).collect() };
        assert_eq!(changed(keys(&base, b"another source")), [true, true, true, true]);
        let mut p = plan();
        p.morph.frames += 1;
        assert_eq!(changed(keys(&p, b"source")), [false, true, true, true]);
        let mut p = plan();
        p.splats.fit.iterations += 1;
        assert_eq!(changed(keys(&p, b"source")), [false, false, true, true]);
        let mut p = plan();
        p.register.flow.steps += 1;
        assert_eq!(changed(keys(&p, b"source")), [false, false, false, true]);
        // Where the splats rasterise is not part of any key.
        let mut p = plan();
        p.splats.device = crate::pipeline::splats::train::DeviceChoice::Gpu;
        assert_eq!(changed(keys(&p, b"source")), [false, false, false, false]);
    }

    /// The keys' format is a promise to every run folder on disk: a change redoes their stages.
    /// These are the keys the code of session 15 (5e230a5) gave the default plan; session 16's
    /// lift had changed the flow's (an empty part is still hashed), which srif run then redid.
    /// Session 19 made growing Gaussians a default of stage 3: a folder fitted before records no
    /// growing rounds (read back as 0), and with 0 its keys are still the ones it was made with;
    /// today's default plan keys its splats, and so its flow, anew.
    #[test]
    fn the_keys_of_folders_made_before_stay_what_they_were() {
        let mut before = plan();
        before.splats.fit.grow_rounds = 0;
        let keys_before = keys(&before, b"source");
        let short: Vec<&str> = keys_before.iter().map(|k| &k[..16]).collect();
        assert_eq!(
            short,
            ["9ad54040a5406dc5", "d420e86c835deb9c", "eba20bca7bf14eac", "da057dd4f7ba1f7f"],
            "{keys_before:?}"
        );
        let today = keys(&plan(), b"source");
        let changed: Vec<bool> = keys_before.iter().zip(&today).map(|(a, b)| a != b).collect();
        assert_eq!(changed, [false, false, true, true]);
    }

    #[test]
    fn unreadable_landmark_files_are_named_when_the_flow_is_keyed() {
        let mut p = plan();
        p.register.landmarks = Some(["/nonexistent/a.vts".into(), "/nonexistent/b.vts".into()]);
        let inputs =
            RunInputs::read(Path::new(file!()), Path::new(file!()), Alignment::default(), true, Path::new("run"))
                .expect("this source file reads");
        let err = p.register.key(&inputs, "splats").expect_err("missing landmark file");
        assert!(err.contains("/nonexistent/a.vts"), "{err}");
    }
}

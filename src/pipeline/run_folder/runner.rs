//! The one runner of a run folder: views -> morph -> splats -> flow and refinement, each stage
//! into its folder, skipped when its `stage.json` key matches and its files read back, redone
//! (with everything after it) otherwise. `srif run`, `srif run --resume` and `srif eval
//! --pipeline full` drive it; what it does is streamed as [`RunEvent`]s for the caller to show.

use super::{RUN_FORMAT, RunReport, STAGE_FILE, StageOutcome, StageRun, read_stage_record, write_stage_record};
use crate::geometry::transform::Alignment;
pub use crate::pipeline::stages::morph::MorpherSpec;
#[cfg(test)]
use crate::pipeline::stages::registry::RUN_REGISTRY;
use crate::pipeline::stages::{FLOW, FolderStage, RunInputs, RunStage, StageSettings};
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

/// Everything a run needs: its inputs, and its stages with their settings, in pipeline order.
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
    /// What the runner runs, one after the other (see [`RunPlan::stages_of`]).
    pub stages: Vec<Box<dyn FolderStage>>,
}

impl RunPlan {
    /// The stages of `registry` (the library's is [`RUN_REGISTRY`]; the app's adds those added
    /// to it at run time) in its order: those in `given` (the ones a command line set) as
    /// given, each other one from what `recorded` holds for it (the report of the run `--resume`
    /// continues) or at its defaults. A given stage the registry does not hold is refused.
    pub fn stages_of(
        registry: &[RunStage],
        mut given: Vec<Box<dyn FolderStage>>,
        recorded: Option<&StageSettings>,
    ) -> Result<Vec<Box<dyn FolderStage>>, RunError> {
        let mut stages = Vec::new();
        for entry in registry {
            match given.iter().position(|s| s.info().id == entry.info.id) {
                Some(at) => stages.push(given.remove(at)),
                None => stages.push(
                    (entry.from_settings)(recorded.and_then(|r| r.get(entry.info.id))).map_err(RunError::Invalid)?,
                ),
            }
        }
        if let Some(extra) = given.first() {
            return Err(RunError::Invalid(format!("stage {} is not in the run registry", extra.info().id)));
        }
        Ok(stages)
    }
    /// The stage of type `S`, if the plan has one.
    pub fn stage<S: FolderStage>(&self) -> Option<&S> {
        self.stages.iter().find_map(|s| (&**s as &dyn std::any::Any).downcast_ref::<S>())
    }
    /// The stage of type `S`, to change its settings.
    pub fn stage_mut<S: FolderStage>(&mut self) -> Option<&mut S> {
        self.stages.iter_mut().find_map(|s| (&mut **s as &mut dyn std::any::Any).downcast_mut::<S>())
    }
    /// What its stages are made from: the inputs' bytes read (once, so every key is of the same
    /// bytes), how they are read, and the run folder.
    pub fn inputs(&self) -> Result<RunInputs, String> {
        RunInputs::read(&self.source, &self.target, self.alignment, self.weld, &self.out)
    }
    /// How far a run of this plan is, in [0, 1], once `event` happened (each stage an equal
    /// share): what the app's progress bars show. None: the event says nothing of it.
    pub fn fraction_done(&self, event: &RunEvent) -> Option<f32> {
        let at = |stage: &str| self.stages.iter().position(|s| s.info().id == stage).unwrap_or(0) as f32;
        let stages = self.stages.len().max(1) as f32;
        match *event {
            RunEvent::Progress { stage, done, total, .. } => {
                {
                    // A count past its total (a total that grew late) stays within the stage's share.
                    Some((at(stage) + (done as f32 / total.max(1) as f32).min(1.0)) / stages)
                }
            }
            RunEvent::Skipped { stage, .. } | RunEvent::Done { stage, .. } => Some((at(stage) + 1.0) / stages),
            RunEvent::Redoing { .. } => None,
        }
    }
    /// The settings the report records: each stage's under its id.
    pub fn settings(&self) -> StageSettings {
        self.stages.iter().map(|s| (s.info().id.to_string(), s.settings())).collect()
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
                        stage: name.into(),
                        folder: dir.to_path_buf(),
                        status: StageRun::Skipped,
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
    Ok(StageOutcome { stage: name.into(), folder: dir.to_path_buf(), status: StageRun::Ran, reason, seconds, figures })
}

/// Run every stage of `plan` into `plan.out` (see the module's doc). The report is written
/// first without stages (so a run stopped part-way is still a folder the app opens) and again,
/// complete, at the end; it is returned.
pub fn run_pipeline(plan: &RunPlan, events: Events, cancel: &AtomicBool) -> Result<RunReport, RunError> {
    let out = &plan.out;
    let inputs = plan.inputs().map_err(RunError::Invalid)?;
    let started = Instant::now();
    let write_report = |stages: Vec<StageOutcome>, seconds: Option<f64>| -> Result<RunReport, RunError> {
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
    let outcomes = run_stages(plan, &inputs, events, cancel)?;
    write_report(outcomes, Some(started.elapsed().as_secs_f64()))
}

/// Each stage of `plan` in order into its folder under `inputs.out` (kept when current), with
/// no report written: [`run_pipeline`]'s loop, and how the app runs a stage of the registry
/// that has no slot of its own into its session folder (whose `report.json` is the app's).
pub fn run_stages(
    plan: &RunPlan,
    inputs: &RunInputs,
    events: Events,
    cancel: &AtomicBool,
) -> Result<Vec<StageOutcome>, RunError> {
    let mut outcomes = Vec::new();
    for (stage, key) in plan.stages.iter().zip(stage_keys(plan, inputs)?) {
        outcomes.push(run_stage(&**stage, inputs, &key, plan.force, events, cancel)?);
    }
    Ok(outcomes)
}

/// Record in the run folder's report what [`run_stages`] did there: the plan's stages' settings
/// and outcomes replace theirs (or are added, in the plan's order), every other stage's stay.
/// The report then says what the folder holds, so `srif run --resume` and the app read the
/// settings its stages were made with.
pub fn record_in_report(plan: &RunPlan, outcomes: Vec<StageOutcome>) -> Result<(), RunError> {
    let mut report = RunReport::read(&plan.out).map_err(RunError::Invalid)?;
    for stage in &plan.stages {
        report.settings.insert(stage.info().id.to_string(), stage.settings());
    }
    for outcome in outcomes {
        match report.stages.iter_mut().find(|s| s.stage == outcome.stage) {
            Some(recorded) => *recorded = outcome,
            None => report.stages.push(outcome),
        }
    }
    report
        .write(&plan.out)
        .map_err(|e| RunError::File { path: plan.out.join(super::RUN_REPORT), message: e.to_string() })?;
    Ok(())
}

/// The key of every stage of `plan`, in order: each covers the one before it, so a change
/// upstream redoes every stage after it.
pub fn stage_keys(plan: &RunPlan, inputs: &RunInputs) -> Result<Vec<String>, RunError> {
    let mut key = String::new();
    let mut keys = Vec::new();
    for stage in &plan.stages {
        key = stage.key(inputs, &key).map_err(|message| RunError::Stage { stage: stage.info().id, message })?;
        keys.push(key.clone());
    }
    Ok(keys)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pipeline::run_folder::RunSettings;
    use crate::pipeline::stages::morph::MorphViews;
    use crate::pipeline::stages::register::FlowAndRefine;
    use crate::pipeline::stages::splats::FitSplats;
    use crate::pipeline::stages::{PIPELINE, Progress, REFINE, StageInfo};

    fn plan_of(stages: Vec<Box<dyn FolderStage>>, out: &Path) -> RunPlan {
        RunPlan {
            source: "s.obj".into(),
            target: "t.obj".into(),
            out: out.to_path_buf(),
            alignment: Alignment::default(),
            weld: true,
            full_settings: false,
            force: false,
            stages,
        }
    }

    /// The registry's stages at their defaults: `srif run`'s plan with no flags.
    fn plan() -> RunPlan {
        plan_of(RunPlan::stages_of(&RUN_REGISTRY, Vec::new(), None).expect("the registry's defaults"), Path::new("run"))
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
        plan.stages
            .iter()
            .map(|s| {
                key = s.key(&inputs, &key).unwrap_or_default();
                key.clone()
            })
            .collect()
    }

    #[test]
    fn a_runs_progress_gives_each_stage_an_equal_share() {
        let plan = plan();
        let progress = |stage, done, total| RunEvent::Progress { stage, unit: "step", done, total, message: None };
        assert_eq!(plan.fraction_done(&progress("views", 0, 10)), Some(0.0));
        assert_eq!(plan.fraction_done(&progress("morph", 5, 10)), Some(1.5 / 4.0));
        assert_eq!(plan.fraction_done(&progress("splats", 3, 0)), Some(0.75), "within the stage's share");
        assert_eq!(plan.fraction_done(&RunEvent::Skipped { stage: "views", dir: Path::new("v") }), Some(0.25));
        assert_eq!(plan.fraction_done(&RunEvent::Done { stage: "flow", seconds: 1.0 }), Some(1.0));
        assert_eq!(plan.fraction_done(&RunEvent::Redoing { stage: "flow", reason: "changed" }), None);
    }

    #[test]
    fn the_plans_stages_are_the_run_folders_in_pipeline_order() {
        let infos: Vec<StageInfo> = plan().stages.iter().map(|s| s.info()).collect();
        let pipeline: Vec<StageInfo> = PIPELINE.into_iter().filter(|s| *s != REFINE).collect();
        assert_eq!(infos, pipeline);
        // The report's typed view of the defaults' records is the run's defaults.
        let report = RunReport {
            format: RUN_FORMAT.into(),
            source: "s".into(),
            target: "t".into(),
            source_sha256: None,
            target_sha256: None,
            weld: true,
            full_settings: false,
            settings: plan().settings(),
            stages: Vec::new(),
            finished: true,
            seconds: None,
            result: None,
        };
        assert_eq!(report.run_settings(), RunSettings::default());
        assert_eq!(RunSettings::default().stage_settings(), plan().settings());
        // A stage given by the command line replaces the registry's; one it does not hold is refused.
        let frames = MorphViews { frames: 3, ..Default::default() };
        let given = RunPlan::stages_of(&RUN_REGISTRY, vec![Box::new(frames.clone())], None).expect("a plan");
        assert_eq!(plan_of(given, Path::new("run")).stage::<MorphViews>(), Some(&frames));
        let err =
            RunPlan::stages_of(&RUN_REGISTRY, vec![Box::new(Tally::new("tally", 1))], None).err().expect("refused");
        assert!(err.to_string().contains("tally"), "{err}");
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
        p.stage_mut::<MorphViews>().expect("morph").frames += 1;
        assert_eq!(changed(keys(&p, b"source")), [false, true, true, true]);
        let mut p = plan();
        p.stage_mut::<FitSplats>().expect("splats").fit.iterations += 1;
        assert_eq!(changed(keys(&p, b"source")), [false, false, true, true]);
        let mut p = plan();
        p.stage_mut::<FlowAndRefine>().expect("flow").flow.steps += 1;
        assert_eq!(changed(keys(&p, b"source")), [false, false, false, true]);
        let mut p = plan();
        p.stage_mut::<FlowAndRefine>().expect("flow").landmark_consensus = 0.1;
        assert_eq!(changed(keys(&p, b"source")), [false, false, false, true]);
        let mut p = plan();
        p.stage_mut::<FlowAndRefine>().expect("flow").refine.extremities = None;
        assert_eq!(changed(keys(&p, b"source")), [false, false, false, true]);
        // Where the splats rasterise is not part of any key.
        let mut p = plan();
        p.stage_mut::<FitSplats>().expect("splats").device = crate::pipeline::splats::train::DeviceChoice::Gpu;
        assert_eq!(changed(keys(&p, b"source")), [false, false, false, false]);
        // Nor is the hull's tolerance while the hull is off; with it on, it is.
        use crate::pipeline::morph::consistency::Multiview;
        use crate::pipeline::stages::morph::MorphViews;
        let mut p = plan();
        p.stage_mut::<MorphViews>().expect("morph").multiview.tolerance = 3;
        assert_eq!(changed(keys(&p, b"source")), [false, false, false, false]);
        p.stage_mut::<MorphViews>().expect("morph").multiview.mode = Multiview::Hull;
        assert_eq!(changed(keys(&p, b"source")), [false, true, true, true]);
    }

    /// The keys' format is a promise to every run folder on disk: a change redoes their stages.
    /// These are the keys the code of session 15 (5e230a5) gave the default plan; session 16's
    /// lift had changed the flow's (an empty part is still hashed), which srif run then redid.
    /// Session 19 made growing Gaussians a default of stage 3, session 20 the clouds' depth
    /// taken at transmittance 0.85, session 22 the consensus of the warp's landmarks and the
    /// lift, session 25 the refinement's extremity matching: a folder made before records none
    /// of them (read back as 0 or none), and so its keys are still the ones it was made with;
    /// today's default plan keys its splats, and so its flow, anew. Session 32 made the hull's
    /// tolerance 2 unless told, which with the hull off (the default) is keyed as before.
    #[test]
    fn the_keys_of_folders_made_before_stay_what_they_were() {
        let mut before = plan();
        let splats = before.stage_mut::<FitSplats>().expect("splats");
        splats.fit.grow_rounds = 0;
        splats.extract.depth_transmittance = 0.0;
        let flow = before.stage_mut::<FlowAndRefine>().expect("flow");
        flow.landmark_consensus = 0.0;
        flow.refine.extremities = None;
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
        let flow = FlowAndRefine {
            landmarks: Some(["/nonexistent/a.vts".into(), "/nonexistent/b.vts".into()]),
            ..Default::default()
        };
        let inputs =
            RunInputs::read(Path::new(file!()), Path::new(file!()), Alignment::default(), true, Path::new("run"))
                .expect("this source file reads");
        let err = flow.key(&inputs, "splats").expect_err("missing landmark file");
        assert!(err.contains("/nonexistent/a.vts"), "{err}");
    }

    /// A stage of the test's own: it writes `count` lines into `tally.txt` (one more than the
    /// stage before it wrote, when it reads one), so a run of a plan of them shows that the
    /// runner drives any stage, not only the built-in ones.
    #[derive(Clone, Debug, PartialEq)]
    struct Tally {
        id: &'static str,
        count: usize,
    }

    impl Tally {
        fn new(id: &'static str, count: usize) -> Tally {
            Tally { id, count }
        }
        fn info_of(id: &'static str) -> StageInfo {
            StageInfo { id, label: id, folder: id, reads: &[] }
        }
    }

    impl FolderStage for Tally {
        fn info(&self) -> StageInfo {
            Tally::info_of(self.id)
        }
        fn settings(&self) -> serde_json::Value {
            serde_json::json!({ "count": self.count })
        }
        fn key(&self, _inputs: &RunInputs, before: &str) -> Result<String, String> {
            Ok(format!("{before}/{}", self.count))
        }
        fn read_back(&self, _inputs: &RunInputs, dir: &Path) -> Result<serde_json::Value, String> {
            let text = std::fs::read_to_string(dir.join("tally.txt")).map_err(|e| e.to_string())?;
            Ok(serde_json::json!({ "lines": text.lines().count() }))
        }
        fn run(
            &self,
            _inputs: &RunInputs,
            dir: &Path,
            progress: Progress,
            _cancel: &AtomicBool,
        ) -> Result<serde_json::Value, String> {
            progress(crate::pipeline::stages::Advance { unit: "lines", done: 0, total: 1, message: None });
            std::fs::write(dir.join("tally.txt"), "x\n".repeat(self.count)).map_err(|e| e.to_string())?;
            Ok(serde_json::json!({ "lines": self.count }))
        }
    }

    #[test]
    fn the_runner_runs_any_stage_records_its_settings_and_skips_it_when_current() {
        let out = std::env::temp_dir().join(format!("srif-runner-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&out);
        let mut plan = plan_of(vec![Box::new(Tally::new("first", 2)), Box::new(Tally::new("second", 3))], &out);
        plan.source = file!().into();
        plan.target = file!().into();
        let ran = |plan: &RunPlan| -> (RunReport, Vec<String>) {
            let events = std::sync::Mutex::new(Vec::new());
            let report = run_pipeline(
                plan,
                &|e| {
                    if let RunEvent::Done { stage, .. } = e {
                        events.lock().expect("events").push(stage.to_string())
                    }
                },
                &AtomicBool::new(false),
            )
            .expect("the run");
            (report, events.into_inner().expect("events"))
        };
        let (report, done) = ran(&plan);
        assert_eq!(done, ["first", "second"]);
        assert_eq!(report.settings["second"], serde_json::json!({ "count": 3 }));
        assert_eq!(report.figures("second"), Some(&serde_json::json!({ "lines": 3 })));
        // The report on disk is the one returned, its settings keyed by stage.
        assert_eq!(RunReport::read(&out).expect("the report reads").settings, report.settings);
        // Run again: both current. Change the second: only it runs.
        assert!(ran(&plan).1.is_empty());
        plan.stages[1] = Box::new(Tally::new("second", 4));
        assert_eq!(ran(&plan).1, ["second"]);
        let _ = std::fs::remove_dir_all(&out);
    }
}

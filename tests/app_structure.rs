//! The app's structure: a stage added through the public slot API runs in the pipeline panel
//! like the built-in ones (progress, cancel, stale after an input change), the job runner, and
//! a session written before the restructure still opens.

mod common;

use egui_kittest::kittest::Queryable;
use srif_studio::app::document::Document;
use srif_studio::app::jobs::{JobEnd, JobRunner, completion};
use srif_studio::app::screenshot::app_harness;
use srif_studio::app::stage::StageHost;
use srif_studio::app::stage::{Accepted, Stage, StageSlot, StageStatus, StageWork};
use srif_studio::app::stages::flow::FlowStage;
use srif_studio::app::stages::refine::RefineStage;
use srif_studio::app::stages::views::ViewsStage;
use srif_studio::app::{AppOptions, StudioApp};
use srif_studio::geometry::transform::Alignment;
use srif_studio::pipeline::settings::SettingInfo;
use srif_studio::pipeline::stages::{Advance, FLOW, FolderStage, Progress, RunInputs, RunStage, StageInfo};
use std::path::Path;
use std::sync::mpsc::Sender;

/// A stage that is not part of the method: counts the source's vertices slowly, streaming
/// its step, and honours cancel.
#[derive(Default)]
struct DummyStage {
    counted: Option<usize>,
}

#[derive(Clone, Debug, PartialEq)]
struct DummyKey {
    source_generation: u64,
    alignment: Alignment,
    steps: usize,
}

/// How many 10 ms steps a run takes (set per test through the key's source).
static STEPS: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(5);

impl Stage for DummyStage {
    type Host = Document;
    type Key = DummyKey;
    type Output = usize;
    type Message = usize;
    type Progress = (usize, usize);
    const ID: &'static str = "dummy";
    const LABEL: &'static str = "6 Dummy";

    fn current_key(doc: &Document) -> Option<DummyKey> {
        let s = doc.source.as_ref()?;
        Some(DummyKey {
            source_generation: s.generation,
            alignment: doc.state.alignment,
            steps: STEPS.load(std::sync::atomic::Ordering::Relaxed),
        })
    }

    fn prepare(doc: &Document, key: &DummyKey, events: Sender<usize>) -> Result<StageWork<Self>, String> {
        let n = doc.source.as_ref().ok_or("no source")?.normalized.mesh.vertex_count();
        let steps = key.steps;
        Ok(Box::new(move |ctl| {
            for step in 1..=steps {
                if ctl.is_cancelled() {
                    return Err("cancelled".into());
                }
                std::thread::sleep(std::time::Duration::from_millis(10));
                ctl.set_progress(step as f32 / steps as f32);
                let _ = events.send(step);
            }
            Ok(n)
        }))
    }

    fn accept(doc: &mut Document, _key: &DummyKey, output: usize, _end: &JobEnd) -> Accepted {
        let Some(slot) = DummyStage::slot_mut(doc) else { return Accepted::Discarded };
        slot.data.counted = Some(output);
        Accepted::Complete
    }

    fn receive(slot: &mut StageSlot<Self>, step: usize) {
        slot.progress = Some((step, STEPS.load(std::sync::atomic::Ordering::Relaxed)));
    }

    fn progress_text(p: &(usize, usize)) -> Option<String> {
        Some(format!("dummy step {}/{}", p.0, p.1))
    }

    /// Its one setting, described like the library's, so the panel draws a field for it.
    fn settings(_doc: &Document) -> Vec<(SettingInfo, f64)> {
        vec![(DUMMY_STEPS, STEPS.load(std::sync::atomic::Ordering::Relaxed) as f64)]
    }

    fn set_setting(_doc: &mut Document, name: &str, value: f64) {
        if name == DUMMY_STEPS.name {
            STEPS.store(value as usize, std::sync::atomic::Ordering::Relaxed);
        }
    }
}

const DUMMY_STEPS: SettingInfo = SettingInfo::count("run length", "10 ms steps a run takes", 1.0, 5000.0);

fn dummy_status(app: &StudioApp) -> StageStatus {
    DummyStage::slot(&app.doc).map(|s| s.status(DummyStage::current_key(&app.doc))).expect("the dummy stage is there")
}

fn step_until(
    harness: &mut egui_kittest::Harness<'static, StudioApp>,
    what: &str,
    done: impl Fn(&mut egui_kittest::Harness<'static, StudioApp>) -> bool,
) {
    let start = std::time::Instant::now();
    while !done(harness) {
        assert!(start.elapsed() < std::time::Duration::from_secs(120), "timed out waiting for {what}");
        harness.step();
        std::thread::sleep(std::time::Duration::from_millis(5));
    }
}

#[test]
fn a_stage_added_through_the_slot_api_runs_shows_progress_cancels_and_goes_stale() {
    if !common::have_gpu() {
        return;
    }
    let options = AppOptions { blocking_load: true, views_auto: Some(false), ..Default::default() };
    let mut harness = app_harness(options, 1280.0, 900.0);
    harness.state_mut().add_stage::<DummyStage>();
    harness.run_steps(2);
    assert!(harness.query_by_label("6 Dummy").is_some(), "the panel lists the added stage");
    assert_eq!(dummy_status(harness.state()), StageStatus::NotRun);

    // A long run: progress streams into the panel, then Cancel stops it.
    STEPS.store(2000, std::sync::atomic::Ordering::Relaxed);
    harness.get_by_label("Run dummy").click_accesskit();
    step_until(&mut harness, "streamed progress", |h| h.query_by_label_contains("dummy step").is_some());
    assert_eq!(dummy_status(harness.state()), StageStatus::Running);
    harness.get_by_label("Cancel dummy").click_accesskit();
    step_until(&mut harness, "the cancel", |h| !h.state().is_busy());
    harness.run_steps(2);
    assert_eq!(dummy_status(harness.state()), StageStatus::Cancelled);
    assert!(harness.query_by_label("cancelled").is_some(), "the row says so");
    assert!(DummyStage::slot(&harness.state().doc).unwrap().counted.is_none());

    // A short run to the end: done, with its result.
    STEPS.store(5, std::sync::atomic::Ordering::Relaxed);
    harness.get_by_label("Run dummy").click_accesskit();
    step_until(&mut harness, "the run", |h| {
        !h.state().is_busy() && DummyStage::slot(&h.state().doc).unwrap().counted.is_some()
    });
    harness.run_steps(2);
    assert_eq!(dummy_status(harness.state()), StageStatus::Done);
    assert_eq!(DummyStage::slot(&harness.state().doc).unwrap().counted, Some(2903), "the welded cow's vertices");
    assert!(harness.query_by_label("done").is_some());

    // Its described setting is a field of its row, as a built-in stage's are: a change there
    // reaches the stage and, the key being made of it, makes the result stale; the field holds
    // the value to the described range.
    let steps_field = |h: &egui_kittest::Harness<'static, StudioApp>| {
        h.get_by_role_and_label(egui::accesskit::Role::SpinButton, "run length").value()
    };
    // Each stage's settings sit under a collapsed header of its row; the added stage's is last.
    harness.get_all_by_label("settings").last().expect("the added stage's settings header").click_accesskit();
    harness.run_steps(2);
    assert_eq!(steps_field(&harness), Some("5".into()));
    harness.get_by_role_and_label(egui::accesskit::Role::SpinButton, "run length").set_value_accesskit(7.0);
    harness.run_steps(3);
    assert_eq!(STEPS.load(std::sync::atomic::Ordering::Relaxed), 7);
    assert_eq!(steps_field(&harness), Some("7".into()));
    assert_eq!(dummy_status(harness.state()), StageStatus::Stale);
    harness.get_by_role_and_label(egui::accesskit::Role::SpinButton, "run length").set_value_accesskit(1e9);
    harness.run_steps(3);
    assert_eq!(STEPS.load(std::sync::atomic::Ordering::Relaxed), 5000);
    STEPS.store(5, std::sync::atomic::Ordering::Relaxed);
    harness.run_steps(2);
    assert_eq!(dummy_status(harness.state()), StageStatus::Done);

    // An input change makes it stale: nothing tracked it by hand.
    harness.get_by_role_and_label(egui::accesskit::Role::Slider, "Rotate Z").set_value_accesskit(20.0);
    harness.run_steps(3);
    assert_eq!(dummy_status(harness.state()), StageStatus::Stale);
    assert!(harness.query_by_label("stale").is_some());
    // And the rows the method has are all still listed, in order.
    let rows: Vec<&str> = harness.state().doc.stage_rows().iter().map(|r| r.1).collect();
    assert_eq!(rows, ["1 Views", "2 Morph", "3 Splats", "4 Flow", "5 Refine", "6 Dummy"]);
}

#[test]
fn the_job_runner_applies_completions_in_order_reports_progress_cancels_and_survives_panics() {
    #[derive(Default)]
    struct Log(Vec<String>);
    let mut jobs: JobRunner<Log> = JobRunner::new(|m| completion(move |log: &mut Log, _| log.0.push(m)));
    let mut log = Log::default();
    let slow = jobs
        .spawn("slow", |ctl| {
            while !ctl.is_cancelled() {
                ctl.set_progress(0.5);
                std::thread::sleep(std::time::Duration::from_millis(2));
            }
            completion(|log: &mut Log, end: &JobEnd| log.0.push(format!("slow cancelled={}", end.cancelled)))
        })
        .unwrap();
    jobs.spawn("panics", |_| panic!("boom")).unwrap();
    let start = std::time::Instant::now();
    while jobs.progress(slow).unwrap_or(0.0) < 0.5 {
        assert!(start.elapsed().as_secs() < 10);
        std::thread::sleep(std::time::Duration::from_millis(1));
    }
    jobs.cancel(slow);
    while !jobs.is_idle() {
        assert!(start.elapsed().as_secs() < 10);
        jobs.apply_finished(&mut log);
        std::thread::sleep(std::time::Duration::from_millis(1));
    }
    assert!(log.0.iter().any(|m| m == "slow cancelled=true"), "{:?}", log.0);
    assert!(log.0.iter().any(|m| m.contains("panics: internal error: boom")), "{:?}", log.0);
    assert_eq!(jobs.progress(slow), None, "a finished job has no progress");
}

/// Copy the fixture session (written by the app before the restructure) to a folder of its
/// own, with its input paths pointing at this checkout's assets (as a user who moved the
/// folder would fix them; the recorded hashes are untouched).
fn fixture_session(dir: &Path) -> std::path::PathBuf {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let fixture = root.join("tests/data/session-v1");
    let session = dir.join("session");
    std::fs::create_dir_all(session.join("views")).unwrap();
    for entry in walk(&fixture) {
        let rel = entry.strip_prefix(&fixture).unwrap();
        std::fs::copy(&entry, session.join(rel)).unwrap();
    }
    let text = std::fs::read_to_string(session.join("session.json")).unwrap();
    let mut v: serde_json::Value = serde_json::from_str(&text).unwrap();
    for (key, file) in [("source", "teapot_a.obj"), ("target", "teapot_b.obj")] {
        let p = root.join("assets").join(file);
        v[key]["path"] = serde_json::json!(p);
        v["state"][format!("{key}_path")] = serde_json::json!(p);
    }
    std::fs::write(session.join("session.json"), serde_json::to_string_pretty(&v).unwrap()).unwrap();
    session
}

fn walk(dir: &Path) -> Vec<std::path::PathBuf> {
    let mut out = Vec::new();
    for e in std::fs::read_dir(dir).unwrap() {
        let p = e.unwrap().path();
        if p.is_dir() { out.extend(walk(&p)) } else { out.push(p) }
    }
    out
}

#[test]
fn a_session_written_before_the_restructure_still_opens() {
    if !common::have_gpu() {
        return;
    }
    use srif_studio::pipeline::flow::weights::FlowWeights;
    let dir = tempfile::tempdir().unwrap();
    let session = fixture_session(dir.path());
    let saved = FlowWeights::load(&session.join("flow.safetensors")).unwrap();
    let options = AppOptions {
        session: Some(session.clone()),
        views_auto: Some(false),
        blocking_load: true,
        ..Default::default()
    };
    let mut harness = app_harness(options, 1400.0, 860.0);
    step_until(&mut harness, "the restored flow", |h| {
        h.state().slot::<FlowStage>().unwrap().cache.is_some() && !h.state().is_busy()
    });
    let app = harness.state();
    let errors: Vec<&String> = app.messages.iter().filter(|(e, _)| *e).map(|(_, m)| m).collect();
    assert!(errors.is_empty(), "{errors:?}");
    assert_eq!(app.state.alignment.euler_deg, [10.0, 0.0, 0.0]);
    assert!((app.state.timeline.t - 0.4).abs() < 1e-6);
    assert_eq!(
        **app.slot::<FlowStage>().unwrap().weights.as_ref().unwrap(),
        saved,
        "the saved network, not a retrained one"
    );
    assert!(app.slot::<FlowStage>().unwrap().progress.is_none(), "nothing trained");
    assert_eq!(app.slot::<FlowStage>().unwrap().status(FlowStage::current_key(app)), StageStatus::Done);
    assert!(app.slot::<FlowStage>().unwrap().is_refined(), "stage 5 came back");
    assert_eq!(
        app.slot::<RefineStage>().unwrap().status(srif_studio::app::stages::refine::RefineStage::current_key(&app.doc)),
        StageStatus::Done
    );
    assert_eq!(app.slot::<ViewsStage>().unwrap().status(ViewsStage::current_key(app)), StageStatus::Done);
    assert_eq!(app.slot::<ViewsStage>().unwrap().cameras().len(), 4);
    assert_eq!(harness.query_all_by_label("done").count(), 3, "views, flow and refine rows say done");
    // The restored flow moves the source.
    let shown = app.shown_source.clone().expect("a posed source at t = 0.4");
    let rest = &app.source.as_ref().unwrap().normalized.mesh.positions;
    assert!(shown.iter().zip(rest).any(|(a, b)| a.distance(*b) > 1e-4));
    // A landmark pair picked now constrains the refinement alone: the flow stays done (a new
    // one would train the same network), the refinement is stale.
    let flow_key = FlowStage::current_key(harness.state());
    {
        use srif_studio::app::landmarks::LandmarkCommand;
        let app = harness.state_mut();
        app.landmark_command(LandmarkCommand::SetPicking(true));
        app.landmark_click(Some(10), None);
        app.landmark_click(None, Some(20));
        assert_eq!(app.state.landmarks.len(), 1);
    }
    let app = harness.state();
    assert_eq!(FlowStage::current_key(app), flow_key);
    assert_eq!(app.slot::<FlowStage>().unwrap().status(FlowStage::current_key(app)), StageStatus::Done);
    assert_eq!(app.slot::<RefineStage>().unwrap().status(RefineStage::current_key(&app.doc)), StageStatus::Stale);
}

#[test]
fn the_flow_fields_offer_exactly_the_range_the_flow_accepts() {
    if !common::have_gpu() {
        return;
    }
    use srif_studio::pipeline::flow::FlowSettings;
    use srif_studio::pipeline::settings::{Describe, check_ranges};
    let options = AppOptions { blocking_load: true, views_auto: Some(false), ..Default::default() };
    let mut harness = app_harness(options, 1280.0, 900.0);
    harness.run_steps(2);
    let width = FlowSettings::SETTINGS.iter().find(|s| s.info.name == "hidden width").expect("described").info;
    let field = |h: &egui_kittest::Harness<'static, StudioApp>| {
        h.get_by_role_and_label(egui::accesskit::Role::SpinButton, "hidden width").value()
    };
    // Past either end the field holds the described end, which the flow's own check accepts.
    for (asked, held) in [(1e9, width.max), (-5.0, width.min)] {
        harness.get_by_role_and_label(egui::accesskit::Role::SpinButton, "hidden width").set_value_accesskit(asked);
        harness.run_steps(3);
        let flow = harness.state().doc.state.flow;
        assert_eq!(flow.hidden as f64, held, "asked {asked}");
        assert_eq!(field(&harness), Some(format!("{held}")));
        assert!(check_ranges(&flow).is_ok());
    }
    // The steps' field keeps the learning-rate decay at half the steps, as the presets do.
    harness.get_by_role_and_label(egui::accesskit::Role::SpinButton, "steps").set_value_accesskit(300.0);
    harness.run_steps(3);
    let flow = harness.state().doc.state.flow;
    assert_eq!((flow.steps, flow.decay_every), (300, 150));
}

/// A stage of the run folder that is not part of the method and has no slot of its own in the
/// app: it counts the lines of the flow's `s2t.txt` into `count/count.txt`.
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
struct CountMatches {
    #[serde(default)]
    tag: u32,
}

const COUNT: StageInfo = StageInfo { id: "count", label: "6 Count", folder: "count", reads: &[FLOW.id] };

impl FolderStage for CountMatches {
    fn info(&self) -> StageInfo {
        COUNT
    }
    fn settings(&self) -> serde_json::Value {
        serde_json::to_value(self).unwrap_or_default()
    }
    fn key(&self, _inputs: &RunInputs, before: &str) -> Result<String, String> {
        Ok(format!("{before}/count{}", self.tag))
    }
    fn read_back(&self, _inputs: &RunInputs, dir: &Path) -> Result<serde_json::Value, String> {
        let text = std::fs::read_to_string(dir.join("count.txt")).map_err(|e| e.to_string())?;
        let lines: usize = text.trim().parse().map_err(|e: std::num::ParseIntError| e.to_string())?;
        Ok(serde_json::json!({ "lines": lines }))
    }
    fn run(
        &self,
        inputs: &RunInputs,
        dir: &Path,
        progress: Progress,
        _cancel: &std::sync::atomic::AtomicBool,
    ) -> Result<serde_json::Value, String> {
        let s2t = std::fs::read_to_string(inputs.folder(&FLOW).join("s2t.txt")).map_err(|e| e.to_string())?;
        progress(Advance { unit: "file", done: 1, total: 1, message: None });
        std::fs::write(dir.join("count.txt"), s2t.lines().count().to_string()).map_err(|e| e.to_string())?;
        self.read_back(inputs, dir)
    }
}

fn count_status(app: &StudioApp) -> StageStatus {
    app.doc.any_stage(COUNT.id).map(|s| s.status(&app.doc)).expect("the count stage is listed")
}

/// A stage written once, in the library's terms (a `FolderStage` and its registry entry), runs in
/// the app with no app code of its own: *Run into folder* runs it after the flow as `srif run`
/// would, the pipeline panel lists it with the status its folder gives it and its figures, a
/// change of settings makes it stale at once, and its Run goes through the runner into the
/// opened folder (redoing only what the change touched).
#[test]
fn a_run_folder_stage_without_an_app_slot_runs_in_the_app_through_the_runner() {
    if !common::have_gpu() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let options = AppOptions { views_auto: Some(false), ..common::teapot_app(dir.path()) };
    let mut harness = app_harness(options, 1400.0, 900.0);
    common::tiny_pipeline(&mut harness.state_mut().state);
    harness.state_mut().add_folder_stage(RunStage::of::<CountMatches>(COUNT));
    harness.run_steps(2);
    assert!(harness.query_by_label("6 Count").is_some(), "the panel lists the stage");
    assert_eq!(count_status(harness.state()), StageStatus::NotRun);

    // With no folder to keep its result in, Run says what it needs.
    harness.get_by_label("Run count").click_accesskit();
    harness.run_steps(2);
    assert!(
        matches!(count_status(harness.state()), StageStatus::Failed(e) if e.contains("save the session")),
        "{:?}",
        count_status(harness.state())
    );

    // *Run into folder*: the runner runs it after the flow; the folder opened, its slot reads it.
    let out = dir.path().join("run");
    harness.state_mut().execute(srif_studio::app::Command::RunIntoFolder(out.clone()));
    step_until(&mut harness, "the run and the folder opened", |h| {
        let app = h.state();
        app.doc.slot::<FlowStage>().is_some_and(|f| f.cache.is_some()) && !app.is_busy()
    });
    harness.run_steps(2);
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).expect("report")).expect("json");
    let ran: Vec<&str> = report["stages"].as_array().unwrap().iter().map(|s| s["stage"].as_str().unwrap()).collect();
    let ran = ran.into_iter().map(String::from).collect::<Vec<_>>();
    assert_eq!(ran, ["views", "morph", "splats", "flow", "count"]);
    assert_eq!(std::fs::read_to_string(out.join("count/count.txt")).unwrap(), "792", "one line per file vertex");
    assert_eq!(count_status(harness.state()), StageStatus::Done, "{:?}", harness.state().doc.messages);
    assert!(harness.query_by_label_contains("\"lines\":792").is_some(), "its figures under its row");

    // A change of the flow's settings: stale at once, nothing tracked it by hand.
    harness.state_mut().state.flow.steps = 13;
    harness.run_steps(2);
    assert_eq!(count_status(harness.state()), StageStatus::Stale);
    let flow_key = || std::fs::read_to_string(out.join("register/stage.json")).expect("the flow's record");
    let (views_key, old_flow_key) = (std::fs::read_to_string(out.join("views/stage.json")).unwrap(), flow_key());

    // Its Run goes through the runner into the opened folder: the flow is redone, the views kept.
    harness.get_by_label("Run count").click_accesskit();
    harness.run_steps(1);
    assert_eq!(count_status(harness.state()), StageStatus::Running);
    step_until(&mut harness, "the count's run", |h| {
        !h.state().is_busy() && count_status(h.state()) != StageStatus::Running
    });
    assert_eq!(count_status(harness.state()), StageStatus::Done, "{:?}", harness.state().doc.messages);
    assert_ne!(flow_key(), old_flow_key, "the flow ran again with the new steps");
    assert_eq!(std::fs::read_to_string(out.join("views/stage.json")).unwrap(), views_key, "the views were kept");
    // The run's report says what its folders now hold: the flow's new settings, the count's run.
    let report = srif_studio::pipeline::run_folder::RunReport::read(&out).expect("the run's report");
    assert_eq!(report.run_settings().flow.steps, 13);
    assert_eq!(report.stages.iter().map(|s| s.stage.as_str()).collect::<Vec<_>>(), ran);

    // Opened again with its file gone, it reads as not run.
    std::fs::remove_file(out.join("count/count.txt")).unwrap();
    harness.state_mut().execute(srif_studio::app::Command::OpenSession(out.clone()));
    step_until(&mut harness, "the folder opened again", |h| {
        !h.state().is_busy() && h.state().doc.slot::<FlowStage>().is_some_and(|f| f.cache.is_some())
    });
    harness.run_steps(2);
    assert_eq!(count_status(harness.state()), StageStatus::NotRun);
    assert_eq!(harness.state().state.flow.steps, 13, "the report's settings came back");

    // In a session folder it runs the same way; the session's own report (the app's
    // registration report, which `srif export` reads) is left as the app wrote it.
    let session = dir.path().join("session");
    harness.state_mut().save_session(session.clone(), false);
    step_until(&mut harness, "the save", |h| !h.state().is_busy());
    let app_report = std::fs::read_to_string(session.join("report.json")).expect("the app's report");
    harness.get_by_label("Run count").click_accesskit();
    harness.run_steps(1);
    step_until(&mut harness, "the count's run in the session", |h| {
        !h.state().is_busy() && count_status(h.state()) != StageStatus::Running
    });
    assert_eq!(count_status(harness.state()), StageStatus::Done, "{:?}", harness.state().doc.messages);
    assert_eq!(std::fs::read_to_string(session.join("count/count.txt")).unwrap(), "792");
    assert_eq!(std::fs::read_to_string(session.join("report.json")).unwrap(), app_report);
}

//! The one runner of a run folder: views -> morph -> splats -> flow and refinement, each stage
//! into its folder, skipped when its `stage.json` key matches and its files read back, redone
//! (with everything after it) otherwise. `srif run`, `srif run --resume` and `srif eval
//! --pipeline full` drive it; what it does is streamed as [`RunEvent`]s for the caller to show.

use super::{
    RUN_FORMAT, RunReport, RunSettings, STAGE_FILE, morph_key, read_stage_record, register_key, splats_key, views_key,
    write_stage_record,
};
use crate::geometry::transform::Alignment;
use crate::pipeline::morph::consistency::MultiviewSettings;
use crate::pipeline::morph::{read_morph, write_morph};
use crate::pipeline::refine::RefineSettings;
use crate::pipeline::register::{RegisterOptions, RegisterReport, landmark_pairs, register};
use crate::pipeline::splats::extract::ExtractSettings;
use crate::pipeline::splats::io::load_model;
use crate::pipeline::splats::train::SplatPhase;
use crate::pipeline::splats::{SplatReport, run_splats_on, source_in_views_frame};
pub use crate::pipeline::stages::MorpherSpec;
use crate::pipeline::stages::{FLOW, MORPH, SPLATS, VIEWS, run_morph};
use crate::pipeline::views::{read_views, render_and_write_views};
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

/// Everything a run needs.
#[derive(Clone, Debug)]
pub struct RunPlan {
    pub source: PathBuf,
    pub target: PathBuf,
    pub out: PathBuf,
    pub settings: RunSettings,
    pub morpher: MorpherSpec,
    pub multiview: MultiviewSettings,
    pub alignment: Alignment,
    pub weld: bool,
    /// Whether `settings` are the method's full ones (recorded in the report).
    pub full_settings: bool,
    pub extract: ExtractSettings,
    pub refine: RefineSettings,
    /// The user's landmark files (source, target), soft constraints of the flow and refinement.
    pub landmarks: Option<[PathBuf; 2]>,
    pub warp_landmarks: usize,
    pub warp_min_iou: f32,
    /// Source vertices whose match lifted from the views' 2-D flows becomes a soft landmark of
    /// the flow and refinement (0: off), and how matches are lifted.
    pub lift_landmarks: usize,
    pub lift: crate::pipeline::morph::lift::LiftSettings,
    /// Redo every stage even when its folder is current.
    pub force: bool,
    /// Where the splat fit rasterises (not part of the stage's key: the devices agree within
    /// float rounding).
    pub device: crate::pipeline::splats::train::DeviceChoice,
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
pub struct StageOutcome {
    pub stage: &'static str,
    pub folder: PathBuf,
    /// "ran", or "skipped" (up to date).
    pub status: &'static str,
    /// Why a stage that had a folder ran again.
    pub reason: Option<String>,
    pub seconds: f64,
    pub figures: serde_json::Value,
}

/// The stage folders of a run, in pipeline order, with the names the report gives them (the
/// refinement runs inside the flow's folder).
pub const RUN_STAGES: [(&str, &str); 4] =
    [(VIEWS.id, VIEWS.folder), (MORPH.id, MORPH.folder), (SPLATS.id, SPLATS.folder), (FLOW.id, FLOW.folder)];

type Events<'e> = &'e (dyn Fn(RunEvent) + Sync);

/// Run `work` into `dir` unless `dir` holds a complete result for `key` that `check` reads back.
fn stage(
    name: &'static str,
    dir: &Path,
    key: &str,
    force: bool,
    events: Events,
    check: impl Fn(&Path) -> Result<serde_json::Value, String>,
    work: impl FnOnce(&Path) -> Result<serde_json::Value, String>,
) -> Result<StageOutcome, RunError> {
    let mut reason = None;
    if !force && let Some(found) = read_stage_record(dir) {
        if found.key == key {
            match check(dir) {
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
    let figures = work(dir).map_err(|message| RunError::Stage { stage: name, message })?;
    let seconds = started.elapsed().as_secs_f64();
    write_stage_record(dir, key, seconds).map_err(|e| file(&dir.join(STAGE_FILE), e))?;
    events(RunEvent::Done { stage: name, seconds });
    Ok(StageOutcome { stage: name, folder: dir.to_path_buf(), status: "ran", reason, seconds, figures })
}

fn text<E: std::fmt::Display>(e: E) -> String {
    e.to_string()
}

/// Run every stage of `plan` into `plan.out` (see the module's doc). The report is written
/// first without stages (so a run stopped part-way is still a folder the app opens) and again,
/// complete, at the end; it is returned.
pub fn run_pipeline(plan: &RunPlan, events: Events, cancel: &AtomicBool) -> Result<RunReport, RunError> {
    let read =
        |p: &Path| std::fs::read(p).map_err(|e| RunError::File { path: p.to_path_buf(), message: e.to_string() });
    let (src_bytes, tgt_bytes) = (read(&plan.source)?, read(&plan.target)?);
    let (settings, out, weld, alignment) = (&plan.settings, &plan.out, plan.weld, plan.alignment);
    let started = Instant::now();
    let write_report = |stages: Vec<serde_json::Value>, seconds: Option<f64>| -> Result<RunReport, RunError> {
        let report = RunReport {
            format: RUN_FORMAT.into(),
            // Absolute, with their hashes: the app opens a run folder as a session and checks them.
            source: std::path::absolute(&plan.source).unwrap_or_else(|_| plan.source.clone()),
            target: std::path::absolute(&plan.target).unwrap_or_else(|_| plan.target.clone()),
            source_sha256: Some(super::sha256_hex(&src_bytes)),
            target_sha256: Some(super::sha256_hex(&tgt_bytes)),
            weld,
            full_settings: plan.full_settings,
            settings: settings.clone(),
            stages,
            finished: seconds.is_some(),
            seconds,
            result: Some(out.join("register").join("registered.obj")),
        };
        let fail = |e: std::io::Error| RunError::File { path: out.join(super::RUN_REPORT), message: e.to_string() };
        std::fs::create_dir_all(out).map_err(fail)?;
        report.write(out).map_err(fail)?;
        Ok(report)
    };
    write_report(Vec::new(), None)?;
    let mut outcomes = Vec::new();

    let views_dir = out.join(VIEWS.folder);
    let views_key = views_key(&src_bytes, &tgt_bytes, &alignment, weld, &settings.views);
    outcomes.push(stage(
        VIEWS.id,
        &views_dir,
        &views_key,
        plan.force,
        events,
        |d| {
            let (v, _) = read_views(d).map_err(text)?;
            Ok(serde_json::json!({ "views": v.cameras.len(), "size": v.settings.size }))
        },
        |d| {
            let ctx = crate::render::GpuContext::headless().map_err(text)?;
            let total = 2 * settings.views.views as u64;
            let result = render_and_write_views(
                &ctx,
                &plan.source,
                &plan.target,
                d,
                &settings.views,
                alignment,
                weld,
                &mut |done, _| {
                    events(RunEvent::Progress {
                        stage: VIEWS.id,
                        unit: "images",
                        done: done as u64,
                        total,
                        message: None,
                    })
                },
                cancel,
            )
            .map_err(text)?;
            Ok(serde_json::json!({ "views": result.cameras.len(), "size": settings.views.size }))
        },
    )?);

    let morph_dir = out.join(MORPH.folder);
    let morph_key = morph_key(&views_key, settings.frames, &plan.morpher.settings_json(), &plan.multiview);
    outcomes.push(stage(
        MORPH.id,
        &morph_dir,
        &morph_key,
        plan.force,
        events,
        |d| {
            let m = read_morph(d).map_err(text)?;
            Ok(serde_json::json!({ "views": m.views.len(), "frames": m.frame_count(), "morpher": m.morpher }))
        },
        |d| {
            let (v, _) = read_views(&views_dir).map_err(text)?;
            let m = run_morph(
                &v,
                plan.morpher.clone(),
                settings.frames,
                &plan.multiview,
                &|unit, done, total| {
                    events(RunEvent::Progress {
                        stage: MORPH.id,
                        unit,
                        done: done as u64,
                        total: total as u64,
                        message: None,
                    })
                },
                cancel,
            )?;
            write_morph(&m, d, Some(&views_dir.join("cameras.json"))).map_err(text)?;
            Ok(serde_json::json!({ "views": m.views.len(), "frames": m.frame_count(), "morpher": m.morpher }))
        },
    )?);

    let splats_dir = out.join(SPLATS.folder);
    let splats_key = splats_key(&morph_key, &settings.splats, &plan.extract);
    let frames = settings.frames;
    outcomes.push(stage(
        SPLATS.id,
        &splats_dir,
        &splats_key,
        plan.force,
        events,
        |d| {
            let model = load_model(&d.join("model.safetensors")).map_err(text)?;
            let guidance = std::fs::read_dir(d.join("guidance")).map_err(text)?.count();
            if guidance != frames.saturating_sub(2) {
                return Err(format!("{guidance} guidance clouds, expected {}", frames.saturating_sub(2)));
            }
            let tracks = std::fs::read_dir(d.join("tracks")).map(|r| r.count()).unwrap_or(0);
            if tracks != frames {
                return Err(format!("{tracks} track meshes, expected {frames} (a folder from before tracks)"));
            }
            let report = SplatReport::read(d).map_err(text)?;
            Ok(serde_json::json!({ "gaussians": model.len(), "psnr_mean": report.psnr_mean, "guidance_clouds": guidance }))
        },
        |d| {
            let morph = read_morph(&morph_dir).map_err(text)?;
            let (source, faces) = source_in_views_frame(&plan.source, Some(&morph_dir), weld)?;
            let total = (settings.splats.warmup + settings.splats.iterations) as u64;
            let device = plan.device.resolve(crate::render::GpuContext::headless).map_err(text)?;
            let r = run_splats_on(
                &morph,
                &source,
                &faces,
                &settings.splats,
                &plan.extract,
                &device,
                Some(d),
                &mut |p, _| {
                    let (done, message) = match p.phase {
                        SplatPhase::Extract => (total, Some(format!("clouds {}/{}", p.iteration, p.total))),
                        _ => (p.iteration as u64, (p.iteration % 25 == 0).then(|| format!("PSNR {:.1} dB", p.psnr))),
                    };
                    events(RunEvent::Progress { stage: SPLATS.id, unit: "iterations", done, total, message })
                },
                cancel,
            )
            .map_err(text)?;
            Ok(serde_json::json!({ "gaussians": r.model.len(), "psnr_mean": r.report.psnr_mean, "guidance_clouds": r.clouds.len().saturating_sub(2), "seconds": r.report.seconds }))
        },
    )?);

    let register_dir = out.join(FLOW.folder);
    let landmark_bytes = match &plan.landmarks {
        Some([a, b]) => [read(a)?, b"\n--\n".to_vec(), read(b)?].concat(),
        None => Vec::new(),
    };
    let register_key = register_key(
        &splats_key,
        &settings.flow,
        &plan.refine,
        &landmark_bytes,
        plan.warp_landmarks,
        plan.warp_min_iou,
        Some((plan.lift_landmarks, &plan.lift)),
    );
    outcomes.push(stage(
        FLOW.id,
        &register_dir,
        &register_key,
        plan.force,
        events,
        |d| {
            let report = RegisterReport::read(&d.join("report.json")).map_err(text)?;
            crate::geometry::io::load_mesh(&d.join("registered.ply"), &Default::default()).map_err(text)?;
            crate::pipeline::flow::weights::FlowWeights::load(&d.join("flow.safetensors")).map_err(text)?;
            let figures = report.run.ok_or("the registration report has no figures")?;
            Ok(serde_json::json!({ "final": figures.last, "refinement": figures.refinement, "guidance_clouds": figures.guidance_clouds }))
        },
        |d| {
            let src = crate::pipeline::inputs::load_shape(&plan.source, weld)?;
            let tgt = crate::pipeline::inputs::load_shape(&plan.target, weld)?;
            let landmarks = match &plan.landmarks {
                Some([a, b]) => landmark_pairs(&src, &tgt, a, b).map_err(text)?,
                None => Vec::new(),
            };
            let options = RegisterOptions {
                flow: settings.flow,
                guidance: Some(splats_dir.join("guidance")),
                tracks: Some(splats_dir.join("tracks")),
                alignment,
                refine: Some(plan.refine),
                landmarks,
                warp_landmarks: plan.warp_landmarks,
                warp_min_iou: plan.warp_min_iou,
                views: Some(views_dir.clone()),
                lift_landmarks: plan.lift_landmarks,
                lift: plan.lift,
                ..Default::default()
            };
            let total = settings.flow.steps as u64;
            let r = register(
                &src,
                &tgt,
                &options,
                d,
                &mut |p, _| {
                    events(RunEvent::Progress { stage: FLOW.id, unit: "steps", done: p.step as u64, total, message: None })
                },
                cancel,
            )
            .map_err(text)?;
            let last = r.outcome.history.last().copied().unwrap_or_default();
            Ok(serde_json::json!({
                "final": { "total": last.total, "chamfer_target": last.chamfer_target, "chamfer_intermediate": last.chamfer_intermediate },
                "refinement": r.refinement.as_ref().map(|x| serde_json::json!({ "chamfer_before": x.chamfer_before, "chamfer_after": x.chamfer_after })),
            }))
        },
    )?);

    let stages = outcomes.iter().map(|o| serde_json::to_value(o).unwrap_or_default()).collect();
    write_report(stages, Some(started.elapsed().as_secs_f64()))
}

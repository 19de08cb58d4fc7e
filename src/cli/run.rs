//! `srif run SRC TGT --out DIR`: every stage in order (views -> morph -> splats and their
//! guidance clouds -> flow and refinement) into subfolders of DIR. A stage whose inputs and
//! settings match what its folder already holds is skipped, so a run cut short (Ctrl-C, a
//! crash) resumes where it stopped: each folder's `stage.json` (the key of what made it) is
//! written after everything else in it, and a folder whose files no longer read back is redone.

use super::InputArgs;
use super::morph::{ClassicalArgs, DiffusionArgs, MorpherArg, MorpherChoice, MultiviewArgs};
use super::splats::normalized_source;
use anyhow::{Context, Result};
use srif_studio::app::load_shape;
use srif_studio::geometry::transform::Alignment;
use srif_studio::pipeline::flow::FlowSettings;
use srif_studio::pipeline::morph::consistency::MultiviewSettings;
use srif_studio::pipeline::morph::{morph_views, read_morph, write_morph};
use srif_studio::pipeline::refine::RefineSettings;
use srif_studio::pipeline::register::{RegisterOptions, register};
use srif_studio::pipeline::run_folder::{
    RUN_FORMAT, RUN_REPORT, RunReport, RunSettings, STAGE_FILE, morph_key, read_stage_record, register_key, splats_key,
    views_key, write_stage_record,
};
use srif_studio::pipeline::splats::extract::ExtractSettings;
use srif_studio::pipeline::splats::io::load_model;
use srif_studio::pipeline::splats::run_splats;
use srif_studio::pipeline::splats::train::{SplatPhase, SplatSettings};
use srif_studio::pipeline::views::{ViewsSettings, read_views};
use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;
use std::time::Instant;

#[derive(clap::Args)]
pub struct RunArgs {
    #[arg(required_unless_present = "resume")]
    pub source: Option<PathBuf>,
    #[arg(required_unless_present = "resume")]
    pub target: Option<PathBuf>,
    #[arg(long, required_unless_present = "resume")]
    pub out: Option<PathBuf>,
    /// Continue the run or app session in DIR with its own inputs and settings (the stage
    /// flags are then ignored; the landmark flags still apply): the stages it holds that are
    /// current are kept, the rest run into it (the flow into DIR/register).
    #[arg(long, value_name = "DIR", conflicts_with_all = ["source", "target", "out"])]
    pub resume: Option<PathBuf>,
    /// The method's full settings (512² views, 4000 flow steps of width 512, a longer splat
    /// fit at 256²): hours on a laptop CPU instead of about ten minutes.
    #[arg(long)]
    pub full: bool,
    /// Views to render (4, 8, 16 or 32).
    #[arg(long)]
    pub views: Option<usize>,
    /// Side of the rendered views and morph frames.
    #[arg(long)]
    pub size: Option<u32>,
    /// Morph frames per view, both ends included.
    #[arg(long, default_value_t = 10)]
    pub frames: usize,
    #[arg(long, value_enum, default_value_t = MorpherArg::Classical)]
    pub morpher: MorpherArg,
    #[command(flatten)]
    pub diffusion: DiffusionArgs,
    #[command(flatten)]
    pub classical: ClassicalArgs,
    #[command(flatten)]
    pub multiview: MultiviewArgs,
    #[arg(long)]
    pub splat_iterations: Option<usize>,
    #[arg(long)]
    pub splat_warmup: Option<usize>,
    #[arg(long)]
    pub nodes: Option<usize>,
    #[arg(long)]
    pub gaussians: Option<usize>,
    /// Side of the images the splats are fitted at.
    #[arg(long)]
    pub splat_size: Option<u32>,
    #[command(flatten)]
    pub splat_behaviour: super::splats::SplatBehaviourArgs,
    #[arg(long)]
    pub flow_steps: Option<usize>,
    #[arg(long)]
    pub flow_hidden: Option<usize>,
    /// Weight of the flow's pull of each source vertex to its track through the splat model's
    /// warp at the interior frames (default 0: the clouds alone).
    #[arg(long)]
    pub track_weight: Option<f32>,
    /// Corresponding points the user picked, two landmark files (see `srif register`): soft
    /// constraints in the flow and the refinement.
    #[arg(long, num_args = 2, value_names = ["SOURCE_VTS", "TARGET_VTS"])]
    pub landmarks: Option<Vec<PathBuf>>,
    /// Source vertices whose splat warp at the last frame (snapped to the target) become soft
    /// landmarks of the flow's end and the refinement (0: off).
    #[arg(long, default_value_t = srif_studio::pipeline::register::DEFAULT_WARP_LANDMARKS)]
    pub warp_landmarks: usize,
    /// The splat fit's worst-view mask IoU at the last frame below which its warp landmarks
    /// are not used.
    #[arg(long, default_value_t = srif_studio::pipeline::register::DEFAULT_WARP_MIN_IOU)]
    pub warp_min_iou: f32,
    /// Redo every stage even when its folder is up to date.
    #[arg(long)]
    pub force: bool,
    #[command(flatten)]
    pub inputs: InputArgs,
}

impl RunArgs {
    fn plan(&self) -> RunSettings {
        let (size, splat_size, iterations, steps, hidden) =
            if self.full { (512, 256, 20_000, 4000, 512) } else { (256, 128, 6000, 800, 128) };
        let views =
            ViewsSettings { views: self.views.unwrap_or(16), size: self.size.unwrap_or(size), ..Default::default() };
        let splats = self.splat_behaviour.apply(SplatSettings {
            iterations: self.splat_iterations.unwrap_or(iterations),
            warmup: self.splat_warmup.unwrap_or(SplatSettings::default().warmup),
            nodes: self.nodes.unwrap_or(SplatSettings::default().nodes),
            gaussians: self.gaussians.unwrap_or(10_000),
            size: self.splat_size.unwrap_or(splat_size),
            ..Default::default()
        });
        let steps = self.flow_steps.unwrap_or(steps);
        let flow = FlowSettings {
            steps,
            hidden: self.flow_hidden.unwrap_or(hidden),
            decay_every: (steps / 2).max(1),
            preview_every: 0,
            track_weight: self.track_weight.unwrap_or(FlowSettings::default().track_weight),
            ..Default::default()
        };
        RunSettings { views, frames: self.frames, splats, flow }
    }
}

/// The key recorded in a stage folder, if the folder is complete.
fn recorded_key(dir: &Path) -> Option<String> {
    read_stage_record(dir).map(|r| r.key)
}

/// A stage folder's `stage.json` (key and seconds), if it reads.
pub fn stage_record(dir: &Path) -> Option<serde_json::Value> {
    serde_json::to_value(read_stage_record(dir)?).ok()
}

fn record(dir: &Path, key: &str, seconds: f64) -> Result<()> {
    write_stage_record(dir, key, seconds).with_context(|| format!("writing {}", dir.join(STAGE_FILE).display()))
}

/// What happened to one stage.
#[derive(serde::Serialize)]
struct StageReport {
    stage: &'static str,
    folder: PathBuf,
    /// "ran", or "skipped" (up to date).
    status: &'static str,
    /// Why a stage that had a folder ran again.
    reason: Option<String>,
    seconds: f64,
    figures: serde_json::Value,
}

/// Run `work` into `dir` unless `dir` holds a complete result for `key` that `check` reads back.
fn stage(
    name: &'static str,
    dir: &Path,
    key: &str,
    force: bool,
    check: impl Fn(&Path) -> Result<serde_json::Value>,
    work: impl FnOnce(&Path) -> Result<serde_json::Value>,
) -> Result<StageReport> {
    let mut reason = None;
    if !force && let Some(found) = recorded_key(dir) {
        if found == key {
            match check(dir) {
                Ok(figures) => {
                    println!("{name}: up to date in {}, skipped", dir.display());
                    return Ok(StageReport {
                        stage: name,
                        folder: dir.to_path_buf(),
                        status: "skipped",
                        reason: None,
                        seconds: 0.0,
                        figures,
                    });
                }
                Err(e) => reason = Some(format!("its files do not read back: {e:#}")),
            }
        } else {
            reason = Some("inputs or settings changed".into());
        }
    }
    if let Some(r) = &reason {
        println!("{name}: redoing ({r})");
    }
    // A stale stage.json must not vouch for a half-rewritten folder.
    let _ = std::fs::remove_file(dir.join("stage.json"));
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let started = Instant::now();
    let figures = work(dir).with_context(|| format!("stage {name}"))?;
    let seconds = started.elapsed().as_secs_f64();
    record(dir, key, seconds)?;
    println!("{name}: done in {seconds:.1} s");
    Ok(StageReport { stage: name, folder: dir.to_path_buf(), status: "ran", reason, seconds, figures })
}

fn bar(len: u64, what: &str) -> indicatif::ProgressBar {
    let b = indicatif::ProgressBar::new(len);
    b.set_style(
        indicatif::ProgressStyle::with_template(&format!(
            "{what:>8} {{bar:40}} {{pos}}/{{len}} {{elapsed_precise}} {{msg}}"
        ))
        .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    b
}

/// What a run runs: from the flags, or from the folder `--resume` continues.
struct Resolved {
    source: PathBuf,
    target: PathBuf,
    out: PathBuf,
    plan: RunSettings,
    choice: MorpherChoice,
    multiview: MultiviewSettings,
    alignment: Alignment,
    weld: bool,
}

fn resolve(args: &RunArgs) -> Result<Resolved> {
    let Some(dir) = &args.resume else {
        // The morpher's settings are checked before anything runs.
        if args.morpher == MorpherArg::Import {
            anyhow::bail!(
                "srif run morphs with --morpher classical or diffusion; import a morph with `srif morph --morpher import` and run the later stages from it"
            );
        }
        let missing = |what: &str| anyhow::anyhow!("srif run needs {what} (or --resume DIR)");
        return Ok(Resolved {
            source: args.source.clone().ok_or_else(|| missing("SOURCE"))?,
            target: args.target.clone().ok_or_else(|| missing("TARGET"))?,
            out: args.out.clone().ok_or_else(|| missing("--out DIR"))?,
            plan: args.plan(),
            choice: MorpherChoice::new(args.morpher, &args.diffusion, &args.classical)?,
            multiview: args.multiview.settings(args.morpher),
            alignment: args.inputs.alignment()?,
            weld: !args.inputs.no_weld,
        });
    };
    // A run folder or an app session: the same reader the app opens them with.
    let session = srif_studio::app::session::read_session(dir).map_err(anyhow::Error::msg)?;
    for p in &session.problems {
        eprintln!("{}: {p}", dir.display());
    }
    let state = session.state;
    let input = |p: Option<PathBuf>, role: &str| {
        p.ok_or_else(|| anyhow::anyhow!("{}: the folder names no {role} mesh", dir.display()))
    };
    use srif_studio::app::stages::morph::MorpherChoice as AppMorpher;
    let choice = match state.morph.morpher {
        AppMorpher::Classical => MorpherChoice::Classical(state.morph.classical),
        AppMorpher::Diffusion(d) => MorpherChoice::Diffusion(d),
        AppMorpher::Import(p) => anyhow::bail!(
            "{}: its morph was imported from {}; srif run morphs itself (import with `srif morph --morpher import`)",
            dir.display(),
            p.display()
        ),
    };
    Ok(Resolved {
        source: input(state.source_path, "source")?,
        target: input(state.target_path, "target")?,
        out: dir.clone(),
        plan: RunSettings { views: state.views, frames: state.morph.frames, splats: state.splats, flow: state.flow },
        choice,
        multiview: state.morph.multiview,
        alignment: state.alignment,
        weld: state.weld,
    })
}

pub fn run(args: RunArgs) -> Result<()> {
    let Resolved { source, target, out, plan, choice, multiview, alignment, weld } = resolve(&args)?;
    let read = |p: &Path| std::fs::read(p).with_context(|| format!("reading {}", p.display()));
    let (src_bytes, tgt_bytes) = (read(&source)?, read(&target)?);
    let cancel = AtomicBool::new(false);
    let started = Instant::now();
    let mut reports = Vec::new();

    // The report is written first without stages, so that a run stopped part-way is still a
    // run folder the app can open (with the stages that finished), and again at the end.
    let write_report = |stages: Vec<serde_json::Value>, seconds: Option<f64>| -> Result<PathBuf> {
        let report = RunReport {
            format: RUN_FORMAT.into(),
            // Absolute, with their hashes: the app opens a run folder as a session and checks them.
            source: std::path::absolute(&source).unwrap_or_else(|_| source.clone()),
            target: std::path::absolute(&target).unwrap_or_else(|_| target.clone()),
            source_sha256: Some(srif_studio::app::session::sha256_hex(&src_bytes)),
            target_sha256: Some(srif_studio::app::session::sha256_hex(&tgt_bytes)),
            weld,
            full_settings: args.full,
            settings: plan.clone(),
            stages,
            finished: seconds.is_some(),
            seconds,
            result: Some(out.join("register").join("registered.obj")),
        };
        std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
        report.write(&out).with_context(|| format!("writing {}", out.join(RUN_REPORT).display()))
    };
    write_report(Vec::new(), None)?;

    let views_dir = out.join("views");
    let views_key = views_key(&src_bytes, &tgt_bytes, &alignment, weld, &plan.views);
    reports.push(stage(
        "views",
        &views_dir,
        &views_key,
        args.force,
        |d| {
            let (v, _) = read_views(d)?;
            Ok(serde_json::json!({ "views": v.cameras.len(), "size": v.settings.size }))
        },
        |d| {
            let ctx = srif_studio::render::GpuContext::headless()?;
            let b = bar(2 * plan.views.views as u64, "views");
            let result = super::render::render_and_write(
                &ctx,
                &source,
                &target,
                d,
                &plan.views,
                alignment,
                weld,
                &mut |done, _| b.set_position(done as u64),
            )?;
            b.finish_and_clear();
            Ok(serde_json::json!({ "views": result.cameras.len(), "size": plan.views.size }))
        },
    )?);

    let morph_dir = out.join("morph");
    let morph_key = morph_key(&views_key, plan.frames, &choice.settings_json(), &multiview);
    let mut choice = Some(choice);
    reports.push(stage(
        "morph",
        &morph_dir,
        &morph_key,
        args.force,
        |d| {
            let m = read_morph(d)?;
            Ok(serde_json::json!({ "views": m.views.len(), "frames": m.frame_count(), "morpher": m.morpher }))
        },
        |d| {
            let (v, _) = read_views(&views_dir)?;
            let morpher = choice.take().context("the morph stage ran twice")?.build()?;
            let b = bar(0, morpher.progress_unit());
            let mut m = morph_views(
                &v,
                morpher.as_ref(),
                plan.frames,
                &|done, total| {
                    b.set_length(total as u64);
                    b.set_position(done as u64)
                },
                &cancel,
            )?;
            b.finish_and_clear();
            srif_studio::pipeline::morph::consistency::reconcile_morph(&mut m, &multiview, &cancel)?;
            write_morph(&m, d, Some(&views_dir.join("cameras.json")))?;
            Ok(serde_json::json!({ "views": m.views.len(), "frames": m.frame_count(), "morpher": m.morpher }))
        },
    )?);

    let splats_dir = out.join("splats");
    let extract = ExtractSettings::default();
    let splats_key = splats_key(&morph_key, &plan.splats, &extract);
    let frames = plan.frames;
    reports.push(stage(
        "splats",
        &splats_dir,
        &splats_key,
        args.force,
        |d| {
            let model = load_model(&d.join("model.safetensors"))?;
            let guidance = std::fs::read_dir(d.join("guidance"))?.count();
            anyhow::ensure!(guidance == frames.saturating_sub(2), "{guidance} guidance clouds, expected {}", frames.saturating_sub(2));
            let tracks = std::fs::read_dir(d.join("tracks")).map(|r| r.count()).unwrap_or(0);
            anyhow::ensure!(tracks == frames, "{tracks} track meshes, expected {frames} (a folder from before tracks)");
            let report: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(d.join("report.json"))?)?;
            Ok(serde_json::json!({ "gaussians": model.len(), "psnr_mean": report["psnr_mean"], "guidance_clouds": guidance }))
        },
        |d| {
            let morph = read_morph(&morph_dir)?;
            let (source, faces) = normalized_source(&source, Some(&morph_dir), weld)?;
            let b = bar((plan.splats.warmup + plan.splats.iterations) as u64, "splats");
            let r = run_splats(
                &morph,
                &source,
                &faces,
                &plan.splats,
                &extract,
                Some(d),
                &mut |p, _| match p.phase {
                    SplatPhase::Extract => b.set_message(format!("clouds {}/{}", p.iteration, p.total)),
                    _ => {
                        b.set_position(p.iteration as u64);
                        if p.iteration % 25 == 0 {
                            b.set_message(format!("PSNR {:.1} dB", p.psnr));
                        }
                    }
                },
                &cancel,
            )?;
            b.finish_and_clear();
            Ok(serde_json::json!({ "gaussians": r.model.len(), "psnr_mean": r.report["psnr_mean"], "guidance_clouds": r.clouds.len().saturating_sub(2), "seconds": r.report["seconds"] }))
        },
    )?);

    let register_dir = out.join("register");
    let refine = RefineSettings::default();
    let landmark_bytes = match args.landmarks.as_deref() {
        Some([a, b]) => [read(a)?, b"\n--\n".to_vec(), read(b)?].concat(),
        _ => Vec::new(),
    };
    let register_key =
        register_key(&splats_key, &plan.flow, &refine, &landmark_bytes, args.warp_landmarks, args.warp_min_iou);
    reports.push(stage(
        "flow",
        &register_dir,
        &register_key,
        args.force,
        |d| {
            let report = srif_studio::pipeline::register::RegisterReport::read(&d.join("report.json"))?;
            srif_studio::geometry::io::load_mesh(&d.join("registered.ply"), &Default::default())?;
            srif_studio::pipeline::flow::weights::FlowWeights::load(&d.join("flow.safetensors"))?;
            let figures = report.run.context("the registration report has no figures")?;
            Ok(serde_json::json!({ "final": figures.last, "refinement": figures.refinement, "guidance_clouds": figures.guidance_clouds }))
        },
        |d| {
            let src = load_shape(&source, weld).map_err(anyhow::Error::msg)?;
            let tgt = load_shape(&target, weld).map_err(anyhow::Error::msg)?;
            let landmarks = match args.landmarks.as_deref() {
                Some([a, b]) => srif_studio::pipeline::register::landmark_pairs(&src, &tgt, a, b)?,
                _ => Vec::new(),
            };
            let options = RegisterOptions { flow: plan.flow, guidance: Some(splats_dir.join("guidance")), tracks: Some(splats_dir.join("tracks")), alignment, refine: Some(refine), landmarks, warp_landmarks: args.warp_landmarks, warp_min_iou: args.warp_min_iou, ..Default::default() };
            let b = bar(plan.flow.steps as u64, "flow");
            let r = register(&src, &tgt, &options, d, &mut |p, _| b.set_position(p.step as u64), &cancel)?;
            b.finish_and_clear();
            let last = r.outcome.history.last().copied().unwrap_or_default();
            Ok(serde_json::json!({
                "final": { "total": last.total, "chamfer_target": last.chamfer_target, "chamfer_intermediate": last.chamfer_intermediate },
                "refinement": r.refinement.as_ref().map(|x| serde_json::json!({ "chamfer_before": x.chamfer_before, "chamfer_after": x.chamfer_after })),
            }))
        },
    )?);

    let total = started.elapsed().as_secs_f64();
    let stages = reports.iter().map(serde_json::to_value).collect::<Result<Vec<_>, _>>()?;
    let path = write_report(stages, Some(total))?;
    println!(
        "all stages done in {total:.1} s; result {}; report {}",
        register_dir.join("registered.obj").display(),
        path.display()
    );
    Ok(())
}

#[derive(clap::Args)]
pub struct StatusArgs {
    /// A `srif run` folder or an app session folder.
    pub dir: PathBuf,
}

/// The stage folders of a run, in pipeline order, with the names `srif run` reports them by.
pub const RUN_STAGES: [(&str, &str); 4] =
    [("views", "views"), ("morph", "morph"), ("splats", "splats"), ("flow", "register")];

/// `srif status DIR`: each stage's status, key and figures, for a run folder or a session.
pub fn status(args: StatusArgs) -> Result<()> {
    let dir = &args.dir;
    anyhow::ensure!(dir.is_dir(), "{}: not a folder", dir.display());
    if dir.join(srif_studio::app::session::SESSION_FILE).is_file() {
        // The app's reader (lenient: what does not parse is named and skipped).
        let session = srif_studio::app::session::read_session(dir).map_err(anyhow::Error::msg)?;
        println!("{}: app session ({})", dir.display(), session.value["format"].as_str().unwrap_or("?"));
        for (role, path) in [("source", &session.state.source_path), ("target", &session.state.target_path)] {
            println!("  {role}: {}", path.as_ref().map_or("-".to_string(), |p| p.display().to_string()));
        }
        for p in &session.problems {
            println!("  ! {p}");
        }
        for stage in ["views", "morph", "splats", "flow"] {
            let saved = !session.value[stage].is_null();
            // The keys `srif run --resume` continues from (the app writes them for current stages).
            let key = read_stage_record(&dir.join(stage)).map(|r| format!("  key {}", &r.key[..r.key.len().min(12)]));
            println!("  {stage:<7} {}{}", if saved { "saved" } else { "not saved" }, key.unwrap_or_default());
        }
        if !session.state.landmarks.is_empty() {
            println!("  landmarks: {} pairs", session.state.landmarks.len());
        }
        return Ok(());
    }
    let report = RunReport::read(dir).ok();
    let figures = |name: &str| -> Option<serde_json::Value> { report.as_ref()?.figures(name).cloned() };
    println!("{}: srif run folder", dir.display());
    for (name, folder) in RUN_STAGES {
        let stage_dir = dir.join(folder);
        let line = match (stage_record(&stage_dir), stage_dir.is_dir()) {
            (Some(r), _) => format!(
                "done     key {}  {:.1} s{}",
                r["key"].as_str().map_or("?", |k| &k[..k.len().min(12)]),
                r["seconds"].as_f64().unwrap_or(0.0),
                figures(name).map_or(String::new(), |f| format!("  {f}"))
            ),
            (None, true) => "incomplete (no stage.json: `srif run` redoes it)".to_string(),
            (None, false) => "not run".to_string(),
        };
        println!("  {name:<7} {line}");
    }
    Ok(())
}

//! `srif run SRC TGT --out DIR`: every stage in order (views -> morph -> splats and their
//! guidance clouds -> flow and refinement) into subfolders of DIR. A stage whose inputs and
//! settings match what its folder already holds is skipped, so a run cut short (Ctrl-C, a
//! crash) resumes where it stopped: each folder's `stage.json` (the key of what made it) is
//! written after everything else in it, and a folder whose files no longer read back is redone.

use super::InputArgs;
use super::morph::{MorphFlags, MorpherArg, morpher_spec};
use anyhow::Result;
use srif_studio::app::document_session::PlannedRun;
use srif_studio::pipeline::flow::FlowSettings;
use srif_studio::pipeline::refine::RefineSettings;
use srif_studio::pipeline::run_folder::runner::{RunEvent, RunPlan, run_pipeline};
use srif_studio::pipeline::run_folder::{RUN_REPORT, RunSettings};
use srif_studio::pipeline::splats::extract::ExtractSettings;
use srif_studio::pipeline::splats::train::{DeviceChoice, SplatSettings};
use srif_studio::pipeline::stages::register::FlowAndRefine;
use srif_studio::pipeline::stages::splats::FitSplats;
use srif_studio::pipeline::views::ViewsSettings;
use std::path::PathBuf;
use std::sync::atomic::AtomicBool;

#[derive(clap::Args)]
pub struct RunArgs {
    #[arg(required_unless_present = "resume")]
    pub source: Option<PathBuf>,
    #[arg(required_unless_present = "resume")]
    pub target: Option<PathBuf>,
    #[arg(long, required_unless_present = "resume")]
    pub out: Option<PathBuf>,
    /// Continue the run or app session in DIR with its own inputs and settings: the stage
    /// flags given (--flow-seed, --splat-seed, --flow-steps, --views, the landmark, warp, lift,
    /// consensus, polish and device flags, ...) replace the run's own, which keeps the rest;
    /// the morph's flags are refused (the run's morph is kept). The stages it holds that are
    /// still current are kept, the rest run into it (the flow into DIR/register).
    #[arg(long, value_name = "DIR", conflicts_with_all = ["source", "target", "out", "full"])]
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
    /// Morph frames per view, both ends included (default 10).
    #[arg(long)]
    pub frames: Option<usize>,
    #[arg(long, value_enum, default_value_t = MorpherArg::Classical)]
    pub morpher: MorpherArg,
    #[command(flatten)]
    pub morph: MorphFlags,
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
    /// The splat fit's seed (`--seed` is the diffusion morpher's; one run is not a figure).
    #[arg(long)]
    pub splat_seed: Option<u64>,
    /// The flow's seed (its network's initialisation and the points it samples).
    #[arg(long)]
    pub flow_seed: Option<u64>,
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
    /// constraints in the refinement (and the flow's end with --user-landmarks-in-flow).
    #[arg(long, num_args = 2, value_names = ["SOURCE_VTS", "TARGET_VTS"])]
    pub landmarks: Option<Vec<PathBuf>>,
    /// The --landmarks hold the flow's end too, not only the refinement (how they were used
    /// before session 24; see BENCHMARKS.md, "Landmarks from the user").
    #[arg(long)]
    pub user_landmarks_in_flow: bool,
    /// Source vertices whose splat warp at the last frame (snapped to the target) become soft
    /// landmarks of the flow's end and the refinement (0: off; default 200).
    #[arg(long)]
    pub warp_landmarks: Option<usize>,
    /// The splat fit's worst-view mask IoU at the last frame below which its warp landmarks
    /// are not used (default 0.85).
    #[arg(long)]
    pub warp_min_iou: Option<f32>,
    /// Source vertices whose match lifted from the views' 2-D flows (the views of each vertex
    /// agreeing on one target point) becomes a soft landmark of the flow's end and the
    /// refinement (0: off, the default: on the semantic benchmark they helped two pairs of
    /// eight and cost the mean; see BENCHMARKS.md).
    #[arg(long)]
    pub lift_landmarks: Option<usize>,
    #[command(flatten)]
    pub lift: super::register::LiftArgs,
    /// Take the splat warp's landmarks only where the views' lifted matches agree with them
    /// within this distance (unit-sphere units; 0: off; default 0.05, or the resumed run's own).
    #[arg(long, value_name = "D")]
    pub landmark_consensus: Option<f32>,
    /// Match the shapes' extremities (tips of legs, tails, heads) through the refinement's map
    /// and refine again with the new matches as landmarks (default true, or the resumed run's
    /// own; a run made before this setting did without).
    #[arg(long, value_name = "BOOL", action = clap::ArgAction::Set)]
    pub extremities: Option<bool>,
    /// Redo every stage even when its folder is up to date.
    #[arg(long)]
    pub force: bool,
    /// Before each frame's guidance cloud is taken, fit that frame's Gaussians this many more
    /// steps to its views alone (see `srif splats --polish`; default 0: off, or the resumed
    /// run's own).
    #[arg(long, value_name = "N")]
    pub polish: Option<usize>,
    /// Where the splat fit rasterises and the flow trains: cpu (the reference), gpu (wgpu
    /// compute shaders on any adapter) or auto (the GPU when the adapter is not a software one).
    /// Default: cpu, or the resumed run's own.
    #[arg(long, value_enum)]
    pub device: Option<DeviceChoice>,
    #[command(flatten)]
    pub inputs: InputArgs,
}

impl RunArgs {
    /// The library's run settings (`RunSettings::default()`, or `paper()` with `--full`) with
    /// the flags given laid over them: every default lives there, none here.
    pub fn plan(&self) -> RunSettings {
        let mut base = if self.full { RunSettings::paper() } else { RunSettings::default() };
        // The splat fit made for the morph's kind of in-betweens (the plain one for the default
        // morph, which is what the base has), at the run's own scale with --full.
        let fit = FitSplats::fit_for(self.morph.multiview.settings(self.morpher).mode);
        let iterations = if self.full { base.splats.iterations } else { fit.iterations };
        base.splats = SplatSettings { iterations, size: base.splats.size, ..fit };
        self.plan_over(base)
    }

    /// `base` (the defaults, or a resumed run's own settings) with the stage flags given laid
    /// over it; what no flag gives stays as `base` has it.
    pub fn plan_over(&self, base: RunSettings) -> RunSettings {
        let views = ViewsSettings {
            views: self.views.unwrap_or(base.views.views),
            size: self.size.unwrap_or(base.views.size),
            ..base.views
        };
        let splats = self.splat_behaviour.apply(SplatSettings {
            iterations: self.splat_iterations.unwrap_or(base.splats.iterations),
            warmup: self.splat_warmup.unwrap_or(base.splats.warmup),
            nodes: self.nodes.unwrap_or(base.splats.nodes),
            gaussians: self.gaussians.unwrap_or(base.splats.gaussians),
            size: self.splat_size.unwrap_or(base.splats.size),
            seed: self.splat_seed.unwrap_or(base.splats.seed),
            ..base.splats
        });
        let steps = self.flow_steps.unwrap_or(base.flow.steps);
        let flow = FlowSettings {
            steps,
            hidden: self.flow_hidden.unwrap_or(base.flow.hidden),
            decay_every: if self.flow_steps.is_some() {
                FlowSettings::half_way_decay(steps)
            } else {
                base.flow.decay_every
            },
            track_weight: self.track_weight.unwrap_or(base.flow.track_weight),
            seed: self.flow_seed.unwrap_or(base.flow.seed),
            ..base.flow
        };
        RunSettings { views, frames: self.frames.unwrap_or(base.frames), splats, flow }
    }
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

/// What a run runs: its inputs and settings from the flags or from the folder `--resume`
/// continues; the landmark flags and --force always from the command line.
pub(crate) fn resolve(args: &RunArgs) -> Result<RunPlan> {
    // What a resumed run folder recorded of its stages (those the flags do not set come from it).
    let mut recorded = None;
    // The splat stage the resumed run or app session was made with (its fit comes from the
    // planned settings, its extraction and device from here).
    let mut splats_base = FitSplats::default();
    let (planned, out, full_settings) = match &args.resume {
        None => {
            // The morpher's settings are checked before anything runs.
            if args.morpher == MorpherArg::Import {
                anyhow::bail!(
                    "srif run morphs with --morpher classical or diffusion; import a morph with `srif morph --morpher import` and run the later stages from it"
                );
            }
            let missing = |what: &str| anyhow::anyhow!("srif run needs {what} (or --resume DIR)");
            let planned = PlannedRun {
                source: args.source.clone().ok_or_else(|| missing("SOURCE"))?,
                target: args.target.clone().ok_or_else(|| missing("TARGET"))?,
                settings: args.plan(),
                morpher: morpher_spec(args.morpher, &args.morph.diffusion, &args.morph.classical)?,
                multiview: args.morph.multiview.settings(args.morpher),
                alignment: args.inputs.alignment()?,
                weld: !args.inputs.no_weld,
                problems: Vec::new(),
            };
            (planned, args.out.clone().ok_or_else(|| missing("--out DIR"))?, args.full)
        }
        Some(dir) => {
            // The morph is the run's own: its flags (the morpher and its settings) are refused
            // rather than silently ignored (before the folder is read).
            if args.morpher != MorpherArg::Classical || args.morph != MorphFlags::unset() {
                anyhow::bail!(
                    "srif run --resume keeps the run's own morph; --morpher and the morph's flags do not apply (start a new run with --out)"
                );
            }
            // A run folder or an app session: the same reader the app opens them with.
            let session = srif_studio::app::session::read_session(dir).map_err(anyhow::Error::msg)?;
            // An app session has no run report: its stages are all built-in ones.
            recorded = session.run_stages.clone();
            // A run folder's report gives the session its splat stage (`read_session`); an app
            // session saved it itself.
            splats_base = session.state.splat_stage();
            let mut planned = session.resume_plan().map_err(anyhow::Error::msg)?;
            planned.settings = args.plan_over(planned.settings);
            for p in &planned.problems {
                eprintln!("{}: {p}", dir.display());
            }
            (planned, dir.clone(), false)
        }
    };
    // The flow stage's options the flags give, over the resumed run's own (a run folder records
    // them) or the defaults.
    let flow_base: FlowAndRefine =
        recorded.as_ref().and_then(srif_studio::pipeline::stages::recorded_stage).unwrap_or_default();
    let landmarks = args.landmarks.as_deref().and_then(|l| Some([l.first()?.clone(), l.get(1)?.clone()]));
    // A resumed run's choice holds for its own landmarks; new ones are used as the flag says.
    let keeps_its_landmarks = landmarks.is_none() && flow_base.landmarks.is_some();
    let register = FlowAndRefine {
        user_landmarks_in_flow: args.user_landmarks_in_flow
            || (keeps_its_landmarks && flow_base.user_landmarks_in_flow),
        landmarks: landmarks.or(flow_base.landmarks),
        warp_landmarks: args.warp_landmarks.unwrap_or(flow_base.warp_landmarks),
        warp_min_iou: args.warp_min_iou.unwrap_or(flow_base.warp_min_iou),
        lift_landmarks: args.lift_landmarks.unwrap_or(flow_base.lift_landmarks),
        lift: args.lift.settings_over(flow_base.lift),
        landmark_consensus: args.landmark_consensus.unwrap_or(flow_base.landmark_consensus),
        refine: RefineSettings {
            extremities: super::extremities_over(args.extremities, flow_base.refine.extremities),
            ..flow_base.refine
        },
        device: args.device.unwrap_or(flow_base.device),
        ..Default::default()
    };
    // The splat stage's extraction and device likewise (its fit is in the planned settings): a
    // resumed folder made with a polish keeps it, and so its key.
    let splats = FitSplats {
        extract: ExtractSettings {
            polish_iterations: args.polish.unwrap_or(splats_base.extract.polish_iterations),
            ..splats_base.extract
        },
        device: args.device.unwrap_or(splats_base.device),
        ..splats_base
    };
    let mut plan = planned.into_plan(out, register, splats, recorded.as_ref()).map_err(anyhow::Error::msg)?;
    plan.full_settings = full_settings;
    plan.force = args.force;
    Ok(plan)
}

pub fn run(args: RunArgs) -> Result<()> {
    let plan = resolve(&args)?;
    // One progress bar per stage, made when its work first reports.
    let bars: std::sync::Mutex<Option<(&'static str, indicatif::ProgressBar)>> = std::sync::Mutex::new(None);
    let finish_bar = || {
        if let Some((_, b)) = bars.lock().ok().and_then(|mut g| g.take()) {
            b.finish_and_clear();
        }
    };
    let events = |e: RunEvent| match e {
        RunEvent::Skipped { stage, dir } => println!("{stage}: up to date in {}, skipped", dir.display()),
        RunEvent::Redoing { stage, reason } => println!("{stage}: redoing ({reason})"),
        RunEvent::Progress { stage, unit, done, total, message } => {
            let Ok(mut guard) = bars.lock() else { return };
            if guard.as_ref().is_none_or(|(s, _)| *s != stage) {
                if let Some((_, b)) = guard.take() {
                    b.finish_and_clear();
                }
                *guard = Some((stage, bar(total, unit)));
            }
            if let Some((_, b)) = guard.as_ref() {
                b.set_length(total);
                b.set_position(done);
                if let Some(m) = message {
                    b.set_message(m);
                }
            }
        }
        RunEvent::Done { stage, seconds } => {
            finish_bar();
            println!("{stage}: done in {seconds:.1} s");
        }
    };
    let report = run_pipeline(&plan, &events, &AtomicBool::new(false));
    finish_bar();
    let report = report?;
    println!(
        "all stages done in {:.1} s; result {}; report {}",
        report.seconds.unwrap_or(0.0),
        plan.out.join("register").join("registered.obj").display(),
        plan.out.join(RUN_REPORT).display()
    );
    Ok(())
}

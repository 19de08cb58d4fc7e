//! `srif register`: stage 4, the flow (and the refinement) from source to target.

use super::{FlowArgs, InputArgs, RefineArgs};
use anyhow::Result;
use srif_studio::app::load_shape;
use srif_studio::pipeline::morph::lift::LiftSettings;
use srif_studio::pipeline::register::{RegisterOptions, register};
use std::path::PathBuf;
use std::sync::atomic::AtomicBool;

#[derive(clap::Args)]
pub struct RegisterArgs {
    pub source: PathBuf,
    pub target: PathBuf,
    #[arg(long)]
    pub out: PathBuf,
    /// Folder of intermediate PLY clouds (sorted by the frame number in their names).
    #[arg(long)]
    pub guidance: Option<PathBuf>,
    /// Folder of tracks for the guidance clouds (the same file names; `srif splats` writes them
    /// to its `tracks/`): source vertex i's position at that frame, pulled on with --track-weight.
    #[arg(long, requires = "guidance")]
    pub tracks: Option<PathBuf>,
    /// With --tracks: this many source vertices whose warp at the last frame (snapped to the
    /// target) become soft landmarks of the flow's end and the refinement (0: off; default
    /// `srif run`'s, 200).
    #[arg(long, requires = "tracks")]
    pub warp_landmarks: Option<usize>,
    /// The splat fit's worst-view mask IoU at the last frame (its report beside --tracks) below
    /// which the warp landmarks are not used.
    #[arg(long, default_value_t = srif_studio::pipeline::register::DEFAULT_WARP_MIN_IOU)]
    pub warp_min_iou: f32,
    /// A views folder (`srif render`'s, or a run folder's `views/`): its 2-D flows between the
    /// source's and the target's render of each view are lifted to 3-D matches, and
    /// --lift-landmarks of them become soft landmarks (the matches' own map is written as
    /// `s2t_lift.txt`).
    #[arg(long, value_name = "DIR")]
    pub views: Option<PathBuf>,
    /// With --views: how many lifted matches become landmarks (0: only the map is written).
    #[arg(long, requires = "views", default_value_t = srif_studio::pipeline::register::DEFAULT_LIFT_LANDMARKS)]
    pub lift_landmarks: usize,
    #[command(flatten)]
    pub lift: LiftArgs,
    /// With --tracks and --views: take the warp's landmarks only where the views' lifted
    /// matches agree with them within this distance (unit-sphere units; 0: off; default
    /// `srif run`'s, 0.05, when both are given).
    #[arg(long, value_name = "D", requires_all = ["tracks", "views"])]
    pub landmark_consensus: Option<f32>,
    /// Corresponding points the user picked: two landmark files, line k of one matching line k
    /// of the other (0-based vertex indices of the files, as the app saves them), used as soft
    /// constraints in the refinement (and at the end of the flow with --user-landmarks-in-flow).
    #[arg(long, num_args = 2, value_names = ["SOURCE_VTS", "TARGET_VTS"])]
    pub landmarks: Option<Vec<PathBuf>>,
    /// The --landmarks hold the flow's end too, not only the refinement.
    #[arg(long)]
    pub user_landmarks_in_flow: bool,
    #[command(flatten)]
    pub flow: FlowArgs,
    #[command(flatten)]
    pub refine: RefineArgs,
    /// Scale and centre the target to the source's surface area and centroid first (after
    /// the alignment's rotation and flips).
    #[arg(long)]
    pub match_area: bool,
    /// Where the flow trains: cpu (the reference), gpu (wgpu compute shaders on any adapter;
    /// RK4 only) or auto (the GPU when the adapter is not a software one).
    #[arg(long, value_enum, default_value_t = srif_studio::pipeline::device::DeviceChoice::Cpu)]
    pub device: srif_studio::pipeline::device::DeviceChoice,
    #[command(flatten)]
    pub inputs: InputArgs,
}

/// How matches are lifted from the views' flows (shared by `srif register` and `srif run`);
/// each flag's default is the library's.
#[derive(clap::Args, Clone, Debug, Default)]
pub struct LiftArgs {
    /// Views that must see a vertex and agree on its match.
    #[arg(long, value_name = "N")]
    pub lift_min_views: Option<usize>,
    /// Views agree when their target points lie within this distance (unit-sphere units) of
    /// their medoid.
    #[arg(long, value_name = "D")]
    pub lift_agreement: Option<f32>,
    /// Of the views that see a vertex, the share that must agree.
    #[arg(long, value_name = "S")]
    pub lift_min_share: Option<f32>,
    /// A view's flow counts where the target's flow back misses home by at most this many
    /// pixels (plus a tenth of the flow's length).
    #[arg(long, value_name = "PX")]
    pub lift_round_trip: Option<f32>,
    /// Keep a match only where the target vertex nearest it, lifted back the same way, lands
    /// within this distance of home (a cycle-consistency check; 0, the default: off).
    #[arg(long, value_name = "D")]
    pub lift_cycle: Option<f32>,
}

impl LiftArgs {
    pub fn settings(&self) -> LiftSettings {
        self.settings_over(LiftSettings::default())
    }
    /// `base` with the flags given laid over it (`srif run --resume`: the folder's lift).
    pub fn settings_over(&self, base: LiftSettings) -> LiftSettings {
        LiftSettings {
            min_views: self.lift_min_views.unwrap_or(base.min_views),
            agreement: self.lift_agreement.unwrap_or(base.agreement),
            min_share: self.lift_min_share.unwrap_or(base.min_share),
            round_trip_px: self.lift_round_trip.unwrap_or(base.round_trip_px),
            cycle: self.lift_cycle.unwrap_or(base.cycle),
            ..base
        }
    }
}

pub fn run(args: RegisterArgs) -> Result<()> {
    let RegisterArgs {
        source,
        target,
        out,
        guidance,
        tracks,
        warp_landmarks,
        warp_min_iou,
        views,
        lift_landmarks,
        lift,
        landmark_consensus,
        landmarks,
        user_landmarks_in_flow,
        flow,
        refine,
        match_area,
        device,
        inputs,
    } = args;
    use srif_studio::pipeline::flow::gpu::FlowDevice;
    let choice = FlowDevice::choice_for(device, &flow.settings());
    let flow_device = FlowDevice::resolve(choice, srif_studio::render::GpuContext::headless)?;
    if device != srif_studio::pipeline::device::DeviceChoice::Cpu {
        println!("flow: training on {}", flow_device.describe());
    }
    let steps = flow.steps;
    let flow = flow.settings();
    // The run's consensus when both readings are there, as `srif run` takes it.
    let landmark_consensus = landmark_consensus.unwrap_or(match (&tracks, &views) {
        (Some(_), Some(_)) => srif_studio::pipeline::register::DEFAULT_LANDMARK_CONSENSUS,
        _ => 0.0,
    });
    let options = RegisterOptions {
        flow,
        flow_device,
        guidance,
        // Without tracks there is no warp to take landmarks from.
        warp_landmarks: warp_landmarks.unwrap_or(if tracks.is_some() {
            srif_studio::pipeline::register::DEFAULT_WARP_LANDMARKS
        } else {
            0
        }),
        tracks,
        warp_min_iou,
        lift_landmarks: if views.is_some() { lift_landmarks } else { 0 },
        lift: lift.settings(),
        landmark_consensus,
        views,
        alignment: inputs.alignment()?,
        refine: refine.settings(),
        match_area,
        user_landmarks_in_flow,
        ..Default::default()
    };
    let weld = !inputs.no_weld;
    let src = load_shape(&source, weld).map_err(anyhow::Error::msg)?;
    let tgt = load_shape(&target, weld).map_err(anyhow::Error::msg)?;
    let options = RegisterOptions {
        landmarks: match landmarks.as_deref() {
            Some([a, b]) => srif_studio::pipeline::register::landmark_pairs(&src, &tgt, a, b)?,
            _ => Vec::new(),
        },
        ..options
    };
    let bar = indicatif::ProgressBar::new(steps as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template("{bar:30} {pos}/{len} steps {elapsed_precise} (eta {eta}) {msg}")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    let result = register(
        &src,
        &tgt,
        &options,
        &out,
        &mut |p, _| {
            bar.set_position(p.step as u64);
            bar.set_message(format!(
                "loss {:.5} | CD tgt {:.5} src {:.5} inter {:.5} | reg {:.5} | T {:.3}",
                p.total, p.chamfer_target, p.chamfer_source, p.chamfer_intermediate, p.regulariser, p.end_time
            ));
        },
        &AtomicBool::new(false),
    )?;
    bar.finish_and_clear();
    let last = result.outcome.history.last().copied().unwrap_or_default();
    if let Some(r) = &result.refinement {
        println!(
            "refinement: Chamfer {:.6} -> {:.6} in {} iterations",
            r.chamfer_before, r.chamfer_after, r.iterations
        );
        if let Some(x) = &r.extremities {
            println!("extremities: {}", x.describe());
        }
    }
    println!(
        "trained {} steps in {:.1} s: final loss {:.5} (Chamfer to target {:.5}); wrote {}",
        result.outcome.history.len(),
        result.outcome.seconds,
        last.total,
        last.chamfer_target,
        out.display()
    );
    Ok(())
}

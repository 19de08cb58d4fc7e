//! Stage 4: a continuous normalizing flow f(y, t) that carries the source's vertices through
//! the intermediate point clouds to the target.
//!
//! Time convention: the morph parameter s runs from 0 (source) to 1 (target); the network sees
//! t = s·T with a learnable end time T, so dx/ds = T·f(x, sT). (The reference integrates from
//! t = T down to 0 with the source at T; the two are the same flow with time reversed.)

pub mod fast;
pub mod gpu;
pub mod loss;
pub mod net;
pub mod ode;
pub mod weights;

use crate::geometry::sampling::farthest_point_sampling;
use burn::optim::{AdamConfig, GradientsParams};
use burn::prelude::*;
use glam::Vec3;
use loss::{CloudTarget, Neighbourhood, arap_energy, chamfer, edge_energy, points_tensor, scalar, tensor_points};
use net::FlowNet;
use ode::{Solver, integrate};
use serde::{Deserialize, Serialize};
use std::sync::atomic::{AtomicBool, Ordering};
use weights::FlowWeights;

/// Which shape-preserving term regularises the flow.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Regulariser {
    /// As-rigid-as-possible against the source shape, per-vertex best-fit rotations (the paper).
    #[default]
    Arap,
    /// Sum of squared neighbour distances (what the reference code computes under that name).
    Edge,
}

/// Which implementation trains the flow.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum Trainer {
    /// The hand-written forward and backward (`fast`): fixed-step RK4 only.
    #[default]
    Fast,
    /// burn's autodiff through the solver: the reference, and the path for Dormand-Prince.
    Burn,
}

/// Everything that shapes a training run.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct FlowSettings {
    /// Width of the hidden layers (the reference uses 512).
    pub hidden: usize,
    /// ConcatSquash layers: 4 gives 3 -> H -> H -> H -> 3.
    pub layers: usize,
    pub steps: usize,
    pub learning_rate: f64,
    /// Multiply the learning rate by `decay_factor` every `decay_every` steps (0: never).
    pub decay_every: usize,
    pub decay_factor: f64,
    /// Training points chosen from the source by farthest point sampling (each guidance cloud
    /// is sampled to the same count).
    pub points: usize,
    pub regulariser: Regulariser,
    pub regulariser_weight: f32,
    /// Chamfer weight at the two ends (source and target); intermediates weigh 1.
    pub end_weight: f32,
    /// Neighbours per point of the regulariser.
    pub neighbours: usize,
    pub solver: Solver,
    pub learn_end_time: bool,
    pub seed: u64,
    /// Hand a snapshot of the network to the progress callback this often (0: never).
    pub preview_every: usize,
    /// Fast (RK4) or burn; Dormand-Prince always trains with burn.
    pub trainer: Trainer,
    /// A stiff start: the regulariser weighs this many times more at step 0, falling linearly
    /// to its weight at `stiff_fraction` of the steps (1: constant). Like non-rigid ICP's
    /// stiffness schedule, it makes the first moves nearly rigid, so a pull at one end moves the
    /// whole shape instead of stretching the end (the flow's sliding on thin shapes).
    pub stiff_start: f32,
    pub stiff_fraction: f32,
    /// Weight of the pointwise term (mean squared distance of each training point's state to its
    /// guidance track, per guidance time) against the Chamfer terms; 0 (the default) or no
    /// tracks: off.
    pub track_weight: f32,
    /// Weight of the user's landmark pairs at the end of the flow (mean squared distance of each
    /// constrained source vertex to its target point), like the end Chamfer's.
    pub landmark_weight: f32,
}

impl FlowSettings {
    /// How often the learning rate decays for `steps` steps: once, half-way (the reference's
    /// 2000 of 4000). The CLI and the app apply it whenever the step count is chosen.
    pub fn half_way_decay(steps: usize) -> usize {
        (steps / 2).max(1)
    }
}

impl Default for FlowSettings {
    fn default() -> Self {
        FlowSettings {
            hidden: 128,
            layers: 4,
            steps: 4000,
            learning_rate: 1e-3,
            decay_every: FlowSettings::half_way_decay(4000),
            decay_factor: 0.1,
            points: 1000,
            regulariser: Regulariser::Arap,
            regulariser_weight: 2.0,
            end_weight: 10.0,
            neighbours: 18,
            solver: Solver::default(),
            learn_end_time: true,
            seed: 0,
            // Often enough for the app to show the network as it learns; a snapshot costs little.
            preview_every: 25,
            trainer: Trainer::Fast,
            stiff_start: 1.0,
            stiff_fraction: 0.5,
            // Off by default: on the cross-category benchmark the tracks did not move the result
            // (BENCHMARKS.md, issue #26); the warp's end correspondence does (warp landmarks).
            track_weight: 0.0,
            landmark_weight: 10.0,
        }
    }
}

use crate::pipeline::settings::{Describe, Setting, SettingInfo, setting};

impl Describe for FlowSettings {
    const SETTINGS: &'static [Setting<Self>] = &[
        setting!(SettingInfo::count("steps", "Adam steps (the paper: 4000)", 1.0, 1e6), steps as usize),
        setting!(
            SettingInfo::count(
                "training points",
                "Source points the flow is trained on (farthest point sampling; each guidance cloud is sampled to as many)",
                4.0,
                1e6
            ),
            points as usize
        ),
        setting!(
            SettingInfo::count("hidden width", "Width of the ConcatSquash layers (the reference: 512)", 1.0, 4096.0),
            hidden as usize
        ),
        setting!(
            SettingInfo::real("learning rate", "Adam's learning rate (the paper: 1e-3)", 1e-6, 1.0),
            learning_rate
        ),
        setting!(SettingInfo::count("seed", "Initial weights and point sampling", 0.0, u32::MAX as f64), seed as u64),
        setting!(
            SettingInfo::count("layers", "ConcatSquash layers (4: 3 -> H -> H -> H -> 3)", 2.0, 16.0).advanced(),
            layers as usize
        ),
        setting!(
            SettingInfo::real("regulariser weight", "Weight of the ARAP or edge-length energy", 0.0, 1e6).advanced(),
            regulariser_weight as f32
        ),
        setting!(
            SettingInfo::count("neighbours", "Neighbours per point of the regulariser", 1.0, 64.0).advanced(),
            neighbours as usize
        ),
        setting!(
            SettingInfo::real("end weight", "Chamfer weight at the source and target (intermediates: 1)", 0.0, 1e6)
                .advanced(),
            end_weight as f32
        ),
        setting!(
            SettingInfo::real("landmark weight", "Weight of the landmark pairs at the flow's end", 0.0, 1e6).advanced(),
            landmark_weight as f32
        ),
        setting!(
            SettingInfo::real(
                "track weight",
                "Pull of each point to its track through the splat warp at the interior frames (0: off)",
                0.0,
                1e6
            )
            .advanced(),
            track_weight as f32
        ),
        setting!(
            SettingInfo::real("stiff start", "Regulariser multiplier at step 0, falling to 1", 1.0, 1e4).advanced(),
            stiff_start as f32
        ),
        setting!(
            SettingInfo::real("stiff fraction", "Share of the steps over which the stiff start falls", 0.0, 1.0)
                .advanced(),
            stiff_fraction as f32
        ),
        setting!(
            SettingInfo::real("decay factor", "Learning-rate multiplier at each decay", 0.0, 1.0).advanced(),
            decay_factor
        ),
    ];
}

/// A point cloud the flow should pass through at morph time `time` (0 < time < 1).
#[derive(Clone, Debug, Default)]
pub struct GuidanceCloud {
    pub time: f32,
    pub points: Vec<Vec3>,
    /// Where each source vertex is at this time, when something knows (the splat model's node
    /// warp applied to the source): a pointwise target the flow's own track of that vertex is
    /// pulled to with `FlowSettings::track_weight`. The cloud alone says where the surface is,
    /// not which of its points each vertex became.
    pub track: Option<Vec<Vec3>>,
}

/// Loss terms after one step.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct TrainProgress {
    pub step: usize,
    pub steps: usize,
    pub total: f32,
    pub chamfer_source: f32,
    pub chamfer_target: f32,
    pub chamfer_intermediate: f32,
    /// The pointwise track term, summed over the guidance times (0 without tracks).
    #[serde(default)]
    pub track: f32,
    /// The landmark term at the end (0 without landmarks).
    #[serde(default)]
    pub landmarks: f32,
    pub regulariser: f32,
    pub end_time: f32,
    pub learning_rate: f64,
    pub evaluations: usize,
}

/// What a training run produced.
#[derive(Clone, Debug)]
pub struct TrainOutcome {
    pub weights: FlowWeights,
    pub history: Vec<TrainProgress>,
    pub cancelled: bool,
    pub seconds: f64,
    /// What trained it ([`gpu::FlowDevice::describe`]): "cpu" or the adapter, the CPU also
    /// where `auto`'s device failed part-way and the training ran again there.
    pub device: String,
}

#[derive(Debug, thiserror::Error)]
pub enum FlowError {
    #[error("{0}")]
    BadInput(String),
    #[error("integration failed: {0}")]
    Ode(#[from] ode::OdeError),
    #[error("the loss became non-finite at step {0} (try a lower learning rate)")]
    Diverged(usize),
    #[error("the flow's device failed: {0}")]
    Device(String),
}

/// Fit the flow. `source` and `target` are in normalised space (the target aligned);
/// `source_faces` give the regulariser mesh neighbourhoods when every vertex is trained.
pub fn train_flow(
    source: &[Vec3],
    source_faces: &[[u32; 3]],
    target: &[Vec3],
    guidance: &[GuidanceCloud],
    settings: &FlowSettings,
    on_progress: &mut dyn FnMut(&TrainProgress, Option<&FlowWeights>),
    cancel: &AtomicBool,
) -> Result<TrainOutcome, FlowError> {
    train_flow_with_landmarks(
        source,
        source_faces,
        target,
        guidance,
        &[],
        settings,
        &gpu::FlowDevice::Cpu,
        on_progress,
        cancel,
    )
}

/// [`train_flow`] with soft landmark constraints: (source vertex, where it must end), pulled on at
/// the end of the flow with `settings.landmark_weight`. Every constrained vertex is a training
/// point. The fast trainer runs its sweeps on `device`; burn's (Dormand-Prince) is CPU-only,
/// and refused on a GPU.
#[allow(clippy::too_many_arguments)]
pub fn train_flow_with_landmarks(
    source: &[Vec3],
    source_faces: &[[u32; 3]],
    target: &[Vec3],
    guidance: &[GuidanceCloud],
    landmarks: &[(usize, Vec3)],
    settings: &FlowSettings,
    on: &gpu::FlowDevice,
    on_progress: &mut dyn FnMut(&TrainProgress, Option<&FlowWeights>),
    cancel: &AtomicBool,
) -> Result<TrainOutcome, FlowError> {
    if let Some(&(i, q)) = landmarks.iter().find(|&&(i, q)| i >= source.len() || !q.is_finite()) {
        return Err(FlowError::BadInput(format!(
            "landmark on source vertex {i} (the source has {}) at {q}: out of range or not finite",
            source.len()
        )));
    }
    if source.len() < 4 || target.len() < 4 {
        return Err(FlowError::BadInput("source and target need at least 4 points each".into()));
    }
    crate::pipeline::settings::check_ranges(settings).map_err(FlowError::BadInput)?;
    if let Some(g) = guidance.iter().find(|g| !(g.time > 0.0 && g.time < 1.0) || g.points.is_empty()) {
        return Err(FlowError::BadInput(format!(
            "guidance cloud at time {} must lie strictly between 0 and 1 and hold points",
            g.time
        )));
    }
    if let Some(g) = guidance.iter().find(|g| g.track.as_ref().is_some_and(|t| t.len() != source.len())) {
        return Err(FlowError::BadInput(format!(
            "the guidance track at time {} has {} points for {} source vertices",
            g.time,
            g.track.as_ref().map_or(0, Vec::len),
            source.len()
        )));
    }
    let fast_steps = fast::supports(&settings.solver).filter(|_| settings.trainer == Trainer::Fast);
    if fast_steps.is_none() && on.is_gpu() {
        return Err(FlowError::BadInput(
            "the flow trains on a GPU with the fast trainer and fixed-step RK4 only (device cpu for the others)".into(),
        ));
    }
    match fast_steps {
        Some(steps_per_unit) => on.run(
            "flow",
            |e| matches!(e, FlowError::Device(_)),
            |on| {
                let pb = problem(source, source_faces, target, guidance, landmarks, settings, &device()?);
                train_flow_fast(pb, settings, steps_per_unit, on, on_progress, cancel)
            },
        ),
        None => train_flow_burn(
            problem(source, source_faces, target, guidance, landmarks, settings, &device()?),
            settings,
            on_progress,
            cancel,
        ),
    }
}

/// What both trainers fit to: the training points, their neighbourhoods and the clouds.
struct Problem {
    train_src: Vec<Vec3>,
    target: Vec<Vec3>,
    intermediates: Vec<Vec<Vec3>>,
    /// Per intermediate, each training point's track target, when the cloud has a track.
    tracks: Vec<Option<Vec<Vec3>>>,
    times: Vec<f32>,
    neighbourhood: Neighbourhood,
    /// (training point, where it must end) for the user's landmarks.
    landmarks: Vec<(usize, Vec3)>,
}

fn device() -> Result<Device, FlowError> {
    crate::pipeline::burn_device().map_err(FlowError::BadInput)
}

fn problem(
    source: &[Vec3],
    source_faces: &[[u32; 3]],
    target: &[Vec3],
    guidance: &[GuidanceCloud],
    landmarks: &[(usize, Vec3)],
    settings: &FlowSettings,
    device: &Device,
) -> Problem {
    let sample = |pts: &[Vec3]| -> Vec<Vec3> {
        farthest_point_sampling(pts, settings.points, 0).into_iter().map(|i| pts[i]).collect()
    };
    let all_vertices = settings.points >= source.len();
    let mut train_indices = farthest_point_sampling(source, settings.points, 0);
    // A constrained vertex must be trained, or its constraint pulls on nothing.
    for &(i, _) in landmarks {
        if !train_indices.contains(&i) {
            train_indices.push(i);
        }
    }
    let train_src: Vec<Vec3> = train_indices.iter().map(|&i| source[i]).collect();
    let landmarks: Vec<(usize, Vec3)> = if settings.landmark_weight > 0.0 {
        landmarks.iter().filter_map(|&(i, q)| train_indices.iter().position(|&k| k == i).map(|k| (k, q))).collect()
    } else {
        Vec::new()
    };
    let neighbourhood = if all_vertices && !source_faces.is_empty() {
        Neighbourhood::mesh(&train_src, source_faces, settings.neighbours, device)
    } else {
        Neighbourhood::knn(&train_src, settings.neighbours, device)
    };
    let mut sorted: Vec<&GuidanceCloud> = guidance.iter().collect();
    sorted.sort_by(|a, b| a.time.total_cmp(&b.time));
    let mut times = vec![0.0f32];
    times.extend(sorted.iter().map(|g| g.time));
    times.push(1.0);
    let track_of = |g: &GuidanceCloud| -> Option<Vec<Vec3>> {
        let track = g.track.as_ref().filter(|t| t.len() == source.len() && settings.track_weight > 0.0)?;
        Some(train_indices.iter().map(|&i| track[i]).collect())
    };
    Problem {
        tracks: sorted.iter().map(|g| track_of(g)).collect(),
        intermediates: sorted.iter().map(|g| sample(&g.points)).collect(),
        target: sample(target),
        train_src,
        times,
        neighbourhood,
        landmarks,
    }
}

/// The fast path's side of one training problem: the clouds with their indices.
struct FastProblem {
    pb: Problem,
    source_target: fast::train::Cloud,
    target: fast::train::Cloud,
    intermediates: Vec<fast::train::Cloud>,
}

impl FastProblem {
    fn new(pb: Problem) -> Result<FastProblem, FlowError> {
        let cloud =
            |pts: Vec<Vec3>| fast::train::Cloud::new(pts).ok_or_else(|| FlowError::BadInput("empty cloud".into()));
        Ok(FastProblem {
            source_target: cloud(pb.train_src.clone())?,
            target: cloud(pb.target.clone())?,
            intermediates: pb.intermediates.iter().map(|p| cloud(p.clone())).collect::<Result<_, _>>()?,
            pb,
        })
    }

    fn batch(&self, settings: &FlowSettings, steps_per_unit: usize) -> fast::train::Batch<'_> {
        fast::train::Batch {
            source: &self.pb.train_src,
            source_target: &self.source_target,
            target: &self.target,
            intermediates: &self.intermediates,
            tracks: &self.pb.tracks,
            track_weight: settings.track_weight,
            landmarks: &self.pb.landmarks,
            landmark_weight: settings.landmark_weight,
            times: &self.pb.times,
            neighbourhood: &self.pb.neighbourhood,
            arap: settings.regulariser == Regulariser::Arap,
            end_weight: settings.end_weight,
            regulariser_weight: settings.regulariser_weight,
            learn_end_time: settings.learn_end_time,
            steps_per_unit,
        }
    }
}

/// The regulariser's weight at `step` (the stiff start, then the set weight).
pub fn regulariser_weight(settings: &FlowSettings, step: usize) -> f32 {
    let end = (settings.stiff_fraction.clamp(0.0, 1.0) * settings.steps as f32).max(1.0);
    let left = (1.0 - step as f32 / end).max(0.0);
    settings.regulariser_weight * (1.0 + (settings.stiff_start.max(0.0) - 1.0) * left)
}

/// The learning rate at `step` (step decay).
fn learning_rate(settings: &FlowSettings, step: usize) -> f64 {
    if let Some(decays) = step.checked_div(settings.decay_every) {
        settings.learning_rate * settings.decay_factor.powi(decays as i32)
    } else {
        settings.learning_rate
    }
}

/// Training with the hand-written forward and backward ([`fast`]).
#[allow(clippy::too_many_arguments)]
fn train_flow_fast(
    pb: Problem,
    settings: &FlowSettings,
    steps_per_unit: usize,
    on: &gpu::FlowDevice,
    on_progress: &mut dyn FnMut(&TrainProgress, Option<&FlowWeights>),
    cancel: &AtomicBool,
) -> Result<TrainOutcome, FlowError> {
    let started = std::time::Instant::now();
    let device = device()?;
    let fp = FastProblem::new(pb)?;
    let mut batch = fp.batch(settings, steps_per_unit);
    let mut net =
        fast::FastNet::from_weights(&FlowNet::new(settings.hidden, settings.layers, settings.seed, &device).snapshot());
    let mut adam = fast::train::Adam::new(net.params.len());
    let mut sweeps = on.sweeps();
    let (history, cancelled) = training_loop(settings, on_progress, cancel, &mut |step, lr, preview| {
        let end_time = net.end_time();
        batch.regulariser_weight = regulariser_weight(settings, step);
        let lg = fast::train::loss_and_gradient_in(&net, &batch, sweeps.as_mut()).map_err(FlowError::Device)?;
        let progress = TrainProgress {
            step: 0,
            steps: settings.steps,
            total: lg.total,
            chamfer_source: lg.chamfer_source,
            chamfer_target: lg.chamfer_target,
            chamfer_intermediate: lg.chamfer_intermediate,
            track: lg.track,
            landmarks: lg.landmarks,
            regulariser: lg.regulariser,
            end_time,
            learning_rate: lr,
            evaluations: lg.evaluations,
        };
        if !progress.total.is_finite() || lg.gradient.iter().any(|g| !g.is_finite()) {
            return Ok(None);
        }
        adam.step(&mut net.params, &lg.gradient, lr as f32);
        Ok(Some((progress, preview.then(|| net.to_weights()))))
    })?;
    Ok(TrainOutcome {
        weights: net.to_weights(),
        history,
        cancelled,
        seconds: started.elapsed().as_secs_f64(),
        device: on.describe(),
    })
}

/// One training step as a trainer runs it: given the step number, the learning rate and whether a preview is
/// wanted, the step's loss terms (and the updated network's snapshot when asked), or None when
/// the loss or its gradient is not finite.
type TrainStep<'a> =
    dyn FnMut(usize, f64, bool) -> Result<Option<(TrainProgress, Option<FlowWeights>)>, FlowError> + 'a;

/// What both trainers share around their step: cancel, the learning-rate schedule, step
/// numbers, divergence, previews, history. Returns the history and whether it was cancelled.
fn training_loop(
    settings: &FlowSettings,
    on_progress: &mut dyn FnMut(&TrainProgress, Option<&FlowWeights>),
    cancel: &AtomicBool,
    step_fn: &mut TrainStep<'_>,
) -> Result<(Vec<TrainProgress>, bool), FlowError> {
    let mut history = Vec::with_capacity(settings.steps);
    for step in 0..settings.steps {
        if cancel.load(Ordering::Relaxed) {
            return Ok((history, true));
        }
        let lr = learning_rate(settings, step);
        let wants_preview = settings.preview_every > 0 && (step + 1) % settings.preview_every == 0;
        let Some((mut progress, preview)) = step_fn(step, lr, wants_preview)? else {
            return Err(FlowError::Diverged(step));
        };
        progress.step = step + 1;
        progress.learning_rate = lr;
        on_progress(&progress, preview.as_ref());
        history.push(progress);
    }
    Ok((history, false))
}

/// The burn side of one training problem: tensors and clouds built once.
struct BurnProblem {
    src_tensor: Tensor<2>,
    source_target: CloudTarget,
    target: CloudTarget,
    intermediates: Vec<CloudTarget>,
    tracks: Vec<Option<Tensor<2>>>,
    /// The landmarks' training points and where they must end.
    landmark_rows: Option<(Tensor<1, Int>, Tensor<2>)>,
    times: Vec<f32>,
    neighbourhood: Neighbourhood,
}

impl BurnProblem {
    fn new(pb: Problem, device: &Device) -> Result<BurnProblem, FlowError> {
        let cloud =
            |pts: Vec<Vec3>| CloudTarget::new(pts, device).ok_or_else(|| FlowError::BadInput("empty cloud".into()));
        Ok(BurnProblem {
            src_tensor: points_tensor(&pb.train_src, device),
            source_target: cloud(pb.train_src)?,
            target: cloud(pb.target)?,
            intermediates: pb.intermediates.into_iter().map(cloud).collect::<Result<_, _>>()?,
            tracks: pb.tracks.iter().map(|t| t.as_ref().map(|t| points_tensor(t, device))).collect(),
            landmark_rows: (!pb.landmarks.is_empty()).then(|| {
                let rows: Vec<i64> = pb.landmarks.iter().map(|&(k, _)| k as i64).collect();
                let ends: Vec<Vec3> = pb.landmarks.iter().map(|&(_, q)| q).collect();
                (
                    Tensor::<1, Int>::from_data(burn::tensor::TensorData::new(rows, [pb.landmarks.len()]), device),
                    points_tensor(&ends, device),
                )
            }),
            times: pb.times,
            neighbourhood: pb.neighbourhood,
        })
    }
}

/// The training loss on the burn graph, with its terms as numbers.
fn burn_loss(
    net: &FlowNet,
    bp: &BurnProblem,
    settings: &FlowSettings,
) -> Result<(Tensor<1>, TrainProgress), FlowError> {
    let end_time = if settings.learn_end_time { net.end_time() } else { net.end_time().detach() };
    let end_time_2d = end_time.clone().unsqueeze_dim::<2>(0);
    let f = |x: Tensor<2>, s: f32| net.velocity(x, end_time.clone() * s) * end_time_2d.clone();
    let x0 = net.to_flow_space(bp.src_tensor.clone());
    let (states, stats) = integrate(&f, x0, &bp.times, &settings.solver)?;
    let ys: Vec<Tensor<2>> = states.into_iter().map(|x| net.from_flow_space(x)).collect();
    let last = ys.len() - 1;
    let cd_source = chamfer(ys[0].clone(), &bp.source_target);
    let cd_target = chamfer(ys[last].clone(), &bp.target);
    let mut cd_inter: Option<Tensor<1>> = None;
    for (k, t) in bp.intermediates.iter().enumerate() {
        let c = chamfer(ys[k + 1].clone(), t);
        cd_inter = Some(match cd_inter {
            None => c,
            Some(acc) => acc + c,
        });
    }
    let mut track: Option<Tensor<1>> = None;
    for (k, t) in bp.tracks.iter().enumerate() {
        let Some(t) = t else { continue };
        let d = ys[k + 1].clone() - t.clone();
        let e = (d.clone() * d).sum_dim(1).mean();
        track = Some(match track {
            None => e,
            Some(acc) => acc + e,
        });
    }
    let mut reg: Option<Tensor<1>> = None;
    for y in &ys {
        let r = match settings.regulariser {
            Regulariser::Arap => arap_energy(y.clone(), &bp.neighbourhood),
            Regulariser::Edge => edge_energy(y.clone(), &bp.neighbourhood),
        };
        reg = Some(match reg {
            None => r,
            Some(acc) => acc + r,
        });
    }
    let reg = reg.map(|r| r / ys.len() as f32);
    let mut total = cd_source.clone() * settings.end_weight + cd_target.clone() * settings.end_weight;
    if let Some(c) = &cd_inter {
        total = total + c.clone();
    }
    if let Some(r) = &reg {
        total = total + r.clone() * settings.regulariser_weight;
    }
    if let Some(t) = &track {
        total = total + t.clone() * settings.track_weight;
    }
    let landmarks = bp.landmark_rows.as_ref().map(|(rows, ends)| {
        let d = ys[last].clone().select(0, rows.clone()) - ends.clone();
        (d.clone() * d).sum_dim(1).mean()
    });
    if let Some(l) = &landmarks {
        total = total + l.clone() * settings.landmark_weight;
    }
    let progress = TrainProgress {
        step: 0,
        steps: settings.steps,
        total: scalar(total.clone().detach()),
        chamfer_source: scalar(cd_source.detach()),
        chamfer_target: scalar(cd_target.detach()),
        chamfer_intermediate: cd_inter.map_or(0.0, |c| scalar(c.detach())),
        track: track.map_or(0.0, |t| scalar(t.detach())),
        landmarks: landmarks.map_or(0.0, |l| scalar(l.detach())),
        regulariser: reg.map_or(0.0, |r| scalar(r.detach())),
        end_time: scalar(end_time.detach()),
        learning_rate: 0.0,
        evaluations: stats.evaluations,
    };
    Ok((total, progress))
}

/// Training through burn's autodiff (the reference path); [`train_flow`] checks the inputs.
fn train_flow_burn(
    pb: Problem,
    settings: &FlowSettings,
    on_progress: &mut dyn FnMut(&TrainProgress, Option<&FlowWeights>),
    cancel: &AtomicBool,
) -> Result<TrainOutcome, FlowError> {
    let started = std::time::Instant::now();
    let device = device()?.autodiff();
    // In an Option because burn's optimiser takes the network by value and hands back the new one.
    let mut net = Some(FlowNet::new(settings.hidden, settings.layers, settings.seed, &device));
    let mut optimizer = AdamConfig::new().with_epsilon(1e-8).init();
    let bp = BurnProblem::new(pb, &device)?;
    let (history, cancelled) = training_loop(settings, on_progress, cancel, &mut |step, lr, preview| {
        let current = net.take().ok_or_else(|| FlowError::BadInput("the network was lost in a failed step".into()))?;
        let at_step = FlowSettings { regulariser_weight: regulariser_weight(settings, step), ..*settings };
        let (total, progress) = burn_loss(&current, &bp, &at_step)?;
        if !progress.total.is_finite() {
            return Ok(None);
        }
        let grads = GradientsParams::from_grads(total.backward(), &current);
        let updated = optimizer.step(lr, current, grads);
        let snapshot = preview.then(|| updated.snapshot());
        net = Some(updated);
        Ok(Some((progress, snapshot)))
    })?;
    let weights =
        net.map(|n| n.snapshot()).ok_or_else(|| FlowError::BadInput("the network was lost in a failed step".into()))?;
    Ok(TrainOutcome { weights, history, cancelled, seconds: started.elapsed().as_secs_f64(), device: "cpu".into() })
}

/// One loss evaluation and every parameter's gradient on both paths, for the same weights and
/// training problem: (burn's loss terms and flat gradient, the fast path's). The flat order is
/// [`fast::Layout`]'s (per layer w, b, gate_w, gate_b, hyper_w; then the affines and log T).
pub fn compare_gradients(
    weights: &FlowWeights,
    source: &[Vec3],
    source_faces: &[[u32; 3]],
    target: &[Vec3],
    guidance: &[GuidanceCloud],
    landmarks: &[(usize, Vec3)],
    settings: &FlowSettings,
) -> Result<((TrainProgress, Vec<f32>), fast::train::LossAndGradient), FlowError> {
    let device = crate::pipeline::burn_device().map_err(FlowError::BadInput)?.autodiff();
    let net = FlowNet::from_weights(weights, &device);
    let bp = BurnProblem::new(problem(source, source_faces, target, guidance, landmarks, settings, &device), &device)?;
    let (total, progress) = burn_loss(&net, &bp, settings)?;
    let grads = total.backward();
    let burn_grad = net.flat_gradient(&grads);
    let fast_result = loss_and_gradient_on(
        &gpu::FlowDevice::Cpu,
        weights,
        source,
        source_faces,
        target,
        guidance,
        landmarks,
        settings,
    )?;
    Ok(((progress, burn_grad), fast_result))
}

/// One fast-path loss evaluation and every parameter's gradient with the sweeps on `on` (the
/// device parity tests hold the GPU's to the CPU's with it, and `compare_gradients` the CPU's
/// to burn's).
#[allow(clippy::too_many_arguments)]
pub fn loss_and_gradient_on(
    on: &gpu::FlowDevice,
    weights: &FlowWeights,
    source: &[Vec3],
    source_faces: &[[u32; 3]],
    target: &[Vec3],
    guidance: &[GuidanceCloud],
    landmarks: &[(usize, Vec3)],
    settings: &FlowSettings,
) -> Result<fast::train::LossAndGradient, FlowError> {
    let steps_per_unit =
        fast::supports(&settings.solver).ok_or_else(|| FlowError::BadInput("the fast path runs RK4 only".into()))?;
    let fp = FastProblem::new(problem(source, source_faces, target, guidance, landmarks, settings, &device()?))?;
    let net = fast::FastNet::from_weights(weights);
    fast::train::loss_and_gradient_in(&net, &fp.batch(settings, steps_per_unit), on.sweeps().as_mut())
        .map_err(FlowError::Device)
}

/// Evaluate the trained flow's states at `times` for `points` on the burn side (used by tests
/// to check the plain evaluator against the training graph).
pub fn states_with_net(
    net: &FlowNet,
    points: &[Vec3],
    times: &[f32],
    solver: &Solver,
) -> Result<Vec<Vec<Vec3>>, FlowError> {
    let device = crate::pipeline::burn_device().map_err(FlowError::BadInput)?.autodiff();
    let end_time = net.end_time();
    let end_time_2d = end_time.clone().unsqueeze_dim::<2>(0);
    let f = |x: Tensor<2>, s: f32| net.velocity(x, end_time.clone() * s) * end_time_2d.clone();
    let x0 = net.to_flow_space(points_tensor(points, &device));
    let (states, _) = integrate(&f, x0, times, solver)?;
    Ok(states.into_iter().map(|x| tensor_points(&net.from_flow_space(x))).collect())
}

//! The registration run: guidance clouds in, a trained flow, the registered source mesh,
//! dense correspondences and the trajectory out, all as files.

use super::flow::weights::FlowWeights;
use super::flow::{FlowError, FlowSettings, GuidanceCloud, TrainOutcome, TrainProgress, train_flow_with_landmarks};
use super::inputs::Shape;
use super::refine::{RefineOutcome, RefineProblem, RefineSettings, refine_mesh};
use crate::geometry::Mesh;
use crate::geometry::io::{LoadOptions, PlyEncoding, atomic_write, load_mesh, save_mesh, save_ply};
use crate::geometry::sampling::{farthest_point_sampling, remove_outliers, spread_pairs, spread_snapped_pairs};
use crate::geometry::spatial::PointIndex;
use crate::geometry::transform::Alignment;
use crate::pipeline::morph::lift::{self, LiftSettings};
use glam::Vec3;
use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;

#[derive(Debug, thiserror::Error)]
pub enum RegisterError {
    #[error("{}: {message}", path.display())]
    File { path: PathBuf, message: String },
    #[error(transparent)]
    Flow(#[from] FlowError),
    #[error("{0}")]
    BadInput(String),
    #[error("cancelled")]
    Cancelled,
}

fn file_err(path: &Path, e: impl std::fmt::Display) -> RegisterError {
    RegisterError::File { path: path.to_path_buf(), message: e.to_string() }
}

/// The frame number in a file name: the last run of digits ("inter_12.ply" -> 12).
pub fn frame_number(name: &str) -> Option<u64> {
    let stem = name.rsplit_once('.').map_or(name, |(s, _)| s);
    let digits: String =
        stem.chars().rev().skip_while(|c| !c.is_ascii_digit()).take_while(|c| c.is_ascii_digit()).collect();
    digits.chars().rev().collect::<String>().parse().ok()
}

/// Read a folder of PLY clouds as guidance: sorted by frame number (never by directory
/// order), each cleaned with the 10-NN outlier filter (mean + 2σ) and resampled by farthest
/// point sampling to `count` points, then spread evenly over 0 < s < 1.
pub fn load_guidance(dir: &Path, count: usize) -> Result<Vec<GuidanceCloud>, RegisterError> {
    load_guidance_with_tracks(dir, None, count)
}

/// [`load_guidance`], and when `tracks` is given, each cloud's track from the file of the same
/// name there: `count` points, the source's vertices in order at that frame (the splat stage
/// writes them to `tracks/`). A missing track file leaves that cloud without one.
fn load_guidance_with_tracks(
    dir: &Path,
    tracks: Option<&Path>,
    count: usize,
) -> Result<Vec<GuidanceCloud>, RegisterError> {
    let entries = std::fs::read_dir(dir).map_err(|e| file_err(dir, e))?;
    let mut files: Vec<(u64, PathBuf)> = Vec::new();
    for entry in entries {
        let path = entry.map_err(|e| file_err(dir, e))?.path();
        let is_ply = path.extension().and_then(|e| e.to_str()).is_some_and(|e| e.eq_ignore_ascii_case("ply"));
        if !is_ply {
            continue;
        }
        let name = path.file_name().and_then(|n| n.to_str()).unwrap_or_default().to_string();
        let frame = frame_number(&name).ok_or_else(|| file_err(&path, "no frame number in the file name"))?;
        files.push((frame, path));
    }
    files.sort();
    if let Some(w) = files.windows(2).find(|w| w[0].0 == w[1].0) {
        return Err(file_err(&w[1].1, format!("frame {} appears twice", w[1].0)));
    }
    let n = files.len();
    let read_points = |path: &Path| -> Result<Vec<Vec3>, RegisterError> {
        load_mesh(path, &LoadOptions::default())
            .map(|m| m.mesh.positions)
            .map_err(|e| RegisterError::BadInput(e.to_string()))
    };
    files
        .into_iter()
        .enumerate()
        .map(|(k, (_, path))| {
            let track = match tracks.zip(path.file_name()).map(|(d, name)| d.join(name)) {
                Some(track_path) if track_path.exists() => Some(read_track(&track_path, count)?),
                _ => None,
            };
            Ok(GuidanceCloud {
                time: (k + 1) as f32 / (n + 1) as f32,
                points: clean_cloud(&read_points(&path)?, count),
                track,
            })
        })
        .collect()
}

/// Landmark files of a pair (line k of one matches line k of the other; vertex indices of the
/// files as written, 0-based, or faces + barycentrics, or positions) as vertex pairs of the
/// meshes as loaded (a welded mesh's vertex for a file vertex merged into it).
pub fn landmark_pairs(
    source: &Shape,
    target: &Shape,
    source_file: &Path,
    target_file: &Path,
) -> Result<Vec<(usize, usize)>, RegisterError> {
    let read = |shape: &Shape, path: &Path| -> Result<Vec<usize>, RegisterError> {
        let order = shape.loaded.file_order.as_ref();
        let file_mesh = order.map_or(&shape.loaded.mesh, |o| &o.file);
        let file_indices =
            crate::geometry::io::landmarks::read_landmarks(path, file_mesh, false).map_err(|e| file_err(path, e))?;
        Ok(file_indices.into_iter().map(|i| order.map_or(i, |o| o.welded_of[i] as usize)).collect())
    };
    let (a, b) = (read(source, source_file)?, read(target, target_file)?);
    if a.len() != b.len() {
        return Err(RegisterError::BadInput(format!(
            "{} has {} landmarks but {} has {}: line k of one must match line k of the other",
            source_file.display(),
            a.len(),
            target_file.display(),
            b.len()
        )));
    }
    Ok(a.into_iter().zip(b).collect())
}

/// The last track of a tracks folder (the highest frame number: the warp at the end of the
/// morph) at `count` source vertices spread by farthest point sampling, each snapped to its
/// nearest target vertex: (source vertex, target point) pairs. None found: no pairs.
pub fn warp_landmark_ends(
    tracks: &Path,
    source: &[Vec3],
    target: &[Vec3],
    count: usize,
) -> Result<Vec<(usize, Vec3)>, RegisterError> {
    Ok(last_track(tracks, source.len())?.map_or_else(Vec::new, |end| warp_landmark_pairs(&end, source, target, count)))
}

/// The last track of a tracks folder (the highest frame number), `count` points; None when the
/// folder holds no track.
fn last_track(tracks: &Path, count: usize) -> Result<Option<Vec<Vec3>>, RegisterError> {
    let Ok(entries) = std::fs::read_dir(tracks) else { return Ok(None) };
    let last = entries
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().and_then(|e| e.to_str()).is_some_and(|e| e.eq_ignore_ascii_case("ply")))
        .filter_map(|p| frame_number(p.file_name()?.to_str()?).map(|f| (f, p)))
        .max();
    let Some((_, path)) = last else { return Ok(None) };
    read_track(&path, count).map(Some)
}

/// The soft landmarks the morph's two readings give the flow's end and the refinement.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct MorphLandmarks {
    /// The splat warp's (with a consensus: those the lifted matches agree with).
    pub warp: Vec<(usize, Vec3)>,
    /// The lifted matches' own (none with a consensus: there they only vote).
    pub lifted: Vec<(usize, Vec3)>,
    pub consensus: Option<ConsensusFigures>,
}

impl MorphLandmarks {
    pub fn all(&self) -> impl Iterator<Item = (usize, Vec3)> + '_ {
        self.warp.iter().chain(&self.lifted).copied()
    }
}

/// The views' lifted matches as [`morph_landmarks`] reads them: every source vertex's match, and
/// the landmarks taken from them.
#[derive(Clone, Copy)]
pub(crate) struct LiftReading<'a> {
    pub matches: &'a [Option<lift::LiftedMatch>],
    pub landmarks: &'a [(usize, Vec3)],
}

/// The one rule by which `srif run`, `srif register` and the app take landmarks from the morph:
/// `warp_count` pairs from the warp's end (`warp_end`: the source's vertices where the warp
/// leaves them, None when off or gated); the lift's own landmarks (`lift`: every vertex's match
/// and the landmarks taken from them) beside them, or, with a `consensus` tolerance and both
/// readings there, only the warp's pairs the lift agrees with ([`consensus_pairs`]).
pub(crate) fn morph_landmarks(
    warp_end: Option<&[Vec3]>,
    lift: Option<LiftReading>,
    source: &[Vec3],
    target: &[Vec3],
    warp_count: usize,
    consensus: f32,
) -> MorphLandmarks {
    match (warp_end, lift) {
        (Some(end), Some(lift)) if consensus > 0.0 => {
            let (agreeing, warp) = consensus_pairs(end, lift.matches, source, target, consensus, warp_count);
            let figures = ConsensusFigures { tolerance: consensus, agreeing, landmarks: warp.len() };
            MorphLandmarks { warp, lifted: Vec::new(), consensus: Some(figures) }
        }
        _ => MorphLandmarks {
            warp: warp_end.map_or_else(Vec::new, |end| warp_landmark_pairs(end, source, target, warp_count)),
            lifted: lift.map_or_else(Vec::new, |l| l.landmarks.to_vec()),
            consensus: None,
        },
    }
}

/// Landmarks where two independent readings of the morph agree: of the source vertices the
/// views' 2-D flows matched (`matches`), those whose match lies within `tolerance` of the target
/// vertex nearest where the splat warp leaves them (`end`); `count` of them spread by farthest
/// point sampling, each with the warp's snapped target vertex, and how many agreed. Each
/// reading alone helps some pairs and misleads others (BENCHMARKS.md, issue #26); where both
/// say the same, the correspondence is more likely right than either's.
pub(crate) fn consensus_pairs(
    end: &[Vec3],
    matches: &[Option<lift::LiftedMatch>],
    source: &[Vec3],
    target: &[Vec3],
    tolerance: f32,
    count: usize,
) -> (usize, Vec<(usize, Vec3)>) {
    let Some(index) = PointIndex::new(target) else { return (0, Vec::new()) };
    if end.len() != source.len() || matches.len() != source.len() {
        return (0, Vec::new());
    }
    // Each agreeing vertex with the target vertex its warp end snaps to (snapped once, here).
    let agreeing: Vec<(usize, Vec3)> = end
        .iter()
        .zip(matches)
        .enumerate()
        .filter_map(|(i, (&e, m))| {
            let m = m.as_ref()?;
            let snapped = target[index.nearest(e).0];
            (snapped.distance(m.target) < tolerance).then_some((i, snapped))
        })
        .collect();
    (agreeing.len(), spread_pairs(source, &agreeing, count))
}

/// A track file: `count` finite points, one per source vertex in order.
fn read_track(path: &Path, count: usize) -> Result<Vec<Vec3>, RegisterError> {
    let points = load_mesh(path, &LoadOptions::default()).map_err(|e| file_err(path, e))?.mesh.positions;
    if points.len() != count || points.iter().any(|p| !p.is_finite()) {
        return Err(file_err(
            path,
            format!("a track needs {count} finite points (one per source vertex), it has {}", points.len()),
        ));
    }
    Ok(points)
}

/// `count` source vertices spread by farthest point sampling, each with the target vertex
/// nearest to where `end` (the source's vertices as the warp leaves them) puts it.
pub(crate) fn warp_landmark_pairs(end: &[Vec3], source: &[Vec3], target: &[Vec3], count: usize) -> Vec<(usize, Vec3)> {
    if end.len() != source.len() {
        return Vec::new();
    }
    let ends: Vec<(usize, Vec3)> = end.iter().copied().enumerate().collect();
    spread_snapped_pairs(source, &ends, target, count)
}

/// What the views' flows gave: landmarks, the matches' own map, how many vertices matched.
struct Lifted {
    landmarks: Vec<(usize, Vec3)>,
    matches: Vec<Option<lift::LiftedMatch>>,
    map: Option<Vec<usize>>,
    /// 1 for each source vertex with a match, 0 for one without.
    matched_mask: Vec<usize>,
}

/// Lift the views folder's flows to matches of `source`'s vertices (views frame) on `target`
/// (aligned, as rendered).
fn lift_views_folder(
    dir: &Path,
    source: &[Vec3],
    target: &[Vec3],
    count: usize,
    settings: &LiftSettings,
    cancel: &AtomicBool,
) -> Result<Lifted, RegisterError> {
    let (views, _) = crate::pipeline::views::read_views(dir).map_err(|e| file_err(dir, e))?;
    let lifted =
        lift::lift_from_views(&views, source, target, count, settings, cancel).ok_or(RegisterError::Cancelled)?;
    Ok(Lifted {
        map: lift::lifted_map(&lifted.matches, source, target),
        matched_mask: lifted.matches.iter().map(|m| usize::from(m.is_some())).collect(),
        landmarks: lifted.landmarks,
        matches: lifted.matches,
    })
}

/// How many lifted landmarks `srif register --views` takes unless told.
pub const DEFAULT_LIFT_LANDMARKS: usize = 200;

/// The tolerance of the consensus between the splat warp's landmarks and the views' lifted
/// matches that `srif run` and the app take (unit-sphere units): on the semantic benchmark the
/// four pairs whose fits pass the warp's gate went from 0.106 to 0.090 mean error with it over
/// three flow seeds, 0.03 and 0.1 being worse (BENCHMARKS.md, "A consensus of the warp and the
/// lift").
pub const DEFAULT_LANDMARK_CONSENSUS: f32 = 0.05;

/// How many warp landmarks `srif run` and the app take when the splats are current.
pub const DEFAULT_WARP_LANDMARKS: usize = 200;

/// The last frame's worst-view mask IoU a splat fit needs for its warp landmarks (on the
/// semantic benchmark the fits whose warp helped had 0.86-0.91, the one it misled 0.79).
pub const DEFAULT_WARP_MIN_IOU: f32 = 0.85;

/// The landmarks the flow's end is held to: the morph's, and the user's when they are to
/// constrain the flow as well as the refinement (which always takes both).
pub(crate) fn flow_landmarks(
    user_in_flow: bool,
    user: &[(usize, Vec3)],
    morph: &[(usize, Vec3)],
) -> Vec<(usize, Vec3)> {
    let user = if user_in_flow { user } else { &[] };
    user.iter().chain(morph).copied().collect()
}

/// Whether the splat warp gives landmarks: `warp_landmarks` are asked for and the worst view's
/// mask IoU at the fit's last frame, when known, reaches `min_iou` (a fit that lost the target's
/// silhouettes would mislead). Part of the rule [`morph_landmarks`] completes.
pub(crate) fn warp_is_used(warp_landmarks: usize, last_frame_iou: Option<f32>, min_iou: f32) -> bool {
    warp_landmarks > 0 && last_frame_iou.is_none_or(|iou| iou >= min_iou)
}

/// Whether the views' matches are lifted for the morph's landmarks: for `lift_landmarks` of
/// their own, or, with a `consensus`, to vote on a warp end that is there (`have_warp_end`).
pub(crate) fn lift_is_needed(lift_landmarks: usize, consensus: f32, have_warp_end: bool) -> bool {
    lift_landmarks > 0 || (consensus > 0.0 && have_warp_end)
}

/// The worst view's mask IoU at the last frame, from the splat report in the folder above a
/// tracks folder (`splats/report.json` beside `splats/tracks`).
pub fn last_frame_iou(tracks: &Path) -> Option<f32> {
    crate::pipeline::splats::SplatReport::read(tracks.parent()?).ok()?.last_frame_iou()
}

/// 10-NN outlier filter (mean + 2σ), then farthest point sampling to `count` points.
pub fn clean_cloud(points: &[Vec3], count: usize) -> Vec<Vec3> {
    let kept: Vec<Vec3> = remove_outliers(points, 10, 2.0).into_iter().map(|i| points[i]).collect();
    farthest_point_sampling(&kept, count, 0).into_iter().map(|i| kept[i]).collect()
}

/// Nearest-vertex maps both ways: s2t[i] = target vertex nearest deformed source vertex i,
/// t2s[j] = deformed source vertex nearest target vertex j.
pub fn correspondence(deformed_source: &[Vec3], target: &[Vec3]) -> Option<(Vec<usize>, Vec<usize>)> {
    let ti = PointIndex::new(target)?;
    let si = PointIndex::new(deformed_source)?;
    Some((
        ti.nearest_all(deformed_source).into_iter().map(|(i, _)| i).collect(),
        si.nearest_all(target).into_iter().map(|(i, _)| i).collect(),
    ))
}

/// One index per line.
pub(crate) fn write_map(path: &Path, map: &[usize]) -> Result<(), RegisterError> {
    atomic_write(path, |w| {
        for i in map {
            std::io::Write::write_all(w, format!("{i}\n").as_bytes())?;
        }
        Ok(())
    })
    .map_err(|e| file_err(path, e))
}

/// Read a map written by [`write_map`] (or any file of one 0-based index per line).
pub fn read_map(path: &Path, max_index: usize) -> Result<Vec<usize>, RegisterError> {
    let text = std::fs::read_to_string(path).map_err(|e| file_err(path, e))?;
    text.lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
        .map(|(n, l)| {
            let i: usize =
                l.trim().parse().map_err(|_| file_err(path, format!("line {}: not an index: '{l}'", n + 1)))?;
            if i >= max_index {
                return Err(file_err(path, format!("line {}: index {i} out of range (< {max_index})", n + 1)));
            }
            Ok(i)
        })
        .collect()
}

/// Everything a registration run needs besides the inputs.
#[derive(Clone, Debug)]
pub struct RegisterOptions {
    pub flow: FlowSettings,
    /// Where the flow trains (the CPU by default).
    pub flow_device: crate::pipeline::flow::gpu::FlowDevice,
    pub guidance: Option<PathBuf>,
    /// A folder of tracks for the guidance clouds (same file names): the source's vertices
    /// carried through the morph by the splat model's warp. Used when `flow.track_weight` > 0.
    pub tracks: Option<PathBuf>,
    pub alignment: Alignment,
    /// Morph times at which the trajectory is written.
    pub trajectory_times: Vec<f32>,
    pub inference_steps_per_unit: usize,
    /// Non-rigid refinement onto the target after the flow (None: the flow's result as is).
    pub refine: Option<RefineSettings>,
    /// Rescale and recentre the aligned target to the source's surface area and centroid
    /// ([`Alignment::with_matched_area`]) before training.
    pub match_area: bool,
    /// The user's corresponding points, (source vertex, target vertex) of the meshes as loaded
    /// (welded when they were welded; [`landmark_pairs`] reads them from files): soft
    /// constraints of the refinement, and of the flow's end with `user_landmarks_in_flow`.
    pub landmarks: Vec<(usize, usize)>,
    /// The user's landmarks constrain the flow's end too, not only the refinement (the morph's
    /// landmarks always do both). Off by default: a flow pulled to a point far from where the
    /// clouds carry it drags its neighbourhood along (BENCHMARKS.md, "Landmarks from the user").
    pub user_landmarks_in_flow: bool,
    /// With tracks: this many source vertices (farthest point sampling) whose track at the last
    /// frame, snapped to the nearest target vertex, become soft landmarks of the flow's end and
    /// of the refinement, the splat warp's own correspondence (0: off).
    pub warp_landmarks: usize,
    /// Warp landmarks are taken only when the splat fit's last frame has a worst-view mask IoU
    /// of at least this against the morph (the report beside `tracks`): a warp that does not
    /// reproduce the target's silhouettes carries the wrong correspondence.
    pub warp_min_iou: f32,
    /// The views folder (stage 1) whose 2-D flows are lifted to 3-D matches
    /// ([`crate::pipeline::morph::lift`]) when `lift_landmarks` > 0.
    pub views: Option<PathBuf>,
    /// This many matched source vertices (farthest point sampling over the matched ones), each
    /// with the target vertex nearest its match, become soft landmarks of the flow's end and of
    /// the refinement (0: off).
    pub lift_landmarks: usize,
    pub lift: LiftSettings,
    /// Instead of the warp's and the lifted landmarks: `warp_landmarks` of the source vertices
    /// where the two agree within this distance (unit-sphere units; [`consensus_pairs`]). Needs
    /// `tracks` and `views`; the warp's trust gate still applies (0: off).
    pub landmark_consensus: f32,
}

impl Default for RegisterOptions {
    fn default() -> Self {
        RegisterOptions {
            flow: FlowSettings::default(),
            flow_device: Default::default(),
            guidance: None,
            tracks: None,
            alignment: Alignment::default(),
            trajectory_times: vec![0.0, 0.25, 0.5, 0.75, 1.0],
            inference_steps_per_unit: 16,
            refine: Some(RefineSettings::default()),
            match_area: false,
            landmarks: Vec::new(),
            user_landmarks_in_flow: false,
            warp_landmarks: 0,
            warp_min_iou: DEFAULT_WARP_MIN_IOU,
            views: None,
            lift_landmarks: 0,
            lift: LiftSettings::default(),
            landmark_consensus: 0.0,
        }
    }
}

/// The format of a registration folder's `report.json`.
pub(crate) const REGISTER_FORMAT: &str = "srif-register/1";

/// A registration folder's `report.json` (`srif register`, `srif run`'s `register/`, an app
/// session's root): what the per-vertex files are and how to take them back to the inputs'
/// frames, and, for a registration that ran here, its figures.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct RegisterReport {
    pub format: String,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub written_by: Option<String>,
    pub source: PathBuf,
    pub target: PathBuf,
    pub source_welded: bool,
    /// The welded source's vertex count (what the flow moved).
    pub source_vertices: usize,
    /// What the per-vertex files are indexed by (reports before this field: the welded source).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub file_vertices: Option<FileVertexCounts>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub vertex_order: Option<String>,
    /// Row-major 4x4: the target's original frame from the normalised, aligned frame.
    pub original_from_aligned: [[f32; 4]; 4],
    pub alignment: Alignment,
    pub settings: FlowSettings,
    /// Absent in an app session's report (the session records its own).
    #[serde(flatten, skip_serializing_if = "Option::is_none")]
    pub run: Option<RegisterFigures>,
}

/// Vertices of each input file.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct FileVertexCounts {
    pub source: usize,
    pub target: usize,
}

/// The landmarks a consensus of the warp and the lifted matches gave.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ConsensusFigures {
    pub tolerance: f32,
    /// Source vertices both matched and whose matches agreed.
    pub agreeing: usize,
    pub landmarks: usize,
}

/// What a record from before the user's landmarks could be kept out of the flow reads as:
/// they held it (the register report's figures and the flow stage's settings both use it).
pub(crate) fn made_before_the_choice() -> bool {
    true
}

fn on_the_cpu() -> String {
    "cpu".into()
}

/// What a registration that ran did.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct RegisterFigures {
    pub guidance_clouds: usize,
    #[serde(default)]
    pub guidance_tracks: usize,
    #[serde(default)]
    pub landmarks: usize,
    /// Whether the user's landmarks held the flow's end too (a report without it was made
    /// before the choice, when they did).
    #[serde(default = "made_before_the_choice")]
    pub user_landmarks_in_flow: bool,
    #[serde(default)]
    pub warp_landmarks: usize,
    #[serde(default)]
    pub warp_last_frame_iou: Option<f32>,
    /// Landmarks lifted from the views' flows, and how many source vertices the views matched.
    #[serde(default)]
    pub lift_landmarks: usize,
    #[serde(default)]
    pub lift_matched: Option<usize>,
    /// Landmarks where the warp and the lifted matches agreed, and how many vertices did.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub consensus: Option<ConsensusFigures>,
    #[serde(default)]
    pub guidance_times: Vec<f32>,
    pub steps_done: usize,
    pub cancelled: bool,
    pub seconds: f64,
    /// Where the flow trained: "cpu" or the adapter (a report without it: the CPU).
    #[serde(default = "on_the_cpu")]
    pub flow_device: String,
    /// The loss terms of the last step.
    #[serde(rename = "final")]
    pub last: TrainProgress,
    #[serde(default)]
    pub end_time: f32,
    #[serde(default)]
    pub refinement: Option<RefinementFigures>,
    #[serde(default)]
    pub trajectory_times: Vec<f32>,
    #[serde(default)]
    pub frames: String,
}

/// The refinement's part of a register report.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct RefinementFigures {
    pub settings: Option<RefineSettings>,
    pub chamfer_before: f32,
    pub chamfer_after: f32,
    pub iterations: usize,
    /// What the extremity matching found, when it ran.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub extremities: Option<ExtremityFigures>,
}

/// The extremity matching's figures in a register report (vertex indices of the input files,
/// as in `s2t.txt`: a welded vertex by the first file vertex it came from).
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ExtremityFigures {
    pub source_extremities: usize,
    pub target_extremities: usize,
    pub anchors: usize,
    /// The matched pairs (source vertex, target vertex) that the second pass took as landmarks.
    pub matched: Vec<[usize; 2]>,
}

impl ExtremityFigures {
    /// The figures of `m` (welded indices) with its vertices named in the files' order.
    pub fn of(
        m: &crate::pipeline::refine::ExtremityMatches,
        source_order: Option<&crate::geometry::FileOrder>,
        target_order: Option<&crate::geometry::FileOrder>,
    ) -> ExtremityFigures {
        let in_file = |order: Option<&crate::geometry::FileOrder>, v: usize| order.map_or(v, |o| o.file_index(v));
        ExtremityFigures {
            source_extremities: m.source_extremities,
            target_extremities: m.target_extremities,
            anchors: m.anchors.len(),
            matched: m.matched.iter().map(|&(i, j, _)| [in_file(source_order, i), in_file(target_order, j)]).collect(),
        }
    }
}

impl RegisterReport {
    /// `original_from_aligned` as the report stores it (row-major), the inverse of
    /// [`RegisterReport::original_from_aligned`].
    pub(crate) fn matrix_rows(original_from_aligned: glam::Affine3A) -> [[f32; 4]; 4] {
        glam::Mat4::from(original_from_aligned).transpose().to_cols_array_2d()
    }
    /// The target's original frame from the flow's.
    pub(crate) fn original_from_aligned(&self) -> glam::Affine3A {
        glam::Affine3A::from_mat4(glam::Mat4::from_cols_array_2d(&self.original_from_aligned).transpose())
    }
    /// Read a `report.json`; malformed or of another format: refused with the file's name.
    pub fn read(path: &Path) -> Result<RegisterReport, RegisterError> {
        let text = std::fs::read_to_string(path).map_err(|e| file_err(path, e))?;
        let report: RegisterReport =
            serde_json::from_str(&text).map_err(|e| file_err(path, format!("not a registration report: {e}")))?;
        if report.format != REGISTER_FORMAT {
            return Err(file_err(path, format!("format is {:?}, expected {REGISTER_FORMAT}", report.format)));
        }
        Ok(report)
    }
    /// Write it atomically.
    pub fn write(&self, path: &Path) -> Result<(), RegisterError> {
        let text = serde_json::to_string_pretty(self).map_err(|e| file_err(path, e))?;
        atomic_write(path, |w| std::io::Write::write_all(w, text.as_bytes())).map_err(|e| file_err(path, e))
    }
}

/// What a registration run produced (also written to its directory).
pub struct RegisterResult {
    pub outcome: TrainOutcome,
    /// Deformed source vertices at s = 1, normalised (aligned-target) space.
    pub deformed: Vec<Vec3>,
    pub source_to_target: Vec<usize>,
    pub target_to_source: Vec<usize>,
    /// The flow's own result at s = 1 when refinement moved it on.
    pub flow_only: Vec<Vec3>,
    pub refinement: Option<RefineOutcome>,
}

/// Train on `source` -> `target` (target aligned by `options.alignment`) and write the stage
/// directory: `flow.safetensors` + `flow.json`, `registered.obj` / `.ply` (source faces,
/// deformed positions, the target's original frame), `s2t.txt`, `t2s.txt` (and the flow's own
/// `s2t_flow.txt`, `t2s_flow.txt` when a refinement followed it),
/// `trajectory_s{XXX}.ply`, `report.json`.
pub fn register(
    source: &Shape,
    target: &Shape,
    options: &RegisterOptions,
    out: &Path,
    on_progress: &mut dyn FnMut(&TrainProgress, Option<&FlowWeights>),
    cancel: &AtomicBool,
) -> Result<RegisterResult, RegisterError> {
    // Settings are checked before anything is written or trained.
    crate::pipeline::settings::check_ranges(&options.flow).map_err(RegisterError::BadInput)?;
    let consensus = options.landmark_consensus > 0.0 && options.warp_landmarks > 0;
    if !(options.landmark_consensus.is_finite() && options.landmark_consensus >= 0.0) {
        return Err(RegisterError::BadInput(format!(
            "the landmark consensus is a distance >= 0, not {}",
            options.landmark_consensus
        )));
    }
    if consensus && (options.tracks.is_none() || options.views.is_none()) {
        return Err(RegisterError::BadInput(
            "a landmark consensus needs the splat tracks and the views (a full run's folders)".into(),
        ));
    }
    if options.lift_landmarks > 0 || consensus {
        crate::pipeline::settings::check_ranges(&options.lift)
            .map_err(|e| RegisterError::BadInput(format!("lifting matches: {e}")))?;
    }
    std::fs::create_dir_all(out).map_err(|e| file_err(out, e))?;
    let src = &source.normalized.mesh;
    let alignment = match options.match_area {
        true => options
            .alignment
            .with_matched_area(src, &target.normalized.mesh)
            .ok_or_else(|| RegisterError::BadInput("a shape without surface area".into()))?,
        false => options.alignment,
    };
    let tgt_mesh = target.aligned(&alignment);
    let guidance = match &options.guidance {
        Some(dir) => load_guidance_with_tracks(dir, options.tracks.as_deref(), src.vertex_count())?,
        None => Vec::new(),
    };
    if let Some(&(i, j)) =
        options.landmarks.iter().find(|&&(i, j)| i >= src.vertex_count() || j >= tgt_mesh.vertex_count())
    {
        return Err(RegisterError::BadInput(format!(
            "landmark pair ({i}, {j}) out of range: the meshes have {} and {} vertices",
            src.vertex_count(),
            tgt_mesh.vertex_count()
        )));
    }
    let user_ends: Vec<(usize, Vec3)> = options.landmarks.iter().map(|&(i, j)| (i, tgt_mesh.positions[j])).collect();
    let warp_iou = options.tracks.as_deref().and_then(last_frame_iou);
    // The source's vertices where the warp leaves them, when it is used at all.
    let warp_end = match &options.tracks {
        Some(dir) if warp_is_used(options.warp_landmarks, warp_iou, options.warp_min_iou) => {
            last_track(dir, src.vertex_count())?
        }
        _ => None,
    };
    // The views' matches, for their own landmarks or to vote on the warp's.
    let lifted = match &options.views {
        Some(dir) if lift_is_needed(options.lift_landmarks, options.landmark_consensus, warp_end.is_some()) => Some(
            lift_views_folder(dir, &src.positions, &tgt_mesh.positions, options.lift_landmarks, &options.lift, cancel)?,
        ),
        _ => None,
    };
    let chosen = morph_landmarks(
        warp_end.as_deref(),
        lifted.as_ref().map(|l| LiftReading { matches: &l.matches, landmarks: &l.landmarks }),
        &src.positions,
        &tgt_mesh.positions,
        options.warp_landmarks,
        options.landmark_consensus,
    );
    let morph_ends: Vec<(usize, Vec3)> = chosen.all().collect();
    let flow_landmarks = flow_landmarks(options.user_landmarks_in_flow, &user_ends, &morph_ends);
    let landmark_ends: Vec<(usize, Vec3)> = user_ends.iter().chain(&morph_ends).copied().collect();
    let outcome = train_flow_with_landmarks(
        &src.positions,
        &src.faces,
        &tgt_mesh.positions,
        &guidance,
        &flow_landmarks,
        &options.flow,
        &options.flow_device,
        on_progress,
        cancel,
    )?;
    let w = &outcome.weights;
    let mut times = options.trajectory_times.clone();
    times.retain(|t| (0.0..=1.0).contains(t));
    if !times.contains(&1.0) {
        times.push(1.0);
    }
    times.sort_by(f32::total_cmp);
    times.dedup();
    let trajectory = w.trajectory(&src.positions, &times, options.inference_steps_per_unit);
    let flow_only = trajectory.last().cloned().unwrap_or_default();
    let refinement = match &options.refine {
        Some(r) if !outcome.cancelled => refine_mesh(
            &RefineProblem::new(&src.positions, &src.faces, &flow_only, &tgt_mesh.positions, &tgt_mesh.faces)
                .with_landmarks(&landmark_ends),
            r,
            cancel,
        ),
        _ => None,
    };
    let deformed = refinement.as_ref().map_or_else(|| flow_only.clone(), |r| r.positions.clone());
    let (s2t, t2s) =
        correspondence(&deformed, &tgt_mesh.positions).ok_or_else(|| RegisterError::BadInput("empty shapes".into()))?;

    let original_from_aligned = target.original_from_aligned(&alignment);
    let to_original =
        |pts: &[Vec3]| -> Vec<Vec3> { pts.iter().map(|&p| original_from_aligned.transform_point3(p)).collect() };
    // Every file this writes is in the input files' own vertex order (welding is internal): line
    // i of s2t.txt and vertex i of registered.obj are the source file's vertex i.
    // The results carry the source's UVs but not its texture image.
    let src_order = source.loaded.file_order.as_ref();
    let in_file_order = |name: String, pts: &[Vec3]| -> Mesh {
        Mesh { texture: None, ..source.loaded.with_positions(&name, &to_original(pts)) }
    };
    let registered = in_file_order(format!("{}_registered", source.loaded.mesh.name), &deformed);
    w.save(&out.join("flow.safetensors"), &out.join("flow.json")).map_err(|e| file_err(out, e))?;
    save_mesh(&registered, &out.join("registered.obj")).map_err(|e| file_err(out, e))?;
    save_ply(&registered, &out.join("registered.ply"), PlyEncoding::BinaryLittleEndian)
        .map_err(|e| file_err(out, e))?;
    if refinement.is_some() {
        let flow_mesh = in_file_order(registered.name.clone(), &flow_only);
        save_ply(&flow_mesh, &out.join("flow_result.ply"), PlyEncoding::BinaryLittleEndian)
            .map_err(|e| file_err(out, e))?;
    }
    let tgt_order = target.loaded.file_order.as_ref();
    write_map(&out.join("s2t.txt"), &crate::geometry::map_in_file_order(&s2t, src_order, tgt_order))?;
    write_map(&out.join("t2s.txt"), &crate::geometry::map_in_file_order(&t2s, tgt_order, src_order))?;
    // The flow's own maps beside the refined ones, so a benchmark can tell what the refinement's
    // pull to the nearest surface did to the flow's correspondence.
    if refinement.is_some()
        && let Some((s2t_flow, t2s_flow)) = correspondence(&flow_only, &tgt_mesh.positions)
    {
        write_map(&out.join("s2t_flow.txt"), &crate::geometry::map_in_file_order(&s2t_flow, src_order, tgt_order))?;
        write_map(&out.join("t2s_flow.txt"), &crate::geometry::map_in_file_order(&t2s_flow, tgt_order, src_order))?;
    }
    // The lifted matches' own map, so a benchmark can score what the views alone know.
    if let Some(map) = lifted.as_ref().and_then(|l| l.map.as_ref()) {
        write_map(&out.join("s2t_lift.txt"), &crate::geometry::map_in_file_order(map, src_order, tgt_order))?;
    }
    // The splat warp's own map (each source vertex to the target vertex nearest where the warp
    // leaves it), so a benchmark can score what the splats alone know.
    if let Some(end) = &warp_end
        && let Some(index) = PointIndex::new(&tgt_mesh.positions)
    {
        let map: Vec<usize> = index.nearest_all(end).into_iter().map(|(i, _)| i).collect();
        write_map(&out.join("s2t_warp.txt"), &crate::geometry::map_in_file_order(&map, src_order, tgt_order))?;
    }
    // Which of its lines are matches (1) and which were filled in from them (0).
    if let Some(l) = lifted.as_ref().filter(|l| l.map.is_some()) {
        write_map(
            &out.join("s2t_lift_matched.txt"),
            &crate::geometry::map_in_file_order(&l.matched_mask, src_order, None),
        )?;
    }
    for (t, pts) in times.iter().zip(&trajectory) {
        let m = Mesh { uvs: None, texture: None, ..in_file_order(format!("s{t:.3}"), pts) };
        save_ply(
            &m,
            &out.join(format!("trajectory_s{:03}.ply", (t * 100.0).round() as u32)),
            PlyEncoding::BinaryLittleEndian,
        )
        .map_err(|e| file_err(out, e))?;
    }
    let last = outcome.history.last().copied().unwrap_or_default();
    let report = RegisterReport {
        format: REGISTER_FORMAT.into(),
        written_by: None,
        source: source.loaded.path.clone(),
        target: target.loaded.path.clone(),
        source_welded: source.loaded.report.was_welded(),
        source_vertices: src.vertex_count(),
        file_vertices: Some(FileVertexCounts {
            source: src_order.map_or(src.vertex_count(), |o| o.file_vertices()),
            target: tgt_order.map_or(tgt_mesh.vertex_count(), |o| o.file_vertices()),
        }),
        vertex_order: Some("the input files' own (welded vertices written once per file vertex)".into()),
        original_from_aligned: RegisterReport::matrix_rows(original_from_aligned),
        alignment,
        settings: options.flow,
        run: Some(RegisterFigures {
            guidance_clouds: guidance.len(),
            guidance_tracks: guidance.iter().filter(|g| g.track.is_some()).count(),
            landmarks: options.landmarks.len(),
            user_landmarks_in_flow: options.user_landmarks_in_flow,
            warp_landmarks: chosen.warp.len(),
            warp_last_frame_iou: warp_iou,
            lift_landmarks: chosen.lifted.len(),
            consensus: chosen.consensus,
            lift_matched: lifted.as_ref().map(|l| l.matched_mask.iter().sum()),
            guidance_times: guidance.iter().map(|g| g.time).collect(),
            steps_done: outcome.history.len(),
            cancelled: outcome.cancelled,
            seconds: outcome.seconds,
            flow_device: outcome.device.clone(),
            last,
            end_time: w.end_time,
            refinement: refinement.as_ref().map(|r| RefinementFigures {
                settings: options.refine,
                chamfer_before: r.chamfer_before,
                chamfer_after: r.chamfer_after,
                iterations: r.iterations,
                extremities: r.extremities.as_ref().map(|x| ExtremityFigures::of(x, src_order, tgt_order)),
            }),
            trajectory_times: times.clone(),
            frames: "registered.* and trajectory_*.ply are in the target's original frame".into(),
        }),
    };
    report.write(&out.join("report.json"))?;
    Ok(RegisterResult { outcome, deformed, source_to_target: s2t, target_to_source: t2s, flow_only, refinement })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn matched(target: Vec3) -> Option<lift::LiftedMatch> {
        Some(lift::LiftedMatch { target, views_seeing: 4, views_agreeing: 4, spread: 0.0 })
    }

    #[test]
    fn a_consensus_keeps_only_the_vertices_the_warp_and_the_lift_agree_on() {
        // Ten source points on a line; the target is the line moved by 1 in y, and the warp
        // carries every point nearly onto its own moved copy.
        let source: Vec<Vec3> = (0..10).map(|i| Vec3::new(i as f32, 0.0, 0.0)).collect();
        let target: Vec<Vec3> = source.iter().map(|&p| p + Vec3::Y).collect();
        let end: Vec<Vec3> = target.iter().map(|&p| p + Vec3::splat(0.01)).collect();
        // The lift: agrees on 0-4 (within 0.1 of the warp's snapped vertex), names another
        // vertex for 5-7, matched nothing for 8-9.
        let matches: Vec<_> = (0..10)
            .map(|i| match i {
                0..=4 => matched(target[i] + Vec3::new(0.05, 0.0, 0.0)),
                5..=7 => matched(target[(i + 3) % 10]),
                _ => None,
            })
            .collect();
        let (agreeing, pairs) = consensus_pairs(&end, &matches, &source, &target, 0.1, 100);
        assert_eq!(agreeing, 5);
        let mut kept: Vec<usize> = pairs.iter().map(|p| p.0).collect();
        kept.sort();
        assert_eq!(kept, vec![0, 1, 2, 3, 4]);
        for &(i, q) in &pairs {
            assert_eq!(q, target[i], "vertex {i} goes to the warp's snapped target vertex");
        }
        // A count below the agreeing ones spreads them; a tighter tolerance keeps fewer.
        assert_eq!(consensus_pairs(&end, &matches, &source, &target, 0.1, 2).1.len(), 2);
        assert_eq!(consensus_pairs(&end, &matches, &source, &target, 0.01, 100).0, 0);
        // Readings of another mesh give nothing rather than a wrong pairing.
        assert_eq!(consensus_pairs(&end[..5], &matches, &source, &target, 0.1, 100).0, 0);

        // The rule the CLI and the app share: without a consensus both readings' landmarks go
        // in; with one, only the agreeing warp pairs (the lift votes); with one reading missing,
        // the other's own.
        let lifted_own = vec![(9, target[2])];
        let lift = Some(LiftReading { matches: &matches, landmarks: &lifted_own });
        let both = morph_landmarks(Some(&end), lift, &source, &target, 100, 0.0);
        assert_eq!((both.warp.len(), both.lifted, both.consensus), (10, lifted_own.clone(), None));
        let voted = morph_landmarks(Some(&end), lift, &source, &target, 100, 0.1);
        assert_eq!(voted.warp.len(), 5);
        assert!(voted.lifted.is_empty());
        assert_eq!(voted.consensus, Some(ConsensusFigures { tolerance: 0.1, agreeing: 5, landmarks: 5 }));
        assert_eq!(voted.all().count(), 5);
        let warp_only = morph_landmarks(Some(&end), None, &source, &target, 100, 0.1);
        assert_eq!((warp_only.warp.len(), warp_only.consensus), (10, None));
        let gated = morph_landmarks(None, lift, &source, &target, 100, 0.1);
        assert_eq!((gated.warp.len(), gated.lifted), (0, lifted_own));
    }

    /// The report names matched vertices as `s2t.txt` does: by the input file's own indices.
    #[test]
    fn matched_extremities_are_written_with_the_files_vertex_indices() {
        let m = crate::pipeline::refine::ExtremityMatches {
            source_extremities: 3,
            target_extremities: 2,
            anchors: vec![(0, 0)],
            matched: vec![(1, 1, 0.05), (2, 0, 0.1)],
        };
        // The source file repeated its vertex 1 as 2, so welded 1 is file 1 and welded 2 file 3.
        let source_order = crate::geometry::FileOrder {
            welded_of: vec![0, 1, 1, 2],
            first_file_vertex: vec![0, 1, 3],
            file: Mesh::default(),
        };
        let figures = ExtremityFigures::of(&m, Some(&source_order), None);
        assert_eq!(figures.matched, [[1, 1], [3, 0]]);
        assert_eq!((figures.source_extremities, figures.target_extremities, figures.anchors), (3, 2, 1));
        assert_eq!(ExtremityFigures::of(&m, None, None).matched, [[1, 1], [2, 0]]);
    }
}

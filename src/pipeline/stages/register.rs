//! Stages 4 and 5 as a run folder holds them (`register/`): the flow guided by the splats'
//! clouds (and by the views' lifted matches when asked), then its refinement onto the target,
//! through [`crate::pipeline::register::register`], which writes the result files.

use super::{
    Advance, FLOW, FolderStage, Progress, RunInputs, SPLATS, StageInfo, VIEWS, json_bytes, key_of, recorded, text,
};
use crate::geometry::Mesh;
use crate::pipeline::device::DeviceChoice;
use crate::pipeline::flow::gpu::FlowDevice;
use crate::pipeline::flow::weights::FlowWeights;
use crate::pipeline::flow::{FlowSettings, GuidanceCloud, TrainOutcome, TrainProgress, train_flow_with_landmarks};
use crate::pipeline::morph::lift::{LiftSettings, lift_from_views};
use crate::pipeline::refine::{RefineOutcome, RefineProblem, RefineSettings, refine_mesh};
use crate::pipeline::register::{
    DEFAULT_LANDMARK_CONSENSUS, DEFAULT_WARP_LANDMARKS, DEFAULT_WARP_MIN_IOU, LiftReading, MorphLandmarks,
    RegisterOptions, RegisterReport, landmark_pairs, lift_is_needed, morph_landmarks, register, warp_is_used,
};
use crate::pipeline::views::ViewsResult;
use glam::Vec3;
use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;

/// The flow-and-refinement stage with its settings.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default)]
pub struct FlowAndRefine {
    pub flow: FlowSettings,
    pub refine: RefineSettings,
    /// The user's landmark files (source, target), soft constraints of the refinement, and of
    /// the flow's end with `user_landmarks_in_flow`.
    pub landmarks: Option<[PathBuf; 2]>,
    /// The user's landmarks hold the flow's end too (off: the refinement alone takes them; see
    /// [`RegisterOptions::user_landmarks_in_flow`]). A record without it was made when they
    /// did, so it reads as on, and it enters the key only off and with landmarks, so folders
    /// made before it stay current.
    #[serde(default = "crate::pipeline::register::made_before_the_choice")]
    pub user_landmarks_in_flow: bool,
    pub warp_landmarks: usize,
    pub warp_min_iou: f32,
    /// Source vertices whose match lifted from the views' 2-D flows becomes a soft landmark of
    /// the flow and refinement (0: off), and how matches are lifted.
    pub lift_landmarks: usize,
    pub lift: LiftSettings,
    /// Take the warp's landmarks only where the views' lifted matches agree with them within
    /// this distance (unit-sphere units; see [`RegisterOptions::landmark_consensus`]). 0 (off)
    /// is left out of the record and the key, and a record without it reads as 0, what it was
    /// made with, so folders made before it stay current.
    #[serde(skip_serializing_if = "is_zero", default)]
    pub landmark_consensus: f32,
    /// Where the flow trains (not in the key: the devices agree within float rounding).
    pub device: DeviceChoice,
}

fn is_zero(x: &f32) -> bool {
    *x == 0.0
}

impl Default for FlowAndRefine {
    /// A run's flow: 800 steps (the paper's 4000 take half an hour on 2 cores; `RunSettings::
    /// paper`) with the learning rate decayed once half-way, otherwise the flow's defaults; the
    /// refinement and the landmarks as [`FlowAndRefine::with_flow`] takes them.
    fn default() -> Self {
        let steps = 800;
        FlowAndRefine::with_flow(FlowSettings {
            steps,
            decay_every: FlowSettings::half_way_decay(steps),
            ..Default::default()
        })
    }
}

impl FlowAndRefine {
    /// The flow-and-refinement stage as the app and `srif run` take it by default: no landmark
    /// files, the splat warp's landmarks at their defaults where the views' matches agree with
    /// them, no lifted landmarks of their own.
    pub fn with_flow(flow: FlowSettings) -> FlowAndRefine {
        FlowAndRefine {
            flow,
            refine: RefineSettings::default(),
            landmarks: None,
            user_landmarks_in_flow: false,
            warp_landmarks: DEFAULT_WARP_LANDMARKS,
            warp_min_iou: DEFAULT_WARP_MIN_IOU,
            lift_landmarks: 0,
            lift: LiftSettings::default(),
            landmark_consensus: DEFAULT_LANDMARK_CONSENSUS,
            device: DeviceChoice::default(),
        }
    }

    /// The landmarks this stage takes from the morph, by the rule `srif run` and `srif register`
    /// follow ([`morph_landmarks`]): the splat warp's end correspondence (`warp_end`: the
    /// source's vertices as the warp leaves them, views frame; unused when off or when the fit's
    /// last frame fell under `warp_min_iou`), and the matches lifted from `views` when lifted
    /// landmarks or the consensus ask for them (seconds: every view's 2-D flow). `source` and
    /// `target` in the views' frame. None: cancelled.
    pub fn morph_landmarks(
        &self,
        warp_end: Option<&[Vec3]>,
        last_frame_iou: Option<f32>,
        views: Option<&ViewsResult>,
        source: &[Vec3],
        target: &[Vec3],
        cancel: &AtomicBool,
    ) -> Option<MorphLandmarks> {
        let used = warp_is_used(self.warp_landmarks, last_frame_iou, self.warp_min_iou);
        let end = warp_end.filter(|e| used && e.len() == source.len());
        let lift = match views {
            Some(v) if lift_is_needed(self.lift_landmarks, self.landmark_consensus, end.is_some()) => {
                Some(lift_from_views(v, source, target, self.lift_landmarks, &self.lift, cancel)?)
            }
            _ => None,
        };
        Some(morph_landmarks(
            end,
            lift.as_ref().map(|l| LiftReading { matches: &l.matches, landmarks: &l.landmarks }),
            source,
            target,
            self.warp_landmarks,
            self.landmark_consensus,
        ))
    }

    /// Stage 4's work on shapes in memory (source normalised, target aligned, both in the views'
    /// frame): the flow trained through the guidance clouds, held to the morph's landmarks and,
    /// with `user_landmarks_in_flow`, the user's. What the app's
    /// flow slot runs on `device` (resolved from [`FlowAndRefine::device`] by the caller, which
    /// may share its own GPU), streaming its progress and network snapshots.
    #[allow(clippy::too_many_arguments)]
    pub fn train(
        &self,
        device: &FlowDevice,
        source: &Mesh,
        target: &[Vec3],
        guidance: &[GuidanceCloud],
        user_landmarks: &[(usize, Vec3)],
        morph_landmarks: &[(usize, Vec3)],
        on_progress: &mut dyn FnMut(&TrainProgress, Option<&FlowWeights>),
        cancel: &AtomicBool,
    ) -> Result<TrainOutcome, String> {
        train_flow_with_landmarks(
            &source.positions,
            &source.faces,
            target,
            guidance,
            &crate::pipeline::register::flow_landmarks(self.user_landmarks_in_flow, user_landmarks, morph_landmarks),
            &self.flow,
            device,
            on_progress,
            cancel,
        )
        .map_err(text)
    }

    /// Stage 5's work: the flow's `end` state of the source (`rest`, `faces`) refined onto the
    /// aligned target with this stage's refinement, held to the same landmarks. None: shapes too
    /// small to refine.
    pub(crate) fn refine_end(
        &self,
        rest: &[Vec3],
        faces: &[[u32; 3]],
        end: &[Vec3],
        target: &Mesh,
        landmarks: &[(usize, Vec3)],
        cancel: &AtomicBool,
    ) -> Option<RefineOutcome> {
        let problem = RefineProblem::new(rest, faces, end, &target.positions, &target.faces).with_landmarks(landmarks);
        refine_mesh(&problem, &self.refine, cancel)
    }
}

/// The flow's key: the splats' key, the flow's and the refinement's settings, the user's
/// landmark files' bytes, the warp-landmark settings, and the lift's (`lift_landmarks` with the
/// lift's settings) and the consensus's when each is on.
fn register_key(
    splats_key: &str,
    flow: &FlowSettings,
    refine: &RefineSettings,
    landmark_bytes: &[u8],
    warp_landmarks: usize,
    warp_min_iou: f32,
    lift_landmarks: usize,
    lift: &LiftSettings,
    landmark_consensus: f32,
) -> String {
    let flow_bytes = json_bytes(&FlowSettings { preview_every: 0, ..*flow });
    let refine_bytes = json_bytes(refine);
    let (warp, iou) = (warp_landmarks.to_le_bytes(), warp_min_iou.to_le_bytes());
    let mut parts: Vec<&[u8]> = vec![
        b"register",
        splats_key.as_bytes(),
        // How often a viewer is handed a snapshot changes nothing the flow computes.
        &flow_bytes,
        &refine_bytes,
        landmark_bytes,
        &warp,
        &iou,
    ];
    // Lifted landmarks and the consensus enter the key only when on (not even as an empty part:
    // every part is hashed with its length), so folders made before them stay current. The
    // lift's settings shape the consensus's votes too, so they go in with it.
    let lift_bytes = (lift_landmarks > 0)
        .then(|| [b"lift".to_vec(), lift_landmarks.to_le_bytes().to_vec(), json_bytes(lift)].concat());
    let consensus_bytes = (landmark_consensus > 0.0)
        .then(|| [b"consensus".to_vec(), landmark_consensus.to_le_bytes().to_vec(), json_bytes(lift)].concat());
    parts.extend(lift_bytes.iter().chain(&consensus_bytes).map(Vec::as_slice));
    key_of(&parts)
}

impl FolderStage for FlowAndRefine {
    fn info(&self) -> StageInfo {
        FLOW
    }
    fn settings(&self) -> serde_json::Value {
        recorded(self)
    }
    fn key(&self, _inputs: &RunInputs, before: &str) -> Result<String, String> {
        let read = |p: &Path| std::fs::read(p).map_err(|e| format!("{}: {e}", p.display()));
        let landmark_bytes = match &self.landmarks {
            // Where the user's landmarks act is part of what they do; said only when they are
            // kept out of the flow, so folders made before the choice keep their keys.
            Some([a, b]) => {
                let only_refine: &[u8] = if self.user_landmarks_in_flow { b"" } else { b"\n--refinement only" };
                [read(a)?, b"\n--\n".to_vec(), read(b)?, only_refine.to_vec()].concat()
            }
            None => Vec::new(),
        };
        Ok(register_key(
            before,
            &self.flow,
            &self.refine,
            &landmark_bytes,
            self.warp_landmarks,
            self.warp_min_iou,
            self.lift_landmarks,
            &self.lift,
            self.landmark_consensus,
        ))
    }
    fn read_back(&self, _inputs: &RunInputs, dir: &Path) -> Result<serde_json::Value, String> {
        let report = RegisterReport::read(&dir.join("report.json")).map_err(text)?;
        crate::geometry::io::load_mesh(&dir.join("registered.ply"), &Default::default()).map_err(text)?;
        crate::pipeline::flow::weights::FlowWeights::load(&dir.join("flow.safetensors")).map_err(text)?;
        let figures = report.run.ok_or("the registration report has no figures")?;
        Ok(serde_json::json!({
            "final": figures.last,
            "refinement": figures.refinement,
            "guidance_clouds": figures.guidance_clouds,
        }))
    }
    fn run(
        &self,
        inputs: &RunInputs,
        dir: &Path,
        progress: Progress,
        cancel: &AtomicBool,
    ) -> Result<serde_json::Value, String> {
        let src = crate::pipeline::inputs::load_shape(&inputs.source, inputs.weld)?;
        let tgt = crate::pipeline::inputs::load_shape(&inputs.target, inputs.weld)?;
        let landmarks = match &self.landmarks {
            Some([a, b]) => landmark_pairs(&src, &tgt, a, b).map_err(text)?,
            None => Vec::new(),
        };
        let splats_dir = inputs.folder(&SPLATS);
        let choice = FlowDevice::choice_for(self.device, &self.flow);
        let flow_device = FlowDevice::resolve(choice, crate::render::GpuContext::headless).map_err(text)?;
        let options = RegisterOptions {
            flow: self.flow,
            flow_device,
            guidance: Some(splats_dir.join("guidance")),
            tracks: Some(splats_dir.join("tracks")),
            alignment: inputs.alignment,
            refine: Some(self.refine),
            landmarks,
            user_landmarks_in_flow: self.user_landmarks_in_flow,
            warp_landmarks: self.warp_landmarks,
            warp_min_iou: self.warp_min_iou,
            views: Some(inputs.folder(&VIEWS)),
            lift_landmarks: self.lift_landmarks,
            lift: self.lift,
            landmark_consensus: self.landmark_consensus,
            ..Default::default()
        };
        let total = self.flow.steps as u64;
        let r = register(
            &src,
            &tgt,
            &options,
            dir,
            &mut |p, _| progress(Advance { unit: "steps", done: p.step as u64, total, message: None }),
            cancel,
        )
        .map_err(text)?;
        let last = r.outcome.history.last().copied().unwrap_or_default();
        Ok(serde_json::json!({
            "final": {
                "total": last.total,
                "chamfer_target": last.chamfer_target,
                "chamfer_intermediate": last.chamfer_intermediate,
            },
            "refinement": r.refinement.as_ref().map(|x| serde_json::json!({
                "chamfer_before": x.chamfer_before,
                "chamfer_after": x.chamfer_after,
                // null when the matching did not run.
                "extremities": x.extremities.as_ref().map(|e| serde_json::json!({
                    "anchors": e.anchors.len(),
                    "matched": e.matched.len(),
                })),
            })),
        }))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_register_key_follows_what_the_flow_computes_not_how_often_a_viewer_looks() {
        let flow = FlowSettings::default();
        let lift = LiftSettings::default();
        let key =
            |f: &FlowSettings| register_key("splats", f, &RefineSettings::default(), b"", 200, 0.85, 0, &lift, 0.0);
        assert_eq!(key(&flow), key(&FlowSettings { preview_every: 0, ..flow }));
        assert_ne!(key(&flow), key(&FlowSettings { steps: flow.steps + 1, ..flow }));
        // The consensus keys the folder only when on.
        let with = |c: f32| register_key("splats", &flow, &RefineSettings::default(), b"", 200, 0.85, 0, &lift, c);
        assert_eq!(with(0.0), key(&flow));
        assert_ne!(with(0.05), with(0.0));
        assert_ne!(with(0.05), with(0.1));
    }

    #[test]
    fn a_flow_record_without_the_consensus_reads_as_made_without_it() {
        let today = FlowAndRefine::default();
        assert_eq!(today.landmark_consensus, DEFAULT_LANDMARK_CONSENSUS);
        let record = serde_json::to_value(&today).expect("json");
        assert_eq!(serde_json::from_value::<FlowAndRefine>(record.clone()).expect("read"), today);
        // A record from before the consensus has no such field: off, as it was made.
        let mut before = record;
        before.as_object_mut().expect("an object").remove("landmark_consensus");
        let read: FlowAndRefine = serde_json::from_value(before).expect("read");
        assert_eq!(read, FlowAndRefine { landmark_consensus: 0.0, ..today.clone() });
        // Off is left out of the record, so such a folder's record stays what it was.
        let off = serde_json::to_value(FlowAndRefine { landmark_consensus: 0.0, ..today }).expect("json");
        assert!(off.get("landmark_consensus").is_none());
    }

    /// The user's landmarks act in the refinement alone by default; a record from before the
    /// choice (they held the flow too) reads as made, and its key stays; the choice keys a
    /// folder only where there are landmarks for it to act on.
    #[test]
    fn the_user_landmarks_in_the_flow_read_as_made_and_key_only_with_landmarks() {
        let today = FlowAndRefine::default();
        assert!(!today.user_landmarks_in_flow);
        let mut before = serde_json::to_value(&today).expect("json");
        before.as_object_mut().expect("an object").remove("user_landmarks_in_flow");
        let read: FlowAndRefine = serde_json::from_value(before).expect("read");
        assert!(read.user_landmarks_in_flow, "a record from before the choice had them in the flow");

        let dir = tempfile::tempdir().expect("a folder");
        let (a, b) = (dir.path().join("a.vts"), dir.path().join("b.vts"));
        std::fs::write(&a, "0\n").and_then(|_| std::fs::write(&b, "1\n")).expect("written");
        let inputs = RunInputs {
            source: "s".into(),
            target: "t".into(),
            source_bytes: Vec::new(),
            target_bytes: Vec::new(),
            alignment: Default::default(),
            weld: true,
            out: dir.path().into(),
        };
        let key = |landmarks: Option<[PathBuf; 2]>, in_flow: bool| {
            FlowAndRefine { landmarks, user_landmarks_in_flow: in_flow, ..today.clone() }
                .key(&inputs, "splats")
                .expect("a key")
        };
        assert_eq!(key(None, true), key(None, false), "no landmarks: nothing for the choice to change");
        let files = Some([a, b]);
        assert_ne!(key(files.clone(), true), key(files.clone(), false));
        // On, the landmark part is the files' bytes as before the choice existed.
        let before_the_choice = register_key(
            "splats",
            &today.flow,
            &today.refine,
            b"0\n\n--\n1\n",
            today.warp_landmarks,
            today.warp_min_iou,
            today.lift_landmarks,
            &today.lift,
            today.landmark_consensus,
        );
        assert_eq!(key(files, true), before_the_choice);
    }

    #[test]
    fn the_flow_takes_the_users_landmarks_only_when_told() {
        let user = [(1usize, Vec3::X)];
        let morph = [(2usize, Vec3::Y), (3, Vec3::Z)];
        assert_eq!(crate::pipeline::register::flow_landmarks(false, &user, &morph), morph.to_vec());
        assert_eq!(
            crate::pipeline::register::flow_landmarks(true, &user, &morph),
            [user.to_vec(), morph.to_vec()].concat()
        );
    }
}

//! Stage 5 in the app: the flow's end state refined onto the aligned target, as `srif register`
//! runs it (ARAP-ICP on the source mesh by default). Its key is the flow result it corrects, so
//! a new flow makes it stale; its result is kept with the flow's (`FlowStage::refined`), which
//! blends it in over t.

use crate::app::document::{Command, Document};
use crate::app::jobs::JobEnd;
use crate::app::stage::{Accepted, ResultEvent, Stage, StageWork};
use crate::app::stages::flow::{FlowStage, landmarks_hash};
use crate::geometry::Mesh;
use crate::pipeline::refine::RefineOutcome;
use crate::pipeline::stages;
use std::sync::Arc;
use std::sync::mpsc::Sender;

/// Stage 5 keeps no data of its own: see the module comment.
#[derive(Default)]
pub struct RefineStage;

impl Stage for RefineStage {
    type Host = Document;
    /// The flow cache generation it refines, and a hash of the user's landmark pairs, which
    /// constrain the refinement (and not the flow: see
    /// [`FlowKey::landmarks`](crate::app::stages::flow::FlowKey::landmarks)).
    type Key = (u64, u64);
    type Output = Option<RefineOutcome>;
    type Message = ();
    type Progress = ();
    const ID: &'static str = stages::REFINE.id;
    const LABEL: &'static str = stages::REFINE.label;
    const READS: &'static [&'static str] = stages::REFINE.reads;

    fn job_label(_key: &(u64, u64)) -> String {
        "Refining onto the target".into()
    }

    fn current_key(doc: &Document) -> Option<(u64, u64)> {
        // Only a finished flow is refined.
        let flow = doc.slot::<FlowStage>()?;
        (flow.cache.is_some() && flow.finished && flow.running.is_none())
            .then(|| (flow.cache_generation, landmarks_hash(&doc.valid_landmarks())))
    }

    /// A flow trained to the end is refined next when the settings ask for it; a flow restored
    /// from a session brings its refinement with it.
    fn upstream_result(doc: &mut Document, _stage: &'static str, event: ResultEvent) {
        match event {
            ResultEvent::Completed if doc.state.refine_after_flow => doc.queued.push(Command::RunStage(Self::ID)),
            ResultEvent::Completed => {}
            ResultEvent::Restored => {
                let Some(generation) = doc.slot::<FlowStage>().filter(|f| f.is_refined()).map(|f| f.cache_generation)
                else {
                    return;
                };
                // The session's pairs came back with it: the refinement it saved took them.
                let landmarks = landmarks_hash(&doc.valid_landmarks());
                if let Some(slot) = Self::slot_mut(doc) {
                    slot.restore((generation, landmarks), true);
                }
            }
        }
    }

    fn prepare(doc: &Document, _key: &(u64, u64), _events: Sender<()>) -> Result<StageWork<Self>, String> {
        let flow = doc.slot::<FlowStage>();
        let (Some(cache), Some(s), Some(t)) = (flow.and_then(|f| f.cache.clone()), &doc.source, &doc.target) else {
            return Err("the refinement needs a trained flow".into());
        };
        // Only positions and faces go to the worker: textures and attributes are not needed.
        let (rest, faces) = (s.normalized.mesh.positions.clone(), s.normalized.mesh.faces.clone());
        // Only positions and faces of the target too.
        let target = t.aligned(&doc.state.alignment);
        let target = Mesh { positions: target.positions, faces: target.faces, ..Default::default() };
        // The stage the flow was trained as, and its own constraints: the user's pairs, and the
        // splat warp's when it guided it.
        let Some(flow_key) = flow.and_then(|f| f.result_key) else {
            return Err("the refinement needs a trained flow".into());
        };
        let stage = flow_key.stage();
        let mut landmarks = doc.landmark_ends(&target.positions);
        // The morph's landmarks the flow took, or (a restored flow) the same taken anew from
        // inputs gathered only then.
        let known = flow
            .and_then(|f| f.morph_landmarks.clone())
            .ok_or_else(|| doc.morph_landmark_inputs(&stage, flow_key.guidance.is_some(), flow_key.lift.is_some()));
        Ok(Box::new(move |ctl| {
            let from_morph = match known {
                Ok(l) => l,
                Err(morph) => morph.landmarks(&stage, &rest, &target.positions, ctl.cancel_flag()).unwrap_or_default(),
            };
            landmarks.extend(from_morph);
            let end = cache.sample(1.0);
            Ok(stage.refine_end(&rest, &faces, &end, &target, &landmarks, ctl.cancel_flag()))
        }))
    }

    fn accept(doc: &mut Document, key: &(u64, u64), output: Option<RefineOutcome>, _end: &JobEnd) -> Accepted {
        match output {
            Some(r) if !r.cancelled => {
                // The extremity matching's second pass, when it ran, is part of the figures.
                let extremities =
                    r.extremities.as_ref().map_or(String::new(), |x| format!("; extremities: {}", x.describe()));
                let message = format!(
                    "refinement: Chamfer {:.5} -> {:.5} in {} iterations{extremities}",
                    r.chamfer_before, r.chamfer_after, r.iterations
                );
                let Some(flow) = doc.slot_mut::<FlowStage>() else { return Accepted::Discarded };
                flow.data.refine_report = Some((r.chamfer_before, r.chamfer_after, r.iterations));
                flow.data.refine_extremities = r.extremities;
                flow.data.refined = Some((key.0, Arc::new(r.positions)));
                doc.info(message);
                doc.shown_pose = None;
                Accepted::Complete
            }
            Some(_) => {
                doc.info("refinement: cancelled");
                Accepted::Discarded
            }
            None => {
                doc.error("refinement: the shapes are too small to refine");
                Accepted::Discarded
            }
        }
    }
}

//! Stage 5 in the app: the flow's end state refined onto the aligned target, as `srif register`
//! runs it (ARAP-ICP on the source mesh by default). Its key is the flow result it corrects, so
//! a new flow makes it stale; its result is kept with the flow's (`FlowStage::refined`), which
//! blends it in over t.

use crate::app::document::Document;
use crate::app::jobs::JobEnd;
use crate::app::stage::{Accepted, Stage, StageSlot, StageWork};
use crate::geometry::Mesh;
use crate::pipeline::refine::{RefineOutcome, RefineSettings, refine_mesh_with_landmarks};
use std::sync::Arc;
use std::sync::mpsc::Sender;

/// Stage 5 keeps no data of its own: see the module comment.
#[derive(Default)]
pub struct RefineStage;

impl Stage for RefineStage {
    /// The flow cache generation it refines.
    type Key = u64;
    type Output = Option<RefineOutcome>;
    type Message = ();
    type Progress = ();
    const ID: &'static str = "refine";
    const LABEL: &'static str = "5 Refine";

    fn job_label(_key: &u64) -> String {
        "Refining onto the target".into()
    }

    fn current_key(doc: &Document) -> Option<u64> {
        // Only a finished flow is refined.
        (doc.flow.cache.is_some() && doc.flow.finished && doc.flow.running.is_none())
            .then_some(doc.flow.cache_generation)
    }
    fn slot(doc: &Document) -> Option<&StageSlot<Self>> {
        Some(&doc.refine)
    }
    fn slot_mut(doc: &mut Document) -> Option<&mut StageSlot<Self>> {
        Some(&mut doc.refine)
    }

    fn prepare(doc: &Document, _key: &u64, _events: Sender<()>) -> Result<StageWork<Self>, String> {
        let (Some(cache), Some(s), Some(t)) = (doc.flow.cache.clone(), &doc.source, &doc.target) else {
            return Err("the refinement needs a trained flow".into());
        };
        // Only positions and faces go to the worker: textures and attributes are not needed.
        let (rest, faces) = (s.normalized.mesh.positions.clone(), s.normalized.mesh.faces.clone());
        let Mesh { positions: target_positions, faces: target_faces, .. } = t.aligned(&doc.state.alignment);
        // The flow's own constraints: the user's pairs, and the splat warp's when it guided it.
        let mut landmarks = doc.landmark_ends(&target_positions);
        if doc.flow.result_key.is_some_and(|k| k.guidance.is_some()) {
            landmarks.extend(doc.warp_landmark_ends(&target_positions));
        }
        Ok(Box::new(move |ctl| {
            let end = cache.sample(1.0);
            Ok(refine_mesh_with_landmarks(
                &rest,
                &faces,
                &end,
                &target_positions,
                &target_faces,
                &landmarks,
                &RefineSettings::default(),
                ctl.cancel_flag(),
            ))
        }))
    }

    fn accept(doc: &mut Document, key: &u64, output: Option<RefineOutcome>, _end: &JobEnd) -> Accepted {
        match output {
            Some(r) if !r.cancelled => {
                doc.flow.data.refine_report = Some((r.chamfer_before, r.chamfer_after, r.iterations));
                doc.info(format!(
                    "refinement: Chamfer {:.5} -> {:.5} in {} iterations",
                    r.chamfer_before, r.chamfer_after, r.iterations
                ));
                doc.flow.data.refined = Some((*key, Arc::new(r.positions)));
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

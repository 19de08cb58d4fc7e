//! The source as shown at the timeline's t: sampled from the flow's trajectory cache (cubic
//! Hermite, a few multiply-adds per vertex) whenever t or the flow changes, then replaced by an
//! exact integration on a worker once t has rested for a moment.

use super::document::Document;
use super::jobs::{JobRunner, completion};
use super::stages::flow::FlowStage;

impl Document {
    fn set_shown(&mut self, positions: Option<Vec<glam::Vec3>>) {
        self.shown_source = positions;
        self.pose_generation += 1;
    }

    /// Deform the shown source to the timeline's t when the cache or t changed.
    pub(crate) fn update_pose(&mut self) {
        let flow = self.slot::<FlowStage>();
        let (Some(flow), Some(cache), Some(s)) = (flow, flow.and_then(|f| f.cache.clone()), self.source.as_ref())
        else {
            if self.shown_source.is_some() {
                self.set_shown(None);
            }
            self.shown_pose = None;
            return;
        };
        if cache.vertex_count() != s.normalized.mesh.vertex_count() {
            // A flow trained on another source: nothing of it can be shown on this one.
            if self.shown_source.is_some() {
                self.set_shown(None);
            }
            self.shown_pose = None;
            return;
        }
        let pose = (flow.cache_generation, s.generation, self.state.timeline.t, flow.is_refined());
        if self.shown_pose == Some(pose) {
            return;
        }
        let t = self.state.timeline.t;
        let mut positions = cache.sample(t);
        if let Some(offset) = flow.refinement_offset() {
            for (p, d) in positions.iter_mut().zip(offset) {
                *p += t * d;
            }
        }
        self.set_shown(Some(positions));
        self.shown_pose = Some(pose);
        self.exact_pose = None;
        self.pose_changed_at = std::time::Instant::now();
    }

    /// Once t has rested (not playing, not training, 150 ms without a change), integrate the
    /// flow exactly to t on a worker and show that instead of the cache's interpolation.
    /// Returns how long to wait before asking again, when it is still waiting.
    pub(crate) fn refine_pose_when_idle(&mut self, jobs: &mut JobRunner<Document>) -> Option<std::time::Duration> {
        let pose = self.shown_pose?;
        if self.exact_pose == Some(pose)
            || self.exact_running
            || self.state.timeline.playing
            || self.slot::<FlowStage>().is_none_or(|f| f.running.is_some())
        {
            return None;
        }
        let rest = std::time::Duration::from_millis(150);
        if self.pose_changed_at.elapsed() < rest {
            return Some(rest);
        }
        let flow = self.slot::<FlowStage>()?;
        let (Some(w), Some(s)) = (flow.weights.clone(), &self.source) else { return None };
        let points = s.normalized.mesh.positions.clone();
        let offset = flow.refinement_offset();
        let t = pose.2;
        self.exact_running = true;
        self.spawn(jobs, "Exact pose", move |_| {
            let mut positions = w.deform(&points, t, 32);
            if let Some(off) = offset {
                for (p, d) in positions.iter_mut().zip(off) {
                    *p += t * d;
                }
            }
            completion(move |doc: &mut Document, _| {
                doc.exact_running = false;
                // Only if the same pose is still shown: t may have moved on meanwhile.
                if doc.shown_pose == Some(pose) && doc.shown_source.as_ref().is_some_and(|p| p.len() == positions.len())
                {
                    doc.set_shown(Some(positions));
                    doc.exact_pose = Some(pose);
                }
            })
        });
        None
    }
}

//! Stage 4 in the app: the flow. Training runs on a worker that streams loss terms and
//! preview snapshots (with a coarse trajectory cache) to the slot, which takes them once per
//! frame; the finished network comes with a full trajectory cache for scrubbing. The flow's
//! data also holds stage 5's refined end state, since that is a correction of this result.

use crate::app::document::Document;
use crate::app::jobs::{JobEnd, JobRunner, completion};
use crate::app::session::{FlowRecord, LoadedSession, SessionSaver};
use crate::app::stage::{Accepted, ResultEvent, Stage, StageSlot, StageWork, announce_result};
use crate::app::stages::splats::SplatsStage;
use crate::app::stages::views::ViewsStage;
use crate::geometry::transform::Alignment;
use crate::pipeline::flow::weights::FlowWeights;
use crate::pipeline::flow::{FlowSettings, TrainProgress};
use crate::pipeline::settings::{self, SettingInfo};
use crate::pipeline::stages;
use crate::pipeline::stages::register::FlowAndRefine;
use crate::pipeline::trajectory::TrajectoryCache;
use std::sync::Arc;
use std::sync::mpsc::Sender;

/// What a flow result was trained from.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FlowKey {
    pub source_generation: u64,
    pub target_generation: u64,
    pub alignment: Alignment,
    pub settings: FlowSettings,
    /// The splat result whose clouds guide the flow (its generation), when stage 3 is current.
    pub guidance: Option<u64>,
    /// A hash of the user's landmark pairs when they hold the flow's end (0: none, or they act
    /// in the refinement alone, as the app's stage takes them: then they are the refinement's
    /// key, and a new pair refines again without training a flow it would not change).
    pub landmarks: u64,
    /// How many lifted landmarks, and the views result (its id) they are lifted from, when
    /// the settings ask for them and the views are current.
    pub lift: Option<(usize, u64)>,
}

impl FlowKey {
    /// The library's flow-and-refinement stage with the settings this key holds (the lift on
    /// when the key has lifted landmarks): what the flow slot trains with and the refinement
    /// slot refines with, as `srif run` does.
    pub fn stage(&self) -> FlowAndRefine {
        FlowAndRefine { lift_landmarks: self.lift.map_or(0, |(n, _)| n), ..FlowAndRefine::with_flow(self.settings) }
    }
}

/// 0 for no pairs, else a hash of the pairs (they change the key of the stages they constrain).
pub(crate) fn landmarks_hash(pairs: &[crate::app::document::LandmarkPair]) -> u64 {
    use std::hash::{Hash, Hasher};
    if pairs.is_empty() {
        return 0;
    }
    let mut h = std::collections::hash_map::DefaultHasher::new();
    pairs.iter().for_each(|p| (p.source, p.target).hash(&mut h));
    h.finish() | 1
}

/// Streamed from the training worker.
pub enum FlowMessage {
    Progress(TrainProgress),
    Preview(Arc<FlowWeights>, Arc<TrajectoryCache>),
}

/// The flow stage's results.
#[derive(Default)]
pub struct FlowStage {
    pub weights: Option<Arc<FlowWeights>>,
    pub cache: Option<Arc<TrajectoryCache>>,
    /// Bumped whenever `cache` changes.
    pub cache_generation: u64,
    /// Total loss per step of the current (or last) run.
    pub losses: Vec<(usize, f32)>,
    /// Stage 5: the flow's end state refined onto the target (normalised, aligned frame), and
    /// the cache generation it was computed from (stale once the flow changes).
    pub refined: Option<(u64, Arc<Vec<glam::Vec3>>)>,
    /// Chamfer before and after, iterations of the last refinement.
    pub refine_report: Option<(f32, f32, usize)>,
    /// What the last refinement's extremity matching found (None: it did not run).
    pub refine_extremities: Option<crate::pipeline::refine::ExtremityMatches>,
    /// The landmarks the shown flow took from the morph (the splat warp's, the lifted ones);
    /// None after a session restore (not saved: a refinement run again takes them anew).
    pub morph_landmarks: Option<Vec<(usize, glam::Vec3)>>,
}

/// A finished run: the network, its trajectory cache, and whether it was cancelled part-way.
pub struct FlowOutput {
    pub weights: FlowWeights,
    pub cache: TrajectoryCache,
    pub cancelled: bool,
    /// The landmarks it took from the morph (the refinement takes the same).
    pub morph_landmarks: Option<Vec<(usize, glam::Vec3)>>,
    /// What trained it: "cpu" or the adapter (the CPU where `auto`'s device failed part-way).
    pub device: String,
}

impl FlowStage {
    fn take(&mut self, weights: FlowWeights, cache: TrajectoryCache) {
        self.weights = Some(Arc::new(weights));
        self.cache = Some(Arc::new(cache));
        self.cache_generation += 1;
    }

    /// The refinement's correction at t = 1 (refined minus the flow's end), when it belongs to
    /// the current flow: the morph blends it in linearly over t, as `srif export` does.
    pub fn refinement_offset(&self) -> Option<Vec<glam::Vec3>> {
        let (generation, refined) = self.refined.as_ref()?;
        let cache = self.cache.as_ref()?;
        if *generation != self.cache_generation || refined.len() != cache.vertex_count() {
            return None;
        }
        Some(refined.iter().zip(cache.sample(1.0)).map(|(r, f)| *r - f).collect())
    }

    /// The end state the correspondences come from: refined when that is current.
    pub(crate) fn end_positions(&self) -> Option<Vec<glam::Vec3>> {
        match &self.refined {
            Some((g, r))
                if *g == self.cache_generation && self.cache.as_ref().is_some_and(|c| c.vertex_count() == r.len()) =>
            {
                Some(r.to_vec())
            }
            _ => self.cache.as_ref().map(|c| c.sample(1.0)),
        }
    }

    /// Changes whenever the shown result does: a new flow cache, or its refinement arriving.
    pub(crate) fn result_generation(&self) -> u64 {
        self.cache_generation * 2 + u64::from(self.is_refined())
    }

    /// Whether the current flow has its refinement.
    pub fn is_refined(&self) -> bool {
        self.refined.as_ref().is_some_and(|(g, _)| *g == self.cache_generation)
    }
}

impl Stage for FlowStage {
    type Host = Document;
    type Key = FlowKey;
    type Output = FlowOutput;
    type Message = FlowMessage;
    type Progress = TrainProgress;
    const ID: &'static str = stages::FLOW.id;
    const LABEL: &'static str = stages::FLOW.label;
    const READS: &'static [&'static str] = stages::FLOW.reads;
    fn settings(doc: &Document) -> Vec<(SettingInfo, f64)> {
        settings::values(&doc.state.flow)
    }
    fn set_setting(doc: &mut Document, name: &str, value: f64) {
        let flow = &mut doc.state.flow;
        settings::set(flow, name, value);
        // The learning rate decays once, half-way, whatever the step count.
        flow.decay_every = FlowSettings::half_way_decay(flow.steps);
    }

    fn job_label(_key: &FlowKey) -> String {
        "Training the flow".into()
    }

    fn current_key(doc: &Document) -> Option<FlowKey> {
        let (s, t) = (doc.source.as_ref()?, doc.target.as_ref()?);
        // Guided by the splats' clouds when they are current.
        let guidance = doc
            .slot::<SplatsStage>()
            .filter(|sp| sp.result.is_some() && sp.current_result_key(SplatsStage::current_key(doc)).is_some())
            .map(|sp| sp.result_id);
        let key = FlowKey {
            source_generation: s.generation,
            target_generation: t.generation,
            alignment: doc.state.alignment,
            settings: doc.state.flow,
            guidance,
            landmarks: 0,
            lift: match doc.state.lift_landmarks {
                0 => None,
                n => doc
                    .slot::<ViewsStage>()
                    .filter(|v| v.result.is_some() && v.current_result_key(ViewsStage::current_key(doc)).is_some())
                    .map(|v| (n, v.generation)),
            },
        };
        let in_flow = key.stage().user_landmarks_in_flow;
        Some(FlowKey { landmarks: if in_flow { landmarks_hash(&doc.valid_landmarks()) } else { 0 }, ..key })
    }

    fn prepare(doc: &Document, key: &FlowKey, tx: Sender<FlowMessage>) -> Result<StageWork<Self>, String> {
        let (Some(s), Some(t)) = (&doc.source, &doc.target) else {
            return Err("the flow needs a source and a target".into());
        };
        let source = s.normalized.mesh.clone();
        let target = t.aligned(&key.alignment).positions;
        let stage = key.stage();
        let device_choice = crate::pipeline::flow::gpu::FlowDevice::choice_for(doc.state.flow_device, &key.settings);
        // The app's own device (eframe's, shared) when the flow is to train on the GPU and that
        // device was made with room for the flow's compute passes; one of the stage's own otherwise.
        let gpu = doc.gpu.clone();
        let landmarks = doc.landmark_ends(&target);
        let morph = doc.morph_landmark_inputs(&stage, key.guidance.is_some(), key.lift.is_some());
        let guidance = if key.guidance.is_some() {
            let mut clouds =
                doc.slot::<SplatsStage>().and_then(|sp| sp.result.as_ref()).map(|r| r.guidance()).unwrap_or_default();
            // Tracks are the splat source's vertices; a source reloaded since has others.
            for c in &mut clouds {
                c.track = c.track.take().filter(|t| t.len() == source.positions.len());
            }
            clouds
        } else {
            Vec::new()
        };
        Ok(Box::new(move |ctl| {
            // The morph's landmarks first (the lift: seconds, every view's 2-D flow), as `srif run`
            // takes them.
            let from_morph =
                morph.landmarks(&stage, &source.positions, &target, ctl.cancel_flag()).ok_or("cancelled")?;
            let mut on_progress = |p: &TrainProgress, preview: Option<&FlowWeights>| {
                ctl.set_progress(p.step as f32 / p.steps.max(1) as f32);
                let _ = tx.send(FlowMessage::Progress(*p));
                if let Some(w) = preview {
                    // A coarse cache is enough to watch the flow take shape.
                    let cache = TrajectoryCache::build(w, &source.positions, 5, 16);
                    let _ = tx.send(FlowMessage::Preview(Arc::new(w.clone()), Arc::new(cache)));
                }
            };
            use crate::pipeline::flow::gpu::{FlowDevice, GpuFlow};
            let gpu = || match gpu.map(|g| g.working_or_new()) {
                Some(Ok(g)) if GpuFlow::can_run_on(&g).is_ok() => Ok(g),
                Some(Err(e)) => Err(e),
                _ => crate::render::GpuContext::headless(),
            };
            let device = FlowDevice::resolve(device_choice, gpu).map_err(|e| e.to_string())?;
            let out = stage.train(
                &device,
                &source,
                &target,
                &guidance,
                &landmarks,
                &from_morph,
                &mut on_progress,
                ctl.cancel_flag(),
            )?;
            let cache = TrajectoryCache::build(&out.weights, &source.positions, 33, 32);
            Ok(FlowOutput {
                weights: out.weights,
                cache,
                cancelled: out.cancelled,
                morph_landmarks: Some(from_morph),
                device: out.device,
            })
        }))
    }

    /// (The refinement, which reads the flow, hears of a complete result and may follow it.)
    fn accept(doc: &mut Document, _key: &FlowKey, output: FlowOutput, _end: &JobEnd) -> Accepted {
        let Some(flow) = doc.slot_mut::<FlowStage>() else { return Accepted::Discarded };
        flow.data.take(output.weights, output.cache);
        flow.data.morph_landmarks = output.morph_landmarks;
        if output.cancelled {
            doc.info("flow: cancelled; showing the network as it was");
            Accepted::Partial
        } else {
            doc.info(format!("flow trained on {}", output.device));
            Accepted::Complete
        }
    }

    /// `flow.safetensors` + `flow.json`, the refined end state (`registered.ply`,
    /// `flow_result.ply`) and `report.json`, as `srif register` writes them, so `srif export`
    /// reads a session folder as a run; record "flow" ([`FlowRecord`]).
    fn session_save(doc: &Document) -> Option<SessionSaver> {
        let flow = doc.slot::<FlowStage>()?;
        let (w, key) = (flow.weights.clone()?, flow.result_key?);
        if flow.running.is_some() {
            return None;
        }
        let finished = flow.finished;
        let (s, t) = (doc.source.as_ref()?, doc.target.as_ref()?);
        let (source_welded, source_vertices) = (s.loaded.report.was_welded(), s.normalized.mesh.vertex_count());
        let original_from_aligned = t.original_from_aligned(&doc.state.alignment);
        let refined = match (&flow.refined, &flow.cache) {
            (Some((_, r)), Some(c)) if flow.is_refined() => {
                Some((r.to_vec(), c.sample(1.0), s.normalized.mesh.faces.clone()))
            }
            _ => None,
        };
        Some(Box::new(move |ctx| {
            let (Some(src), Some(tgt)) = (ctx.source, ctx.target) else { return Ok(None) };
            let dir = ctx.dir;
            w.save(&dir.join("flow.safetensors"), &dir.join("flow.json")).map_err(|e| e.to_string())?;
            let mut record = FlowRecord {
                weights: "flow.safetensors".into(),
                config: "flow.json".into(),
                settings: key.settings,
                alignment: key.alignment,
                source_sha256: src.sha256.clone(),
                target_sha256: tgt.sha256.clone(),
                finished,
                refined: None,
            };
            if let Some((refined, flow_end, faces)) = &refined {
                use crate::geometry::io::{PlyEncoding, save_ply};
                let mesh = |p: &[glam::Vec3]| crate::geometry::Mesh {
                    positions: p.iter().map(|&q| original_from_aligned.transform_point3(q)).collect(),
                    faces: faces.clone(),
                    ..Default::default()
                };
                save_ply(&mesh(refined), &dir.join("registered.ply"), PlyEncoding::BinaryLittleEndian)
                    .map_err(|e| e.to_string())?;
                save_ply(&mesh(flow_end), &dir.join("flow_result.ply"), PlyEncoding::BinaryLittleEndian)
                    .map_err(|e| e.to_string())?;
                record.refined = Some("registered.ply".into());
            }
            let report = crate::pipeline::register::RegisterReport {
                format: crate::pipeline::register::REGISTER_FORMAT.into(),
                written_by: Some("SRIF Studio session".into()),
                source: src.path.clone(),
                target: tgt.path.clone(),
                source_welded,
                source_vertices,
                file_vertices: None,
                vertex_order: None,
                original_from_aligned: crate::pipeline::register::RegisterReport::matrix_rows(original_from_aligned),
                alignment: key.alignment,
                settings: key.settings,
                run: None,
            };
            report.write(&dir.join("report.json")).map_err(|e| e.to_string())?;
            Ok(Some(("flow", serde_json::to_value(&record).map_err(|e| e.to_string())?)))
        }))
    }

    /// The network comes back with its trajectory cache rebuilt (on a worker unless loading
    /// blocks): done if the inputs, alignment and settings it was trained on still hold, stale
    /// otherwise; the refinement with it when the flow is current.
    fn session_restore(doc: &mut Document, jobs: &mut JobRunner<Document>, session: &LoadedSession) {
        let record = match &session.records.flow {
            Some(Ok(r)) => r.clone(),
            None => return,
            Some(Err(e)) => return doc.error(format!("session: flow: {e}; the flow stage must be run again")),
        };
        let weights = match FlowWeights::load(&session.dir.join(&record.weights)) {
            Ok(w) => w,
            Err(e) => return doc.error(format!("session: flow: {e}; the flow stage must be run again")),
        };
        let current = !session.inputs_changed()
            && record.alignment == doc.state.alignment
            && record.settings == doc.state.flow
            && record.finished;
        let mut refined = None;
        if let Some(rel) = &record.refined {
            match crate::geometry::io::load_mesh(&session.dir.join(rel), &crate::geometry::io::LoadOptions::default()) {
                Ok(m) => refined = Some(welded_order(doc, m.mesh.positions)).filter(|_| current),
                Err(e) => doc.error(format!("session: refinement: {e}; stage 5 must be run again")),
            }
        }
        let Some(mut key) = FlowStage::current_key(doc) else { return };
        if !current {
            // A key no input has: the stage shows the flow, marked stale.
            key.source_generation = 0;
            key.settings = record.settings;
            key.alignment = record.alignment;
        }
        let Some(s) = &doc.source else { return };
        let points = s.normalized.mesh.positions.clone();
        let finished = record.finished;
        let build = move || {
            let cache = TrajectoryCache::build(&weights, &points, 33, 32);
            (weights, cache)
        };
        if doc.blocking {
            let (w, cache) = build();
            accept_restored(doc, key, w, cache, finished, refined);
        } else {
            doc.spawn(jobs, "Restoring the flow", move |_| {
                let (w, cache) = build();
                completion(move |doc: &mut Document, _| accept_restored(doc, key, w, cache, finished, refined))
            });
        }
    }

    fn receive(slot: &mut StageSlot<Self>, message: FlowMessage) {
        match message {
            FlowMessage::Progress(p) => {
                slot.data.losses.push((p.step, p.total));
                slot.progress = Some(p);
            }
            FlowMessage::Preview(w, c) => {
                // Previews of a run that was replaced are dropped with it.
                if slot.running.is_some() {
                    slot.data.weights = Some(w);
                    slot.data.cache = Some(c);
                    slot.data.cache_generation += 1;
                }
            }
        }
    }

    fn on_start(slot: &mut StageSlot<Self>) {
        slot.data.losses.clear();
    }

    fn progress_text(p: &TrainProgress) -> Option<String> {
        Some(format!("step {}/{}", p.step, p.steps))
    }
}

/// Positions saved per vertex of the source file (a `srif run` folder's `registered.ply`) as
/// per vertex of the welded source the app holds; anything else as it is.
fn welded_order(doc: &Document, positions: Vec<glam::Vec3>) -> Vec<glam::Vec3> {
    let order = doc.source.as_ref().and_then(|s| s.loaded.file_order.as_ref());
    match order {
        Some(o) if o.file_vertices() == positions.len() && o.first_file_vertex.len() != positions.len() => {
            o.to_welded(&positions)
        }
        _ => positions,
    }
}

fn accept_restored(
    doc: &mut Document,
    key: FlowKey,
    w: FlowWeights,
    cache: TrajectoryCache,
    finished: bool,
    refined: Option<Vec<glam::Vec3>>,
) {
    let aligned_from_original = doc.target.as_ref().map(|t| t.original_from_aligned(&doc.state.alignment).inverse());
    let current = FlowStage::current_key(doc);
    let Some(flow) = doc.slot_mut::<FlowStage>() else { return };
    flow.data.take(w, cache);
    flow.restore(key, true);
    flow.finished = finished;
    if let (Some(refined), Some(aligned_from_original)) = (refined, aligned_from_original) {
        let r: Vec<glam::Vec3> = refined.iter().map(|&p| aligned_from_original.transform_point3(p)).collect();
        if flow.cache.as_ref().is_some_and(|c| c.vertex_count() == r.len()) {
            flow.data.refined = Some((flow.cache_generation, Arc::new(r)));
        }
    }
    let stale = flow.is_stale(current);
    // The refinement takes its restored result from here.
    announce_result(doc, FlowStage::ID, ResultEvent::Restored);
    doc.info(if stale {
        "flow restored from the session (stale: its inputs or settings changed)"
    } else {
        "flow restored from the session"
    });
}

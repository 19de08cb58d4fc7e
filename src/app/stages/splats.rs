//! Stage 3 in the app: dynamic Gaussians fitted to the morph, and a surface cloud per frame.
//! The fit streams progress and model snapshots (the Splats tab shows the model as it learns);
//! the clouds become the flow's guidance. Its key is the morph it was fitted to plus its own
//! settings, so a new morph makes it stale.

use crate::app::document::Document;
use crate::app::jobs::{JobEnd, JobRunner};
use crate::app::session::{LoadedSession, SessionSaver};
use crate::app::stage::{Accepted, Stage, StageSlot, StageWork};
use crate::app::stages::morph::{MorphKey, MorphStage};
use crate::pipeline::settings::{self, SettingInfo};
use crate::pipeline::splats::extract::ExtractSettings;
use crate::pipeline::splats::model::SplatModel;
use crate::pipeline::splats::train::{DeviceChoice, SplatPhase, SplatProgress, SplatSettings};
use crate::pipeline::splats::{SplatsResult, read_splats, write_splats};
use crate::pipeline::stages;
use crate::pipeline::stages::register::FlowAndRefine;
use crate::pipeline::stages::splats::FitSplats;
use std::sync::Arc;
use std::sync::mpsc::Sender;

#[derive(Clone, Debug, PartialEq)]
pub struct SplatsKey {
    pub morph: MorphKey,
    pub settings: SplatSettings,
    /// How the clouds are taken from the fit.
    pub extract: ExtractSettings,
}

impl SplatsKey {
    /// The key of a fit of `morph` at the settings the document holds now.
    fn at_settings_of(doc: &Document, morph: MorphKey) -> SplatsKey {
        SplatsKey { morph, settings: doc.state.splats.clone(), extract: doc.state.splat_extract.clone() }
    }

    /// The library's splat stage with the settings this key holds, fitting on `device`: what
    /// the slot runs, and what keys the session's `splats/` folder as `srif run` keys its own
    /// (the device is not in the key).
    pub fn stage(&self, device: DeviceChoice) -> FitSplats {
        FitSplats { fit: self.settings.clone(), extract: self.extract.clone(), device }
    }
}

pub enum SplatsMessage {
    Progress(SplatProgress),
    Snapshot(Arc<SplatModel>),
}

#[derive(Default)]
pub struct SplatsStage {
    pub result: Option<Arc<SplatsResult>>,
    /// The model as it is while a fit runs.
    pub live: Option<Arc<SplatModel>>,
    /// Bumped with every new result or snapshot.
    pub generation: u64,
    /// (iteration, loss) of the current or last fit.
    pub losses: Vec<(usize, f32)>,
    /// Bumped only when `result` changes (the flow's key follows it).
    pub result_id: u64,
}

impl SplatsStage {
    /// The model to show: the live snapshot while fitting, else the result's.
    pub fn model(&self) -> Option<&SplatModel> {
        self.live.as_deref().or(self.result.as_ref().map(|r| &r.model))
    }
}

impl Stage for SplatsStage {
    type Host = Document;
    type Key = SplatsKey;
    type Output = SplatsResult;
    type Message = SplatsMessage;
    type Progress = SplatProgress;
    const ID: &'static str = stages::SPLATS.id;
    const LABEL: &'static str = stages::SPLATS.label;
    const READS: &'static [&'static str] = stages::SPLATS.reads;
    fn settings(doc: &Document) -> Vec<(SettingInfo, f64)> {
        let mut all = settings::values(&doc.state.splats);
        all.extend(settings::values(&doc.state.splat_extract));
        all
    }
    fn set_setting(doc: &mut Document, name: &str, value: f64) {
        if !settings::set(&mut doc.state.splats, name, value) {
            settings::set(&mut doc.state.splat_extract, name, value);
        }
    }

    fn job_label(_key: &SplatsKey) -> String {
        "Fitting the splats".into()
    }
    fn current_key(doc: &Document) -> Option<SplatsKey> {
        let slot = doc.slot::<MorphStage>()?;
        let morph = slot.current_result_key(MorphStage::current_key(doc)).filter(|_| slot.result.is_some())?;
        Some(SplatsKey::at_settings_of(doc, morph))
    }
    fn prepare(doc: &Document, key: &SplatsKey, tx: Sender<SplatsMessage>) -> Result<StageWork<Self>, String> {
        let morph = doc.slot::<MorphStage>().and_then(|m| m.result.clone()).ok_or("morph the views first")?;
        let source = doc.source.as_ref().ok_or("the splats need the source")?.normalized.mesh.clone();
        let stage = key.stage(doc.state.splat_device);
        // The app's own device (eframe's, shared) when the fit is to rasterise on the GPU and
        // that device was made with room for compute; a device of the stage's own otherwise.
        let gpu = doc.gpu.clone();
        Ok(Box::new(move |ctl| {
            use crate::pipeline::splats::gpu::GpuRasteriser;
            let gpu = || match gpu.map(|g| g.working_or_new()) {
                Some(Ok(g)) if GpuRasteriser::can_run_on(&g).is_ok() => Ok(g),
                Some(Err(e)) => Err(e),
                _ => crate::render::GpuContext::headless(),
            };
            let mut on_progress = |p: &SplatProgress, snapshot: Option<&SplatModel>| {
                let fraction = match p.phase {
                    SplatPhase::Extract => 0.95 + 0.05 * p.iteration as f32 / p.total.max(1) as f32,
                    _ => 0.95 * p.iteration as f32 / p.total.max(1) as f32,
                };
                ctl.set_progress(fraction);
                let _ = tx.send(SplatsMessage::Progress(p.clone()));
                if let Some(m) = snapshot {
                    let _ = tx.send(SplatsMessage::Snapshot(Arc::new(m.clone())));
                }
            };
            stage.fit(&morph, &source.positions, &source.faces, gpu, None, &mut on_progress, ctl.cancel_flag())
        }))
    }
    fn on_start(slot: &mut StageSlot<Self>) {
        slot.data.losses.clear();
    }
    fn receive(slot: &mut StageSlot<Self>, message: SplatsMessage) {
        match message {
            SplatsMessage::Progress(p) => {
                if p.phase != SplatPhase::Extract {
                    slot.data.losses.push((p.iteration, p.loss));
                }
                slot.progress = Some(p);
            }
            SplatsMessage::Snapshot(m) => {
                slot.data.live = Some(m);
                slot.data.generation += 1;
            }
        }
    }
    fn progress_text(p: &SplatProgress) -> Option<String> {
        Some(match p.phase {
            SplatPhase::Extract => format!("clouds: frame {}/{}", p.iteration, p.total),
            phase => format!(
                "{} {}/{} · PSNR {:.1} dB · {} Gaussians",
                if phase == SplatPhase::Warmup { "warm-up" } else { "fit" },
                p.iteration,
                p.total,
                p.psnr,
                p.gaussians
            ),
        })
    }
    fn accept(doc: &mut Document, _key: &SplatsKey, output: SplatsResult, end: &JobEnd) -> Accepted {
        let message = format!(
            "splats: {} Gaussians, mean PSNR {:.1} dB, {} clouds of {} points (fitted on {})",
            output.model.len(),
            output.report.psnr_mean,
            output.clouds.len(),
            output.clouds.first().map_or(0, |c| c.len()),
            output.report.device
        );
        let Some(splats) = doc.slot_mut::<SplatsStage>() else { return Accepted::Discarded };
        splats.data.live = None;
        splats.data.generation += 1;
        if end.cancelled {
            return Accepted::Discarded;
        }
        splats.data.result = Some(Arc::new(output));
        splats.data.result_id += 1;
        doc.info(message);
        Accepted::Complete
    }
    /// `splats/`: the splat folder (the same files `srif splats` writes); record "splats".
    fn session_save(doc: &Document) -> Option<SessionSaver> {
        let splats = doc.slot::<SplatsStage>()?;
        let result = splats.result.clone()?;
        if !splats.finished {
            return None;
        }
        Some(Box::new(move |ctx| {
            write_splats(&result, &ctx.dir.join("splats")).map_err(|e| e.to_string())?;
            Ok(Some(("splats", serde_json::json!("splats"))))
        }))
    }
    fn session_restore(doc: &mut Document, _jobs: &mut JobRunner<Document>, session: &LoadedSession) {
        let Some(rel) = session.records.splats.as_deref() else { return };
        match read_splats(&session.dir.join(rel)) {
            Ok(r) => {
                // Current if the morph came back current and the settings match; stale otherwise.
                let key = SplatsStage::current_key(doc).or_else(|| {
                    let mut stale = SplatsKey::at_settings_of(doc, doc.slot::<MorphStage>()?.result_key.clone()?);
                    // A seed no fit is run with: the key matches no setting, so the fit shows
                    // as stale until it is run again.
                    stale.settings.seed = u64::MAX;
                    Some(stale)
                });
                let Some(splats) = doc.slot_mut::<SplatsStage>() else { return };
                splats.data.result = Some(Arc::new(r));
                splats.data.generation += 1;
                splats.data.result_id += 1;
                if let Some(k) = key {
                    splats.restore(k, true);
                }
                doc.info("splats restored from the session");
            }
            Err(e) => doc.error(format!("session: splats: {e}; stage 3 must be run again")),
        }
    }
}

/// What the morph's landmarks are taken from in the app (a flow or refinement job takes them
/// with it): the splat warp's end and its fit's last-frame IoU when the splats guide the flow,
/// and the views result when the lift or the consensus needs it.
#[derive(Clone, Default)]
pub struct MorphLandmarkInputs {
    warp_end: Option<Arc<Vec<glam::Vec3>>>,
    last_frame_iou: Option<f32>,
    views: Option<Arc<crate::pipeline::views::ViewsResult>>,
}

impl MorphLandmarkInputs {
    /// The landmarks `stage` takes from these, source and aligned target in the views' frame, as
    /// `srif run` takes them ([`FlowAndRefine::morph_landmarks`]). None: cancelled.
    pub fn landmarks(
        &self,
        stage: &FlowAndRefine,
        source: &[glam::Vec3],
        target: &[glam::Vec3],
        cancel: &std::sync::atomic::AtomicBool,
    ) -> Option<Vec<(usize, glam::Vec3)>> {
        let end = self.warp_end.as_deref().map(Vec::as_slice);
        let chosen = stage.morph_landmarks(end, self.last_frame_iou, self.views.as_deref(), source, target, cancel)?;
        Some(chosen.all().collect())
    }
}

impl Document {
    /// The inputs of the morph's landmarks for a flow keyed with `guidance` (the splats current)
    /// and `lift` (lifted landmarks asked for, the views current): the warp's end of the
    /// current splat result, and the views result the lift or `stage`'s consensus reads.
    pub fn morph_landmark_inputs(&self, stage: &FlowAndRefine, guidance: bool, lift: bool) -> MorphLandmarkInputs {
        use crate::app::stages::views::ViewsStage;
        let splats = self.slot::<SplatsStage>().and_then(|s| s.result.as_ref()).filter(|_| guidance);
        let warp_end = splats.and_then(|r| r.tracks.frames.last()).map(|end| Arc::new(end.clone()));
        // The splats are current only when the views they were fitted through are.
        let votes = guidance && stage.landmark_consensus > 0.0 && warp_end.is_some();
        let views = self.slot::<ViewsStage>().and_then(|v| v.result.clone()).filter(|_| lift || votes);
        MorphLandmarkInputs { warp_end, last_frame_iou: splats.and_then(|r| r.report.last_frame_iou()), views }
    }
}

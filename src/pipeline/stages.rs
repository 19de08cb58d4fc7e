//! The pipeline's stages as the library names them: each one's id, label and run-folder
//! folder, and the stages it reads, in pipeline order ([`PIPELINE`]); and the work of a stage
//! where more than one driver runs it. The run folder's runner (`srif run`, `srif eval
//! --pipeline full`) and the app's stage slots take their ids, order and dependencies from
//! here, and call the same functions for the work: [`crate::pipeline::views::render_views`],
//! [`run_morph`], [`crate::pipeline::splats::run_splats_on`],
//! [`crate::pipeline::flow::train_flow_with_landmarks`] and the refinement (the runner through
//! [`crate::pipeline::register::register`], which writes the files).

use crate::pipeline::morph::classical::ClassicalMorpher;
use crate::pipeline::morph::consistency::{MultiviewSettings, reconcile_morph};
use crate::pipeline::morph::diffusion::morpher::{DiffusionMorpher, DiffusionSettings};
use crate::pipeline::morph::{MorphResult, Morpher, morph_views};
use crate::pipeline::views::ViewsResult;
use std::sync::atomic::AtomicBool;

/// What names a stage and places it in the pipeline.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct StageInfo {
    /// Stable identifier (commands, sessions, run reports).
    pub id: &'static str,
    /// How the app's pipeline panel lists it.
    pub label: &'static str,
    /// Its folder in a run folder (the flow and its refinement share `register/`).
    pub folder: &'static str,
    /// The ids of the stages whose results it is made from.
    pub reads: &'static [&'static str],
}

pub const VIEWS: StageInfo = StageInfo { id: "views", label: "1 Views", folder: "views", reads: &[] };
pub const MORPH: StageInfo = StageInfo { id: "morph", label: "2 Morph", folder: "morph", reads: &[VIEWS.id] };
pub const SPLATS: StageInfo = StageInfo { id: "splats", label: "3 Splats", folder: "splats", reads: &[MORPH.id] };
/// Guided by the splats' clouds when they are there, and by matches lifted from the views when
/// asked; the flow runs without either too.
pub const FLOW: StageInfo =
    StageInfo { id: "flow", label: "4 Flow", folder: "register", reads: &[VIEWS.id, SPLATS.id] };
pub const REFINE: StageInfo = StageInfo { id: "refine", label: "5 Refine", folder: "register", reads: &[FLOW.id] };

/// Every stage in pipeline order: each reads only stages before it.
pub const PIPELINE: [StageInfo; 5] = [VIEWS, MORPH, SPLATS, FLOW, REFINE];

/// The morpher a run uses, its settings known before anything heavy loads (so a resumed run
/// keys its morph stage without loading Stable Diffusion).
#[derive(Clone, Debug)]
pub enum MorpherSpec {
    Classical(ClassicalMorpher),
    Diffusion(DiffusionSettings),
}

impl MorpherSpec {
    /// What the morpher records as its settings (the morph stage's key hashes these).
    pub(crate) fn settings_json(&self) -> serde_json::Value {
        match self {
            MorpherSpec::Classical(m) => m.settings(),
            MorpherSpec::Diffusion(s) => serde_json::to_value(s).unwrap_or_default(),
        }
    }
    /// The morpher itself (for diffusion: the model loaded and checked).
    pub fn build(self) -> Result<Box<dyn Morpher>, String> {
        Ok(match self {
            MorpherSpec::Classical(m) => Box::new(m),
            MorpherSpec::Diffusion(s) => {
                let model = s.model.display().to_string();
                Box::new(
                    DiffusionMorpher::load(s)
                        .map_err(|e| format!("loading the Stable Diffusion model in {model}: {e}"))?,
                )
            }
        })
    }
}

/// Stage 2's work: the morpher built (Stable Diffusion loaded, for the diffusion one), every
/// view morphed into `frames` frames, then the multi-view reconciliation. `progress` hears the
/// morpher's unit ("frames", "steps", ...) with each advance.
pub fn run_morph(
    views: &ViewsResult,
    morpher: MorpherSpec,
    frames: usize,
    multiview: &MultiviewSettings,
    progress: &(dyn Fn(&'static str, usize, usize) + Sync),
    cancel: &AtomicBool,
) -> Result<MorphResult, String> {
    // Only the diffusion morpher can fail to build (its model folder).
    let morpher = morpher.build().map_err(|e| format!("diffusion morpher: {e}"))?;
    let unit = morpher.progress_unit();
    let mut m = morph_views(views, morpher.as_ref(), frames, &|done, total| progress(unit, done, total), cancel)
        .map_err(|e| e.to_string())?;
    reconcile_morph(&mut m, multiview, cancel).map_err(|e| e.to_string())?;
    Ok(m)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_stage_reads_only_stages_before_it() {
        for (i, stage) in PIPELINE.iter().enumerate() {
            for read in stage.reads {
                let at = PIPELINE.iter().position(|s| s.id == *read);
                assert!(at.is_some_and(|at| at < i), "{} reads {read}", stage.id);
            }
        }
    }
}

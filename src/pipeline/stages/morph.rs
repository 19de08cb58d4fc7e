//! Stage 2: every view's source render morphed into its target render (`morph/`), the work the
//! run folder's runner and the app's morph slot both do through [`MorphViews::morph`].

use super::{Advance, FolderStage, MORPH, Progress, RunInputs, StageInfo, VIEWS, json_bytes, key_of, recorded, text};
use crate::pipeline::morph::classical::ClassicalMorpher;
use crate::pipeline::morph::consistency::{Multiview, MultiviewSettings, ReconcileReport, reconcile_morph};
use crate::pipeline::morph::diffusion::morpher::{DiffusionMorpher, DiffusionSettings};
use crate::pipeline::morph::{MorphResult, Morpher, morph_views, read_morph, write_morph};
use crate::pipeline::views::{ViewsResult, read_views};
use std::path::Path;
use std::sync::atomic::AtomicBool;

/// The morpher a run uses, its settings known before anything heavy loads (so a resumed run
/// keys its morph stage without loading Stable Diffusion).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(tag = "morpher", content = "settings", rename_all = "lowercase")]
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

/// The morph stage with its settings: the frames per view (both ends included), the morpher,
/// and the multi-view reconciliation after it.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default)]
pub struct MorphViews {
    pub frames: usize,
    pub morpher: MorpherSpec,
    pub multiview: MultiviewSettings,
}

impl Default for MorphViews {
    /// A run's morph: the classical morpher at its defaults, the default frame count and
    /// reconciliation.
    fn default() -> Self {
        MorphViews {
            frames: crate::pipeline::morph::DEFAULT_FRAMES,
            morpher: MorpherSpec::Classical(ClassicalMorpher::default()),
            multiview: MultiviewSettings::default(),
        }
    }
}

impl MorphViews {
    /// Stage 2's work on views in memory: the morpher built (Stable Diffusion loaded, for the
    /// diffusion one), every view morphed into `frames` frames, then the multi-view
    /// reconciliation. What the app's morph slot runs, and [`FolderStage::run`] on the views it
    /// reads from the run folder. `progress` hears the morpher's unit ("frames", "steps", ...)
    /// with each advance.
    pub fn morph(
        &self,
        views: &ViewsResult,
        progress: &(dyn Fn(&'static str, usize, usize) + Sync),
        cancel: &AtomicBool,
    ) -> Result<MorphResult, String> {
        self.morph_reporting(views, progress, cancel).map(|(m, _)| m)
    }

    /// [`MorphViews::morph`] with what the reconciliation changed (none when it is off): what
    /// `srif morph` prints.
    pub fn morph_reporting(
        &self,
        views: &ViewsResult,
        progress: &(dyn Fn(&'static str, usize, usize) + Sync),
        cancel: &AtomicBool,
    ) -> Result<(MorphResult, Option<ReconcileReport>), String> {
        // Only the diffusion morpher can fail to build (its model folder).
        let morpher = self.morpher.clone().build().map_err(|e| format!("diffusion morpher: {e}"))?;
        let unit = morpher.progress_unit();
        let mut m =
            morph_views(views, morpher.as_ref(), self.frames, &|done, total| progress(unit, done, total), cancel)
                .map_err(|e| e.to_string())?;
        let reconciled = reconcile_morph(&mut m, &self.multiview, cancel).map_err(|e| e.to_string())?;
        Ok((m, reconciled))
    }
}

/// The morph's key: the views' key, the frame count, what the morpher runs with (its
/// `settings()`) and the reconciliation.
fn morph_key(
    views_key: &str,
    frames: usize,
    morpher_settings: &serde_json::Value,
    multiview: &MultiviewSettings,
) -> String {
    // With the hull off its tolerance does nothing: keyed as the folders made before session
    // 32 (when the tolerance's default became 2) recorded it, 0, so they stay current.
    let keyed = match multiview.mode {
        Multiview::None => MultiviewSettings { tolerance: 0, ..*multiview },
        Multiview::Hull => *multiview,
    };
    key_of(&[b"morph", views_key.as_bytes(), &frames.to_le_bytes(), &json_bytes(morpher_settings), &json_bytes(&keyed)])
}

fn figures(m: &MorphResult) -> serde_json::Value {
    serde_json::json!({ "views": m.views.len(), "frames": m.frame_count(), "morpher": m.morpher })
}

impl FolderStage for MorphViews {
    fn info(&self) -> StageInfo {
        MORPH
    }
    fn settings(&self) -> serde_json::Value {
        recorded(self)
    }
    fn key(&self, _inputs: &RunInputs, before: &str) -> Result<String, String> {
        Ok(morph_key(before, self.frames, &self.morpher.settings_json(), &self.multiview))
    }
    fn read_back(&self, _inputs: &RunInputs, dir: &Path) -> Result<serde_json::Value, String> {
        Ok(figures(&read_morph(dir).map_err(text)?))
    }
    fn run(
        &self,
        inputs: &RunInputs,
        dir: &Path,
        progress: Progress,
        cancel: &AtomicBool,
    ) -> Result<serde_json::Value, String> {
        let views_dir = inputs.folder(&VIEWS);
        let (views, _) = read_views(&views_dir).map_err(text)?;
        let m = self.morph(
            &views,
            &|unit, done, total| progress(Advance { unit, done: done as u64, total: total as u64, message: None }),
            cancel,
        )?;
        write_morph(&m, dir, Some(&views_dir.join("cameras.json"))).map_err(text)?;
        Ok(figures(&m))
    }
}

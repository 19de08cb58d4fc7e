//! Stage 3: the dynamic splat fit over every view and morph frame, with its guidance clouds and
//! the source's tracks through its warp (`splats/`).

use super::{Advance, FolderStage, MORPH, Progress, RunInputs, SPLATS, StageInfo, json_bytes, key_of, recorded, text};
use crate::pipeline::morph::MorphResult;
use crate::pipeline::morph::consistency::{DEFAULT_MULTIVIEW, Multiview};
use crate::pipeline::morph::read_morph;
use crate::pipeline::splats::extract::ExtractSettings;
use crate::pipeline::splats::io::load_model;
use crate::pipeline::splats::loss::LossWeights;
use crate::pipeline::splats::model::SplatModel;
use crate::pipeline::splats::train::SplatProgress;
use crate::pipeline::splats::train::{DeviceChoice, FitDevice, SplatPhase, SplatSettings};
use crate::pipeline::splats::{SplatReport, SplatsResult, run_splats_on, source_in_views_frame};
use crate::render::{GpuContext, RenderError};
use glam::Vec3;
use std::path::Path;
use std::sync::atomic::AtomicBool;

/// The splat stage with its settings: the fit's and the cloud extraction's, and where it
/// rasterises (not in the key: the devices agree within float rounding).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default)]
pub struct FitSplats {
    pub fit: SplatSettings,
    pub extract: ExtractSettings,
    pub device: DeviceChoice,
}

impl Default for FitSplats {
    /// A run's splat fit for the run's default morph ([`FitSplats::fit_for`] the default
    /// reconciliation: none, so the plain fit), the extraction's defaults, on the CPU unless asked.
    fn default() -> Self {
        FitSplats {
            fit: FitSplats::fit_for(DEFAULT_MULTIVIEW),
            extract: ExtractSettings::default(),
            device: DeviceChoice::default(),
        }
    }
}

impl FitSplats {
    /// The fit for in-betweens that are each view's own (an imported morph, the hull off, true
    /// in-between renders): 6000 iterations, everything else the fit's defaults; what sessions
    /// 11-31 measured as the run's fit and the known-answer harness measures.
    pub fn per_view_fit() -> SplatSettings {
        SplatSettings { iterations: 6000, ..Default::default() }
    }

    /// The fit for in-betweens that are the views of one solid (the hull's, `--multiview hull`):
    /// 14000 iterations, the opacity bump (the hull's in-betweens lack thin parts the
    /// two shapes have; on true in-betweens it costs the clouds coverage, session 19), the
    /// source's own Gaussians free to fade toward the last frame once the warp is frozen, and
    /// the mask term at 1.5 (the height codes are dark toward the feet, where legs and hooves
    /// are seen by the mask more than by the colour). On cow -> bull: 30.3-30.8 dB and the least
    /// mask IoU per frame 0.956-0.961 over two seeds (BENCHMARKS.md, session 32).
    pub fn reconciled_fit() -> SplatSettings {
        let fit = SplatSettings::default();
        SplatSettings {
            iterations: 14_000,
            opacity_bump: true,
            end_fade: true,
            loss: LossWeights { mask: 1.5, ..fit.loss },
            ..fit
        }
    }

    /// The fit for a morph reconciled as `mode` says.
    pub fn fit_for(mode: Multiview) -> SplatSettings {
        match mode {
            Multiview::Hull => Self::reconciled_fit(),
            Multiview::None => Self::per_view_fit(),
        }
    }

    /// `fit` asked what the fit for `mode`'s in-betweens is asked (the opacity bump, the end
    /// fade, the loss's weights), its length and sizes kept: what the app sets when its hull
    /// is switched.
    pub fn with_behaviour_for(fit: SplatSettings, mode: Multiview) -> SplatSettings {
        let made_for = Self::fit_for(mode);
        SplatSettings { opacity_bump: made_for.opacity_bump, end_fade: made_for.end_fade, loss: made_for.loss, ..fit }
    }

    /// The fit for the morph given, from what its record says of its reconciliation (a morph
    /// made before the record had one was each view's own).
    pub fn fit_for_morph(morph: &MorphResult) -> SplatSettings {
        Self::fit_for(morph_multiview(morph))
    }

    /// Stage 3's work on a morph in memory, fitted around the source (normalised as the views
    /// were), on the device its choice resolves to (`gpu` is asked for one only when needed):
    /// what the app's splat slot runs, streaming the fit's progress and model snapshots to its
    /// live view, and what [`FolderStage::run`] runs into the stage's folder (`out`).
    #[allow(clippy::too_many_arguments)]
    pub fn fit(
        &self,
        morph: &MorphResult,
        source: &[Vec3],
        faces: &[[u32; 3]],
        gpu: impl FnOnce() -> Result<GpuContext, RenderError>,
        out: Option<&Path>,
        on_progress: &mut dyn FnMut(&SplatProgress, Option<&SplatModel>),
        cancel: &AtomicBool,
    ) -> Result<SplatsResult, String> {
        let device = self.device_choice().resolve(gpu).map_err(text)?;
        self.fit_on(&device, morph, source, faces, out, on_progress, cancel)
    }

    /// Where this fit rasterises: the stage's choice, except that `auto` keeps to the CPU when a
    /// term only the CPU rasteriser has is on (the depth distortion; an explicit `gpu` is then
    /// refused by the fit, saying so).
    pub fn device_choice(&self) -> DeviceChoice {
        match self.device {
            DeviceChoice::Auto if self.fit.depth_distortion > 0.0 => DeviceChoice::Cpu,
            choice => choice,
        }
    }

    /// [`FitSplats::fit`] on a device already resolved from this stage's choice (`srif splats`
    /// names it before the fit starts).
    #[allow(clippy::too_many_arguments)]
    pub fn fit_on(
        &self,
        device: &FitDevice,
        morph: &MorphResult,
        source: &[Vec3],
        faces: &[[u32; 3]],
        out: Option<&Path>,
        on_progress: &mut dyn FnMut(&SplatProgress, Option<&SplatModel>),
        cancel: &AtomicBool,
    ) -> Result<SplatsResult, String> {
        run_splats_on(morph, source, faces, &self.fit, &self.extract, device, out, on_progress, cancel).map_err(text)
    }
}

/// The splats' key: the morph's key, the fit's and the extraction's settings.
fn splats_key(morph_key: &str, splats: &SplatSettings, extract: &ExtractSettings) -> String {
    key_of(&[b"splats", morph_key.as_bytes(), &json_bytes(splats), &json_bytes(extract)])
}

impl FolderStage for FitSplats {
    fn info(&self) -> StageInfo {
        SPLATS
    }
    fn settings(&self) -> serde_json::Value {
        recorded(self)
    }
    fn key(&self, _inputs: &RunInputs, before: &str) -> Result<String, String> {
        Ok(splats_key(before, &self.fit, &self.extract))
    }
    fn read_back(&self, _inputs: &RunInputs, dir: &Path) -> Result<serde_json::Value, String> {
        let model = load_model(&dir.join("model.safetensors")).map_err(text)?;
        // The report has a time per frame it was fitted to (the key holds the morph's count).
        let report = SplatReport::read(dir).map_err(text)?;
        let frames = report.times.len();
        // The end frames are the shapes themselves: clouds only for the interior ones.
        let interior = frames.saturating_sub(2);
        let guidance = std::fs::read_dir(dir.join("guidance")).map_err(text)?.count();
        if guidance != interior {
            return Err(format!("{guidance} guidance clouds, expected {interior}"));
        }
        let tracks = std::fs::read_dir(dir.join("tracks")).map(|r| r.count()).unwrap_or(0);
        if tracks != frames {
            return Err(format!("{tracks} track meshes, expected {frames} (a folder from before tracks)"));
        }
        Ok(serde_json::json!({ "gaussians": model.len(), "psnr_mean": report.psnr_mean, "guidance_clouds": guidance }))
    }
    fn run(
        &self,
        inputs: &RunInputs,
        dir: &Path,
        progress: Progress,
        cancel: &AtomicBool,
    ) -> Result<serde_json::Value, String> {
        let morph_dir = inputs.folder(&MORPH);
        let morph = read_morph(&morph_dir).map_err(text)?;
        let (source, faces) = source_in_views_frame(&inputs.source, Some(&morph_dir), inputs.weld)?;
        let total = (self.fit.warmup + self.fit.iterations) as u64;
        let r = self.fit(
            &morph,
            &source,
            &faces,
            GpuContext::headless,
            Some(dir),
            &mut |p, _| {
                let (done, message) = match p.phase {
                    SplatPhase::Extract => (total, Some(format!("clouds {}/{}", p.iteration, p.total))),
                    _ => (p.iteration as u64, (p.iteration % 25 == 0).then(|| format!("PSNR {:.1} dB", p.psnr))),
                };
                progress(Advance { unit: "iterations", done, total, message })
            },
            cancel,
        )?;
        Ok(serde_json::json!({
            "gaussians": r.model.len(),
            "psnr_mean": r.report.psnr_mean,
            "guidance_clouds": r.clouds.len().saturating_sub(2),
            "seconds": r.report.seconds,
        }))
    }
}

/// How a morph's in-betweens were reconciled, from its record (`morph.json`'s `multiview`; none
/// where it has none or it does not read).
pub fn morph_multiview(morph: &MorphResult) -> Multiview {
    morph
        .settings
        .get("multiview")
        .and_then(|m| serde_json::from_value::<crate::pipeline::morph::consistency::MultiviewSettings>(m.clone()).ok())
        .map_or(Multiview::None, |m| m.mode)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn auto_keeps_to_the_cpu_when_a_cpu_only_term_is_on() {
        let with = |device, depth_distortion| FitSplats {
            fit: SplatSettings { depth_distortion, ..Default::default() },
            device,
            ..Default::default()
        };
        assert_eq!(with(DeviceChoice::Auto, 0.0).device_choice(), DeviceChoice::Auto);
        assert_eq!(with(DeviceChoice::Auto, 10.0).device_choice(), DeviceChoice::Cpu);
        // Asked for by name, the GPU stays the choice (and the fit refuses it, saying why).
        assert_eq!(with(DeviceChoice::Gpu, 10.0).device_choice(), DeviceChoice::Gpu);
    }
}

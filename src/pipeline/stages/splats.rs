//! Stage 3: the dynamic splat fit over every view and morph frame, with its guidance clouds and
//! the source's tracks through its warp (`splats/`).

use super::{Advance, FolderStage, MORPH, Progress, RunInputs, SPLATS, StageInfo, json_bytes, key_of, recorded, text};
use crate::pipeline::morph::MorphResult;
use crate::pipeline::morph::read_morph;
use crate::pipeline::splats::extract::ExtractSettings;
use crate::pipeline::splats::io::load_model;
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
    /// A run's splat fit: 6000 iterations (with the fit's own warm-up), everything else the
    /// fit's and the extraction's defaults, on the CPU unless asked.
    fn default() -> Self {
        FitSplats {
            fit: SplatSettings { iterations: 6000, ..Default::default() },
            extract: ExtractSettings::default(),
            device: DeviceChoice::default(),
        }
    }
}

impl FitSplats {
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

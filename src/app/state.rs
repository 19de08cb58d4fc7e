//! What the app is set to (saved with a session, restored at start): the inputs' roles, the
//! stages' settings, the tab shown. Plain data, below everything else in the app.

use crate::geometry::transform::Alignment;
use crate::pipeline::flow::FlowSettings;
use crate::pipeline::morph::classical::ClassicalMorpher;
use crate::pipeline::morph::consistency::MultiviewSettings;
use crate::pipeline::morph::diffusion::morpher::DiffusionSettings;
use crate::pipeline::stages::morph::MorpherSpec;
use crate::pipeline::views::ViewsSettings;
use crate::render::camera::OrbitCamera;
use serde::{Deserialize, Serialize};
use std::path::PathBuf;

/// Which input a thing belongs to.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum Role {
    Source,
    Target,
}

impl Role {
    pub fn label(self) -> &'static str {
        match self {
            Role::Source => "Source",
            Role::Target => "Target",
        }
    }
}

/// What persists between runs (eframe storage) and goes into alignment files.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(default)]
pub struct StudioState {
    pub source_path: Option<PathBuf>,
    pub target_path: Option<PathBuf>,
    pub alignment: Alignment,
    pub view: super::view::ViewSettings,
    pub camera: OrbitCamera,
    pub weld: bool,
    pub views: ViewsSettings,
    pub views_auto: bool,
    pub morph: MorphSettings,
    pub splats: crate::pipeline::splats::train::SplatSettings,
    /// Where the splat fit rasterises (the CPU unless the user picks the GPU or auto).
    pub splat_device: crate::pipeline::splats::train::DeviceChoice,
    /// How each frame's surface cloud is taken from the fitted splats (a run's defaults).
    pub splat_extract: crate::pipeline::splats::extract::ExtractSettings,
    pub show_cameras: bool,
    pub tab: CentralTab,
    pub flow: FlowSettings,
    /// Where the flow trains (the CPU unless the user picks the GPU or auto).
    pub flow_device: crate::pipeline::device::DeviceChoice,
    pub timeline: super::timeline::Timeline,
    /// Run stage 5 (non-rigid refinement onto the target) when the flow finishes.
    pub refine_after_flow: bool,
    /// The user's landmark pairs (soft constraints of the refinement, as `srif run --landmarks`).
    pub landmarks: Vec<LandmarkPair>,
    /// Matches lifted from the views' 2-D flows taken as soft landmarks of the flow and the
    /// refinement when the views are current (`srif run --lift-landmarks`; 0: off).
    pub lift_landmarks: usize,
}

impl StudioState {
    /// The library's splat stage as the app is set to run it: its fit, its extraction and its
    /// device (what *Run all into a folder* plans, and what `srif run --resume` of a session
    /// continues with).
    pub fn splat_stage(&self) -> crate::pipeline::stages::splats::FitSplats {
        crate::pipeline::stages::splats::FitSplats {
            fit: self.splats.clone(),
            extract: self.splat_extract.clone(),
            device: self.splat_device,
        }
    }
}

/// Which morpher the stage runs.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, Default)]
pub enum MorpherChoice {
    #[default]
    Classical,
    /// A morph folder (with morph.json) or a reference `.npy` (16-camera subset order).
    Import(PathBuf),
    /// DiffMorpher on the Stable Diffusion folder in the settings.
    Diffusion(DiffusionSettings),
}

/// The morph stage's settings (saved with the app state).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct MorphSettings {
    pub frames: usize,
    pub morpher: MorpherChoice,
    /// What the classical morpher runs with (app states saved before it existed get the default).
    pub classical: ClassicalMorpher,
    /// How the classical and diffusion morphs are made to agree across views (imports are
    /// shown as they were made).
    pub multiview: MultiviewSettings,
}

impl MorphSettings {
    /// The library's morpher these settings choose; None for an imported morph, which is read,
    /// not made (and which `srif run` therefore cannot key or continue).
    pub fn morpher_spec(&self) -> Option<MorpherSpec> {
        match &self.morpher {
            MorpherChoice::Classical => Some(MorpherSpec::Classical(self.classical)),
            MorpherChoice::Diffusion(d) => Some(MorpherSpec::Diffusion(d.clone())),
            MorpherChoice::Import(_) => None,
        }
    }
}

impl Default for MorphSettings {
    fn default() -> Self {
        MorphSettings {
            frames: crate::pipeline::morph::DEFAULT_FRAMES,
            morpher: MorpherChoice::Classical,
            classical: ClassicalMorpher::default(),
            multiview: MultiviewSettings::default(),
        }
    }
}

/// What the central area shows.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default, clap::ValueEnum)]
pub enum CentralTab {
    #[default]
    Viewport,
    Views,
    Morph,
    Splats,
}

impl Default for StudioState {
    /// The app starts at the library's run settings, the ones `srif run` has with no flags, so
    /// an app session and a run of the same pair make the same stage keys.
    fn default() -> Self {
        let run = crate::pipeline::run_folder::RunSettings::default();
        StudioState {
            source_path: None,
            target_path: None,
            alignment: Alignment::default(),
            view: super::view::ViewSettings::default(),
            camera: OrbitCamera::default(),
            weld: true,
            views: run.views,
            views_auto: true,
            morph: MorphSettings::default(),
            splats: run.splats,
            splat_device: Default::default(),
            flow_device: Default::default(),
            splat_extract: crate::pipeline::stages::splats::FitSplats::default().extract,
            show_cameras: false,
            tab: CentralTab::Viewport,
            flow: run.flow,
            timeline: super::timeline::Timeline::default(),
            refine_after_flow: true,
            landmarks: Vec::new(),
            lift_landmarks: 0,
        }
    }
}

/// One landmark pair: vertices of the shapes as the app loaded them (welded when welding is on).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct LandmarkPair {
    pub source: usize,
    pub target: usize,
}

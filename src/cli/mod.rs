//! The command line's subcommands, one module each; `main.rs` only parses and dispatches.
//! What several commands share (the flow's settings, how the inputs are prepared, value
//! enums, PNG writing) lives here.

pub mod app;
pub mod bench;
pub mod benchmarks;
#[cfg(test)]
mod defaults;
pub mod eval;
pub mod export;
pub mod fidelity;
pub mod mesh;
pub mod morph;
pub mod register;
pub mod render;
pub mod run;
pub mod screenshot;
pub mod splats;
pub mod status;

use anyhow::{Context, Result, bail};
use srif_studio::app::load_alignment;
use srif_studio::geometry::transform::Alignment;
use srif_studio::pipeline::flow::ode::Solver;
use srif_studio::pipeline::flow::{FlowSettings, Regulariser};
use srif_studio::pipeline::refine::{ArapIcpSettings, ExtremitySettings, RefineMethod, RefineSettings};
use std::path::{Path, PathBuf};

/// The flow's training settings, shared by `register` and `eval`.
#[derive(clap::Args)]
pub struct FlowArgs {
    #[arg(long, default_value_t = FlowSettings::default().steps)]
    pub steps: usize,
    /// Training points (farthest point sampling of the source).
    #[arg(long, default_value_t = FlowSettings::default().points)]
    pub points: usize,
    /// Hidden width (the reference uses 512; 128 is the CPU default).
    #[arg(long, default_value_t = FlowSettings::default().hidden)]
    pub hidden: usize,
    #[arg(long, default_value_t = FlowSettings::default().learning_rate)]
    pub lr: f64,
    /// Regulariser: arap (the paper) or edge (the reference code).
    #[arg(long, value_enum, default_value_t = FlowSettings::default().regulariser)]
    pub regulariser: Regulariser,
    /// Weight of the regulariser against the Chamfer terms (default: the app's, 2).
    #[arg(long)]
    pub regulariser_weight: Option<f32>,
    /// Neighbours per training point in the regulariser (default 18, the reference's).
    #[arg(long)]
    pub neighbours: Option<usize>,
    /// A stiff start: the regulariser weighs this many times more at the first step, falling
    /// linearly to its weight by --stiff-fraction of the steps (1: off).
    #[arg(long)]
    pub stiff_start: Option<f32>,
    #[arg(long)]
    pub stiff_fraction: Option<f32>,
    /// Weight of the pointwise pull of each vertex to its guidance track (default 0: off).
    #[arg(long)]
    pub track_weight: Option<f32>,
    /// Adaptive Dormand–Prince instead of RK4 with 8 steps.
    #[arg(long)]
    pub dopri5: bool,
    #[arg(long, default_value_t = FlowSettings::default().seed)]
    pub seed: u64,
}

impl FlowArgs {
    pub fn settings(&self) -> FlowSettings {
        let defaults = FlowSettings::default();
        FlowSettings {
            steps: self.steps,
            points: self.points,
            hidden: self.hidden,
            learning_rate: self.lr,
            decay_every: FlowSettings::half_way_decay(self.steps),
            regulariser: self.regulariser,
            solver: if self.dopri5 {
                Solver::Dopri5 { atol: 1e-5, rtol: 1e-5, max_steps: 1000 }
            } else {
                Solver::default()
            },
            seed: self.seed,
            regulariser_weight: self.regulariser_weight.unwrap_or(defaults.regulariser_weight),
            neighbours: self.neighbours.unwrap_or(defaults.neighbours),
            stiff_start: self.stiff_start.unwrap_or(defaults.stiff_start),
            stiff_fraction: self.stiff_fraction.unwrap_or(defaults.stiff_fraction),
            track_weight: self.track_weight.unwrap_or(defaults.track_weight),
            ..defaults
        }
    }
}

/// The refinement after the flow, shared by `register` and `eval`.
#[derive(clap::Args)]
pub struct RefineArgs {
    /// Skip the non-rigid refinement onto the target after the flow (score the flow alone).
    #[arg(long)]
    pub no_refine: bool,
    /// graph: the reference's embedded deformation graph on the flow's output; arap-icp:
    /// non-rigid ICP on the mesh, as rigid as possible to the source, stiffness falling.
    #[arg(long, value_enum)]
    pub refine_method: Option<RefineMethod>,
    /// arap-icp: ARAP weight against the data term at the first and last stage.
    #[arg(long)]
    pub stiffness_start: Option<f64>,
    #[arg(long)]
    pub stiffness_end: Option<f64>,
    /// arap-icp: stiffness stages and rounds per stage.
    #[arg(long)]
    pub refine_stages: Option<usize>,
    #[arg(long)]
    pub refine_iterations: Option<usize>,
    /// arap-icp: weight of the target-to-source pulls against the source-to-target ones.
    #[arg(long)]
    pub reverse_weight: Option<f64>,
    /// arap-icp: pulls longer than this (unit-sphere units) are dropped.
    #[arg(long)]
    pub max_pull: Option<f32>,
    /// arap-icp: pulls between surfaces facing more than this many degrees apart are dropped
    /// (180: off).
    #[arg(long)]
    pub max_normal_angle: Option<f32>,
    /// arap-icp: match the shapes' extremities (tips of legs, tails, heads) through the first
    /// pass's map and refine again with the new matches as landmarks (default true).
    #[arg(long, value_name = "BOOL", action = clap::ArgAction::Set)]
    pub extremities: Option<bool>,
}

impl RefineArgs {
    pub fn settings(&self) -> Option<RefineSettings> {
        if self.no_refine {
            return None;
        }
        let defaults = RefineSettings::default();
        let a = defaults.arap_icp;
        Some(RefineSettings {
            method: self.refine_method.unwrap_or(defaults.method),
            arap_icp: ArapIcpSettings {
                stiffness_start: self.stiffness_start.unwrap_or(a.stiffness_start),
                stiffness_end: self.stiffness_end.unwrap_or(a.stiffness_end),
                stages: self.refine_stages.unwrap_or(a.stages),
                iterations_per_stage: self.refine_iterations.unwrap_or(a.iterations_per_stage),
                reverse_weight: self.reverse_weight.unwrap_or(a.reverse_weight),
                max_pull: self.max_pull.unwrap_or(a.max_pull),
                max_normal_angle: self.max_normal_angle.unwrap_or(a.max_normal_angle),
                ..a
            },
            extremities: extremities_over(self.extremities, defaults.extremities),
            ..defaults
        })
    }
}

/// The extremity matching `--extremities BOOL` asks for, over `base` (the defaults or a resumed
/// run's own): true keeps base's settings or takes the defaults, false turns it off.
pub(crate) fn extremities_over(flag: Option<bool>, base: Option<ExtremitySettings>) -> Option<ExtremitySettings> {
    match flag {
        Some(true) => Some(base.unwrap_or_default()),
        Some(false) => None,
        None => base,
    }
}

/// How the inputs are prepared: welding and the target's alignment (as the app does it).
#[derive(clap::Args)]
pub struct InputArgs {
    /// Keep duplicate vertices (the app welds them by default).
    #[arg(long)]
    pub no_weld: bool,
    /// Alignment JSON saved by the app; the flags below override its fields.
    #[arg(long)]
    pub alignment: Option<PathBuf>,
    /// Rotation of the target in degrees, X,Y,Z (intrinsic XYZ, as the app's sliders).
    #[arg(long, value_delimiter = ',', allow_negative_numbers = true)]
    pub rotate: Option<Vec<f32>>,
    /// Axes to flip, e.g. "x" or "yz".
    #[arg(long)]
    pub flip: Option<String>,
    /// Translation of the target, X,Y,Z (normalised units).
    #[arg(long, value_delimiter = ',', allow_negative_numbers = true)]
    pub translate: Option<Vec<f32>>,
    /// Uniform scale of the target.
    #[arg(long)]
    pub scale: Option<f32>,
}

impl InputArgs {
    pub fn alignment(&self) -> Result<Alignment> {
        let mut a = match &self.alignment {
            Some(p) => load_alignment(p).map_err(anyhow::Error::msg)?,
            None => Alignment::default(),
        };
        let triple = |v: &[f32], flag: &str| -> Result<[f32; 3]> {
            match v {
                [x, y, z] if v.iter().all(|c| c.is_finite()) => Ok([*x, *y, *z]),
                _ => bail!("--{flag} takes three finite numbers: X,Y,Z"),
            }
        };
        if let Some(r) = &self.rotate {
            a.euler_deg = triple(r, "rotate")?;
        }
        if let Some(f) = &self.flip {
            let f = f.to_ascii_lowercase();
            if let Some(c) = f.chars().find(|c| !"xyz".contains(*c)) {
                bail!("--flip takes the letters x, y and z, not '{c}'");
            }
            a.flip = [f.contains('x'), f.contains('y'), f.contains('z')];
        }
        if let Some(t) = &self.translate {
            a.translation = triple(t, "translate")?;
        }
        if let Some(s) = self.scale {
            if !(s.is_finite() && s > 0.0) {
                bail!("--scale must be a positive number");
            }
            a.scale = s;
        }
        Ok(a)
    }
}

/// Write an image as PNG, atomically.
pub fn write_png(image: &image::RgbaImage, path: &Path) -> Result<()> {
    srif_studio::geometry::io::atomic_write(path, |w| {
        image.write_to(w, image::ImageFormat::Png).map_err(|e| std::io::Error::other(e.to_string()))
    })
    .with_context(|| format!("writing {}", path.display()))
}

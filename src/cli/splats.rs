//! `srif splats` (stage 3: dynamic Gaussians fitted to a morph folder, surface clouds per frame)
//! and its import of point clouds made elsewhere (e.g. by the official SC-GS).

use anyhow::{Context, Result, bail};
use srif_studio::app::load_shape;
use srif_studio::geometry::Mesh;
use srif_studio::geometry::io::{PlyEncoding, atomic_write, save_ply};
use srif_studio::pipeline::morph::read_morph;
use srif_studio::pipeline::register::{clean_cloud, frame_number};
use srif_studio::pipeline::run_folder::RunSettings;
use srif_studio::pipeline::splats::extract::ExtractSettings;
use srif_studio::pipeline::splats::source_normalization;
use srif_studio::pipeline::splats::train::{SplatPhase, SplatSettings};
use srif_studio::pipeline::stages::splats::FitSplats;
use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;

#[derive(clap::Args)]
pub struct SplatsArgs {
    /// A morph folder (`srif morph`'s output). Not needed with --import.
    pub morph: Option<PathBuf>,
    /// The source mesh: the Gaussians start at its vertices, and the clouds get its vertex count.
    #[arg(long)]
    pub source: PathBuf,
    #[arg(long)]
    pub out: PathBuf,
    /// Dynamic-phase iterations (one view of one frame each). Default: 14000 on a morph the hull
    /// reconciled, 6000 on one whose in-betweens are each view's own (the run's default).
    #[arg(long)]
    pub iterations: Option<usize>,
    /// Static warm-up iterations on frame 0.
    #[arg(long, default_value_t = RunSettings::default().splats.warmup)]
    pub warmup: usize,
    /// Cap on the number of Gaussians.
    #[arg(long, default_value_t = RunSettings::default().splats.gaussians)]
    pub gaussians: usize,
    /// Control nodes.
    #[arg(long, default_value_t = RunSettings::default().splats.nodes)]
    pub nodes: usize,
    /// Side of the (square) images the fit uses; frames are resized to it.
    #[arg(long, default_value_t = RunSettings::default().splats.size)]
    pub size: u32,
    #[arg(long, default_value_t = RunSettings::default().splats.seed)]
    pub seed: u64,
    /// Instead of fitting: a folder of per-frame point clouds (PLY, frame number in the name,
    /// e.g. from the official SC-GS), cleaned and resampled into OUT/guidance.
    #[arg(long)]
    pub import: Option<PathBuf>,
    /// With --import: the clouds are in the source mesh's original frame; normalise them with
    /// the source's normalisation (from --cameras, or recomputed from the mesh).
    #[arg(long)]
    pub original_frame: bool,
    /// With --import: a cameras.json recording the source's normalisation.
    #[arg(long)]
    pub cameras: Option<PathBuf>,
    /// Do not weld duplicate vertices of the source (the app welds them).
    #[arg(long)]
    pub no_weld: bool,
    #[command(flatten)]
    pub behaviour: SplatBehaviourArgs,
    /// Before each frame's cloud is taken, fit that frame's Gaussians this many more steps to
    /// its views alone, free of the warp (the clouds lie nearer the true surfaces: 300-1000
    /// bring the known answers' frames under 0.012, at 10-37 s a frame on 2 cores; 0: off, the
    /// default).
    #[arg(long, value_name = "N", default_value_t = ExtractSettings::default().polish_iterations)]
    pub polish: usize,
    /// Where the fit rasterises: cpu (the reference), gpu (wgpu compute shaders on any
    /// adapter) or auto (the GPU when the adapter is not a software one).
    #[arg(long, value_enum, default_value_t = srif_studio::pipeline::splats::train::DeviceChoice::default())]
    pub device: srif_studio::pipeline::splats::train::DeviceChoice,
}

/// Switches back to the fit's earlier behaviour (shared by `srif splats` and `srif run`).
#[derive(clap::Args, Clone, Debug, Default)]
pub struct SplatBehaviourArgs {
    /// Leave the warp at frame 0 free (the fit before the t = 0 anchor; SC-GS's own model).
    #[arg(long)]
    pub free_start: bool,
    /// Let each Gaussian's colour change linearly over t (the frames are height codes, which
    /// change as a Gaussian moves between the shapes' height ranges).
    #[arg(long)]
    pub colour_over_time: bool,
    /// Densify (3DGS's clone and split of Gaussians with large screen-space gradients) every 250
    /// iterations over the first half of the fit, up to 1.5x the Gaussians.
    #[arg(long)]
    pub densify: bool,
    /// How much more often the fit draws the first and last frame than each in-between (1: all
    /// frames alike, the fit before this setting).
    #[arg(long, value_name = "W")]
    pub end_frame_weight: Option<f32>,
    /// Weight of a flattening term (each Gaussian's smallest scale, in pixel footprints), which
    /// makes the Gaussians discs lying on the surface (0: off).
    #[arg(long, value_name = "W")]
    pub flatten: Option<f32>,
    /// Weight of a depth-distortion term (2DGS's: the contributors of each pixel pulled
    /// together in depth, so the surface is one thin layer of Gaussians, not a shell; 0: off).
    /// CPU rasteriser only.
    #[arg(long, value_name = "W")]
    pub depth_distortion: Option<f32>,
    /// A curriculum over time: for this share of the fit the later frames open up one by one,
    /// from the first two to all (0: every frame from the start).
    #[arg(long, value_name = "SHARE")]
    pub time_curriculum: Option<f32>,
    /// Weight of the control nodes' as-rigid-as-possible term at the start of the dynamic phase
    /// (it decays to a tenth by the end; the stage's default 1).
    #[arg(long, value_name = "W")]
    pub node_arap: Option<f32>,
    /// Frequencies of t in the deformation network's input (the default 6).
    #[arg(long, value_name = "N")]
    pub time_frequencies: Option<usize>,
    /// Scale t by this before its encoding (the default 1, at which t = 1 encodes nearly as t = 0).
    #[arg(long, value_name = "S")]
    pub time_scale: Option<f32>,
    /// Let each Gaussian's opacity dip or swell over the in-betweens, never at the two ends
    /// (thin parts the in-betweens lack fade there and stay on the two shapes). Default: on for
    /// a morph the hull reconciled, off otherwise; `--opacity-bump false` turns it off.
    #[arg(long, value_name = "BOOL", num_args = 0..=1, default_missing_value = "true", action = clap::ArgAction::Set)]
    pub opacity_bump: Option<bool>,
    /// Rounds of growing Gaussians where the last frame's masks stay uncovered (parts the
    /// target has that the warp did not carry there), from three quarters of the fit on, the
    /// warp frozen from the first (0: none, the fit before growing; the stage's default 2).
    #[arg(long, value_name = "N")]
    pub grow_rounds: Option<usize>,
    /// Once growing has frozen the warp, let the source's own Gaussians fade out toward the
    /// last frame (parts the source has and the target lacks need not be packed into it).
    /// Default: on for a morph the hull reconciled, off otherwise.
    #[arg(long, value_name = "BOOL", num_args = 0..=1, default_missing_value = "true", action = clap::ArgAction::Set)]
    pub end_fade: Option<bool>,
    /// Weight of the mask term (mean |alpha - mask|) against the colour terms (default 1.5 on a
    /// morph the hull reconciled, 0.5 otherwise). The frames are height codes, dark toward the
    /// shapes' feet, so thin dark parts (legs, hooves) are seen by the mask term more than by
    /// the colour.
    #[arg(long, value_name = "W")]
    pub mask_weight: Option<f32>,
}

impl SplatBehaviourArgs {
    pub fn apply(&self, mut settings: SplatSettings) -> SplatSettings {
        if self.free_start {
            settings.anchor_start = false;
        }
        if self.densify {
            settings.densify_every = 250;
        }
        if self.colour_over_time {
            settings.colour_over_time = true;
        }
        if let Some(w) = self.end_frame_weight {
            settings.end_frame_weight = w;
        }
        if let Some(w) = self.flatten {
            settings.flatten = w;
        }
        if let Some(w) = self.depth_distortion {
            settings.depth_distortion = w;
        }
        if let Some(c) = self.time_curriculum {
            settings.time_curriculum = c;
        }
        if let Some(w) = self.node_arap {
            settings.arap = w;
        }
        if let Some(n) = self.time_frequencies {
            settings.time_frequencies = n;
        }
        if let Some(s) = self.time_scale {
            settings.time_scale = s;
        }
        if let Some(on) = self.opacity_bump {
            settings.opacity_bump = on;
        }
        if let Some(n) = self.grow_rounds {
            settings.grow_rounds = n;
        }
        if let Some(on) = self.end_fade {
            settings.end_fade = on;
        }
        if let Some(w) = self.mask_weight {
            settings.loss.mask = w;
        }
        settings
    }
}

impl SplatsArgs {
    /// The fit these flags ask for over `base` (the fit for the morph's kind of in-betweens).
    pub fn settings(&self, base: SplatSettings) -> SplatSettings {
        self.behaviour.apply(SplatSettings {
            iterations: self.iterations.unwrap_or(base.iterations),
            warmup: self.warmup,
            gaussians: self.gaussians,
            nodes: self.nodes,
            size: self.size,
            seed: self.seed,
            ..base
        })
    }
}

pub fn run(args: SplatsArgs) -> Result<()> {
    if let Some(dir) = &args.import {
        return import_clouds(&args, dir);
    }
    let Some(morph_dir) = &args.morph else { bail!("give a morph folder (or --import DIR)") };
    let morph = read_morph(morph_dir).with_context(|| format!("reading the morph in {}", morph_dir.display()))?;
    let (source, faces) =
        srif_studio::pipeline::splats::source_in_views_frame(&args.source, Some(morph_dir), !args.no_weld)
            .map_err(anyhow::Error::msg)?;
    // The hull's in-betweens get the fit made for them, an imported or per-view morph the
    // plain one (`FitSplats::fit_for`); the flags override either.
    let settings = args.settings(FitSplats::fit_for_morph(&morph));
    let bar = indicatif::ProgressBar::new((settings.warmup + settings.iterations) as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template("{bar:40} {pos}/{len} {msg} {elapsed_precise}")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    let cancel = AtomicBool::new(false);
    // Stage 3 as `srif run` runs it, from the morph folder given and into OUT.
    let extract = ExtractSettings { polish_iterations: args.polish, ..Default::default() };
    let stage = FitSplats { fit: settings, extract, device: args.device };
    let device = stage.device_choice().resolve(srif_studio::render::GpuContext::headless)?;
    eprintln!("fitting on {}", device.describe());
    let result = stage
        .fit_on(
            &device,
            &morph,
            &source,
            &faces,
            Some(&args.out),
            &mut |p, _| match p.phase {
                SplatPhase::Extract => bar.set_message(format!("extracting frame {}/{}", p.iteration, p.total)),
                _ => {
                    bar.set_position(p.iteration as u64);
                    if p.iteration % 20 == 0 {
                        bar.set_message(format!(
                            "{:?} loss {:.4} PSNR {:.1} dB, {} Gaussians",
                            p.phase, p.loss, p.psnr, p.gaussians
                        ));
                    }
                }
            },
            &cancel,
        )
        .map_err(anyhow::Error::msg)?;
    bar.finish_and_clear();
    let per_frame = |values: &[f32]| values.iter().map(|v| format!("{v:.2}")).collect::<Vec<_>>().join(" ");
    println!("per frame, worst view: mask IoU {}", per_frame(&result.report.mask_iou_min_per_frame));
    println!(
        "  the morph's own consistency (the most one shape can reach) {}",
        per_frame(&result.report.morph_consistency_min_per_frame)
    );
    let mean_psnr = result.report.psnr_mean;
    println!(
        "{} Gaussians, {} nodes, mean PSNR {:.2} dB over {} views x {} frames; {} clouds of {} points; wrote {}",
        result.model.len(),
        result.model.nodes.len(),
        mean_psnr,
        result.psnr.len(),
        result.times.len(),
        result.clouds.len(),
        result.clouds.first().map_or(0, |c| c.len()),
        args.out.display()
    );
    Ok(())
}

fn import_clouds(args: &SplatsArgs, dir: &Path) -> Result<()> {
    let shape = load_shape(&args.source, !args.no_weld).map_err(anyhow::Error::msg)?;
    let count = shape.normalized.mesh.vertex_count();
    let normalise = if args.original_frame {
        Some(
            args.cameras
                .as_deref()
                .and_then(|c| source_normalization(c.parent().unwrap_or(Path::new("."))))
                .unwrap_or(shape.normalized.normalization),
        )
    } else {
        None
    };
    let mut files: Vec<(u64, PathBuf)> = std::fs::read_dir(dir)
        .with_context(|| format!("reading {}", dir.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().and_then(|e| e.to_str()).is_some_and(|e| e.eq_ignore_ascii_case("ply")))
        .filter_map(|p| Some((frame_number(p.file_name()?.to_str()?)?, p)))
        .collect();
    files.sort();
    if files.is_empty() {
        bail!("{}: no PLY clouds with a frame number in their names", dir.display());
    }
    let out = args.out.join("guidance");
    std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
    let mut report = Vec::new();
    for (frame, path) in &files {
        let cloud = srif_studio::geometry::io::load_mesh(path, &Default::default())
            .with_context(|| format!("reading {}", path.display()))?;
        let pts: Vec<glam::Vec3> = cloud.mesh.positions.iter().map(|&p| normalise.map_or(p, |s| s.apply(p))).collect();
        let cleaned = clean_cloud(&pts, count);
        let mesh = Mesh { name: format!("frame{frame:02}"), positions: cleaned.clone(), ..Default::default() };
        save_ply(&mesh, &out.join(format!("frame{frame:02}.ply")), PlyEncoding::BinaryLittleEndian)?;
        report.push(
            serde_json::json!({ "frame": frame, "file": path, "points_in": pts.len(), "points_out": cleaned.len() }),
        );
    }
    let doc =
        serde_json::json!({ "format": "srif-splats-import/1", "clouds": report, "normalised": args.original_frame });
    let path = args.out.join("import.json");
    atomic_write(&path, |w| {
        std::io::Write::write_all(w, serde_json::to_string_pretty(&doc).unwrap_or_default().as_bytes())
    })?;
    println!("imported {} clouds ({} points each) into {}", files.len(), count, out.display());
    Ok(())
}

//! `srif morph` (stage 2: the in-between images of every view) and `srif morph-export` (a
//! morph as the SC-GS dataset or the reference's `.npy`).

use super::InputArgs;
use anyhow::{Context, Result, bail};
use srif_studio::app::load_shape;
use srif_studio::pipeline::morph::classical::{Blend, ClassicalMorpher};
use srif_studio::pipeline::morph::consistency::{DEFAULT_MULTIVIEW, Multiview, MultiviewSettings, reconcile_morph};
use srif_studio::pipeline::morph::diffusion::morpher::DiffusionSettings;
use srif_studio::pipeline::morph::diffusion::scheduler::Sampler;
use srif_studio::pipeline::morph::flow2d::FlowParams;
use srif_studio::pipeline::morph::import::{ImportSource, import, parse_views, write_npy};
use srif_studio::pipeline::morph::{read_morph, scgs::write_scgs, write_morph};
use srif_studio::pipeline::run_folder::RunSettings;
use srif_studio::pipeline::stages::RunInputs;
use srif_studio::pipeline::stages::morph::{MorphViews, MorpherSpec};
use srif_studio::pipeline::stages::views::RenderViews;
use srif_studio::pipeline::views::{ViewsSettings, read_views};
use std::path::PathBuf;
use std::sync::atomic::AtomicBool;

#[derive(Clone, Copy, PartialEq, clap::ValueEnum)]
pub enum MorpherArg {
    Classical,
    /// DiffMorpher on a Stable Diffusion model (--model).
    Diffusion,
    Import,
}

/// The classical morpher's settings.
#[derive(clap::Args, Clone, PartialEq)]
pub struct ClassicalArgs {
    /// With --morpher classical: how in-betweens are made. coherent: one map for the frame and
    /// the silhouette interpolated as a shape; splat: the first morpher's average of both
    /// images forward-splatted along their own flows (shows both shapes where the flows disagree).
    #[arg(long, value_enum, default_value_t = Blend::Coherent)]
    pub blend: Blend,
    /// With --morpher classical: mask pieces smaller than this share of the largest piece are
    /// dropped (0 keeps every piece).
    #[arg(long, default_value_t = ClassicalMorpher::default().min_component)]
    pub min_component: f32,
    /// With --morpher classical: a silhouette cut by the frame is bounded by the background in
    /// the frame only, not by the frame's edge (as the first morpher did).
    #[arg(long)]
    pub open_frame_edge: bool,
    /// With --morpher classical: start the optical flow from zero instead of from the affine map
    /// between the two silhouettes' moments (as the first morpher did).
    #[arg(long)]
    pub no_affine_start: bool,
}

impl ClassicalArgs {
    /// `--blend splat --open-frame-edge --no-affine-start` is the first morpher.
    pub fn morpher(&self) -> ClassicalMorpher {
        let params = FlowParams {
            edge_is_boundary: !self.open_frame_edge,
            affine_start: !self.no_affine_start,
            ..Default::default()
        };
        ClassicalMorpher { blend: self.blend, min_component: self.min_component, params }
    }
}

/// How a morph's in-between frames are made to agree across views (after any morpher).
#[derive(clap::Args, Clone, PartialEq)]
pub struct MultiviewArgs {
    /// hull: every in-between mask becomes the projection of one solid (the views' visual hull,
    /// see --hull-tolerance), the colours kept inside it; none: each view as its morpher made it.
    /// Default: none (see BENCHMARKS.md, "One shape across views").
    #[arg(long, value_enum)]
    pub multiview: Option<Multiview>,
    /// With --multiview hull: views a hull cell may fall outside the mask of (where at least four
    /// times as many see it) and still be kept; 0 is the strict visual hull.
    #[arg(long, default_value_t = MultiviewSettings::default().tolerance)]
    pub hull_tolerance: usize,
}

impl MultiviewArgs {
    pub fn settings(&self, morpher: MorpherArg) -> MultiviewSettings {
        // An import is shown as it was made unless asked.
        let default_mode = if morpher == MorpherArg::Import { Multiview::None } else { DEFAULT_MULTIVIEW };
        MultiviewSettings {
            mode: self.multiview.unwrap_or(default_mode),
            tolerance: self.hull_tolerance,
            ..Default::default()
        }
    }
}

/// The diffusion morpher's settings (DiffMorpher's defaults).
#[derive(clap::Args, Clone, PartialEq)]
pub struct DiffusionArgs {
    /// With --morpher diffusion: a diffusers Stable Diffusion folder (unet/, vae/, text_encoder/,
    /// tokenizer/, scheduler/; safetensors), e.g. stabilityai/stable-diffusion-2-1-base.
    #[arg(long, value_name = "SD_DIR")]
    pub model: Option<PathBuf>,
    /// Prompt describing the source renders.
    #[arg(long, default_value = "")]
    pub prompt_source: String,
    /// Prompt describing the target renders.
    #[arg(long, default_value = "")]
    pub prompt_target: String,
    #[arg(long, value_enum, default_value_t = DiffusionSettings::default().sampler)]
    pub sampler: Sampler,
    #[arg(long, default_value_t = DiffusionSettings::default().inference_steps)]
    pub inference_steps: usize,
    /// LoRA training steps per render.
    #[arg(long, default_value_t = DiffusionSettings::default().lora_steps)]
    pub lora_steps: usize,
    #[arg(long, default_value_t = DiffusionSettings::default().lora_rank)]
    pub lora_rank: usize,
    #[arg(long, default_value_t = DiffusionSettings::default().lora_lr)]
    pub lora_lr: f64,
    /// Share of the sampling calls whose self-attention uses the endpoints' (DiffMorpher's lambda).
    #[arg(long, default_value_t = DiffusionSettings::default().attention_lambda)]
    pub attention_lambda: f64,
    /// Plain slerp of the inverted noises, without AdaIN.
    #[arg(long)]
    pub no_adain: bool,
    /// A second pass at alphas that spread the change between frames evenly (DiffMorpher's
    /// reschedule, with MSE in place of LPIPS); twice the sampling.
    #[arg(long)]
    pub reschedule: bool,
    /// The diffusion morpher's seed (its noise and LoRA initialisation).
    #[arg(long, default_value_t = DiffusionSettings::default().seed)]
    pub seed: u64,
}

/// The morph's settings as flags (the diffusion morpher's, the classical one's, the multi-view
/// step's), one group for `srif morph` and `srif run`. [`MorphFlags::unset`] is them parsed
/// from an empty command line: what `srif run --resume` compares the given ones with (the morph
/// is the resumed run's own, so a morph flag given is refused rather than silently ignored; one
/// given at its default value cannot be told apart and is harmless only when the run was made at
/// the defaults too).
#[derive(clap::Args, Clone, PartialEq)]
pub struct MorphFlags {
    #[command(flatten)]
    pub diffusion: DiffusionArgs,
    #[command(flatten)]
    pub classical: ClassicalArgs,
    #[command(flatten)]
    pub multiview: MultiviewArgs,
}

impl MorphFlags {
    pub fn unset() -> MorphFlags {
        #[derive(clap::Parser)]
        struct Nothing {
            #[command(flatten)]
            flags: MorphFlags,
        }
        <Nothing as clap::Parser>::parse_from(["srif"]).flags
    }
}

/// The morpher a command asked for, its settings checked and known before any model is loaded
/// (so that a resumed `srif run` can key the stage without loading Stable Diffusion).
pub fn morpher_spec(kind: MorpherArg, d: &DiffusionArgs, c: &ClassicalArgs) -> Result<MorpherSpec> {
    if !(0.0..1.0).contains(&c.min_component) {
        bail!("--min-component {}: choose a share in [0, 1)", c.min_component);
    }
    Ok(match kind {
        MorpherArg::Diffusion => {
            let Some(model) = &d.model else {
                bail!("--morpher diffusion needs --model SD_DIR: a diffusers Stable Diffusion folder (see the README)")
            };
            MorpherSpec::Diffusion(DiffusionSettings {
                model: model.clone(),
                prompt_source: d.prompt_source.clone(),
                prompt_target: d.prompt_target.clone(),
                sampler: d.sampler,
                inference_steps: d.inference_steps,
                lora_steps: d.lora_steps,
                lora_rank: d.lora_rank,
                lora_lr: d.lora_lr,
                attention_lambda: d.attention_lambda,
                adain: !d.no_adain,
                reschedule: d.reschedule,
                seed: d.seed,
            })
        }
        _ => MorpherSpec::Classical(c.morpher()),
    })
}

#[derive(clap::Args)]
pub struct MorphArgs {
    /// A `srif render` folder, or SRC and TGT meshes (rendered first with the render flags).
    #[arg(required = true, num_args = 1..=2)]
    pub inputs: Vec<PathBuf>,
    #[arg(long)]
    pub out: PathBuf,
    /// Frames per view, both renders included.
    #[arg(long, default_value_t = srif_studio::pipeline::morph::DEFAULT_FRAMES)]
    pub frames: usize,
    #[arg(long, value_enum, default_value_t = MorpherArg::Classical)]
    pub morpher: MorpherArg,
    #[command(flatten)]
    pub morph: MorphFlags,
    /// With --morpher import: a reference `.npy`, a morph folder, or a folder of per-view frame folders.
    #[arg(long)]
    pub from: Option<PathBuf>,
    /// Camera index of each imported view, comma-separated (default: the 16-camera subset).
    #[arg(long)]
    pub views: Option<String>,
    /// With SRC TGT: number of views to render.
    #[arg(long, default_value_t = RunSettings::default().views.views)]
    pub render_views: usize,
    /// With SRC TGT: image side in pixels.
    #[arg(long, default_value_t = RunSettings::default().views.size)]
    pub size: u32,
    #[command(flatten)]
    pub input: InputArgs,
}

pub fn progress_bar(len: u64, what: &str) -> indicatif::ProgressBar {
    let bar = indicatif::ProgressBar::new(len);
    bar.set_style(
        indicatif::ProgressStyle::with_template(&format!("{{bar:40}} {{pos}}/{{len}} {what} {{elapsed_precise}}"))
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    bar
}

pub fn run(args: MorphArgs) -> Result<()> {
    // Settings are checked before anything is rendered.
    let choice = match args.morpher {
        MorpherArg::Import => None,
        kind => Some(morpher_spec(kind, &args.morph.diffusion, &args.morph.classical)?),
    };
    let (views_result, cameras_json) = match args.inputs.as_slice() {
        [dir] => {
            let (v, _) = read_views(dir).with_context(|| format!("reading the views in {}", dir.display()))?;
            (Some(v), Some(dir.join("cameras.json")))
        }
        [source, target] => {
            // Render the views first, into OUT/views, as `srif render` would.
            let views_dir = args.out.join("views");
            let settings = ViewsSettings { views: args.render_views, size: args.size, ..Default::default() };
            let ctx = srif_studio::render::GpuContext::headless()?;
            let run = RunInputs::read(source, target, args.input.alignment()?, !args.input.no_weld, &args.out)
                .map_err(anyhow::Error::msg)?;
            let v = RenderViews { settings }
                .render_into(&ctx, &run, &views_dir, &mut |_, _| {}, &AtomicBool::new(false))
                .map_err(anyhow::Error::msg)?;
            (Some(v), Some(views_dir.join("cameras.json")))
        }
        _ => bail!("give a views folder, or SRC and TGT"),
    };
    let multiview = args.morph.multiview.settings(args.morpher);
    let cancel = AtomicBool::new(false);
    let (result, reconciled) = match choice {
        Some(morpher) => {
            let Some(views) = &views_result else { bail!("morphing needs views") };
            // Stage 2 as `srif run` runs it: the morph, then the reconciliation.
            let stage = MorphViews { frames: args.frames, morpher, multiview };
            let bar = std::sync::Mutex::new(None::<indicatif::ProgressBar>);
            let r = stage
                .morph_reporting(
                    views,
                    &|unit, done, total| {
                        let Ok(mut bar) = bar.lock() else { return };
                        let bar = bar.get_or_insert_with(|| progress_bar(0, unit));
                        bar.set_length(total as u64);
                        bar.set_position(done as u64)
                    },
                    &cancel,
                )
                .map_err(anyhow::Error::msg)?;
            if let Some(bar) = bar.into_inner().ok().flatten() {
                bar.finish_and_clear();
            }
            r
        }
        None => {
            let Some(from) = &args.from else { bail!("--morpher import needs --from PATH") };
            let views = args.views.as_deref().map(parse_views).transpose()?;
            let source = if from.is_file() {
                ImportSource::Npy { path: from.clone(), views }
            } else if from.join("morph.json").is_file() {
                ImportSource::MorphFolder(from.clone())
            } else {
                let mut folders: Vec<PathBuf> = std::fs::read_dir(from)
                    .with_context(|| format!("reading {}", from.display()))?
                    .filter_map(|e| e.ok().map(|e| e.path()))
                    .filter(|p| p.is_dir())
                    .collect();
                folders.sort();
                let Some(views) = views else {
                    bail!("importing frame folders needs --views: the camera index of each folder (in name order)")
                };
                ImportSource::Folders { folders, views }
            };
            let mut r = import(&source)?;
            if let Some(v) = &views_result
                && [v.settings.size, v.settings.size] != r.size
            {
                bail!(
                    "the imported frames are {}x{}, the views {}x{}",
                    r.size[0],
                    r.size[1],
                    v.settings.size,
                    v.settings.size
                );
            }
            let reconciled = reconcile_morph(&mut r, &multiview, &cancel)?;
            (r, reconciled)
        }
    };
    if let Some(r) = reconciled {
        println!(
            "multi-view hull (grid {}): worst view's IoU of its new mask with the morpher's per frame {}",
            r.grid,
            r.kept_iou_min.iter().map(|v| format!("{v:.2}")).collect::<Vec<_>>().join(" ")
        );
    }
    write_morph(&result, &args.out, cameras_json.as_deref().filter(|p| p.is_file()))?;
    println!(
        "wrote {} views x {} frames ({}) to {}",
        result.views.len(),
        result.frame_count(),
        result.morpher,
        args.out.display()
    );
    // At the splat fit's default size: the ceiling of the mask IoU stage 3 can reach per frame.
    let size = srif_studio::pipeline::splats::train::SplatSettings::default().size;
    let consistency = srif_studio::pipeline::morph::consistency::morph_consistency(
        &result,
        size,
        srif_studio::pipeline::splats::consistency_grid(size),
    );
    println!(
        "multi-view consistency per frame (worst view's IoU with the views' visual hull, at {size}²; the most one 3-D shape can reach): {}",
        consistency.iter().map(|c| format!("{:.2}", c.iou_min)).collect::<Vec<_>>().join(" ")
    );
    Ok(())
}

#[derive(clap::Args)]
pub struct MorphExportArgs {
    /// A morph folder (`srif morph --out`).
    pub morph_dir: PathBuf,
    /// Write the SC-GS (Nerfies) dataset here.
    #[arg(long)]
    pub scgs: Option<PathBuf>,
    /// The source mesh (its normalised vertices become points.npy).
    #[arg(long)]
    pub source: Option<PathBuf>,
    /// Write the reference's .npy ([frames, views, H, W, 3] uint8) here.
    #[arg(long)]
    pub npy: Option<PathBuf>,
    #[arg(long)]
    pub no_weld: bool,
}

pub fn run_export(args: MorphExportArgs) -> Result<()> {
    if args.scgs.is_none() && args.npy.is_none() {
        bail!("nothing to export: give --scgs DIR (with --source) or --npy FILE");
    }
    let result = read_morph(&args.morph_dir)?;
    if let Some(dir) = &args.scgs {
        let Some(source) = &args.source else { bail!("--scgs needs --source SRC for points.npy") };
        let shape = load_shape(source, !args.no_weld).map_err(anyhow::Error::msg)?;
        write_scgs(&result, dir, &shape.normalized.mesh.positions)?;
        println!("wrote the SC-GS dataset ({} images) to {}", result.frame_count() * result.views.len(), dir.display());
    }
    if let Some(path) = &args.npy {
        write_npy(&result, path)?;
        println!("wrote {}", path.display());
    }
    Ok(())
}

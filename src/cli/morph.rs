//! `srif morph` (stage 2: the in-between images of every view) and `srif morph-export` (a
//! morph as the SC-GS dataset or the reference's `.npy`).

use super::InputArgs;
use anyhow::{Context, Result, bail};
use srif_studio::app::load_shape;
use srif_studio::pipeline::morph::classical::ClassicalMorpher;
use srif_studio::pipeline::morph::import::{ImportSource, import, parse_views, write_npy};
use srif_studio::pipeline::morph::{Morpher, morph_views, read_morph, scgs::write_scgs, write_morph};
use srif_studio::pipeline::views::{ViewsSettings, read_views};
use std::path::PathBuf;
use std::sync::atomic::AtomicBool;

#[derive(Clone, Copy, clap::ValueEnum)]
pub enum MorpherArg {
    Classical,
    Import,
}

#[derive(clap::Args)]
pub struct MorphArgs {
    /// A `srif render` folder, or SRC and TGT meshes (rendered first with the render flags).
    #[arg(required = true, num_args = 1..=2)]
    pub inputs: Vec<PathBuf>,
    #[arg(long)]
    pub out: PathBuf,
    /// Frames per view, both renders included.
    #[arg(long, default_value_t = 10)]
    pub frames: usize,
    #[arg(long, value_enum, default_value_t = MorpherArg::Classical)]
    pub morpher: MorpherArg,
    /// With --morpher import: a reference `.npy`, a morph folder, or a folder of per-view frame folders.
    #[arg(long)]
    pub from: Option<PathBuf>,
    /// Camera index of each imported view, comma-separated (default: the 16-camera subset).
    #[arg(long)]
    pub views: Option<String>,
    /// With SRC TGT: number of views to render.
    #[arg(long, default_value_t = 16)]
    pub render_views: usize,
    /// With SRC TGT: image side in pixels.
    #[arg(long, default_value_t = 256)]
    pub size: u32,
    #[command(flatten)]
    pub input: InputArgs,
}

fn progress_bar(len: u64, what: &str) -> indicatif::ProgressBar {
    let bar = indicatif::ProgressBar::new(len);
    bar.set_style(indicatif::ProgressStyle::with_template(&format!("{{bar:40}} {{pos}}/{{len}} {what} {{elapsed_precise}}")).unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()));
    bar
}

pub fn run(args: MorphArgs) -> Result<()> {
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
            super::render::render_and_write(&ctx, source, target, &views_dir, &settings, args.input.alignment()?, !args.input.no_weld, &mut |_, _| {})?;
            let (v, _) = read_views(&views_dir)?;
            (Some(v), Some(views_dir.join("cameras.json")))
        }
        _ => bail!("give a views folder, or SRC and TGT"),
    };
    let cancel = AtomicBool::new(false);
    let result = match args.morpher {
        MorpherArg::Classical => {
            let Some(views) = &views_result else { bail!("the classical morpher needs views") };
            let bar = progress_bar(views.cameras.len() as u64, "views");
            let morpher = ClassicalMorpher::default();
            let r = morph_views(views, &morpher as &dyn Morpher, args.frames, &|done, _| bar.set_position(done as u64), &cancel)?;
            bar.finish_and_clear();
            r
        }
        MorpherArg::Import => {
            let Some(from) = &args.from else { bail!("--morpher import needs --from PATH") };
            let views = args.views.as_deref().map(parse_views).transpose()?;
            let source = if from.is_file() {
                ImportSource::Npy { path: from.clone(), views }
            } else if from.join("morph.json").is_file() {
                ImportSource::MorphFolder(from.clone())
            } else {
                let mut folders: Vec<PathBuf> = std::fs::read_dir(from).with_context(|| format!("reading {}", from.display()))?.filter_map(|e| e.ok().map(|e| e.path())).filter(|p| p.is_dir()).collect();
                folders.sort();
                let Some(views) = views else { bail!("importing frame folders needs --views: the camera index of each folder (in name order)") };
                ImportSource::Folders { folders, views }
            };
            let r = import(&source)?;
            if let Some(v) = &views_result
                && [v.settings.size, v.settings.size] != r.size
            {
                bail!("the imported frames are {}x{}, the views {}x{}", r.size[0], r.size[1], v.settings.size, v.settings.size);
            }
            r
        }
    };
    write_morph(&result, &args.out, cameras_json.as_deref().filter(|p| p.is_file()))?;
    println!("wrote {} views x {} frames ({}) to {}", result.views.len(), result.frame_count(), result.morpher, args.out.display());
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

//! `srif render`: stage 1, the height-coded views, depth maps and masks of both shapes.

use super::{CodeArg, InputArgs, ViewShadingArg};
use anyhow::Result;
use srif_studio::app::load_shape;
use srif_studio::geometry::transform::Alignment;
use srif_studio::pipeline::views::{self, ViewsSettings};
use srif_studio::render::GpuContext;
use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;

#[derive(clap::Args)]
pub struct RenderArgs {
    pub source: PathBuf,
    pub target: PathBuf,
    #[arg(long)]
    pub out: PathBuf,
    /// Number of views: 4, 8, 16 (the reference's subset) or 32.
    #[arg(long, default_value_t = 16)]
    pub views: usize,
    /// Image side in pixels (up to 2048).
    #[arg(long, default_value_t = 512)]
    pub size: u32,
    #[arg(long, value_enum, default_value_t = ViewShadingArg::Lit)]
    pub shading: ViewShadingArg,
    /// Height colour code: the paper's (divisor 256) or the reference code's (255).
    #[arg(long, value_enum, default_value_t = CodeArg::Paper)]
    pub code: CodeArg,
    #[arg(long)]
    pub no_antialias: bool,
    #[command(flatten)]
    pub inputs: InputArgs,
}

pub fn run(args: RenderArgs) -> Result<()> {
    let RenderArgs { source, target, out, views, size, shading, code, no_antialias, inputs } = args;
    let settings = ViewsSettings {
        views,
        size,
        shading: match shading {
            ViewShadingArg::Lit => views::ViewShading::Lit,
            ViewShadingArg::Unlit => views::ViewShading::Unlit,
        },
        code: match code {
            CodeArg::Paper => views::HeightCode::Paper,
            CodeArg::Reference => views::HeightCode::Reference,
        },
        antialias: !no_antialias,
    };
    run_render(&source, &target, &out, &settings, &inputs)
}

fn run_render(source: &Path, target: &Path, out: &Path, settings: &ViewsSettings, inputs: &InputArgs) -> Result<()> {
    let ctx = GpuContext::headless()?;
    eprintln!("rendering on {}", ctx.adapter_summary());
    let bar = indicatif::ProgressBar::new(2 * settings.views as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template("{bar:40} {pos}/{len} images  {elapsed_precise}")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    let result =
        render_and_write(&ctx, source, target, out, settings, inputs.alignment()?, !inputs.no_weld, &mut |done, _| {
            bar.set_position(done as u64)
        })?;
    bar.finish_and_clear();
    println!("wrote {} views of both shapes to {}", result.cameras.len(), out.display());
    Ok(())
}

/// Stage 1 as every command runs it: load both shapes (welded or not), render the normalised
/// source and the aligned target, and write the stage directory with each shape's frame.
pub fn render_and_write(
    ctx: &GpuContext,
    source: &Path,
    target: &Path,
    out: &Path,
    settings: &ViewsSettings,
    alignment: Alignment,
    weld: bool,
    progress: &mut dyn FnMut(usize, usize),
) -> Result<views::ViewsResult> {
    let src = load_shape(source, weld).map_err(anyhow::Error::msg)?;
    let tgt = load_shape(target, weld).map_err(anyhow::Error::msg)?;
    let result = views::render_views(
        ctx,
        &src.normalized.mesh,
        &tgt.aligned(&alignment),
        settings,
        progress,
        &AtomicBool::new(false),
    )?;
    let frame = |s: &srif_studio::pipeline::inputs::Shape, a: Option<Alignment>| views::ShapeFrame {
        path: Some(s.loaded.path.clone()),
        normalization: s.normalized.normalization,
        alignment: a,
    };
    views::write_views(&result, out, &frame(&src, None), &frame(&tgt, Some(alignment)))?;
    Ok(result)
}

//! `srif render`: stage 1, the height-coded views, depth maps and masks of both shapes.

use super::InputArgs;
use anyhow::Result;
use srif_studio::pipeline::run_folder::RunSettings;
use srif_studio::pipeline::stages::RunInputs;
use srif_studio::pipeline::stages::views::RenderViews;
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
    #[arg(long, default_value_t = RunSettings::default().views.views)]
    pub views: usize,
    /// Image side in pixels (up to 2048; the paper's is 512).
    #[arg(long, default_value_t = RunSettings::default().views.size)]
    pub size: u32,
    #[arg(long, value_enum, default_value_t = RunSettings::default().views.shading)]
    pub shading: views::ViewShading,
    /// Height colour code: the paper's (divisor 256) or the reference code's (255).
    #[arg(long, value_enum, default_value_t = RunSettings::default().views.code)]
    pub code: views::HeightCode,
    #[arg(long)]
    pub no_antialias: bool,
    #[command(flatten)]
    pub inputs: InputArgs,
}

impl RenderArgs {
    pub fn settings(&self) -> ViewsSettings {
        ViewsSettings {
            views: self.views,
            size: self.size,
            shading: self.shading,
            code: self.code,
            antialias: !self.no_antialias,
        }
    }
}

pub fn run(args: RenderArgs) -> Result<()> {
    run_render(&args.source, &args.target, &args.out, &args.settings(), &args.inputs)
}

fn run_render(source: &Path, target: &Path, out: &Path, settings: &ViewsSettings, inputs: &InputArgs) -> Result<()> {
    let ctx = GpuContext::headless()?;
    eprintln!("rendering on {}", ctx.adapter_summary());
    let bar = indicatif::ProgressBar::new(2 * settings.views as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template("{bar:40} {pos}/{len} images  {elapsed_precise}")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    // Stage 1 as `srif run` runs it, into OUT instead of a run folder's views/.
    let run = RunInputs::read(source, target, inputs.alignment()?, !inputs.no_weld, out).map_err(anyhow::Error::msg)?;
    let figures = RenderViews { settings: *settings }
        .render_into(&ctx, &run, out, &mut |done, _| bar.set_position(done as u64), &AtomicBool::new(false))
        .map_err(anyhow::Error::msg)?;
    bar.finish_and_clear();
    println!("wrote {} views of both shapes to {}", figures.cameras.len(), out.display());
    Ok(())
}

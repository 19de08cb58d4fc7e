//! `srif screenshot`: the real app rendered to a PNG without a display.

use super::write_png;
use anyhow::{Result, bail};
use srif_studio::app::{AppOptions, load_alignment, screenshot::screenshot_with_errors, viewport};
use srif_studio::pipeline::flow::FlowSettings;
use srif_studio::pipeline::run_folder::RunSettings;
use srif_studio::pipeline::views::ViewsSettings;
use std::path::PathBuf;

#[derive(clap::Args)]
pub struct ScreenshotArgs {
    #[arg(long)]
    pub out: PathBuf,
    pub source: Option<PathBuf>,
    pub target: Option<PathBuf>,
    #[arg(long, default_value_t = 1400)]
    pub width: u32,
    #[arg(long, default_value_t = 860)]
    pub height: u32,
    #[arg(long, value_enum, default_value_t = viewport::ViewSettings::default().layout)]
    pub layout: viewport::Layout,
    #[arg(long, value_enum, default_value_t = viewport::ViewSettings::default().shading)]
    pub shading: viewport::ViewShading,
    #[arg(long)]
    pub wireframe: bool,
    /// Alignment JSON (as saved by the app) to apply to the target.
    #[arg(long)]
    pub alignment: Option<PathBuf>,
    /// Which central tab to show.
    #[arg(long, value_enum, default_value_t = srif_studio::app::CentralTab::default())]
    pub tab: srif_studio::app::CentralTab,
    /// Draw the views stage's cameras in the 3D view.
    #[arg(long)]
    pub cameras: bool,
    /// Run the morph stage (classical) once the views are rendered.
    #[arg(long)]
    pub morph: bool,
    /// Fit the splats for this many iterations (after the morph, which this implies).
    #[arg(long)]
    pub splats: Option<usize>,
    /// Image side of the views (and so of the morph frames); with --session, the session's.
    #[arg(long, default_value_t = RunSettings::default().views.size)]
    pub size: u32,
    /// Number of views for the views tab.
    #[arg(long, default_value_t = RunSettings::default().views.views)]
    pub views: usize,
    /// With --morph: how the in-betweens are made to agree across views (see `srif morph`).
    #[arg(long, value_enum)]
    pub multiview: Option<srif_studio::pipeline::morph::consistency::Multiview>,
    /// Train the flow for this many steps before the screenshot.
    #[arg(long)]
    pub flow_steps: Option<usize>,
    /// The timeline's t.
    #[arg(long)]
    pub time: Option<f32>,
    /// Open a session folder first.
    #[arg(long)]
    pub session: Option<PathBuf>,
    /// Ground-truth map (target vertex per source vertex) for --shading gt-error.
    #[arg(long)]
    pub gt: Option<PathBuf>,
    /// Keep duplicate vertices (ground-truth maps index the file's vertices).
    #[arg(long)]
    pub no_weld: bool,
    /// Do not refine after the flow (--flow-steps).
    #[arg(long)]
    pub no_refine: bool,
    /// Click here (x,y in window pixels) before the screenshot: marks a vertex and its match.
    #[arg(long, value_delimiter = ',')]
    pub click: Option<Vec<f32>>,
    /// Landmark pairs to show (and constrain --flow-steps with): two `.vts` files.
    #[arg(long, num_args = 2, value_names = ["SOURCE_VTS", "TARGET_VTS"])]
    pub landmarks: Option<Vec<PathBuf>>,
}

pub fn run(args: ScreenshotArgs) -> Result<()> {
    let ScreenshotArgs {
        out,
        source,
        target,
        width,
        height,
        layout,
        shading,
        wireframe,
        alignment,
        tab,
        cameras,
        morph,
        splats,
        size,
        views: view_count,
        multiview,
        flow_steps,
        time,
        session,
        gt,
        no_weld,
        click,
        no_refine,
        landmarks,
    } = args;
    if source.is_some() != target.is_some() {
        bail!("give both SRC and TGT, or neither for the demo pair");
    }
    let view = viewport::ViewSettings { layout, shading, wireframe, ..Default::default() };
    let alignment = alignment.map(|p| load_alignment(&p)).transpose().map_err(anyhow::Error::msg)?;
    let options = AppOptions {
        source,
        target,
        restore_state: false,
        blocking_load: true,
        view: Some(view),
        alignment,
        tab: Some(tab),
        // A session (or run folder) brings its own views settings: overriding them would make
        // its views, and every stage after them, stale.
        views: session.is_none().then_some(ViewsSettings { views: view_count, size, ..Default::default() }),
        run_morph: morph,
        // The fit made for the morph's kind of in-betweens (per view unless --multiview says).
        run_splats: splats.map(|iterations| srif_studio::pipeline::splats::train::SplatSettings {
            iterations,
            ..srif_studio::pipeline::stages::splats::FitSplats::fit_for(
                multiview.unwrap_or(srif_studio::pipeline::morph::consistency::DEFAULT_MULTIVIEW),
            )
        }),
        show_cameras: cameras,
        flow: flow_steps.map(|steps| FlowSettings {
            steps,
            decay_every: FlowSettings::half_way_decay(steps),
            ..RunSettings::default().flow
        }),
        views_auto: None,
        run_flow: flow_steps.is_some(),
        time,
        session,
        ground_truth: gt,
        weld: no_weld.then_some(false),
        refine_after_flow: no_refine.then_some(false),
        click: match click.as_deref() {
            None => None,
            Some([x, y]) => Some((*x, *y)),
            Some(_) => bail!("--click takes X,Y"),
        },
        landmarks: match landmarks.as_deref() {
            Some([a, b]) => Some((a.clone(), b.clone())),
            _ => None,
        },
        multiview,
    };
    let (image, errors) = screenshot_with_errors(options, width as f32, height as f32).map_err(anyhow::Error::msg)?;
    write_png(&image, &out)?;
    println!("wrote {} ({}x{})", out.display(), image.width(), image.height());
    // The picture exists, but it is not what was asked for: say why and fail.
    if let Some(first) = errors.first() {
        bail!(
            "{first}{}",
            if errors.len() > 1 { format!(" (and {} more errors)", errors.len() - 1) } else { String::new() }
        );
    }
    Ok(())
}

//! `srif`: the SRIF Studio app and its headless commands.

use anyhow::{Context, Result, bail};
use clap::{Parser, Subcommand};
use srif_studio::app::{AppOptions, StudioApp, load_alignment, screenshot::screenshot, viewport};
use srif_studio::geometry::io::{LoadOptions, load_mesh, save_mesh};
use std::path::PathBuf;

#[derive(Parser)]
#[command(name = "srif", version, about = "SRIF Studio: semantic shape registration and morphing")]
struct Cli {
    #[command(subcommand)]
    command: Option<Command>,
    /// Source mesh (opens the bundled demo pair when neither is given).
    source: Option<PathBuf>,
    /// Target mesh.
    target: Option<PathBuf>,
    /// Start fresh instead of restoring the last session's state.
    #[arg(long)]
    fresh: bool,
}

#[derive(Clone, Copy, clap::ValueEnum)]
enum LayoutArg {
    SideBySide,
    Overlay,
}

#[derive(Clone, Copy, clap::ValueEnum)]
enum ShadingArg {
    Lit,
    Flat,
    Height,
    Normals,
    Points,
}

#[derive(Subcommand)]
enum Command {
    /// Render the app window to a PNG without a display.
    Screenshot {
        #[arg(long)]
        out: PathBuf,
        source: Option<PathBuf>,
        target: Option<PathBuf>,
        #[arg(long, default_value_t = 1400)]
        width: u32,
        #[arg(long, default_value_t = 860)]
        height: u32,
        #[arg(long, value_enum, default_value_t = LayoutArg::SideBySide)]
        layout: LayoutArg,
        #[arg(long, value_enum, default_value_t = ShadingArg::Lit)]
        shading: ShadingArg,
        #[arg(long)]
        wireframe: bool,
        /// Alignment JSON (as saved by the app) to apply to the target.
        #[arg(long)]
        alignment: Option<PathBuf>,
    },
    /// Print what a mesh file holds and what is odd about it.
    Info {
        file: PathBuf,
        #[arg(long)]
        weld: bool,
        /// Print JSON instead of text.
        #[arg(long)]
        json: bool,
    },
    /// Convert between mesh formats (by extension: obj, ply, off, glb).
    Convert {
        input: PathBuf,
        output: PathBuf,
        #[arg(long)]
        weld: bool,
    },
    /// Print loading and viewport frame-time benchmarks for this machine.
    Bench {
        /// Smaller sizes, for a quick check.
        #[arg(long)]
        quick: bool,
    },
}

fn main() -> Result<()> {
    env_logger::Builder::from_env(env_logger::Env::default().default_filter_or("warn")).init();
    let cli = Cli::parse();
    match cli.command {
        None => run_app(cli.source, cli.target, !cli.fresh),
        Some(Command::Screenshot { out, source, target, width, height, layout, shading, wireframe, alignment }) => {
            if source.is_some() != target.is_some() {
                bail!("give both SRC and TGT, or neither for the demo pair");
            }
            let view = viewport::ViewSettings {
                layout: match layout {
                    LayoutArg::SideBySide => viewport::Layout::SideBySide,
                    LayoutArg::Overlay => viewport::Layout::Overlay,
                },
                shading: match shading {
                    ShadingArg::Lit => viewport::ViewShading::Lit,
                    ShadingArg::Flat => viewport::ViewShading::Flat,
                    ShadingArg::Height => viewport::ViewShading::Height,
                    ShadingArg::Normals => viewport::ViewShading::Normals,
                    ShadingArg::Points => viewport::ViewShading::Points,
                },
                wireframe,
                ..Default::default()
            };
            let alignment = alignment.map(|p| load_alignment(&p)).transpose().map_err(anyhow::Error::msg)?;
            let options = AppOptions { source, target, restore_state: false, blocking_load: true, view: Some(view), alignment };
            let image = screenshot(options, width as f32, height as f32).map_err(anyhow::Error::msg)?;
            srif_studio::geometry::io::atomic_write(&out, |w| {
                image.write_to(w, image::ImageFormat::Png).map_err(|e| std::io::Error::other(e.to_string()))
            })
            .with_context(|| format!("writing {}", out.display()))?;
            println!("wrote {} ({}x{})", out.display(), image.width(), image.height());
            Ok(())
        }
        Some(Command::Info { file, weld, json }) => {
            let loaded = load_mesh(&file, &LoadOptions { weld, weld_tolerance: 0.0 })?;
            if json {
                println!("{}", serde_json::to_string_pretty(&loaded.report)?);
            } else {
                let r = &loaded.report;
                println!("{} ({})", file.display(), loaded.format.name());
                println!("  vertices   {}", r.vertices);
                println!("  faces      {}", r.faces);
                println!("  components {}", r.components);
                println!("  area       {:.6}", r.area);
                println!("  bbox       {:?} .. {:?}", r.bbox_min, r.bbox_max);
                println!("  normals {} uvs {} colours {} texture {}", r.has_normals, r.has_uvs, r.has_colors, r.has_texture);
                for w in &r.warnings {
                    println!("  warning: {w}");
                }
            }
            Ok(())
        }
        Some(Command::Convert { input, output, weld }) => {
            let loaded = load_mesh(&input, &LoadOptions { weld, weld_tolerance: 0.0 })?;
            save_mesh(&loaded.mesh, &output)?;
            println!("wrote {} ({} vertices, {} faces)", output.display(), loaded.mesh.vertex_count(), loaded.mesh.face_count());
            Ok(())
        }
        Some(Command::Bench { quick }) => srif_studio::bench::run(quick),
    }
}

fn run_app(source: Option<PathBuf>, target: Option<PathBuf>, restore: bool) -> Result<()> {
    if source.is_some() != target.is_some() {
        bail!("give both SRC and TGT, or neither for the demo pair");
    }
    let options = AppOptions { source, target, restore_state: restore, ..Default::default() };
    let native = eframe::NativeOptions {
        viewport: egui::ViewportBuilder::default().with_inner_size([1400.0, 860.0]).with_title("SRIF Studio").with_drag_and_drop(true),
        renderer: eframe::Renderer::Wgpu,
        ..Default::default()
    };
    eframe::run_native("SRIF Studio", native, Box::new(move |cc| Ok(Box::new(StudioApp::new(cc, options)))))
        .map_err(|e| anyhow::anyhow!("the window could not be opened: {e}"))
}

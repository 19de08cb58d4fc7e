//! `srif export`: a registration run (or a session folder) taken away as meshes, glTF and sweeps.

use super::write_png;
use anyhow::{Context, Result, bail};
use srif_studio::geometry::io::save_mesh;
use std::path::PathBuf;

#[derive(clap::Args)]
pub struct ExportArgs {
    /// The output directory of `srif register`.
    pub run_dir: PathBuf,
    /// Morph time for --obj/--ply (0 = source, 1 = registered).
    #[arg(long, default_value_t = 1.0)]
    pub t: f32,
    #[arg(long)]
    pub obj: Option<PathBuf>,
    #[arg(long)]
    pub ply: Option<PathBuf>,
    /// The whole morph: morph targets and an animation over t.
    #[arg(long)]
    pub glb: Option<PathBuf>,
    /// An animated GIF of the t-sweep from a fixed camera.
    #[arg(long)]
    pub gif: Option<PathBuf>,
    /// A folder for the t-sweep as PNG frames.
    #[arg(long)]
    pub png_dir: Option<PathBuf>,
    /// Frames of the sweep (GLB morph targets + 1, GIF and PNG frames).
    #[arg(long, default_value_t = 24)]
    pub frames: usize,
    /// Image size of the sweep.
    #[arg(long, default_value_t = 480)]
    pub size: u32,
}

pub fn run(args: ExportArgs) -> Result<()> {
    let ExportArgs { run_dir, t, obj, ply, glb, gif, png_dir, frames, size } = args;
    use srif_studio::pipeline::export::{RunDir, render_sweep, write_gif, write_morph_glb};
    if !(0.0..=1.0).contains(&t) {
        bail!("--t must lie in [0, 1]");
    }
    if obj.is_none() && ply.is_none() && glb.is_none() && gif.is_none() && png_dir.is_none() {
        bail!("nothing to export: give --obj, --ply, --glb, --gif or --png-dir");
    }
    let run = RunDir::open(&run_dir)?;
    for path in [&obj, &ply].into_iter().flatten() {
        save_mesh(&run.mesh_at(t), path)?;
        println!("wrote {} (t = {t})", path.display());
    }
    if let Some(path) = &glb {
        write_morph_glb(&run, path, frames, 3.0)?;
        println!("wrote {} ({} morph targets)", path.display(), frames.max(2) - 1);
    }
    if gif.is_some() || png_dir.is_some() {
        let images = render_sweep(&run, frames, size, size)?;
        if let Some(dir) = &png_dir {
            std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
            for (k, img) in images.iter().enumerate() {
                let p = dir.join(format!("frame_{k:03}.png"));
                write_png(img, &p)?;
            }
            println!("wrote {} frames to {}", images.len(), dir.display());
        }
        if let Some(path) = &gif {
            write_gif(&images, path, 3000 / images.len().max(1) as u32)?;
            println!("wrote {} ({} frames)", path.display(), images.len());
        }
    }
    Ok(())
}

//! `srif info` and `srif convert`: what a mesh file holds, and conversion between formats.

use anyhow::Result;
use srif_studio::geometry::io::{LoadOptions, load_mesh, save_mesh};
use std::path::PathBuf;

#[derive(clap::Args)]
pub struct InfoArgs {
    pub file: PathBuf,
    #[arg(long)]
    pub weld: bool,
    /// Print JSON instead of text.
    #[arg(long)]
    pub json: bool,
}

pub fn run_info(args: InfoArgs) -> Result<()> {
    let InfoArgs { file, weld, json } = args;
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

#[derive(clap::Args)]
pub struct ConvertArgs {
    pub input: PathBuf,
    pub output: PathBuf,
    #[arg(long)]
    pub weld: bool,
}

pub fn run_convert(args: ConvertArgs) -> Result<()> {
    let ConvertArgs { input, output, weld } = args;
    let loaded = load_mesh(&input, &LoadOptions { weld, weld_tolerance: 0.0 })?;
    save_mesh(&loaded.mesh, &output)?;
    println!(
        "wrote {} ({} vertices, {} faces)",
        output.display(),
        loaded.mesh.vertex_count(),
        loaded.mesh.face_count()
    );
    Ok(())
}

//! `srif`: the SRIF Studio app and its headless commands. This file only parses the command
//! line and hands each subcommand to its module in `src/cli/`.

mod cli;

use anyhow::Result;
use clap::{Parser, Subcommand};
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
    /// Open a session folder (saved with File > Save session).
    #[arg(long)]
    session: Option<PathBuf>,
}

// Parsed once per process: the size of the largest variant's flags costs nothing.
#[allow(clippy::large_enum_variant)]
#[derive(Subcommand)]
enum Command {
    /// Render the app window to a PNG without a display.
    Screenshot(cli::screenshot::ScreenshotArgs),
    /// Stage 1: render K height-coded views, depth maps and masks of both shapes.
    Render(cli::render::RenderArgs),
    /// Stage 2: morph every view's source render into its target render (F frames, both
    /// renders included), or import a morph made elsewhere; writes a morph folder.
    Morph(cli::morph::MorphArgs),
    /// Write a morph folder as the SC-GS (Nerfies) dataset or as the reference's .npy.
    MorphExport(cli::morph::MorphExportArgs),
    /// Stage 3: fit dynamic Gaussians to a morph folder and extract a surface cloud per frame
    /// (the flow's guidance), or import clouds made elsewhere.
    Splats(cli::splats::SplatsArgs),
    /// Every stage in order (views, morph, splats, flow + refinement) into subfolders of OUT;
    /// stages whose folder is up to date are skipped, so an interrupted run resumes.
    Run(cli::run::RunArgs),
    /// Each stage's status, key and figures in a `srif run` folder or an app session folder.
    Status(cli::status::StatusArgs),
    /// Stage 4: fit the flow from source to target (through guidance clouds) and write the
    /// registered mesh, the correspondences and the trajectory.
    Register(cli::register::RegisterArgs),
    /// Take a registration run away: the mesh at t, the whole morph as glTF, a t-sweep.
    Export(cli::export::ExportArgs),
    /// Score registrations on pairs with ground truth (the paper's metrics): runs this
    /// project's registration on every pair and scores any other method's maps given with
    /// --maps; writes results.csv, results.md, curves.png and curves/<pair>.png.
    Eval(cli::eval::EvalArgs),
    /// Print what a mesh file holds and what is odd about it.
    Info(cli::mesh::InfoArgs),
    /// Convert between mesh formats (by extension: obj, ply, off, glb).
    Convert(cli::mesh::ConvertArgs),
    /// Print loading and viewport frame-time benchmarks for this machine.
    Bench(cli::bench::BenchArgs),
}

fn main() -> std::process::ExitCode {
    env_logger::Builder::from_env(env_logger::Env::default().default_filter_or("warn")).init();
    match run(Cli::parse()) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {}", one_line(&e));
            std::process::ExitCode::FAILURE
        }
    }
}

/// The error and its causes on one line, for scripts and people: a cause whose text the message
/// already contains (our errors often quote their source) is not repeated.
fn one_line(e: &anyhow::Error) -> String {
    let mut line = e.to_string();
    for cause in e.chain().skip(1) {
        let text = cause.to_string();
        if !line.contains(&text) {
            line.push_str(": ");
            line.push_str(&text);
        }
    }
    line.replace('\n', " ")
}

fn run(cli: Cli) -> Result<()> {
    match cli.command {
        None => cli::app::run_app(cli.source, cli.target, !cli.fresh, cli.session),
        Some(Command::Screenshot(a)) => cli::screenshot::run(a),
        Some(Command::Render(a)) => cli::render::run(a),
        Some(Command::Morph(a)) => cli::morph::run(a),
        Some(Command::MorphExport(a)) => cli::morph::run_export(a),
        Some(Command::Splats(a)) => cli::splats::run(a),
        Some(Command::Run(a)) => cli::run::run(a),
        Some(Command::Status(a)) => cli::status::status(a),
        Some(Command::Register(a)) => cli::register::run(a),
        Some(Command::Export(a)) => cli::export::run(a),
        Some(Command::Eval(a)) => cli::eval::run(a),
        Some(Command::Info(a)) => cli::mesh::run_info(a),
        Some(Command::Convert(a)) => cli::mesh::run_convert(a),
        Some(Command::Bench(a)) => cli::bench::run(a),
    }
}

//! `srif`: the SRIF Studio app and its headless commands.

use anyhow::{Context, Result, bail};
use clap::{Parser, Subcommand};
use srif_studio::app::{AppOptions, StudioApp, load_alignment, screenshot::screenshot, viewport};
use srif_studio::app::load_shape;
use srif_studio::geometry::io::{LoadOptions, load_mesh, save_mesh};
use srif_studio::geometry::transform::Alignment;
use srif_studio::pipeline::flow::ode::Solver;
use srif_studio::pipeline::flow::{FlowSettings, Regulariser};
use srif_studio::pipeline::refine::RefineSettings;
use srif_studio::pipeline::register::{RegisterOptions, register};
use srif_studio::pipeline::views::{self, ViewsSettings};
use srif_studio::render::GpuContext;
use srif_studio::eval::harness::EvalSettings;
use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;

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
    TextureTransfer,
    PositionTransfer,
    GtError,
}

#[derive(Clone, Copy, clap::ValueEnum)]
enum RegArg {
    Arap,
    Edge,
}

#[derive(Clone, Copy, clap::ValueEnum)]
enum TabArg {
    Viewport,
    Views,
}

#[derive(Clone, Copy, clap::ValueEnum)]
enum ViewShadingArg {
    Lit,
    Unlit,
}

#[derive(Clone, Copy, clap::ValueEnum)]
enum CodeArg {
    Paper,
    Reference,
}

/// The flow's training settings, shared by `register` and `eval`.
#[derive(clap::Args)]
struct FlowArgs {
    #[arg(long, default_value_t = 4000)]
    steps: usize,
    /// Training points (farthest point sampling of the source).
    #[arg(long, default_value_t = 1000)]
    points: usize,
    /// Hidden width (the reference uses 512; 128 is the CPU default).
    #[arg(long, default_value_t = 128)]
    hidden: usize,
    #[arg(long, default_value_t = 1e-3)]
    lr: f64,
    /// Regulariser: arap (the paper) or edge (the reference code).
    #[arg(long, value_enum, default_value_t = RegArg::Arap)]
    regulariser: RegArg,
    /// Adaptive Dormand–Prince instead of RK4 with 8 steps.
    #[arg(long)]
    dopri5: bool,
    #[arg(long, default_value_t = 0)]
    seed: u64,
}

impl FlowArgs {
    fn settings(&self) -> FlowSettings {
        FlowSettings {
            steps: self.steps,
            points: self.points,
            hidden: self.hidden,
            learning_rate: self.lr,
            decay_every: (self.steps / 2).max(1),
            regulariser: match self.regulariser {
                RegArg::Arap => Regulariser::Arap,
                RegArg::Edge => Regulariser::Edge,
            },
            solver: if self.dopri5 { Solver::Dopri5 { atol: 1e-5, rtol: 1e-5, max_steps: 1000 } } else { Solver::default() },
            seed: self.seed,
            ..Default::default()
        }
    }
}

/// How the inputs are prepared: welding and the target's alignment (as the app does it).
#[derive(clap::Args)]
struct InputArgs {
    /// Keep duplicate vertices (the app welds them by default).
    #[arg(long)]
    no_weld: bool,
    /// Alignment JSON saved by the app; the flags below override its fields.
    #[arg(long)]
    alignment: Option<PathBuf>,
    /// Rotation of the target in degrees, X,Y,Z (intrinsic XYZ, as the app's sliders).
    #[arg(long, value_delimiter = ',', allow_negative_numbers = true)]
    rotate: Option<Vec<f32>>,
    /// Axes to flip, e.g. "x" or "yz".
    #[arg(long)]
    flip: Option<String>,
    /// Translation of the target, X,Y,Z (normalised units).
    #[arg(long, value_delimiter = ',', allow_negative_numbers = true)]
    translate: Option<Vec<f32>>,
    /// Uniform scale of the target.
    #[arg(long)]
    scale: Option<f32>,
}

impl InputArgs {
    fn alignment(&self) -> Result<Alignment> {
        let mut a = match &self.alignment {
            Some(p) => load_alignment(p).map_err(anyhow::Error::msg)?,
            None => Alignment::default(),
        };
        let triple = |v: &[f32], flag: &str| -> Result<[f32; 3]> {
            match v {
                [x, y, z] if v.iter().all(|c| c.is_finite()) => Ok([*x, *y, *z]),
                _ => bail!("--{flag} takes three finite numbers: X,Y,Z"),
            }
        };
        if let Some(r) = &self.rotate {
            a.euler_deg = triple(r, "rotate")?;
        }
        if let Some(f) = &self.flip {
            let f = f.to_ascii_lowercase();
            if let Some(c) = f.chars().find(|c| !"xyz".contains(*c)) {
                bail!("--flip takes the letters x, y and z, not '{c}'");
            }
            a.flip = [f.contains('x'), f.contains('y'), f.contains('z')];
        }
        if let Some(t) = &self.translate {
            a.translation = triple(t, "translate")?;
        }
        if let Some(s) = self.scale {
            if !(s.is_finite() && s > 0.0) {
                bail!("--scale must be a positive number");
            }
            a.scale = s;
        }
        Ok(a)
    }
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
        /// Which central tab to show.
        #[arg(long, value_enum, default_value_t = TabArg::Viewport)]
        tab: TabArg,
        /// Draw the views stage's cameras in the 3D view.
        #[arg(long)]
        cameras: bool,
        /// Number of views for the views tab.
        #[arg(long, default_value_t = 16)]
        views: usize,
        /// Train the flow for this many steps before the screenshot.
        #[arg(long)]
        flow_steps: Option<usize>,
        /// The timeline's t.
        #[arg(long)]
        time: Option<f32>,
        /// Open a session folder first.
        #[arg(long)]
        session: Option<PathBuf>,
        /// Ground-truth map (target vertex per source vertex) for --shading gt-error.
        #[arg(long)]
        gt: Option<PathBuf>,
        /// Keep duplicate vertices (ground-truth maps index the file's vertices).
        #[arg(long)]
        no_weld: bool,
        /// Do not refine after the flow (--flow-steps).
        #[arg(long)]
        no_refine: bool,
        /// Click here (x,y in window pixels) before the screenshot: marks a vertex and its match.
        #[arg(long, value_delimiter = ',')]
        click: Option<Vec<f32>>,
    },
    /// Stage 1: render K height-coded views, depth maps and masks of both shapes.
    Render {
        source: PathBuf,
        target: PathBuf,
        #[arg(long)]
        out: PathBuf,
        /// Number of views: 4, 8, 16 (the reference's subset) or 32.
        #[arg(long, default_value_t = 16)]
        views: usize,
        /// Image side in pixels (up to 2048).
        #[arg(long, default_value_t = 512)]
        size: u32,
        #[arg(long, value_enum, default_value_t = ViewShadingArg::Lit)]
        shading: ViewShadingArg,
        /// Height colour code: the paper's (divisor 256) or the reference code's (255).
        #[arg(long, value_enum, default_value_t = CodeArg::Paper)]
        code: CodeArg,
        #[arg(long)]
        no_antialias: bool,
        #[command(flatten)]
        inputs: InputArgs,
    },
    /// Stage 4: fit the flow from source to target (through guidance clouds) and write the
    /// registered mesh, the correspondences and the trajectory.
    Register {
        source: PathBuf,
        target: PathBuf,
        #[arg(long)]
        out: PathBuf,
        /// Folder of intermediate PLY clouds (sorted by the frame number in their names).
        #[arg(long)]
        guidance: Option<PathBuf>,
        #[command(flatten)]
        flow: FlowArgs,
        /// Skip the non-rigid refinement onto the target after the flow.
        #[arg(long)]
        no_refine: bool,
        #[command(flatten)]
        inputs: InputArgs,
    },
    /// Take a registration run away: the mesh at t, the whole morph as glTF, a t-sweep.
    Export {
        /// The output directory of `srif register`.
        run_dir: PathBuf,
        /// Morph time for --obj/--ply (0 = source, 1 = registered).
        #[arg(long, default_value_t = 1.0)]
        t: f32,
        #[arg(long)]
        obj: Option<PathBuf>,
        #[arg(long)]
        ply: Option<PathBuf>,
        /// The whole morph: morph targets and an animation over t.
        #[arg(long)]
        glb: Option<PathBuf>,
        /// An animated GIF of the t-sweep from a fixed camera.
        #[arg(long)]
        gif: Option<PathBuf>,
        /// A folder for the t-sweep as PNG frames.
        #[arg(long)]
        png_dir: Option<PathBuf>,
        /// Frames of the sweep (GLB morph targets + 1, GIF and PNG frames).
        #[arg(long, default_value_t = 24)]
        frames: usize,
        /// Image size of the sweep.
        #[arg(long, default_value_t = 480)]
        size: u32,
    },
    /// Score registrations on pairs with ground truth (the paper's metrics): runs this
    /// project's registration on every pair and scores any other method's maps given with
    /// --maps; writes results.csv, results.md, curves.png and curves/<pair>.png.
    Eval {
        /// Pair list: "source target [gt-map | source-landmarks target-landmarks]" per line.
        pairs: PathBuf,
        #[arg(long)]
        out: PathBuf,
        /// Another method's maps, NAME=DIR with DIR/<source>__<target>/s2t.txt (+ t2s.txt,
        /// time.txt), as bench/peers/run_peers.py writes them. Repeatable.
        #[arg(long)]
        maps: Vec<String>,
        /// Only score the --maps, do not run this project's registration.
        #[arg(long)]
        no_register: bool,
        /// Evaluation points per pair when the ground truth is dense.
        #[arg(long, default_value_t = 200)]
        samples: usize,
        /// Landmark files count vertices from 1.
        #[arg(long)]
        one_based: bool,
        /// Score the flow alone (without the refinement onto the target).
        #[arg(long)]
        no_refine: bool,
        #[command(flatten)]
        flow: FlowArgs,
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
        /// Only the flow training-step benchmark.
        #[arg(long)]
        flow: bool,
        /// Only the scrubbing benchmark (trajectory cache against exact integration).
        #[arg(long)]
        scrub: bool,
        /// JSON of PyTorch timings written by bench/torch_flow.py: print ratios.
        #[arg(long)]
        compare: Option<PathBuf>,
    },
}

fn main() -> Result<()> {
    env_logger::Builder::from_env(env_logger::Env::default().default_filter_or("warn")).init();
    let cli = Cli::parse();
    match cli.command {
        None => run_app(cli.source, cli.target, !cli.fresh, cli.session),
        Some(Command::Screenshot { out, source, target, width, height, layout, shading, wireframe, alignment, tab, cameras, views: view_count, flow_steps, time, session, gt, no_weld, click, no_refine }) => {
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
                    ShadingArg::TextureTransfer => viewport::ViewShading::TextureTransfer,
                    ShadingArg::PositionTransfer => viewport::ViewShading::PositionTransfer,
                    ShadingArg::GtError => viewport::ViewShading::GroundTruthError,
                },
                wireframe,
                ..Default::default()
            };
            let alignment = alignment.map(|p| load_alignment(&p)).transpose().map_err(anyhow::Error::msg)?;
            let tab = match tab {
                TabArg::Viewport => srif_studio::app::CentralTab::Viewport,
                TabArg::Views => srif_studio::app::CentralTab::Views,
            };
            let options = AppOptions {
                source,
                target,
                restore_state: false,
                blocking_load: true,
                view: Some(view),
                alignment,
                tab: Some(tab),
                views: Some(ViewsSettings { views: view_count, ..Default::default() }),
                show_cameras: cameras,
                flow: flow_steps.map(|steps| FlowSettings { steps, decay_every: steps / 2, ..srif_studio::app::interactive_flow_settings() }),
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
            };
            let image = screenshot(options, width as f32, height as f32).map_err(anyhow::Error::msg)?;
            srif_studio::geometry::io::atomic_write(&out, |w| {
                image.write_to(w, image::ImageFormat::Png).map_err(|e| std::io::Error::other(e.to_string()))
            })
            .with_context(|| format!("writing {}", out.display()))?;
            println!("wrote {} ({}x{})", out.display(), image.width(), image.height());
            Ok(())
        }
        Some(Command::Render { source, target, out, views, size, shading, code, no_antialias, inputs }) => {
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
        Some(Command::Register { source, target, out, guidance, flow, no_refine, inputs }) => {
            let steps = flow.steps;
            let flow = flow.settings();
            let options = RegisterOptions {
                flow,
                guidance,
                alignment: inputs.alignment()?,
                refine: (!no_refine).then(RefineSettings::default),
                ..Default::default()
            };
            let weld = !inputs.no_weld;
            let src = load_shape(&source, weld).map_err(anyhow::Error::msg)?;
            let tgt = load_shape(&target, weld).map_err(anyhow::Error::msg)?;
            let bar = indicatif::ProgressBar::new(steps as u64);
            bar.set_style(
                indicatif::ProgressStyle::with_template("{bar:30} {pos}/{len} steps {elapsed_precise} (eta {eta}) {msg}")
                    .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
            );
            let result = register(
                &src,
                &tgt,
                &options,
                &out,
                &mut |p, _| {
                    bar.set_position(p.step as u64);
                    bar.set_message(format!(
                        "loss {:.5} | CD tgt {:.5} src {:.5} inter {:.5} | reg {:.5} | T {:.3}",
                        p.total, p.chamfer_target, p.chamfer_source, p.chamfer_intermediate, p.regulariser, p.end_time
                    ));
                },
                &AtomicBool::new(false),
            )?;
            bar.finish_and_clear();
            let last = result.outcome.history.last().copied().unwrap_or_default();
            if let Some(r) = &result.refinement {
                println!("refinement: Chamfer {:.6} -> {:.6} in {} iterations", r.chamfer_before, r.chamfer_after, r.iterations);
            }
            println!(
                "trained {} steps in {:.1} s: final loss {:.5} (Chamfer to target {:.5}); wrote {}",
                result.outcome.history.len(),
                result.outcome.seconds,
                last.total,
                last.chamfer_target,
                out.display()
            );
            Ok(())
        }
        Some(Command::Export { run_dir, t, obj, ply, glb, gif, png_dir, frames, size }) => {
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
                        srif_studio::geometry::io::atomic_write(&p, |w| img.write_to(w, image::ImageFormat::Png).map_err(|e| std::io::Error::other(e.to_string())))
                            .with_context(|| format!("writing {}", p.display()))?;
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
        Some(Command::Eval { pairs, out, maps, no_register, samples, one_based, no_refine, flow }) => {
            run_eval(&pairs, &out, &maps, no_register, EvalSettings { samples, one_based_landmarks: one_based, ..Default::default() }, || RegisterOptions {
                flow: flow.settings(),
                refine: (!no_refine).then(RefineSettings::default),
                ..Default::default()
            })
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
        Some(Command::Bench { quick, flow, scrub, compare }) => {
            if scrub {
                return srif_studio::bench::scrubbing(quick);
            }
            if !flow {
                srif_studio::bench::run(quick)?;
            }
            srif_studio::bench::flow_steps(quick, compare.as_deref())
        }
    }
}

fn run_eval(pairs: &Path, out: &Path, maps: &[String], no_register: bool, settings: EvalSettings, options: impl Fn() -> RegisterOptions) -> Result<()> {
    use srif_studio::eval::dataset::read_pair_list;
    use srif_studio::eval::harness::{load_pair, read_method_maps, register_pair, score_map, write_outputs};
    let list = read_pair_list(pairs)?;
    let peers: Vec<(String, PathBuf)> = maps
        .iter()
        .map(|m| match m.split_once('=') {
            Some((name, dir)) if !name.is_empty() && !dir.is_empty() => Ok((name.to_string(), PathBuf::from(dir))),
            _ => Err(anyhow::anyhow!("--maps takes NAME=DIR, not '{m}'")),
        })
        .collect::<Result<_>>()?;
    if no_register && peers.is_empty() {
        bail!("nothing to score: --no-register without --maps");
    }
    let options = options();
    let method = if options.refine.is_some() { "srif" } else { "srif (flow only)" };
    let mut scores = Vec::new();
    let mut failures = Vec::new();
    for (k, spec) in list.iter().enumerate() {
        let name = spec.name();
        eprintln!("[{}/{}] {name}", k + 1, list.len());
        let data = match load_pair(spec, &settings) {
            Ok(d) => d,
            Err(e) => {
                eprintln!("  skipped: {e}");
                failures.push(format!("{name}: {e}"));
                continue;
            }
        };
        if !no_register {
            let bar = indicatif::ProgressBar::new(options.flow.steps as u64);
            bar.set_style(
                indicatif::ProgressStyle::with_template("  {bar:30} {pos}/{len} steps {elapsed_precise} {msg}").unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
            );
            let run = register_pair(
                spec,
                &options,
                &out.join("runs").join(&name),
                &mut |p, _| {
                    bar.set_position(p.step as u64);
                    bar.set_message(format!("loss {:.5}", p.total));
                },
                &AtomicBool::new(false),
            );
            bar.finish_and_clear();
            match run {
                Ok((s2t, t2s, seconds)) => {
                    let s = score_map(&data, method, &s2t, Some(&t2s), Some(seconds), &settings);
                    eprintln!("  {method}: mean error {:.4}, {:.1} s", s.mean_error, seconds);
                    scores.push(s);
                }
                Err(e) => {
                    eprintln!("  {method} failed: {e}");
                    failures.push(format!("{method} on {name}: {e}"));
                }
            }
        }
        for (peer, dir) in &peers {
            match read_method_maps(dir, &data) {
                Ok((s2t, t2s, seconds)) => {
                    let s = score_map(&data, peer, &s2t, t2s.as_deref(), seconds, &settings);
                    eprintln!("  {peer}: mean error {:.4}", s.mean_error);
                    scores.push(s);
                }
                Err(e) => {
                    eprintln!("  {peer}: no maps: {e}");
                    failures.push(format!("{peer} on {name}: {e}"));
                }
            }
        }
    }
    if scores.is_empty() {
        bail!("no pair could be scored:\n{}", failures.join("\n"));
    }
    write_outputs(out, &scores, &settings, &failures)?;
    println!("scored {} maps on {} pairs; wrote {}", scores.len(), list.len(), out.join("results.md").display());
    Ok(())
}

fn run_render(source: &Path, target: &Path, out: &Path, settings: &ViewsSettings, inputs: &InputArgs) -> Result<()> {
    let alignment = inputs.alignment()?;
    let weld = !inputs.no_weld;
    let src = load_shape(source, weld).map_err(anyhow::Error::msg)?;
    let tgt = load_shape(target, weld).map_err(anyhow::Error::msg)?;
    let ctx = GpuContext::headless()?;
    eprintln!("rendering on {}", ctx.adapter_summary());
    let bar = indicatif::ProgressBar::new(2 * settings.views as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template("{bar:40} {pos}/{len} images  {elapsed_precise}").unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    let result = views::render_views(
        &ctx,
        &src.normalized.mesh,
        &tgt.aligned(&alignment),
        settings,
        &mut |done, _| bar.set_position(done as u64),
        &AtomicBool::new(false),
    )?;
    bar.finish_and_clear();
    let frame = |s: &srif_studio::pipeline::inputs::Shape, a: Option<Alignment>| views::ShapeFrame {
        path: Some(s.loaded.path.clone()),
        normalization: s.normalized.normalization,
        alignment: a,
    };
    views::write_views(&result, out, &frame(&src, None), &frame(&tgt, Some(alignment)))?;
    println!("wrote {} views of both shapes to {}", result.cameras.len(), out.display());
    Ok(())
}

fn run_app(source: Option<PathBuf>, target: Option<PathBuf>, restore: bool, session: Option<PathBuf>) -> Result<()> {
    if source.is_some() != target.is_some() {
        bail!("give both SRC and TGT, or neither for the demo pair");
    }
    let options = AppOptions { source, target, restore_state: restore, session, ..Default::default() };
    let native = eframe::NativeOptions {
        viewport: egui::ViewportBuilder::default().with_inner_size([1400.0, 860.0]).with_title("SRIF Studio").with_drag_and_drop(true),
        renderer: eframe::Renderer::Wgpu,
        ..Default::default()
    };
    eframe::run_native("SRIF Studio", native, Box::new(move |cc| Ok(Box::new(StudioApp::new(cc, options)))))
        .map_err(|e| anyhow::anyhow!("the window could not be opened: {e}"))
}

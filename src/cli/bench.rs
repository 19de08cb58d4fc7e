//! `srif bench`: loading, frame-time, flow and scrubbing benchmarks for this machine.

use anyhow::Result;
use std::path::PathBuf;

#[derive(clap::Args)]
pub struct BenchArgs {
    /// Smaller sizes, for a quick check.
    #[arg(long)]
    pub quick: bool,
    /// Only the flow training-step benchmark.
    #[arg(long)]
    pub flow: bool,
    /// With --flow: train on this device (gpu or auto: each row on the device beside the CPU,
    /// with the device's share of its peak).
    #[arg(long, value_enum, default_value_t = srif_studio::pipeline::device::DeviceChoice::Cpu)]
    pub device: srif_studio::pipeline::device::DeviceChoice,
    /// Only the scrubbing benchmark (trajectory cache against exact integration).
    #[arg(long)]
    pub scrub: bool,
    /// Only the morph benchmark (stage 2, 16 views x 10 frames at 256² and 512²).
    #[arg(long)]
    pub morph: bool,
    /// Only the splat benchmark (stage 3: rasteriser forward+backward at 128² with 10k
    /// Gaussians, and the demo-sized reconstruction end to end).
    #[arg(long)]
    pub splats: bool,
    /// Only the known-answer morph and splat fidelity benchmark (stages 2-3 on pairs whose
    /// in-between shapes are known: 16 views at 128², 5 frames).
    #[arg(long)]
    pub morph_fidelity: bool,
    /// With --morph-fidelity: also fit splats (stage 3 defaults) to the perfect in-between
    /// renders and to the classical morph of each pair, and score their surface clouds (minutes).
    #[arg(long)]
    pub with_splats: bool,
    /// With --with-splats: fit only to the true in-between renders (not to the morph as well).
    #[arg(long)]
    pub perfect_only: bool,
    /// With --with-splats: the fit's seed (one run is not a figure: compare seeds).
    #[arg(long, default_value_t = 0)]
    pub splat_seed: u64,
    /// With --with-splats: the fit's dynamic iterations (default: `srif splats`' own; the
    /// figures before session 21 were made at 3000).
    #[arg(long, value_name = "N")]
    pub splat_iterations: Option<usize>,
    #[command(flatten)]
    pub splat_behaviour: super::splats::SplatBehaviourArgs,
    /// With --with-splats: extract each fit's clouds again with each of these smoothing
    /// neighbourhoods (the extraction's `smooth_neighbours`; 0: off) and score them too.
    #[arg(long, value_delimiter = ',', value_name = "K,K,...")]
    pub extract_smooth: Vec<usize>,
    /// With --with-splats: extract each fit's clouds again with each of these free-space
    /// tolerances (the extraction's `depth_tolerance`, normalised units) and score them too.
    #[arg(long, value_delimiter = ',', value_name = "D,D,...")]
    pub extract_depth: Vec<f32>,
    /// With --extract-depth: how many other views may see a point in front of their surface
    /// (each tolerance is tried with each of these).
    #[arg(long, value_delimiter = ',', value_name = "N,N,...", default_value = "0")]
    pub extract_depth_disagreements: Vec<usize>,
    /// With --with-splats: extract each fit's clouds again taking each pixel's depth where its
    /// transmittance first falls below each of these (the median: 0.5).
    #[arg(long, value_delimiter = ',', value_name = "T,T,...")]
    pub extract_depth_at: Vec<f32>,
    /// With --with-splats: extract each fit's clouds again taking each pixel's depth where its
    /// Gaussian's density peaks along the pixel's ray (at each --extract-depth-at, or the
    /// default transmittance).
    #[arg(long)]
    pub extract_ray_depth: bool,
    /// With --with-splats: extract each fit's clouds again after fitting each frame's Gaussians
    /// this many more steps to that frame's views alone (the extraction's polish).
    #[arg(long, value_delimiter = ',', value_name = "N,N,...")]
    pub extract_polish: Vec<usize>,
    /// With --morph-fidelity: only the pairs whose names contain this (ellipsoids, translated,
    /// rotated, wuson).
    #[arg(long, value_name = "NAME")]
    pub pair: Option<String>,
    /// With --morph-fidelity: write every figure as JSON here.
    #[arg(long, value_name = "FILE")]
    pub json: Option<PathBuf>,
    /// JSON of PyTorch timings written by bench/torch_flow.py: print ratios.
    #[arg(long)]
    pub compare: Option<PathBuf>,
    /// With --flow: measure each row this many times (alternating the AMX and f32-only kernels where the CPU has AMX) and report the fastest
    #[arg(long, default_value_t = 1)]
    pub rounds: usize,
    /// With --flow: run PyTorch's step (bench/torch_flow.py, with this Python) for each row in
    /// every round, alternating with ours, and compare the fastest of each (this machine's
    /// timings drift between minutes, so figures taken apart are not comparable).
    #[arg(long, value_name = "PYTHON")]
    pub torch_python: Option<PathBuf>,
    /// With --flow: measure only this row of the table, as N,H (repeatable; e.g. --row 2000,512).
    #[arg(long = "row", value_name = "N,H", value_parser = parse_row)]
    pub rows: Vec<(usize, usize)>,
    /// Only the diffusion morpher benchmark (one UNet call, one LoRA step, a view pair), on
    /// --model or the tiny test model.
    #[arg(long)]
    pub diffusion: bool,
    /// With --diffusion: a diffusers Stable Diffusion folder.
    #[arg(long, value_name = "SD_DIR")]
    pub model: Option<PathBuf>,
    /// With --diffusion and no --model: a random model with SD 2.1-base's configuration (the
    /// real cost without the real weights; about 5 GB written to the temporary folder).
    #[arg(long)]
    pub sd21_shaped: bool,
    /// Write the tiny random Stable Diffusion model the tests use (diffusers layout) and the
    /// parity inputs into this folder, then stop (for bench/diffusion_parity.py).
    #[arg(long, value_name = "DIR")]
    pub write_tiny_model: Option<PathBuf>,
}

fn parse_row(text: &str) -> Result<(usize, usize), String> {
    let (n, h) = text
        .split_once(',')
        .ok_or_else(|| format!("'{text}': expected N,H (points and hidden width), e.g. 2000,512"))?;
    let parse = |v: &str| v.trim().parse::<usize>().map_err(|e| format!("'{v}' in '{text}': {e}"));
    Ok((parse(n)?, parse(h)?))
}

pub fn run(args: BenchArgs) -> Result<()> {
    let BenchArgs {
        quick,
        flow,
        device,
        scrub,
        morph,
        splats,
        morph_fidelity,
        with_splats,
        perfect_only,
        splat_seed,
        splat_iterations,
        splat_behaviour,
        extract_smooth,
        extract_depth,
        extract_depth_disagreements,
        extract_depth_at,
        extract_ray_depth,
        extract_polish,
        pair,
        json,
        compare,
        rounds,
        rows,
        torch_python,
        diffusion,
        model,
        sd21_shaped,
        write_tiny_model,
    } = args;
    if morph_fidelity {
        let splats = with_splats.then_some(super::fidelity::SplatRuns {
            perfect_only,
            seed: splat_seed,
            iterations: splat_iterations,
            behaviour: splat_behaviour,
            extract_smooth,
            extract_depth,
            extract_depth_disagreements,
            extract_depth_at,
            extract_ray_depth,
            extract_polish,
        });
        return super::fidelity::run(quick, splats.as_ref(), pair.as_deref(), json.as_deref());
    }
    if diffusion {
        return super::benchmarks::diffusion(model.as_deref(), sd21_shaped, quick);
    }
    if let Some(dir) = write_tiny_model {
        use srif_studio::pipeline::morph::diffusion::sd::tiny;
        tiny::write_tiny_model(&dir, tiny::TINY_SEED)?;
        tiny::write_parity_inputs(&dir)?;
        println!("wrote the tiny model (seed {}) and parity inputs to {}", tiny::TINY_SEED, dir.display());
        return Ok(());
    }
    if splats {
        return super::benchmarks::splats(quick);
    }
    if morph {
        return super::benchmarks::morph(quick);
    }
    if scrub {
        return super::benchmarks::scrubbing(quick);
    }
    if !flow {
        super::benchmarks::run(quick)?;
    }
    super::benchmarks::flow_steps(quick, compare.as_deref(), torch_python.as_deref(), rounds, &rows, device)
}

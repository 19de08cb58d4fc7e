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
    /// Only the scrubbing benchmark (trajectory cache against exact integration).
    #[arg(long)]
    pub scrub: bool,
    /// JSON of PyTorch timings written by bench/torch_flow.py: print ratios.
    #[arg(long)]
    pub compare: Option<PathBuf>,
}

pub fn run(args: BenchArgs) -> Result<()> {
    let BenchArgs { quick, flow, scrub, compare } = args;
    if scrub {
        return srif_studio::bench::scrubbing(quick);
    }
    if !flow {
        srif_studio::bench::run(quick)?;
    }
    srif_studio::bench::flow_steps(quick, compare.as_deref())
}

//! Where a stage computes: the CPU implementations (the references) or a wgpu device.

use serde::{Deserialize, Serialize};

/// Where the user asked a stage to compute (the splat fit's rasteriser, the flow's training).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum DeviceChoice {
    /// The GPU when the adapter is a real one, the CPU on a software one (lavapipe,
    /// llvmpipe, WARP) or none.
    Auto,
    /// The CPU implementation, the reference (the default).
    #[default]
    Cpu,
    /// The compute shaders on the wgpu adapter, whatever it is (lavapipe too: slowly).
    Gpu,
}

/// Whether `ctx`'s adapter is a real GPU (not a CPU device such as lavapipe, llvmpipe or WARP):
/// what `auto` takes.
pub fn is_real_gpu(ctx: &crate::render::GpuContext) -> bool {
    ctx.adapter_info.device_type != wgpu::DeviceType::Cpu
}

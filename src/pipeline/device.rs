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

/// Runs a stage's `work` on `device`, and when that device fails part-way (lost, out of memory,
/// a pass it refuses) and the device came from `auto` (`cpu_on_failure`), once more from the
/// start on `cpu`, saying so in the log: the user asked for a result wherever it can be had.
/// An explicit `gpu` fails with the device's reason instead. Only failures `is_device_failure`
/// names fall back: bad input or a cancel ends the stage as it would on the CPU.
pub(crate) fn or_cpu_on_failure<D, T, E: std::fmt::Display>(
    what: &str,
    device: &D,
    cpu_on_failure: bool,
    cpu: impl FnOnce() -> D,
    is_device_failure: impl Fn(&E) -> bool,
    mut work: impl FnMut(&D) -> Result<T, E>,
) -> Result<T, E> {
    match work(device) {
        Err(e) if cpu_on_failure && is_device_failure(&e) => {
            log::warn!("{what}: {e}; auto runs it again on the CPU");
            work(&cpu())
        }
        done => done,
    }
}

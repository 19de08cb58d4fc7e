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

/// Where a stage computes: its CPU implementation (the reference), or a wgpu device with the
/// stage's pipelines (`P`) built on it. `cpu_on_failure` when `auto` chose the device, so that a
/// device failing part-way has the stage run again on the CPU instead of failing (see
/// [`Compute::run`]). The splat fit's [`FitDevice`](crate::pipeline::splats::train::FitDevice)
/// and the flow's [`FlowDevice`](crate::pipeline::flow::gpu::FlowDevice) are this.
#[derive(Default)]
pub enum Compute<P> {
    #[default]
    Cpu,
    Gpu {
        device: std::sync::Arc<(crate::render::GpuContext, P)>,
        cpu_on_failure: bool,
    },
}

// By hand: the derive would ask the pipelines to be Clone too.
impl<P> Clone for Compute<P> {
    fn clone(&self) -> Self {
        match self {
            Compute::Cpu => Compute::Cpu,
            Compute::Gpu { device, cpu_on_failure } => {
                Compute::Gpu { device: device.clone(), cpu_on_failure: *cpu_on_failure }
            }
        }
    }
}

impl<P> std::fmt::Debug for Compute<P> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.describe())
    }
}

impl<P> Compute<P> {
    /// `pipelines` on `ctx`'s device; a failure there fails the stage.
    pub fn on(ctx: &crate::render::GpuContext, pipelines: P) -> Self {
        Compute::Gpu { device: std::sync::Arc::new((ctx.clone(), pipelines)), cpu_on_failure: false }
    }

    /// The same device as `auto` takes it: should it fail part-way, the stage runs again from
    /// the start on the CPU.
    pub fn or_cpu_on_failure(self) -> Self {
        match self {
            Compute::Gpu { device, .. } => Compute::Gpu { device, cpu_on_failure: true },
            cpu => cpu,
        }
    }

    /// What `auto` computes on, given the device `gpu` made and whether its adapter counts as a
    /// real GPU (`real`: [`is_real_gpu`] outside tests): the device `build` makes there, run again
    /// on the CPU should it fail part-way; the CPU otherwise (no device, a software one, one made
    /// without room for compute, a shader it refuses), a failed build said in the log.
    pub(crate) fn auto<E: std::fmt::Display>(
        what: &str,
        gpu: Result<crate::render::GpuContext, crate::render::RenderError>,
        real: impl Fn(&crate::render::GpuContext) -> bool,
        build: impl FnOnce(&crate::render::GpuContext) -> Result<Self, E>,
    ) -> Self {
        match gpu {
            Ok(ctx) if real(&ctx) => build(&ctx).map(Self::or_cpu_on_failure).unwrap_or_else(|e| {
                log::warn!("{what}: {e}; auto runs it on the CPU instead");
                Compute::Cpu
            }),
            _ => Compute::Cpu,
        }
    }

    /// Whether a failure of this device has the work run again on the CPU (`auto`'s device).
    pub fn falls_back(&self) -> bool {
        matches!(self, Compute::Gpu { cpu_on_failure: true, .. })
    }

    /// Whether this is a device (not the CPU implementation).
    pub fn is_gpu(&self) -> bool {
        matches!(self, Compute::Gpu { .. })
    }

    /// What it is, for reports and logs: "cpu" or the adapter.
    pub fn describe(&self) -> String {
        match self {
            Compute::Cpu => "cpu".into(),
            Compute::Gpu { device, .. } => device.0.adapter_summary(),
        }
    }

    /// Runs a stage's `work` on this device, and when the device fails part-way (lost, out of
    /// memory, a pass it refuses) and came from `auto`, once more from the start on the CPU,
    /// saying so in the log: the user asked for a result wherever it can be had. An explicit
    /// `gpu` fails with the device's reason instead. Only failures `is_device_failure` names fall
    /// back: bad input or a cancel ends the stage as it would on the CPU.
    pub(crate) fn run<T, E: std::fmt::Display>(
        &self,
        what: &str,
        is_device_failure: impl Fn(&E) -> bool,
        mut work: impl FnMut(&Self) -> Result<T, E>,
    ) -> Result<T, E> {
        match work(self) {
            Err(e) if self.falls_back() && is_device_failure(&e) => {
                log::warn!("{what}: {e}; auto runs it again on the CPU");
                work(&Compute::Cpu)
            }
            done => done,
        }
    }
}

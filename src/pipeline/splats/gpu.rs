//! The splat rasteriser's forward pass on a wgpu device (issue #29, first part): projection,
//! binning and the per-tile depth sort stay on the CPU, exactly as [`raster::render`] does
//! them ([`raster::composite_inputs`]); the per-pixel compositing, which is most of a render's
//! work, runs as a compute shader (`shaders/splat_composite.wgsl`, one workgroup per tile).
//! The CPU rasteriser stays the reference: the tests hold this one to it on lavapipe.

use super::raster::{self, RasterCamera, RasterSettings, Splat};
use crate::render::{GpuContext, RenderError, gpu_scope};
use wgpu::util::DeviceExt;

/// A render as the compositing pass returns it.
pub struct GpuRender {
    pub width: u32,
    pub height: u32,
    pub color: Vec<[f32; 3]>,
    /// 1 - final transmittance.
    pub alpha: Vec<f32>,
    /// Camera z of the Gaussian at which transmittance first fell below ½ (0: never).
    pub median_depth: Vec<f32>,
    /// That Gaussian's index among the splats (`u32::MAX`: none).
    pub median_splat: Vec<u32>,
    /// What the backward pass reads: the binned entries and the forward's buffers on the device.
    inputs: raster::CompositeInputs,
    buffers: ForwardBuffers,
}

struct ForwardBuffers {
    entries: wgpu::Buffer,
    tile_start: wgpu::Buffer,
    dims: wgpu::Buffer,
    color_t: wgpu::Buffer,
    median: wgpu::Buffer,
}

impl GpuRender {
    /// Which of `count` splats were in view (binned to a tile), as the CPU render's
    /// `is_visible` says.
    pub(crate) fn visible(&self, count: usize) -> Vec<bool> {
        let mut seen = vec![false; count];
        for e in &self.inputs.entries {
            if let Some(s) = seen.get_mut(e[11] as usize) {
                *s = true;
            }
        }
        seen
    }
}

/// The compositing pipeline and its backward pass, made once per device.
pub struct GpuRasteriser {
    pipeline: wgpu::ComputePipeline,
    layout: wgpu::BindGroupLayout,
    backward_pipeline: wgpu::ComputePipeline,
    backward_layout: wgpu::BindGroupLayout,
    reduction: BackwardReduction,
}

/// How the backward pass sums each tile entry's gradient over the tile's pixels.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum BackwardReduction {
    /// A tree in workgroup memory: any device (9 barriers an entry).
    Workgroup,
    /// Subgroup sums, then the subgroups' sums: devices with subgroups of 4 or more
    /// invocations (2 barriers an entry).
    Subgroups,
}

impl BackwardReduction {
    /// The faster one this device has.
    pub fn best_for(ctx: &GpuContext) -> BackwardReduction {
        if Self::Subgroups.is_available(ctx) { Self::Subgroups } else { Self::Workgroup }
    }

    pub fn is_available(self, ctx: &GpuContext) -> bool {
        match self {
            Self::Workgroup => true,
            // The shader keeps room for 64 subgroups of a 256-invocation workgroup.
            Self::Subgroups => {
                ctx.device.features().contains(wgpu::Features::SUBGROUP) && ctx.adapter_info.subgroup_min_size >= 4
            }
        }
    }

    /// The backward shader with this reduction appended.
    fn shader_source(self) -> String {
        let reduce = match self {
            Self::Workgroup => include_str!("../../../shaders/splat_reduce_workgroup.wgsl"),
            // Naga takes subgroup operations on the device's feature, without `enable subgroups;`.
            Self::Subgroups => include_str!("../../../shaders/splat_reduce_subgroups.wgsl"),
        };
        format!("{}\n{reduce}", include_str!("../../../shaders/splat_backward.wgsl"))
    }
}

fn storage(binding: u32, read_only: bool) -> wgpu::BindGroupLayoutEntry {
    wgpu::BindGroupLayoutEntry {
        binding,
        visibility: wgpu::ShaderStages::COMPUTE,
        ty: wgpu::BindingType::Buffer {
            ty: wgpu::BufferBindingType::Storage { read_only },
            has_dynamic_offset: false,
            min_binding_size: None,
        },
        count: None,
    }
}

fn uniform(binding: u32) -> wgpu::BindGroupLayoutEntry {
    wgpu::BindGroupLayoutEntry {
        binding,
        visibility: wgpu::ShaderStages::COMPUTE,
        ty: wgpu::BindingType::Buffer {
            ty: wgpu::BufferBindingType::Uniform,
            has_dynamic_offset: false,
            min_binding_size: None,
        },
        count: None,
    }
}

fn compute_pipeline(
    device: &wgpu::Device,
    shader: &wgpu::ShaderModule,
    entry_point: &str,
    entries: &[wgpu::BindGroupLayoutEntry],
) -> (wgpu::ComputePipeline, wgpu::BindGroupLayout) {
    let layout =
        device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor { label: Some(entry_point), entries });
    let pipeline_layout = device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
        label: Some(entry_point),
        bind_group_layouts: &[Some(&layout)],
        immediate_size: 0,
    });
    let pipeline = device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
        label: Some(entry_point),
        layout: Some(&pipeline_layout),
        module: shader,
        entry_point: Some(entry_point),
        compilation_options: Default::default(),
        cache: None,
    });
    (pipeline, layout)
}

impl GpuRasteriser {
    /// The rasteriser with the device's best backward reduction ([`BackwardReduction::best_for`]).
    pub fn new(ctx: &GpuContext) -> Result<GpuRasteriser, RenderError> {
        Self::with_reduction(ctx, BackwardReduction::best_for(ctx))
    }

    /// Whether `ctx`'s limits let the compute passes run: seven storage buffers a stage and
    /// 16 x 16 workgroups (a device made for drawing, as eframe's on OpenGL, may allow none).
    pub(crate) fn can_run_on(ctx: &GpuContext) -> Result<(), String> {
        let l = ctx.device.limits();
        if l.max_storage_buffers_per_shader_stage < 7
            || l.max_compute_invocations_per_workgroup < 256
            || l.max_compute_workgroup_size_x < 16
            || l.max_compute_workgroup_size_y < 16
            || l.max_compute_workgroup_storage_size < 10_240
        {
            return Err(format!(
                "{} was made without what the splat compute passes need ({} storage buffers a stage, {} invocations a workgroup)",
                ctx.adapter_summary(),
                l.max_storage_buffers_per_shader_stage,
                l.max_compute_invocations_per_workgroup
            ));
        }
        Ok(())
    }

    /// The rasteriser with a given backward reduction (refused where the device lacks it).
    pub fn with_reduction(ctx: &GpuContext, reduction: BackwardReduction) -> Result<GpuRasteriser, RenderError> {
        Self::can_run_on(ctx).map_err(RenderError::Gpu)?;
        if !reduction.is_available(ctx) {
            return Err(RenderError::Gpu(format!("{reduction:?} reduction: not on {}", ctx.adapter_summary())));
        }
        gpu_scope(ctx, || {
            let device = &ctx.device;
            let shader = device.create_shader_module(wgpu::ShaderModuleDescriptor {
                label: Some("splat_composite.wgsl"),
                source: wgpu::ShaderSource::Wgsl(include_str!("../../../shaders/splat_composite.wgsl").into()),
            });
            let (pipeline, layout) = compute_pipeline(
                device,
                &shader,
                "composite",
                &[storage(0, true), storage(1, true), storage(2, false), storage(3, false), uniform(4)],
            );
            let backward_shader = device.create_shader_module(wgpu::ShaderModuleDescriptor {
                label: Some("splat_backward.wgsl"),
                source: wgpu::ShaderSource::Wgsl(reduction.shader_source().into()),
            });
            let (backward_pipeline, backward_layout) = compute_pipeline(
                device,
                &backward_shader,
                "backward",
                &[
                    storage(0, true),
                    storage(1, true),
                    storage(2, true),
                    storage(3, true),
                    storage(4, false),
                    uniform(5),
                    storage(6, true),
                ],
            );
            Ok(GpuRasteriser { pipeline, layout, backward_pipeline, backward_layout, reduction })
        })
    }

    /// How this rasteriser's backward pass sums gradients.
    pub fn reduction(&self) -> BackwardReduction {
        self.reduction
    }

    /// Render `splats` from `cam` (what [`raster::render`] computes for the forward pass).
    pub fn render(
        &self,
        ctx: &GpuContext,
        cam: &RasterCamera,
        splats: &[Splat],
        settings: &RasterSettings,
    ) -> Result<GpuRender, RenderError> {
        let inputs = raster::composite_inputs(cam, splats, settings);
        let pixels = cam.width as u64 * cam.height as u64;
        let limits = ctx.device.limits();
        let entries_bytes = (inputs.entries.len().max(1) * std::mem::size_of::<raster::CompositeEntry>()) as u64;
        let largest = entries_bytes.max(pixels * 16);
        if largest > limits.max_storage_buffer_binding_size || largest > limits.max_buffer_size {
            return Err(RenderError::Gpu(format!(
                "a {}x{} splat render with {} tile entries needs a {largest}-byte buffer; this device allows {}",
                cam.width,
                cam.height,
                inputs.entries.len(),
                limits.max_storage_buffer_binding_size
            )));
        }
        gpu_scope(ctx, || {
            let device = &ctx.device;
            // An empty buffer cannot be bound: one unused entry stands in for none.
            let entries: &[raster::CompositeEntry] =
                if inputs.entries.is_empty() { &[[0u32; 12]] } else { &inputs.entries };
            let entry_buffer = device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
                label: Some("splat entries"),
                contents: bytemuck::cast_slice(entries),
                usage: wgpu::BufferUsages::STORAGE,
            });
            let start_buffer = device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
                label: Some("tile starts"),
                contents: bytemuck::cast_slice(&inputs.tile_start),
                usage: wgpu::BufferUsages::STORAGE,
            });
            let dims = [cam.width, cam.height, inputs.tiles_x, 0];
            let dims_buffer = device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
                label: Some("composite dims"),
                contents: bytemuck::cast_slice(&dims),
                usage: wgpu::BufferUsages::UNIFORM,
            });
            let output = |label, size| {
                device.create_buffer(&wgpu::BufferDescriptor {
                    label: Some(label),
                    size,
                    usage: wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_SRC,
                    mapped_at_creation: false,
                })
            };
            let color_t = output("colour and transmittance", pixels * 16);
            let median = output("median", pixels * 16);
            let bind_group = device.create_bind_group(&wgpu::BindGroupDescriptor {
                label: Some("splat composite"),
                layout: &self.layout,
                entries: &[
                    wgpu::BindGroupEntry { binding: 0, resource: entry_buffer.as_entire_binding() },
                    wgpu::BindGroupEntry { binding: 1, resource: start_buffer.as_entire_binding() },
                    wgpu::BindGroupEntry { binding: 2, resource: color_t.as_entire_binding() },
                    wgpu::BindGroupEntry { binding: 3, resource: median.as_entire_binding() },
                    wgpu::BindGroupEntry { binding: 4, resource: dims_buffer.as_entire_binding() },
                ],
            });
            let mut encoder =
                device.create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some("splat composite") });
            {
                let mut pass = encoder.begin_compute_pass(&wgpu::ComputePassDescriptor {
                    label: Some("splat composite"),
                    timestamp_writes: None,
                });
                pass.set_pipeline(&self.pipeline);
                pass.set_bind_group(0, &bind_group, &[]);
                pass.dispatch_workgroups(inputs.tiles_x, inputs.tiles_y, 1);
            }
            ctx.queue.submit([encoder.finish()]);
            let colour_words: Vec<f32> = bytemuck::pod_collect_to_vec(&read_buffer(ctx, &color_t, pixels * 16)?);
            let median_words: Vec<u32> = bytemuck::pod_collect_to_vec(&read_buffer(ctx, &median, pixels * 16)?);
            Ok(GpuRender {
                width: cam.width,
                height: cam.height,
                color: colour_words.chunks_exact(4).map(|p| [p[0], p[1], p[2]]).collect(),
                alpha: colour_words.chunks_exact(4).map(|p| 1.0 - p[3]).collect(),
                median_depth: median_words.chunks_exact(4).map(|m| f32::from_bits(m[0])).collect(),
                median_splat: median_words.chunks_exact(4).map(|m| m[1]).collect(),
                buffers: ForwardBuffers {
                    entries: entry_buffer,
                    tile_start: start_buffer,
                    dims: dims_buffer,
                    color_t,
                    median,
                },
                inputs,
            })
        })
    }

    /// Back-propagate dLoss/d(colour) and dLoss/d(alpha) per pixel of `render` (made by
    /// [`GpuRasteriser::render`] from the same camera and splats) to every Gaussian: the
    /// per-pixel walk on the device, the sums per Gaussian and the projection's chain rule on
    /// the CPU ([`raster::backward_from_entries`]), as [`raster::backward`] computes them.
    #[allow(clippy::too_many_arguments)]
    pub fn backward(
        &self,
        ctx: &GpuContext,
        cam: &RasterCamera,
        splats: &[Splat],
        settings: &RasterSettings,
        render: &GpuRender,
        d_color: &[[f32; 3]],
        d_alpha: &[f32],
    ) -> Result<Vec<raster::SplatGrad>, RenderError> {
        let pixels = (render.width * render.height) as usize;
        if d_color.len() != pixels
            || d_alpha.len() != pixels
            || (cam.width, cam.height) != (render.width, render.height)
        {
            return Err(RenderError::Gpu(format!(
                "the gradients ({} colours, {} alphas) are not of the {}x{} render",
                d_color.len(),
                d_alpha.len(),
                render.width,
                render.height
            )));
        }
        let grads_len = render.inputs.entries.len().max(1) * 9;
        let grad_bytes = (grads_len * 4) as u64;
        if grad_bytes > ctx.device.limits().max_storage_buffer_binding_size {
            return Err(RenderError::Gpu(format!(
                "{grad_bytes} bytes of entry gradients: more than this device binds"
            )));
        }
        let entry_grads = gpu_scope(ctx, || {
            let device = &ctx.device;
            let d_pixel: Vec<[f32; 4]> = d_color.iter().zip(d_alpha).map(|(c, &a)| [c[0], c[1], c[2], a]).collect();
            let d_buffer = device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
                label: Some("pixel gradients"),
                contents: bytemuck::cast_slice(&d_pixel),
                usage: wgpu::BufferUsages::STORAGE,
            });
            // Zeroed by wgpu: entries no pixel walked keep a zero gradient.
            let grads = device.create_buffer(&wgpu::BufferDescriptor {
                label: Some("entry gradients"),
                size: grad_bytes,
                usage: wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_SRC,
                mapped_at_creation: false,
            });
            let b = &render.buffers;
            let bind_group = device.create_bind_group(&wgpu::BindGroupDescriptor {
                label: Some("splat backward"),
                layout: &self.backward_layout,
                entries: &[
                    wgpu::BindGroupEntry { binding: 0, resource: b.entries.as_entire_binding() },
                    wgpu::BindGroupEntry { binding: 1, resource: b.tile_start.as_entire_binding() },
                    wgpu::BindGroupEntry { binding: 2, resource: d_buffer.as_entire_binding() },
                    wgpu::BindGroupEntry { binding: 3, resource: b.color_t.as_entire_binding() },
                    wgpu::BindGroupEntry { binding: 4, resource: grads.as_entire_binding() },
                    wgpu::BindGroupEntry { binding: 5, resource: b.dims.as_entire_binding() },
                    wgpu::BindGroupEntry { binding: 6, resource: b.median.as_entire_binding() },
                ],
            });
            let mut encoder =
                device.create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some("splat backward") });
            {
                let mut pass = encoder.begin_compute_pass(&wgpu::ComputePassDescriptor {
                    label: Some("splat backward"),
                    timestamp_writes: None,
                });
                pass.set_pipeline(&self.backward_pipeline);
                pass.set_bind_group(0, &bind_group, &[]);
                pass.dispatch_workgroups(render.inputs.tiles_x, render.inputs.tiles_y, 1);
            }
            ctx.queue.submit([encoder.finish()]);
            let words: Vec<f32> = bytemuck::pod_collect_to_vec(&read_buffer(ctx, &grads, grad_bytes)?);
            Ok::<_, RenderError>(words)
        })?;
        let per_entry: Vec<raster::EntryGrad> = entry_grads
            .chunks_exact(9)
            .take(render.inputs.entries.len())
            .map(|c| [c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7], c[8]])
            .collect();
        Ok(raster::backward_from_entries(cam, splats, settings, &render.inputs, &per_entry))
    }
}

/// A storage buffer's bytes, copied to a mappable one and read back.
fn read_buffer(ctx: &GpuContext, buffer: &wgpu::Buffer, size: u64) -> Result<Vec<u8>, RenderError> {
    let staging = ctx.device.create_buffer(&wgpu::BufferDescriptor {
        label: Some("splat readback"),
        size,
        usage: wgpu::BufferUsages::COPY_DST | wgpu::BufferUsages::MAP_READ,
        mapped_at_creation: false,
    });
    let mut encoder = ctx.device.create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some("readback") });
    encoder.copy_buffer_to_buffer(buffer, 0, &staging, 0, size);
    ctx.queue.submit([encoder.finish()]);
    let (tx, rx) = std::sync::mpsc::channel();
    staging.slice(..).map_async(wgpu::MapMode::Read, move |r| {
        let _ = tx.send(r);
    });
    ctx.device.poll(wgpu::PollType::wait_indefinitely()).map_err(|e| RenderError::Readback(e.to_string()))?;
    rx.recv().map_err(|e| RenderError::Readback(e.to_string()))?.map_err(|e| RenderError::Readback(e.to_string()))?;
    let data = staging.get_mapped_range(..).map_err(|e| RenderError::Readback(e.to_string()))?;
    let out = data.to_vec();
    drop(data);
    staging.unmap();
    Ok(out)
}

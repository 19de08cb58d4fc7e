//! The splat rasteriser on a wgpu device (issue #29): projection, binning and the depth sort
//! ([`gpu_bin`](super::gpu_bin): a radix sort of the (tile, depth) keys), the per-pixel
//! compositing (`shaders/splat_composite.wgsl`, one workgroup per tile), its backward walk
//! (`shaders/splat_backward.wgsl`) and each Gaussian's gradient through its projection, all as
//! compute shaders; the CPU sends the Gaussians and reads back the images or the gradients.
//! The CPU rasteriser ([`raster`]) stays the reference: the tests hold this one to it on lavapipe.

use super::gpu_bin::{Bins, ENTRY_WGSL, GpuBinner, with_entry};
use super::raster::{self, RasterCamera, RasterSettings, Splat};
use crate::render::{GpuContext, RenderError, gpu_scope, read_range, read_ranges, storage_entry as storage};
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
    /// Per Gaussian, whether it was in view (projected in front of the camera, inside the
    /// frame), as the CPU render's `is_visible` says.
    visible: Vec<bool>,
    /// What the backward pass reads: the binned entries and the forward's buffers on the device.
    bins: Bins,
    dims: wgpu::Buffer,
    color_t: wgpu::Buffer,
    median: wgpu::Buffer,
}

impl GpuRender {
    /// Which of `count` splats were in view.
    pub(crate) fn visible(&self, count: usize) -> Vec<bool> {
        (0..count).map(|i| self.visible.get(i).copied().unwrap_or(false)).collect()
    }

    /// Every tile's list of Gaussians (their indices, nearest first) as the device binned and
    /// sorted them, tiles row-major: what the tests hold against the CPU's binning.
    pub fn tile_lists(&self, ctx: &GpuContext) -> Result<Vec<Vec<u32>>, RenderError> {
        let tiles = (self.bins.tiles_x * self.bins.tiles_y) as usize;
        let start: Vec<u32> =
            bytemuck::pod_collect_to_vec(&read_range(ctx, &self.bins.tile_start, 0, (tiles as u64 + 1) * 4)?);
        let entries: Vec<u32> = if self.bins.pairs == 0 {
            Vec::new()
        } else {
            bytemuck::pod_collect_to_vec(&read_range(ctx, &self.bins.entries, 0, self.bins.pairs as u64 * 48)?)
        };
        Ok((0..tiles)
            .map(|t| (start[t]..start[t + 1]).filter_map(|k| entries.get(k as usize * 12 + 11).copied()).collect())
            .collect())
    }
}

/// The compositing pipeline and its backward pass, made once per device.
pub struct GpuRasteriser {
    pipeline: wgpu::ComputePipeline,
    layout: wgpu::BindGroupLayout,
    backward_pipeline: wgpu::ComputePipeline,
    backward_layout: wgpu::BindGroupLayout,
    reduction: BackwardReduction,
    binner: GpuBinner,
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
        format!("{}\n{}\n{reduce}", ENTRY_WGSL, include_str!("../../../shaders/splat_backward.wgsl"))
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

    /// Whether `ctx`'s limits let the compute passes run: seven storage buffers a stage, 16 x 16
    /// workgroups and room for the compositing's batch of 256 entries (12 KiB) in workgroup
    /// memory (a device made for drawing, as eframe's on OpenGL, may allow none).
    pub(crate) fn can_run_on(ctx: &GpuContext) -> Result<(), String> {
        let l = ctx.device.limits();
        if l.max_storage_buffers_per_shader_stage < 7
            || l.max_compute_invocations_per_workgroup < 256
            || l.max_compute_workgroup_size_x < 16
            || l.max_compute_workgroup_size_y < 16
            || l.max_compute_workgroup_storage_size < 12_800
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
                source: wgpu::ShaderSource::Wgsl(
                    with_entry(include_str!("../../../shaders/splat_composite.wgsl")).into(),
                ),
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
            let binner = GpuBinner::new(ctx)?;
            Ok(GpuRasteriser { pipeline, layout, backward_pipeline, backward_layout, reduction, binner })
        })
    }

    /// How this rasteriser's backward pass sums gradients.
    pub fn reduction(&self) -> BackwardReduction {
        self.reduction
    }

    /// The stable radix sort the binning uses, on its own: the input positions in the order
    /// that sorts the keys `(hi[i], lo[i])`, ties by position (what the tests hold against the
    /// CPU's sort).
    pub fn sort_order(&self, ctx: &GpuContext, hi: &[u32], lo: &[u32]) -> Result<Vec<u32>, RenderError> {
        self.binner.sort_order(ctx, hi, lo)
    }

    /// Render `splats` from `cam` (what [`raster::render`] computes for the forward pass).
    pub fn render(
        &self,
        ctx: &GpuContext,
        cam: &RasterCamera,
        splats: &[Splat],
        settings: &RasterSettings,
    ) -> Result<GpuRender, RenderError> {
        let pixels = cam.width as u64 * cam.height as u64;
        if pixels == 0 {
            return Err(RenderError::Gpu(format!("a {}x{} splat render has no pixels", cam.width, cam.height)));
        }
        let limits = ctx.device.limits();
        if pixels * 16 > limits.max_storage_buffer_binding_size || pixels * 16 > limits.max_buffer_size {
            return Err(RenderError::Gpu(format!(
                "a {}x{} splat render needs a {}-byte buffer; this device allows {}",
                cam.width,
                cam.height,
                pixels * 16,
                limits.max_storage_buffer_binding_size
            )));
        }
        let bins = self.binner.bin(ctx, cam, splats, settings)?;
        gpu_scope(ctx, || {
            let device = &ctx.device;
            let dims = [cam.width, cam.height, bins.tiles_x, 0];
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
            let color_t = output("colour and transmittance", pixels.max(1) * 16);
            let median = output("median", pixels.max(1) * 16);
            let bind_group = device.create_bind_group(&wgpu::BindGroupDescriptor {
                label: Some("splat composite"),
                layout: &self.layout,
                entries: &[
                    wgpu::BindGroupEntry { binding: 0, resource: bins.entries.as_entire_binding() },
                    wgpu::BindGroupEntry { binding: 1, resource: bins.tile_start.as_entire_binding() },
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
                pass.dispatch_workgroups(bins.tiles_x, bins.tiles_y, 1);
            }
            ctx.queue.submit([encoder.finish()]);
            let read = read_ranges(
                ctx,
                &[(&color_t, 0, pixels * 16), (&median, 0, pixels * 16), (&bins.rects, 0, bins.gaussians as u64 * 16)],
            )?;
            let colour_words: Vec<f32> = bytemuck::pod_collect_to_vec(&read[0]);
            let median_words: Vec<u32> = bytemuck::pod_collect_to_vec(&read[1]);
            let rects: Vec<u32> = bytemuck::pod_collect_to_vec(&read[2]);
            Ok(GpuRender {
                width: cam.width,
                height: cam.height,
                color: colour_words.chunks_exact(4).map(|p| [p[0], p[1], p[2]]).collect(),
                alpha: colour_words.chunks_exact(4).map(|p| 1.0 - p[3]).collect(),
                median_depth: median_words.chunks_exact(4).map(|m| f32::from_bits(m[0])).collect(),
                median_splat: median_words.chunks_exact(4).map(|m| m[1]).collect(),
                visible: rects.chunks_exact(4).take(splats.len()).map(|r| r[0] < r[1]).collect(),
                bins,
                dims: dims_buffer,
                color_t,
                median,
            })
        })
    }

    /// Back-propagate dLoss/d(colour) and dLoss/d(alpha) per pixel of `render` (made by
    /// [`GpuRasteriser::render`] from the same camera and splats) to every Gaussian, as
    /// [`raster::backward`] computes it: the per-pixel walk sums each tile entry's gradient, then
    /// each Gaussian's entries are summed and taken through its projection, all on the device.
    #[allow(clippy::too_many_arguments)]
    pub fn backward(
        &self,
        ctx: &GpuContext,
        cam: &RasterCamera,
        splats: &[Splat],
        _settings: &RasterSettings,
        render: &GpuRender,
        d_color: &[[f32; 3]],
        d_alpha: &[f32],
    ) -> Result<Vec<raster::SplatGrad>, RenderError> {
        let pixels = (render.width * render.height) as usize;
        if d_color.len() != pixels
            || d_alpha.len() != pixels
            || (cam.width, cam.height) != (render.width, render.height)
            || splats.len() != render.bins.gaussians as usize
        {
            return Err(RenderError::Gpu(format!(
                "the gradients ({} colours, {} alphas, {} Gaussians) are not of the {}x{} render of {} Gaussians",
                d_color.len(),
                d_alpha.len(),
                splats.len(),
                render.width,
                render.height,
                render.bins.gaussians
            )));
        }
        let grads_len = render.bins.pairs.max(1) as u64 * 9;
        let grad_bytes = grads_len * 4;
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
                contents: bytemuck::cast_slice(if d_pixel.is_empty() { &[[0.0f32; 4]] } else { &d_pixel }),
                usage: wgpu::BufferUsages::STORAGE,
            });
            // Zeroed by wgpu: entries no pixel walked keep a zero gradient.
            let grads = device.create_buffer(&wgpu::BufferDescriptor {
                label: Some("entry gradients"),
                size: grad_bytes,
                usage: wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_SRC,
                mapped_at_creation: false,
            });
            let b = &render.bins;
            let bind_group = device.create_bind_group(&wgpu::BindGroupDescriptor {
                label: Some("splat backward"),
                layout: &self.backward_layout,
                entries: &[
                    wgpu::BindGroupEntry { binding: 0, resource: b.entries.as_entire_binding() },
                    wgpu::BindGroupEntry { binding: 1, resource: b.tile_start.as_entire_binding() },
                    wgpu::BindGroupEntry { binding: 2, resource: d_buffer.as_entire_binding() },
                    wgpu::BindGroupEntry { binding: 3, resource: render.color_t.as_entire_binding() },
                    wgpu::BindGroupEntry { binding: 4, resource: grads.as_entire_binding() },
                    wgpu::BindGroupEntry { binding: 5, resource: render.dims.as_entire_binding() },
                    wgpu::BindGroupEntry { binding: 6, resource: render.median.as_entire_binding() },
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
                pass.dispatch_workgroups(b.tiles_x, b.tiles_y, 1);
            }
            ctx.queue.submit([encoder.finish()]);
            Ok::<_, RenderError>(grads)
        })?;
        self.binner.gaussian_grads(ctx, &render.bins, &entry_grads)
    }
}

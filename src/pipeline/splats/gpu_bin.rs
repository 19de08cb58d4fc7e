//! The splat rasteriser's projection, binning and depth sort on a wgpu device (issue #29), and
//! the backward pass's last part (each Gaussian's entries summed, then through its EWA
//! projection), so that a render's only traffic with the CPU is the Gaussians going up, one
//! pair count coming back, and the images or gradients at the end.
//!
//! What it computes is what [`raster::render`](super::raster::render) computes before and after
//! its per-pixel loops (`shaders/splat_bin.wgsl`): each Gaussian projected and culled as there,
//! listed on the tiles it can reach (a wider margin than the CPU's, so every pair the CPU lists
//! is listed here too, and the per-pixel test still decides), the pairs ordered by tile, depth and
//! Gaussian with a stable radix sort of the 64-bit key (`shaders/radix_sort.wgsl`), which is the
//! order the CPU's one integer key sort gives.

use super::raster::{RasterCamera, RasterSettings, Splat, SplatGrad, TILE};
use crate::render::{GpuContext, RenderError, gpu_scope, read_range};
use glam::{Mat3, Vec3};
use wgpu::util::DeviceExt;

/// The structs the splat shaders share (`shaders/splat_entry.wgsl`), put before each of them.
pub(crate) const ENTRY_WGSL: &str = include_str!("../../../shaders/splat_entry.wgsl");

/// A splat shader with the shared structs before it.
pub(crate) fn with_entry(source: &str) -> String {
    format!("{ENTRY_WGSL}\n{source}")
}

/// Invocations in a workgroup of every pass here.
const GROUP: u32 = 256;
/// Words of one Gaussian as the projection reads it.
const SPLAT_WORDS: usize = 20;
/// Words of one Gaussian's gradient as the device writes it.
const GRAD_WORDS: usize = 24;
/// Words of one compositing entry (`raster::CompositeEntry`).
const ENTRY_BYTES: u64 = 48;

/// The compute pipelines, made once per device.
pub(crate) struct GpuBinner {
    project: wgpu::ComputePipeline,
    emit: wgpu::ComputePipeline,
    ranges: wgpu::ComputePipeline,
    gather: wgpu::ComputePipeline,
    gaussian_grads: wgpu::ComputePipeline,
    scan: wgpu::ComputePipeline,
    histogram: wgpu::ComputePipeline,
    scatter: wgpu::ComputePipeline,
}

/// One binned render's buffers on the device.
pub(crate) struct Bins {
    pub(crate) splats: wgpu::Buffer,
    pub(crate) camera: wgpu::Buffer,
    /// Per Gaussian its tile rectangle (all zero: culled).
    pub(crate) rects: wgpu::Buffer,
    /// Per Gaussian its first pair, and the pair count last.
    offsets: wgpu::Buffer,
    /// Per pair its place in the sorted order.
    pair_slot: wgpu::Buffer,
    /// The sorted entries the compositing reads, tile by tile.
    pub(crate) entries: wgpu::Buffer,
    /// Tile t's entries are `tile_start[t]..tile_start[t + 1]`.
    pub(crate) tile_start: wgpu::Buffer,
    pub(crate) pairs: u32,
    pub(crate) gaussians: u32,
    pub(crate) tiles_x: u32,
    pub(crate) tiles_y: u32,
}

fn pipeline(device: &wgpu::Device, module: &wgpu::ShaderModule, entry_point: &str) -> wgpu::ComputePipeline {
    device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
        label: Some(entry_point),
        // The layout each entry point's own bindings imply.
        layout: None,
        module,
        entry_point: Some(entry_point),
        compilation_options: Default::default(),
        cache: None,
    })
}

fn bind(device: &wgpu::Device, pipeline: &wgpu::ComputePipeline, buffers: &[(u32, &wgpu::Buffer)]) -> wgpu::BindGroup {
    let entries: Vec<wgpu::BindGroupEntry> = buffers
        .iter()
        .map(|&(binding, buffer)| wgpu::BindGroupEntry { binding, resource: buffer.as_entire_binding() })
        .collect();
    device.create_bind_group(&wgpu::BindGroupDescriptor {
        label: Some("splat binning"),
        layout: &pipeline.get_bind_group_layout(0),
        entries: &entries,
    })
}

/// A zeroed storage buffer of `words` 32-bit words (at least one: an empty buffer cannot be bound).
fn words_buffer(device: &wgpu::Device, label: &str, words: u64) -> wgpu::Buffer {
    device.create_buffer(&wgpu::BufferDescriptor {
        label: Some(label),
        size: words.max(1) * 4,
        usage: wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_SRC | wgpu::BufferUsages::COPY_DST,
        mapped_at_creation: false,
    })
}

fn uniform_words(device: &wgpu::Device, label: &str, words: &[u32]) -> wgpu::Buffer {
    device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
        label: Some(label),
        contents: bytemuck::cast_slice(words),
        usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
    })
}

fn dispatch(pass: &mut wgpu::ComputePass, pipeline: &wgpu::ComputePipeline, group: &wgpu::BindGroup, workgroups: u32) {
    if workgroups == 0 {
        return;
    }
    pass.set_pipeline(pipeline);
    pass.set_bind_group(0, group, &[]);
    pass.dispatch_workgroups(workgroups, 1, 1);
}

/// The (hi, lo, value) arrays a sort works in, two of each to ping-pong, and its histograms.
struct SortBuffers {
    hi: [wgpu::Buffer; 2],
    lo: [wgpu::Buffer; 2],
    val: [wgpu::Buffer; 2],
    hist: wgpu::Buffer,
}

impl SortBuffers {
    fn new(device: &wgpu::Device, n: u32) -> SortBuffers {
        let words = n as u64;
        let make = |label| [words_buffer(device, label, words), words_buffer(device, label, words)];
        SortBuffers {
            hi: make("sort keys (high words)"),
            lo: make("sort keys (low words)"),
            val: make("sort values"),
            hist: words_buffer(device, "sort histograms", n.div_ceil(GROUP) as u64 * 256 + 1),
        }
    }
}

/// Significant bits of `v` (0 for 0).
fn bits(v: u32) -> u32 {
    32 - v.leading_zeros()
}

impl GpuBinner {
    pub(crate) fn new(ctx: &GpuContext) -> Result<GpuBinner, RenderError> {
        gpu_scope(ctx, || {
            let device = &ctx.device;
            let bin = device.create_shader_module(wgpu::ShaderModuleDescriptor {
                label: Some("splat_bin.wgsl"),
                source: wgpu::ShaderSource::Wgsl(with_entry(include_str!("../../../shaders/splat_bin.wgsl")).into()),
            });
            let sort = device.create_shader_module(wgpu::ShaderModuleDescriptor {
                label: Some("radix_sort.wgsl"),
                source: wgpu::ShaderSource::Wgsl(include_str!("../../../shaders/radix_sort.wgsl").into()),
            });
            Ok(GpuBinner {
                project: pipeline(device, &bin, "project"),
                emit: pipeline(device, &bin, "emit"),
                ranges: pipeline(device, &bin, "ranges"),
                gather: pipeline(device, &bin, "gather"),
                gaussian_grads: pipeline(device, &bin, "gaussian_grads"),
                scan: pipeline(device, &sort, "scan"),
                histogram: pipeline(device, &sort, "histogram"),
                scatter: pipeline(device, &sort, "scatter"),
            })
        })
    }

    /// More workgroups than one dispatch may have: refused with the sizes, not failed on the device.
    fn check_workgroups(ctx: &GpuContext, what: &str, items: u32) -> Result<(), RenderError> {
        let most = ctx.device.limits().max_compute_workgroups_per_dimension;
        if items.div_ceil(GROUP) > most {
            return Err(RenderError::Gpu(format!(
                "{items} {what} need {} workgroups of {GROUP}; this device dispatches at most {most}",
                items.div_ceil(GROUP)
            )));
        }
        Ok(())
    }

    fn check_bytes(ctx: &GpuContext, what: &str, bytes: u64) -> Result<(), RenderError> {
        let l = ctx.device.limits();
        let most = l.max_storage_buffer_binding_size.min(l.max_buffer_size);
        if bytes > most {
            return Err(RenderError::Gpu(format!("{what} need a {bytes}-byte buffer; this device allows {most}")));
        }
        Ok(())
    }

    /// Encode the sort of `n` (hi, lo, value) triples held in `bufs`' first set by (hi, lo),
    /// ties in input order; `hi_bits` bounds the high words. Returns the set that holds the result.
    fn encode_sort(
        &self,
        device: &wgpu::Device,
        pass: &mut wgpu::ComputePass,
        bufs: &SortBuffers,
        n: u32,
        hi_bits: u32,
    ) -> usize {
        let blocks = n.div_ceil(GROUP);
        let mut digits: Vec<(u32, u32)> = (0..4).map(|k| (0, 8 * k)).collect();
        digits.extend((0..hi_bits.div_ceil(8)).map(|k| (1, 8 * k)));
        let mut src = 0;
        for (word, shift) in digits {
            let dst = 1 - src;
            let params = uniform_words(device, "sort pass", &[n, blocks, shift, word]);
            let scan_params = uniform_words(device, "sort scan", &[blocks * 256, 0, 0, 0]);
            let count =
                bind(device, &self.histogram, &[(0, &bufs.hi[src]), (1, &bufs.lo[src]), (3, &bufs.hist), (7, &params)]);
            let scan = bind(device, &self.scan, &[(8, &bufs.hist), (9, &scan_params)]);
            let scatter = bind(
                device,
                &self.scatter,
                &[
                    (0, &bufs.hi[src]),
                    (1, &bufs.lo[src]),
                    (2, &bufs.val[src]),
                    (3, &bufs.hist),
                    (4, &bufs.hi[dst]),
                    (5, &bufs.lo[dst]),
                    (6, &bufs.val[dst]),
                    (7, &params),
                ],
            );
            dispatch(pass, &self.histogram, &count, blocks);
            dispatch(pass, &self.scan, &scan, 1);
            dispatch(pass, &self.scatter, &scatter, blocks);
            src = dst;
        }
        src
    }

    /// The stable sort on its own, for tests and benchmarks: the order (as input positions) that
    /// sorts `(hi[i], lo[i])`, ties by position.
    pub(crate) fn sort_order(&self, ctx: &GpuContext, hi: &[u32], lo: &[u32]) -> Result<Vec<u32>, RenderError> {
        if hi.len() != lo.len() || hi.len() > u32::MAX as usize {
            return Err(RenderError::Gpu(format!("{} high and {} low key words", hi.len(), lo.len())));
        }
        let n = hi.len() as u32;
        if n == 0 {
            return Ok(Vec::new());
        }
        Self::check_workgroups(ctx, "keys", n)?;
        Self::check_bytes(ctx, "the histograms", (n.div_ceil(GROUP) as u64 * 256 + 1) * 4)?;
        gpu_scope(ctx, || {
            let device = &ctx.device;
            let bufs = SortBuffers::new(device, n);
            let values: Vec<u32> = (0..n).collect();
            ctx.queue.write_buffer(&bufs.hi[0], 0, bytemuck::cast_slice(hi));
            ctx.queue.write_buffer(&bufs.lo[0], 0, bytemuck::cast_slice(lo));
            ctx.queue.write_buffer(&bufs.val[0], 0, bytemuck::cast_slice(&values));
            let hi_bits = bits(hi.iter().copied().max().unwrap_or(0));
            let mut encoder = device.create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some("sort") });
            let result = {
                let mut pass = encoder.begin_compute_pass(&Default::default());
                self.encode_sort(device, &mut pass, &bufs, n, hi_bits)
            };
            ctx.queue.submit([encoder.finish()]);
            let bytes = read_range(ctx, &bufs.val[result], 0, n as u64 * 4)?;
            Ok(bytemuck::pod_collect_to_vec(&bytes))
        })
    }

    /// Project, bin and sort `splats` for `cam` on the device: the entries and tile ranges the
    /// compositing passes read.
    pub(crate) fn bin(
        &self,
        ctx: &GpuContext,
        cam: &RasterCamera,
        splats: &[Splat],
        settings: &RasterSettings,
    ) -> Result<Bins, RenderError> {
        let n = u32::try_from(splats.len()).map_err(|_| RenderError::Gpu(format!("{} Gaussians", splats.len())))?;
        Self::check_workgroups(ctx, "Gaussians", n)?;
        Self::check_bytes(ctx, "the Gaussians", splats.len() as u64 * (SPLAT_WORDS * 4) as u64)?;
        let (tiles_x, tiles_y) = (cam.width.div_ceil(TILE), cam.height.div_ceil(TILE));
        let tiles = tiles_x * tiles_y;
        let words: Vec<f32> = splats
            .iter()
            .flat_map(|s| {
                let r = s.rotation.to_cols_array();
                let mut w = [0.0f32; SPLAT_WORDS];
                w[..3].copy_from_slice(&s.mean.to_array());
                w[3..6].copy_from_slice(&s.scale.to_array());
                w[6..15].copy_from_slice(&r);
                w[15] = s.opacity;
                w[16..19].copy_from_slice(&s.color.to_array());
                w
            })
            .collect();
        let m = cam.camera_from_world;
        let (tan_x, tan_y) = (0.5 * cam.width as f32 / cam.focal, 0.5 * cam.height as f32 / cam.focal);
        let floats = [
            m.x_axis.x,
            m.x_axis.y,
            m.x_axis.z,
            0.0,
            m.y_axis.x,
            m.y_axis.y,
            m.y_axis.z,
            0.0,
            m.z_axis.x,
            m.z_axis.y,
            m.z_axis.z,
            0.0,
            cam.translation.x,
            cam.translation.y,
            cam.translation.z,
            cam.focal,
            cam.cx,
            cam.cy,
            tan_x,
            tan_y,
            settings.alpha_min,
            settings.sigma_cutoff,
            settings.near,
            settings.dilation,
        ];
        let mut camera_words: Vec<u32> = floats.iter().map(|f| f.to_bits()).collect();
        camera_words.extend([cam.width, cam.height, tiles_x, tiles_y, n, tiles, 0, 0]);
        gpu_scope(ctx, || {
            let device = &ctx.device;
            let splat_buffer = device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
                label: Some("splats"),
                contents: bytemuck::cast_slice(if words.is_empty() { &[0.0f32; SPLAT_WORDS] } else { &words }),
                usage: wgpu::BufferUsages::STORAGE,
            });
            let camera = uniform_words(device, "splat camera", &camera_words);
            // Arrays of structs are made at least one element long, as a binding must be.
            let projected = words_buffer(device, "projected splats", n.max(1) as u64 * ENTRY_BYTES / 4);
            let rects = words_buffer(device, "tile rectangles", n.max(1) as u64 * 4);
            let offsets = words_buffer(device, "pair offsets", n as u64 + 1);
            let scan_params = uniform_words(device, "pair scan", &[n, 0, 0, 0]);
            let project = bind(
                device,
                &self.project,
                &[(0, &splat_buffer), (1, &projected), (2, &rects), (3, &offsets), (4, &camera)],
            );
            let scan = bind(device, &self.scan, &[(8, &offsets), (9, &scan_params)]);
            let mut encoder = device.create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some("project") });
            {
                let mut pass = encoder.begin_compute_pass(&Default::default());
                dispatch(&mut pass, &self.project, &project, n.div_ceil(GROUP));
                dispatch(&mut pass, &self.scan, &scan, 1);
            }
            ctx.queue.submit([encoder.finish()]);
            // The one value the CPU needs before the rest: how many pairs to make room for.
            let total = read_range(ctx, &offsets, n as u64 * 4, 4)?;
            let pairs = u32::from_le_bytes([total[0], total[1], total[2], total[3]]);
            Self::check_workgroups(ctx, "tile entries", pairs)?;
            Self::check_bytes(ctx, "the tile entries", pairs as u64 * ENTRY_BYTES)?;
            Self::check_bytes(ctx, "the sort's histograms", (pairs.div_ceil(GROUP) as u64 * 256 + 1) * 4)?;
            ctx.queue.write_buffer(&camera, 4 * 30, bytemuck::cast_slice(&[pairs]));
            let sort = SortBuffers::new(device, pairs);
            let pair_gaussian = words_buffer(device, "pair Gaussians", pairs as u64);
            let pair_slot = words_buffer(device, "pair slots", pairs as u64);
            let entries = words_buffer(device, "tile entries", pairs.max(1) as u64 * ENTRY_BYTES / 4);
            let tile_start = words_buffer(device, "tile starts", tiles as u64 + 1);
            let emit = bind(
                device,
                &self.emit,
                &[
                    (1, &projected),
                    (2, &rects),
                    (3, &offsets),
                    (4, &camera),
                    (6, &sort.hi[0]),
                    (7, &sort.lo[0]),
                    (8, &sort.val[0]),
                    (9, &pair_gaussian),
                ],
            );
            let mut encoder = device.create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some("bin") });
            {
                let mut pass = encoder.begin_compute_pass(&Default::default());
                dispatch(&mut pass, &self.emit, &emit, n.div_ceil(GROUP));
                if pairs > 0 {
                    let sorted = self.encode_sort(device, &mut pass, &sort, pairs, bits(tiles.saturating_sub(1)));
                    let ranges = bind(device, &self.ranges, &[(4, &camera), (10, &sort.hi[sorted]), (11, &tile_start)]);
                    let gather = bind(
                        device,
                        &self.gather,
                        &[
                            (1, &projected),
                            (4, &camera),
                            (9, &pair_gaussian),
                            (13, &sort.val[sorted]),
                            (14, &entries),
                            (15, &pair_slot),
                        ],
                    );
                    dispatch(&mut pass, &self.ranges, &ranges, pairs.div_ceil(GROUP));
                    dispatch(&mut pass, &self.gather, &gather, pairs.div_ceil(GROUP));
                }
            }
            ctx.queue.submit([encoder.finish()]);
            Ok(Bins {
                splats: splat_buffer,
                camera,
                rects,
                offsets,
                pair_slot,
                entries,
                tile_start,
                pairs,
                gaussians: n,
                tiles_x,
                tiles_y,
            })
        })
    }

    /// Each Gaussian's gradient from the backward walk's per-entry sums (`entry_grads`, nine
    /// words an entry in the sorted order): its entries summed in tile order, then through its
    /// projection, as [`raster::backward`](super::raster::backward) ends.
    pub(crate) fn gaussian_grads(
        &self,
        ctx: &GpuContext,
        bins: &Bins,
        entry_grads: &wgpu::Buffer,
    ) -> Result<Vec<SplatGrad>, RenderError> {
        let n = bins.gaussians;
        gpu_scope(ctx, || {
            let device = &ctx.device;
            let grads = words_buffer(device, "splat gradients", n as u64 * GRAD_WORDS as u64);
            let group = bind(
                device,
                &self.gaussian_grads,
                &[
                    (0, &bins.splats),
                    (3, &bins.offsets),
                    (4, &bins.camera),
                    (15, &bins.pair_slot),
                    (16, entry_grads),
                    (17, &grads),
                ],
            );
            let mut encoder =
                device.create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some("splat gradients") });
            {
                let mut pass = encoder.begin_compute_pass(&Default::default());
                dispatch(&mut pass, &self.gaussian_grads, &group, n.div_ceil(GROUP));
            }
            ctx.queue.submit([encoder.finish()]);
            let words: Vec<f32> =
                bytemuck::pod_collect_to_vec(&read_range(ctx, &grads, 0, n as u64 * GRAD_WORDS as u64 * 4)?);
            Ok(words
                .chunks_exact(GRAD_WORDS)
                .map(|w| SplatGrad {
                    mean: Vec3::new(w[0], w[1], w[2]),
                    scale: Vec3::new(w[3], w[4], w[5]),
                    rotation: Mat3::from_cols_slice(&w[6..15]),
                    opacity: w[15],
                    color: Vec3::new(w[16], w[17], w[18]),
                    screen: [w[19], w[20]],
                })
                .collect())
        })
    }
}

//! GPU rendering with wgpu: offscreen colour + depth targets (MSAA), mesh and point
//! pipelines, read-back. Knows nothing of egui: the app hands it a device (eframe's, so one
//! device is shared) and shows the resulting texture; tests and the CLI make their own.

pub mod camera;
pub mod splats;

use crate::geometry::Mesh;
use camera::CameraMatrices;
use glam::{Mat3, Mat4, Vec3};
use wgpu::util::DeviceExt;

/// What can go wrong on the GPU side.
#[derive(Debug, thiserror::Error)]
pub enum RenderError {
    #[error("no GPU adapter found (install Mesa's Vulkan driver, e.g. mesa-vulkan-drivers): {0}")]
    NoAdapter(String),
    #[error("the GPU device could not be created: {0}")]
    Device(String),
    #[error("{what} needs {needed} bytes, but this GPU allows at most {limit} bytes per buffer")]
    TooLarge { what: String, needed: u64, limit: u64 },
    #[error("render target size {width}x{height} is outside 1..={max}")]
    BadSize { width: u32, height: u32, max: u32 },
    #[error("reading the image back from the GPU failed: {0}")]
    Readback(String),
    #[error("the GPU reported an error: {0}")]
    Gpu(String),
    #[error("the GPU device was lost ({0}); a new device is made for the next stage")]
    DeviceLost(String),
}

/// Run `work` inside validation and out-of-memory error scopes (on this thread), so a wgpu
/// error in it is this call's error rather than a panic of wgpu's default handler.
/// A lost device (driver reset, GPU removed, `destroy`) fails the call with
/// [`RenderError::DeviceLost`] before or after the work, whatever the work itself returned.
pub fn gpu_scope<T, E: From<RenderError>>(ctx: &GpuContext, work: impl FnOnce() -> Result<T, E>) -> Result<T, E> {
    if let Some(reason) = ctx.lost_reason() {
        return Err(RenderError::DeviceLost(reason).into());
    }
    let oom = ctx.device.push_error_scope(wgpu::ErrorFilter::OutOfMemory);
    let validation = ctx.device.push_error_scope(wgpu::ErrorFilter::Validation);
    let result = work();
    let validation = pollster::block_on(validation.pop());
    let oom = pollster::block_on(oom.pop());
    if let Some(reason) = ctx.lost_reason() {
        return Err(RenderError::DeviceLost(reason).into());
    }
    if let Some(e) = validation.or(oom) {
        return Err(RenderError::Gpu(e.to_string()).into());
    }
    result
}

/// A device and queue, with what the adapter calls itself.
#[derive(Clone)]
pub struct GpuContext {
    pub device: wgpu::Device,
    pub queue: wgpu::Queue,
    pub adapter_info: wgpu::AdapterInfo,
    /// Whether R32Float can be a render target here (not on OpenGL ES / Mesa's GL backend);
    /// depth maps are packed into RGBA8 where it cannot.
    pub float_targets: bool,
    /// Why the device was lost, once wgpu says it was (shared by every clone).
    lost: std::sync::Arc<std::sync::Mutex<Option<String>>>,
}

impl GpuContext {
    /// Wrap a device someone else made (eframe's), asking its adapter what it can render to.
    pub(crate) fn from_adapter(adapter: &wgpu::Adapter, device: wgpu::Device, queue: wgpu::Queue) -> GpuContext {
        let float_targets = adapter
            .get_texture_format_features(wgpu::TextureFormat::R32Float)
            .allowed_usages
            .contains(wgpu::TextureUsages::RENDER_ATTACHMENT);
        // Errors outside a `gpu_scope` (the viewport's frames) are logged, not panicked on:
        // the UI keeps running and the frame shows what it can.
        device.on_uncaptured_error(std::sync::Arc::new(|e: wgpu::Error| log::error!("wgpu: {e}")));
        let lost = std::sync::Arc::new(std::sync::Mutex::new(None));
        let flag = lost.clone();
        device.set_device_lost_callback(move |reason, message| {
            let why = match reason {
                wgpu::DeviceLostReason::Destroyed => "destroyed".to_string(),
                wgpu::DeviceLostReason::Unknown if message.is_empty() => "unknown reason".to_string(),
                wgpu::DeviceLostReason::Unknown => message,
            };
            log::error!("wgpu: the device was lost: {why}");
            if let Ok(mut slot) = flag.lock() {
                slot.get_or_insert(why);
            }
        });
        GpuContext { device, queue, adapter_info: adapter.get_info(), float_targets, lost }
    }

    /// Why the device was lost, or None while it works.
    pub fn lost_reason(&self) -> Option<String> {
        // wgpu calls the device-lost callback from its maintenance step, so let it run
        // (non-blocking; errors here are the loss itself, which the callback reports).
        let _ = self.device.poll(wgpu::PollType::Poll);
        self.lost.lock().ok().and_then(|l| l.clone())
    }

    /// This context while its device works; after a loss, a new headless device (the lost
    /// one cannot come back).
    pub fn working_or_new(&self) -> Result<GpuContext, RenderError> {
        match self.lost_reason() {
            None => Ok(self.clone()),
            Some(reason) => {
                log::warn!("making a new GPU device: the last one was lost ({reason})");
                GpuContext::headless()
            }
        }
    }
}

impl GpuContext {
    /// A device of our own, with no window: for the CLI, benchmarks and tests.
    /// Honours WGPU_BACKEND / WGPU_ADAPTER_NAME; falls back to a software adapter.
    pub fn headless() -> Result<GpuContext, RenderError> {
        Self::headless_with(wgpu::InstanceDescriptor::new_without_display_handle_from_env())
    }

    /// A headless device on the given backends only (e.g. to check that GL renders what
    /// Vulkan does).
    pub fn headless_on(backends: wgpu::Backends) -> Result<GpuContext, RenderError> {
        let mut desc = wgpu::InstanceDescriptor::new_without_display_handle_from_env();
        desc.backends = backends;
        Self::headless_with(desc)
    }

    fn headless_with(desc: wgpu::InstanceDescriptor) -> Result<GpuContext, RenderError> {
        let instance = wgpu::Instance::new(desc);
        let adapter = pollster::block_on(instance.request_adapter(&wgpu::RequestAdapterOptions {
            power_preference: wgpu::PowerPreference::HighPerformance,
            force_fallback_adapter: false,
            compatible_surface: None,
            ..Default::default()
        }))
        .or_else(|_| {
            pollster::block_on(instance.request_adapter(&wgpu::RequestAdapterOptions {
                power_preference: wgpu::PowerPreference::LowPower,
                force_fallback_adapter: true,
                compatible_surface: None,
                ..Default::default()
            }))
        })
        .map_err(|e| RenderError::NoAdapter(e.to_string()))?;
        let limits = wgpu::Limits::default().using_resolution(adapter.limits());
        // The adapter's own buffer sizes: the flow's work buffer at large sizes needs more
        // than the defaults' 128 MiB a binding.
        let limits = wgpu::Limits {
            max_buffer_size: adapter.limits().max_buffer_size,
            max_storage_buffer_binding_size: adapter.limits().max_storage_buffer_binding_size,
            ..limits
        };
        let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
            label: Some("srif headless device"),
            // Subgroups where the adapter has them: the splat backward pass sums with them.
            required_features: adapter.features() & wgpu::Features::SUBGROUP,
            required_limits: limits,
            ..Default::default()
        }))
        .map_err(|e| RenderError::Device(e.to_string()))?;
        Ok(GpuContext::from_adapter(&adapter, device, queue))
    }

    /// A one-line description such as "llvmpipe (LLVM 15.0.6, 256 bits) (Vulkan, Cpu)".
    pub fn adapter_summary(&self) -> String {
        let i = &self.adapter_info;
        format!("{} ({:?}, {:?})", i.name, i.backend, i.device_type)
    }
}

/// How a surface is coloured.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize, Default)]
pub enum Shading {
    /// Smooth normals, a head light.
    #[default]
    Lit,
    /// Per-face normals from screen-space derivatives.
    Flat,
    /// Turbo colour map over world z, lit.
    Height,
    /// World normals as RGB.
    Normals,
    /// Vertex colour times tint, no lighting (exact colours, e.g. for colour codes).
    Unlit,
    /// Vertex colour times a plain head-light diffuse term, no specular.
    Diffuse,
    /// A checkerboard on the UV carried in the vertex colour's first two channels, lit
    /// (evaluated per fragment, so cells stay crisp on coarse meshes).
    Checker,
    /// The draw's texture sampled at the UV in the vertex colour's first two channels, lit.
    Textured,
}

impl Shading {
    fn code(self) -> f32 {
        match self {
            Shading::Lit => 0.0,
            Shading::Flat => 1.0,
            Shading::Height => 2.0,
            Shading::Normals => 3.0,
            Shading::Unlit => 4.0,
            Shading::Diffuse => 5.0,
            Shading::Checker => 6.0,
            Shading::Textured => 7.0,
        }
    }
}

/// Per-draw appearance.
#[derive(Clone, Copy, Debug)]
pub struct DrawStyle {
    pub shading: Shading,
    pub wireframe: bool,
    /// rgb multiplies the vertex colour, a is opacity (< 1 draws blended, after opaque items).
    pub tint: [f32; 4],
    /// World-z range mapped onto the height colour map.
    pub height_range: (f32, f32),
    pub point_radius_px: f32,
    pub wire_width_px: f32,
    /// Draw the vertices as discs instead of the triangles.
    pub as_points: bool,
}

impl Default for DrawStyle {
    fn default() -> Self {
        DrawStyle {
            shading: Shading::Lit,
            wireframe: false,
            tint: [1.0; 4],
            height_range: (-1.0, 1.0),
            point_radius_px: 2.5,
            wire_width_px: 0.8,
            as_points: false,
        }
    }
}

/// One mesh to draw with a model transform.
pub struct DrawItem<'a> {
    pub mesh: &'a GpuMesh,
    pub world_from_model: Mat4,
    pub style: DrawStyle,
    /// What [`Shading::Textured`] samples (None: plain white).
    pub texture: Option<&'a GpuTexture>,
}

/// An image on the GPU with its sampler, ready for [`Shading::Textured`].
pub struct GpuTexture {
    bind_group: wgpu::BindGroup,
    pub width: u32,
    pub height: u32,
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct GpuVertex {
    position: [f32; 3],
    normal: [f32; 3],
    color: [f32; 3],
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct DrawUniforms {
    clip_from_world: [[f32; 4]; 4],
    world_from_model: [[f32; 4]; 4],
    normal_from_model: [[f32; 4]; 4],
    eye_world: [f32; 4],
    tint: [f32; 4],
    params: [f32; 4],
    viewport: [f32; 4],
}

/// Uniform blocks are bound at 256-byte offsets (the WebGPU minimum alignment); the block is
/// exactly that size.
const UNIFORM_STRIDE: u64 = 256;
const _: () = assert!(std::mem::size_of::<DrawUniforms>() as u64 == UNIFORM_STRIDE);

/// A mesh uploaded to the GPU: an unindexed triangle list (three vertices per face, so the
/// shader knows each corner's barycentric coordinate) and the vertices as a point list.
pub struct GpuMesh {
    triangles: Option<wgpu::Buffer>,
    triangle_vertex_count: u32,
    points: wgpu::Buffer,
    point_count: u32,
    faces: Vec<[u32; 3]>,
    colors: Vec<[f32; 3]>,
}

impl GpuMesh {
    pub fn new(ctx: &GpuContext, mesh: &Mesh) -> Result<GpuMesh, RenderError> {
        // Colours that do not match the vertices (a stale attribute) fall back to white
        // rather than indexing out of range later.
        let colors = mesh
            .colors
            .clone()
            .filter(|c| c.len() == mesh.positions.len())
            .unwrap_or_else(|| vec![[1.0; 3]; mesh.positions.len()]);
        let normals = mesh.normals_or_computed();
        let limit = ctx.device.limits().max_buffer_size;
        let stride = std::mem::size_of::<GpuVertex>() as u64;
        let needed = mesh.faces.len() as u64 * 3 * stride;
        if needed > limit {
            return Err(RenderError::TooLarge {
                what: format!("a mesh of {} triangles", mesh.faces.len()),
                needed,
                limit,
            });
        }
        let mut gm = GpuMesh {
            triangles: None,
            triangle_vertex_count: 0,
            points: ctx.device.create_buffer(&wgpu::BufferDescriptor {
                label: Some("mesh points"),
                size: (mesh.positions.len().max(1) as u64) * stride,
                usage: wgpu::BufferUsages::VERTEX | wgpu::BufferUsages::COPY_DST,
                mapped_at_creation: false,
            }),
            point_count: mesh.positions.len() as u32,
            faces: mesh.faces.clone(),
            colors,
        };
        if !mesh.faces.is_empty() {
            gm.triangles = Some(ctx.device.create_buffer(&wgpu::BufferDescriptor {
                label: Some("mesh triangles"),
                size: needed,
                usage: wgpu::BufferUsages::VERTEX | wgpu::BufferUsages::COPY_DST,
                mapped_at_creation: false,
            }));
            gm.triangle_vertex_count = mesh.faces.len() as u32 * 3;
        }
        gm.update_positions(ctx, &mesh.positions, &normals);
        Ok(gm)
    }

    /// Replace the vertex positions and normals (same vertex count and faces): what
    /// animating a deformation needs, without rebuilding buffers.
    pub(crate) fn update_positions(&mut self, ctx: &GpuContext, positions: &[Vec3], normals: &[Vec3]) {
        if positions.len() != self.point_count as usize || normals.len() != positions.len() {
            log::warn!("update_positions: {} positions for a mesh of {} vertices", positions.len(), self.point_count);
            return;
        }
        let vertex = |i: u32| {
            let i = i as usize;
            GpuVertex { position: positions[i].to_array(), normal: normals[i].to_array(), color: self.colors[i] }
        };
        let points: Vec<GpuVertex> = (0..self.point_count).map(vertex).collect();
        ctx.queue.write_buffer(&self.points, 0, bytemuck::cast_slice(&points));
        if let Some(tri) = &self.triangles {
            let corners: Vec<GpuVertex> = self.faces.iter().flat_map(|f| f.map(vertex)).collect();
            ctx.queue.write_buffer(tri, 0, bytemuck::cast_slice(&corners));
        }
    }

    pub fn vertex_count(&self) -> u32 {
        self.point_count
    }
    pub fn triangle_count(&self) -> u32 {
        self.triangle_vertex_count / 3
    }
}

/// A colour + depth render target, multisampled, resolved into a texture that can be read
/// back or shown (the app registers it with egui).
pub struct OffscreenTarget {
    pub width: u32,
    pub height: u32,
    msaa_color: Option<wgpu::TextureView>,
    color: wgpu::Texture,
    color_view: wgpu::TextureView,
    depth_view: wgpu::TextureView,
}

impl OffscreenTarget {
    /// The colour attachment to draw into and, with multisampling, the view it resolves to.
    pub(crate) fn attachments(&self) -> (&wgpu::TextureView, Option<&wgpu::TextureView>) {
        match &self.msaa_color {
            Some(msaa) => (msaa, Some(&self.color_view)),
            None => (&self.color_view, None),
        }
    }
    pub(crate) fn depth(&self) -> &wgpu::TextureView {
        &self.depth_view
    }
    pub fn color_texture(&self) -> &wgpu::Texture {
        &self.color
    }
    pub(crate) fn color_view(&self) -> &wgpu::TextureView {
        &self.color_view
    }
}

/// Pipelines for one colour format and sample count.
pub struct MeshRenderer {
    color_format: wgpu::TextureFormat,
    sample_count: u32,
    bind_group_layout: wgpu::BindGroupLayout,
    texture_layout: wgpu::BindGroupLayout,
    sampler: wgpu::Sampler,
    /// Bound when an item has no texture (the layout always has the slot).
    white: GpuTexture,
    triangles_opaque: wgpu::RenderPipeline,
    triangles_blended: wgpu::RenderPipeline,
    points_opaque: wgpu::RenderPipeline,
    points_blended: wgpu::RenderPipeline,
}

pub(crate) const DEPTH_FORMAT: wgpu::TextureFormat = wgpu::TextureFormat::Depth32Float;

impl MeshRenderer {
    /// `color_format`: Rgba8UnormSrgb to show in egui, Rgba8Unorm for exact colour codes.
    pub fn new(ctx: &GpuContext, color_format: wgpu::TextureFormat, sample_count: u32) -> MeshRenderer {
        let device = &ctx.device;
        let texture_layout = texture_layout(device);
        let (shader, bind_group_layout, layout) = mesh_shader_and_layout(device, "mesh", Some(&texture_layout));
        let attributes = wgpu::vertex_attr_array![0 => Float32x3, 1 => Float32x3, 2 => Float32x3];
        // Repeat: UVs outside [0, 1] tile, as modelling tools show them.
        let sampler = device.create_sampler(&wgpu::SamplerDescriptor {
            label: Some("surface texture"),
            address_mode_u: wgpu::AddressMode::Repeat,
            address_mode_v: wgpu::AddressMode::Repeat,
            mag_filter: wgpu::FilterMode::Linear,
            min_filter: wgpu::FilterMode::Linear,
            ..Default::default()
        });
        let white =
            make_texture(ctx, &texture_layout, &sampler, &image::RgbaImage::from_pixel(1, 1, image::Rgba([255; 4])));
        let make = |points: bool, blended: bool| {
            let buffers = [Some(wgpu::VertexBufferLayout {
                array_stride: std::mem::size_of::<GpuVertex>() as u64,
                // Points: one instance per vertex, six quad corners from the vertex index.
                step_mode: if points { wgpu::VertexStepMode::Instance } else { wgpu::VertexStepMode::Vertex },
                attributes: &attributes,
            })];
            let targets = [Some(wgpu::ColorTargetState {
                format: color_format,
                blend: blended.then_some(wgpu::BlendState::ALPHA_BLENDING),
                write_mask: wgpu::ColorWrites::ALL,
            })];
            device.create_render_pipeline(&wgpu::RenderPipelineDescriptor {
                label: Some(match (points, blended) {
                    (false, false) => "triangles opaque",
                    (false, true) => "triangles blended",
                    (true, false) => "points opaque",
                    (true, true) => "points blended",
                }),
                layout: Some(&layout),
                vertex: wgpu::VertexState {
                    module: &shader,
                    entry_point: Some(if points { "vs_points" } else { "vs_triangles" }),
                    compilation_options: Default::default(),
                    buffers: &buffers,
                },
                primitive: wgpu::PrimitiveState {
                    topology: wgpu::PrimitiveTopology::TriangleList,
                    // Scanned and mirrored meshes have inconsistent winding: draw both sides.
                    cull_mode: None,
                    ..Default::default()
                },
                depth_stencil: Some(wgpu::DepthStencilState {
                    format: DEPTH_FORMAT,
                    // Blended surfaces are tested against, but do not occlude, what is behind.
                    depth_write_enabled: Some(!blended),
                    depth_compare: Some(wgpu::CompareFunction::Less),
                    stencil: Default::default(),
                    bias: Default::default(),
                }),
                multisample: wgpu::MultisampleState { count: sample_count, ..Default::default() },
                fragment: Some(wgpu::FragmentState {
                    module: &shader,
                    entry_point: Some(if points { "fs_points" } else { "fs_triangles" }),
                    compilation_options: Default::default(),
                    targets: &targets,
                }),
                multiview_mask: None,
                cache: None,
            })
        };
        MeshRenderer {
            color_format,
            sample_count,
            bind_group_layout: bind_group_layout.clone(),
            texture_layout,
            sampler,
            white,
            triangles_opaque: make(false, false),
            triangles_blended: make(false, true),
            points_opaque: make(true, false),
            points_blended: make(true, true),
        }
    }

    pub fn color_format(&self) -> wgpu::TextureFormat {
        self.color_format
    }

    /// Upload an sRGB image for [`Shading::Textured`] (too large for the device: an error).
    pub fn create_texture(&self, ctx: &GpuContext, image: &image::RgbaImage) -> Result<GpuTexture, RenderError> {
        let max = ctx.device.limits().max_texture_dimension_2d;
        if image.width() == 0 || image.height() == 0 || image.width() > max || image.height() > max {
            return Err(RenderError::TooLarge {
                what: format!("a {}x{} texture", image.width(), image.height()),
                needed: image.width().max(image.height()) as u64,
                limit: max as u64,
            });
        }
        Ok(make_texture(ctx, &self.texture_layout, &self.sampler, image))
    }

    pub fn create_target(&self, ctx: &GpuContext, width: u32, height: u32) -> Result<OffscreenTarget, RenderError> {
        check_target_size(ctx, width, height)?;
        let size = wgpu::Extent3d { width, height, depth_or_array_layers: 1 };
        let tex = |label: &str, format, samples, usage| {
            ctx.device.create_texture(&wgpu::TextureDescriptor {
                label: Some(label),
                size,
                mip_level_count: 1,
                sample_count: samples,
                dimension: wgpu::TextureDimension::D2,
                format,
                usage,
                view_formats: &[],
            })
        };
        let color = tex(
            "offscreen colour",
            self.color_format,
            1,
            wgpu::TextureUsages::RENDER_ATTACHMENT
                | wgpu::TextureUsages::TEXTURE_BINDING
                | wgpu::TextureUsages::COPY_SRC,
        );
        let msaa_color = (self.sample_count > 1).then(|| {
            tex("offscreen colour msaa", self.color_format, self.sample_count, wgpu::TextureUsages::RENDER_ATTACHMENT)
                .create_view(&Default::default())
        });
        let depth = tex("offscreen depth", DEPTH_FORMAT, self.sample_count, wgpu::TextureUsages::RENDER_ATTACHMENT);
        Ok(OffscreenTarget {
            width,
            height,
            msaa_color,
            color_view: color.create_view(&Default::default()),
            color,
            depth_view: depth.create_view(&Default::default()),
        })
    }

    /// Draw `items` into `target` (opaque ones first, then blended ones in order) and submit.
    pub fn render(
        &self,
        ctx: &GpuContext,
        target: &OffscreenTarget,
        camera: &CameraMatrices,
        items: &[DrawItem],
        clear: [f64; 4],
    ) {
        let bind_group = uniform_bind_group(ctx, &self.bind_group_layout, camera, items, target.width, target.height);
        let mut encoder =
            ctx.device.create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some("offscreen render") });
        {
            let (view, resolve) = match &target.msaa_color {
                Some(msaa) => (msaa, Some(&target.color_view)),
                None => (&target.color_view, None),
            };
            let mut pass = encoder.begin_render_pass(&wgpu::RenderPassDescriptor {
                label: Some("offscreen pass"),
                color_attachments: &[Some(wgpu::RenderPassColorAttachment {
                    view,
                    depth_slice: None,
                    resolve_target: resolve,
                    ops: wgpu::Operations {
                        load: wgpu::LoadOp::Clear(wgpu::Color { r: clear[0], g: clear[1], b: clear[2], a: clear[3] }),
                        store: wgpu::StoreOp::Store,
                    },
                })],
                depth_stencil_attachment: Some(wgpu::RenderPassDepthStencilAttachment {
                    view: &target.depth_view,
                    depth_ops: Some(wgpu::Operations { load: wgpu::LoadOp::Clear(1.0), store: wgpu::StoreOp::Discard }),
                    stencil_ops: None,
                }),
                timestamp_writes: None,
                occlusion_query_set: None,
                multiview_mask: None,
            });
            if let Some(bg) = &bind_group {
                let opaque = items.iter().enumerate().filter(|(_, it)| it.style.tint[3] >= 1.0);
                let blended = items.iter().enumerate().filter(|(_, it)| it.style.tint[3] < 1.0);
                for (i, item) in opaque.chain(blended) {
                    let blend = item.style.tint[3] < 1.0;
                    pass.set_bind_group(0, bg, &[(i as u64 * UNIFORM_STRIDE) as u32]);
                    pass.set_bind_group(1, &item.texture.unwrap_or(&self.white).bind_group, &[]);
                    let m = item.mesh;
                    if item.style.as_points || m.triangles.is_none() {
                        if m.point_count == 0 {
                            continue;
                        }
                        pass.set_pipeline(if blend { &self.points_blended } else { &self.points_opaque });
                        pass.set_vertex_buffer(0, m.points.slice(..));
                        pass.draw(0..6, 0..m.point_count);
                    } else if let Some(tri) = &m.triangles {
                        pass.set_pipeline(if blend { &self.triangles_blended } else { &self.triangles_opaque });
                        pass.set_vertex_buffer(0, tri.slice(..));
                        pass.draw(0..m.triangle_vertex_count, 0..1);
                    }
                }
            }
        }
        ctx.queue.submit([encoder.finish()]);
    }

    /// Copy the resolved colour back to the CPU (blocks until the GPU is done).
    pub fn read_rgba(&self, ctx: &GpuContext, target: &OffscreenTarget) -> Result<image::RgbaImage, RenderError> {
        read_texture_rgba8(ctx, &target.color, target.width, target.height)
    }
}

fn check_target_size(ctx: &GpuContext, width: u32, height: u32) -> Result<(), RenderError> {
    let max = ctx.device.limits().max_texture_dimension_2d;
    if width == 0 || height == 0 || width > max || height > max {
        return Err(RenderError::BadSize { width, height, max });
    }
    Ok(())
}

/// mesh.wgsl, the per-draw uniform layout and a pipeline layout using it.
fn texture_layout(device: &wgpu::Device) -> wgpu::BindGroupLayout {
    device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
        label: Some("surface texture"),
        entries: &[
            wgpu::BindGroupLayoutEntry {
                binding: 0,
                visibility: wgpu::ShaderStages::FRAGMENT,
                ty: wgpu::BindingType::Texture {
                    sample_type: wgpu::TextureSampleType::Float { filterable: true },
                    view_dimension: wgpu::TextureViewDimension::D2,
                    multisampled: false,
                },
                count: None,
            },
            wgpu::BindGroupLayoutEntry {
                binding: 1,
                visibility: wgpu::ShaderStages::FRAGMENT,
                ty: wgpu::BindingType::Sampler(wgpu::SamplerBindingType::Filtering),
                count: None,
            },
        ],
    })
}

fn make_texture(
    ctx: &GpuContext,
    layout: &wgpu::BindGroupLayout,
    sampler: &wgpu::Sampler,
    image: &image::RgbaImage,
) -> GpuTexture {
    let size = wgpu::Extent3d { width: image.width(), height: image.height(), depth_or_array_layers: 1 };
    let texture = ctx.device.create_texture(&wgpu::TextureDescriptor {
        label: Some("surface texture"),
        size,
        mip_level_count: 1,
        sample_count: 1,
        dimension: wgpu::TextureDimension::D2,
        format: wgpu::TextureFormat::Rgba8UnormSrgb,
        usage: wgpu::TextureUsages::TEXTURE_BINDING | wgpu::TextureUsages::COPY_DST,
        view_formats: &[],
    });
    ctx.queue.write_texture(
        wgpu::TexelCopyTextureInfo {
            texture: &texture,
            mip_level: 0,
            origin: wgpu::Origin3d::ZERO,
            aspect: wgpu::TextureAspect::All,
        },
        image.as_raw(),
        wgpu::TexelCopyBufferLayout {
            offset: 0,
            bytes_per_row: Some(4 * image.width()),
            rows_per_image: Some(image.height()),
        },
        size,
    );
    let view = texture.create_view(&Default::default());
    let bind_group = ctx.device.create_bind_group(&wgpu::BindGroupDescriptor {
        label: Some("surface texture"),
        layout,
        entries: &[
            wgpu::BindGroupEntry { binding: 0, resource: wgpu::BindingResource::TextureView(&view) },
            wgpu::BindGroupEntry { binding: 1, resource: wgpu::BindingResource::Sampler(sampler) },
        ],
    });
    GpuTexture { bind_group, width: image.width(), height: image.height() }
}

fn mesh_shader_and_layout(
    device: &wgpu::Device,
    label: &str,
    textures: Option<&wgpu::BindGroupLayout>,
) -> (wgpu::ShaderModule, wgpu::BindGroupLayout, wgpu::PipelineLayout) {
    let shader = device.create_shader_module(wgpu::ShaderModuleDescriptor {
        label: Some(&format!("mesh.wgsl ({label})")),
        source: wgpu::ShaderSource::Wgsl(include_str!("../../shaders/mesh.wgsl").into()),
    });
    let bind_group_layout = uniform_layout(device);
    let layout = device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
        label: Some(&format!("{label} pipeline layout")),
        bind_group_layouts: &[Some(&bind_group_layout), textures],
        immediate_size: 0,
    });
    (shader, bind_group_layout, layout)
}

fn uniform_layout(device: &wgpu::Device) -> wgpu::BindGroupLayout {
    device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
        label: Some("draw uniforms"),
        entries: &[wgpu::BindGroupLayoutEntry {
            binding: 0,
            visibility: wgpu::ShaderStages::VERTEX_FRAGMENT,
            ty: wgpu::BindingType::Buffer {
                ty: wgpu::BufferBindingType::Uniform,
                has_dynamic_offset: true,
                min_binding_size: wgpu::BufferSize::new(UNIFORM_STRIDE),
            },
            count: None,
        }],
    })
}

/// One uniform block per item, bound with dynamic offsets; None when there is nothing to draw.
fn uniform_bind_group(
    ctx: &GpuContext,
    layout: &wgpu::BindGroupLayout,
    camera: &CameraMatrices,
    items: &[DrawItem],
    width: u32,
    height: u32,
) -> Option<wgpu::BindGroup> {
    if items.is_empty() {
        return None;
    }
    let uniforms: Vec<DrawUniforms> = items
        .iter()
        .map(|item| {
            let normal = Mat3::from_mat4(item.world_from_model).inverse().transpose();
            let s = &item.style;
            DrawUniforms {
                clip_from_world: camera.clip_from_world.to_cols_array_2d(),
                world_from_model: item.world_from_model.to_cols_array_2d(),
                normal_from_model: Mat4::from_mat3(normal).to_cols_array_2d(),
                eye_world: camera.eye.extend(1.0).to_array(),
                tint: s.tint,
                params: [s.shading.code(), if s.wireframe { 1.0 } else { 0.0 }, s.height_range.0, s.height_range.1],
                viewport: [width as f32, height as f32, s.point_radius_px, s.wire_width_px],
            }
        })
        .collect();
    let buffer = ctx.device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
        label: Some("draw uniforms"),
        contents: bytemuck::cast_slice(&uniforms),
        usage: wgpu::BufferUsages::UNIFORM,
    });
    Some(ctx.device.create_bind_group(&wgpu::BindGroupDescriptor {
        label: Some("draw uniforms"),
        layout,
        entries: &[wgpu::BindGroupEntry {
            binding: 0,
            resource: wgpu::BindingResource::Buffer(wgpu::BufferBinding {
                buffer: &buffer,
                offset: 0,
                size: wgpu::BufferSize::new(UNIFORM_STRIDE),
            }),
        }],
    }))
}

/// Renders depth maps: per pixel, the distance along the camera's viewing axis of the nearest
/// surface (0 where nothing was hit). One sample per pixel: averaging depths across a
/// silhouette would invent points between foreground and background.
pub(crate) struct DepthRenderer {
    bind_group_layout: wgpu::BindGroupLayout,
    pipeline: wgpu::RenderPipeline,
    /// R32Float, or RGBA8 holding the depth as 32-bit fixed point where floats cannot be rendered.
    format: wgpu::TextureFormat,
}

/// Depths packed into RGBA8 cover 0..DEPTH_PACK_RANGE (the cameras sit at 3.5; far is 20).
pub(crate) const DEPTH_PACK_RANGE: f32 = 32.0;

impl DepthRenderer {
    pub fn new(ctx: &GpuContext) -> DepthRenderer {
        let device = &ctx.device;
        // The depth pass samples no texture: its layout has the uniforms only.
        let (shader, bind_group_layout, layout) = mesh_shader_and_layout(device, "depth", None);
        let attributes = wgpu::vertex_attr_array![0 => Float32x3, 1 => Float32x3, 2 => Float32x3];
        let buffers = [Some(wgpu::VertexBufferLayout {
            array_stride: std::mem::size_of::<GpuVertex>() as u64,
            step_mode: wgpu::VertexStepMode::Vertex,
            attributes: &attributes,
        })];
        let format = if ctx.float_targets { wgpu::TextureFormat::R32Float } else { wgpu::TextureFormat::Rgba8Unorm };
        let targets = [Some(wgpu::ColorTargetState { format, blend: None, write_mask: wgpu::ColorWrites::ALL })];
        let pipeline = device.create_render_pipeline(&wgpu::RenderPipelineDescriptor {
            label: Some("depth map"),
            layout: Some(&layout),
            vertex: wgpu::VertexState {
                module: &shader,
                entry_point: Some("vs_triangles"),
                compilation_options: Default::default(),
                buffers: &buffers,
            },
            primitive: wgpu::PrimitiveState {
                topology: wgpu::PrimitiveTopology::TriangleList,
                cull_mode: None,
                ..Default::default()
            },
            depth_stencil: Some(wgpu::DepthStencilState {
                format: DEPTH_FORMAT,
                depth_write_enabled: Some(true),
                depth_compare: Some(wgpu::CompareFunction::Less),
                stencil: Default::default(),
                bias: Default::default(),
            }),
            multisample: Default::default(),
            fragment: Some(wgpu::FragmentState {
                module: &shader,
                entry_point: Some(if ctx.float_targets { "fs_depth" } else { "fs_depth_packed" }),
                compilation_options: Default::default(),
                targets: &targets,
            }),
            multiview_mask: None,
            cache: None,
        });
        DepthRenderer { bind_group_layout, pipeline, format }
    }

    /// Render and read back a `width` x `height` depth map, rows top to bottom.
    pub fn render(
        &self,
        ctx: &GpuContext,
        width: u32,
        height: u32,
        camera: &CameraMatrices,
        items: &[DrawItem],
    ) -> Result<Vec<f32>, RenderError> {
        check_target_size(ctx, width, height)?;
        let size = wgpu::Extent3d { width, height, depth_or_array_layers: 1 };
        let color = ctx.device.create_texture(&wgpu::TextureDescriptor {
            label: Some("depth map"),
            size,
            mip_level_count: 1,
            sample_count: 1,
            dimension: wgpu::TextureDimension::D2,
            format: self.format,
            usage: wgpu::TextureUsages::RENDER_ATTACHMENT | wgpu::TextureUsages::COPY_SRC,
            view_formats: &[],
        });
        let zbuf = ctx.device.create_texture(&wgpu::TextureDescriptor {
            label: Some("depth map z-buffer"),
            size,
            mip_level_count: 1,
            sample_count: 1,
            dimension: wgpu::TextureDimension::D2,
            format: DEPTH_FORMAT,
            usage: wgpu::TextureUsages::RENDER_ATTACHMENT,
            view_formats: &[],
        });
        let (color_view, z_view) = (color.create_view(&Default::default()), zbuf.create_view(&Default::default()));
        let bind_group = uniform_bind_group(ctx, &self.bind_group_layout, camera, items, width, height);
        let mut encoder =
            ctx.device.create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some("depth map") });
        {
            let mut pass = encoder.begin_render_pass(&wgpu::RenderPassDescriptor {
                label: Some("depth map pass"),
                color_attachments: &[Some(wgpu::RenderPassColorAttachment {
                    view: &color_view,
                    depth_slice: None,
                    resolve_target: None,
                    ops: wgpu::Operations {
                        load: wgpu::LoadOp::Clear(wgpu::Color::TRANSPARENT),
                        store: wgpu::StoreOp::Store,
                    },
                })],
                depth_stencil_attachment: Some(wgpu::RenderPassDepthStencilAttachment {
                    view: &z_view,
                    depth_ops: Some(wgpu::Operations { load: wgpu::LoadOp::Clear(1.0), store: wgpu::StoreOp::Discard }),
                    stencil_ops: None,
                }),
                timestamp_writes: None,
                occlusion_query_set: None,
                multiview_mask: None,
            });
            if let Some(bg) = &bind_group {
                pass.set_pipeline(&self.pipeline);
                for (i, item) in items.iter().enumerate() {
                    if let Some(tri) = &item.mesh.triangles {
                        pass.set_bind_group(0, bg, &[(i as u64 * UNIFORM_STRIDE) as u32]);
                        pass.set_vertex_buffer(0, tri.slice(..));
                        pass.draw(0..item.mesh.triangle_vertex_count, 0..1);
                    }
                }
            }
        }
        ctx.queue.submit([encoder.finish()]);
        let bytes = read_texture_raw(ctx, &color, width, height, 4)?;
        // A Vec<u8> need not be 4-byte aligned, so no cast_slice here.
        if self.format == wgpu::TextureFormat::R32Float {
            return Ok(bytes.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect());
        }
        // Packed: little-endian 32-bit fixed point of depth / DEPTH_PACK_RANGE (see fs_depth_packed).
        Ok(bytes
            .chunks_exact(4)
            .map(|c| u32::from_le_bytes([c[0], c[1], c[2], c[3]]) as f32 / u32::MAX as f32 * DEPTH_PACK_RANGE)
            .collect())
    }
}

/// Read a 4-byte-per-texel 2D texture (RGBA8 or BGRA8) back to the CPU as RGBA.
fn read_texture_rgba8(
    ctx: &GpuContext,
    texture: &wgpu::Texture,
    width: u32,
    height: u32,
) -> Result<image::RgbaImage, RenderError> {
    let bytes = read_texture_raw(ctx, texture, width, height, 4)?;
    let mut img = image::RgbaImage::from_raw(width, height, bytes)
        .ok_or_else(|| RenderError::Readback("size mismatch".into()))?;
    if matches!(texture.format(), wgpu::TextureFormat::Bgra8Unorm | wgpu::TextureFormat::Bgra8UnormSrgb) {
        for p in img.pixels_mut() {
            p.0.swap(0, 2);
        }
    }
    Ok(img)
}

/// Raw texel bytes, rows tightly packed.
fn read_texture_raw(
    ctx: &GpuContext,
    texture: &wgpu::Texture,
    width: u32,
    height: u32,
    bytes_per_texel: u32,
) -> Result<Vec<u8>, RenderError> {
    let unpadded = width * bytes_per_texel;
    // Copies must use rows aligned to 256 bytes.
    let padded = unpadded.div_ceil(wgpu::COPY_BYTES_PER_ROW_ALIGNMENT) * wgpu::COPY_BYTES_PER_ROW_ALIGNMENT;
    let buffer = ctx.device.create_buffer(&wgpu::BufferDescriptor {
        label: Some("readback"),
        size: padded as u64 * height as u64,
        usage: wgpu::BufferUsages::COPY_DST | wgpu::BufferUsages::MAP_READ,
        mapped_at_creation: false,
    });
    let mut encoder = ctx.device.create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some("readback") });
    encoder.copy_texture_to_buffer(
        wgpu::TexelCopyTextureInfo {
            texture,
            mip_level: 0,
            origin: wgpu::Origin3d::ZERO,
            aspect: wgpu::TextureAspect::All,
        },
        wgpu::TexelCopyBufferInfo {
            buffer: &buffer,
            layout: wgpu::TexelCopyBufferLayout {
                offset: 0,
                bytes_per_row: Some(padded),
                rows_per_image: Some(height),
            },
        },
        wgpu::Extent3d { width, height, depth_or_array_layers: 1 },
    );
    ctx.queue.submit([encoder.finish()]);
    let data = read_mapped(ctx, &buffer)?;
    let mut out = Vec::with_capacity((unpadded * height) as usize);
    for row in data.chunks_exact(padded as usize) {
        out.extend_from_slice(&row[..unpadded as usize]);
    }
    Ok(out)
}

/// The bytes of a `MAP_READ` buffer once the work submitted before has written it: mapped,
/// waited for, copied out and unmapped.
pub(crate) fn read_mapped(ctx: &GpuContext, buffer: &wgpu::Buffer) -> Result<Vec<u8>, RenderError> {
    let (tx, rx) = std::sync::mpsc::channel();
    buffer.slice(..).map_async(wgpu::MapMode::Read, move |r| {
        let _ = tx.send(r);
    });
    ctx.device.poll(wgpu::PollType::wait_indefinitely()).map_err(|e| RenderError::Readback(e.to_string()))?;
    rx.recv().map_err(|e| RenderError::Readback(e.to_string()))?.map_err(|e| RenderError::Readback(e.to_string()))?;
    let data = buffer.get_mapped_range(..).map_err(|e| RenderError::Readback(e.to_string()))?;
    let out = data.to_vec();
    drop(data);
    buffer.unmap();
    Ok(out)
}

/// A compute shader's storage-buffer binding (read-only or read-write, no dynamic offset).
pub(crate) fn storage_entry(binding: u32, read_only: bool) -> wgpu::BindGroupLayoutEntry {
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

/// `size` bytes of a buffer from `offset`, copied to a mappable buffer and read back.
pub(crate) fn read_range(
    ctx: &GpuContext,
    buffer: &wgpu::Buffer,
    offset: u64,
    size: u64,
) -> Result<Vec<u8>, RenderError> {
    Ok(read_ranges(ctx, &[(buffer, offset, size)])?.pop().unwrap_or_default())
}

/// Several (buffer, offset, size) ranges read back with one copy each into one mappable buffer
/// and one wait, so a render that needs three results waits for the device once.
pub(crate) fn read_ranges(ctx: &GpuContext, ranges: &[(&wgpu::Buffer, u64, u64)]) -> Result<Vec<Vec<u8>>, RenderError> {
    // Each range padded to a whole number of words (copies move multiples of four bytes).
    let sizes: Vec<u64> = ranges.iter().map(|&(_, _, size)| size.max(4).next_multiple_of(4)).collect();
    let total: u64 = sizes.iter().sum();
    let staging = ctx.device.create_buffer(&wgpu::BufferDescriptor {
        label: Some("readback"),
        size: total,
        usage: wgpu::BufferUsages::COPY_DST | wgpu::BufferUsages::MAP_READ,
        mapped_at_creation: false,
    });
    let mut encoder = ctx.device.create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some("readback") });
    let mut at = 0;
    for (&(buffer, offset, _), &size) in ranges.iter().zip(&sizes) {
        encoder.copy_buffer_to_buffer(buffer, offset, &staging, at, size);
        at += size;
    }
    ctx.queue.submit([encoder.finish()]);
    let bytes = read_mapped(ctx, &staging)?;
    let mut out = Vec::with_capacity(ranges.len());
    let mut at = 0usize;
    for (&(_, _, size), &padded) in ranges.iter().zip(&sizes) {
        out.push(bytes[at..at + size as usize].to_vec());
        at += padded as usize;
    }
    Ok(out)
}

/// Wait for all submitted GPU work (benchmarks time whole frames with it).
pub fn wait_idle(ctx: &GpuContext) {
    let _ = ctx.device.poll(wgpu::PollType::wait_indefinitely());
}

//! Gaussian splats drawn with wgpu (shaders/splats.wgsl): instanced quads with each Gaussian's
//! projected footprint, sorted back to front on the CPU and blended "over". Draws into the
//! same offscreen targets as [`super::MeshRenderer`] (same colour format and sample count).

use super::{GpuContext, OffscreenTarget};
use glam::{Mat3, Mat4, Vec3};

/// One Gaussian as this renderer draws it: its centre, its 3-D covariance, opacity and colour.
/// The renderer's own type (it knows nothing of the pipeline's model); whoever holds Gaussians
/// in another form says how to make this from them ([`DrawSplat::from_axes`] for scales along
/// rotated axes).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct DrawSplat {
    pub mean: Vec3,
    pub covariance: Mat3,
    pub opacity: f32,
    /// Linear RGB in [0, 1].
    pub color: Vec3,
}

impl DrawSplat {
    /// A Gaussian with standard deviations `scale` along the columns of `rotation`:
    /// covariance R S Sᵀ Rᵀ.
    pub fn from_axes(mean: Vec3, scale: Vec3, rotation: Mat3, opacity: f32, color: Vec3) -> DrawSplat {
        let m = rotation * Mat3::from_diagonal(scale);
        DrawSplat { mean, covariance: m * m.transpose(), opacity, color }
    }
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct SplatInstance {
    mean_opacity: [f32; 4],
    color: [f32; 4],
    cov_a: [f32; 4],
    cov_b: [f32; 4],
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct SplatUniforms {
    view_from_world: [[f32; 4]; 4],
    clip_from_view: [[f32; 4]; 4],
    lens: [f32; 4],
    params: [f32; 4],
}

/// A splat camera: a look-at view and a perspective lens.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SplatCamera {
    /// OpenGL convention (looks down -Z).
    pub view_from_world: Mat4,
    pub fov_y_rad: f32,
    pub near: f32,
    pub far: f32,
}

pub struct SplatRenderer {
    pipeline: wgpu::RenderPipeline,
    layout: wgpu::BindGroupLayout,
    uniforms: wgpu::Buffer,
    bind_group: wgpu::BindGroup,
    instances: Option<(wgpu::Buffer, usize)>,
    /// The target encodes sRGB: colours are converted to linear before blending.
    srgb: bool,
}

impl SplatRenderer {
    pub fn new(ctx: &GpuContext, color_format: wgpu::TextureFormat, sample_count: u32) -> SplatRenderer {
        let device = &ctx.device;
        let shader = device.create_shader_module(wgpu::ShaderModuleDescriptor {
            label: Some("splats.wgsl"),
            source: wgpu::ShaderSource::Wgsl(include_str!("../../shaders/splats.wgsl").into()),
        });
        let layout = device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
            label: Some("splat uniforms"),
            entries: &[wgpu::BindGroupLayoutEntry {
                binding: 0,
                visibility: wgpu::ShaderStages::VERTEX,
                ty: wgpu::BindingType::Buffer {
                    ty: wgpu::BufferBindingType::Uniform,
                    has_dynamic_offset: false,
                    min_binding_size: None,
                },
                count: None,
            }],
        });
        let pipeline_layout = device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
            label: Some("splats"),
            bind_group_layouts: &[Some(&layout)],
            immediate_size: 0,
        });
        let attributes = wgpu::vertex_attr_array![0 => Float32x4, 1 => Float32x4, 2 => Float32x4, 3 => Float32x4];
        let pipeline = device.create_render_pipeline(&wgpu::RenderPipelineDescriptor {
            label: Some("splats"),
            layout: Some(&pipeline_layout),
            vertex: wgpu::VertexState {
                module: &shader,
                entry_point: Some("vs_splat"),
                compilation_options: Default::default(),
                buffers: &[Some(wgpu::VertexBufferLayout {
                    array_stride: std::mem::size_of::<SplatInstance>() as u64,
                    step_mode: wgpu::VertexStepMode::Instance,
                    attributes: &attributes,
                })],
            },
            fragment: Some(wgpu::FragmentState {
                module: &shader,
                entry_point: Some("fs_splat"),
                compilation_options: Default::default(),
                targets: &[Some(wgpu::ColorTargetState {
                    format: color_format,
                    blend: Some(wgpu::BlendState::PREMULTIPLIED_ALPHA_BLENDING),
                    write_mask: wgpu::ColorWrites::ALL,
                })],
            }),
            primitive: wgpu::PrimitiveState {
                topology: wgpu::PrimitiveTopology::TriangleList,
                cull_mode: None,
                ..Default::default()
            },
            // The targets have a depth attachment; splats neither test nor write it.
            depth_stencil: Some(wgpu::DepthStencilState {
                format: super::DEPTH_FORMAT,
                depth_write_enabled: Some(false),
                depth_compare: Some(wgpu::CompareFunction::Always),
                stencil: Default::default(),
                bias: Default::default(),
            }),
            multisample: wgpu::MultisampleState { count: sample_count, ..Default::default() },
            multiview_mask: None,
            cache: None,
        });
        let uniforms = device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("splat uniforms"),
            size: std::mem::size_of::<SplatUniforms>() as u64,
            usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let bind_group = device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some("splat uniforms"),
            layout: &layout,
            entries: &[wgpu::BindGroupEntry { binding: 0, resource: uniforms.as_entire_binding() }],
        });
        SplatRenderer { pipeline, layout, uniforms, bind_group, instances: None, srgb: color_format.is_srgb() }
    }

    /// Draw `splats` into `target` (cleared to `clear`) and submit.
    pub fn render(
        &mut self,
        ctx: &GpuContext,
        target: &OffscreenTarget,
        camera: &SplatCamera,
        splats: &[DrawSplat],
        clear: [f64; 4],
    ) {
        let _ = &self.layout;
        // Back to front along the viewing axis.
        let view = camera.view_from_world;
        let mut order: Vec<(f32, usize)> =
            splats.iter().enumerate().map(|(i, s)| (view.transform_point3(s.mean).z, i)).collect();
        order.sort_by(|a, b| a.0.total_cmp(&b.0));
        let instances: Vec<SplatInstance> = order
            .iter()
            .map(|&(_, i)| {
                let s = &splats[i];
                let c = s.covariance;
                SplatInstance {
                    mean_opacity: [s.mean.x, s.mean.y, s.mean.z, s.opacity],
                    color: [s.color.x, s.color.y, s.color.z, 1.0],
                    cov_a: [c.x_axis.x, c.y_axis.x, c.z_axis.x, 0.0],
                    cov_b: [c.y_axis.y, c.z_axis.y, c.z_axis.z, 0.0],
                }
            })
            .collect();
        if !instances.is_empty() {
            let bytes: &[u8] = bytemuck::cast_slice(&instances);
            let fits = self.instances.as_ref().is_some_and(|(_, cap)| *cap >= instances.len());
            if !fits {
                let buffer = ctx.device.create_buffer(&wgpu::BufferDescriptor {
                    label: Some("splat instances"),
                    size: bytes.len() as u64,
                    usage: wgpu::BufferUsages::VERTEX | wgpu::BufferUsages::COPY_DST,
                    mapped_at_creation: false,
                });
                self.instances = Some((buffer, instances.len()));
            }
            if let Some((buffer, _)) = &self.instances {
                ctx.queue.write_buffer(buffer, 0, bytes);
            }
        }
        let (w, h) = (target.width as f32, target.height as f32);
        let aspect = w / h.max(1.0);
        let clip_from_view = super::camera::clip_from_view(camera.fov_y_rad, aspect, camera.near, camera.far);
        let fy = 0.5 * h / (0.5 * camera.fov_y_rad).tan();
        let uniforms = SplatUniforms {
            view_from_world: view.to_cols_array_2d(),
            clip_from_view: clip_from_view.to_cols_array_2d(),
            lens: [fy, fy, w, h],
            params: [camera.near, 3.0, 0.3, if self.srgb { 1.0 } else { 0.0 }],
        };
        ctx.queue.write_buffer(&self.uniforms, 0, bytemuck::bytes_of(&uniforms));
        let mut encoder =
            ctx.device.create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some("splat render") });
        {
            let (view_tex, resolve) = target.attachments();
            let mut pass = encoder.begin_render_pass(&wgpu::RenderPassDescriptor {
                label: Some("splat pass"),
                color_attachments: &[Some(wgpu::RenderPassColorAttachment {
                    view: view_tex,
                    depth_slice: None,
                    resolve_target: resolve,
                    ops: wgpu::Operations {
                        load: wgpu::LoadOp::Clear(wgpu::Color { r: clear[0], g: clear[1], b: clear[2], a: clear[3] }),
                        store: wgpu::StoreOp::Store,
                    },
                })],
                depth_stencil_attachment: Some(wgpu::RenderPassDepthStencilAttachment {
                    view: target.depth(),
                    depth_ops: Some(wgpu::Operations { load: wgpu::LoadOp::Clear(1.0), store: wgpu::StoreOp::Discard }),
                    stencil_ops: None,
                }),
                timestamp_writes: None,
                occlusion_query_set: None,
                multiview_mask: None,
            });
            if let Some((buffer, _)) = &self.instances
                && !instances.is_empty()
            {
                pass.set_pipeline(&self.pipeline);
                pass.set_bind_group(0, &self.bind_group, &[]);
                pass.set_vertex_buffer(
                    0,
                    buffer.slice(..(instances.len() * std::mem::size_of::<SplatInstance>()) as u64),
                );
                pass.draw(0..6, 0..instances.len() as u32);
            }
        }
        ctx.queue.submit([encoder.finish()]);
    }
}

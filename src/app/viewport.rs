//! The 3D viewport: renders the scene offscreen with the shared wgpu device and shows the
//! result as an egui texture (egui's own pass has no depth buffer, so 3D is never drawn
//! into it directly).

use crate::geometry::Mesh;
use crate::render::camera::OrbitCamera;
use crate::render::{DrawItem, DrawStyle, GpuContext, GpuMesh, MeshRenderer, OffscreenTarget, RenderError, Shading};
use egui::mutex::RwLock;
use glam::Mat4;
use std::sync::Arc;

pub use super::view::{BACKGROUND, Layout, SOURCE_TINT, Surface, TARGET_TINT, ViewSettings, ViewShading};

/// Everything that decides what the viewport shows: when it is unchanged, the last frame
/// is shown again instead of re-rendering (software rasterising is not free).
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) struct SceneKey {
    pub camera: OrbitCamera,
    pub target_from_model: Mat4,
    pub settings: ViewSettings,
    pub source_generation: u64,
    pub target_generation: u64,
    pub size_px: [u32; 2],
    pub height_range: (f32, f32),
    /// 0 when no camera frustums are drawn.
    pub cameras_generation: u64,
    pub surface: Surface,
    pub texture_generation: u64,
    /// 0 when no picked points are marked.
    pub markers_generation: u64,
    /// 0 when the source pane shows the source; else the Gaussians of `sync_splats`.
    pub splats_generation: u64,
}

struct Pane {
    target: OffscreenTarget,
    texture_id: egui::TextureId,
}

/// GPU state of the viewport.
pub(crate) struct Viewport {
    pub gpu: GpuContext,
    renderer: MeshRenderer,
    egui_renderer: Arc<RwLock<egui_wgpu::Renderer>>,
    panes: Vec<Pane>,
    source_mesh: Option<(u64, GpuMesh)>,
    target_mesh: Option<(u64, GpuMesh)>,
    cameras_mesh: Option<(u64, GpuMesh)>,
    texture: Option<(u64, crate::render::GpuTexture)>,
    /// Marked points: on the source (left pane) and on the target (right pane).
    markers: Option<(u64, GpuMesh, GpuMesh)>,
    /// Whether the uploaded source carries the current pose (re-uploads reset it to rest).
    source_posed: bool,
    last_key: Option<SceneKey>,
    pub last_render_ms: f32,
    splat_renderer: crate::render::splats::SplatRenderer,
    splats: Option<(u64, Vec<crate::render::splats::DrawSplat>)>,
}

impl Viewport {
    pub fn new(render_state: &egui_wgpu::RenderState) -> Viewport {
        let gpu =
            GpuContext::from_adapter(&render_state.adapter, render_state.device.clone(), render_state.queue.clone());
        // egui samples user textures as sRGB, so render into an sRGB target.
        let renderer = MeshRenderer::new(&gpu, wgpu::TextureFormat::Rgba8UnormSrgb, 4);
        let splat_renderer = crate::render::splats::SplatRenderer::new(&gpu, wgpu::TextureFormat::Rgba8UnormSrgb, 4);
        Viewport {
            gpu,
            renderer,
            egui_renderer: render_state.renderer.clone(),
            panes: Vec::new(),
            source_mesh: None,
            target_mesh: None,
            cameras_mesh: None,
            texture: None,
            markers: None,
            source_posed: false,
            last_key: None,
            last_render_ms: 0.0,
            splat_renderer,
            splats: None,
        }
    }

    /// The Gaussians the source pane shows when the scene key asks for them (made by `make`
    /// only when `generation` changed).
    pub(crate) fn sync_splats(
        &mut self,
        generation: u64,
        make: impl FnOnce() -> Vec<crate::render::splats::DrawSplat>,
    ) {
        if self.splats.as_ref().map(|(g, _)| *g) != Some(generation) {
            self.splats = Some((generation, make()));
            self.last_key = None;
        }
    }

    /// Upload a mesh if its generation changed. Errors (e.g. too large for the GPU) leave
    /// the previous upload in place.
    pub(crate) fn sync_mesh(
        &mut self,
        is_source: bool,
        generation: u64,
        mesh: Option<&Mesh>,
    ) -> Result<(), RenderError> {
        let slot = if is_source { &mut self.source_mesh } else { &mut self.target_mesh };
        match mesh {
            None => *slot = None,
            Some(m) => {
                if slot.as_ref().map(|(g, _)| *g) != Some(generation) {
                    let uploaded = GpuMesh::new(&self.gpu, m)?;
                    *slot = Some((generation, uploaded));
                    self.last_key = None;
                    if is_source {
                        self.source_posed = false;
                    }
                }
            }
        }
        Ok(())
    }

    /// The shown pose changed: upload it on the next `pose_source`.
    pub(crate) fn invalidate_source_pose(&mut self) {
        self.source_posed = false;
    }

    /// Show the source at `positions` (same vertices, its own faces for the normals).
    pub(crate) fn pose_source(&mut self, positions: &[glam::Vec3], faces: &[[u32; 3]]) {
        if self.source_posed {
            return;
        }
        if let Some((_, m)) = self.source_mesh.as_mut() {
            let mesh = Mesh { positions: positions.to_vec(), faces: faces.to_vec(), ..Default::default() };
            let normals = mesh.compute_vertex_normals();
            m.update_positions(&self.gpu, positions, &normals);
            self.source_posed = true;
            self.last_key = None;
        }
    }

    /// The camera frustums to draw (None hides them).
    pub(crate) fn sync_cameras(&mut self, generation: u64, mesh: Option<&Mesh>) -> Result<(), RenderError> {
        match mesh {
            None => self.cameras_mesh = None,
            Some(m) => {
                if self.cameras_mesh.as_ref().map(|(g, _)| *g) != Some(generation) {
                    self.cameras_mesh = Some((generation, GpuMesh::new(&self.gpu, m)?));
                    self.last_key = None;
                }
            }
        }
        Ok(())
    }

    /// The image [`Surface::Textured`] samples (None removes it).
    pub(crate) fn sync_texture(
        &mut self,
        generation: u64,
        image: Option<&image::RgbaImage>,
    ) -> Result<(), RenderError> {
        match image {
            None => self.texture = None,
            Some(img) => {
                if self.texture.as_ref().map(|(g, _)| *g) != Some(generation) {
                    self.texture = Some((generation, self.renderer.create_texture(&self.gpu, img)?));
                    self.last_key = None;
                }
            }
        }
        Ok(())
    }

    /// Points to mark on the source and on the target (model space of each), drawn as discs.
    pub(crate) fn sync_markers(
        &mut self,
        generation: u64,
        points: Option<(&[glam::Vec3], &[glam::Vec3])>,
    ) -> Result<(), RenderError> {
        match points {
            None => self.markers = None,
            Some((s, t)) => {
                if self.markers.as_ref().map(|(g, _, _)| *g) != Some(generation) {
                    let cloud = |p: &[glam::Vec3]| Mesh {
                        positions: p.to_vec(),
                        colors: Some(vec![[1.0, 0.1, 0.6]; p.len()]),
                        ..Default::default()
                    };
                    self.markers =
                        Some((generation, GpuMesh::new(&self.gpu, &cloud(s))?, GpuMesh::new(&self.gpu, &cloud(t))?));
                    self.last_key = None;
                }
            }
        }
        Ok(())
    }

    fn ensure_panes(&mut self, count: usize, width: u32, height: u32) -> Result<(), RenderError> {
        let ok = self.panes.len() == count
            && self.panes.iter().all(|p| p.target.width == width && p.target.height == height);
        if ok {
            return Ok(());
        }
        let mut egui_renderer = self.egui_renderer.write();
        for pane in self.panes.drain(..) {
            egui_renderer.free_texture(&pane.texture_id);
        }
        for _ in 0..count {
            let target = self.renderer.create_target(&self.gpu, width, height)?;
            let texture_id =
                egui_renderer.register_native_texture(&self.gpu.device, target.color_view(), wgpu::FilterMode::Linear);
            self.panes.push(Pane { target, texture_id });
        }
        self.last_key = None;
        Ok(())
    }

    /// Render (when anything changed) and return one texture per pane.
    pub fn frame(&mut self, key: SceneKey) -> Result<Vec<egui::TextureId>, RenderError> {
        let panes = match key.settings.layout {
            Layout::SideBySide => 2,
            Layout::Overlay => 1,
        };
        let [w, h] = key.size_px;
        self.ensure_panes(panes, w.max(1), h.max(1))?;
        if self.last_key != Some(key) {
            let started = std::time::Instant::now();
            let s = key.settings;
            let base = DrawStyle {
                shading: match s.shading {
                    ViewShading::Lit | ViewShading::Points => Shading::Lit,
                    ViewShading::Flat => Shading::Flat,
                    ViewShading::Height => Shading::Height,
                    ViewShading::Normals => Shading::Normals,
                    ViewShading::TextureTransfer | ViewShading::PositionTransfer | ViewShading::GroundTruthError => {
                        match key.surface {
                            Surface::Checker => Shading::Checker,
                            Surface::Textured => Shading::Textured,
                            Surface::Colors => Shading::Diffuse,
                            Surface::Role => Shading::Lit,
                        }
                    }
                },
                wireframe: s.wireframe,
                height_range: key.height_range,
                point_radius_px: s.point_radius_px,
                as_points: s.shading == ViewShading::Points,
                ..Default::default()
            };
            // Transferred colours are shown as they are; the role tints would distort them.
            let plain = key.surface != Surface::Role && s.shading.is_transfer();
            let (stint, ttint) = if plain { ([1.0; 3], [1.0; 3]) } else { (SOURCE_TINT, TARGET_TINT) };
            let texture = self.texture.as_ref().map(|(_, t)| t);
            let source_item = self.source_mesh.as_ref().map(|(_, m)| DrawItem {
                mesh: m,
                world_from_model: Mat4::IDENTITY,
                style: DrawStyle { tint: [stint[0], stint[1], stint[2], 1.0], ..base },
                texture,
            });
            let target_alpha = if s.layout == Layout::Overlay { s.target_opacity.clamp(0.05, 1.0) } else { 1.0 };
            let target_item = self.target_mesh.as_ref().map(|(_, m)| DrawItem {
                mesh: m,
                world_from_model: key.target_from_model,
                style: DrawStyle { tint: [ttint[0], ttint[1], ttint[2], target_alpha], ..base },
                texture,
            });
            let marker_style =
                DrawStyle { shading: Shading::Unlit, as_points: true, point_radius_px: 7.0, ..Default::default() };
            let source_marker = self.markers.as_ref().filter(|_| key.markers_generation != 0).map(|(_, m, _)| {
                DrawItem { mesh: m, world_from_model: Mat4::IDENTITY, style: marker_style, texture: None }
            });
            let target_marker = self.markers.as_ref().filter(|_| key.markers_generation != 0).map(|(_, _, m)| {
                DrawItem { mesh: m, world_from_model: key.target_from_model, style: marker_style, texture: None }
            });
            let aspect = w as f32 / h.max(1) as f32;
            let cam = key.camera.matrices(aspect);
            let cameras_item = || {
                self.cameras_mesh.as_ref().filter(|_| key.cameras_generation != 0).map(|(_, m)| DrawItem {
                    mesh: m,
                    world_from_model: Mat4::IDENTITY,
                    style: DrawStyle {
                        shading: Shading::Unlit,
                        wireframe: true,
                        wire_width_px: 1.0,
                        tint: [1.0, 1.0, 1.0, 0.3],
                        ..Default::default()
                    },
                    texture: None,
                })
            };
            let splats = self
                .splats
                .as_ref()
                .filter(|(g, _)| key.splats_generation != 0 && *g == key.splats_generation)
                .map(|(_, s)| s);
            if let Some(splats) = splats {
                let camera = crate::render::splats::SplatCamera {
                    view_from_world: key.camera.view_from_world(),
                    // As OrbitCamera::matrices: a tall pane keeps the angle horizontally.
                    fov_y_rad: {
                        let half = 0.5 * key.camera.fov_y_deg.to_radians();
                        if aspect < 1.0 { 2.0 * (half.tan() / aspect).atan() } else { 2.0 * half }
                    },
                    near: (key.camera.distance * 0.01).max(1e-3),
                    far: key.camera.distance * 10.0 + 10.0,
                };
                self.splat_renderer.render(&self.gpu, &self.panes[0].target, &camera, splats, [0.0, 0.0, 0.0, 1.0]);
                if let Layout::SideBySide = s.layout {
                    let right: Vec<DrawItem> = target_item.into_iter().chain(target_marker).collect();
                    self.renderer.render(&self.gpu, &self.panes[1].target, &cam, &right, BACKGROUND);
                }
                self.last_render_ms = started.elapsed().as_secs_f32() * 1000.0;
                self.last_key = Some(key);
                return Ok(self.panes.iter().map(|p| p.texture_id).collect());
            }
            match s.layout {
                Layout::Overlay => {
                    let items: Vec<DrawItem> = source_item
                        .into_iter()
                        .chain(target_item)
                        .chain(source_marker)
                        .chain(target_marker)
                        .chain(cameras_item())
                        .collect();
                    self.renderer.render(&self.gpu, &self.panes[0].target, &cam, &items, BACKGROUND);
                }
                Layout::SideBySide => {
                    let left: Vec<DrawItem> =
                        source_item.into_iter().chain(source_marker).chain(cameras_item()).collect();
                    let right: Vec<DrawItem> =
                        target_item.into_iter().chain(target_marker).chain(cameras_item()).collect();
                    self.renderer.render(&self.gpu, &self.panes[0].target, &cam, &left, BACKGROUND);
                    self.renderer.render(&self.gpu, &self.panes[1].target, &cam, &right, BACKGROUND);
                }
            }
            self.last_render_ms = started.elapsed().as_secs_f32() * 1000.0;
            self.last_key = Some(key);
        }
        Ok(self.panes.iter().map(|p| p.texture_id).collect())
    }
}

/// The error colour map for egui painting (see [`super::view::error_rgb`]).
pub(crate) fn error_color(t: f32) -> egui::Color32 {
    let [r, g, b] = super::view::error_rgb(t);
    egui::Color32::from_rgb(r, g, b)
}

/// The turbo colour map for egui painting (see [`super::view::turbo_rgb`]).
pub(crate) fn turbo(t: f32) -> egui::Color32 {
    let [r, g, b] = super::view::turbo_rgb(t);
    egui::Color32::from_rgb(r, g, b)
}

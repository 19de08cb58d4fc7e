//! Stage 1: render both shapes from the same K cameras with SRIF's height colour code, plus a
//! depth map and a silhouette mask per view, and the cameras in OpenCV and OpenGL conventions.

use crate::geometry::Mesh;
use crate::geometry::io::atomic_write;
use crate::geometry::transform::{Alignment, Similarity};
use crate::render::camera::{CameraMatrices, clip_from_view, view_from_world};
use crate::render::{DepthRenderer, DrawItem, DrawStyle, GpuContext, GpuMesh, MeshRenderer, RenderError, Shading};
use glam::{Mat3, Mat4, Vec3, Vec4};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};

/// Cameras on the Fibonacci sphere.
pub const FIBONACCI_VIEWS: usize = 32;
/// Distance of every camera from the origin (the normalised shape sits in the unit sphere).
pub(crate) const CAMERA_RADIUS: f32 = 3.5;
/// Vertical field of view.
pub(crate) const FOV_Y_DEG: f32 = 30.0;
/// The 16 of 32 views the reference pipeline keeps.
pub const SRIF_SUBSET_16: [usize; 16] = [0, 5, 6, 7, 8, 9, 12, 15, 16, 18, 19, 21, 22, 28, 29, 30];
/// Largest image side accepted.
pub(crate) const MAX_SIZE: u32 = 2048;
/// Depth PNGs store round(depth * DEPTH_SCALE) as 16-bit; 0 means no surface.
pub const DEPTH_SCALE: f32 = 10_000.0;

/// Eye position of Fibonacci camera `i` (0-based) of `FIBONACCI_VIEWS`:
/// phi = arccos(1 - 2(i + 0.5)/n), theta = pi (1 + sqrt 5)(i + 0.5).
pub fn fibonacci_eye(i: usize) -> Vec3 {
    let n = FIBONACCI_VIEWS as f64;
    let k = i as f64 + 0.5;
    let phi = (1.0 - 2.0 * k / n).acos();
    let theta = std::f64::consts::PI * (1.0 + 5f64.sqrt()) * k;
    let r = CAMERA_RADIUS as f64;
    Vec3::new((r * theta.cos() * phi.sin()) as f32, (r * theta.sin() * phi.sin()) as f32, (r * phi.cos()) as f32)
}

/// Which of the 32 cameras a K-view render uses. K = 16 is the reference's subset; K = 4 and
/// 8 are farthest-point subsets of it (so 4 ⊂ 8 ⊂ 16 ⊂ 32, spread as far apart as possible).
pub fn view_subset(k: usize) -> Result<Vec<usize>, ViewsError> {
    match k {
        32 => Ok((0..FIBONACCI_VIEWS).collect()),
        16 => Ok(SRIF_SUBSET_16.to_vec()),
        4 | 8 => {
            let dirs: Vec<Vec3> = SRIF_SUBSET_16.iter().map(|&i| fibonacci_eye(i).normalize()).collect();
            let mut chosen = vec![0usize];
            let mut min_dist: Vec<f32> = dirs.iter().map(|d| d.distance(dirs[0])).collect();
            while chosen.len() < k {
                let (best, _) =
                    min_dist.iter().enumerate().fold((0, -1.0f32), |acc, (i, &d)| if d > acc.1 { (i, d) } else { acc });
                chosen.push(best);
                for (i, d) in dirs.iter().enumerate() {
                    min_dist[i] = min_dist[i].min(d.distance(dirs[best]));
                }
            }
            let mut out: Vec<usize> = chosen.into_iter().map(|j| SRIF_SUBSET_16[j]).collect();
            out.sort_unstable();
            Ok(out)
        }
        _ => Err(ViewsError::BadSettings(format!("{k} views: choose 4, 8, 16 or 32"))),
    }
}

/// A pinhole camera looking at the origin from `eye`, up (0, 1, 0).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ViewCamera {
    /// Index among the 32 Fibonacci cameras.
    pub index: usize,
    pub eye: Vec3,
    pub fov_y_deg: f32,
    pub width: u32,
    pub height: u32,
}

impl ViewCamera {
    pub fn fibonacci(index: usize, width: u32, height: u32) -> ViewCamera {
        ViewCamera { index, eye: fibonacci_eye(index), fov_y_deg: FOV_Y_DEG, width, height }
    }
    /// OpenGL convention: the camera looks down its -Z axis, +Y up.
    pub fn camera_from_world_gl(&self) -> Mat4 {
        view_from_world(self.eye, Vec3::ZERO, Vec3::Y)
    }
    pub fn world_from_camera_gl(&self) -> Mat4 {
        self.camera_from_world_gl().inverse()
    }
    /// OpenCV convention: +Z forward, +Y down, +X right.
    pub fn world_from_camera_cv(&self) -> Mat4 {
        self.world_from_camera_gl() * Mat4::from_diagonal(Vec4::new(1.0, -1.0, -1.0, 1.0))
    }
    /// Focal length in pixels (square pixels): (height / 2) / tan(fov / 2).
    pub fn focal_px(&self) -> f32 {
        0.5 * self.height as f32 / (0.5 * self.fov_y_deg.to_radians()).tan()
    }
    /// OpenCV intrinsics, principal point at the image centre (pixel centres at +0.5).
    pub fn intrinsics(&self) -> Mat3 {
        let f = self.focal_px();
        Mat3::from_cols(
            Vec3::new(f, 0.0, 0.0),
            Vec3::new(0.0, f, 0.0),
            Vec3::new(0.5 * self.width as f32, 0.5 * self.height as f32, 1.0),
        )
    }
    pub fn matrices(&self) -> CameraMatrices {
        let aspect = self.width as f32 / self.height as f32;
        CameraMatrices {
            clip_from_world: clip_from_view(self.fov_y_deg.to_radians(), aspect, 0.5, 20.0)
                * self.camera_from_world_gl(),
            eye: self.eye,
        }
    }
    /// The world point seen at pixel (column, row) — pixel centres at +0.5 — at viewing-axis
    /// distance `depth`.
    pub fn unproject(&self, column: f32, row: f32, depth: f32) -> Vec3 {
        let f = self.focal_px();
        let x = (column - 0.5 * self.width as f32) / f * depth;
        let y = (row - 0.5 * self.height as f32) / f * depth;
        self.world_from_camera_cv().transform_point3(Vec3::new(x, y, depth))
    }
    /// Pixel (column, row) and depth of a world point.
    pub fn project(&self, p: Vec3) -> (f32, f32, f32) {
        let c = self.world_from_camera_cv().inverse().transform_point3(p);
        let f = self.focal_px();
        (c.x / c.z * f + 0.5 * self.width as f32, c.y / c.z * f + 0.5 * self.height as f32, c.z)
    }
}

/// SRIF's colour code for height.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum HeightCode {
    /// The paper's: d = floor(t * 65535), R = G = floor(d / 256), B = d mod 256. Exactly
    /// decodable: d = 256 R + B.
    #[default]
    Paper,
    /// The reference code's: divisor 255, so B = d mod 255 and R = floor(d / 255), which
    /// reaches 257 at the top; 8-bit channels clamp R to 255 (as Open3D's float colours do),
    /// so the top 0.4 % of heights all read R = 255.
    Reference,
}

impl HeightCode {
    fn divisor(self) -> u32 {
        match self {
            HeightCode::Paper => 256,
            HeightCode::Reference => 255,
        }
    }
    /// RGB bytes for height z in [zmin, zmax] (clamped outside).
    pub fn encode(self, z: f32, zmin: f32, zmax: f32) -> [u8; 3] {
        let range = zmax - zmin;
        let t = if range > 0.0 { ((z - zmin) / range).clamp(0.0, 1.0) } else { 0.0 };
        // f64: t * 65535 must floor exactly at the top (t = 1 gives 65535).
        let d = (t as f64 * 65535.0).floor() as u32;
        let q = self.divisor();
        let hi = (d / q).min(255) as u8;
        let lo = (d - q * (d / q)) as u8;
        [hi, hi, lo]
    }
    /// Height from RGB bytes (R and G are the same coarse channel; their mean is used, which
    /// halves rounding noise after interpolation).
    pub fn decode(self, rgb: [u8; 3], zmin: f32, zmax: f32) -> f32 {
        let hi = (rgb[0] as f32 + rgb[1] as f32) * 0.5;
        let d = hi * self.divisor() as f32 + rgb[2] as f32;
        zmin + d / 65535.0 * (zmax - zmin)
    }
}

/// Colour-coded views as the image model sees them, or as exact codes.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum ViewShading {
    /// Code colours times a plain diffuse head light: closer to the reference's lit renders.
    #[default]
    Lit,
    /// Pure code colours, decodable back to z.
    Unlit,
}

/// Settings of the views stage.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct ViewsSettings {
    pub views: usize,
    pub size: u32,
    pub shading: ViewShading,
    pub code: HeightCode,
    /// 4x MSAA on the colour images (depth maps are never antialiased).
    pub antialias: bool,
}

impl Default for ViewsSettings {
    fn default() -> Self {
        ViewsSettings { views: 16, size: 512, shading: ViewShading::Lit, code: HeightCode::Paper, antialias: true }
    }
}

/// Why the views stage stopped.
#[derive(Debug, thiserror::Error)]
pub enum ViewsError {
    #[error("{0}")]
    BadSettings(String),
    #[error("rendering failed: {0}")]
    Render(#[from] RenderError),
    #[error("{}: {source}", path.display())]
    Io { path: PathBuf, source: std::io::Error },
    #[error("cancelled")]
    Cancelled,
    #[error("the {0} shape has no vertices")]
    EmptyShape(&'static str),
}

/// One shape's renders.
#[derive(Clone, Debug)]
pub struct ShapeViews {
    pub color: Vec<image::RgbaImage>,
    /// Per view, row-major viewing-axis depth; 0 where no surface.
    pub depth: Vec<Vec<f32>>,
    /// The z range the colour code spans (the shape's own, as rendered).
    pub z_range: (f32, f32),
}

impl ShapeViews {
    pub fn mask(&self, view: usize, width: u32, height: u32) -> image::GrayImage {
        let d = &self.depth[view];
        image::GrayImage::from_fn(width, height, |x, y| {
            image::Luma([if d[(y * width + x) as usize] > 0.0 { 255 } else { 0 }])
        })
    }
}

/// The result of the views stage.
#[derive(Clone, Debug)]
pub struct ViewsResult {
    pub settings: ViewsSettings,
    pub cameras: Vec<ViewCamera>,
    pub source: ShapeViews,
    pub target: ShapeViews,
}

/// A copy of `mesh` whose vertex colours are the height code of its own z range.
fn height_coded(mesh: &Mesh, code: HeightCode) -> (Mesh, (f32, f32)) {
    let (zmin, zmax) =
        mesh.positions.iter().fold((f32::INFINITY, f32::NEG_INFINITY), |(lo, hi), p| (lo.min(p.z), hi.max(p.z)));
    let mut out = mesh.clone();
    out.colors = Some(
        mesh.positions
            .iter()
            .map(|p| {
                let c = code.encode(p.z, zmin, zmax);
                [c[0] as f32 / 255.0, c[1] as f32 / 255.0, c[2] as f32 / 255.0]
            })
            .collect(),
    );
    (out, (zmin, zmax))
}

/// Render K views of both shapes. `source` and `target` are in the space the cameras look
/// at: normalised, the target already aligned. `progress(done, total)` is called after each
/// image; `cancel` is checked between images.
pub fn render_views(
    ctx: &GpuContext,
    source: &Mesh,
    target: &Mesh,
    settings: &ViewsSettings,
    progress: &mut dyn FnMut(usize, usize),
    cancel: &AtomicBool,
) -> Result<ViewsResult, ViewsError> {
    let cameras = cameras_for(settings)?;
    // A wgpu error anywhere in the stage (validation, out of memory) is the stage's error.
    crate::render::gpu_scope(ctx, || {
        let renderers = ViewRenderers::new(ctx, settings)?;
        let total = cameras.len() * 2;
        let mut done = 0;
        let source_views =
            renderers.shape_views(ctx, source, "source", settings, &cameras, &mut done, total, progress, cancel)?;
        let target_views =
            renderers.shape_views(ctx, target, "target", settings, &cameras, &mut done, total, progress, cancel)?;
        Ok(ViewsResult { settings: *settings, cameras, source: source_views, target: target_views })
    })
}

/// Render K views of one shape, as [`render_views`] renders each of its two (for shapes that
/// are not a pair: the known in-betweens of the fidelity harness).
pub(crate) fn render_shape_views(
    ctx: &GpuContext,
    mesh: &Mesh,
    settings: &ViewsSettings,
    cancel: &AtomicBool,
) -> Result<ShapeViews, ViewsError> {
    let cameras = cameras_for(settings)?;
    crate::render::gpu_scope(ctx, || {
        let renderers = ViewRenderers::new(ctx, settings)?;
        let mut done = 0;
        renderers.shape_views(ctx, mesh, "source", settings, &cameras, &mut done, cameras.len(), &mut |_, _| {}, cancel)
    })
}

fn cameras_for(settings: &ViewsSettings) -> Result<Vec<ViewCamera>, ViewsError> {
    if settings.size == 0 || settings.size > MAX_SIZE {
        return Err(ViewsError::BadSettings(format!("image size {}: choose 1..={MAX_SIZE}", settings.size)));
    }
    let indices = view_subset(settings.views)?;
    Ok(indices.iter().map(|&i| ViewCamera::fibonacci(i, settings.size, settings.size)).collect())
}

/// The colour and depth renderers of the views stage and their shared colour target.
struct ViewRenderers {
    color: MeshRenderer,
    depth: DepthRenderer,
    target_px: crate::render::OffscreenTarget,
}

impl ViewRenderers {
    fn new(ctx: &GpuContext, settings: &ViewsSettings) -> Result<ViewRenderers, ViewsError> {
        let color = MeshRenderer::new(ctx, wgpu::TextureFormat::Rgba8Unorm, if settings.antialias { 4 } else { 1 });
        let target_px = color.create_target(ctx, settings.size, settings.size)?;
        Ok(ViewRenderers { color, depth: DepthRenderer::new(ctx), target_px })
    }

    #[allow(clippy::too_many_arguments)]
    fn shape_views(
        &self,
        ctx: &GpuContext,
        mesh: &Mesh,
        which: &'static str,
        settings: &ViewsSettings,
        cameras: &[ViewCamera],
        done: &mut usize,
        total: usize,
        progress: &mut dyn FnMut(usize, usize),
        cancel: &AtomicBool,
    ) -> Result<ShapeViews, ViewsError> {
        if mesh.positions.is_empty() {
            return Err(ViewsError::EmptyShape(which));
        }
        let (coded, z_range) = height_coded(mesh, settings.code);
        let gpu_mesh = GpuMesh::new(ctx, &coded)?;
        let style = DrawStyle {
            shading: match settings.shading {
                ViewShading::Lit => Shading::Diffuse,
                ViewShading::Unlit => Shading::Unlit,
            },
            as_points: mesh.faces.is_empty(),
            point_radius_px: 1.5,
            ..Default::default()
        };
        let mut out = ShapeViews { color: Vec::new(), depth: Vec::new(), z_range };
        for cam in cameras {
            if cancel.load(Ordering::Relaxed) {
                return Err(ViewsError::Cancelled);
            }
            let items = [DrawItem { mesh: &gpu_mesh, world_from_model: Mat4::IDENTITY, style, texture: None }];
            let m = cam.matrices();
            self.color.render(ctx, &self.target_px, &m, &items, [0.0, 0.0, 0.0, 1.0]);
            out.color.push(self.color.read_rgba(ctx, &self.target_px)?);
            out.depth.push(self.depth.render(ctx, cam.width, cam.height, &m, &items)?);
            *done += 1;
            progress(*done, total);
        }
        Ok(out)
    }
}

/// What `write_views` records about each input, so results map back to the original frames.
#[derive(Clone, Debug, Serialize)]
pub struct ShapeFrame {
    pub path: Option<PathBuf>,
    /// normalised_from_original.
    pub normalization: Similarity,
    /// For the target: the alignment applied after normalisation.
    pub alignment: Option<Alignment>,
}

impl ShapeFrame {
    /// The frame of a loaded shape: its file, its normalisation, and for the target the
    /// alignment it was rendered with.
    pub fn of(shape: &crate::pipeline::inputs::Shape, alignment: Option<Alignment>) -> ShapeFrame {
        ShapeFrame { path: Some(shape.loaded.path.clone()), normalization: shape.normalized.normalization, alignment }
    }
}

fn rows(m: Mat4) -> [[f32; 4]; 4] {
    m.transpose().to_cols_array_2d()
}

/// Write a stage directory: `src_view{ii}.png`, `tgt_view{ii}.png`, `*_depth{ii}.png` (16-bit,
/// depth × DEPTH_SCALE), `*_mask{ii}.png` and `cameras.json` (ii = camera index of 32).
pub fn write_views(
    result: &ViewsResult,
    dir: &Path,
    source: &ShapeFrame,
    target: &ShapeFrame,
) -> Result<(), ViewsError> {
    std::fs::create_dir_all(dir).map_err(|e| ViewsError::Io { path: dir.to_path_buf(), source: e })?;
    let io = |path: &Path| {
        let path = path.to_path_buf();
        move |e: std::io::Error| ViewsError::Io { path, source: e }
    };
    let png = |path: &Path, img: &dyn Fn(&mut std::io::BufWriter<std::fs::File>) -> image::ImageResult<()>| {
        atomic_write(path, |w| img(w).map_err(|e| std::io::Error::other(e.to_string()))).map_err(io(path))
    };
    for (v, cam) in result.cameras.iter().enumerate() {
        let (w, h) = (cam.width, cam.height);
        for (prefix, shape) in [("src", &result.source), ("tgt", &result.target)] {
            let color = dir.join(view_file_name(prefix, "view", cam.index));
            png(&color, &|wr| shape.color[v].write_to(wr, image::ImageFormat::Png))?;
            let depth16 = image::ImageBuffer::<image::Luma<u16>, Vec<u16>>::from_fn(w, h, |x, y| {
                let d = shape.depth[v][(y * w + x) as usize];
                image::Luma([(d * DEPTH_SCALE).round().clamp(0.0, 65535.0) as u16])
            });
            let depth = dir.join(view_file_name(prefix, "depth", cam.index));
            png(&depth, &|wr| depth16.write_to(wr, image::ImageFormat::Png))?;
            let mask = dir.join(view_file_name(prefix, "mask", cam.index));
            let m = shape.mask(v, w, h);
            png(&mask, &|wr| m.write_to(wr, image::ImageFormat::Png))?;
        }
    }
    write_cameras_json(result, dir, source, target)
}

/// `src_view07.png`, `tgt_depth07.png`, ...: the stage directory's file names.
fn view_file_name(prefix: &str, kind: &str, index: usize) -> String {
    format!("{prefix}_{kind}{index:02}.png")
}

/// Write only the stage directory's `cameras.json` (e.g. into a morph folder, which carries
/// stage 1's cameras unchanged).
pub(crate) fn write_cameras_json(
    result: &ViewsResult,
    dir: &Path,
    source: &ShapeFrame,
    target: &ShapeFrame,
) -> Result<(), ViewsError> {
    let io = |path: &Path| {
        let path = path.to_path_buf();
        move |e: std::io::Error| ViewsError::Io { path, source: e }
    };
    let mut views_json = Vec::new();
    for cam in &result.cameras {
        let mut files = serde_json::Map::new();
        for prefix in ["src", "tgt"] {
            for (kind, stem) in [("color", "view"), ("depth", "depth"), ("mask", "mask")] {
                files.insert(format!("{prefix}_{kind}"), view_file_name(prefix, stem, cam.index).into());
            }
        }
        let k = cam.intrinsics();
        views_json.push(serde_json::json!({
            "index": cam.index,
            "eye": cam.eye.to_array(),
            "intrinsics": [k.row(0).to_array(), k.row(1).to_array(), k.row(2).to_array()],
            "world_from_camera_opencv": rows(cam.world_from_camera_cv()),
            "world_from_camera_opengl": rows(cam.world_from_camera_gl()),
            "files": files,
        }));
    }
    let shape_json = |f: &ShapeFrame, views: &ShapeViews| {
        serde_json::json!({
            "path": f.path,
            "normalized_from_original": f.normalization,
            "alignment": f.alignment,
            "z_range": [views.z_range.0, views.z_range.1],
        })
    };
    let doc = serde_json::json!({
        "format": "srif-views/1",
        "image_size": [result.settings.size, result.settings.size],
        "fov_y_deg": FOV_Y_DEG,
        "camera_radius": CAMERA_RADIUS,
        "look_at": [0.0, 0.0, 0.0],
        "up": [0.0, 1.0, 0.0],
        "settings": result.settings,
        "matrices": "row-major 4x4; pixel centres at +0.5; OpenCV camera: +x right, +y down, +z forward; OpenGL camera: +y up, -z forward",
        "depth": { "encoding": "16-bit PNG", "scale": DEPTH_SCALE, "meaning": "distance along the viewing axis in normalised units = value / scale; 0 = no surface" },
        "source": shape_json(source, &result.source),
        "target": shape_json(target, &result.target),
        "views": views_json,
    });
    let path = dir.join("cameras.json");
    let text = serde_json::to_string_pretty(&doc).map_err(|e| ViewsError::BadSettings(e.to_string()))?;
    atomic_write(&path, |w| std::io::Write::write_all(w, text.as_bytes())).map_err(io(&path))?;
    Ok(())
}

/// Read a depth PNG written by [`write_views`] back to viewing-axis depths.
pub fn read_depth_png(path: &Path) -> Result<(u32, u32, Vec<f32>), ViewsError> {
    let img = image::open(path)
        .map_err(|e| ViewsError::Io { path: path.to_path_buf(), source: std::io::Error::other(e.to_string()) })?;
    let img = img.to_luma16();
    let (w, h) = img.dimensions();
    Ok((w, h, img.pixels().map(|p| p.0[0] as f32 / DEPTH_SCALE).collect()))
}

/// Read a stage directory written by [`write_views`] back (depths come back quantised to
/// 1 / DEPTH_SCALE). Returns the result and the target's alignment recorded with it.
pub fn read_views(dir: &Path) -> Result<(ViewsResult, Option<crate::geometry::transform::Alignment>), ViewsError> {
    let path = dir.join("cameras.json");
    let bad = |msg: String| ViewsError::BadSettings(format!("{}: {msg}", path.display()));
    let text = std::fs::read_to_string(&path).map_err(|e| ViewsError::Io { path: path.clone(), source: e })?;
    let doc: serde_json::Value = serde_json::from_str(&text).map_err(|e| bad(e.to_string()))?;
    let settings: ViewsSettings =
        serde_json::from_value(doc["settings"].clone()).map_err(|e| bad(format!("settings: {e}")))?;
    let alignment = serde_json::from_value(doc["target"]["alignment"].clone()).ok();
    let z_range = |shape: &str| -> Result<(f32, f32), ViewsError> {
        let z = doc[shape]["z_range"].as_array().ok_or_else(|| bad(format!("{shape}.z_range missing")))?;
        match (z.first().and_then(|v| v.as_f64()), z.get(1).and_then(|v| v.as_f64())) {
            (Some(a), Some(b)) => Ok((a as f32, b as f32)),
            _ => Err(bad(format!("{shape}.z_range is not two numbers"))),
        }
    };
    let views = doc["views"].as_array().ok_or_else(|| bad("views missing".into()))?;
    let mut result = ViewsResult {
        settings,
        cameras: Vec::new(),
        source: ShapeViews { color: Vec::new(), depth: Vec::new(), z_range: z_range("source")? },
        target: ShapeViews { color: Vec::new(), depth: Vec::new(), z_range: z_range("target")? },
    };
    for v in views {
        let index =
            v["index"].as_u64().filter(|&i| i < 32).ok_or_else(|| bad("a view without a valid index".into()))? as usize;
        let cam = ViewCamera::fibonacci(index, settings.size, settings.size);
        for (prefix, shape) in [("src", &mut result.source), ("tgt", &mut result.target)] {
            let color_path = dir.join(format!("{prefix}_view{index:02}.png"));
            let color = image::open(&color_path)
                .map_err(|e| ViewsError::Io { path: color_path.clone(), source: std::io::Error::other(e.to_string()) })?
                .to_rgba8();
            let (w, h, depth) = read_depth_png(&dir.join(format!("{prefix}_depth{index:02}.png")))?;
            if color.dimensions() != (cam.width, cam.height) || (w, h) != (cam.width, cam.height) {
                return Err(bad(format!("view {index}: images are not {}x{}", cam.width, cam.height)));
            }
            shape.color.push(color);
            shape.depth.push(depth);
        }
        result.cameras.push(cam);
    }
    Ok((result, alignment))
}

/// Stage 1 from files: load both meshes (welded or not), render the target in `alignment`, and
/// write the views folder `out` (its cameras.json records both shapes' frames).
#[allow(clippy::too_many_arguments)]
pub fn render_and_write_views(
    ctx: &GpuContext,
    source: &Path,
    target: &Path,
    out: &Path,
    settings: &ViewsSettings,
    alignment: crate::geometry::transform::Alignment,
    weld: bool,
    progress: &mut dyn FnMut(usize, usize),
    cancel: &AtomicBool,
) -> Result<ViewsResult, ViewsError> {
    let load = |p: &Path| crate::pipeline::inputs::load_shape(p, weld).map_err(ViewsError::BadSettings);
    let (src, tgt) = (load(source)?, load(target)?);
    let result = render_views(ctx, &src.normalized.mesh, &tgt.aligned(&alignment), settings, progress, cancel)?;
    write_views(&result, out, &ShapeFrame::of(&src, None), &ShapeFrame::of(&tgt, Some(alignment)))?;
    Ok(result)
}

//! Taking results away: the morph at any t from a registration run directory, as meshes, as one
//! glTF with morph targets and an animation, and as a t-sweep of images and an animated GIF.

use super::flow::weights::FlowWeights;
use super::inputs::{Shape, load_shape};
use crate::geometry::Mesh;
use crate::geometry::io::{GlbBuilder, LoadOptions, atomic_write, gltf_primitive, load_mesh};
use crate::render::camera::OrbitCamera;
use crate::render::{DrawItem, DrawStyle, GpuContext, GpuMesh, MeshRenderer, Shading};
use glam::{Affine3A, Mat4, Vec3};
use std::path::{Path, PathBuf};

#[derive(Debug, thiserror::Error)]
pub enum ExportError {
    #[error("{}: {message}", path.display())]
    File { path: PathBuf, message: String },
    #[error("{0}")]
    Bad(String),
}

fn file_err(path: &Path, e: impl std::fmt::Display) -> ExportError {
    ExportError::File { path: path.to_path_buf(), message: e.to_string() }
}

/// A finished `srif register` directory, ready to evaluate at any t.
pub struct RunDir {
    pub dir: PathBuf,
    pub source: Shape,
    pub weights: FlowWeights,
    /// Target's original frame from the normalised, aligned frame the flow works in.
    pub original_from_aligned: Affine3A,
    /// What the refinement added at t = 1 (original frame), blended in linearly over t so the
    /// morph ends exactly on the registered mesh.
    pub refinement_offset: Option<Vec<Vec3>>,
    pub steps_per_unit: usize,
}

impl RunDir {
    pub fn open(dir: &Path) -> Result<RunDir, ExportError> {
        let report_path = dir.join("report.json");
        if !report_path.is_file() {
            return Err(file_err(&report_path, "not a registration run directory (no report.json)"));
        }
        let report = crate::pipeline::register::RegisterReport::read(&report_path)
            .map_err(|e| ExportError::Bad(e.to_string()))?;
        let source_path = report.source.as_path();
        let source = load_shape(source_path, report.source_welded).map_err(ExportError::Bad)?;
        if report.source_vertices != source.normalized.mesh.vertex_count() {
            return Err(file_err(
                source_path,
                format!(
                    "has {} vertices now, the run had {}",
                    source.normalized.mesh.vertex_count(),
                    report.source_vertices
                ),
            ));
        }
        let original_from_aligned = report.original_from_aligned();
        let weights = FlowWeights::load(&dir.join("flow.safetensors")).map_err(|e| ExportError::Bad(e.to_string()))?;
        let mut run = RunDir {
            dir: dir.to_path_buf(),
            source,
            weights,
            original_from_aligned,
            refinement_offset: None,
            steps_per_unit: 16,
        };
        let (registered, flow_only) = (dir.join("registered.ply"), dir.join("flow_result.ply"));
        if registered.is_file() && flow_only.is_file() {
            let welded = |p: Vec<Vec3>| match &run.source.loaded.file_order {
                // Written in the file's vertex order (runs of before it: in the welded order).
                Some(order) if p.len() == order.file_vertices() => order.to_welded(&p),
                _ => p,
            };
            let a = welded(
                load_mesh(&registered, &LoadOptions::default())
                    .map_err(|e| ExportError::Bad(e.to_string()))?
                    .mesh
                    .positions,
            );
            let b = welded(
                load_mesh(&flow_only, &LoadOptions::default())
                    .map_err(|e| ExportError::Bad(e.to_string()))?
                    .mesh
                    .positions,
            );
            if a.len() == b.len() && a.len() == run.source.normalized.mesh.vertex_count() {
                run.refinement_offset = Some(a.iter().zip(&b).map(|(p, q)| *p - *q).collect());
            }
        }
        Ok(run)
    }

    /// Positions at morph time t (0 = source, 1 = registered), in the target's original frame.
    fn positions_at(&self, t: f32) -> Vec<Vec3> {
        self.sweep(&[t]).pop().unwrap_or_default()
    }

    /// Positions at each of `times` (any order).
    pub fn sweep(&self, times: &[f32]) -> Vec<Vec<Vec3>> {
        let mut order: Vec<usize> = (0..times.len()).collect();
        order.sort_by(|&a, &b| times[a].total_cmp(&times[b]));
        let sorted: Vec<f32> = order.iter().map(|&i| times[i].clamp(0.0, 1.0)).collect();
        let traj = self.weights.trajectory(&self.source.normalized.mesh.positions, &sorted, self.steps_per_unit);
        let mut out = vec![Vec::new(); times.len()];
        for ((&i, &t), pts) in order.iter().zip(&sorted).zip(traj) {
            let mut p: Vec<Vec3> = pts.iter().map(|&q| self.original_from_aligned.transform_point3(q)).collect();
            if let Some(off) = &self.refinement_offset {
                for (a, d) in p.iter_mut().zip(off) {
                    *a += t * *d;
                }
            }
            out[i] = p;
        }
        out
    }

    /// The source's mesh (faces, UVs, texture) with positions at t, in the source file's own
    /// vertex order.
    pub fn mesh_at(&self, t: f32) -> Mesh {
        let loaded = &self.source.loaded;
        loaded
            .with_positions(&format!("{}_t{:03}", loaded.mesh.name, (t * 100.0).round() as i32), &self.positions_at(t))
    }
}

/// One glTF binary holding the morph: the source at t = 0 as the base mesh, `frames - 1` morph
/// targets (the shape at t = k/(frames-1) minus the base), and an animation of `seconds` that
/// steps through them with linear interpolation, so Blender or a web viewer plays it.
pub fn write_morph_glb(run: &RunDir, path: &Path, frames: usize, seconds: f32) -> Result<(), ExportError> {
    let frames = frames.max(2);
    let times: Vec<f32> = (0..frames).map(|k| k as f32 / (frames - 1) as f32).collect();
    let mut shapes = run.sweep(&times);
    // In the source file's vertex order, as every per-vertex file this writes.
    let mut base = match &run.source.loaded.file_order {
        Some(order) => {
            let base = order.file_mesh(&run.source.loaded.mesh.name, &shapes[0]);
            shapes = shapes.iter().map(|s| order.to_file(s)).collect();
            base
        }
        None => run.source.loaded.mesh.clone(),
    };
    base.positions = shapes[0].clone();
    base.normals = None;
    base.colors = None;
    let mut b = GlbBuilder::new();
    let mut prim = gltf_primitive(&base, &mut b);
    let mut targets = Vec::new();
    for shape in &shapes[1..] {
        let delta: Vec<f32> = shape.iter().zip(&shapes[0]).flat_map(|(p, q)| (*p - *q).to_array()).collect();
        targets.push(serde_json::json!({ "POSITION": b.add_f32(&delta, 3, true) }));
    }
    prim["targets"] = serde_json::Value::Array(targets);
    let n_targets = frames - 1;
    // Keyframe k shows target k fully (k = 0: none), one-hot weights in between.
    let key_times: Vec<f32> = times.iter().map(|t| t * seconds).collect();
    let mut weights = Vec::with_capacity(frames * n_targets);
    for k in 0..frames {
        for j in 0..n_targets {
            weights.push(if k > 0 && j == k - 1 { 1.0f32 } else { 0.0 });
        }
    }
    // Keyframes live in views without a target (not ARRAY_BUFFER): the validator's
    // BUFFER_VIEW_TARGET_OVERRIDE otherwise.
    let input = b.add_f32_untargeted(&key_times, 1, true);
    let output = b.add_f32_untargeted(&weights, 1, false);
    let doc = serde_json::json!({
        "asset": { "version": "2.0", "generator": "SRIF Studio" },
        "scene": 0,
        "scenes": [{ "nodes": [0] }],
        "nodes": [{ "mesh": 0, "name": "morph" }],
        "meshes": [{ "name": "morph", "primitives": [prim], "weights": vec![0.0f32; n_targets] }],
        "animations": [{
            "name": "morph over t",
            "samplers": [{ "input": input, "output": output, "interpolation": "LINEAR" }],
            "channels": [{ "sampler": 0, "target": { "node": 0, "path": "weights" } }],
        }],
    });
    let bytes = b.finish(doc);
    atomic_write(path, |w| std::io::Write::write_all(w, &bytes)).map_err(|e| file_err(path, e))
}

/// Render the morph at `frames` times from one fixed camera framing every frame.
pub fn render_sweep(
    run: &RunDir,
    frames: usize,
    width: u32,
    height: u32,
) -> Result<Vec<image::RgbaImage>, ExportError> {
    let frames = frames.max(1);
    let times: Vec<f32> = (0..frames).map(|k| if frames == 1 { 1.0 } else { k as f32 / (frames - 1) as f32 }).collect();
    let shapes = run.sweep(&times);
    let all: Vec<Vec3> = shapes.iter().flatten().copied().collect();
    let bb = crate::geometry::Aabb::from_points(&all).ok_or_else(|| ExportError::Bad("empty mesh".into()))?;
    let radius = all.iter().map(|p| p.distance(bb.center())).fold(0.0f32, f32::max);
    let ctx = GpuContext::headless().map_err(|e| ExportError::Bad(e.to_string()))?;
    let renderer = MeshRenderer::new(&ctx, wgpu::TextureFormat::Rgba8UnormSrgb, 4);
    let target = renderer.create_target(&ctx, width, height).map_err(|e| ExportError::Bad(e.to_string()))?;
    let mut camera = OrbitCamera::default();
    camera.fit(bb.center(), radius);
    let matrices = camera.matrices(width as f32 / height as f32);
    let faces = run.source.normalized.mesh.faces.clone();
    let mut out = Vec::with_capacity(frames);
    let mut gpu_mesh: Option<GpuMesh> = None;
    for pts in &shapes {
        let m = Mesh { positions: pts.clone(), faces: faces.clone(), ..Default::default() };
        let normals = m.compute_vertex_normals();
        match gpu_mesh.as_mut() {
            Some(g) => g.update_positions(&ctx, pts, &normals),
            None => gpu_mesh = Some(GpuMesh::new(&ctx, &m).map_err(|e| ExportError::Bad(e.to_string()))?),
        }
        let Some(g) = gpu_mesh.as_ref() else { continue };
        let style = DrawStyle { shading: Shading::Lit, tint: [0.96, 0.74, 0.42, 1.0], ..Default::default() };
        renderer.render(
            &ctx,
            &target,
            &matrices,
            &[DrawItem { mesh: g, world_from_model: Mat4::IDENTITY, style, texture: None }],
            [0.055, 0.06, 0.075, 1.0],
        );
        out.push(renderer.read_rgba(&ctx, &target).map_err(|e| ExportError::Bad(e.to_string()))?);
    }
    Ok(out)
}

/// An animated GIF, looping, `delay_ms` per frame.
pub fn write_gif(frames: &[image::RgbaImage], path: &Path, delay_ms: u32) -> Result<(), ExportError> {
    atomic_write(path, |w| {
        let mut enc = image::codecs::gif::GifEncoder::new_with_speed(w, 10);
        enc.set_repeat(image::codecs::gif::Repeat::Infinite).map_err(|e| std::io::Error::other(e.to_string()))?;
        for f in frames {
            let frame = image::Frame::from_parts(f.clone(), 0, 0, image::Delay::from_numer_denom_ms(delay_ms, 1));
            enc.encode_frame(frame).map_err(|e| std::io::Error::other(e.to_string()))?;
        }
        Ok(())
    })
    .map_err(|e| file_err(path, e))
}

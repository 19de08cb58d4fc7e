//! Stage 3: a dynamic 3-D Gaussian splatting scene fitted to the morph frames of every view
//! (SC-GS style: Gaussians at the source's vertices, carried over time by sparse control
//! nodes), then a clean surface cloud per frame for the flow.
//!
//! The splat folder (this stage's output): `splats/frame{jj}.ply` (3DGS layout, one per morph
//! frame), `model.safetensors` (evaluate any t), `clouds/frame{jj}.ply` (every frame's surface
//! cloud), `guidance/frame{jj}.ply` (the interior frames only, which is what `srif register
//! --guidance` spreads over 0 < s < 1), `report.json` (settings, losses, PSNR per view and frame,
//! point counts, timings; written last, so a folder with a report is complete).

mod error;
pub mod extract;
pub mod gpu;
mod gpu_bin;
pub mod grow;
pub mod io;
pub mod loss;
pub mod model;
pub(crate) mod polish;
pub mod raster;
#[cfg(test)]
mod tests;
pub mod train;

use crate::geometry::Mesh;
use crate::geometry::io::{PlyEncoding, atomic_write, save_ply};
use crate::pipeline::morph::MorphResult;
use extract::{ExtractCounts, ExtractSettings, extract_cloud};
use glam::Vec3;
use io::{GaussianCloud, save_model, write_gaussian_ply};
use model::SplatModel;
use serde::{Deserialize, Serialize};
use std::path::Path;
use std::sync::atomic::AtomicBool;
use std::time::Instant;
use train::{FitTargets, SplatProgress, SplatSettings, init_model};

pub use error::SplatError;

pub(crate) const SPLATS_FORMAT: &str = "srif-splats/1";

/// Everything stage 3 produced.
pub struct SplatsResult {
    pub model: SplatModel,
    /// One surface cloud per morph frame (normalised space, as the views).
    pub clouds: Vec<Vec<Vec3>>,
    pub counts: Vec<ExtractCounts>,
    pub times: Vec<f32>,
    pub psnr: Vec<Vec<f32>>,
    /// The fit's cameras (at its size) and their indices among the 32.
    pub cameras: Vec<raster::RasterCamera>,
    pub view_indices: Vec<usize>,
    /// The source's vertices carried through every frame by the model's node warp (empty when
    /// read from a folder written before tracks existed), and the source's faces.
    pub tracks: Tracks,
    pub report: SplatReport,
}

/// What a fit cost, in seconds.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct SplatSeconds {
    pub fit: f32,
    pub per_iteration: f32,
    pub extract: f32,
    pub total: f32,
}

/// A splat folder's `report.json` (`srif-splats/1`): what the fit ran with and what it scored.
/// Tables are [view][frame]; the figures a folder written before one existed lacks read as empty.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SplatReport {
    pub format: String,
    pub settings: SplatSettings,
    #[serde(default)]
    pub extract: ExtractSettings,
    /// Camera indices (0..31) of the views, in the morph's order.
    pub views: Vec<usize>,
    /// Morph time of each frame.
    pub times: Vec<f32>,
    #[serde(default)]
    pub gaussians_initial: usize,
    #[serde(default)]
    pub gaussians_final: usize,
    #[serde(default)]
    pub pruned: usize,
    #[serde(default)]
    pub cloned: usize,
    #[serde(default)]
    pub split: usize,
    /// Gaussians grown for the last frame's uncovered parts (`SplatSettings::grow_rounds`).
    #[serde(default, skip_serializing_if = "is_zero")]
    pub grown: usize,
    /// When some were grown: the last frame's worst-view mask IoU of the source's own
    /// Gaussians alone, what the warp carried there (the warp's map is gated on it).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub source_last_frame_iou: Option<f32>,
    #[serde(default)]
    pub nodes: usize,
    #[serde(default)]
    pub network_parameters: usize,
    #[serde(default)]
    pub psnr_mean: f32,
    #[serde(default)]
    pub psnr: Vec<Vec<f32>>,
    #[serde(default)]
    pub mask_iou: Vec<Vec<f32>>,
    /// Per frame, the worst view's mask IoU: a part lost in some frames shows here as a number.
    #[serde(default)]
    pub mask_iou_min_per_frame: Vec<f32>,
    /// What any one solid could reach on each frame's masks (see `morph::consistency`): the
    /// fit's mask IoU read against it tells a lost part apart from views no shape explains.
    #[serde(default)]
    pub morph_consistency: Vec<Vec<f32>>,
    #[serde(default)]
    pub morph_consistency_min_per_frame: Vec<f32>,
    #[serde(default)]
    pub psnr_mean_per_frame: Vec<f32>,
    #[serde(default)]
    pub history: Vec<train::SplatLogEntry>,
    #[serde(default)]
    pub cloud_counts: Vec<ExtractCounts>,
    #[serde(default)]
    pub seconds: SplatSeconds,
    #[serde(default)]
    pub space: String,
    /// Where the fit rasterised: "cpu" or the wgpu adapter (reports before this: the CPU).
    #[serde(default = "cpu_device")]
    pub device: String,
}

fn is_zero(n: &usize) -> bool {
    *n == 0
}

fn cpu_device() -> String {
    "cpu".into()
}

impl SplatReport {
    /// Read `dir/report.json`; unreadable, malformed or of another format: refused with the
    /// file's name.
    pub fn read(dir: &Path) -> Result<SplatReport, SplatError> {
        let path = dir.join("report.json");
        let text = std::fs::read_to_string(&path).map_err(|e| SplatError::file(&path, e.to_string()))?;
        let value: serde_json::Value =
            serde_json::from_str(&text).map_err(|e| SplatError::file(&path, format!("not JSON: {e}")))?;
        if value["format"].as_str() != Some(SPLATS_FORMAT) {
            return Err(SplatError::file(&path, "not a splat report"));
        }
        serde_json::from_value(value).map_err(|e| SplatError::file(&path, format!("not a splat report: {e}")))
    }
    /// The last frame's worst-view mask IoU of what the warp carried there (how well the
    /// source's Gaussians reproduce the target's renders; with grown Gaussians, theirs alone).
    pub fn last_frame_iou(&self) -> Option<f32> {
        self.source_last_frame_iou.or_else(|| self.mask_iou_min_per_frame.last().copied())
    }
}

/// Per frame, where the warp takes each source vertex: one track per vertex over the morph.
#[derive(Clone, Debug, Default)]
pub struct Tracks {
    pub frames: Vec<Vec<Vec3>>,
    pub faces: Vec<[u32; 3]>,
}

/// Fit, extract and (when `out` is given) write the splat folder, on the CPU rasteriser.
pub fn run_splats(
    morph: &MorphResult,
    source_normalized: &[Vec3],
    source_faces: &[[u32; 3]],
    settings: &SplatSettings,
    extract: &ExtractSettings,
    out: Option<&Path>,
    on_progress: &mut dyn FnMut(&SplatProgress, Option<&SplatModel>),
    cancel: &AtomicBool,
) -> Result<SplatsResult, SplatError> {
    let device = train::FitDevice::Cpu;
    run_splats_on(morph, source_normalized, source_faces, settings, extract, &device, out, on_progress, cancel)
}

/// [`run_splats`] with the fit rasterising on `device` (the clouds and the scores are taken with
/// the CPU rasteriser either way).
#[allow(clippy::too_many_arguments)]
pub(crate) fn run_splats_on(
    morph: &MorphResult,
    source_normalized: &[Vec3],
    source_faces: &[[u32; 3]],
    settings: &SplatSettings,
    extract: &ExtractSettings,
    device: &train::FitDevice,
    out: Option<&Path>,
    on_progress: &mut dyn FnMut(&SplatProgress, Option<&SplatModel>),
    cancel: &AtomicBool,
) -> Result<SplatsResult, SplatError> {
    settings.validate()?;
    let started = Instant::now();
    let targets = FitTargets::new(morph, settings.size);
    let start_points = train::initial_points(source_normalized, source_faces, settings.gaussians, settings.seed);
    let model = init_model(&start_points, &targets, settings)?;
    let initial_gaussians = model.len();
    let fitted = train::fit_on(model, &targets, settings, device, on_progress, cancel)?;
    let extract_started = Instant::now();
    let count = source_normalized.len();
    let mut clouds = Vec::new();
    let mut counts = Vec::new();
    // Frames in order, each polish starting where the one before left its Gaussians.
    let mut polish = None;
    for f in 0..targets.frames() {
        if cancel.load(std::sync::atomic::Ordering::Relaxed) {
            return Err(SplatError::Cancelled);
        }
        let c = extract_cloud(&fitted.model, &targets, f, count, extract, &mut polish);
        on_progress(
            &SplatProgress {
                phase: train::SplatPhase::Extract,
                iteration: f + 1,
                total: targets.frames(),
                loss: 0.0,
                psnr: 0.0,
                gaussians: fitted.model.len(),
                seconds: started.elapsed().as_secs_f32(),
            },
            None,
        );
        counts.push(c.counts);
        clouds.push(c.points);
    }
    let extract_seconds = extract_started.elapsed().as_secs_f32();
    // What any one solid could reach on each frame's masks (see morph::consistency): the fit's
    // mask IoU read against it tells a lost part apart from views no shape explains.
    let consistency =
        crate::pipeline::morph::consistency::morph_consistency(morph, settings.size, consistency_grid(settings.size));
    let mean_psnr = {
        let all: Vec<f32> = fitted.psnr.iter().flatten().copied().collect();
        all.iter().sum::<f32>() / all.len().max(1) as f32
    };
    let frames = targets.frames();
    let worst_iou =
        |f: usize| fitted.mask_iou.iter().map(|row| row.get(f).copied().unwrap_or(0.0)).fold(1.0f32, f32::min);
    let mean_psnr_at = |f: usize| {
        let col: Vec<f32> = fitted.psnr.iter().filter_map(|row| row.get(f).copied()).collect();
        col.iter().sum::<f32>() / col.len().max(1) as f32
    };
    let report = SplatReport {
        format: SPLATS_FORMAT.into(),
        settings: settings.clone(),
        extract: extract.clone(),
        views: morph.views.iter().map(|v| v.camera.index).collect(),
        times: targets.times.clone(),
        gaussians_initial: initial_gaussians,
        gaussians_final: fitted.model.len(),
        pruned: fitted.pruned,
        cloned: fitted.cloned,
        split: fitted.split,
        grown: fitted.grown,
        source_last_frame_iou: fitted.source_last_iou.iter().copied().reduce(f32::min),
        nodes: fitted.model.nodes.len(),
        network_parameters: fitted.model.net.parameter_count(),
        psnr_mean: mean_psnr,
        psnr: fitted.psnr.clone(),
        mask_iou: fitted.mask_iou.clone(),
        mask_iou_min_per_frame: (0..frames).map(worst_iou).collect(),
        morph_consistency: (0..morph.views.len())
            .map(|v| consistency.iter().map(|c| c.iou.get(v).copied().unwrap_or(0.0)).collect())
            .collect(),
        morph_consistency_min_per_frame: consistency.iter().map(|c| c.iou_min).collect(),
        psnr_mean_per_frame: (0..frames).map(mean_psnr_at).collect(),
        history: fitted.history.clone(),
        cloud_counts: counts.clone(),
        seconds: SplatSeconds {
            fit: fitted.seconds,
            per_iteration: fitted.seconds_per_iteration,
            extract: extract_seconds,
            total: started.elapsed().as_secs_f32(),
        },
        space: "normalised (the views' frame: source normalised, target normalised and aligned)".into(),
        device: fitted.device.clone(),
    };
    let binding = fitted.model.bind_points(source_normalized);
    let tracks = Tracks {
        frames: fitted.model.warp_points(source_normalized, &binding, &targets.times),
        faces: source_faces.to_vec(),
    };
    let result = SplatsResult {
        tracks,
        model: fitted.model,
        clouds,
        counts,
        times: targets.times.clone(),
        psnr: fitted.psnr,
        cameras: targets.cameras.clone(),
        view_indices: morph.views.iter().map(|v| v.camera.index).collect(),
        report,
    };
    if let Some(dir) = out {
        write_splats(&result, dir)?;
    }
    Ok(result)
}

/// The surface clouds of a fitted model extracted again with other settings, without a refit:
/// one per frame of `morph` (the morph it was fitted to, at the fit's `size`), each resampled to
/// `count` points.
pub fn extract_clouds(
    model: &SplatModel,
    morph: &MorphResult,
    size: u32,
    count: usize,
    extract: &ExtractSettings,
) -> Vec<extract::ExtractedCloud> {
    let targets = FitTargets::new(morph, size);
    let mut polish = None;
    (0..targets.frames()).map(|f| extract_cloud(model, &targets, f, count, extract, &mut polish)).collect()
}

/// The hull grid for the consistency figures at a fit of `size`²: a cell a little finer than a
/// pixel at the origin (the views' 30° field of view at radius 3.5), so the projected hull has
/// no holes and the end frames (renders of one shape) score about 0.99.
pub fn consistency_grid(size: u32) -> usize {
    (size as usize * 5 / 4).clamp(16, 512)
}

/// Write the splat folder; `report.json` last.
pub fn write_splats(result: &SplatsResult, dir: &Path) -> Result<(), SplatError> {
    let mkdir = |d: &Path| std::fs::create_dir_all(d).map_err(|e| SplatError::file(d, e.to_string()));
    for sub in ["splats", "clouds", "guidance", "tracks"] {
        mkdir(&dir.join(sub))?;
    }
    let frames = result.times.len();
    // Each frame's Gaussians once, for its PLY and its renders.
    let per_frame: Vec<Vec<raster::Splat>> = result.times.iter().map(|&t| result.model.splats(Some(t)).0).collect();
    for (f, splats) in per_frame.iter().enumerate() {
        write_gaussian_ply(
            &GaussianCloud::from_splats(&result.model, splats),
            &dir.join("splats").join(format!("frame{f:02}.ply")),
        )?;
        let mesh = Mesh { name: format!("frame{f:02}"), positions: result.clouds[f].clone(), ..Default::default() };
        let cloud_path = dir.join("clouds").join(format!("frame{f:02}.ply"));
        save_ply(&mesh, &cloud_path, PlyEncoding::BinaryLittleEndian)
            .map_err(|e| SplatError::file(&cloud_path, e.to_string()))?;
        if f > 0 && f + 1 < frames {
            let g = dir.join("guidance").join(format!("frame{f:02}.ply"));
            save_ply(&mesh, &g, PlyEncoding::BinaryLittleEndian).map_err(|e| SplatError::file(&g, e.to_string()))?;
        }
    }
    // The source mesh as the warp carries it through each frame (vertex i is source vertex i,
    // welded order, normalised space): the flow's pointwise guidance, and a mesh to look at.
    for (f, positions) in result.tracks.frames.iter().enumerate() {
        let mesh = Mesh {
            name: format!("track{f:02}"),
            positions: positions.clone(),
            faces: result.tracks.faces.clone(),
            ..Default::default()
        };
        let path = dir.join("tracks").join(format!("frame{f:02}.ply"));
        save_ply(&mesh, &path, PlyEncoding::BinaryLittleEndian).map_err(|e| SplatError::file(&path, e.to_string()))?;
    }
    save_model(&result.model, &dir.join("model.safetensors"))?;
    write_renders(result, &per_frame, dir)?;
    let path = dir.join("report.json");
    let text = serde_json::to_string_pretty(&result.report).map_err(|e| SplatError::Invalid(e.to_string()))?;
    atomic_write(&path, |w| std::io::Write::write_all(w, text.as_bytes()))
        .map_err(|e| SplatError::file(&path, e.to_string()))
}

/// `renders/view{ii}/frame{jj}.png`: the fitted model seen from every view at every frame, to
/// compare with the morph's own frames.
fn write_renders(result: &SplatsResult, per_frame: &[Vec<raster::Splat>], dir: &Path) -> Result<(), SplatError> {
    let raster = raster::RasterSettings::default();
    for (v, cam) in result.cameras.iter().enumerate() {
        let vdir = dir.join("renders").join(format!("view{:02}", result.view_indices[v]));
        std::fs::create_dir_all(&vdir).map_err(|e| SplatError::file(&vdir, e.to_string()))?;
        for (f, splats) in per_frame.iter().enumerate() {
            let img = render_image(cam, splats, &raster);
            let path = vdir.join(format!("frame{f:02}.png"));
            atomic_write(&path, |w| {
                img.write_to(w, image::ImageFormat::Png).map_err(|e| std::io::Error::other(e.to_string()))
            })
            .map_err(|e| SplatError::file(&path, e.to_string()))?;
        }
    }
    Ok(())
}

/// A render as an RGBA image (alpha = coverage).
pub(crate) fn render_image(
    cam: &raster::RasterCamera,
    splats: &[raster::Splat],
    settings: &raster::RasterSettings,
) -> image::RgbaImage {
    let out = raster::render(cam, splats, settings);
    let q = |v: f32| (v.clamp(0.0, 1.0) * 255.0).round() as u8;
    image::RgbaImage::from_fn(cam.width, cam.height, |x, y| {
        let i = (y * cam.width + x) as usize;
        let c = out.color[i];
        image::Rgba([q(c[0]), q(c[1]), q(c[2]), q(out.alpha[i])])
    })
}

/// The source's normalisation recorded in a morph or views folder's cameras.json, if any.
pub fn source_normalization(dir: &Path) -> Option<crate::geometry::transform::Similarity> {
    let text = std::fs::read_to_string(dir.join("cameras.json")).ok()?;
    let doc: serde_json::Value = serde_json::from_str(&text).ok()?;
    serde_json::from_value(doc["source"]["normalized_from_original"].clone()).ok()
}

/// The source mesh's vertices in the views' normalised frame (with the normalisation recorded
/// in `dir`/cameras.json when there is one, so they match the renders exactly) and its faces.
pub fn source_in_views_frame(
    source: &Path,
    dir: Option<&Path>,
    weld: bool,
) -> Result<(Vec<glam::Vec3>, Vec<[u32; 3]>), String> {
    let shape = crate::pipeline::inputs::load_shape(source, weld)?;
    let positions = match dir.and_then(source_normalization) {
        Some(sim) => shape.loaded.mesh.positions.iter().map(|&p| sim.apply(p)).collect(),
        None => shape.normalized.mesh.positions.clone(),
    };
    Ok((positions, shape.loaded.mesh.faces))
}

/// Read a splat folder written by [`write_splats`] back (model, clouds, report).
pub fn read_splats(dir: &Path) -> Result<SplatsResult, SplatError> {
    let report = SplatReport::read(dir)?;
    let report_path = dir.join("report.json");
    let bad = |m: &str| SplatError::file(&report_path, m.to_string());
    let model = io::load_model(&dir.join("model.safetensors"))?;
    let (times, views) = (report.times.clone(), report.views.clone());
    if views.iter().any(|&v| v >= 32) || times.is_empty() {
        return Err(bad("views must be camera indices 0..31 and there must be frames"));
    }
    let (psnr, counts) = (report.psnr.clone(), report.cloud_counts.clone());
    let mut clouds = Vec::new();
    for f in 0..times.len() {
        let path = dir.join("clouds").join(format!("frame{f:02}.ply"));
        let mesh = crate::geometry::io::load_mesh(&path, &Default::default())
            .map_err(|e| SplatError::file(&path, e.to_string()))?;
        clouds.push(mesh.mesh.positions);
    }
    let mut tracks = Tracks::default();
    for f in 0..times.len() {
        let path = dir.join("tracks").join(format!("frame{f:02}.ply"));
        let Ok(mesh) = crate::geometry::io::load_mesh(&path, &Default::default()) else { break };
        tracks.faces = mesh.mesh.faces;
        tracks.frames.push(mesh.mesh.positions);
    }
    if tracks.frames.len() != times.len() {
        tracks = Tracks::default();
    }
    let size = report.settings.size;
    let cameras = views
        .iter()
        .map(|&i| {
            raster::RasterCamera::from_view(&crate::pipeline::views::ViewCamera::fibonacci(i, size, size), size, size)
        })
        .collect();
    Ok(SplatsResult { model, clouds, counts, times, psnr, cameras, view_indices: views, tracks, report })
}

impl SplatsResult {
    /// The interior frames' clouds as the flow's guidance (the two ends are the shapes).
    pub fn guidance(&self) -> Vec<crate::pipeline::flow::GuidanceCloud> {
        let n = self.times.len();
        (1..n.saturating_sub(1))
            .map(|f| crate::pipeline::flow::GuidanceCloud {
                time: self.times[f],
                points: self.clouds[f].clone(),
                track: self.tracks.frames.get(f).cloned(),
            })
            .collect()
    }
}

//! Stage 2: image morphing between corresponding views. Each pair of renders (source view i,
//! target view i from stage 1) becomes F frames from the source render (frame 0) to the target
//! render (frame F-1); stage 3 reconstructs a shape per frame from them.
//!
//! The morph folder (this stage's output, read by stage 3, by `--morpher import` and the app):
//! `morph.json` (frames, views as camera indices, size, morpher, settings, alphas),
//! `cameras.json` (stage 1's, unchanged), `view{ii}/frame{jj}.png` and `view{ii}/mask{jj}.png`.

pub mod classical;
pub mod consistency;
pub mod diffusion;
pub mod fidelity;
pub mod flow2d;
pub mod import;
pub mod scgs;

use crate::geometry::io::atomic_write;
use crate::pipeline::views::{ViewCamera, ViewsResult};
use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;

pub const MORPH_FORMAT: &str = "srif-morph/1";

/// Why a morph could not be made, read or written.
#[derive(Debug, thiserror::Error)]
pub enum MorphError {
    #[error("{}: {message}", path.display())]
    File { path: PathBuf, message: String },
    #[error("{0}")]
    Invalid(String),
    #[error("cancelled")]
    Cancelled,
}

impl MorphError {
    pub fn file(path: &Path, message: impl Into<String>) -> MorphError {
        MorphError::File { path: path.to_path_buf(), message: message.into() }
    }
}

/// One view's two renders.
pub struct ViewPair {
    pub camera: ViewCamera,
    pub source: image::RgbaImage,
    pub target: image::RgbaImage,
}

/// One view's morph: F frames and their foreground masks.
#[derive(Clone, Debug)]
pub struct MorphFrames {
    pub camera: ViewCamera,
    pub frames: Vec<image::RgbaImage>,
    pub masks: Vec<image::GrayImage>,
}

/// A whole morph: every view's frames, the alphas and what made them.
#[derive(Clone, Debug)]
pub struct MorphResult {
    pub views: Vec<MorphFrames>,
    pub alphas: Vec<f32>,
    pub morpher: String,
    pub settings: serde_json::Value,
    pub size: [u32; 2],
}

/// A frame or mask at `size`²: resized with a triangle filter unless it already is (how the
/// later stages take the morph at their own size).
pub fn at_size<P>(img: &image::ImageBuffer<P, Vec<P::Subpixel>>, size: u32) -> image::ImageBuffer<P, Vec<P::Subpixel>>
where
    P: image::Pixel + 'static,
    P::Subpixel: 'static,
{
    if img.dimensions() == (size, size) {
        img.clone()
    } else {
        image::imageops::resize(img, size, size, image::imageops::FilterType::Triangle)
    }
}

impl MorphResult {
    pub fn frame_count(&self) -> usize {
        self.alphas.len()
    }
    /// The frame of view `v` nearest to `t` in [0, 1].
    pub fn nearest_frame(&self, t: f32) -> usize {
        let mut best = 0;
        for (j, a) in self.alphas.iter().enumerate() {
            if (a - t).abs() < (self.alphas[best] - t).abs() {
                best = j;
            }
        }
        best
    }
}

/// K view pairs in, K sequences out, with progress (done, total) and cancel.
pub trait Morpher: Sync {
    fn name(&self) -> &'static str;
    /// What the progress counts ("views"; the diffusion morpher counts UNet calls).
    fn progress_unit(&self) -> &'static str {
        "views"
    }
    /// What it ran with, for morph.json.
    fn settings(&self) -> serde_json::Value;
    fn morph(
        &self,
        pairs: &[ViewPair],
        alphas: &[f32],
        progress: &(dyn Fn(usize, usize) + Sync),
        cancel: &AtomicBool,
    ) -> Result<Vec<MorphFrames>, MorphError>;
}

/// alpha_j = j / (F - 1).
pub fn default_alphas(frames: usize) -> Result<Vec<f32>, MorphError> {
    if frames < 2 {
        return Err(MorphError::Invalid(format!("a morph needs at least 2 frames, not {frames}")));
    }
    Ok((0..frames).map(|j| j as f32 / (frames - 1) as f32).collect())
}

/// The foreground of a render: its non-black pixels.
pub fn mask_of(img: &image::RgbaImage) -> image::GrayImage {
    image::GrayImage::from_fn(img.width(), img.height(), |x, y| {
        let p = img.get_pixel(x, y).0;
        image::Luma([if p[0] as u32 + p[1] as u32 + p[2] as u32 > 6 { 255 } else { 0 }])
    })
}

/// The view pairs of a stage-1 result.
pub fn view_pairs(views: &ViewsResult) -> Vec<ViewPair> {
    views
        .cameras
        .iter()
        .enumerate()
        .map(|(v, cam)| ViewPair {
            camera: *cam,
            source: views.source.color[v].clone(),
            target: views.target.color[v].clone(),
        })
        .collect()
}

/// Run a morpher over every view of a stage-1 result.
pub fn morph_views(
    views: &ViewsResult,
    morpher: &dyn Morpher,
    frames: usize,
    progress: &(dyn Fn(usize, usize) + Sync),
    cancel: &AtomicBool,
) -> Result<MorphResult, MorphError> {
    let alphas = default_alphas(frames)?;
    let pairs = view_pairs(views);
    let out = morpher.morph(&pairs, &alphas, progress, cancel)?;
    Ok(MorphResult {
        views: out,
        alphas,
        morpher: morpher.name().into(),
        settings: morpher.settings(),
        size: [views.settings.size, views.settings.size],
    })
}

fn png_write(
    path: &Path,
    write: impl Fn(&mut std::io::BufWriter<std::fs::File>) -> image::ImageResult<()>,
) -> Result<(), MorphError> {
    atomic_write(path, |w| write(w).map_err(|e| std::io::Error::other(e.to_string())))
        .map_err(|e| MorphError::file(path, e.to_string()))
}

/// Write a morph folder. `cameras_json` is stage 1's cameras.json, copied unchanged. Frames
/// first, `morph.json` last (atomically), so a folder with a morph.json is complete.
pub fn write_morph(result: &MorphResult, dir: &Path, cameras_json: Option<&Path>) -> Result<(), MorphError> {
    std::fs::create_dir_all(dir).map_err(|e| MorphError::file(dir, e.to_string()))?;
    for view in &result.views {
        let vdir = dir.join(format!("view{:02}", view.camera.index));
        std::fs::create_dir_all(&vdir).map_err(|e| MorphError::file(&vdir, e.to_string()))?;
        for (j, (frame, mask)) in view.frames.iter().zip(&view.masks).enumerate() {
            png_write(&vdir.join(format!("frame{j:02}.png")), |w| frame.write_to(w, image::ImageFormat::Png))?;
            png_write(&vdir.join(format!("mask{j:02}.png")), |w| mask.write_to(w, image::ImageFormat::Png))?;
        }
    }
    if let Some(src) = cameras_json {
        let dst = dir.join("cameras.json");
        if src != dst {
            let bytes = std::fs::read(src).map_err(|e| MorphError::file(src, e.to_string()))?;
            atomic_write(&dst, |w| std::io::Write::write_all(w, &bytes))
                .map_err(|e| MorphError::file(&dst, e.to_string()))?;
        }
    }
    let doc = serde_json::json!({
        "format": MORPH_FORMAT,
        "frames": result.frame_count(),
        "views": result.views.iter().map(|v| v.camera.index).collect::<Vec<_>>(),
        "size": result.size,
        "morpher": result.morpher,
        "settings": result.settings,
        "alphas": result.alphas,
    });
    let path = dir.join("morph.json");
    let text = serde_json::to_string_pretty(&doc).map_err(|e| MorphError::Invalid(e.to_string()))?;
    atomic_write(&path, |w| std::io::Write::write_all(w, text.as_bytes()))
        .map_err(|e| MorphError::file(&path, e.to_string()))
}

fn read_png(path: &Path) -> Result<image::DynamicImage, MorphError> {
    image::open(path).map_err(|e| MorphError::file(path, format!("not a readable image: {e}")))
}

/// Read a morph folder back; every count, size and file is checked.
pub fn read_morph(dir: &Path) -> Result<MorphResult, MorphError> {
    let path = dir.join("morph.json");
    let text = std::fs::read_to_string(&path).map_err(|e| MorphError::file(&path, e.to_string()))?;
    let doc: serde_json::Value =
        serde_json::from_str(&text).map_err(|e| MorphError::file(&path, format!("not JSON: {e}")))?;
    let bad = |m: &str| MorphError::file(&path, m.to_string());
    let frames = doc["frames"].as_u64().ok_or_else(|| bad("frames missing"))? as usize;
    if !(2..=10_000).contains(&frames) {
        return Err(bad("frames must be at least 2"));
    }
    let size = doc["size"]
        .as_array()
        .and_then(|s| Some([s.first()?.as_u64()? as u32, s.get(1)?.as_u64()? as u32]))
        .ok_or_else(|| bad("size missing"))?;
    if size[0] == 0 || size[1] == 0 || size[0] > 8192 || size[1] > 8192 {
        return Err(bad("size out of range"));
    }
    let views: Vec<usize> = doc["views"]
        .as_array()
        .ok_or_else(|| bad("views missing"))?
        .iter()
        .map(|v| v.as_u64().filter(|&i| i < 32).map(|i| i as usize))
        .collect::<Option<_>>()
        .ok_or_else(|| bad("views must be camera indices 0..31"))?;
    let alphas: Vec<f32> = match doc["alphas"].as_array() {
        Some(a) => a
            .iter()
            .map(|v| v.as_f64().map(|x| x as f32))
            .collect::<Option<_>>()
            .ok_or_else(|| bad("alphas must be numbers"))?,
        None => default_alphas(frames)?,
    };
    if alphas.len() != frames {
        return Err(bad(&format!("{} alphas for {frames} frames", alphas.len())));
    }
    let mut out = Vec::new();
    for &index in &views {
        let vdir = dir.join(format!("view{index:02}"));
        let (mut fr, mut ms) = (Vec::new(), Vec::new());
        for j in 0..frames {
            let fp = vdir.join(format!("frame{j:02}.png"));
            let img = read_png(&fp)?.to_rgba8();
            if img.dimensions() != (size[0], size[1]) {
                return Err(MorphError::file(
                    &fp,
                    format!("is {}x{}, the morph is {}x{}", img.width(), img.height(), size[0], size[1]),
                ));
            }
            let mp = vdir.join(format!("mask{j:02}.png"));
            let mask = if mp.is_file() { read_png(&mp)?.to_luma8() } else { mask_of(&img) };
            if mask.dimensions() != img.dimensions() {
                return Err(MorphError::file(&mp, "mask size differs from its frame"));
            }
            fr.push(img);
            ms.push(mask);
        }
        out.push(MorphFrames { camera: ViewCamera::fibonacci(index, size[0], size[1]), frames: fr, masks: ms });
    }
    Ok(MorphResult {
        views: out,
        alphas,
        morpher: doc["morpher"].as_str().unwrap_or("unknown").to_string(),
        settings: doc["settings"].clone(),
        size,
    })
}

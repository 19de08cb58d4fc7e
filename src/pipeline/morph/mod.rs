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
pub mod lift;
pub mod scgs;

use crate::geometry::io::atomic_write;
use crate::pipeline::views::{ViewCamera, ViewsResult};
use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;

pub(crate) const MORPH_FORMAT: &str = "srif-morph/1";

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
pub(crate) fn at_size<P>(
    img: &image::ImageBuffer<P, Vec<P::Subpixel>>,
    size: u32,
) -> image::ImageBuffer<P, Vec<P::Subpixel>>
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
    pub(crate) fn nearest_frame(&self, t: f32) -> usize {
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

/// Frames per view, both renders included, when nothing says otherwise (`srif morph`, `srif
/// run`, the app).
pub const DEFAULT_FRAMES: usize = 10;

/// The frame count as a setting (the morph makes and a morph folder holds 2 to this many).
pub const FRAMES: crate::pipeline::settings::SettingInfo =
    crate::pipeline::settings::SettingInfo::count("morph frames", "Frames per view, both ends included", 2.0, 1000.0);

/// alpha_j = j / (F - 1).
pub fn default_alphas(frames: usize) -> Result<Vec<f32>, MorphError> {
    if !FRAMES.accepts(frames as f64) {
        return Err(MorphError::Invalid(format!("a morph has {} to {} frames, not {frames}", FRAMES.min, FRAMES.max)));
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
pub(crate) fn view_pairs(views: &ViewsResult) -> Vec<ViewPair> {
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

/// A morph folder's `morph.json`.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub(crate) struct MorphFile {
    pub format: String,
    pub frames: usize,
    /// Camera indices of the views, in the morph's order.
    pub views: Vec<usize>,
    pub size: [u32; 2],
    #[serde(default = "unknown_morpher")]
    pub morpher: String,
    /// What the morpher ran with (its own settings, plus `multiview` and its figures).
    #[serde(default)]
    pub settings: serde_json::Value,
    /// One per frame (files before this field: evenly spaced).
    #[serde(default)]
    pub alphas: Option<Vec<f32>>,
}

fn unknown_morpher() -> String {
    "unknown".into()
}

impl MorphFile {
    /// Read `dir/morph.json`: malformed, or counts and sizes out of range, refused by name.
    pub fn read(dir: &Path) -> Result<MorphFile, MorphError> {
        let path = dir.join("morph.json");
        let text = std::fs::read_to_string(&path).map_err(|e| MorphError::file(&path, e.to_string()))?;
        let file: MorphFile =
            serde_json::from_str(&text).map_err(|e| MorphError::file(&path, format!("not a morph file: {e}")))?;
        let bad = |m: String| Err(MorphError::file(&path, m));
        if file.format != MORPH_FORMAT {
            // Files before the format field was checked carry it too; anything else is not ours.
            return bad(format!("format is {:?}, expected {MORPH_FORMAT}", file.format));
        }
        if !(2..=10_000).contains(&file.frames) {
            return bad(format!("{} frames: a morph has 2 to 10,000", file.frames));
        }
        if file.size.iter().any(|&s| s == 0 || s > 8192) {
            return bad(format!("size {:?} out of range", file.size));
        }
        if file.views.iter().any(|&v| v >= 32) {
            return bad("views must be camera indices 0..31".into());
        }
        if let Some(a) = &file.alphas
            && a.len() != file.frames
        {
            return bad(format!("{} alphas for {} frames", a.len(), file.frames));
        }
        Ok(file)
    }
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
    let doc = MorphFile {
        format: MORPH_FORMAT.into(),
        frames: result.frame_count(),
        views: result.views.iter().map(|v| v.camera.index).collect(),
        size: result.size,
        morpher: result.morpher.clone(),
        settings: result.settings.clone(),
        alphas: Some(result.alphas.clone()),
    };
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
    let file = MorphFile::read(dir)?;
    let (frames, size, views) = (file.frames, file.size, file.views);
    let alphas = match file.alphas {
        Some(a) => a,
        None => default_alphas(frames)?,
    };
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
    Ok(MorphResult { views: out, alphas, morpher: file.morpher, settings: file.settings, size })
}

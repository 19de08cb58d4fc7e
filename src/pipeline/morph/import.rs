//! Morphs made elsewhere: the reference pipeline's `.npy` ([frames, views, H, W, 3] uint8 RGB,
//! views in the order of the 16-camera subset), one folder of numbered frames per view (as
//! DiffMorpher writes them), or another morph folder. Every count, size and type is checked,
//! and every mismatch is an error naming the file; nothing is written on error.

use super::{MorphError, MorphFrames, MorphResult, mask_of, read_morph};
use crate::pipeline::views::{ViewCamera, view_subset};
use std::path::{Path, PathBuf};

/// Where an imported morph comes from.
#[derive(Clone, Debug)]
pub enum ImportSource {
    /// The reference's `.npy`; `views` names the camera of each of its views (default: the
    /// 16-camera subset, in its order).
    Npy { path: PathBuf, views: Option<Vec<usize>> },
    /// Folders of numbered frame images, one per view, with the camera of each.
    Folders { folders: Vec<PathBuf>, views: Vec<usize> },
    /// Another morph folder.
    MorphFolder(PathBuf),
}

/// Check a list of camera indices.
fn check_views(views: &[usize], what: &Path) -> Result<(), MorphError> {
    if views.is_empty() {
        return Err(MorphError::file(what, "no views"));
    }
    if let Some(v) = views.iter().find(|&&v| v >= 32) {
        return Err(MorphError::file(what, format!("view {v} is not a camera index (0..31)")));
    }
    let mut sorted = views.to_vec();
    sorted.sort_unstable();
    sorted.dedup();
    if sorted.len() != views.len() {
        return Err(MorphError::file(what, "a camera index is listed twice"));
    }
    Ok(())
}

fn result_from(
    views: Vec<MorphFrames>,
    frames: usize,
    size: [u32; 2],
    morpher: &str,
    from: &Path,
) -> Result<MorphResult, MorphError> {
    if frames < 2 {
        return Err(MorphError::file(from, format!("{frames} frame(s): a morph needs at least 2")));
    }
    Ok(MorphResult {
        views,
        alphas: super::default_alphas(frames)?,
        morpher: morpher.into(),
        settings: serde_json::json!({ "imported_from": from }),
        size,
    })
}

/// Read the reference's `.npy`.
pub fn read_npy(path: &Path, views: Option<&[usize]>) -> Result<MorphResult, MorphError> {
    let file = std::fs::File::open(path).map_err(|e| MorphError::file(path, e.to_string()))?;
    let file_len = file.metadata().map_err(|e| MorphError::file(path, e.to_string()))?.len();
    let npy = npyz::NpyFile::new(std::io::BufReader::new(file))
        .map_err(|e| MorphError::file(path, format!("not a .npy file: {e}")))?;
    let dtype_ok = matches!(npy.dtype(), npyz::DType::Plain(ts) if ts.to_string() == "|u1");
    if !dtype_ok {
        return Err(MorphError::file(path, format!("dtype is {}, expected uint8 (|u1)", npy.dtype().descr())));
    }
    if npy.order() != npyz::Order::C {
        return Err(MorphError::file(path, "Fortran order is not supported; save it C-contiguous"));
    }
    let shape = npy.shape().to_vec();
    let [frames, count, h, w, c] = shape[..] else {
        return Err(MorphError::file(path, format!("shape {shape:?}: expected 5 axes [frames, views, H, W, 3]")));
    };
    if c != 3 {
        return Err(MorphError::file(path, format!("last axis is {c}, expected 3 (RGB)")));
    }
    if w == 0 || h == 0 || w > 8192 || h > 8192 {
        return Err(MorphError::file(path, format!("image size {w}x{h} out of range")));
    }
    // A header may claim anything: check against the bytes there are before allocating.
    let total = [frames, count, h, w, c]
        .iter()
        .try_fold(1u64, |acc, &d| acc.checked_mul(d))
        .ok_or_else(|| MorphError::file(path, "shape overflows"))?;
    if total > file_len {
        return Err(MorphError::file(
            path,
            format!("the header claims {total} bytes of data, the file has {file_len}"),
        ));
    }
    let cameras: Vec<usize> = match views {
        Some(v) => v.to_vec(),
        None => view_subset(count as usize)
            .map_err(|e| MorphError::file(path, format!("{count} views and no --views list: {e}")))?,
    };
    if cameras.len() as u64 != count {
        return Err(MorphError::file(
            path,
            format!("{count} views in the file, {} camera indices given", cameras.len()),
        ));
    }
    check_views(&cameras, path)?;
    let data: Vec<u8> =
        npy.into_vec().map_err(|e| MorphError::file(path, format!("truncated or unreadable data: {e}")))?;
    if data.len() as u64 != total {
        return Err(MorphError::file(path, "truncated data"));
    }
    let (frames, count, h, w) = (frames as usize, count as usize, h as usize, w as usize);
    let mut out = Vec::with_capacity(count);
    for (v, &cam) in cameras.iter().enumerate() {
        let (mut fr, mut ms) = (Vec::new(), Vec::new());
        for j in 0..frames {
            let start = ((j * count + v) * h * w) * 3;
            let img = image::RgbaImage::from_fn(w as u32, h as u32, |x, y| {
                let o = start + (y as usize * w + x as usize) * 3;
                image::Rgba([data[o], data[o + 1], data[o + 2], 255])
            });
            ms.push(mask_of(&img));
            fr.push(img);
        }
        out.push(MorphFrames { camera: ViewCamera::fibonacci(cam, w as u32, h as u32), frames: fr, masks: ms });
    }
    result_from(out, frames, [w as u32, h as u32], "import (npy)", path)
}

/// Write the reference's `.npy` ([frames, views, H, W, 3] uint8, views in the morph's order).
pub fn write_npy(result: &MorphResult, path: &Path) -> Result<(), MorphError> {
    let [w, h] = result.size;
    let (frames, count) = (result.frame_count(), result.views.len());
    crate::geometry::io::atomic_write(path, |file| {
        use npyz::WriterBuilder;
        let mut writer = npyz::WriteOptions::<u8>::new()
            .default_dtype()
            .shape(&[frames as u64, count as u64, h as u64, w as u64, 3])
            .writer(file)
            .begin_nd()?;
        for j in 0..frames {
            for view in &result.views {
                for p in view.frames[j].pixels() {
                    writer.extend(p.0[..3].iter().copied())?;
                }
            }
        }
        writer.finish()
    })
    .map_err(|e| MorphError::file(path, e.to_string()))
}

/// The number in a file name (the last run of digits), for sorting frames.
fn frame_number(path: &Path) -> Option<u64> {
    let stem = path.file_stem()?.to_str()?;
    let digits: String = stem
        .chars()
        .rev()
        .skip_while(|c| !c.is_ascii_digit())
        .take_while(|c| c.is_ascii_digit())
        .collect::<Vec<_>>()
        .into_iter()
        .rev()
        .collect();
    digits.parse().ok()
}

/// The frames of one folder, sorted by the number in their names (never by directory order).
fn folder_frames(dir: &Path) -> Result<Vec<PathBuf>, MorphError> {
    let entries = std::fs::read_dir(dir).map_err(|e| MorphError::file(dir, e.to_string()))?;
    let mut frames = Vec::new();
    for e in entries {
        let p = e.map_err(|e| MorphError::file(dir, e.to_string()))?.path();
        if !p.is_file() {
            continue;
        }
        let ext = p.extension().and_then(|x| x.to_str()).map(|x| x.to_ascii_lowercase());
        if !matches!(ext.as_deref(), Some("png" | "jpg" | "jpeg")) {
            continue;
        }
        let n = frame_number(&p).ok_or_else(|| MorphError::file(&p, "an image without a frame number in its name"))?;
        frames.push((n, p));
    }
    frames.sort();
    if let Some(w) = frames.windows(2).find(|w| w[0].0 == w[1].0) {
        return Err(MorphError::file(&w[1].1, format!("frame number {} appears twice", w[0].0)));
    }
    Ok(frames.into_iter().map(|(_, p)| p).collect())
}

/// One folder of numbered frames per view, `views` naming each folder's camera.
pub fn read_folders(folders: &[PathBuf], views: &[usize]) -> Result<MorphResult, MorphError> {
    let first = folders.first().ok_or_else(|| MorphError::Invalid("no frame folders given".into()))?;
    if folders.len() != views.len() {
        return Err(MorphError::file(
            first,
            format!("{} folders but {} camera indices in --views", folders.len(), views.len()),
        ));
    }
    check_views(views, first)?;
    let mut out = Vec::new();
    let mut expected: Option<(usize, (u32, u32))> = None;
    for (dir, &cam) in folders.iter().zip(views) {
        let paths = folder_frames(dir)?;
        if let Some((n, _)) = expected
            && paths.len() != n
        {
            return Err(MorphError::file(dir, format!("{} frames, the first folder has {n}", paths.len())));
        }
        let (mut fr, mut ms) = (Vec::new(), Vec::new());
        for p in &paths {
            let img = image::open(p).map_err(|e| MorphError::file(p, format!("not a readable image: {e}")))?.to_rgba8();
            let dims = img.dimensions();
            match expected {
                Some((_, d)) if d != dims => {
                    return Err(MorphError::file(
                        p,
                        format!("is {}x{}, the other frames are {}x{}", dims.0, dims.1, d.0, d.1),
                    ));
                }
                _ => expected = Some((paths.len(), dims)),
            }
            ms.push(mask_of(&img));
            fr.push(img);
        }
        let (w, h) = expected.map_or((0, 0), |e| e.1);
        out.push(MorphFrames { camera: ViewCamera::fibonacci(cam, w, h), frames: fr, masks: ms });
    }
    let (frames, (w, h)) = expected.unwrap_or((0, (0, 0)));
    result_from(out, frames, [w, h], "import (folders)", first)
}

/// Read any import source.
pub fn import(source: &ImportSource) -> Result<MorphResult, MorphError> {
    match source {
        ImportSource::Npy { path, views } => read_npy(path, views.as_deref()),
        ImportSource::Folders { folders, views } => read_folders(folders, views),
        ImportSource::MorphFolder(dir) => {
            let mut r = read_morph(dir)?;
            r.morpher = format!("import ({})", r.morpher);
            Ok(r)
        }
    }
}

/// A comma-separated list of camera indices.
pub fn parse_views(list: &str) -> Result<Vec<usize>, MorphError> {
    list.split(',')
        .map(|s| {
            s.trim().parse::<usize>().map_err(|_| MorphError::Invalid(format!("--views: '{s}' is not a camera index")))
        })
        .collect()
}

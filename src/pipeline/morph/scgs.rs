//! A morph written as the Nerfies / HyperNeRF dataset that the official SC-GS trains on, laid
//! out as the reference's conversion script lays it out: `dataset.json` (every id a training
//! id), `metadata.json` (time, warp, appearance and camera id = the frame index), `scene.json`
//! (scale 1, centre 0, near 0.00837, far 50), `camera/inter{i}_view{j}.json` (focal W/2 / tan 15°,
//! principal point at the centre, OpenCV rotation rows right / down / forward, the eye as
//! position), `rgb/{1,2,4,8,16}x/inter{i}_view{j}.png`, and `points.npy`, the source's vertices
//! (N x 3 float32, in the normalised frame the cameras look at) for SC-GS to start from.
//! i is the frame, j the view's position in the morph (the `.npy`'s view axis).

use super::{MorphError, MorphResult};
use crate::geometry::io::atomic_write;
use std::path::Path;

/// The reference's near and far planes.
pub(crate) const NEAR: f64 = 0.00837;
pub(crate) const FAR: f64 = 50.0;

fn write_json(path: &Path, value: &serde_json::Value) -> Result<(), MorphError> {
    let text = serde_json::to_string_pretty(value).map_err(|e| MorphError::Invalid(e.to_string()))?;
    atomic_write(path, |w| std::io::Write::write_all(w, text.as_bytes()))
        .map_err(|e| MorphError::file(path, e.to_string()))
}

/// The Nerfies camera of view `view` (OpenCV convention, pixels).
fn nerfies_camera(cam: &crate::pipeline::views::ViewCamera) -> serde_json::Value {
    let world_from_camera = cam.world_from_camera_cv();
    let r = glam::Mat3::from_mat4(world_from_camera).transpose();
    let (w, h) = (cam.width as f64, cam.height as f64);
    let focal = (w / 2.0) / (15f64).to_radians().tan();
    serde_json::json!({
        "orientation": [r.row(0).to_array(), r.row(1).to_array(), r.row(2).to_array()],
        "position": cam.eye.to_array(),
        "focal_length": focal,
        "principal_point": [w / 2.0, h / 2.0],
        "skew": 0.0,
        "pixel_aspect_ratio": 1.0,
        "radial_distortion": [0.0, 0.0, 0.0],
        "tangential_distortion": [0.0, 0.0],
        "image_size": [cam.width, cam.height],
    })
}

/// Write the SC-GS dataset of `result` into `dir`, with `source_vertices` as `points.npy`.
pub fn write_scgs(result: &MorphResult, dir: &Path, source_vertices: &[glam::Vec3]) -> Result<(), MorphError> {
    let mk = |d: &Path| std::fs::create_dir_all(d).map_err(|e| MorphError::file(d, e.to_string()));
    mk(&dir.join("camera"))?;
    let scales = [1u32, 2, 4, 8, 16];
    for s in scales {
        mk(&dir.join(format!("rgb/{s}x")))?;
    }
    let mut ids = Vec::new();
    let mut metadata = serde_json::Map::new();
    for i in 0..result.frame_count() {
        for (j, view) in result.views.iter().enumerate() {
            let id = format!("inter{i}_view{j}");
            let mut cam = view.camera;
            (cam.width, cam.height) = (result.size[0], result.size[1]);
            write_json(&dir.join("camera").join(format!("{id}.json")), &nerfies_camera(&cam))?;
            let frame = &view.frames[i];
            for s in scales {
                let img = if s == 1 {
                    image::DynamicImage::ImageRgba8(frame.clone()).to_rgb8()
                } else {
                    let (w, h) = ((frame.width() / s).max(1), (frame.height() / s).max(1));
                    image::imageops::resize(
                        &image::DynamicImage::ImageRgba8(frame.clone()).to_rgb8(),
                        w,
                        h,
                        image::imageops::FilterType::Triangle,
                    )
                };
                let p = dir.join(format!("rgb/{s}x/{id}.png"));
                atomic_write(&p, |w| {
                    img.write_to(w, image::ImageFormat::Png).map_err(|e| std::io::Error::other(e.to_string()))
                })
                .map_err(|e| MorphError::file(&p, e.to_string()))?;
            }
            metadata.insert(
                id.clone(),
                serde_json::json!({ "time_id": i, "warp_id": i, "appearance_id": i, "camera_id": i }),
            );
            ids.push(id);
        }
    }
    write_json(
        &dir.join("dataset.json"),
        &serde_json::json!({ "count": ids.len(), "num_exemplars": ids.len(), "ids": ids, "train_ids": ids, "val_ids": [] }),
    )?;
    write_json(&dir.join("metadata.json"), &serde_json::Value::Object(metadata))?;
    write_json(
        &dir.join("scene.json"),
        &serde_json::json!({ "scale": 1.0, "center": [0.0, 0.0, 0.0], "near": NEAR, "far": FAR }),
    )?;
    let points = dir.join("points.npy");
    atomic_write(&points, |file| {
        use npyz::WriterBuilder;
        let mut writer = npyz::WriteOptions::<f32>::new()
            .default_dtype()
            .shape(&[source_vertices.len() as u64, 3])
            .writer(file)
            .begin_nd()?;
        for p in source_vertices {
            writer.extend(p.to_array())?;
        }
        writer.finish()
    })
    .map_err(|e| MorphError::file(&points, e.to_string()))
}

//! File dialogs (on a worker, never blocking a frame) and what happens with the file picked:
//! opening inputs and sessions, alignment files, exports of the views, the deformed source,
//! the morph, the sweep and the maps.

use super::document::{Command, Document};
use super::jobs::{Completion, JobRunner, completion};
use crate::geometry::io::save_mesh;
use crate::geometry::transform::Alignment;
use crate::pipeline::inputs::load_shape;
use crate::pipeline::views::write_views;
use std::path::{Path, PathBuf};

pub use super::document::FilePurpose;

/// A completion that reports a save.
fn saved(what: String, result: Result<(), String>) -> Completion<Document> {
    completion(move |doc: &mut Document, end| match result {
        _ if end.cancelled => doc.info(format!("{}: cancelled", end.label)),
        Ok(()) => doc.info(format!("saved {what}")),
        Err(e) => doc.error(format!("{what}: {e}")),
    })
}

/// A completion that reports an export with its summary.
fn exported(what: String, result: Result<String, String>) -> Completion<Document> {
    completion(move |doc: &mut Document, end| match result {
        _ if end.cancelled => doc.info(format!("{}: cancelled", end.label)),
        Ok(summary) => doc.info(format!("{what}: {summary}")),
        Err(e) => doc.error(format!("{what}: {e}")),
    })
}

/// The current flow as a run, for the exporters (the source is read again from its file).
fn current_run(doc: &Document) -> Result<crate::pipeline::export::RunDir, String> {
    let flow = doc.slot::<super::stages::flow::FlowStage>();
    let (Some(flow), Some(w), Some(s), Some(t)) =
        (flow, flow.and_then(|f| f.weights.as_ref()), &doc.source, &doc.target)
    else {
        return Err("nothing to export: train the flow first".into());
    };
    let original_from_aligned = t.original_from_aligned(&doc.state.alignment);
    let source = load_shape(&s.loaded.path, doc.state.weld)?;
    // The refinement's correction, as a vector field in the target's original frame.
    let refinement_offset =
        flow.refinement_offset().map(|off| off.iter().map(|&d| original_from_aligned.transform_vector3(d)).collect());
    Ok(crate::pipeline::export::RunDir {
        dir: PathBuf::new(),
        source,
        weights: (**w).clone(),
        original_from_aligned,
        refinement_offset,
        steps_per_unit: 16,
    })
}

pub(crate) fn pick_file(doc: &mut Document, jobs: &mut JobRunner<Document>, purpose: FilePurpose) {
    let save = matches!(
        purpose,
        FilePurpose::SaveAlignment
            | FilePurpose::ExportTarget
            | FilePurpose::ExportDeformed
            | FilePurpose::ExportMorphGlb
            | FilePurpose::ExportGif
            | FilePurpose::ExportMaps
    );
    let folder = matches!(
        purpose,
        FilePurpose::SaveViews
            | FilePurpose::OpenSession
            | FilePurpose::SaveSessionAs
            | FilePurpose::RunIntoFolder
            | FilePurpose::ExportPngSweep
            | FilePurpose::ImportMorph
            | FilePurpose::SaveMorph
            | FilePurpose::ExportScgs
            | FilePurpose::DiffusionModel
            | FilePurpose::SaveLandmarks
            | FilePurpose::LoadLandmarks
    );
    doc.spawn(jobs, "File dialog", move |_| {
        let mut dialog = rfd::FileDialog::new();
        dialog = match purpose {
            FilePurpose::Open(_) => dialog.add_filter("Meshes", &["obj", "ply", "off", "glb", "gltf"]),
            FilePurpose::SaveAlignment | FilePurpose::LoadAlignment => dialog.add_filter("Alignment", &["json"]),
            FilePurpose::ExportTarget | FilePurpose::ExportDeformed => {
                dialog.add_filter("Meshes", &["obj", "ply", "off", "glb"])
            }
            FilePurpose::ExportMorphGlb => dialog.add_filter("glTF binary", &["glb"]),
            FilePurpose::ExportGif => dialog.add_filter("Animated GIF", &["gif"]),
            FilePurpose::ExportMaps | FilePurpose::LoadGroundTruth => {
                dialog.add_filter("Map (one index per line)", &["txt"])
            }
            FilePurpose::ImportMorphNpy => dialog.add_filter("NumPy array [frames, views, H, W, 3]", &["npy"]),
            FilePurpose::SaveViews
            | FilePurpose::OpenSession
            | FilePurpose::SaveSessionAs
            | FilePurpose::RunIntoFolder
            | FilePurpose::ExportPngSweep
            | FilePurpose::ImportMorph
            | FilePurpose::SaveMorph
            | FilePurpose::ExportScgs
            | FilePurpose::DiffusionModel
            | FilePurpose::SaveLandmarks
            | FilePurpose::LoadLandmarks => dialog,
        };
        let path = if folder {
            dialog.pick_folder()
        } else if save {
            dialog.save_file()
        } else {
            dialog.pick_file()
        };
        completion(move |doc: &mut Document, _| {
            if let Some(path) = path {
                doc.queued.push(Command::FilePicked(purpose, path));
            }
        })
    });
}

/// What happens when a file dialog returns `path` (tests and scripts call it directly).
pub fn file_picked(doc: &mut Document, jobs: &mut JobRunner<Document>, purpose: FilePurpose, path: PathBuf) {
    match purpose {
        FilePurpose::Open(role) => doc.start_load(jobs, role, path),
        FilePurpose::SaveAlignment => {
            let alignment = doc.state.alignment;
            doc.spawn(jobs, "Saving alignment", move |_| {
                let what = path.display().to_string();
                saved(what, save_alignment(&path, &alignment))
            });
        }
        FilePurpose::LoadAlignment => match load_alignment(&path) {
            Ok(a) => {
                doc.state.alignment = a;
                doc.info(format!("alignment read from {}", path.display()));
            }
            Err(e) => doc.error(e),
        },
        FilePurpose::SaveViews => {
            let Some((result, sf, tf)) = super::stages::views::shape_frames(doc) else {
                doc.error("no views to save");
                return;
            };
            doc.spawn(jobs, "Saving views", move |_| {
                let what = path.display().to_string();
                saved(what, write_views(&result, &path, &sf, &tf).map_err(|e| e.to_string()))
            });
        }
        FilePurpose::ExportDeformed => match doc.deformed_source_mesh() {
            Some(mesh) => {
                doc.spawn(jobs, "Exporting the deformed source", move |_| {
                    let what = path.display().to_string();
                    saved(what, save_mesh(&mesh, &path).map_err(|e| e.to_string()))
                });
            }
            None => doc.error("nothing to export: train the flow first"),
        },
        FilePurpose::OpenSession => doc.open_session(jobs, path),
        FilePurpose::SaveLandmarks => {
            let (Some(s), Some(t)) = (&doc.source, &doc.target) else { return doc.error("load both shapes first") };
            let texts = super::landmarks::vts_texts(s, t, &doc.valid_landmarks());
            doc.spawn(jobs, "Saving landmarks", move |_| {
                let what = format!("landmarks to {}", path.display());
                saved(what, super::landmarks::write_vts(&path, &texts))
            });
        }
        FilePurpose::LoadLandmarks => {
            let (Some(s), Some(t)) = (&doc.source, &doc.target) else { return doc.error("load both shapes first") };
            match super::landmarks::read_vts(&path, s, t) {
                Ok(pairs) => {
                    doc.info(format!("{} landmark pairs read from {}", pairs.len(), path.display()));
                    doc.state.landmarks = pairs;
                }
                Err(e) => doc.error(format!("landmarks not read: {e}")),
            }
        }
        FilePurpose::DiffusionModel => {
            // Keep the other diffusion settings when only the model changes; nothing runs yet
            // (a diffusion morph is long: the user starts it).
            let mut settings = match &doc.state.morph.morpher {
                super::stages::morph::MorpherChoice::Diffusion(s) => s.clone(),
                _ => Default::default(),
            };
            settings.model = path.clone();
            doc.state.morph.morpher = super::stages::morph::MorpherChoice::Diffusion(settings);
            doc.info(format!("diffusion morpher: model {}", path.display()));
        }
        FilePurpose::ImportMorph | FilePurpose::ImportMorphNpy => {
            doc.state.morph.morpher = super::stages::morph::MorpherChoice::Import(path);
            doc.run_stage(jobs, "morph");
        }
        FilePurpose::SaveMorph | FilePurpose::ExportScgs => {
            let (Some(morph), Some(frames), Some(s)) = (
                doc.slot::<super::stages::morph::MorphStage>().and_then(|m| m.result.clone()),
                super::stages::views::shape_frames(doc),
                &doc.source,
            ) else {
                return doc.error("no morph to save: run the morph stage first");
            };
            let points = s.normalized.mesh.positions.clone();
            let what = path.display().to_string();
            doc.spawn(jobs, format!("Writing {what}"), move |_| {
                let result = if matches!(purpose, FilePurpose::SaveMorph) {
                    crate::pipeline::morph::write_morph(&morph, &path, None)
                        .map_err(|e| e.to_string())
                        .and_then(|_| {
                            crate::pipeline::views::write_cameras_json(&frames.0, &path, &frames.1, &frames.2)
                                .map_err(|e| e.to_string())
                        })
                        .map(|_| format!("{} views x {} frames", morph.views.len(), morph.frame_count()))
                } else {
                    crate::pipeline::morph::scgs::write_scgs(&morph, &path, &points)
                        .map(|_| "SC-GS (Nerfies) dataset".to_string())
                        .map_err(|e| e.to_string())
                };
                exported(what, result)
            });
        }
        FilePurpose::LoadGroundTruth => {
            if let Err(e) = doc.load_ground_truth(&path) {
                doc.error(e);
            }
        }
        FilePurpose::SaveSessionAs => doc.save_session(jobs, path, false),
        FilePurpose::RunIntoFolder => doc.run_into_folder(jobs, path),
        FilePurpose::ExportMorphGlb | FilePurpose::ExportGif | FilePurpose::ExportPngSweep => {
            let run = match current_run(doc) {
                Ok(r) => r,
                Err(e) => return doc.error(e),
            };
            let what = path.display().to_string();
            doc.spawn(jobs, format!("Exporting {what}"), move |ctl| {
                use crate::pipeline::export::{render_sweep, write_gif, write_morph_glb};
                let frames = 24;
                let result = (|| -> Result<String, String> {
                    match purpose {
                        FilePurpose::ExportMorphGlb => {
                            write_morph_glb(&run, &path, frames, 3.0).map_err(|e| e.to_string())?;
                            Ok(format!("{} morph targets, 3 s animation", frames - 1))
                        }
                        _ => {
                            ctl.set_progress(0.1);
                            let images = render_sweep(&run, frames, 480, 480).map_err(|e| e.to_string())?;
                            ctl.set_progress(0.8);
                            if matches!(purpose, FilePurpose::ExportGif) {
                                write_gif(&images, &path, 3000 / frames as u32).map_err(|e| e.to_string())?;
                            } else {
                                std::fs::create_dir_all(&path).map_err(|e| e.to_string())?;
                                for (k, img) in images.iter().enumerate() {
                                    let p = path.join(format!("frame_{k:03}.png"));
                                    crate::geometry::io::atomic_write(&p, |w| {
                                        img.write_to(w, image::ImageFormat::Png)
                                            .map_err(|e| std::io::Error::other(e.to_string()))
                                    })
                                    .map_err(|e| format!("{}: {e}", p.display()))?;
                                }
                            }
                            Ok(format!("{} frames", images.len()))
                        }
                    }
                })();
                exported(what, result)
            });
        }
        FilePurpose::ExportMaps => {
            let (Some(shown), Some(t)) = (&doc.shown_source, &doc.target) else {
                return doc.error("no maps yet: train the flow first");
            };
            let deformed = shown.clone();
            let target = t.aligned(&doc.state.alignment).positions;
            // Written between the two files' own vertex orders (the app welds on load).
            let orders = (doc.source.as_ref().and_then(|s| s.loaded.file_order.clone()), t.loaded.file_order.clone());
            let what = path.display().to_string();
            doc.spawn(jobs, "Exporting the maps", move |_| {
                let result = (|| -> Result<String, String> {
                    let (s2t, t2s) =
                        crate::pipeline::register::correspondence(&deformed, &target).ok_or("empty shapes")?;
                    let s2t = crate::geometry::map_in_file_order(&s2t, orders.0.as_ref(), orders.1.as_ref());
                    let t2s = crate::geometry::map_in_file_order(&t2s, orders.1.as_ref(), orders.0.as_ref());
                    let t2s_path = path.with_file_name(format!(
                        "{}_t2s.txt",
                        path.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default()
                    ));
                    crate::pipeline::register::write_map(&path, &s2t).map_err(|e| e.to_string())?;
                    crate::pipeline::register::write_map(&t2s_path, &t2s).map_err(|e| e.to_string())?;
                    Ok(format!(
                        "source-to-target ({} lines) and {} ({} lines), nearest vertices at the current t",
                        s2t.len(),
                        t2s_path.display(),
                        t2s.len()
                    ))
                })();
                exported(what, result)
            });
        }
        FilePurpose::ExportTarget => {
            let Some(t) = &doc.target else {
                doc.error("no target to export");
                return;
            };
            let mesh = doc.state.alignment.apply_to_mesh(&t.normalized.mesh);
            doc.spawn(jobs, "Exporting target", move |_| {
                let what = path.display().to_string();
                saved(what, save_mesh(&mesh, &path).map_err(|e| e.to_string()))
            });
        }
    }
}

/// Write an alignment as JSON (atomically).
pub fn save_alignment(path: &Path, alignment: &Alignment) -> Result<(), String> {
    let json = serde_json::to_string_pretty(alignment).map_err(|e| e.to_string())?;
    crate::geometry::io::atomic_write(path, |w| std::io::Write::write_all(w, json.as_bytes()))
        .map_err(|e| format!("{}: {e}", path.display()))
}

/// Read an alignment written by [`save_alignment`].
pub fn load_alignment(path: &Path) -> Result<Alignment, String> {
    let text = std::fs::read_to_string(path).map_err(|e| format!("{}: {e}", path.display()))?;
    let a: Alignment =
        serde_json::from_str(&text).map_err(|e| format!("{}: not an alignment file: {e}", path.display()))?;
    let finite =
        a.euler_deg.iter().chain(&a.translation).all(|v| v.is_finite()) && a.scale.is_finite() && a.scale > 0.0;
    if !finite {
        return Err(format!("{}: alignment has non-finite values or a non-positive scale", path.display()));
    }
    Ok(a)
}

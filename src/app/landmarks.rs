//! Landmark pairs the user picks: a vertex on the source, then its match on the target. They
//! are soft constraints for the flow and the refinement, drawn on both meshes, kept in the
//! session (the state, and a `.vts` pair in the folder) and saved or loaded as `.vts` files
//! in the files' own vertex order, the form `srif register/run --landmarks` reads.

use super::document::Document;
use crate::geometry::io::atomic_write;
use crate::pipeline::inputs::Shape;
use std::path::Path;

pub use super::document::{LandmarkCommand, LandmarkPair};

/// The file names a landmark pair is saved under (in a session folder or one the user picks).
pub const SOURCE_FILE: &str = "landmarks_source.vts";
pub const TARGET_FILE: &str = "landmarks_target.vts";

/// A vertex of a loaded shape as the file's own index.
fn file_index(shape: &Shape, vertex: usize) -> usize {
    shape.loaded.file_order.as_ref().map_or(vertex, |o| o.file_index(vertex))
}

/// The `.vts` texts of the pairs (file vertex indices, one per line, a comment naming the mesh).
pub(crate) fn vts_texts(source: &Shape, target: &Shape, pairs: &[LandmarkPair]) -> (String, String) {
    let text = |shape: &Shape, pick: &dyn Fn(&LandmarkPair) -> usize| -> String {
        let mut t = format!(
            "# {}: 0-based vertex indices of the file; line k matches line k of the other file\n",
            shape.loaded.path.display()
        );
        for p in pairs {
            t += &format!("{}\n", file_index(shape, pick(p)));
        }
        t
    };
    (text(source, &|p| p.source), text(target, &|p| p.target))
}

/// Write the pair of `.vts` files into `dir` (atomically, each).
pub(crate) fn write_vts(dir: &Path, texts: &(String, String)) -> Result<(), String> {
    std::fs::create_dir_all(dir).map_err(|e| format!("{}: {e}", dir.display()))?;
    for (name, text) in [(SOURCE_FILE, &texts.0), (TARGET_FILE, &texts.1)] {
        let path = dir.join(name);
        atomic_write(&path, |w| std::io::Write::write_all(w, text.as_bytes()))
            .map_err(|e| format!("{}: {e}", path.display()))?;
    }
    Ok(())
}

/// Read `dir`'s `.vts` pair onto the loaded shapes.
pub(crate) fn read_vts(dir: &Path, source: &Shape, target: &Shape) -> Result<Vec<LandmarkPair>, String> {
    read_vts_files(source, target, &dir.join(SOURCE_FILE), &dir.join(TARGET_FILE))
}

/// Read a `.vts` pair (the source's file first) onto the loaded shapes.
pub(crate) fn read_vts_files(
    source: &Shape,
    target: &Shape,
    source_file: &Path,
    target_file: &Path,
) -> Result<Vec<LandmarkPair>, String> {
    crate::pipeline::register::landmark_pairs(source, target, source_file, target_file)
        .map(|pairs| pairs.into_iter().map(|(source, target)| LandmarkPair { source, target }).collect())
        .map_err(|e| e.to_string())
}

impl Document {
    pub fn landmark_command(&mut self, c: LandmarkCommand) {
        match c {
            LandmarkCommand::SetPicking(on) => {
                self.landmark_picking = on;
                self.pending_landmark = None;
                if on {
                    self.info("landmarks: click a point on the source, then its match on the target");
                }
            }
            LandmarkCommand::Remove(k) => {
                if k < self.state.landmarks.len() {
                    self.state.landmarks.remove(k);
                }
            }
            LandmarkCommand::Clear => {
                self.state.landmarks.clear();
                self.pending_landmark = None;
            }
        }
    }

    /// A click while picking landmarks: a source vertex starts a pair, a target vertex ends it.
    pub fn landmark_click(&mut self, hit_source: Option<usize>, hit_target: Option<usize>) {
        match (self.pending_landmark, hit_source, hit_target) {
            (_, Some(i), _) => {
                self.pending_landmark = Some(i);
                self.info(format!(
                    "landmark {}: source vertex {i}; now click its match on the target",
                    self.state.landmarks.len() + 1
                ));
            }
            (Some(i), None, Some(j)) => {
                self.state.landmarks.push(LandmarkPair { source: i, target: j });
                self.pending_landmark = None;
                self.info(format!("landmark {}: source vertex {i} -> target vertex {j}", self.state.landmarks.len()));
            }
            (None, None, Some(_)) => self.info("landmarks: click the source first"),
            (_, None, None) => {}
        }
    }

    /// The session saver for the `.vts` pair (None without landmarks or shapes).
    pub(crate) fn landmark_saver(&self) -> Option<super::session::SessionSaver> {
        let (Some(s), Some(t)) = (&self.source, &self.target) else { return None };
        let pairs = self.valid_landmarks();
        if pairs.is_empty() {
            return None;
        }
        let texts = vts_texts(s, t, &pairs);
        Some(Box::new(move |ctx: &super::session::SaveContext| write_vts(ctx.dir, &texts).map(|()| None)))
    }
}

//! Sessions: a folder holding `session.json` (input paths and their SHA-256, alignment, every
//! stage's settings, stage outputs by relative path, the UI layout) and the stage outputs.
//!
//! The folder is also a registration run directory (`report.json` + `flow.safetensors`), so
//! `srif export SESSION_DIR` takes a morph out of a session as it does out of `srif register`.
//!
//! Reading is lenient: a field that does not parse falls back to its default and is reported,
//! a missing or corrupt stage file leaves that stage "not run" with a message, and an input
//! whose hash changed marks the stages trained on it stale. Nothing in a bad session panics.

use super::StudioState;
use crate::geometry::io::atomic_write;
use crate::geometry::transform::Alignment;
use crate::pipeline::flow::FlowSettings;
use crate::pipeline::flow::weights::FlowWeights;
use serde::{Deserialize, Serialize};
use sha2::Digest;
use std::path::{Path, PathBuf};

pub const SESSION_FORMAT: &str = "srif-session/1";
pub const SESSION_FILE: &str = "session.json";

/// An input as it was when the session was saved.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct InputRecord {
    pub path: PathBuf,
    pub sha256: String,
}

/// What the saved flow was trained from.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FlowRecord {
    /// Relative to the session folder.
    pub weights: String,
    pub config: String,
    pub settings: FlowSettings,
    pub alignment: Alignment,
    pub source_sha256: String,
    pub target_sha256: String,
    /// False when training was cancelled before the last step.
    pub finished: bool,
    /// The refined end state (stage 5), relative, in the target's original frame.
    #[serde(default)]
    pub refined: Option<String>,
}

/// The file's layout.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct SessionFile {
    pub format: String,
    pub saved_unix_seconds: u64,
    pub source: Option<InputRecord>,
    pub target: Option<InputRecord>,
    /// Paths, alignment, stage settings and the UI layout (view, camera, tab, timeline).
    pub state: StudioState,
    pub flow: Option<FlowRecord>,
    /// The views stage's images (relative folder), when they were rendered.
    pub views: Option<String>,
    /// The morph stage's folder (relative), when there is a morph. Absent in older sessions.
    #[serde(default)]
    pub morph: Option<String>,
}

/// SHA-256 of a file's bytes, hex.
pub fn file_sha256(path: &Path) -> Result<String, String> {
    let bytes = std::fs::read(path).map_err(|e| format!("{}: {e}", path.display()))?;
    Ok(sha2::Sha256::digest(&bytes).iter().map(|b| format!("{b:02x}")).collect())
}

/// What is saved besides the state: the trained flow and the transform back to the target's
/// original frame (for the run-directory `report.json`).
pub struct SessionOutputs<'a> {
    pub flow: Option<(&'a FlowWeights, FlowSettings, Alignment, bool)>,
    pub source_welded: bool,
    pub source_vertices: usize,
    pub original_from_aligned: glam::Affine3A,
    pub views: Option<(&'a crate::pipeline::views::ViewsResult, crate::pipeline::views::ShapeFrame, crate::pipeline::views::ShapeFrame)>,
    /// Stage 5: (refined end, the flow's end), normalised aligned frame, with the source's faces.
    pub refined: Option<(Vec<glam::Vec3>, Vec<glam::Vec3>, Vec<[u32; 3]>)>,
    /// Stage 2's frames (saved with the views' cameras.json beside them).
    pub morph: Option<&'a crate::pipeline::morph::MorphResult>,
}

/// Write a session folder. Stage files first, `session.json` last (atomically), so a crash
/// mid-save leaves the previous `session.json` pointing at complete files.
pub fn save_session(dir: &Path, state: &StudioState, outputs: &SessionOutputs<'_>) -> Result<SessionFile, String> {
    std::fs::create_dir_all(dir).map_err(|e| format!("{}: {e}", dir.display()))?;
    let record = |p: &Option<PathBuf>| -> Result<Option<InputRecord>, String> {
        p.as_ref().map(|p| Ok(InputRecord { path: std::path::absolute(p).unwrap_or_else(|_| p.clone()), sha256: file_sha256(p)? })).transpose()
    };
    let source = record(&state.source_path)?;
    let target = record(&state.target_path)?;
    let mut flow = None;
    if let (Some((w, settings, alignment, finished)), Some(s), Some(t)) = (outputs.flow, &source, &target) {
        w.save(&dir.join("flow.safetensors"), &dir.join("flow.json")).map_err(|e| e.to_string())?;
        flow = Some(FlowRecord {
            weights: "flow.safetensors".into(),
            config: "flow.json".into(),
            settings,
            alignment,
            source_sha256: s.sha256.clone(),
            target_sha256: t.sha256.clone(),
            finished,
            refined: None,
        });
        if let (Some((refined, flow_end, faces)), Some(rec)) = (&outputs.refined, flow.as_mut()) {
            // As `srif register` writes them, so `srif export` blends the refinement in too.
            use crate::geometry::io::{PlyEncoding, save_ply};
            let to_original = |p: &[glam::Vec3]| p.iter().map(|&q| outputs.original_from_aligned.transform_point3(q)).collect::<Vec<_>>();
            let mesh = |p: &[glam::Vec3]| crate::geometry::Mesh { positions: to_original(p), faces: faces.clone(), ..Default::default() };
            save_ply(&mesh(refined), &dir.join("registered.ply"), PlyEncoding::BinaryLittleEndian).map_err(|e| e.to_string())?;
            save_ply(&mesh(flow_end), &dir.join("flow_result.ply"), PlyEncoding::BinaryLittleEndian).map_err(|e| e.to_string())?;
            rec.refined = Some("registered.ply".into());
        }
        let rows = glam::Mat4::from(outputs.original_from_aligned).transpose().to_cols_array_2d();
        let report = serde_json::json!({
            "format": "srif-register/1",
            "written_by": "SRIF Studio session",
            "source": s.path,
            "target": t.path,
            "source_welded": outputs.source_welded,
            "source_vertices": outputs.source_vertices,
            "original_from_aligned": rows,
            "alignment": alignment,
            "settings": settings,
        });
        let text = serde_json::to_string_pretty(&report).map_err(|e| e.to_string())?;
        let path = dir.join("report.json");
        atomic_write(&path, |w| std::io::Write::write_all(w, text.as_bytes())).map_err(|e| format!("{}: {e}", path.display()))?;
    }
    let mut views = None;
    if let Some((result, sf, tf)) = &outputs.views {
        crate::pipeline::views::write_views(result, &dir.join("views"), sf, tf).map_err(|e| e.to_string())?;
        views = Some("views".to_string());
    }
    let mut morph = None;
    if let (Some(m), Some((result, sf, tf))) = (outputs.morph, &outputs.views) {
        let mdir = dir.join("morph");
        crate::pipeline::morph::write_morph(m, &mdir, None).map_err(|e| e.to_string())?;
        crate::pipeline::views::write_cameras_json(result, &mdir, sf, tf).map_err(|e| e.to_string())?;
        morph = Some("morph".to_string());
    }
    let file = SessionFile {
        format: SESSION_FORMAT.into(),
        saved_unix_seconds: std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_secs()),
        source,
        target,
        state: state.clone(),
        flow,
        views,
        morph,
    };
    let text = serde_json::to_string_pretty(&file).map_err(|e| e.to_string())?;
    let path = dir.join(SESSION_FILE);
    atomic_write(&path, |w| std::io::Write::write_all(w, text.as_bytes())).map_err(|e| format!("{}: {e}", path.display()))?;
    Ok(file)
}

/// A session as read back: what was valid, and what was not.
pub struct LoadedSession {
    pub dir: PathBuf,
    pub state: StudioState,
    pub flow: Option<(FlowWeights, FlowRecord)>,
    /// The refined end state in the target's original frame, when the session has one.
    pub refined: Option<Vec<glam::Vec3>>,
    /// The views stage's renders, when they were saved and the inputs are unchanged.
    pub views: Option<crate::pipeline::views::ViewsResult>,
    /// The morph stage's frames, when they were saved.
    pub morph: Option<crate::pipeline::morph::MorphResult>,
    /// Inputs whose file is missing or changed since saving (source, target).
    pub input_changed: [bool; 2],
    /// One line per thing that could not be restored.
    pub problems: Vec<String>,
}

/// Fields of `value` merged one by one into `T::default()`: a field that does not parse
/// keeps its default and is named in `problems`.
fn lenient<T: Serialize + serde::de::DeserializeOwned + Default>(value: &serde_json::Value, what: &str, problems: &mut Vec<String>) -> T {
    let Ok(serde_json::Value::Object(mut merged)) = serde_json::to_value(T::default()) else { return T::default() };
    let Some(fields) = value.as_object() else {
        problems.push(format!("{what}: not an object; defaults used"));
        return T::default();
    };
    for (k, v) in fields {
        let before = merged.insert(k.clone(), v.clone());
        if serde_json::from_value::<T>(serde_json::Value::Object(merged.clone())).is_err() {
            problems.push(format!("{what}.{k}: not valid; the default is used"));
            match before {
                Some(b) => merged.insert(k.clone(), b),
                None => merged.remove(k),
            };
        }
    }
    serde_json::from_value(serde_json::Value::Object(merged)).unwrap_or_default()
}

/// Read a session folder. Fails only when there is no readable `session.json` at all.
pub fn read_session(dir: &Path) -> Result<LoadedSession, String> {
    let path = dir.join(SESSION_FILE);
    let text = std::fs::read_to_string(&path).map_err(|e| format!("{}: not a session folder ({e})", dir.display()))?;
    let value: serde_json::Value = serde_json::from_str(&text).map_err(|e| format!("{}: corrupt session file: {e}", path.display()))?;
    let mut problems = Vec::new();
    if value["format"].as_str() != Some(SESSION_FORMAT) {
        problems.push(format!("format is {}, expected {SESSION_FORMAT}; reading what matches", value["format"]));
    }
    let mut state: StudioState = lenient(&value["state"], "state", &mut problems);
    let record = |key: &str| serde_json::from_value::<Option<InputRecord>>(value[key].clone()).ok().flatten();
    let mut input_changed = [false; 2];
    let mut current_hash = [None, None];
    for (k, (key, rec)) in [("source", record("source")), ("target", record("target"))].into_iter().enumerate() {
        let Some(rec) = rec else { continue };
        // The recorded absolute path wins over the state's (possibly relative) one.
        let p = rec.path.clone();
        match file_sha256(&p) {
            Ok(h) if h == rec.sha256 => current_hash[k] = Some(h),
            Ok(h) => {
                problems.push(format!("{key}: {} changed since the session was saved; stages trained on it are stale", p.display()));
                input_changed[k] = true;
                current_hash[k] = Some(h);
            }
            Err(e) => {
                problems.push(format!("{key}: {e}"));
                input_changed[k] = true;
            }
        }
        if k == 0 {
            state.source_path = Some(p);
        } else {
            state.target_path = Some(p);
        }
    }
    let flow = match serde_json::from_value::<Option<FlowRecord>>(value["flow"].clone()) {
        Ok(Some(rec)) => {
            let weights_path = dir.join(&rec.weights);
            match FlowWeights::load(&weights_path) {
                Ok(w) => Some((w, rec)),
                Err(e) => {
                    problems.push(format!("flow: {e}; the flow stage must be run again"));
                    None
                }
            }
        }
        Ok(None) => None,
        Err(e) => {
            problems.push(format!("flow: record not valid ({e}); the flow stage must be run again"));
            None
        }
    };
    let mut refined = None;
    if let Some(rel) = flow.as_ref().and_then(|(_, r)| r.refined.clone()) {
        let path = dir.join(&rel);
        match crate::geometry::io::load_mesh(&path, &crate::geometry::io::LoadOptions::default()) {
            Ok(m) => refined = Some(m.mesh.positions),
            Err(e) => problems.push(format!("refinement: {e}; stage 5 must be run again")),
        }
    }
    let mut views = None;
    if let Some(v) = value["views"].as_str() {
        match crate::pipeline::views::read_views(&dir.join(v)) {
            Ok((result, alignment)) => {
                // Renders of changed inputs, another alignment or other settings are not reused.
                if !input_changed.iter().any(|&c| c) && alignment == Some(state.alignment) && result.settings == state.views {
                    views = Some(result);
                }
            }
            Err(e) => problems.push(format!("views: {e}; the views are rendered again")),
        }
    }
    let mut morph = None;
    if let Some(m) = value["morph"].as_str() {
        match crate::pipeline::morph::read_morph(&dir.join(m)) {
            Ok(r) => morph = Some(r),
            Err(e) => problems.push(format!("morph: {e}; stage 2 must be run again")),
        }
    }
    Ok(LoadedSession { dir: dir.to_path_buf(), state, flow, refined, views, morph, input_changed, problems })
}

impl LoadedSession {
    /// Whether the saved flow still matches the inputs, alignment and settings it was trained on.
    pub fn flow_is_current(&self) -> bool {
        self.flow.as_ref().is_some_and(|(_, r)| {
            !self.input_changed.iter().any(|&c| c) && r.alignment == self.state.alignment && r.settings == self.state.flow && r.finished
        })
    }
}

// ---------------------------------------------------------------- the document's sessions

use super::document::Document;
use super::jobs::{JobRunner, completion};

impl Document {
    /// Save the session to `dir` on a worker (quiet: an autosave, no message on success).
    pub fn save_session(&mut self, jobs: &mut JobRunner<Document>, dir: PathBuf, quiet: bool) {
        if self.saving_session {
            return;
        }
        let state = self.state.clone();
        let flow = match (&self.flow.weights, self.flow.result_key) {
            (Some(w), Some(k)) if self.flow.running.is_none() => Some((w.clone(), k.settings, k.alignment, self.flow.finished)),
            _ => None,
        };
        let (source_welded, source_vertices) = self.source.as_ref().map_or((false, 0), |s| (s.loaded.report.was_welded(), s.normalized.mesh.vertex_count()));
        let original_from_aligned = self.target.as_ref().map_or(glam::Affine3A::IDENTITY, |t| t.original_from_aligned(&self.state.alignment));
        let views = super::stages::views::shape_frames(self);
        let morph = self.morph.result.clone();
        let refined = match (&self.flow.refined, &self.flow.cache, &self.source) {
            (Some((_, r)), Some(c), Some(s)) if self.flow.is_refined() => Some((r.to_vec(), c.sample(1.0), s.normalized.mesh.faces.clone())),
            _ => None,
        };
        self.saving_session = true;
        self.autosaved = Some((serde_json::to_string(&self.state).unwrap_or_default(), self.flow.result_generation() + (self.morph.generation << 32)));
        self.last_autosave = std::time::Instant::now();
        let started = self.spawn(jobs, if quiet { "Autosaving the session" } else { "Saving the session" }, move |_| {
            let outputs = SessionOutputs {
                flow: flow.as_ref().map(|(w, s, a, f)| (&**w, *s, *a, *f)),
                source_welded,
                source_vertices,
                original_from_aligned,
                views: views.as_ref().map(|(r, s, t)| (&**r, s.clone(), t.clone())),
                refined,
                morph: morph.as_deref(),
            };
            let result = save_session(&dir, &state, &outputs).map(|f| {
                format!("{} (flow {}, views {})", dir.display(), if f.flow.is_some() { "saved" } else { "none" }, if f.views.is_some() { "saved" } else { "none" })
            });
            completion(move |doc: &mut Document, _| {
                doc.saving_session = false;
                match result {
                    Ok(summary) => {
                        if !quiet {
                            doc.info(format!("session saved: {summary}"));
                        }
                        doc.session_dir = Some(dir);
                    }
                    Err(e) => doc.error(format!("session not saved: {e}")),
                }
            })
        });
        if started.is_none() {
            self.saving_session = false;
        }
    }

    /// Autosave every 10 s while a session folder is set and something changed (never while
    /// a stage that the session holds is running).
    pub fn autosave(&mut self, jobs: &mut JobRunner<Document>) {
        let Some(dir) = self.session_dir.clone() else { return };
        if self.last_autosave.elapsed() < std::time::Duration::from_secs(10) || self.flow.running.is_some() || self.refine.running.is_some() || self.morph.running.is_some() || self.saving_session {
            return;
        }
        let now = (serde_json::to_string(&self.state).unwrap_or_default(), self.flow.result_generation() + (self.morph.generation << 32));
        if self.autosaved.as_ref() != Some(&now) {
            self.save_session(jobs, dir, true);
        } else {
            self.last_autosave = std::time::Instant::now();
        }
    }

    /// Take what a session held: its state, its stage results (restored once the inputs are
    /// in), its folder for saving; what could not be restored becomes messages.
    pub fn adopt_session(&mut self, dir: PathBuf, ls: LoadedSession) {
        for p in &ls.problems {
            self.error(format!("session: {p}"));
        }
        self.state = ls.state.clone();
        self.restoring = Some(ls);
        self.info(format!("session {} opened", dir.display()));
        self.session_dir = Some(dir);
    }

    /// Open a session folder: its state, its inputs (loaded anew) and its stage results.
    pub fn open_session(&mut self, jobs: &mut JobRunner<Document>, dir: PathBuf) {
        match read_session(&dir) {
            Ok(ls) => {
                self.flow = Default::default();
                self.views = Default::default();
                self.refine = Default::default();
                self.morph = Default::default();
                self.shown_source = None;
                self.source = None;
                self.target = None;
                self.adopt_session(dir, ls);
                for role in [super::Role::Source, super::Role::Target] {
                    if let Some(p) = self.path_of(role).cloned() {
                        self.start_load(jobs, role, p);
                    }
                }
                self.autosaved = Some((serde_json::to_string(&self.state).unwrap_or_default(), 0));
            }
            Err(e) => self.error(e),
        }
    }

    /// Once both inputs are in, every stage takes its result from the session being restored:
    /// done if its key still matches, stale otherwise, not run if its files were missing.
    pub fn restore_when_ready(&mut self, jobs: &mut JobRunner<Document>) {
        if self.restoring.is_none() || self.source.is_none() || self.target.is_none() {
            return;
        }
        let Some(mut ls) = self.restoring.take() else { return };
        super::stages::views::restore_from_session(self, &mut ls);
        super::stages::morph::restore_from_session(self, &mut ls);
        super::stages::flow::restore_from_session(self, jobs, &mut ls);
    }
}

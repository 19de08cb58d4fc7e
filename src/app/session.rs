//! Sessions: a folder holding `session.json` (input paths and their SHA-256, alignment, every
//! stage's settings, stage outputs by relative path, the UI layout) and the stage outputs.
//!
//! The folder is also a registration run directory (`report.json` + `flow.safetensors`), so
//! `srif export SESSION_DIR` takes a morph out of a session as it does out of `srif register`.
//!
//! Reading is lenient: a field that does not parse falls back to its default and is reported,
//! a missing or corrupt stage file leaves that stage "not run" with a message, and an input
//! whose hash changed marks the stages trained on it stale. Nothing in a bad session panics.

use super::state::StudioState;
use crate::geometry::io::atomic_write;
use crate::geometry::transform::Alignment;
use crate::pipeline::flow::FlowSettings;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

pub(crate) const SESSION_FORMAT: &str = "srif-session/1";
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

/// The file's layout. Each stage keeps its record under its own key (`views`, `morph`, `flow`:
/// what sessions have always held there), written and read by the stage itself.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct SessionFile {
    pub format: String,
    pub saved_unix_seconds: u64,
    pub source: Option<InputRecord>,
    pub target: Option<InputRecord>,
    /// Paths, alignment, stage settings and the UI layout (view, camera, tab, timeline).
    pub state: StudioState,
    /// The folder's entries this save wrote (anything else in it is the user's and is kept).
    #[serde(default)]
    pub files: Vec<String>,
    /// Stage records by stage key.
    #[serde(flatten)]
    pub stages: serde_json::Map<String, serde_json::Value>,
}

/// SHA-256 of a file's bytes, hex.
pub fn file_sha256(path: &Path) -> Result<String, String> {
    let bytes = std::fs::read(path).map_err(|e| format!("{}: {e}", path.display()))?;
    Ok(sha256_hex(&bytes))
}

use crate::pipeline::run_folder::sha256_hex;

/// What a stage's saver sees: the folder and the inputs as recorded (path and hash).
pub struct SaveContext<'a> {
    pub dir: &'a Path,
    pub source: Option<&'a InputRecord>,
    pub target: Option<&'a InputRecord>,
}

/// A stage's part of a save, made on the UI thread from the document and run on the saving
/// worker: writes the stage's files into the folder and returns its record (key, JSON) for
/// `session.json`, or None when there is nothing to keep.
pub type SessionSaver =
    Box<dyn FnOnce(&SaveContext) -> Result<Option<(&'static str, serde_json::Value)>, String> + Send>;

/// Where a save writes before it swaps folders, and where the previous folder waits meanwhile.
const SAVING_SUFFIX: &str = "srif-saving";
const OLD_SUFFIX: &str = "srif-old";

fn sibling(dir: &Path, suffix: &str) -> Result<PathBuf, String> {
    let name = dir.file_name().ok_or_else(|| format!("{}: not a folder name a session can have", dir.display()))?;
    Ok(dir.with_file_name(format!("{}.{suffix}", name.to_string_lossy())))
}

fn io(path: &Path) -> impl Fn(std::io::Error) -> String + '_ {
    move |e| format!("{}: {e}", path.display())
}

/// Write a session folder so that a crash or `kill -9` at any moment leaves a complete session,
/// the previous one or the new one, never a mix. The new folder is written beside the old
/// (`NAME.srif-saving`, `session.json` last), then the two are swapped by renames (the old one
/// waits as `NAME.srif-old`); files in the old folder that the last save did not write (the
/// user's own) are moved into the new one before the old is removed. A save killed part-way is
/// finished or undone by the next read or save ([`recover_session_folder`]).
pub fn save_session(dir: &Path, state: &StudioState, savers: Vec<SessionSaver>) -> Result<SessionFile, String> {
    let dir = std::path::absolute(dir).map_err(io(dir))?;
    recover_session_folder(&dir)?;
    if dir.is_dir() && !dir.join(SESSION_FILE).is_file() && std::fs::read_dir(&dir).map_err(io(&dir))?.next().is_some()
    {
        return Err(format!(
            "{}: a folder with other files in it; save the session into an empty folder or a session folder",
            dir.display()
        ));
    }
    let saving = sibling(&dir, SAVING_SUFFIX)?;
    if saving.exists() {
        std::fs::remove_dir_all(&saving).map_err(io(&saving))?;
    }
    std::fs::create_dir_all(&saving).map_err(io(&saving))?;
    let written = write_session_into(&saving, state, savers);
    let file = match written {
        Ok(f) => f,
        Err(e) => {
            let _ = std::fs::remove_dir_all(&saving);
            return Err(e);
        }
    };
    if dir.exists() {
        let old = sibling(&dir, OLD_SUFFIX)?;
        std::fs::rename(&dir, &old).map_err(io(&dir))?;
        std::fs::rename(&saving, &dir).map_err(io(&dir))?;
        retire_old_folder(&old, &dir)?;
    } else {
        std::fs::rename(&saving, &dir).map_err(io(&dir))?;
    }
    Ok(file)
}

/// The stage files, then `session.json` listing them, into `dir`.
fn write_session_into(dir: &Path, state: &StudioState, savers: Vec<SessionSaver>) -> Result<SessionFile, String> {
    let record = |p: &Option<PathBuf>| -> Result<Option<InputRecord>, String> {
        p.as_ref()
            .map(|p| {
                Ok(InputRecord { path: std::path::absolute(p).unwrap_or_else(|_| p.clone()), sha256: file_sha256(p)? })
            })
            .transpose()
    };
    let source = record(&state.source_path)?;
    let target = record(&state.target_path)?;
    let ctx = SaveContext { dir, source: source.as_ref(), target: target.as_ref() };
    let mut stages = serde_json::Map::new();
    for saver in savers {
        if let Some((key, value)) = saver(&ctx)? {
            stages.insert(key.to_string(), value);
        }
    }
    let mut files: Vec<String> = std::fs::read_dir(dir)
        .map_err(io(dir))?
        .filter_map(|e| e.ok())
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .collect();
    files.sort();
    let file = SessionFile {
        format: SESSION_FORMAT.into(),
        saved_unix_seconds: std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_secs()),
        source,
        target,
        state: state.clone(),
        files,
        stages,
    };
    let text = serde_json::to_string_pretty(&file).map_err(|e| e.to_string())?;
    let path = dir.join(SESSION_FILE);
    atomic_write(&path, |w| std::io::Write::write_all(w, text.as_bytes())).map_err(io(&path))?;
    Ok(file)
}

/// Move the user's files (what the old save did not write) from the old folder into the new
/// one, then remove the old folder.
fn retire_old_folder(old: &Path, dir: &Path) -> Result<(), String> {
    let ours: Vec<String> = std::fs::read_to_string(old.join(SESSION_FILE))
        .ok()
        .and_then(|t| serde_json::from_str::<serde_json::Value>(&t).ok())
        .and_then(|v| serde_json::from_value(v["files"].clone()).ok())
        .unwrap_or_default();
    for entry in std::fs::read_dir(old).map_err(io(old))?.filter_map(|e| e.ok()) {
        let name = entry.file_name();
        let name_str = name.to_string_lossy();
        if name_str == SESSION_FILE || ours.iter().any(|o| *o == name_str) || dir.join(&name).exists() {
            continue;
        }
        std::fs::rename(entry.path(), dir.join(&name)).map_err(io(&entry.path()))?;
    }
    std::fs::remove_dir_all(old).map_err(io(old))
}

/// Finish or undo a save that was killed part-way: a folder whose swap did not happen gets the
/// complete one back (the new one when its `session.json` was written, else the old one), and
/// an old folder left after a swap hands back the user's files and goes.
fn recover_session_folder(dir: &Path) -> Result<(), String> {
    let dir = std::path::absolute(dir).map_err(io(dir))?;
    let (saving, old) = (sibling(&dir, SAVING_SUFFIX)?, sibling(&dir, OLD_SUFFIX)?);
    if !dir.exists() {
        if saving.join(SESSION_FILE).is_file() {
            std::fs::rename(&saving, &dir).map_err(io(&dir))?;
        } else if old.join(SESSION_FILE).is_file() {
            std::fs::rename(&old, &dir).map_err(io(&dir))?;
        }
    }
    if old.is_dir() && dir.join(SESSION_FILE).is_file() {
        retire_old_folder(&old, &dir)?;
    }
    Ok(())
}

/// Write a JSON file atomically (for the stages' savers).
pub fn write_json(path: &Path, value: &serde_json::Value) -> Result<(), String> {
    let text = serde_json::to_string_pretty(value).map_err(|e| e.to_string())?;
    atomic_write(path, |w| std::io::Write::write_all(w, text.as_bytes()))
        .map_err(|e| format!("{}: {e}", path.display()))
}

/// What the built-in stages keep in `session.json`, each under its own key: the folder their
/// files are in (views, morph, splats) or the flow's record. Read once, typed, when the session
/// is read; a stage added through the slot API reads its own key from [`LoadedSession::value`].
#[derive(Clone, Debug, Default, PartialEq)]
pub struct StageRecords {
    pub views: Option<String>,
    pub morph: Option<String>,
    pub splats: Option<String>,
    /// Err: a flow record that does not read, and why.
    pub flow: Option<Result<FlowRecord, String>>,
}

impl StageRecords {
    pub fn read(value: &serde_json::Value) -> StageRecords {
        let folder = |key: &str| value[key].as_str().map(str::to_string);
        StageRecords {
            views: folder("views"),
            morph: folder("morph"),
            splats: folder("splats"),
            flow: match serde_json::from_value::<Option<FlowRecord>>(value["flow"].clone()) {
                Ok(record) => record.map(Ok),
                Err(e) => Some(Err(format!("record not valid ({e})"))),
            },
        }
    }
}

/// A session as read back: its state, its raw file (each stage reads its own record from it
/// when it is restored), which inputs changed, and what could not be read.
pub struct LoadedSession {
    pub dir: PathBuf,
    pub state: StudioState,
    pub value: serde_json::Value,
    /// The built-in stages' records in it.
    pub records: StageRecords,
    /// Inputs whose file is missing or changed since saving (source, target).
    pub input_changed: [bool; 2],
    /// One line per thing that could not be restored.
    pub problems: Vec<String>,
    /// Read from a `srif run` folder: the app shows it but does not save into it (a save goes
    /// to a session folder the user picks).
    pub run_folder: bool,
    /// What the user should know but that restores fine (shown as information, not errors).
    pub notes: Vec<String>,
    /// A run folder's record of every stage's settings (its report's): what `srif run
    /// --resume` continues with, and the landmark files its flow used, read onto the shapes once
    /// they are in.
    pub run_stages: Option<crate::pipeline::stages::StageSettings>,
}

impl LoadedSession {
    /// Whether either input changed since saving.
    pub(crate) fn inputs_changed(&self) -> bool {
        self.input_changed.iter().any(|&c| c)
    }
}

/// Fields of `value` merged one by one into `T::default()`: a field that does not parse
/// keeps its default and is named in `problems`.
fn lenient<T: Serialize + serde::de::DeserializeOwned + Default>(
    value: &serde_json::Value,
    what: &str,
    problems: &mut Vec<String>,
) -> T {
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

use crate::pipeline::run_folder::is_run_folder;

/// A `srif run` folder read as a session: its inputs (checked against the hashes the run
/// recorded), the settings every stage ran with as the app's state, and a record for each
/// stage whose folder is complete (`stage.json` written last), so the app shows those stages
/// done and recomputes nothing. The stage folders are the ones a session holds (`views/`,
/// `morph/`, `splats/`), the flow's is `register/`.
fn read_run_folder(dir: &Path) -> Result<LoadedSession, String> {
    let report = crate::pipeline::run_folder::RunReport::read(dir)?;
    let (mut problems, mut notes) = (Vec::new(), Vec::new());
    let mut state = StudioState::default();
    let mut value = serde_json::json!({ "format": SESSION_FORMAT });
    let mut input_changed = [false; 2];
    let mut hashes = [String::new(), String::new()];
    for (k, role) in ["source", "target"].into_iter().enumerate() {
        let (p, recorded) = if k == 0 {
            (report.source.clone(), report.source_sha256.as_deref())
        } else {
            (report.target.clone(), report.target_sha256.as_deref())
        };
        match file_sha256(&p) {
            Ok(h) => {
                match recorded {
                    Some(r) if r == h => {}
                    Some(_) => {
                        problems.push(format!(
                            "{role}: {} changed since the run; stages made from it are stale",
                            p.display()
                        ));
                        input_changed[k] = true;
                    }
                    None => notes.push(format!(
                        "{role}: the run did not record its input's hash (made before runs did); taken as unchanged"
                    )),
                }
                hashes[k] = recorded.unwrap_or(&h).to_string();
            }
            Err(e) => {
                problems.push(format!("{role}: {e}"));
                input_changed[k] = true;
            }
        }
        value[role] = serde_json::json!({ "path": p, "sha256": hashes[k] });
        if k == 0 {
            state.source_path = Some(p);
        } else {
            state.target_path = Some(p);
        }
    }
    state.weld = report.weld;
    let settings = report.run_settings();
    state.views = settings.views;
    state.views_auto = false;
    state.splats = settings.splats;
    state.flow = settings.flow;
    state.morph.frames = settings.frames;
    // The flow's option the app has (its landmark files come back once the shapes are in).
    use crate::pipeline::stages::{recorded_stage, register::FlowAndRefine};
    if let Some(f) = recorded_stage::<FlowAndRefine>(&report.settings) {
        state.lift_landmarks = f.lift_landmarks;
    }
    // The splat stage's extraction and device are the run's too (its clouds were taken so).
    if let Some(s) = recorded_stage::<crate::pipeline::stages::splats::FitSplats>(&report.settings) {
        state.splat_extract = s.extract;
        state.splat_device = s.device;
    }
    let done = |stage: &str| crate::pipeline::run_folder::read_stage_record(&dir.join(stage)).is_some();
    if done("views") {
        value["views"] = "views".into();
        // The alignment the target was rendered with is the run's.
        let cameras = std::fs::read_to_string(dir.join("views").join("cameras.json"))
            .ok()
            .and_then(|t| serde_json::from_str::<serde_json::Value>(&t).ok());
        match cameras.and_then(|c| serde_json::from_value::<Alignment>(c["target"]["alignment"].clone()).ok()) {
            Some(a) => state.alignment = a,
            None => problems.push("views/cameras.json: no target alignment; the default is used".into()),
        }
    }
    if done("morph") {
        value["morph"] = "morph".into();
        let settings = match crate::pipeline::morph::MorphFile::read(&dir.join("morph")) {
            Ok(file) => {
                match file.morpher.as_str() {
                    "classical" => state.morph.classical = lenient(&file.settings, "morph settings", &mut problems),
                    "diffusion" => {
                        state.morph.morpher = super::state::MorpherChoice::Diffusion(lenient(
                            &file.settings,
                            "morph settings",
                            &mut problems,
                        ))
                    }
                    other => {
                        problems.push(format!("morph: made by {other:?}, which the app does not run; shown as it is"))
                    }
                }
                file.settings
            }
            Err(e) => {
                problems.push(format!("morph: {e}"));
                serde_json::Value::Null
            }
        };
        state.morph.multiview = if settings["multiview"].is_object() {
            lenient(&settings["multiview"], "morph multiview", &mut problems)
        } else {
            // Morphs made before the reconciliation existed had none.
            crate::pipeline::morph::consistency::MultiviewSettings::off()
        };
    }
    if done("splats") {
        value["splats"] = "splats".into();
    }
    if done("register") {
        let record = FlowRecord {
            weights: "register/flow.safetensors".into(),
            config: "register/flow.json".into(),
            settings: state.flow,
            alignment: state.alignment,
            source_sha256: hashes[0].clone(),
            target_sha256: hashes[1].clone(),
            finished: true,
            refined: dir.join("register").join("registered.ply").is_file().then(|| "register/registered.ply".into()),
        };
        value["flow"] = serde_json::to_value(record).map_err(|e| e.to_string())?;
    }
    let records = StageRecords::read(&value);
    Ok(LoadedSession {
        dir: dir.to_path_buf(),
        state,
        records,
        value,
        input_changed,
        problems,
        run_folder: true,
        notes,
        run_stages: Some(report.settings),
    })
}

/// Read a session folder, or a `srif run` folder as one ([`read_run_folder`]). Fails only
/// when there is no readable `session.json` (or run report) at all.
pub fn read_session(dir: &Path) -> Result<LoadedSession, String> {
    if !dir.join(SESSION_FILE).is_file() && is_run_folder(dir) {
        return read_run_folder(dir);
    }
    // A save killed part-way is finished or undone first (an error here leaves it as it is).
    if let Err(e) = recover_session_folder(dir) {
        log::warn!("recovering the session folder: {e}");
    }
    let path = dir.join(SESSION_FILE);
    let text = std::fs::read_to_string(&path).map_err(|e| format!("{}: not a session folder ({e})", dir.display()))?;
    let value: serde_json::Value =
        serde_json::from_str(&text).map_err(|e| format!("{}: corrupt session file: {e}", path.display()))?;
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
                problems.push(format!(
                    "{key}: {} changed since the session was saved; stages trained on it are stale",
                    p.display()
                ));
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
    Ok(LoadedSession {
        dir: dir.to_path_buf(),
        state,
        records: StageRecords::read(&value),
        value,
        input_changed,
        problems,
        run_folder: false,
        notes: Vec::new(),
        run_stages: None,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_built_in_stage_records_read_typed_and_a_broken_one_says_why() {
        let record = FlowRecord {
            weights: "flow.safetensors".into(),
            config: "flow.json".into(),
            settings: FlowSettings::default(),
            alignment: Alignment::default(),
            source_sha256: "a".into(),
            target_sha256: "b".into(),
            finished: true,
            refined: None,
        };
        let value = serde_json::json!({ "views": "views", "morph": "morph", "flow": record, "custom": 3 });
        let r = StageRecords::read(&value);
        assert_eq!((r.views.as_deref(), r.morph.as_deref(), r.splats.as_deref()), (Some("views"), Some("morph"), None));
        assert_eq!(r.flow, Some(Ok(record)));
        let broken = StageRecords::read(&serde_json::json!({ "views": 7, "flow": { "weights": 1 } }));
        assert_eq!(broken.views, None, "a folder that is not a string is no record");
        assert!(matches!(&broken.flow, Some(Err(e)) if e.contains("not valid")), "{:?}", broken.flow);
        assert_eq!(StageRecords::read(&serde_json::json!({})), StageRecords::default());
    }
}

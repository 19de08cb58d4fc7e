//! A run folder (`srif run --out DIR`): its `report.json` ([`RunReport`]), and what makes each
//! stage folder in it current: the stage's key ([`crate::pipeline::stages::FolderStage::key`]:
//! a SHA-256 over its inputs, its settings and the key of the stage before it) in the
//! `stage.json` written last into the folder. `srif run` and the app's session saves key their
//! folders the same way, so either can continue the other's folder without recomputing what is
//! current. [`runner`] runs the stages into it.

use crate::geometry::io::atomic_write;
use crate::pipeline::flow::FlowSettings;
use crate::pipeline::splats::train::SplatSettings;
use crate::pipeline::stages::morph::MorphViews;
use crate::pipeline::stages::register::FlowAndRefine;
use crate::pipeline::stages::registry::RUN_REGISTRY;
use crate::pipeline::stages::splats::FitSplats;
use crate::pipeline::stages::views::RenderViews;
use crate::pipeline::stages::{StageSettings, recorded_stage};
use crate::pipeline::views::ViewsSettings;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use std::path::{Path, PathBuf};

pub(crate) const STAGE_FORMAT: &str = "srif-stage/1";
pub(crate) const STAGE_FILE: &str = "stage.json";

pub mod runner;

/// SHA-256 of some bytes, hex (what run reports and sessions record of their inputs).
pub(crate) fn sha256_hex(bytes: &[u8]) -> String {
    Sha256::digest(bytes).iter().map(|b| format!("{b:02x}")).collect()
}

/// A stage folder's `stage.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct StageRecord {
    pub format: String,
    pub key: String,
    /// What the stage cost when it ran (0 for one an app session saved).
    #[serde(default)]
    pub seconds: f64,
}

/// The record of a complete stage folder, if it has one that reads.
pub fn read_stage_record(dir: &Path) -> Option<StageRecord> {
    serde_json::from_str(&std::fs::read_to_string(dir.join(STAGE_FILE)).ok()?).ok()
}

/// Write `dir/stage.json` (atomically; after everything else in the folder).
pub(crate) fn write_stage_record(dir: &Path, key: &str, seconds: f64) -> std::io::Result<()> {
    let record = StageRecord { format: STAGE_FORMAT.into(), key: key.into(), seconds };
    let text = serde_json::to_string_pretty(&record).map_err(std::io::Error::other)?;
    atomic_write(&dir.join(STAGE_FILE), |w| std::io::Write::write_all(w, text.as_bytes()))
}

/// The format of a run folder's `report.json`: its settings keyed by stage (`/1`, whose settings
/// named the four built-in stages' main ones, still reads).
pub(crate) const RUN_FORMAT: &str = "srif-run/2";
const RUN_FORMAT_1: &str = "srif-run/1";
/// A run folder's report file.
pub const RUN_REPORT: &str = "report.json";

/// The main settings of the built-in stages, what the app's presets set and its panels edit; a
/// run report records every stage's whole settings ([`RunReport::settings`]).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RunSettings {
    pub views: ViewsSettings,
    pub frames: usize,
    pub splats: SplatSettings,
    pub flow: FlowSettings,
}

impl Default for RunSettings {
    /// The one set of defaults of a whole run: the stage types' own (`RenderViews::default()`,
    /// ...), `srif run`'s and `srif eval --pipeline full`'s with no flags, the app's when it
    /// starts and `srif screenshot`'s. Sized for a laptop CPU (about ten minutes a pair on 2
    /// cores): 16 views at 256² instead of the paper's 512², 800 flow steps instead of 4000.
    fn default() -> Self {
        RunSettings {
            views: RenderViews::default().settings,
            frames: MorphViews::default().frames,
            splats: FitSplats::default().fit,
            flow: FlowAndRefine::default().flow,
        }
    }
}

impl RunSettings {
    /// These settings as the stages' records of a run report (`srif-run/1`'s settings read so):
    /// the other settings of each stage at the run's defaults.
    pub fn stage_settings(&self) -> StageSettings {
        use crate::pipeline::stages::FolderStage;
        let stages: [&dyn FolderStage; 4] = [
            &RenderViews { settings: self.views },
            &MorphViews { frames: self.frames, ..Default::default() },
            &FitSplats { fit: self.splats.clone(), ..Default::default() },
            &FlowAndRefine { flow: self.flow, ..Default::default() },
        ];
        stages.iter().map(|s| (s.info().id.to_string(), s.settings())).collect()
    }
    /// A quick look (the app's *Preview* preset): a third of the splat fit, a smaller flow on
    /// fewer points; a few minutes on 2 cores instead of about ten, coarser results.
    pub fn preview() -> Self {
        let base = RunSettings::default();
        let steps = 600;
        RunSettings {
            splats: SplatSettings { iterations: 2000, warmup: 300, gaussians: 8000, ..base.splats },
            flow: FlowSettings { steps, decay_every: steps / 2, points: 400, hidden: 64, ..base.flow },
            ..base
        }
    }
    /// The method's own scale (`srif run --full`): 512² views, a longer splat fit at 256², the
    /// paper's 4000 flow steps at the reference's width 512; hours on a laptop CPU.
    pub fn paper() -> Self {
        let base = RunSettings::default();
        let steps = 4000;
        RunSettings {
            views: ViewsSettings { size: 512, ..base.views },
            splats: SplatSettings { iterations: 20_000, size: 256, ..base.splats },
            flow: FlowSettings { steps, decay_every: steps / 2, hidden: 512, ..base.flow },
            ..base
        }
    }
}

/// A run folder's `report.json`: written when the run starts (no stages yet) and again when it
/// ends, so a run stopped part-way is still a folder the app opens.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RunReport {
    pub format: String,
    /// Absolute paths of the inputs (reports before this were as given on the command line).
    pub source: PathBuf,
    pub target: PathBuf,
    /// SHA-256 of the inputs' bytes when the run started (absent in older reports).
    #[serde(default)]
    pub source_sha256: Option<String>,
    #[serde(default)]
    pub target_sha256: Option<String>,
    #[serde(default = "weld_default")]
    pub weld: bool,
    #[serde(default)]
    pub full_settings: bool,
    /// Each stage's settings under its id ([`crate::pipeline::stages::FolderStage::settings`]).
    pub settings: StageSettings,
    /// What became of each stage, in pipeline order.
    #[serde(default)]
    pub stages: Vec<StageOutcome>,
    /// False while the run is under way (or was stopped); reports before this: finished.
    #[serde(default = "weld_default")]
    pub finished: bool,
    #[serde(default)]
    pub seconds: Option<f64>,
    #[serde(default)]
    pub result: Option<PathBuf>,
}

/// Whether a stage of a run ran or was kept.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum StageRun {
    Ran,
    /// Its folder was current.
    Skipped,
}

/// What happened to one stage of a run (the run report's `stages`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct StageOutcome {
    /// The stage's id.
    pub stage: String,
    pub folder: PathBuf,
    pub status: StageRun,
    /// Why a stage that had a folder ran again.
    #[serde(default)]
    pub reason: Option<String>,
    #[serde(default)]
    pub seconds: f64,
    /// What the stage reports of its result (each stage its own).
    #[serde(default)]
    pub figures: serde_json::Value,
}

fn weld_default() -> bool {
    true
}

impl RunReport {
    /// Read `dir/report.json` (`srif-run/1`'s settings read as the stages they were); malformed,
    /// of another format or with a stage's settings that do not read: refused with the file's
    /// name.
    pub fn read(dir: &Path) -> Result<RunReport, String> {
        let path = dir.join(RUN_REPORT);
        let text = std::fs::read_to_string(&path).map_err(|e| format!("{}: not a run folder ({e})", dir.display()))?;
        let bad = |e: String| format!("{}: not a run report: {e}", path.display());
        let mut value: serde_json::Value = serde_json::from_str(&text).map_err(|e| bad(e.to_string()))?;
        match value["format"].as_str() {
            Some(RUN_FORMAT) => {}
            Some(RUN_FORMAT_1) => {
                let old: RunSettings =
                    serde_json::from_value(value["settings"].take()).map_err(|e| bad(format!("settings: {e}")))?;
                value["settings"] = serde_json::to_value(old.stage_settings()).map_err(|e| bad(e.to_string()))?;
            }
            other => {
                return Err(format!("{}: format is {other:?}, expected {RUN_FORMAT}", path.display()));
            }
        }
        let report: RunReport = serde_json::from_value(value).map_err(|e| bad(e.to_string()))?;
        // Every stage's record must be that stage's settings (a stage this build does not know
        // is kept as it is).
        for entry in RUN_REGISTRY {
            (entry.from_settings)(report.settings.get(entry.info.id)).map_err(bad)?;
        }
        Ok(report)
    }
    /// The built-in stages' main settings as the report recorded them (a stage not recorded:
    /// the run's defaults).
    pub fn run_settings(&self) -> RunSettings {
        // `read` has checked each record.
        let s = &self.settings;
        RunSettings {
            views: recorded_stage::<RenderViews>(s).unwrap_or_default().settings,
            frames: recorded_stage::<MorphViews>(s).unwrap_or_default().frames,
            splats: recorded_stage::<FitSplats>(s).unwrap_or_default().fit,
            flow: recorded_stage::<FlowAndRefine>(s).unwrap_or_default().flow,
        }
    }
    /// Write `dir/report.json` atomically.
    pub fn write(&self, dir: &Path) -> std::io::Result<PathBuf> {
        let path = dir.join(RUN_REPORT);
        let text = serde_json::to_string_pretty(self).map_err(std::io::Error::other)?;
        atomic_write(&path, |w| std::io::Write::write_all(w, text.as_bytes()))?;
        Ok(path)
    }
    /// The figures a stage reported, by its name.
    pub fn figures(&self, stage: &str) -> Option<&serde_json::Value> {
        self.stages.iter().find(|s| s.stage == stage).map(|s| &s.figures)
    }
}

/// Whether `dir` is a run folder (its report reads as one).
pub(crate) fn is_run_folder(dir: &Path) -> bool {
    RunReport::read(dir).is_ok()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A report `srif run` wrote before its settings were keyed by stage still reads: its
    /// settings become the four stages' records, the rest of each at the run's defaults.
    #[test]
    fn a_run_report_of_format_1_reads_as_its_stages() {
        let dir = std::env::temp_dir().join(format!("srif-run-report-1-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("a folder");
        let mut old = RunSettings::default();
        old.flow.steps = 12;
        old.frames = 4;
        let text = serde_json::json!({
            "format": "srif-run/1", "source": "/a.obj", "target": "/b.obj", "settings": old, "stages": [],
        });
        std::fs::write(dir.join(RUN_REPORT), text.to_string()).expect("write");
        let report = RunReport::read(&dir).expect("a /1 report reads");
        assert_eq!(report.run_settings(), old);
        assert_eq!(report.settings["morph"]["morpher"]["morpher"], "classical");
        assert_eq!(report.settings.keys().collect::<Vec<_>>(), ["flow", "morph", "splats", "views"]);
        // A stage's record that is not its settings is refused with the file's name.
        let broken = serde_json::json!({
            "format": RUN_FORMAT, "source": "/a.obj", "target": "/b.obj", "settings": { "flow": { "flow": 3 } },
        });
        std::fs::write(dir.join(RUN_REPORT), broken.to_string()).expect("write");
        let err = RunReport::read(&dir).expect_err("refused");
        assert!(err.contains("report.json") && err.contains("stage flow"), "{err}");
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn the_presets_differ_from_the_default_only_in_their_sizes() {
        let d = RunSettings::default();
        let paper = RunSettings::paper();
        assert_eq!((paper.views.size, paper.flow.steps, paper.flow.hidden), (512, 4000, 512));
        assert_eq!(ViewsSettings { size: d.views.size, ..paper.views }, d.views);
        let preview = RunSettings::preview();
        assert_eq!(preview.views, d.views);
        assert!(preview.flow.steps < d.flow.steps && preview.splats.iterations < d.splats.iterations);
        for run in [&d, &paper, &preview] {
            assert_eq!(run.flow.decay_every, run.flow.steps / 2);
        }
    }
}

//! `srif status DIR`: each stage's status, key and figures, for a `srif run` folder or an app
//! session folder.

use anyhow::Result;
use srif_studio::pipeline::run_folder::{RunReport, read_stage_record};
use srif_studio::pipeline::stages::registry::RUN_REGISTRY;
use std::path::PathBuf;

/// A key as `srif status` shows it: its first 12 hex digits.
fn short_key(key: &str) -> &str {
    &key[..key.len().min(12)]
}

#[derive(clap::Args)]
pub struct StatusArgs {
    /// A `srif run` folder or an app session folder.
    pub dir: PathBuf,
}

/// `srif status DIR`: each stage's status, key and figures, for a run folder or a session.
pub fn status(args: StatusArgs) -> Result<()> {
    let dir = &args.dir;
    anyhow::ensure!(dir.is_dir(), "{}: not a folder", dir.display());
    if dir.join(srif_studio::app::session::SESSION_FILE).is_file() {
        // The app's reader (lenient: what does not parse is named and skipped).
        let session = srif_studio::app::session::read_session(dir).map_err(anyhow::Error::msg)?;
        println!("{}: app session ({})", dir.display(), session.value["format"].as_str().unwrap_or("?"));
        for (role, path) in [("source", &session.state.source_path), ("target", &session.state.target_path)] {
            println!("  {role}: {}", path.as_ref().map_or("-".to_string(), |p| p.display().to_string()));
        }
        for p in &session.problems {
            println!("  ! {p}");
        }
        for stage in RUN_REGISTRY.map(|s| s.info.id) {
            let saved = !session.value[stage].is_null();
            // The keys `srif run --resume` continues from (the app writes them for current stages).
            let key = read_stage_record(&dir.join(stage)).map(|r| format!("  key {}", short_key(&r.key)));
            println!("  {stage:<7} {}{}", if saved { "saved" } else { "not saved" }, key.unwrap_or_default());
        }
        // The refinement is saved with the flow's record (its refined end state).
        let refined = matches!(&session.records.flow, Some(Ok(f)) if f.refined.is_some());
        println!("  {:<7} {}", "refine", if refined { "saved (with the flow)" } else { "not saved" });
        if !session.state.landmarks.is_empty() {
            println!("  landmarks: {} pairs", session.state.landmarks.len());
        }
        return Ok(());
    }
    let report = RunReport::read(dir).ok();
    let figures = |name: &str| -> Option<serde_json::Value> { report.as_ref()?.figures(name).cloned() };
    println!("{}: srif run folder", dir.display());
    for stage in RUN_REGISTRY.map(|s| s.info) {
        let (name, stage_dir) = (stage.id, dir.join(stage.folder));
        let record = read_stage_record(&stage_dir);
        let mut figures = figures(name);
        // The refinement runs in the flow's folder; its figures get a line of their own.
        let refinement =
            figures.as_mut().and_then(|f| f.as_object_mut()?.remove("refinement")).filter(|r| !r.is_null());
        let line = match (&record, stage_dir.is_dir()) {
            (Some(r), _) => format!(
                "done     key {}  {:.1} s{}",
                short_key(&r.key),
                r.seconds,
                figures.map_or(String::new(), |f| format!("  {f}"))
            ),
            (None, true) => "incomplete (no stage.json: `srif run` redoes it)".to_string(),
            (None, false) => "not run".to_string(),
        };
        println!("  {name:<7} {line}");
        if stage.id == srif_studio::pipeline::stages::FLOW.id {
            let refine = srif_studio::pipeline::stages::REFINE.id;
            match (&record, refinement) {
                (Some(_), Some(r)) => println!("  {refine:<7} done     (with the flow)  {r}"),
                _ => println!("  {refine:<7} not run"),
            }
        }
    }
    Ok(())
}

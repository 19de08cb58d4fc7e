//! What makes a stage folder current: the key of each stage (a SHA-256 over its inputs, its
//! settings and the key of the stage before it) and the `stage.json` that records it, written
//! last into the folder. `srif run` and the app's session saves key their folders the same
//! way, so either can continue the other's folder without recomputing what is current.

use crate::geometry::io::atomic_write;
use crate::geometry::transform::Alignment;
use crate::pipeline::flow::FlowSettings;
use crate::pipeline::morph::consistency::MultiviewSettings;
use crate::pipeline::refine::RefineSettings;
use crate::pipeline::splats::extract::ExtractSettings;
use crate::pipeline::splats::train::SplatSettings;
use crate::pipeline::views::ViewsSettings;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use std::path::Path;

pub const STAGE_FORMAT: &str = "srif-stage/1";
pub const STAGE_FILE: &str = "stage.json";

/// SHA-256 over length-prefixed parts, hex.
pub fn key_of(parts: &[&[u8]]) -> String {
    let mut h = Sha256::new();
    for p in parts {
        h.update((p.len() as u64).to_le_bytes());
        h.update(p);
    }
    format!("{:x}", h.finalize())
}

fn json_bytes<T: Serialize>(v: &T) -> Vec<u8> {
    serde_json::to_vec(v).unwrap_or_default()
}

/// Stage 1: both input files' bytes, the target's alignment, welding and the views' settings.
pub fn views_key(source: &[u8], target: &[u8], alignment: &Alignment, weld: bool, views: &ViewsSettings) -> String {
    key_of(&[b"views", source, target, &json_bytes(alignment), &[u8::from(weld)], &json_bytes(views)])
}

/// Stage 2: the views' key, the frame count, what the morpher ran with (its `settings()`) and
/// the multi-view reconciliation.
pub fn morph_key(
    views_key: &str,
    frames: usize,
    morpher_settings: &serde_json::Value,
    multiview: &MultiviewSettings,
) -> String {
    key_of(&[
        b"morph",
        views_key.as_bytes(),
        &frames.to_le_bytes(),
        &json_bytes(morpher_settings),
        &json_bytes(multiview),
    ])
}

/// Stage 3: the morph's key, the fit's and the extraction's settings.
pub fn splats_key(morph_key: &str, splats: &SplatSettings, extract: &ExtractSettings) -> String {
    key_of(&[b"splats", morph_key.as_bytes(), &json_bytes(splats), &json_bytes(extract)])
}

/// Stages 4-5 as `srif run` runs them (`register/`): the splats' key, the flow's and the
/// refinement's settings, the user's landmark files' bytes and the warp-landmark settings.
pub fn register_key(
    splats_key: &str,
    flow: &FlowSettings,
    refine: &RefineSettings,
    landmark_bytes: &[u8],
    warp_landmarks: usize,
    warp_min_iou: f32,
) -> String {
    key_of(&[
        b"register",
        splats_key.as_bytes(),
        &json_bytes(flow),
        &json_bytes(refine),
        landmark_bytes,
        &warp_landmarks.to_le_bytes(),
        &warp_min_iou.to_le_bytes(),
    ])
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
pub fn write_stage_record(dir: &Path, key: &str, seconds: f64) -> std::io::Result<()> {
    let record = StageRecord { format: STAGE_FORMAT.into(), key: key.into(), seconds };
    let text = serde_json::to_string_pretty(&record).map_err(std::io::Error::other)?;
    atomic_write(&dir.join(STAGE_FILE), |w| std::io::Write::write_all(w, text.as_bytes()))
}

//! Stage 1 in a run folder: both shapes rendered from the views' cameras into `views/`.

use super::{FolderStage, Progress, RunInputs, StageInfo, VIEWS, json_bytes, key_of, recorded, text};
use crate::geometry::Mesh;
use crate::geometry::transform::Alignment;
use crate::pipeline::views::{ViewsResult, ViewsSettings, read_views, render_and_write_views, render_views};
use crate::render::GpuContext;
use std::path::Path;
use std::sync::atomic::AtomicBool;

/// The views stage with its settings.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default)]
pub struct RenderViews {
    pub settings: ViewsSettings,
}

impl Default for RenderViews {
    /// A run's views: 16 at 256² (the paper renders 512²; `RunSettings::paper`), otherwise the
    /// views' own defaults.
    fn default() -> Self {
        RenderViews { settings: ViewsSettings { size: 256, ..Default::default() } }
    }
}

/// The views' key: both input files' bytes, the target's alignment, welding and the settings.
fn views_key(source: &[u8], target: &[u8], alignment: &Alignment, weld: bool, views: &ViewsSettings) -> String {
    key_of(&[b"views", source, target, &json_bytes(alignment), &[u8::from(weld)], &json_bytes(views)])
}

impl RenderViews {
    /// Stage 1's work on shapes in memory (the source normalised, the target aligned): what the
    /// app's views slot runs on its own device. [`FolderStage::run`] renders the same way
    /// through `render_and_write_views`, which reads the shapes from the run's files first and
    /// writes the folder after.
    pub fn render(
        &self,
        gpu: &GpuContext,
        source: &Mesh,
        target: &Mesh,
        progress: &mut dyn FnMut(usize, usize),
        cancel: &AtomicBool,
    ) -> Result<ViewsResult, String> {
        render_views(gpu, source, target, &self.settings, progress, cancel).map_err(text)
    }

    /// Stage 1's work on the run's files into `dir` (a run folder's `views/`, or `srif render
    /// --out`): the shapes read as `inputs` says (welded, the target aligned), rendered as
    /// [`RenderViews::render`] renders them, and written.
    pub fn render_into(
        &self,
        gpu: &GpuContext,
        inputs: &RunInputs,
        dir: &Path,
        progress: &mut dyn FnMut(usize, usize),
        cancel: &AtomicBool,
    ) -> Result<ViewsResult, String> {
        render_and_write_views(
            gpu,
            &inputs.source,
            &inputs.target,
            dir,
            &self.settings,
            inputs.alignment,
            inputs.weld,
            progress,
            cancel,
        )
        .map_err(text)
    }
}

fn figures(views: usize, size: u32) -> serde_json::Value {
    serde_json::json!({ "views": views, "size": size })
}

impl FolderStage for RenderViews {
    fn info(&self) -> StageInfo {
        VIEWS
    }
    fn settings(&self) -> serde_json::Value {
        recorded(self)
    }
    fn key(&self, inputs: &RunInputs, _before: &str) -> Result<String, String> {
        Ok(views_key(&inputs.source_bytes, &inputs.target_bytes, &inputs.alignment, inputs.weld, &self.settings))
    }
    fn read_back(&self, _inputs: &RunInputs, dir: &Path) -> Result<serde_json::Value, String> {
        let (v, _) = read_views(dir).map_err(text)?;
        Ok(figures(v.cameras.len(), v.settings.size))
    }
    fn run(
        &self,
        inputs: &RunInputs,
        dir: &Path,
        progress: Progress,
        cancel: &AtomicBool,
    ) -> Result<serde_json::Value, String> {
        let ctx = GpuContext::headless().map_err(text)?;
        // A source and a target image per view.
        let total = 2 * self.settings.views as u64;
        let result = self.render_into(
            &ctx,
            inputs,
            dir,
            &mut |done, _| progress(super::Advance { unit: "images", done: done as u64, total, message: None }),
            cancel,
        )?;
        Ok(figures(result.cameras.len(), self.settings.size))
    }
}

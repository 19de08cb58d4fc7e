//! Stage 1 in the app: the K source and target renders, re-rendered in the background when
//! the inputs, the alignment or the settings change (debounced), with the camera frustums for
//! the 3D view.

use crate::app::document::Document;
use crate::app::jobs::JobEnd;
use crate::app::jobs::JobRunner;
use crate::app::session::{LoadedSession, SessionSaver};
use crate::app::stage::{Accepted, Stage, StageSlot, StageWork, start_stage};
use crate::geometry::Mesh;
use crate::geometry::transform::Alignment;
use crate::pipeline::stages;
use crate::pipeline::stages::views::RenderViews;
use crate::pipeline::views::{ShapeFrame, ViewCamera, ViewsResult, ViewsSettings, read_views};
use crate::render::GpuContext;
use glam::Vec3;
use std::sync::Arc;
use std::sync::mpsc::Sender;
use std::time::{Duration, Instant};

/// What a views result was rendered from; a result whose key differs from the current one is stale.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ViewsKey {
    pub source_generation: u64,
    pub target_generation: u64,
    pub alignment: Alignment,
    pub settings: ViewsSettings,
}

impl ViewsKey {
    /// The library's views stage with the settings this key holds: what the slot runs, and what
    /// keys the session's `views/` folder as `srif run` keys its own.
    pub fn stage(&self) -> RenderViews {
        RenderViews { settings: self.settings }
    }
}

/// Wait this long after the last change before re-rendering (dragging a slider changes the
/// alignment every frame).
const DEBOUNCE: Duration = Duration::from_millis(400);

/// The views stage's results.
pub struct ViewsStage {
    pub result: Option<Arc<ViewsResult>>,
    /// Bumped with every new result (thumbnails and frustums follow it).
    pub generation: u64,
    pending: Option<(ViewsKey, Instant)>,
}

impl Default for ViewsStage {
    fn default() -> Self {
        ViewsStage { result: None, generation: 1, pending: None }
    }
}

/// What the stage wants done this frame.
pub enum ViewsAction {
    None,
    Start,
    CancelRunning(u64),
}

impl ViewsStage {
    /// Decide whether to start, cancel or wait. `auto` re-renders on changes; `force` now.
    pub fn plan(
        &mut self,
        current: Option<ViewsKey>,
        running: Option<(u64, ViewsKey)>,
        result_key: Option<ViewsKey>,
        auto: bool,
        force: bool,
        now: Instant,
    ) -> ViewsAction {
        let Some(current) = current else { return ViewsAction::None };
        if let Some((id, key)) = running {
            // An outdated job is cancelled; its replacement starts once it has stopped.
            return if key != current && (auto || force) { ViewsAction::CancelRunning(id) } else { ViewsAction::None };
        }
        if force {
            self.pending = None;
            return ViewsAction::Start;
        }
        if !auto || result_key == Some(current) {
            self.pending = None;
            return ViewsAction::None;
        }
        match self.pending {
            Some((key, since)) if key == current => {
                if now.duration_since(since) >= DEBOUNCE {
                    self.pending = None;
                    ViewsAction::Start
                } else {
                    ViewsAction::None
                }
            }
            _ => {
                self.pending = Some((current, now));
                ViewsAction::None
            }
        }
    }

    pub(crate) fn is_waiting(&self) -> bool {
        self.pending.is_some()
    }

    pub fn cameras(&self) -> &[ViewCamera] {
        self.result.as_ref().map_or(&[], |r| &r.cameras)
    }

    fn take(&mut self, result: ViewsResult) {
        self.result = Some(Arc::new(result));
        self.generation += 1;
    }
}

impl Stage for ViewsStage {
    type Host = Document;
    type Key = ViewsKey;
    type Output = ViewsResult;
    type Message = ();
    type Progress = ();
    const ID: &'static str = stages::VIEWS.id;
    const LABEL: &'static str = stages::VIEWS.label;

    fn job_label(key: &ViewsKey) -> String {
        format!("Rendering {} views", key.settings.views)
    }

    fn current_key(doc: &Document) -> Option<ViewsKey> {
        let (s, t) = (doc.source.as_ref()?, doc.target.as_ref()?);
        Some(ViewsKey {
            source_generation: s.generation,
            target_generation: t.generation,
            alignment: doc.state.alignment,
            settings: doc.state.views,
        })
    }

    /// Renders now, whatever the debounce says (the automatic re-render is planned each frame
    /// by [`update_views`]).
    fn run_now(doc: &mut Document, jobs: &mut JobRunner<Document>) -> Result<(), String> {
        update_views(doc, jobs, true);
        Ok(())
    }

    fn is_waiting(slot: &StageSlot<Self>) -> bool {
        slot.data.is_waiting()
    }

    fn prepare(doc: &Document, key: &ViewsKey, _events: Sender<()>) -> Result<StageWork<Self>, String> {
        let (Some(s), Some(t)) = (&doc.source, &doc.target) else {
            return Err("views need a source and a target".into());
        };
        let source = s.normalized.mesh.clone();
        let target = t.aligned(&key.alignment);
        let gpu = doc.gpu.clone();
        let stage = key.stage();
        Ok(Box::new(move |ctl| {
            // The app's device, unless it was lost: then a new one of our own.
            let gpu = match gpu {
                Some(g) => g.working_or_new().map_err(|e| e.to_string())?,
                None => GpuContext::headless().map_err(|e| e.to_string())?,
            };
            stage.render(
                &gpu,
                &source,
                &target,
                &mut |done, total| ctl.set_progress(done as f32 / total as f32),
                ctl.cancel_flag(),
            )
        }))
    }

    /// `views/`: the stage directory as `srif render` writes it; record "views" (the folder).
    fn session_save(doc: &Document) -> Option<SessionSaver> {
        let (result, sf, tf) = shape_frames(doc)?;
        Some(Box::new(move |ctx| {
            crate::pipeline::views::write_views(&result, &ctx.dir.join("views"), &sf, &tf)
                .map_err(|e| e.to_string())?;
            Ok(Some(("views", serde_json::json!("views"))))
        }))
    }

    /// Renders of changed inputs, another alignment or other settings are not reused: the
    /// views are rendered again instead.
    fn session_restore(doc: &mut Document, _jobs: &mut JobRunner<Document>, session: &LoadedSession) {
        let Some(rel) = session.records.views.as_deref() else { return };
        let Some(key) = ViewsStage::current_key(doc) else { return };
        match read_views(&session.dir.join(rel)) {
            Ok((result, alignment)) => {
                if !session.inputs_changed()
                    && alignment == Some(doc.state.alignment)
                    && result.settings == doc.state.views
                    && let Some(views) = doc.slot_mut::<ViewsStage>()
                {
                    views.data.take(result);
                    views.restore(key, true);
                    doc.info("views restored from the session");
                }
            }
            Err(e) => doc.error(format!("session: views: {e}; the views are rendered again")),
        }
    }

    fn accept(doc: &mut Document, _key: &ViewsKey, output: ViewsResult, end: &JobEnd) -> Accepted {
        // A cancelled render is outdated (its replacement starts next frame): nothing to say.
        if end.cancelled {
            return Accepted::Discarded;
        }
        let n = output.cameras.len();
        let Some(views) = doc.slot_mut::<ViewsStage>() else { return Accepted::Discarded };
        views.data.take(output);
        doc.info(format!("rendered {n} views of both shapes"));
        Accepted::Complete
    }
}

/// The frames the views are written with (the target's alignment as rendered).
pub(crate) fn shape_frames(doc: &Document) -> Option<(Arc<ViewsResult>, ShapeFrame, ShapeFrame)> {
    let views = doc.slot::<ViewsStage>()?;
    let (result, s, t) = (views.result.clone()?, doc.source.as_ref()?, doc.target.as_ref()?);
    let alignment = views.result_key.map(|k| k.alignment).unwrap_or(doc.state.alignment);
    Some((result, ShapeFrame::of(s, None), ShapeFrame::of(t, Some(alignment))))
}

/// Start, cancel or wait for the background views render (`force`: render now).
pub fn update_views(doc: &mut Document, jobs: &mut JobRunner<Document>, force: bool) {
    let key = ViewsStage::current_key(doc);
    let auto = doc.state.views_auto;
    let Some(views) = doc.slot_mut::<ViewsStage>() else { return };
    let (running, result_key) = (views.running, views.result_key);
    match views.data.plan(key, running, result_key, auto, force, Instant::now()) {
        ViewsAction::None => {}
        ViewsAction::CancelRunning(id) => jobs.cancel(id),
        ViewsAction::Start => {
            if let Err(e) = start_stage::<ViewsStage>(doc, jobs) {
                doc.error(e);
            }
        }
    }
}

/// The cameras of the last render (none before one).
pub fn cameras(doc: &Document) -> &[ViewCamera] {
    doc.slot::<ViewsStage>().map_or(&[], |v| v.cameras())
}

/// Put the 3D camera where view `v` of the last render was.
pub(crate) fn go_to_view(doc: &mut Document, v: usize) {
    let Some(cam) = cameras(doc).get(v).copied() else { return };
    let r = cam.eye.length();
    let c = &mut doc.state.camera;
    c.target = Vec3::ZERO;
    c.distance = r;
    c.pitch = (cam.eye.y / r).clamp(-1.0, 1.0).asin();
    c.yaw = cam.eye.x.atan2(cam.eye.z);
    c.fov_y_deg = cam.fov_y_deg;
}

/// A mesh of small pyramids, one per camera (apex at the eye), for drawing the camera set in
/// the 3D viewport. The selected one is yellow.
pub(crate) fn frustum_mesh(cameras: &[ViewCamera], selected: Option<usize>) -> Mesh {
    let mut m = Mesh { name: "cameras".into(), ..Default::default() };
    let mut colors = Vec::new();
    let length = 0.6f32;
    for (i, cam) in cameras.iter().enumerate() {
        let world = cam.world_from_camera_gl();
        let (right, up, forward) = (world.x_axis.truncate(), world.y_axis.truncate(), -world.z_axis.truncate());
        let half_h = length * (0.5 * cam.fov_y_deg.to_radians()).tan();
        let half_w = half_h * cam.width as f32 / cam.height as f32;
        let base = cam.eye + forward * length;
        let base_index = m.positions.len() as u32;
        m.positions.push(cam.eye);
        for (sx, sy) in [(-1.0, -1.0), (1.0, -1.0), (1.0, 1.0), (-1.0, 1.0)] {
            m.positions.push(base + right * (sx * half_w) + up * (sy * half_h));
        }
        for k in 0..4u32 {
            m.faces.push([base_index, base_index + 1 + k, base_index + 1 + (k + 1) % 4]);
        }
        m.faces.push([base_index + 1, base_index + 2, base_index + 3]);
        m.faces.push([base_index + 1, base_index + 3, base_index + 4]);
        let c = if selected == Some(i) { [1.0, 0.85, 0.2] } else { [0.75, 0.78, 0.85] };
        colors.extend(std::iter::repeat_n(c, 5));
    }
    m.normals = Some(vec![Vec3::Z; m.positions.len()]);
    m.colors = Some(colors);
    m
}

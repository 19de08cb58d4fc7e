//! What the document does when told: each [`Command`] applied, and everything that happens
//! once a frame before the UI is drawn. It sits above every part of the app it reaches (files,
//! landmarks, transfer and picking, sessions, the posed source), so the document itself knows
//! none of them.

use super::document::{Command, Document};
use super::jobs::JobRunner;
use super::stage::{Stage, StageHost};
use super::stages::flow::FlowStage;
use super::stages::morph::MorphStage;
use super::stages::views::{self, ViewsStage};
use super::state::Role;
use crate::geometry::transform::Alignment;

impl Document {
    /// Apply one command.
    pub fn apply(&mut self, command: Command, jobs: &mut JobRunner<Document>) {
        match command {
            Command::Load(role, path) => self.start_load(jobs, role, path),
            Command::LoadDemoPair => match super::demo_pair() {
                Some((a, b)) => {
                    self.start_load(jobs, Role::Source, a);
                    self.start_load(jobs, Role::Target, b);
                }
                None => self.error("demo meshes not found (set SRIF_ASSETS to the assets folder)"),
            },
            Command::SetAlignment(a) => self.state.alignment = a,
            Command::AutoAlign { icp } => self.start_auto_align(jobs, icp),
            Command::SetWeld(weld) => {
                self.state.weld = weld;
                for role in [Role::Source, Role::Target] {
                    if let Some(p) = self.path_of(role).cloned() {
                        self.start_load(jobs, role, p);
                    }
                }
            }
            Command::SwapInputs => {
                std::mem::swap(&mut self.source, &mut self.target);
                std::mem::swap(&mut self.state.source_path, &mut self.state.target_path);
                self.state.alignment = Alignment::default();
            }
            Command::RunStage(id) => self.run_stage(jobs, id),
            Command::CancelStage(id) => {
                if let Some(job) = self.any_stage(id).and_then(|s| s.job()) {
                    jobs.cancel(job);
                }
            }
            Command::CancelAllJobs => jobs.cancel_all(),
            Command::Time(c) => self.state.timeline.command(c),
            Command::SetTimelineOptions { looping, speed } => {
                self.state.timeline.looping = looping;
                self.state.timeline.speed = speed;
            }
            Command::SetView(v) => self.state.view = v,
            Command::SetCamera(c) => self.state.camera = c,
            Command::SetShowCameras(show) => {
                if show && !self.state.show_cameras {
                    self.state.camera.fit(glam::Vec3::ZERO, 3.9);
                }
                self.state.show_cameras = show;
            }
            Command::SetTab(t) => self.state.tab = t,
            Command::SetViewsSettings { settings, auto } => {
                self.state.views = settings;
                self.state.views_auto = auto;
            }
            Command::SetFlowSettings(f) => self.state.flow = f,
            Command::SetStageSetting { stage, name, value } => {
                if let Some(set) = self.any_stage(stage).map(|s| s.setting_setter()) {
                    set(self, name, value);
                }
            }
            Command::SetRefineAfterFlow(r) => self.state.refine_after_flow = r,
            Command::SetLiftLandmarks(n) => self.state.lift_landmarks = n,
            Command::SetMorphSettings(m) => self.state.morph = m,
            Command::SetSplatSettings(s) => self.state.splats = s,
            Command::SetSplatDevice(d) => self.state.splat_device = d,
            Command::SetFlowDevice(d) => self.state.flow_device = d,
            Command::SetSplatExtract(e) => self.state.splat_extract = e,
            Command::ApplyRunSettings(run) => {
                let run = *run;
                self.state.views = run.views;
                self.state.morph.frames = run.frames;
                self.state.splats = run.splats;
                self.state.flow = run.flow;
            }
            Command::RunAll => {
                // Each stage starts once the one before it has a current result.
                let current = ViewsStage::current_key(self);
                let fresh = self.slot::<ViewsStage>().is_some_and(|v| v.result.is_some() && v.result_key == current);
                views::update_views(self, jobs, !fresh);
                for id in [MorphStage::ID, super::stages::splats::SplatsStage::ID, FlowStage::ID] {
                    if !self.run_when_ready.contains(&id) {
                        self.run_when_ready.push(id);
                    }
                }
            }
            Command::GoToView(v) => {
                self.state.show_cameras = true;
                views::go_to_view(self, v);
            }
            Command::Pick { ndc, aspect, right_pane } => self.pick(ndc, aspect, right_pane),
            Command::PickFile(purpose) => super::files::pick_file(self, jobs, purpose),
            Command::FilePicked(purpose, path) => super::files::file_picked(self, jobs, purpose, path),
            Command::OpenSession(dir) => self.open_session(jobs, dir),
            Command::RunIntoFolder(dir) => self.run_into_folder(jobs, dir),
            Command::SaveSession { dir, quiet } => self.save_session(jobs, dir, quiet),
            Command::Landmarks(c) => self.landmark_command(c),
            Command::DismissMessage(i) => {
                if let Some(m) = self.messages.get_mut(i) {
                    m.0 = false;
                }
            }
        }
    }

    /// Everything that happens once per frame before the UI is drawn: finished jobs, streamed
    /// messages, queued commands, session restores, the debounced views render, the timeline
    /// and the posed source.
    /// Returns how long to wait for the next frame when something waits on time.
    pub(crate) fn tick(&mut self, jobs: &mut JobRunner<Document>, dt: f32) -> Option<std::time::Duration> {
        jobs.apply_finished(self);
        self.drain_stage_messages();
        for c in std::mem::take(&mut self.queued) {
            self.apply(c, jobs);
        }
        self.restore_when_ready(jobs);
        self.autosave(jobs);
        views::update_views(self, jobs, false);
        self.start_when_ready(jobs);
        self.state.timeline.apply(dt);
        self.update_pose();
        self.refine_pose_when_idle(jobs)
    }

    /// Every stage's session saver, in pipeline order (the refinement saves with the flow).
    pub(crate) fn session_savers(&self) -> Vec<super::session::SessionSaver> {
        use super::stage::StageHost;
        let mut savers: Vec<_> = self.stage_slots().iter().map(|s| s.saver(self)).collect();
        savers.push(self.landmark_saver());
        // After the stages' own files: the keys that let `srif run --resume` continue the folder.
        savers.push(super::document_session::stage_keys_saver(self));
        savers.into_iter().flatten().collect()
    }
}

//! Stage 2 in the app: the in-between images of every view, made from the views stage's
//! renders by the classical morpher or the diffusion morpher (DiffMorpher), or imported (a morph folder or the reference's `.npy`).
//! Its key is the views result it was made from plus its own settings, so new views make it
//! stale.

use crate::app::document::Document;
use crate::app::jobs::JobEnd;
use crate::app::jobs::JobRunner;
use crate::app::session::{LoadedSession, SessionSaver};
use crate::app::stage::{Accepted, Stage, StageWork};
use crate::app::stages::views::{ViewsKey, ViewsStage};
use crate::pipeline::morph::MorphResult;
use crate::pipeline::morph::import::{ImportSource, import};
use crate::pipeline::settings::{self, SettingInfo};
use crate::pipeline::stages;
use crate::pipeline::stages::morph::MorphViews;
use std::sync::Arc;
use std::sync::mpsc::Sender;

pub use crate::app::state::{MorphSettings, MorpherChoice};

/// What a morph was made from.
#[derive(Clone, Debug, PartialEq)]
pub struct MorphKey {
    pub views: ViewsKey,
    pub settings: MorphSettings,
}

impl MorphKey {
    /// The library's morph stage with the settings this key holds (None for an imported morph,
    /// which is read, not made): what the slot runs, and what keys the session's `morph/` folder
    /// as `srif run` keys its own.
    pub fn stage(&self) -> Option<MorphViews> {
        let morpher = self.settings.morpher_spec()?;
        Some(MorphViews { frames: self.settings.frames, morpher, multiview: self.settings.multiview })
    }
}

/// The morph stage's results.
pub struct MorphStage {
    pub result: Option<Arc<MorphResult>>,
    /// Bumped with every new result (the tab's textures follow it).
    pub generation: u64,
}

impl Default for MorphStage {
    fn default() -> Self {
        MorphStage { result: None, generation: 1 }
    }
}

impl MorphStage {
    pub fn take(&mut self, result: MorphResult) {
        self.result = Some(Arc::new(result));
        self.generation += 1;
    }
}

impl Stage for MorphStage {
    type Host = Document;
    type Key = MorphKey;
    type Output = MorphResult;
    type Message = ();
    type Progress = ();
    const ID: &'static str = stages::MORPH.id;
    const LABEL: &'static str = stages::MORPH.label;
    const READS: &'static [&'static str] = stages::MORPH.reads;
    /// The frame count, and the diffusion morpher's settings when it is the one chosen.
    fn settings(doc: &Document) -> Vec<(SettingInfo, f64)> {
        let morph = &doc.state.morph;
        let mut all = vec![(crate::pipeline::morph::FRAMES, morph.frames as f64)];
        if let MorpherChoice::Diffusion(d) = &morph.morpher {
            all.extend(settings::values(d));
        }
        all
    }
    fn set_setting(doc: &mut Document, name: &str, value: f64) {
        let morph = &mut doc.state.morph;
        let frames = crate::pipeline::morph::FRAMES;
        if name == frames.name {
            morph.frames = frames.clamp(value) as usize;
        } else if let MorpherChoice::Diffusion(d) = &mut morph.morpher {
            settings::set(d, name, value);
        }
    }

    fn current_key(doc: &Document) -> Option<MorphKey> {
        // Morphs are made from views that are current.
        let views = doc.slot::<ViewsStage>()?;
        let views = views.result_key.filter(|k| Some(*k) == ViewsStage::current_key(doc) && views.result.is_some())?;
        Some(MorphKey { views, settings: doc.state.morph.clone() })
    }

    fn prepare(doc: &Document, key: &MorphKey, _events: Sender<()>) -> Result<StageWork<Self>, String> {
        let views = doc.slot::<ViewsStage>().and_then(|v| v.result.clone()).ok_or("render the views first")?;
        if let MorpherChoice::Import(path) = &key.settings.morpher {
            let path = path.clone();
            return Ok(Box::new(move |_| import_morph(&views, &path)));
        }
        let stage = key.stage().ok_or("no morpher chosen")?;
        // Loading Stable Diffusion takes a while too: it happens in the work, off the UI thread.
        Ok(Box::new(move |ctl| {
            stage.morph(
                &views,
                &|_, done, total| ctl.set_progress(done as f32 / total.max(1) as f32),
                ctl.cancel_flag(),
            )
        }))
    }

    /// `morph/`: a morph folder (with the views' cameras.json); record "morph" (the folder).
    fn session_save(doc: &Document) -> Option<SessionSaver> {
        let morph = doc.slot::<MorphStage>()?.result.clone()?;
        let (views, sf, tf) = crate::app::stages::views::shape_frames(doc)?;
        Some(Box::new(move |ctx| {
            let dir = ctx.dir.join("morph");
            crate::pipeline::morph::write_morph(&morph, &dir, None).map_err(|e| e.to_string())?;
            crate::pipeline::views::write_cameras_json(&views, &dir, &sf, &tf).map_err(|e| e.to_string())?;
            Ok(Some(("morph", serde_json::json!("morph"))))
        }))
    }

    /// Done if the views came back current and the settings match; shown but stale otherwise.
    fn session_restore(doc: &mut Document, _jobs: &mut JobRunner<Document>, session: &LoadedSession) {
        let Some(rel) = session.records.morph.as_deref() else { return };
        let result = match crate::pipeline::morph::read_morph(&session.dir.join(rel)) {
            Ok(r) => r,
            Err(e) => return doc.error(format!("session: morph: {e}; stage 2 must be run again")),
        };
        // With no current views to key it to, a key no input has.
        let key = MorphStage::current_key(doc).or_else(|| {
            let mut views = doc.slot::<ViewsStage>()?.result_key.or_else(|| ViewsStage::current_key(doc))?;
            views.source_generation = 0;
            Some(MorphKey { views, settings: doc.state.morph.clone() })
        });
        let Some(morph) = doc.slot_mut::<MorphStage>() else { return };
        morph.data.take(result);
        if let Some(k) = key {
            morph.restore(k, true);
        }
        doc.info("morph restored from the session");
    }

    fn accept(doc: &mut Document, _key: &MorphKey, output: MorphResult, end: &JobEnd) -> Accepted {
        if end.cancelled {
            return Accepted::Discarded;
        }
        doc.info(format!("morph: {} views x {} frames ({})", output.views.len(), output.frame_count(), output.morpher));
        let Some(morph) = doc.slot_mut::<MorphStage>() else { return Accepted::Discarded };
        morph.data.take(output);
        Accepted::Complete
    }
}

/// A morph folder or a reference `.npy`, checked against the rendered views.
fn import_morph(views: &crate::pipeline::views::ViewsResult, path: &std::path::Path) -> Result<MorphResult, String> {
    let source = if path.is_dir() {
        ImportSource::MorphFolder(path.to_path_buf())
    } else {
        ImportSource::Npy { path: path.to_path_buf(), views: Some(views.cameras.iter().map(|c| c.index).collect()) }
    };
    let r = import(&source).map_err(|e| e.to_string())?;
    let cams: Vec<usize> = r.views.iter().map(|v| v.camera.index).collect();
    let expected: Vec<usize> = views.cameras.iter().map(|c| c.index).collect();
    if cams != expected {
        return Err(format!("{}: views {cams:?}, the rendered views are {expected:?}", path.display()));
    }
    if r.size != [views.settings.size, views.settings.size] {
        return Err(format!(
            "{}: frames are {}x{}, the views {}x{}",
            path.display(),
            r.size[0],
            r.size[1],
            views.settings.size,
            views.settings.size
        ));
    }
    Ok(r)
}

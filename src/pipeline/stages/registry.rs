//! The stages a run folder holds, in pipeline order: the one list `srif run`, `srif run
//! --resume`, `srif eval --pipeline full`, `srif status` and the app's *Run all into a folder*
//! take their stages from. It stands above the stage files (it names each stage type), which
//! stand above the shared stage types of [`super`].

use super::{FLOW, MORPH, RunStage, SPLATS, VIEWS};

/// Every stage a run folder holds, in pipeline order (the refinement runs inside the flow's
/// folder). `srif run`, `srif run --resume`, `srif eval --pipeline full` and `srif status` take
/// their stages from here: a new stage is a type implementing [`super::FolderStage`] in a file of its
/// own and one line here.
pub const RUN_REGISTRY: [RunStage; 4] = [
    RunStage::of::<super::views::RenderViews>(VIEWS),
    RunStage::of::<super::morph::MorphViews>(MORPH),
    RunStage::of::<super::splats::FitSplats>(SPLATS),
    RunStage::of::<super::register::FlowAndRefine>(FLOW),
];

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pipeline::stages::{PIPELINE, REFINE};

    #[test]
    fn the_registry_holds_the_run_folders_stages_in_pipeline_order_and_their_settings_read_back() {
        // The built-in stages are all there, in the pipeline's order (the refinement runs in
        // the flow's folder); a stage added to the registry alone may sit anywhere after what
        // it reads.
        let ids: Vec<&str> = RUN_REGISTRY.iter().map(|s| s.info.id).collect();
        let builtin: Vec<&str> = ids.iter().copied().filter(|id| PIPELINE.iter().any(|s| s.id == *id)).collect();
        let pipeline: Vec<&str> = PIPELINE.iter().map(|s| s.id).filter(|id| *id != REFINE.id).collect();
        assert_eq!(builtin, pipeline);
        for (i, entry) in RUN_REGISTRY.iter().enumerate() {
            for read in entry.info.reads {
                assert!(ids[..i].contains(read), "{} reads {read}, which does not run before it", entry.info.id);
            }
        }
        for entry in RUN_REGISTRY {
            let stage = (entry.from_settings)(None).expect("the defaults");
            assert_eq!(stage.info(), entry.info);
            // What a stage records reads back as the same stage: a resumed run keys it alike.
            let again = (entry.from_settings)(Some(&stage.settings())).expect("its own record");
            assert_eq!(again.settings(), stage.settings(), "{}", entry.info.id);
            // A record that is not the stage's settings is refused, naming the stage.
            let err = (entry.from_settings)(Some(&serde_json::json!("four"))).err().expect("refused");
            assert!(err.contains(entry.info.id), "{err}");
        }
    }
}

//! The pipeline's stages in the app, one file each (see `app/stage.rs` for the slot they share),
//! and the registry that lists them. Adding a stage is one file here and one line in
//! [`builtin_registry`]; nothing else names the stages.

pub mod flow;
pub mod folder;
pub mod morph;
pub mod refine;
pub mod splats;
pub mod views;

use super::document::Document;
use super::stage::{AnyStage, StageSlot};

/// The built-in stages in pipeline order: the document's registry when the app starts.
pub(crate) fn builtin_registry() -> Vec<Box<dyn AnyStage<Document>>> {
    vec![
        Box::new(StageSlot::<views::ViewsStage>::default()),
        Box::new(StageSlot::<morph::MorphStage>::default()),
        Box::new(StageSlot::<splats::SplatsStage>::default()),
        Box::new(StageSlot::<flow::FlowStage>::default()),
        Box::new(StageSlot::<refine::RefineStage>::default()),
    ]
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The registry is the pipeline's order, as the library describes it: every stage reads
    /// only stages listed before it, so a queued stage never waits on one that comes after it.
    #[test]
    fn the_builtin_registry_lists_each_stage_after_the_stages_it_reads() {
        let registry = builtin_registry();
        let ids: Vec<&str> = registry.iter().map(|s| s.id()).collect();
        assert_eq!(ids, ["views", "morph", "splats", "flow", "refine"]);
        // The library's description of the pipeline, stage for stage.
        let library = crate::pipeline::stages::PIPELINE;
        assert_eq!(ids, library.map(|s| s.id));
        for (stage, info) in registry.iter().zip(library) {
            assert_eq!((stage.label(), stage.reads()), (info.label, info.reads), "{}", info.id);
        }
        for (i, stage) in registry.iter().enumerate() {
            for read in stage.reads() {
                let at = ids.iter().position(|id| id == read);
                assert!(at.is_some_and(|at| at < i), "{} reads {read}, which is not before it", stage.id());
            }
        }
        let mut unique = ids.clone();
        unique.sort();
        unique.dedup();
        assert_eq!(unique.len(), ids.len(), "ids are unique");
    }
}

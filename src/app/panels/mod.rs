//! The app's panels and tabs, one file each. Each is a function of the document (read only)
//! and its own UI state that returns commands; none of them changes the document itself.

pub mod alignment;
pub mod inputs;
pub mod menu;
pub mod morph_tab;
pub mod pipeline;
pub mod settings;
pub mod splats_tab;
pub mod status;
pub mod timeline;
pub mod viewport3d;
pub mod views_tab;

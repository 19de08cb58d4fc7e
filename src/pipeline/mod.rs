//! The SRIF pipeline stages: pure computation (the GPU only where a stage renders), no UI.

pub mod export;
pub mod flow;
pub mod inputs;
pub mod morph;
pub mod refine;
pub mod splats;
pub mod register;
pub mod trajectory;
pub mod transfer;
pub mod views;

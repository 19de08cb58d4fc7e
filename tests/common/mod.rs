//! Shared by the test files that need a GPU adapter (lavapipe or Mesa's GL without a GPU).
//!
//! Where there is no adapter at all (a fresh machine without Mesa's drivers), those tests say
//! so and do not run, and the rest of the suite still passes. `.ci/run` installs the drivers and
//! sets `SRIF_REQUIRE_GPU=1`: there, no adapter fails the test instead.

#![allow(dead_code)]

use srif_studio::render::GpuContext;

/// A headless device, or None (with the reason printed) where this machine has no adapter.
pub fn gpu() -> Option<GpuContext> {
    match GpuContext::headless() {
        Ok(ctx) => Some(ctx),
        Err(e) => {
            assert!(std::env::var_os("SRIF_REQUIRE_GPU").is_none(), "SRIF_REQUIRE_GPU is set, but: {e}");
            eprintln!("skipped: {e} (bash .ci/run installs Mesa's drivers)");
            None
        }
    }
}

/// Whether a GPU adapter exists here (see [`gpu`]).
pub fn have_gpu() -> bool {
    gpu().is_some()
}

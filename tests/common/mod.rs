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

/// The bundled teapots copied into `dir` as `a.obj` and `b.obj` (inputs of a test's own, which
/// it may edit or delete).
pub fn teapot_pair(dir: &std::path::Path) -> (std::path::PathBuf, std::path::PathBuf) {
    let assets = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("assets");
    let (src, tgt) = (dir.join("a.obj"), dir.join("b.obj"));
    std::fs::copy(assets.join("teapot_a.obj"), &src).expect("the bundled teapot");
    std::fs::copy(assets.join("teapot_b.obj"), &tgt).expect("the bundled teapot");
    (src, tgt)
}

/// The app on the bundled teapots copied into `dir` (see [`teapot_pair`]), loaded before the
/// first frame; a test sets the rest with `..teapot_app(dir)`.
pub fn teapot_app(dir: &std::path::Path) -> srif_studio::app::AppOptions {
    let (src, tgt) = teapot_pair(dir);
    srif_studio::app::AppOptions { source: Some(src), target: Some(tgt), blocking_load: true, ..Default::default() }
}

/// The app set to run every stage at test sizes (4 views at 48², 4 frames, a 40-iteration fit of
/// 300 Gaussians, a 12-step flow of width 16): seconds through the whole pipeline.
pub fn tiny_pipeline(state: &mut srif_studio::app::state::StudioState) {
    state.views.views = 4;
    state.views.size = 48;
    state.morph.frames = 4;
    state.splats.iterations = 40;
    state.splats.warmup = 10;
    state.splats.gaussians = 300;
    state.splats.nodes = 16;
    state.splats.size = 32;
    state.flow.steps = 12;
    state.flow.hidden = 16;
    state.flow.decay_every = 6;
}

/// A sphere, a bent and stretched copy of it, and an intermediate cloud (the half-way bend at
/// time 0.4): the flow tests' training problem (faces: the sphere's).
pub fn bent_sphere()
-> (Vec<glam::Vec3>, Vec<[u32; 3]>, Vec<glam::Vec3>, Vec<srif_studio::pipeline::flow::GuidanceCloud>) {
    use glam::Vec3;
    let sphere = srif_studio::geometry::primitives::icosphere(2);
    let bend = |p: Vec3, a: f32| {
        Vec3::new(p.x * (1.0 + 0.3 * a), p.y + a * 0.4 * p.x * p.x, p.z * (1.0 - 0.2 * a))
            + Vec3::new(0.1 * a, 0.0, 0.0)
    };
    let target: Vec<Vec3> = sphere.positions.iter().map(|&p| bend(p, 1.0)).collect();
    let mid: Vec<Vec3> = sphere.positions.iter().map(|&p| bend(p, 0.5)).collect();
    let guidance = vec![srif_studio::pipeline::flow::GuidanceCloud { time: 0.4, points: mid, track: None }];
    (sphere.positions.clone(), sphere.faces.clone(), target, guidance)
}

/// Initial flow weights (seed 3) with the affines and T moved off their identity values, so
/// every parameter's gradient is generic.
pub fn offset_flow_weights(hidden: usize, layers: usize) -> srif_studio::pipeline::flow::weights::FlowWeights {
    let device = burn::prelude::Device::default();
    let mut w = srif_studio::pipeline::flow::net::FlowNet::new(hidden, layers, 3, &device).snapshot();
    w.in_log_scale = [0.1, -0.05, 0.2];
    w.in_shift = [0.02, -0.03, 0.01];
    w.out_log_scale = [-0.1, 0.05, 0.0];
    w.out_shift = [0.01, 0.0, -0.02];
    w.end_time = 0.7;
    w
}

/// The gradient entry of `other` farthest from `reference`'s, relative to the larger of the two
/// plus a thousandth of `reference`'s largest entry (entries near zero carry only rounding):
/// (that relative difference, the entry's index).
pub fn worst_gradient_entry(reference: &[f32], other: &[f32]) -> (f32, usize) {
    let scale = reference.iter().fold(0.0f32, |m, g| m.max(g.abs()));
    let mut worst = (0.0f32, 0usize);
    for (k, (a, b)) in reference.iter().zip(other).enumerate() {
        let e = (a - b).abs() / (a.abs().max(b.abs()) + 1e-3 * scale);
        if e > worst.0 {
            worst = (e, k);
        }
    }
    worst
}

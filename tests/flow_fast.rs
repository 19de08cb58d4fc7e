//! The fast training path against the burn reference: the same weights and batch give the same
//! loss and the same gradient for every parameter, and training curves stay close.

use glam::Vec3;
use srif_studio::pipeline::flow::{FlowSettings, GuidanceCloud, Regulariser, Trainer, compare_gradients, train_flow};
use std::sync::atomic::AtomicBool;

mod common;

use common::{bent_sphere as shapes, offset_flow_weights};

fn weights(hidden: usize) -> srif_studio::pipeline::flow::weights::FlowWeights {
    offset_flow_weights(hidden, 4)
}

fn check(settings: &FlowSettings, what: &str) {
    let (source, faces, target, guidance) = shapes();
    check_on(settings, what, &source, &faces, &target, &guidance, &[]);
}

fn check_on(
    settings: &FlowSettings,
    what: &str,
    source: &[Vec3],
    faces: &[[u32; 3]],
    target: &[Vec3],
    guidance: &[GuidanceCloud],
    landmarks: &[(usize, Vec3)],
) {
    let w = weights(settings.hidden);
    let ((burn_terms, burn_grad), fast) =
        compare_gradients(&w, source, faces, target, guidance, landmarks, settings).unwrap();
    let rel = |a: f32, b: f32| (a - b).abs() / a.abs().max(b.abs()).max(1e-12);
    assert!(rel(burn_terms.track, fast.track) < 1e-4, "{what}: track term {} vs {}", burn_terms.track, fast.track);
    assert!(
        rel(burn_terms.landmarks, fast.landmarks) < 1e-4,
        "{what}: landmark term {} vs {}",
        burn_terms.landmarks,
        fast.landmarks
    );
    assert!(rel(burn_terms.total, fast.total) < 1e-4, "{what}: loss {} vs {}", burn_terms.total, fast.total);
    assert!(rel(burn_terms.regulariser, fast.regulariser) < 1e-4, "{what}: regulariser");
    assert!(rel(burn_terms.chamfer_intermediate, fast.chamfer_intermediate) < 1e-4, "{what}: intermediate Chamfer");
    assert_eq!(burn_grad.len(), fast.gradient.len());
    // Every gradient entry against burn's, relative to the largest entry of its parameter
    // block's scale (entries near zero carry only rounding).
    let worst = common::worst_gradient_entry(&burn_grad, &fast.gradient);
    assert!(
        worst.0 < 1e-3,
        "{what}: gradient {} burn {} fast {} (relative {})",
        worst.1,
        burn_grad[worst.1],
        fast.gradient[worst.1],
        worst.0
    );
    let norm = |v: &[f32]| v.iter().map(|x| (x * x) as f64).sum::<f64>().sqrt();
    let diff: Vec<f32> = burn_grad.iter().zip(&fast.gradient).map(|(a, b)| a - b).collect();
    assert!(
        norm(&diff) / norm(&burn_grad) < 1e-4,
        "{what}: whole gradient relative error {}",
        norm(&diff) / norm(&burn_grad)
    );
    eprintln!("{what}: worst entry {:.2e}, whole gradient {:.2e}", worst.0, norm(&diff) / norm(&burn_grad));
    let last = burn_grad.len() - 1;
    assert!(
        burn_grad[last].abs() > 0.0 && rel(burn_grad[last], fast.gradient[last]) < 1e-3,
        "{what}: d/d log T {} vs {}",
        burn_grad[last],
        fast.gradient[last]
    );
}

#[test]
fn the_fast_path_gives_burns_loss_and_gradient_with_pointwise_tracks() {
    // Every vertex has a track at the guidance time (a twisted copy, so the pull differs
    // from the cloud's), and the term weighs like the Chamfer ones.
    let (source, faces, target, mut guidance) = shapes();
    let twist = |p: Vec3| Vec3::new(p.x * 0.9 - 0.2 * p.z, p.y + 0.1, p.z * 0.9 + 0.2 * p.x);
    guidance[0].track = Some(source.iter().map(|&p| twist(p)).collect());
    let settings = FlowSettings { hidden: 16, steps: 1, points: 200, track_weight: 3.0, ..Default::default() };
    check_on(&settings, "ARAP and tracks", &source, &faces, &target, &guidance, &[]);
    // With the weight at zero the term is off on both paths.
    let w = weights(16);
    let off = FlowSettings { track_weight: 0.0, ..settings };
    let ((burn_terms, _), fast) = compare_gradients(&w, &source, &faces, &target, &guidance, &[], &off).unwrap();
    assert_eq!((burn_terms.track, fast.track), (0.0, 0.0));
    let ((with_track, _), _) = compare_gradients(&w, &source, &faces, &target, &guidance, &[], &settings).unwrap();
    assert!(with_track.track > 1e-3, "the twisted track is far from the flow's state: {}", with_track.track);
}

#[test]
fn the_fast_path_gives_burns_loss_and_gradient_with_landmarks() {
    // Three constrained vertices (one of them not among the 60 sampled training points until
    // the constraint adds it), pulled to points off the target.
    let (source, faces, target, guidance) = shapes();
    let landmarks = [(0, target[0] + Vec3::new(0.1, 0.0, 0.0)), (17, target[40]), (161, Vec3::new(0.0, 1.2, 0.3))];
    let settings = FlowSettings { hidden: 16, steps: 1, points: 60, landmark_weight: 5.0, ..Default::default() };
    check_on(&settings, "ARAP and landmarks", &source, &faces, &target, &guidance, &landmarks);
    let w = weights(16);
    let ((terms, _), fast) = compare_gradients(&w, &source, &faces, &target, &guidance, &landmarks, &settings).unwrap();
    assert!(terms.landmarks > 1e-3 && fast.landmarks > 1e-3, "the landmarks pull: {}", fast.landmarks);
}

#[test]
fn the_fast_path_gives_burns_loss_and_gradient_with_arap() {
    let settings = FlowSettings { hidden: 24, points: 120, steps: 1, ..Default::default() };
    check(&settings, "ARAP, k-NN neighbourhoods");
}

#[test]
fn the_fast_path_gives_burns_loss_and_gradient_with_the_edge_energy_on_mesh_rings() {
    // Every vertex trains, so the regulariser uses the mesh's one-rings.
    let settings = FlowSettings { hidden: 16, points: 100_000, regulariser: Regulariser::Edge, ..Default::default() };
    check(&settings, "edge energy, mesh rings");
}

#[test]
fn fast_and_burn_training_curves_stay_close() {
    let (source, faces, target, guidance) = shapes();
    let base =
        FlowSettings { hidden: 16, points: 100, steps: 150, decay_every: 100, preview_every: 0, ..Default::default() };
    let run = |trainer| {
        let settings = FlowSettings { trainer, ..base };
        train_flow(&source, &faces, &target, &guidance, &settings, &mut |_, _| {}, &AtomicBool::new(false)).unwrap()
    };
    let (fast, burn) = (run(Trainer::Fast), run(Trainer::Burn));
    assert!(fast.history.len() == 150 && burn.history.len() == 150);
    for step in [0, 10, 50, 100, 149] {
        let (a, b) = (fast.history[step].total, burn.history[step].total);
        assert!((a - b).abs() / b < 0.05, "step {step}: fast {a} vs burn {b}");
    }
    let (first, last) = (fast.history[0].total, fast.history[149].total);
    assert!(last < 0.8 * first, "the fast path trains: {first} -> {last}");
}

#[test]
fn the_fast_path_gives_burns_loss_and_gradient_at_the_amx_widths() {
    // Wide enough that the hidden products run on the AMX kernel where the CPU has it: the
    // narrowest such width (one pass over K) and twice it (two passes).
    let narrowest = srif_studio::pipeline::flow::fast::AMX_MIN_WIDTH;
    for hidden in [narrowest, 2 * narrowest] {
        let settings = FlowSettings { hidden, points: 200, steps: 1, ..Default::default() };
        check(&settings, &format!("ARAP, width {hidden}"));
    }
}

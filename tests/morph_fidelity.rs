//! The known-answer harness for stages 2-3 (issue #28) at small sizes: the scores themselves,
//! and the classical morph's in-betweens against the true in-between renders of known pairs.

mod common;

use glam::Vec3;
use srif_studio::geometry::Mesh;
use srif_studio::pipeline::morph::classical::{Blend, ClassicalMorpher, drop_small_components, mask_components};
use srif_studio::pipeline::morph::fidelity::{KnownPair, cloud_fidelity, frame_fidelity, render_known, summarize};
use srif_studio::pipeline::views::ViewsSettings;

fn disc_image(side: u32, discs: &[(f32, f32, f32)]) -> (image::RgbaImage, image::GrayImage) {
    let inside = |x: u32, y: u32| {
        discs.iter().any(|&(cx, cy, r)| (x as f32 + 0.5 - cx).powi(2) + (y as f32 + 0.5 - cy).powi(2) <= r * r)
    };
    let img = image::RgbaImage::from_fn(side, side, |x, y| {
        image::Rgba(if inside(x, y) { [200, 200, 100, 255] } else { [0, 0, 0, 255] })
    });
    let mask = image::GrayImage::from_fn(side, side, |x, y| image::Luma([if inside(x, y) { 255 } else { 0 }]));
    (img, mask)
}

#[test]
fn frame_scores_measure_overlap_pieces_stray_area_and_colour() {
    let (truth, truth_mask) = disc_image(100, &[(50.0, 50.0, 20.0)]);
    let same = frame_fidelity(&truth, &truth_mask, &truth, &truth_mask);
    assert!(
        (same.iou - 1.0).abs() < 1e-6 && same.components == 1 && same.stray == 0.0 && same.colour_error == 0.0,
        "{same:?}"
    );
    // The same disc moved by its radius: IoU of two unit discs a radius apart is
    // (2 acos(1/2) - sqrt(3)/2) / (2 pi - that) = 0.243.
    let (moved, moved_mask) = disc_image(100, &[(70.0, 50.0, 20.0)]);
    let m = frame_fidelity(&moved, &moved_mask, &truth, &truth_mask);
    assert!((m.iou - 0.243).abs() < 0.02, "moved disc IoU {}", m.iou);
    // The truth's disc with a ghost beside it: two pieces, the ghost's area as stray.
    let (ghost, ghost_mask) = disc_image(100, &[(50.0, 50.0, 20.0), (88.0, 88.0, 6.0)]);
    let g = frame_fidelity(&ghost, &ghost_mask, &truth, &truth_mask);
    assert_eq!(g.components, 2);
    let expected = (6.0f32 * 6.0) / (20.0 * 20.0);
    assert!((g.stray - expected).abs() < 0.02, "stray {} vs {expected}", g.stray);
    // A frame that misses the shape pays its colour.
    let (empty, empty_mask) = disc_image(100, &[]);
    let e = frame_fidelity(&empty, &empty_mask, &truth, &truth_mask);
    assert!(e.iou == 0.0 && e.colour_error > 0.5, "{e:?}");
}

#[test]
fn small_pieces_are_dropped_and_large_ones_kept() {
    let (_, mask) = disc_image(80, &[(30.0, 30.0, 15.0), (70.0, 70.0, 2.0), (70.0, 20.0, 8.0)]);
    let mut on: Vec<bool> = mask.pixels().map(|p| p.0[0] > 0).collect();
    let (_, areas) = mask_components(&on, 80, 80);
    assert_eq!(areas.len(), 3);
    drop_small_components(&mut on, 80, 80, 0.05);
    let (_, areas) = mask_components(&on, 80, 80);
    // The 2-pixel disc is under 5 % of the largest, the 8-pixel one is not.
    assert_eq!(areas.len(), 2, "{areas:?}");
}

#[test]
fn cloud_scores_are_zero_on_the_surface_and_grow_with_an_offset() {
    let sphere = srif_studio::geometry::primitives::icosphere(3);
    let exact = cloud_fidelity(&sphere.positions, &sphere).expect("score");
    assert!(exact.to_surface < 1e-5 && exact.from_surface < 1e-5, "{exact:?}");
    let grown: Vec<Vec3> = sphere.positions.iter().map(|&p| p * 1.05).collect();
    let off = cloud_fidelity(&grown, &sphere).expect("score");
    assert!((off.to_surface - 0.05).abs() < 0.005 && (off.from_surface - 0.05).abs() < 0.005, "{off:?}");
    // Half the sphere: accurate but not covering.
    let half: Vec<Vec3> = sphere.positions.iter().copied().filter(|p| p.x > 0.0).collect();
    let h = cloud_fidelity(&half, &sphere).expect("score");
    assert!(h.to_surface < 1e-5 && h.from_surface_max > 0.9, "{h:?}");
    assert!(cloud_fidelity(&[], &sphere).is_err());
}

#[test]
fn lerp_pairs_need_one_topology() {
    let a = srif_studio::geometry::primitives::icosphere(2);
    let b = srif_studio::geometry::primitives::icosphere(1);
    assert!(KnownPair::lerp("mismatch", &a, &b).is_err());
    let moved = Mesh { positions: a.positions.iter().map(|&p| p + Vec3::X).collect(), ..a.clone() };
    let pair = KnownPair::lerp("moved", &a, &moved).expect("same topology");
    let mid = pair.at(0.5);
    assert!(mid.positions.iter().zip(&a.positions).all(|(m, p)| (*m - (*p + 0.5 * Vec3::X)).length() < 1e-6));
}

/// The ellipsoid pair of the issue (a sphere and the sphere scaled to (1, 0.45, 0.45)) at 16
/// views, smaller images: the coherent blend's middle frame is one shape matching the truth in
/// every view, and the old splat blend's is not as good.
#[test]
fn the_ellipsoid_middle_frame_is_one_shape_matching_the_truth() {
    let Some(ctx) = common::gpu() else { return };
    let settings = ViewsSettings { views: 16, size: 96, ..Default::default() };
    let alphas = [0.0, 0.5, 1.0];
    let renders = render_known(&ctx, &KnownPair::ellipsoids(3), &settings, &alphas).expect("render");
    let coherent = renders.score(&renders.morph(&ClassicalMorpher::default()).expect("morph")).expect("score");
    let splat = renders
        .score(&renders.morph(&ClassicalMorpher { blend: Blend::Splat, ..Default::default() }).expect("morph"))
        .expect("score");
    for s in coherent.iter().filter(|s| s.frame == 1) {
        println!(
            "view {:02}: IoU {:.3}, {} pieces, stray {:.4}, colour {:.3}",
            s.view, s.iou, s.components, s.stray, s.colour_error
        );
        assert!(s.iou >= 0.92, "view {}: middle IoU {}", s.view, s.iou);
        assert!(s.components <= 2 && s.stray < 0.005, "view {}: {} pieces, stray {}", s.view, s.components, s.stray);
    }
    let (c, p) = (summarize(&coherent)[1], summarize(&splat)[1]);
    println!(
        "middle frame: coherent IoU mean {:.3} min {:.3}; splat IoU mean {:.3} min {:.3}, {} pieces at most",
        c.iou_mean, c.iou_min, p.iou_mean, p.iou_min, p.components_max
    );
    assert!(
        c.iou_min > p.iou_min,
        "the coherent blend ({}) should beat the splat blend ({}) in its worst view",
        c.iou_min,
        p.iou_min
    );
    // The ends are the renders themselves.
    assert!(coherent.iter().filter(|s| s.frame != 1).all(|s| s.iou > 0.999));
}

/// A shape moved and a shape turned: every in-between frame overlaps the true one well and stays
/// in one piece.
#[test]
fn moved_and_turned_shapes_morph_through_their_true_in_betweens() {
    let Some(ctx) = common::gpu() else { return };
    let settings = ViewsSettings { views: 8, size: 96, ..Default::default() };
    let alphas = [0.0, 0.25, 0.5, 0.75, 1.0];
    for pair in [KnownPair::translated(3), KnownPair::rotated(3)] {
        let renders = render_known(&ctx, &pair, &settings, &alphas).expect("render");
        let scores = renders.score(&renders.morph(&ClassicalMorpher::default()).expect("morph")).expect("score");
        for s in summarize(&scores) {
            println!(
                "{} frame {}: IoU mean {:.3} min {:.3}, pieces {}, stray {:.4}",
                pair.name, s.frame, s.iou_mean, s.iou_min, s.components_max, s.stray_max
            );
            assert!(
                s.iou_mean > 0.8 && s.iou_min > 0.7,
                "{} frame {}: IoU mean {} min {}",
                pair.name,
                s.frame,
                s.iou_mean,
                s.iou_min
            );
            assert!(
                s.components_max <= 2 && s.stray_max < 0.005,
                "{} frame {}: {} pieces, stray {}",
                pair.name,
                s.frame,
                s.components_max,
                s.stray_max
            );
        }
    }
}

/// `srif morph` records what the classical morpher ran with, and the first morpher's settings stay
/// reachable by flags; a share out of range is refused before anything renders.
#[test]
fn srif_morph_records_the_blend_and_keeps_the_first_morpher_reachable() {
    if !common::have_gpu() {
        return;
    }
    let dir = tempfile::tempdir().expect("tempdir");
    let assets = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("assets");
    let srif = |out: &str, extra: &[&str]| {
        std::process::Command::new(env!("CARGO_BIN_EXE_srif"))
            .arg("morph")
            .arg(assets.join("teapot_a.obj"))
            .arg(assets.join("teapot_b.obj"))
            .arg("--out")
            .arg(dir.path().join(out))
            .args(["--render-views", "4", "--size", "48", "--frames", "3"])
            .args(extra)
            .env("XDG_RUNTIME_DIR", std::env::var("XDG_RUNTIME_DIR").unwrap_or_else(|_| "/tmp".into()))
            .output()
            .expect("srif runs")
    };
    let o = srif("new", &[]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let new = srif_studio::pipeline::morph::read_morph(&dir.path().join("new")).expect("morph folder");
    assert_eq!(new.settings["blend"], "coherent");
    assert_eq!(new.settings["edge_is_boundary"], true);
    assert_eq!(new.settings["affine_start"], true);
    assert_eq!(new.settings["smoothness"], 3.0);
    // The multi-view reconciliation is recorded, off by default and one flag away (outvoting
    // two views unless told otherwise).
    assert_eq!(new.settings["multiview"]["mode"], "none");
    let o = srif("tolerant", &["--multiview", "hull"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let tolerant = srif_studio::pipeline::morph::read_morph(&dir.path().join("tolerant")).expect("morph folder");
    assert_eq!(tolerant.settings["multiview"]["tolerance"], 2);
    let o = srif("hull", &["--multiview", "hull", "--hull-tolerance", "1"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(String::from_utf8_lossy(&o.stdout).contains("multi-view hull"));
    let hull = srif_studio::pipeline::morph::read_morph(&dir.path().join("hull")).expect("morph folder");
    assert_eq!(
        (&hull.settings["multiview"]["mode"], &hull.settings["multiview"]["tolerance"]),
        (&"hull".into(), &1.into())
    );
    assert_eq!(hull.settings["multiview_kept_iou_min"].as_array().map(Vec::len), Some(3));
    let o = srif("old", &["--blend", "splat", "--open-frame-edge", "--no-affine-start"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let old = srif_studio::pipeline::morph::read_morph(&dir.path().join("old")).expect("morph folder");
    assert_eq!(old.settings["blend"], "splat");
    assert_eq!(old.settings["edge_is_boundary"], false);
    assert_eq!(old.settings["affine_start"], false);
    // The ends are the renders either way; the in-betweens differ.
    assert_eq!(old.views[0].frames[0], new.views[0].frames[0]);
    assert_ne!(old.views[0].frames[1], new.views[0].frames[1]);
    let o = srif("bad", &["--min-component", "1.5"]);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("--min-component"), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(!dir.path().join("bad").exists(), "nothing is written for a refused setting");
}

/// Multi-view consistency: renders of one shape per frame make a visual hull that explains every
/// view; a frame where one view's in-between disagrees with the others does not, and only that
/// frame's figure drops.
#[test]
fn renders_of_one_shape_are_consistent_and_a_view_that_disagrees_is_not() {
    use srif_studio::pipeline::morph::consistency::morph_consistency;
    use srif_studio::pipeline::splats::consistency_grid;
    let Some(ctx) = common::gpu() else { return };
    let settings = ViewsSettings { views: 8, size: 64, ..Default::default() };
    let renders =
        render_known(&ctx, &KnownPair::lerp("wuson", &wuson(0), &wuson(1)).expect("pair"), &settings, &[0.0, 0.5, 1.0])
            .expect("render");
    let perfect = renders.perfect_morph();
    let size = 64;
    let truth = morph_consistency(&perfect, size, consistency_grid(size));
    for c in &truth {
        println!("alpha {:.2}: {} hull cells, IoU min {:.3} mean {:.3}", c.alpha, c.hull_cells, c.iou_min, c.iou_mean);
        assert!(c.iou_min >= 0.93 && c.hull_cells > 100, "renders of one shape: {c:?}");
    }
    // View 0's middle mask slid sideways by a tenth of the image: no solid explains it and the
    // other seven views at once.
    let mut broken = perfect.clone();
    let m = broken.views[0].masks[1].clone();
    broken.views[0].masks[1] = image::GrayImage::from_fn(m.width(), m.height(), |x, y| {
        if x >= 6 { *m.get_pixel(x - 6, y) } else { image::Luma([0]) }
    });
    let bad = morph_consistency(&broken, size, consistency_grid(size));
    println!("one view disagreeing: IoU min {:.3} (was {:.3})", bad[1].iou_min, truth[1].iou_min);
    assert!(bad[1].iou_min < truth[1].iou_min - 0.05, "{:?} vs {:?}", bad[1], truth[1]);
    assert_eq!(bad[0], truth[0]);
    assert_eq!(bad[2], truth[2]);
}

/// The multi-view reconciliation (stage 2's `--multiview hull`): renders of one shape come
/// through nearly unchanged; a view whose in-between disagrees with the others is outvoted and
/// redrawn as the others' solid, so the frame becomes consistent; `none` changes nothing; both
/// are recorded in the morph's settings; a cancel stops it.
#[test]
fn the_hull_makes_a_frame_one_shape_and_outvotes_a_view_that_disagrees() {
    use srif_studio::pipeline::morph::consistency::{Multiview, MultiviewSettings, morph_consistency, reconcile_morph};
    use srif_studio::pipeline::splats::consistency_grid;
    let Some(ctx) = common::gpu() else { return };
    let settings = ViewsSettings { views: 8, size: 64, ..Default::default() };
    let renders =
        render_known(&ctx, &KnownPair::lerp("wuson", &wuson(0), &wuson(1)).expect("pair"), &settings, &[0.0, 0.5, 1.0])
            .expect("render");
    let never = std::sync::atomic::AtomicBool::new(false);
    let perfect = renders.perfect_morph();
    let hull = MultiviewSettings { mode: Multiview::Hull, tolerance: 0, ..Default::default() };
    let mut same = perfect.clone();
    let report = reconcile_morph(&mut same, &hull, &never).expect("reconcile").expect("a report");
    println!("renders of one shape: kept IoU per frame {:?}", report.kept_iou_min);
    assert!(report.kept_iou_min[1] > 0.9, "{report:?}");
    for (a, b) in same.views.iter().zip(&perfect.views) {
        assert_eq!(a.frames[0], b.frames[0], "the end frames are stage 1's renders and stay");
        assert_eq!(a.frames[2], b.frames[2]);
    }
    assert_eq!(same.settings["multiview"]["mode"], "hull");

    // View 0's middle mask (and frame) slid sideways by a tenth of the image, plus a ghost blob.
    let mut broken = perfect.clone();
    let img = broken.views[0].masks[1].clone();
    broken.views[0].masks[1] = image::GrayImage::from_fn(img.width(), img.height(), |x, y| {
        let ghost = (x as i32 - 6).pow(2) + (y as i32 - 6).pow(2) < 16;
        if ghost {
            image::Luma([255])
        } else if x >= 6 {
            *img.get_pixel(x - 6, y)
        } else {
            image::Luma([0])
        }
    });
    let f = broken.views[0].frames[1].clone();
    broken.views[0].frames[1] = image::RgbaImage::from_fn(f.width(), f.height(), |x, y| {
        if broken.views[0].masks[1].get_pixel(x, y).0[0] == 0 {
            image::Rgba([0, 0, 0, 255])
        } else if x >= 6 {
            *f.get_pixel(x - 6, y)
        } else {
            image::Rgba([90, 90, 40, 255])
        }
    });
    let truth_mask = |m: &srif_studio::pipeline::morph::MorphResult| m.views[0].masks[1].clone();
    let iou = |a: &image::GrayImage, b: &image::GrayImage| {
        let (mut i, mut u) = (0, 0);
        for (p, q) in a.pixels().zip(b.pixels()) {
            i += usize::from(p.0[0] > 127 && q.0[0] > 127);
            u += usize::from(p.0[0] > 127 || q.0[0] > 127);
        }
        i as f32 / u.max(1) as f32
    };
    let before = iou(&truth_mask(&broken), &truth_mask(&perfect));
    // The strict hull: the ghost is carved away by the other views.
    let mut fixed = broken.clone();
    reconcile_morph(&mut fixed, &hull, &never).expect("reconcile");
    // One view outvoted: the slid view is redrawn as the others' solid.
    let mut outvoted = broken.clone();
    reconcile_morph(&mut outvoted, &MultiviewSettings { tolerance: 1, ..hull }, &never).expect("reconcile");
    let after = iou(&truth_mask(&outvoted), &truth_mask(&perfect));
    let size = 64;
    let (c_broken, c_fixed) = (
        morph_consistency(&broken, size, consistency_grid(size)),
        morph_consistency(&fixed, size, consistency_grid(size)),
    );
    println!(
        "view 0 against its true mask: {before:.3} -> {after:.3}; frame consistency {:.3} -> {:.3}",
        c_broken[1].iou_min, c_fixed[1].iou_min
    );
    assert!(after > before + 0.2, "the disagreeing view is redrawn: {before} -> {after}");
    assert!(c_fixed[1].iou_min > 0.93 && c_fixed[1].iou_min > c_broken[1].iou_min + 0.05, "{c_fixed:?}");
    let (_, pieces) = srif_studio::pipeline::morph::classical::mask_components(
        &fixed.views[0].masks[1].pixels().map(|p| p.0[0] > 127).collect::<Vec<_>>(),
        64,
        64,
    );
    assert_eq!(pieces.len(), 1, "the ghost is gone: {pieces:?}");
    // Outside the new mask the frame is background.
    let (frame, mask) = (&fixed.views[0].frames[1], &fixed.views[0].masks[1]);
    assert!(frame.pixels().zip(mask.pixels()).all(|(c, m)| m.0[0] > 127 || c.0[..3] == [0, 0, 0]));

    // none: nothing changes but the record.
    let mut untouched = broken.clone();
    assert!(reconcile_morph(&mut untouched, &MultiviewSettings::off(), &never).expect("none").is_none());
    assert_eq!(untouched.views[0].masks[1], broken.views[0].masks[1]);
    assert_eq!(untouched.settings["multiview"]["mode"], "none");
    let cancelled = std::sync::atomic::AtomicBool::new(true);
    assert!(matches!(
        reconcile_morph(&mut broken.clone(), &hull, &cancelled),
        Err(srif_studio::pipeline::morph::MorphError::Cancelled)
    ));
}

fn wuson(pose: usize) -> Mesh {
    let path = std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join(format!("tests/data/gt-dev/wuson_anim0_t{pose:02}.obj"));
    // Normalised into the unit sphere, as the pipeline does (the hull's grid covers it).
    srif_studio::pipeline::inputs::load_shape(&path, false).expect("wuson").normalized.mesh
}

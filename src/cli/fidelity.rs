//! `srif bench --morph-fidelity`: stages 2 and 3 on pairs whose in-between shapes are known
//! (`pipeline::morph::fidelity`), at the sizes the issue measured (16 views at 128², 5 frames).

use anyhow::Result;
use srif_studio::pipeline::morph::MorphResult;
use srif_studio::pipeline::morph::classical::{Blend, ClassicalMorpher};
use srif_studio::pipeline::morph::consistency::{Multiview, MultiviewSettings, reconcile_morph};
use srif_studio::pipeline::morph::fidelity::{
    CloudFidelity, FrameFidelity, KnownPair, KnownRenders, cloud_fidelity, render_known, summarize,
};
use srif_studio::pipeline::splats::extract::ExtractSettings;
use srif_studio::pipeline::splats::run_splats;
use srif_studio::pipeline::splats::train::SplatSettings;
use srif_studio::pipeline::views::ViewsSettings;
use std::path::Path;
use std::sync::atomic::AtomicBool;

fn known_pairs(quick: bool) -> Vec<KnownPair> {
    let sub = if quick { 3 } else { 4 };
    let mut pairs = vec![KnownPair::ellipsoids(sub), KnownPair::translated(sub), KnownPair::rotated(sub)];
    // A same-topology pose pair (the bundled Wuson test meshes, each normalised as the pipeline
    // normalises its inputs): its vertex lerp is a sensible in-between.
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/gt-dev");
    let load =
        |name: &str| srif_studio::pipeline::inputs::load_shape(&dir.join(name), false).map(|s| s.normalized.mesh);
    match (load("wuson_anim0_bind.obj"), load("wuson_anim0_t00.obj")) {
        (Ok(a), Ok(b)) => match KnownPair::lerp("wuson lerp", &a, &b) {
            Ok(p) => pairs.push(p),
            Err(e) => eprintln!("skipping the Wuson pair: {e}"),
        },
        (Err(e), _) | (_, Err(e)) => eprintln!("skipping the Wuson pair: {e}"),
    }
    pairs
}

fn print_frames(label: &str, scores: &[FrameFidelity]) {
    println!("  {label}");
    println!("    frame  alpha  IoU mean  IoU min  pieces max  stray max  area ratio  colour err");
    for s in summarize(scores) {
        println!(
            "    {:>5}  {:>5.2}  {:>8.3}  {:>7.3}  {:>10}  {:>8.2}%  {:>10.3}  {:>10.3}",
            s.frame,
            s.alpha,
            s.iou_mean,
            s.iou_min,
            s.components_max,
            100.0 * s.stray_max,
            s.area_ratio_mean,
            s.colour_error_mean
        );
    }
}

/// What `--with-splats` fits.
pub struct SplatRuns {
    pub perfect_only: bool,
    pub seed: u64,
    /// The fit's dynamic iterations (None: `srif splats`' default).
    pub iterations: Option<usize>,
    pub behaviour: super::splats::SplatBehaviourArgs,
    /// Smoothing neighbourhoods to extract each fit's clouds again with (no refit).
    pub extract_smooth: Vec<usize>,
    /// Free-space tolerances to extract each fit's clouds again with, and how many views may
    /// disagree.
    pub extract_depth: Vec<f32>,
    pub extract_depth_disagreements: Vec<usize>,
    /// Transmittances at which to take each pixel's depth, extracting again.
    pub extract_depth_at: Vec<f32>,
    /// Extract again with each pixel's depth where its Gaussian peaks along the ray, at each of
    /// `extract_depth_at` (or the default transmittance).
    pub extract_ray_depth: bool,
    /// Extract again after polishing each frame's Gaussians this many steps.
    pub extract_polish: Vec<usize>,
}

fn clouds(
    renders: &KnownRenders,
    pair: &KnownPair,
    morph: &MorphResult,
    quick: bool,
    runs: &SplatRuns,
) -> Result<(Vec<CloudFidelity>, f32, f32)> {
    // An exact cloud of the same size (points spread over the true surface away from its
    // vertices, farthest-point sampled to the source's count), for scale: what perfect
    // extraction would score.
    for (j, &alpha) in renders.alphas.iter().enumerate() {
        let truth = pair.at(alpha);
        let n = pair.source().positions.len();
        let spread = srif_studio::pipeline::splats::train::initial_points(&truth.positions, &truth.faces, 4 * n, 7);
        let off_vertices = &spread[truth.positions.len().min(spread.len())..];
        let exact: Vec<glam::Vec3> = srif_studio::geometry::sampling::farthest_point_sampling(off_vertices, n, 0)
            .into_iter()
            .map(|i| off_vertices[i])
            .collect();
        let e = cloud_fidelity(&exact, &truth)?;
        if j == 0 || j + 1 == renders.alphas.len() {
            println!(
                "    exact cloud at frame {j}: cloud->surface {:.4}, surface->cloud {:.4}",
                e.to_surface, e.from_surface
            );
        }
    }
    let source = pair.source();
    let settings = runs.behaviour.apply(if quick {
        SplatSettings { iterations: 300, warmup: 100, gaussians: 3000, seed: runs.seed, ..Default::default() }
    } else {
        // `srif splats` at its defaults for in-betweens that are not the hull's (true
        // in-between renders, or the morph's own frames).
        let defaults = srif_studio::pipeline::stages::splats::FitSplats::per_view_fit();
        SplatSettings { seed: runs.seed, iterations: runs.iterations.unwrap_or(defaults.iterations), ..defaults }
    });
    let started = std::time::Instant::now();
    let result = run_splats(
        morph,
        &source.positions,
        &source.faces,
        &settings,
        &ExtractSettings::default(),
        None,
        &mut |_, _| {},
        &AtomicBool::new(false),
    )?;
    let seconds = started.elapsed().as_secs_f32();
    let mut out = Vec::new();
    for (j, cloud) in result.clouds.iter().enumerate() {
        out.push(cloud_fidelity(cloud, &pair.at(renders.alphas[j]))?);
        let c = &result.counts[j];
        println!(
            "    frame {j} extraction: {} unprojected, {} inside the masks, {} voxels, {} inliers, {} sampled",
            c.unprojected, c.inside_masks, c.voxels, c.inliers, c.sampled
        );
    }
    let per_frame = |values: &[f32]| values.iter().map(|v| format!("{v:.3}")).collect::<Vec<_>>().join(" ");
    let variants: Vec<(String, ExtractSettings)> = runs
        .extract_smooth
        .iter()
        .map(|&k| {
            (format!("smoothing over {k} neighbours"), ExtractSettings { smooth_neighbours: k, ..Default::default() })
        })
        .chain(runs.extract_depth.iter().flat_map(|&d| {
            runs.extract_depth_disagreements.iter().map(move |&n| {
                let extract = ExtractSettings { depth_tolerance: d, depth_disagreements: n, ..Default::default() };
                (format!("free space {d} (at most {n} views disagreeing)"), extract)
            })
        }))
        .chain(runs.extract_depth_at.iter().map(|&t| {
            (format!("depth at transmittance {t}"), ExtractSettings { depth_transmittance: t, ..Default::default() })
        }))
        .chain(runs.extract_ray_depth.then(|| ray_depth_variants(&runs.extract_depth_at)).into_iter().flatten())
        .chain(runs.extract_polish.iter().map(|&n| {
            (format!("polished {n} steps a frame"), ExtractSettings { polish_iterations: n, ..Default::default() })
        }))
        .collect();
    for (what, extract) in &variants {
        let extract_started = std::time::Instant::now();
        let again = srif_studio::pipeline::splats::extract_clouds(
            &result.model,
            morph,
            settings.size,
            source.positions.len(),
            extract,
        );
        let scored: Vec<CloudFidelity> = again
            .iter()
            .enumerate()
            .map(|(j, c)| cloud_fidelity(&c.points, &pair.at(renders.alphas[j])))
            .collect::<Result<_, _>>()?;
        let line = |f: &dyn Fn(&CloudFidelity) -> f32| {
            scored.iter().map(|c| format!("{:.4}", f(c))).collect::<Vec<_>>().join(" ")
        };
        println!(
            "    re-extracted, {what}: cloud->surface {}; surface->cloud {}; inside the masks and free space {}; {:.1} s",
            line(&|c| c.to_surface),
            line(&|c| c.from_surface),
            again.iter().map(|c| c.counts.inside_masks.to_string()).collect::<Vec<_>>().join(" "),
            extract_started.elapsed().as_secs_f32()
        );
    }
    let r = &result.report;
    println!(
        "    per frame: PSNR mean {} dB; mask IoU, worst view {} (the morph's consistency {})",
        per_frame(&r.psnr_mean_per_frame),
        per_frame(&r.mask_iou_min_per_frame),
        per_frame(&r.morph_consistency_min_per_frame)
    );
    Ok((out, r.psnr_mean, seconds))
}

/// The ray-depth extractions `--extract-ray-depth` asks for: at each transmittance given, or the
/// default one.
fn ray_depth_variants(at: &[f32]) -> Vec<(String, ExtractSettings)> {
    let at = if at.is_empty() { vec![ExtractSettings::default().depth_transmittance] } else { at.to_vec() };
    at.into_iter()
        .map(|t| {
            let extract = ExtractSettings { depth_transmittance: t, ray_depth: true, ..Default::default() };
            (format!("ray depth at transmittance {t}"), extract)
        })
        .collect()
}

fn print_clouds(label: &str, c: &[CloudFidelity], psnr: f32, seconds: f32) {
    println!("  splats on {label}: mean PSNR {psnr:.2} dB, {seconds:.0} s");
    println!("    frame  points  cloud->surface  surface->cloud  worst surface->cloud");
    for (j, f) in c.iter().enumerate() {
        println!(
            "    {j:>5}  {:>6}  {:>14.4}  {:>14.4}  {:>20.4}",
            f.points, f.to_surface, f.from_surface, f.from_surface_max
        );
    }
}

pub fn run(quick: bool, splats: Option<&SplatRuns>, only: Option<&str>, json: Option<&Path>) -> Result<()> {
    let ctx = srif_studio::render::GpuContext::headless()?;
    let (views, size) = if quick { (8, 96) } else { (16, 128) };
    let settings = ViewsSettings { views, size, ..Default::default() };
    let alphas = [0.0, 0.25, 0.5, 0.75, 1.0];
    println!(
        "== stages 2-3 on known answers: {views} views at {size}², {} frames, {} threads",
        alphas.len(),
        rayon::current_num_threads()
    );
    let mut report = Vec::new();
    for pair in known_pairs(quick) {
        if only.is_some_and(|name| !pair.name.contains(name)) {
            continue;
        }
        println!("{}:", pair.name);
        let renders = render_known(&ctx, &pair, &settings, &alphas)?;
        // The source render at every frame: what a morph must beat.
        let mut unmorphed = renders.perfect_morph();
        for v in &mut unmorphed.views {
            let (f0, m0) = (v.frames[0].clone(), v.masks[0].clone());
            v.frames.iter_mut().for_each(|f| *f = f0.clone());
            v.masks.iter_mut().for_each(|m| *m = m0.clone());
        }
        let mut entry = serde_json::json!({ "pair": pair.name, "views": views, "size": size, "alphas": alphas });
        let scores = renders.score(&unmorphed)?;
        print_frames("no morph (the source render at every frame)", &scores);
        entry["unmorphed"] = serde_json::to_value(&scores)?;
        let mut coherent_morph = None;
        for blend in [Blend::Splat, Blend::Coherent] {
            // The splat blend as the first morpher ran it (no frame-edge bound, no affine start).
            let morpher =
                if blend == Blend::Coherent { ClassicalMorpher::default() } else { ClassicalMorpher::first_morpher() };
            let started = std::time::Instant::now();
            let morph = renders.morph(&morpher)?;
            let seconds = started.elapsed().as_secs_f32();
            let scores = renders.score(&morph)?;
            let name = serde_json::to_value(blend)?.as_str().unwrap_or("?").to_string();
            print_frames(&format!("classical, {name} blend ({seconds:.1} s)"), &scores);
            if pair.name == "ellipsoids" {
                println!("    middle frame per view (camera: IoU / pieces):");
                let line: Vec<String> = scores
                    .iter()
                    .filter(|s| s.frame == 2)
                    .map(|s| format!("{:02}: {:.3}/{}", s.view, s.iou, s.components))
                    .collect();
                for chunk in line.chunks(8) {
                    println!("      {}", chunk.join("  "));
                }
            }
            entry[format!("classical_{name}")] = serde_json::to_value(&scores)?;
            if blend == Blend::Coherent {
                coherent_morph = Some(morph);
            }
        }
        // The coherent morph made multi-view consistent (stage 2's reconciliation): the strict hull
        // and one view outvoted.
        let mut reconciled_morph = None;
        if let Some(coherent) = &coherent_morph {
            for tolerance in [0, 1] {
                let mut m = coherent.clone();
                let started = std::time::Instant::now();
                let multiview = MultiviewSettings { mode: Multiview::Hull, tolerance, ..Default::default() };
                reconcile_morph(&mut m, &multiview, &AtomicBool::new(false))?;
                let seconds = started.elapsed().as_secs_f32();
                let scores = renders.score(&m)?;
                print_frames(&format!("coherent + multi-view hull, tolerance {tolerance} ({seconds:.1} s)"), &scores);
                if pair.name == "ellipsoids" {
                    let worst = scores.iter().filter(|s| s.frame == 2).map(|s| s.iou).fold(1.0f32, f32::min);
                    println!("    middle frame, worst view IoU {worst:.3}");
                }
                entry[format!("classical_coherent_hull_tolerance{tolerance}")] = serde_json::to_value(&scores)?;
                if tolerance == 0 {
                    reconciled_morph = Some(m);
                }
            }
        }
        if let Some(runs) = splats {
            let perfect = renders.perfect_morph();
            let (c, psnr, seconds) = clouds(&renders, &pair, &perfect, quick, runs)?;
            print_clouds("the true in-between renders", &c, psnr, seconds);
            entry["clouds_perfect"] = serde_json::json!({ "frames": c, "psnr_mean": psnr, "seconds": seconds });
            if let Some(m) = coherent_morph.as_ref().filter(|_| !runs.perfect_only) {
                let (c, psnr, seconds) = clouds(&renders, &pair, m, quick, runs)?;
                print_clouds("the classical (coherent) morph", &c, psnr, seconds);
                entry["clouds_classical"] = serde_json::json!({ "frames": c, "psnr_mean": psnr, "seconds": seconds });
            }
            if let Some(m) = reconciled_morph.as_ref().filter(|_| !runs.perfect_only) {
                let (c, psnr, seconds) = clouds(&renders, &pair, m, quick, runs)?;
                print_clouds("the coherent morph made multi-view consistent", &c, psnr, seconds);
                entry["clouds_reconciled"] = serde_json::json!({ "frames": c, "psnr_mean": psnr, "seconds": seconds });
            }
        }
        report.push(entry);
    }
    if let Some(path) = json {
        let text = serde_json::to_string_pretty(&report)?;
        srif_studio::geometry::io::atomic_write(path, |w| std::io::Write::write_all(w, text.as_bytes()))?;
        println!("figures written to {}", path.display());
    }
    Ok(())
}

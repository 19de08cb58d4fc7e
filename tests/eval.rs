//! Evaluation metrics: heat-method geodesics against analytic distances, and metrics of maps
//! with known values.

use glam::Vec3;
use srif_studio::eval::*;
use srif_studio::geometry::primitives::{grid, icosphere};

#[test]
fn heat_geodesics_on_a_plane_match_euclidean_distance() {
    let m = grid(41);
    let g = HeatGeodesics::new(&m, HEAT_TIME_FACTOR).unwrap();
    let source = 20 * 41 + 20; // the centre
    let d = g.distances_from(source);
    let c = m.positions[source];
    let (mut sum, mut count) = (0.0, 0);
    for (i, p) in m.positions.iter().enumerate() {
        let truth = p.distance(c) as f64;
        if truth > 0.1 && truth < 0.45 {
            sum += (d[i] - truth).abs() / truth;
            count += 1;
        }
    }
    let rel = sum / count as f64;
    eprintln!("plane: mean relative error {:.3}% over {count} vertices", rel * 100.0);
    assert!(rel < 0.03, "mean relative error {rel}");
    assert_eq!(d[source], 0.0);
}

#[test]
fn heat_geodesics_on_a_sphere_match_great_circle_distance() {
    let m = icosphere(4);
    let g = HeatGeodesics::new(&m, HEAT_TIME_FACTOR).unwrap();
    let d = g.distances_from(0);
    let p0 = m.positions[0];
    let err: f64 =
        m.positions.iter().zip(&d).map(|(p, &di)| (di - (p.dot(p0).clamp(-1.0, 1.0) as f64).acos()).abs()).sum::<f64>()
            / m.positions.len() as f64;
    eprintln!("sphere: mean absolute error {err:.4} (of distances up to pi)");
    assert!(err / std::f64::consts::PI < 0.02, "mean error {err}");
    assert!((g.area() - 4.0 * std::f64::consts::PI).abs() < 0.05 * 4.0 * std::f64::consts::PI);
}

#[test]
fn metrics_of_known_maps() {
    let m = icosphere(2);
    let n = m.positions.len();
    let identity: Vec<usize> = (0..n).collect();
    let g = HeatGeodesics::new(&m, HEAT_TIME_FACTOR).unwrap();
    let pairs: Vec<(usize, usize)> = (0..n).step_by(17).map(|i| (i, i)).collect();
    let errors = geodesic_errors(&g, &identity, &pairs).errors;
    assert!(errors.iter().all(|&e| e == 0.0), "identity map: zero error");
    assert_eq!(coverage(&identity, n), 1.0);
    assert_eq!(bijectivity(&m, &m, &identity, &identity), 0.0);
    // The cotangent formula gives the Dirichlet energy of the identity exactly: the area.
    assert!((dirichlet_energy(&m, &m, &identity) - 1.0).abs() < 1e-5);
    let constant = vec![3usize; n];
    assert_eq!(coverage(&constant, n), 1.0 / n as f64);
    assert_eq!(dirichlet_energy(&m, &m, &constant), 0.0);
    assert!(bijectivity(&m, &m, &constant, &constant) > 0.1);
    // A map onto the antipode: every error is half the great circle over sqrt(area).
    let antipode: Vec<usize> = m
        .positions
        .iter()
        .map(|p| {
            m.positions.iter().enumerate().min_by(|a, b| a.1.distance(-*p).total_cmp(&b.1.distance(-*p))).unwrap().0
        })
        .collect();
    let e = geodesic_errors(&g, &antipode, &pairs).errors;
    let expected = std::f64::consts::PI / (4.0 * std::f64::consts::PI).sqrt();
    let mean = e.iter().sum::<f64>() / e.len() as f64;
    assert!((mean - expected).abs() < 0.05 * expected, "{mean} vs {expected}");
    let curve = cumulative_curve(&[0.0, 0.1, 0.2, 0.3], &[0.05, 0.15, 0.25, 1.0]);
    assert_eq!(curve, vec![0.25, 0.5, 0.75, 1.0]);
    let _ = Vec3::ZERO;
}

fn data(name: &str) -> std::path::PathBuf {
    std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data").join(name)
}

/// Exact geodesics (MMP, pygeodesic) stored once by bench/peers/exact_geodesics.py.
#[test]
fn heat_geodesics_match_exact_geodesics_on_a_body() {
    use srif_studio::geometry::io::{LoadOptions, load_mesh};
    let fixture: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(data("gt-dev/mh_base_exact_geodesics.json")).unwrap()).unwrap();
    let mesh = load_mesh(&data("gt-dev/mh_base.obj"), &LoadOptions::default()).unwrap().mesh;
    assert_eq!(mesh.vertex_count() as u64, fixture["vertices"].as_u64().unwrap());
    let g = HeatGeodesics::new(&mesh, HEAT_TIME_FACTOR).unwrap();
    let probes: Vec<usize> =
        fixture["probes"].as_array().unwrap().iter().map(|v| v.as_u64().unwrap() as usize).collect();
    let (mut rel_sum, mut count, mut worst_mean) = (0.0, 0, 0.0f64);
    for (s, row) in fixture["sources"].as_array().unwrap().iter().zip(fixture["distances"].as_array().unwrap()) {
        let d = g.distances_from(s.as_u64().unwrap() as usize);
        let exact: Vec<f64> = row.as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).collect();
        let max = exact.iter().copied().fold(0.0, f64::max);
        let (mut sum, mut n) = (0.0, 0);
        for (&p, &e) in probes.iter().zip(&exact) {
            // Relative error is meaningless right next to the source.
            if e > 0.05 * max {
                sum += (d[p] - e).abs() / e;
                n += 1;
            }
        }
        worst_mean = worst_mean.max(sum / n as f64);
        rel_sum += sum;
        count += n;
    }
    let mean = rel_sum / count as f64;
    eprintln!(
        "MakeHuman body: heat vs exact geodesics, mean relative error {:.2}% (worst source {:.2}%)",
        100.0 * mean,
        100.0 * worst_mean
    );
    assert!(mean < 0.05, "mean relative error {mean}");
    assert!(worst_mean < 0.08, "worst per-source mean relative error {worst_mean}");
}

#[test]
fn geodesics_do_not_cross_components_and_errors_fall_back_to_euclidean() {
    let a = icosphere(2);
    let mut m = a.clone();
    let n = a.vertex_count();
    m.positions.extend(a.positions.iter().map(|p| *p + Vec3::new(5.0, 0.0, 0.0)));
    m.faces.extend(a.faces.iter().map(|f| f.map(|i| i + n as u32)));
    let g = HeatGeodesics::new(&m, HEAT_TIME_FACTOR).unwrap();
    let d = g.distances_from(0);
    assert!(d[..n].iter().all(|v| v.is_finite()));
    assert!(d[n..].iter().all(|v| v.is_infinite()));
    assert!(!g.connected(0, n) && g.connected(0, n - 1));
    // Map vertex 0 onto its copy on the other sphere: one cross-component match, error = 5 / sqrt(area).
    let mut s2t: Vec<usize> = (0..2 * n).collect();
    s2t[0] = n;
    let e = geodesic_errors(&g, &s2t, &[(0, 0), (1, 1)]);
    assert_eq!(e.cross_component, 1);
    assert!((e.errors[0] - 5.0 / g.area().sqrt()).abs() < 1e-4, "{:?}", e.errors);
    assert_eq!(e.errors[1], 0.0);
    let missing = geodesic_errors(&g, &s2t[..1], &[(0, 0), (1, 1)]);
    assert_eq!(missing.missing, 1);
    assert!(missing.errors[1].is_nan());
}

#[test]
fn pair_lists_and_landmark_files() {
    use srif_studio::eval::dataset::*;
    let dir = tempfile::tempdir().unwrap();
    let list = dir.path().join("pairs.txt");
    std::fs::write(&list, "# header\na.obj b.obj\n\n/abs/c.off d.off gt.txt  # dense truth\n1.off 2.off 1.vts 2.vts\n")
        .unwrap();
    let pairs = read_pair_list(&list).unwrap();
    assert_eq!(pairs.len(), 3);
    assert_eq!(pairs[0].source, dir.path().join("a.obj"));
    assert_eq!(pairs[0].truth, GroundTruth::Identity);
    assert_eq!(pairs[1].source, std::path::PathBuf::from("/abs/c.off"));
    assert_eq!(pairs[1].truth, GroundTruth::Map(dir.path().join("gt.txt")));
    assert!(matches!(&pairs[2].truth, GroundTruth::Landmarks { source, .. } if source == &dir.path().join("1.vts")));
    assert_eq!(pairs[0].name(), "a__b");
    std::fs::write(&list, "a.obj b.obj\nonly-one.obj\n").unwrap();
    let err = read_pair_list(&list).unwrap_err().to_string();
    assert!(err.contains(":2:"), "{err}");

    let m = icosphere(1);
    let lm = dir.path().join("m.vts");
    // A vertex index with trailing data (BIM style), a face + barycentric, a position.
    let f = m.faces[3];
    let p = m.positions[7] * 1.001;
    std::fs::write(&lm, format!("5 0.1 0.2 0.3\n3 0.1 0.7 0.2\n{} {} {}\n", p.x, p.y, p.z)).unwrap();
    let got = read_landmarks(&lm, &m, false).unwrap();
    assert_eq!(got, vec![5, f[1] as usize, 7]);
    std::fs::write(&lm, "6\n").unwrap();
    assert_eq!(read_landmarks(&lm, &m, true).unwrap(), vec![5]);
    std::fs::write(&lm, "999\n").unwrap();
    let err = read_landmarks(&lm, &m, false).unwrap_err().to_string();
    assert!(err.contains("out of range"), "{err}");
    std::fs::write(&lm, "abc\n").unwrap();
    assert!(read_landmarks(&lm, &m, false).is_err());
}

/// The CLI end to end on two Wuson pairs: a tiny registration plus a hand-made "method" whose
/// maps are the identity (the truth), so its scores are known exactly.
#[test]
fn srif_eval_on_a_two_pair_list_writes_every_output() {
    let dir = tempfile::tempdir().unwrap();
    let gt = data("gt-dev");
    let list = dir.path().join("pairs.txt");
    std::fs::write(
        &list,
        format!(
            "{0}/wuson_anim0_bind.obj {0}/wuson_anim0_t00.obj\n{0}/wuson_anim0_bind.obj {0}/wuson_anim0_t02.obj\n",
            gt.display()
        ),
    )
    .unwrap();
    let maps = dir.path().join("truth");
    let n = 2117;
    for pair in ["wuson_anim0_bind__wuson_anim0_t00", "wuson_anim0_bind__wuson_anim0_t02"] {
        std::fs::create_dir_all(maps.join(pair)).unwrap();
        let ids: String = (0..n).map(|i| format!("{i}\n")).collect();
        std::fs::write(maps.join(pair).join("s2t.txt"), &ids).unwrap();
        std::fs::write(maps.join(pair).join("t2s.txt"), &ids).unwrap();
        std::fs::write(maps.join(pair).join("time.txt"), "1.5\n").unwrap();
    }
    let out = dir.path().join("eval");
    let status = std::process::Command::new(env!("CARGO_BIN_EXE_srif"))
        .args(["eval", list.to_str().unwrap(), "--out", out.to_str().unwrap(), "--maps"])
        .arg(format!("truth={}", maps.display()))
        .args(["--steps", "15", "--points", "150", "--hidden", "16", "--samples", "25"])
        .status()
        .unwrap();
    assert!(status.success());
    for f in [
        "results.csv",
        "results.md",
        "curves.png",
        "curves/wuson_anim0_bind__wuson_anim0_t00.png",
        "runs/wuson_anim0_bind__wuson_anim0_t02/registered.obj",
    ] {
        assert!(out.join(f).is_file(), "{f} missing");
    }
    let csv = std::fs::read_to_string(out.join("results.csv")).unwrap();
    let rows: Vec<Vec<&str>> = csv.lines().skip(1).map(|l| l.split(',').collect()).collect();
    // Per pair: the truth, srif, and srif's flow before its refinement.
    assert_eq!(rows.len(), 6, "{csv}");
    assert_eq!(rows.iter().filter(|r| r[0] == "srif (before refinement)").count(), 2, "{csv}");
    for r in rows.iter().filter(|r| r[0] == "truth") {
        assert_eq!(r[2], "1.50");
        assert_eq!(r[4].parse::<f64>().unwrap(), 0.0, "the truth has no error");
        assert_eq!(r[7].parse::<f64>().unwrap(), 1.0, "coverage");
        assert_eq!(r[8].parse::<f64>().unwrap(), 0.0, "bijectivity");
    }
    for r in rows.iter().filter(|r| r[0] == "srif") {
        let e: f64 = r[4].parse().unwrap();
        assert!(e.is_finite() && e > 0.0, "a 15-step registration is not exact: {e}");
    }
    let md = std::fs::read_to_string(out.join("results.md")).unwrap();
    assert!(md.contains("| truth | 2 |") && md.contains("| srif | 2 |"), "{md}");
    let png = image::open(out.join("curves.png")).unwrap();
    assert_eq!((png.width(), png.height()), (720, 480));
}

/// `--pipeline full`: every stage of `srif run` per pair (tiny settings), the run folders kept
/// and resumed, the flow scored before and after its refinement; bad run flags refused first.
#[test]
fn srif_eval_pipeline_full_runs_every_stage_per_pair_and_resumes() {
    let dir = tempfile::tempdir().unwrap();
    let gt = data("gt-dev");
    let list = dir.path().join("pairs.txt");
    std::fs::write(&list, format!("{0}/wuson_anim0_bind.obj {0}/wuson_anim0_t01.obj\n", gt.display())).unwrap();
    let out = dir.path().join("eval");
    let flags = "--views 4 --size 48 --frames 4 --splat-iterations 30 --splat-warmup 10 --gaussians 300 --nodes 16 \
                 --splat-size 32 --flow-steps 12 --flow-hidden 16";
    let eval = |flags: &str| {
        std::process::Command::new(env!("CARGO_BIN_EXE_srif"))
            .args(["eval", list.to_str().unwrap(), "--out", out.to_str().unwrap(), "--samples", "20"])
            .args(["--pipeline", "full", "--run-flags", flags])
            .env("XDG_RUNTIME_DIR", std::env::var("XDG_RUNTIME_DIR").unwrap_or_else(|_| "/tmp".into()))
            .output()
            .unwrap()
    };
    let bad = eval("--views 5x");
    assert!(!bad.status.success());
    let err = String::from_utf8_lossy(&bad.stderr);
    assert!(err.contains("--run-flags") && err.contains("--views"), "{err}");
    assert!(!out.join("runs").exists(), "nothing ran before the flags were checked");

    let o = eval(flags);
    let log = String::from_utf8_lossy(&o.stderr).into_owned() + &String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success(), "{log}");
    let run = out.join("runs/wuson_anim0_bind__wuson_anim0_t01");
    for stage in ["views", "morph", "splats", "register"] {
        assert!(run.join(stage).join("stage.json").is_file(), "{stage} not finished:\n{log}");
    }
    assert_eq!(std::fs::read_dir(run.join("splats/tracks")).unwrap().count(), 4, "a track mesh per frame");
    assert!(log.contains("stages: views"), "the cost of each stage is printed:\n{log}");
    let csv = std::fs::read_to_string(out.join("results.csv")).unwrap();
    let methods: Vec<&str> = csv.lines().skip(1).map(|l| l.split(',').next().unwrap()).collect();
    assert_eq!(methods, ["srif full", "srif full (before refinement)"], "{csv}");
    for row in csv.lines().skip(1) {
        let e: f64 = row.split(',').nth(4).unwrap().parse().unwrap();
        assert!(e.is_finite() && e > 0.0 && e < 1.0, "{row}");
    }
    // Pairs already scored are skipped; a run folder whose result is gone resumes from its stages.
    std::fs::remove_dir_all(out.join("pairs")).unwrap();
    let again = eval(flags);
    let log = String::from_utf8_lossy(&again.stdout).into_owned();
    assert!(again.status.success());
    for stage in ["views", "morph", "splats", "flow"] {
        assert!(log.contains(&format!("{stage}: up to date")), "{stage} recomputed:\n{log}");
    }
}

/// The cross-category benchmark's own files: every pair loads, its landmark lists match line for
/// line and its part labels cover every vertex; mismatched files are refused by name.
#[test]
fn the_semantic_benchmark_pairs_load_with_landmarks_and_parts() {
    use srif_studio::eval::dataset::{GroundTruth, read_pair_list};
    use srif_studio::eval::harness::{EvalSettings, load_pair, part_accuracy, read_parts};
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("bench/semantic");
    let list = read_pair_list(&root.join("pairs.txt")).unwrap();
    assert!(list.len() >= 8, "at least 8 cross-category pairs");
    let settings = EvalSettings::default();
    for spec in &list {
        let data = load_pair(spec, &settings).unwrap_or_else(|e| panic!("{}: {e}", spec.name()));
        assert!((6..=15).contains(&data.truth.len()), "{}: {} landmarks", spec.name(), data.truth.len());
        let (ps, pt) = data.parts.as_ref().expect("part labels beside the landmarks");
        assert_eq!((ps.len(), pt.len()), (data.source.vertex_count(), data.target.vertex_count()));
        // The labels carry a part a researcher asks about on both sides.
        assert!(ps.iter().any(|l| l == "head") && pt.iter().any(|l| l == "head"), "{}", spec.name());
        // The truth's own landmark matches land in the same part, bar rules' edge cases.
        let same = data.truth.iter().filter(|&&(i, j)| ps[i] == pt[j]).count();
        assert!(
            same * 10 >= data.truth.len() * 7,
            "{}: {same} of {} landmarks in matching parts",
            spec.name(),
            data.truth.len()
        );
    }
    // Refusals name the file and say what is wrong.
    let dir = tempfile::tempdir().unwrap();
    let spec = &list[0];
    let GroundTruth::Landmarks { source, target } = &spec.truth else { panic!("landmark pairs") };
    let short = dir.path().join("short.vts");
    std::fs::write(&short, std::fs::read_to_string(target).unwrap().lines().take(3).collect::<Vec<_>>().join("\n"))
        .unwrap();
    let bad = srif_studio::eval::dataset::PairSpec {
        truth: GroundTruth::Landmarks { source: source.clone(), target: short.clone() },
        ..spec.clone()
    };
    let err = load_pair(&bad, &settings).err().expect("count mismatch refused").to_string();
    assert!(err.contains("short.vts") && err.contains("landmarks"), "{err}");
    let parts = dir.path().join("p.parts");
    std::fs::write(&parts, "# two labels\nhead\nbody\n").unwrap();
    let err = read_parts(&parts, 3).unwrap_err().to_string();
    assert!(err.contains("p.parts") && err.contains("2 part labels") && err.contains("3 vertices"), "{err}");
    let labels = |v: &[&str]| v.iter().map(|s| s.to_string()).collect::<Vec<_>>();
    let (a, b) = (labels(&["head", "leg", "body"]), labels(&["body", "head", "leg"]));
    assert_eq!(part_accuracy(&a, &b, &[1, 2, 0]), 1.0);
    assert!((part_accuracy(&a, &b, &[0, 2, 0]) - 2.0 / 3.0).abs() < 1e-12);
}

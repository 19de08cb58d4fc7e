//! The benchmark harness behind `srif eval`: load a pair with its ground truth, score maps
//! (this project's registration or a peer's files) with the paper's metrics, and write the
//! CSV, Markdown and PNG outputs.

use super::dataset::{GroundTruth, PairSpec, read_landmarks};
use super::{EvalError, HeatGeodesics, bijectivity, coverage, cumulative_curve, dirichlet_energy, geodesic_errors};
use crate::geometry::Mesh;
use crate::geometry::io::{LoadOptions, atomic_write, load_mesh};
use crate::geometry::sampling::farthest_point_sampling;
use crate::pipeline::register::read_map;
use std::path::Path;

/// Evaluation settings that do not depend on the method.
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize, PartialEq)]
pub struct EvalSettings {
    /// With a dense ground truth (identity or a map file), the errors are measured at this
    /// many source vertices spread by farthest point sampling (each needs one heat solve).
    pub samples: usize,
    /// Landmark files count from 1.
    pub one_based_landmarks: bool,
    /// Thresholds of the cumulative error curve (normalised geodesic error).
    pub thresholds: Vec<f64>,
}

impl Default for EvalSettings {
    fn default() -> Self {
        EvalSettings {
            samples: 200,
            one_based_landmarks: false,
            thresholds: (0..=100).map(|k| k as f64 * 0.0025).collect(),
        }
    }
}

/// A pair ready to score: both meshes as their files order the vertices (no welding, so the
/// ground truth's indices stay valid), the target's geodesics and the evaluation pairs.
pub struct PairData {
    pub spec: PairSpec,
    pub source: Mesh,
    pub target: Mesh,
    pub geodesics: HeatGeodesics,
    /// (source vertex, its true target vertex).
    pub truth: Vec<(usize, usize)>,
    /// Per-vertex part labels of both meshes (`NAME.parts` beside landmark files), when given.
    pub parts: Option<(Vec<String>, Vec<String>)>,
}

/// A `.parts` file: one label per vertex in the file's order (`#` comments and blank lines
/// skipped), `count` of them.
pub fn read_parts(path: &Path, count: usize) -> Result<Vec<String>, EvalError> {
    let text = std::fs::read_to_string(path).map_err(|e| io_err(path, e))?;
    let labels: Vec<String> = text
        .lines()
        .map(|l| l.split('#').next().unwrap_or("").trim())
        .filter(|l| !l.is_empty())
        .map(str::to_string)
        .collect();
    if labels.len() != count {
        return Err(EvalError::Bad(format!(
            "{}: {} part labels for a mesh of {count} vertices",
            path.display(),
            labels.len()
        )));
    }
    Ok(labels)
}

/// Share of source vertices whose match carries the same part label.
pub fn part_accuracy(source_parts: &[String], target_parts: &[String], s2t: &[usize]) -> f64 {
    let hits = s2t
        .iter()
        .enumerate()
        .filter(|&(i, &j)| source_parts.get(i).is_some_and(|a| target_parts.get(j) == Some(a)))
        .count();
    hits as f64 / s2t.len().max(1) as f64
}

pub fn load_pair(spec: &PairSpec, settings: &EvalSettings) -> Result<PairData, EvalError> {
    let load =
        |p: &Path| load_mesh(p, &LoadOptions::default()).map(|l| l.mesh).map_err(|e| EvalError::Bad(e.to_string()));
    let source = load(&spec.source)?;
    let target = load(&spec.target)?;
    let (ns, nt) = (source.vertex_count(), target.vertex_count());
    let dense = |gt: Vec<usize>| -> Vec<(usize, usize)> {
        let picks = farthest_point_sampling(&source.positions, settings.samples.min(ns), 0);
        picks.into_iter().map(|p| (p, gt[p])).collect()
    };
    let truth = match &spec.truth {
        GroundTruth::Identity => {
            if ns != nt {
                return Err(EvalError::Bad(format!(
                    "{}: without a ground-truth file the meshes must share their vertex order, but they have {ns} and {nt} vertices",
                    spec.name()
                )));
            }
            dense((0..ns).collect())
        }
        GroundTruth::Map(path) => {
            let gt = read_map(path, nt).map_err(|e| EvalError::Bad(e.to_string()))?;
            if gt.len() != ns {
                return Err(EvalError::Bad(format!(
                    "{}: {} entries for {ns} source vertices",
                    path.display(),
                    gt.len()
                )));
            }
            dense(gt)
        }
        GroundTruth::Landmarks { source: ls, target: lt } => {
            let a = read_landmarks(ls, &source, settings.one_based_landmarks)?;
            let b = read_landmarks(lt, &target, settings.one_based_landmarks)?;
            if a.len() != b.len() {
                return Err(EvalError::Bad(format!(
                    "{} has {} landmarks but {} has {}",
                    ls.display(),
                    a.len(),
                    lt.display(),
                    b.len()
                )));
            }
            a.into_iter().zip(b).collect()
        }
    };
    // Part labels ride with landmark files: NAME.parts beside NAME.vts.
    let parts = match &spec.truth {
        GroundTruth::Landmarks { source: ls, target: lt } => {
            let (ps, pt) = (ls.with_extension("parts"), lt.with_extension("parts"));
            if ps.is_file() && pt.is_file() { Some((read_parts(&ps, ns)?, read_parts(&pt, nt)?)) } else { None }
        }
        _ => None,
    };
    let geodesics = HeatGeodesics::new(&target, super::HEAT_TIME_FACTOR)?;
    Ok(PairData { spec: spec.clone(), source, target, geodesics, truth, parts })
}

/// NaN (no finite error) stored as null in JSON and read back as NaN.
mod nan_as_null {
    use serde::{Deserialize, Deserializer, Serializer};
    pub(crate) fn serialize<S: Serializer>(v: &f64, s: S) -> Result<S::Ok, S::Error> {
        if v.is_finite() { s.serialize_f64(*v) } else { s.serialize_none() }
    }
    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
        Ok(Option::<f64>::deserialize(d)?.unwrap_or(f64::NAN))
    }
}

/// One method's scores on one pair.
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize, PartialEq)]
pub struct MapScore {
    pub method: String,
    pub pair: String,
    pub seconds: Option<f64>,
    pub landmarks: usize,
    #[serde(with = "nan_as_null")]
    pub mean_error: f64,
    #[serde(with = "nan_as_null")]
    pub median_error: f64,
    /// Share of matches with a normalised geodesic error under 0.05.
    pub under_005: f64,
    pub coverage: f64,
    /// None when the method gave no target-to-source map.
    pub bijectivity: Option<f64>,
    pub dirichlet: f64,
    /// Matches that landed on a different connected component than the truth.
    pub cross_component: usize,
    pub missing: usize,
    /// The cumulative error curve at the settings' thresholds.
    pub curve: Vec<f64>,
    /// Share of source vertices mapped into their own part, when the pair has part labels.
    #[serde(default)]
    pub part_accuracy: Option<f64>,
}

pub fn score_map(
    data: &PairData,
    method: &str,
    s2t: &[usize],
    t2s: Option<&[usize]>,
    seconds: Option<f64>,
    settings: &EvalSettings,
) -> MapScore {
    let g = geodesic_errors(&data.geodesics, s2t, &data.truth);
    let mut finite: Vec<f64> = g.errors.iter().copied().filter(|e| e.is_finite()).collect();
    finite.sort_by(f64::total_cmp);
    let mean = if finite.is_empty() { f64::NAN } else { finite.iter().sum::<f64>() / finite.len() as f64 };
    let median = finite.get(finite.len() / 2).copied().unwrap_or(f64::NAN);
    let under = cumulative_curve(&g.errors, &[0.05])[0];
    MapScore {
        method: method.to_string(),
        pair: data.spec.name(),
        seconds,
        landmarks: data.truth.len(),
        mean_error: mean,
        median_error: median,
        under_005: under,
        coverage: coverage(s2t, data.target.vertex_count()),
        bijectivity: t2s.map(|t2s| bijectivity(&data.source, &data.target, s2t, t2s)),
        dirichlet: dirichlet_energy(&data.source, &data.target, s2t),
        cross_component: g.cross_component,
        missing: g.missing,
        curve: cumulative_curve(&g.errors, &settings.thresholds),
        part_accuracy: data.parts.as_ref().map(|(a, b)| part_accuracy(a, b, s2t)),
    }
}

/// Read a method's maps for a pair from `dir/<pair>/s2t.txt` (required), `t2s.txt` and
/// `time.txt` (optional), as bench/peers/run_peers.py writes them.
/// A method's s2t map, its t2s map if it wrote one, and its seconds if it recorded them.
pub(crate) type MethodMaps = (Vec<usize>, Option<Vec<usize>>, Option<f64>);

pub fn read_method_maps(dir: &Path, data: &PairData) -> Result<MethodMaps, EvalError> {
    let pair_dir = dir.join(data.spec.name());
    if let Ok(why) = std::fs::read_to_string(pair_dir.join("failed.txt")) {
        return Err(EvalError::Bad(format!("the method failed on this pair: {}", why.trim())));
    }
    let (s2t, t2s) = read_maps_in(&pair_dir, data, "")?;
    let seconds = std::fs::read_to_string(pair_dir.join("time.txt")).ok().and_then(|t| t.trim().parse().ok());
    Ok((s2t, t2s, seconds))
}

/// `dir/s2t{suffix}.txt` (required) and `dir/t2s{suffix}.txt` (when there and of the target's
/// length), checked against the pair's vertex counts: a registration folder's maps
/// (`register` writes the flow's own as `s2t_flow.txt`).
pub fn read_maps_in(dir: &Path, data: &PairData, suffix: &str) -> Result<(Vec<usize>, Option<Vec<usize>>), EvalError> {
    let bad = |e: crate::pipeline::register::RegisterError| EvalError::Bad(e.to_string());
    let s2t_path = dir.join(format!("s2t{suffix}.txt"));
    let s2t = read_map(&s2t_path, data.target.vertex_count()).map_err(bad)?;
    if s2t.len() != data.source.vertex_count() {
        return Err(EvalError::Bad(format!(
            "{}: {} entries for {} source vertices",
            s2t_path.display(),
            s2t.len(),
            data.source.vertex_count()
        )));
    }
    let t2s_path = dir.join(format!("t2s{suffix}.txt"));
    let t2s = if t2s_path.exists() {
        let m = read_map(&t2s_path, data.source.vertex_count()).map_err(bad)?;
        (m.len() == data.target.vertex_count()).then_some(m)
    } else {
        None
    };
    Ok((s2t, t2s))
}

fn fmt_opt(v: Option<f64>, digits: usize) -> String {
    v.map_or_else(|| "-".into(), |v| format!("{v:.digits$}"))
}

/// Per-method means over the pairs it was scored on.
pub(crate) struct MethodSummary {
    pub method: String,
    pub pairs: usize,
    pub seconds: Option<f64>,
    pub mean_error: f64,
    pub under_005: f64,
    pub coverage: f64,
    pub bijectivity: Option<f64>,
    pub dirichlet: f64,
    pub curve: Vec<f64>,
    /// Mean over the pairs with part labels, and how many had them.
    pub part_accuracy: Option<(f64, usize)>,
}

fn summarise(scores: &[MapScore]) -> Vec<MethodSummary> {
    let mut methods: Vec<String> = Vec::new();
    for s in scores {
        if !methods.contains(&s.method) {
            methods.push(s.method.clone());
        }
    }
    methods
        .into_iter()
        .map(|m| {
            let rows: Vec<&MapScore> = scores.iter().filter(|s| s.method == m).collect();
            let n = rows.len() as f64;
            let mean = |f: &dyn Fn(&MapScore) -> f64| rows.iter().map(|r| f(r)).sum::<f64>() / n;
            let mean_opt = |f: &dyn Fn(&MapScore) -> Option<f64>| -> Option<f64> {
                let v: Option<Vec<f64>> = rows.iter().map(|r| f(r)).collect();
                v.map(|v| v.iter().sum::<f64>() / n)
            };
            let len = rows.first().map_or(0, |r| r.curve.len());
            let curve = (0..len).map(|k| rows.iter().map(|r| r.curve[k]).sum::<f64>() / n).collect();
            MethodSummary {
                pairs: rows.len(),
                seconds: mean_opt(&|r| r.seconds),
                mean_error: mean(&|r| r.mean_error),
                under_005: mean(&|r| r.under_005),
                coverage: mean(&|r| r.coverage),
                bijectivity: mean_opt(&|r| r.bijectivity),
                dirichlet: mean(&|r| r.dirichlet),
                part_accuracy: {
                    let v: Vec<f64> = rows.iter().filter_map(|r| r.part_accuracy).collect();
                    (!v.is_empty()).then(|| (v.iter().sum::<f64>() / v.len() as f64, v.len()))
                },
                curve,
                method: m,
            }
        })
        .collect()
}

fn io_err(path: &Path, e: impl std::fmt::Display) -> EvalError {
    EvalError::Bad(format!("{}: {e}", path.display()))
}

/// Write `results.csv` (one row per method and pair), `results.md` (summary and per-pair
/// tables), `curves.png` (mean cumulative curve per method) and `curves/<pair>.png`.
pub(crate) fn write_outputs(
    out: &Path,
    scores: &[MapScore],
    settings: &EvalSettings,
    failures: &[String],
) -> Result<(), EvalError> {
    std::fs::create_dir_all(out.join("curves")).map_err(|e| io_err(out, e))?;
    let csv_path = out.join("results.csv");
    let mut csv = String::from(
        "method,pair,seconds,landmarks,mean_error,median_error,under_0.05,coverage,bijectivity,dirichlet,cross_component,missing,part_accuracy\n",
    );
    for s in scores {
        csv += &format!(
            "{},{},{},{},{:.6},{:.6},{:.4},{:.4},{},{:.4},{},{},{}\n",
            s.method,
            s.pair,
            fmt_opt(s.seconds, 2),
            s.landmarks,
            s.mean_error,
            s.median_error,
            s.under_005,
            s.coverage,
            fmt_opt(s.bijectivity, 6),
            s.dirichlet,
            s.cross_component,
            s.missing,
            fmt_opt(s.part_accuracy, 4)
        );
    }
    atomic_write(&csv_path, |w| std::io::Write::write_all(w, csv.as_bytes())).map_err(|e| io_err(&csv_path, e))?;

    let summary = summarise(scores);
    let mut md = String::from(
        "| method | pairs | time (s) | mean error | share < 0.05 | coverage | bijectivity | Dirichlet | right part |\n|---|---|---|---|---|---|---|---|---|\n",
    );
    for m in &summary {
        let parts = m.part_accuracy.map_or_else(
            || "-".to_string(),
            |(a, n)| {
                if n < m.pairs { format!("{:.1} % ({n} pairs)", 100.0 * a) } else { format!("{:.1} %", 100.0 * a) }
            },
        );
        md += &format!(
            "| {} | {} | {} | {:.4} | {:.1} % | {:.3} | {} | {:.3} | {parts} |\n",
            m.method,
            m.pairs,
            fmt_opt(m.seconds, 1),
            m.mean_error,
            100.0 * m.under_005,
            m.coverage,
            fmt_opt(m.bijectivity, 4),
            m.dirichlet
        );
    }
    md += "\nErrors are geodesic distances on the target between the mapped point and the true match, divided by sqrt(area of the target), averaged over the evaluation points of each pair, then over pairs. Coverage: share of target vertices hit by the source-to-target map. Bijectivity: mean round-trip displacement S->T->S and T->S->T over sqrt(area) (0 is a bijection). Dirichlet: energy of the map's target coordinates with the source's cotangent weights, over the target's area. Right part: share of source vertices mapped into the part (head, legs, tail, body, ...) their own label names, on pairs with `.parts` files.\n\n";
    md += "| pair | method | time (s) | points | mean error | median | share < 0.05 | coverage | bijectivity | cross-component | right part |\n|---|---|---|---|---|---|---|---|---|---|---|\n";
    for s in scores {
        md += &format!(
            "| {} | {} | {} | {} | {:.4} | {:.4} | {:.1} % | {:.3} | {} | {} | {} |\n",
            s.pair,
            s.method,
            fmt_opt(s.seconds, 1),
            s.landmarks,
            s.mean_error,
            s.median_error,
            100.0 * s.under_005,
            s.coverage,
            fmt_opt(s.bijectivity, 4),
            s.cross_component,
            s.part_accuracy.map_or_else(|| "-".to_string(), |a| format!("{:.1} %", 100.0 * a))
        );
    }
    if !failures.is_empty() {
        md += "\nNot scored:\n\n";
        for f in failures {
            md += &format!("- {f}\n");
        }
    }
    let md_path = out.join("results.md");
    atomic_write(&md_path, |w| std::io::Write::write_all(w, md.as_bytes())).map_err(|e| io_err(&md_path, e))?;

    let most = summary.iter().map(|m| m.pairs).max().unwrap_or(0);
    let all: Vec<(String, Vec<f64>)> = summary
        .iter()
        .map(|m| {
            let name =
                if m.pairs < most { format!("{} ({} of {most} pairs)", m.method, m.pairs) } else { m.method.clone() };
            (name, m.curve.clone())
        })
        .collect();
    super::plot::write_curves_png(
        &out.join("curves.png"),
        "Cumulative geodesic error, mean over pairs",
        &settings.thresholds,
        &all,
    )?;
    let mut pairs: Vec<&str> = Vec::new();
    for s in scores {
        if !pairs.contains(&s.pair.as_str()) {
            pairs.push(&s.pair);
        }
    }
    for p in pairs {
        let curves: Vec<(String, Vec<f64>)> =
            scores.iter().filter(|s| s.pair == p).map(|s| (s.method.clone(), s.curve.clone())).collect();
        super::plot::write_curves_png(&out.join("curves").join(format!("{p}.png")), p, &settings.thresholds, &curves)?;
    }
    Ok(())
}

/// Run this project's registration on a pair (no welding, so the maps index the files'
/// vertices) and write the run to `run_dir`; returns the maps and the wall time.
pub fn register_pair(
    spec: &PairSpec,
    options: &crate::pipeline::register::RegisterOptions,
    run_dir: &Path,
    on_progress: &mut dyn FnMut(
        &crate::pipeline::flow::TrainProgress,
        Option<&crate::pipeline::flow::weights::FlowWeights>,
    ),
    cancel: &std::sync::atomic::AtomicBool,
) -> Result<(Vec<usize>, Vec<usize>, f64), EvalError> {
    use crate::pipeline::inputs::load_shape;
    let start = std::time::Instant::now();
    let source = load_shape(&spec.source, false).map_err(EvalError::Bad)?;
    let target = load_shape(&spec.target, false).map_err(EvalError::Bad)?;
    let result = crate::pipeline::register::register(&source, &target, options, run_dir, on_progress, cancel)
        .map_err(|e| EvalError::Bad(e.to_string()))?;
    if result.outcome.cancelled {
        return Err(EvalError::Bad("cancelled".into()));
    }
    let seconds = start.elapsed().as_secs_f64();
    // The run folder then scores again with `--maps NAME=RUNS --no-register`, time included.
    let time_path = run_dir.join("time.txt");
    atomic_write(&time_path, |w| std::io::Write::write_all(w, format!("{seconds:.3}\n").as_bytes()))
        .map_err(|e| io_err(&time_path, e))?;
    Ok((result.source_to_target, result.target_to_source, seconds))
}

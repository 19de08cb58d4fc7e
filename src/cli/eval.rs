//! `srif eval`: registrations scored against ground truth with the paper's metrics.

use super::{FlowArgs, RefineArgs};
use anyhow::{Result, bail};
use srif_studio::eval::harness::EvalSettings;
use srif_studio::eval::shard::Shard;
use srif_studio::pipeline::register::RegisterOptions;
use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;

#[derive(clap::Args)]
pub struct EvalArgs {
    /// Pair list: "source target [gt-map | source-landmarks target-landmarks]" per line.
    #[arg(required_unless_present = "merge")]
    pub pairs: Option<PathBuf>,
    #[arg(long, required_unless_present = "merge")]
    pub out: Option<PathBuf>,
    /// Run only shard K of N (pair i goes to shard i mod N + 1), or "slurm" for the array
    /// task's own (SLURM_ARRAY_TASK_ID / SLURM_ARRAY_TASK_COUNT). Shards write one result per
    /// pair; `--merge DIR` writes the tables. Without it the whole list runs and is merged.
    #[arg(long)]
    pub shard: Option<String>,
    /// Write the tables and plots of an evaluation folder from its per-pair results (the
    /// shards' output), listing the pairs that have none yet.
    #[arg(long, value_name = "DIR", conflicts_with_all = ["pairs", "shard"])]
    pub merge: Option<PathBuf>,
    /// Another method's maps, NAME=DIR with DIR/<source>__<target>/s2t.txt (+ t2s.txt,
    /// time.txt), as bench/peers/run_peers.py writes them. Repeatable.
    #[arg(long)]
    pub maps: Vec<String>,
    /// Only score the --maps, do not run this project's registration.
    #[arg(long)]
    pub no_register: bool,
    /// Evaluation points per pair when the ground truth is dense.
    #[arg(long, default_value_t = 200)]
    pub samples: usize,
    /// Landmark files count vertices from 1.
    #[arg(long)]
    pub one_based: bool,
    #[command(flatten)]
    pub refine: RefineArgs,
    /// Scale and centre each target to its source's surface area and centroid first.
    #[arg(long)]
    pub match_area: bool,
    #[command(flatten)]
    pub flow: FlowArgs,
    /// flow: the flow and its refinement alone, from the flags above (no views, morph or
    /// splats); full: every stage of `srif run` per pair (views -> morph -> splats -> flow and
    /// refinement) at `srif run`'s settings, resumable in OUT/runs/<pair>. Both also score the
    /// flow's own result before the refinement.
    #[arg(long, value_enum, default_value_t = PipelineArg::Flow)]
    pub pipeline: PipelineArg,
    /// With --pipeline full: `srif run` flags for every pair, e.g. "--views 8 --flow-steps 400".
    #[arg(long, allow_hyphen_values = true)]
    pub run_flags: Option<String>,
    /// With --pipeline flow: render each pair's views (`srif run`'s: 16 at 256²) and take this
    /// many matches lifted from their 2-D flows as soft landmarks (see `srif register
    /// --views`); the matches' own map is scored as well (0: off).
    #[arg(long, default_value_t = 0)]
    pub lift_landmarks: usize,
    #[command(flatten)]
    pub lift: super::register::LiftArgs,
}

#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum PipelineArg {
    Flow,
    Full,
}

/// What registers each pair.
enum Runner {
    /// `register` with these options.
    Flow(Box<RegisterOptions>),
    /// `srif run` with these flags after its positional arguments.
    Full(Vec<String>),
}

/// `srif run`'s flags as a command line parses them: the same defaults as `srif run`.
#[derive(clap::Parser)]
struct RunCommandLine {
    #[command(flatten)]
    run: super::run::RunArgs,
}

fn run_args_for(
    spec: &srif_studio::eval::dataset::PairSpec,
    out: &Path,
    flags: &[String],
) -> Result<super::run::RunArgs> {
    use clap::Parser;
    let mut argv: Vec<std::ffi::OsString> =
        vec!["srif run".into(), spec.source.clone().into(), spec.target.clone().into()];
    argv.extend(["--out".into(), out.as_os_str().to_owned()]);
    argv.extend(flags.iter().map(Into::into));
    RunCommandLine::try_parse_from(argv)
        .map(|c| c.run)
        .map_err(|e| anyhow::anyhow!("--run-flags: {}", e.to_string().trim()))
}

/// Seconds each stage of a run folder took when it was made (a resumed run still counts what
/// its skipped stages cost), in pipeline order.
fn stage_seconds(run_dir: &Path) -> Vec<(String, f64)> {
    srif_studio::pipeline::stages::registry::RUN_REGISTRY
        .iter()
        .map(|entry| entry.info)
        .filter_map(|stage| {
            let record = srif_studio::pipeline::run_folder::read_stage_record(&run_dir.join(stage.folder))?;
            Some((stage.folder.to_string(), record.seconds))
        })
        .collect()
}

pub fn run(args: EvalArgs) -> Result<()> {
    let EvalArgs {
        pairs,
        out,
        shard,
        merge,
        maps,
        no_register,
        samples,
        one_based,
        refine,
        match_area,
        flow,
        pipeline,
        run_flags,
        lift_landmarks,
        lift,
    } = args;
    if let Some(dir) = merge {
        return merge_and_report(&dir);
    }
    let (Some(pairs), Some(out)) = (pairs, out) else { bail!("give PAIRS and --out (or --merge DIR)") };
    let shard = match shard.as_deref() {
        None => Shard::ALL,
        Some(s) => Shard::parse(s, &|k| std::env::var(k).ok())?,
    };
    run_eval(
        &pairs,
        &out,
        shard,
        &maps,
        no_register,
        EvalSettings { samples, one_based_landmarks: one_based, ..Default::default() },
        match pipeline {
            PipelineArg::Flow if run_flags.is_some() => bail!("--run-flags is for --pipeline full"),
            PipelineArg::Flow => Runner::Flow(Box::new(RegisterOptions {
                flow: flow.settings(),
                refine: refine.settings(),
                match_area,
                lift_landmarks,
                lift: lift.settings(),
                ..Default::default()
            })),
            PipelineArg::Full if lift_landmarks > 0 => {
                bail!("--lift-landmarks is for --pipeline flow (pass it to srif run with --run-flags)")
            }
            PipelineArg::Full => {
                Runner::Full(run_flags.unwrap_or_default().split_whitespace().map(str::to_string).collect())
            }
        },
    )
}

/// A pair's views as `srif run` renders them (its default settings, the files as given, not
/// welded, as the flow pipeline loads them), into `dir`.
fn render_pair_views(spec: &srif_studio::eval::dataset::PairSpec, dir: &Path) -> Result<PathBuf> {
    let ctx = srif_studio::render::GpuContext::headless()?;
    let settings = srif_studio::pipeline::run_folder::RunSettings::default().views;
    srif_studio::pipeline::views::render_and_write_views(
        &ctx,
        &spec.source,
        &spec.target,
        dir,
        &settings,
        Default::default(),
        false,
        &mut |_, _| {},
        &AtomicBool::new(false),
    )?;
    Ok(dir.to_path_buf())
}

fn merge_and_report(out: &Path) -> Result<()> {
    let m = srif_studio::eval::shard::merge(out)?;
    if !m.missing.is_empty() {
        eprintln!("{} pairs have no result yet: {}", m.missing.len(), m.missing.join(", "));
    }
    println!("merged {} scores from {} pairs; wrote {}", m.scores, m.pairs_done, out.join("results.md").display());
    Ok(())
}

fn run_eval(
    pairs: &Path,
    out: &Path,
    shard: Shard,
    maps: &[String],
    no_register: bool,
    settings: EvalSettings,
    runner: Runner,
) -> Result<()> {
    use srif_studio::eval::dataset::read_pair_list;
    use srif_studio::eval::harness::{load_pair, read_maps_in, read_method_maps, register_pair, score_map};
    use srif_studio::eval::shard::{Plan, new_pair_result, read_pair_result, write_pair_result, write_plan};
    let list = read_pair_list(pairs)?;
    let peers: Vec<(String, PathBuf)> = maps
        .iter()
        .map(|m| match m.split_once('=') {
            Some((name, dir)) if !name.is_empty() && !dir.is_empty() => Ok((name.to_string(), PathBuf::from(dir))),
            _ => Err(anyhow::anyhow!("--maps takes NAME=DIR, not '{m}'")),
        })
        .collect::<Result<_>>()?;
    if no_register && peers.is_empty() {
        bail!("nothing to score: --no-register without --maps");
    }
    // Flags are checked on the first pair before anything runs.
    if let (Runner::Full(flags), Some(first)) = (&runner, list.first()) {
        run_args_for(first, &out.join("runs").join(first.name()), flags)?;
    }
    let (method, run_settings) = match &runner {
        Runner::Flow(o) => (if o.refine.is_some() { "srif" } else { "srif (flow only)" }, {
            let mut settings = serde_json::json!({ "pipeline": "flow", "flow": o.flow, "refine": o.refine });
            // Only when on, so evaluations made before lifted landmarks keep their plan key.
            if o.lift_landmarks > 0 {
                settings["lift_landmarks"] = o.lift_landmarks.into();
                settings["lift"] = serde_json::to_value(o.lift).unwrap_or_default();
            }
            settings
        }),
        Runner::Full(flags) => ("srif full", serde_json::json!({ "pipeline": "full", "run_flags": flags })),
    };
    let before_refinement = format!("{method} (before refinement)");
    let lift_alone = format!("{method} (lifted matches alone)");
    let plan = Plan::new(
        list.iter().map(|s| s.name()).collect(),
        settings.clone(),
        serde_json::json!({ "run": run_settings, "register": !no_register, "maps": peers }),
    );
    write_plan(out, &plan)?;
    let mut ran = 0;
    for (k, spec) in list.iter().enumerate() {
        if !shard.owns(k) {
            continue;
        }
        let name = spec.name();
        eprintln!("[{}/{}] {name}", k + 1, list.len());
        // A requeued or preempted task picks up where it stopped.
        if read_pair_result(out, &name, &plan.key)?.is_some() {
            eprintln!("  done before, skipped");
            continue;
        }
        ran += 1;
        let mut scores = Vec::new();
        let mut failures = Vec::new();
        let data = match load_pair(spec, &settings) {
            Ok(d) => d,
            Err(e) => {
                eprintln!("  not scored: {e}");
                failures.push(format!("{name}: {e}"));
                write_pair_result(out, &new_pair_result(&plan, &name, scores, failures))?;
                continue;
            }
        };
        if !no_register {
            let run_dir = out.join("runs").join(&name);
            let run: Result<(Vec<usize>, Vec<usize>, f64, PathBuf)> = match &runner {
                Runner::Flow(options) => {
                    let bar = indicatif::ProgressBar::new(options.flow.steps as u64);
                    bar.set_style(
                        indicatif::ProgressStyle::with_template(
                            "  {bar:30} {pos}/{len} steps {elapsed_precise} (eta {eta}) {msg}",
                        )
                        .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
                    );
                    let lifted = match options.lift_landmarks {
                        0 => Ok(None),
                        _ => render_pair_views(spec, &run_dir.join("views")).map(Some),
                    };
                    let options = RegisterOptions { views: lifted?, ..(**options).clone() };
                    let r = register_pair(
                        spec,
                        &options,
                        &run_dir,
                        &mut |p, _| {
                            bar.set_position(p.step as u64);
                            bar.set_message(format!("loss {:.5}", p.total));
                        },
                        &AtomicBool::new(false),
                    );
                    bar.finish_and_clear();
                    r.map(|(s2t, t2s, seconds)| (s2t, t2s, seconds, run_dir.clone())).map_err(anyhow::Error::from)
                }
                Runner::Full(flags) => run_args_for(spec, &run_dir, flags).and_then(|args| {
                    super::run::run(args)?;
                    let register_dir = run_dir.join("register");
                    let (s2t, t2s) = read_maps_in(&register_dir, &data, "")?;
                    let t2s = t2s.ok_or_else(|| anyhow::anyhow!("{}: no t2s.txt", register_dir.display()))?;
                    let stages = stage_seconds(&run_dir);
                    let costs: Vec<String> = stages.iter().map(|(s, t)| format!("{s} {t:.0} s")).collect();
                    eprintln!("  stages: {}", costs.join(", "));
                    Ok((s2t, t2s, stages.iter().map(|(_, t)| t).sum(), register_dir))
                }),
            };
            match run {
                Ok((s2t, t2s, seconds, register_dir)) => {
                    let s = score_map(&data, method, &s2t, Some(&t2s), Some(seconds), &settings);
                    eprintln!("  {method}: mean error {:.4}, {:.1} s", s.mean_error, seconds);
                    scores.push(s);
                    if let Ok((s2t, t2s)) = read_maps_in(&register_dir, &data, "_flow") {
                        let s = score_map(&data, &before_refinement, &s2t, t2s.as_deref(), None, &settings);
                        eprintln!("  {before_refinement}: mean error {:.4}", s.mean_error);
                        scores.push(s);
                    }
                    if let Ok((s2t, _)) = read_maps_in(&register_dir, &data, "_lift") {
                        let s = score_map(&data, &lift_alone, &s2t, None, None, &settings);
                        eprintln!("  {lift_alone}: mean error {:.4}", s.mean_error);
                        scores.push(s);
                    }
                }
                Err(e) => {
                    eprintln!("  {method} failed: {e:#}");
                    failures.push(format!("{method} on {name}: {e:#}"));
                }
            }
        }
        for (peer, dir) in &peers {
            match read_method_maps(dir, &data) {
                Ok((s2t, t2s, seconds)) => {
                    let s = score_map(&data, peer, &s2t, t2s.as_deref(), seconds, &settings);
                    eprintln!("  {peer}: mean error {:.4}", s.mean_error);
                    scores.push(s);
                }
                Err(e) => {
                    eprintln!("  {peer}: no maps: {e}");
                    failures.push(format!("{peer} on {name}: {e}"));
                }
            }
        }
        // A failure is this pair's result too: the shard goes on.
        write_pair_result(out, &new_pair_result(&plan, &name, scores, failures))?;
    }
    if shard.count > 1 {
        println!(
            "shard {}/{}: {ran} pairs run; merge with: srif eval --merge {}",
            shard.index,
            shard.count,
            out.display()
        );
        return Ok(());
    }
    merge_and_report(out)
}

//! Every setting has one default: the library's. These tests parse each command line with no
//! settings flags and compare what it would run with to the library's values, and the app's
//! starting state to the same ones, so a default retyped anywhere (a literal in a flag, a
//! number in the app) fails here instead of making the CLI and the app disagree.

use crate::{Cli, Command};
use clap::Parser;
use srif_studio::app::StudioState;
use srif_studio::pipeline::flow::FlowSettings;
use srif_studio::pipeline::morph::classical::ClassicalMorpher;
use srif_studio::pipeline::morph::consistency::MultiviewSettings;
use srif_studio::pipeline::morph::diffusion::morpher::DiffusionSettings;
use srif_studio::pipeline::refine::RefineSettings;
use srif_studio::pipeline::run_folder::RunSettings;
use srif_studio::pipeline::run_folder::runner::MorpherSpec;

fn parse(args: &[&str]) -> Command {
    let cli =
        Cli::try_parse_from(std::iter::once("srif").chain(args.iter().copied())).expect("the command line parses");
    cli.command.expect("a subcommand")
}

#[test]
fn srif_run_with_no_flags_runs_the_library_run_settings_and_full_the_paper_ones() {
    let Command::Run(args) = parse(&["run", "a.obj", "b.obj", "--out", "o"]) else { panic!("not run") };
    assert_eq!(args.plan(), RunSettings::default());
    let Command::Run(args) = parse(&["run", "a.obj", "b.obj", "--out", "o", "--full"]) else { panic!("not run") };
    assert_eq!(args.plan(), RunSettings::paper());
    // A flag changes what it names and nothing else.
    let Command::Run(args) = parse(&["run", "a.obj", "b.obj", "--out", "o", "--flow-steps", "300"]) else {
        panic!("not run")
    };
    let expected = RunSettings::default();
    let expected = RunSettings { flow: FlowSettings { steps: 300, decay_every: 150, ..expected.flow }, ..expected };
    assert_eq!(args.plan(), expected);
}

/// `--seed` belongs to the diffusion morpher; the splat fit and the flow have seeds of their own
/// (a spread over seeds of `srif run` or `srif eval --pipeline full` needs them).
#[test]
fn srif_run_seeds_the_splats_and_the_flow_apart() {
    let Command::Run(args) = parse(&["run", "a.obj", "b.obj", "--out", "o", "--splat-seed", "3", "--flow-seed", "5"])
    else {
        panic!("not run")
    };
    let base = RunSettings::default();
    let expected = RunSettings {
        splats: srif_studio::pipeline::splats::train::SplatSettings { seed: 3, ..base.splats.clone() },
        flow: FlowSettings { seed: 5, ..base.flow },
        ..base
    };
    assert_eq!(args.plan(), expected);
}

#[test]
fn srif_run_morphs_with_the_library_morphers_defaults() {
    let Command::Run(args) = parse(&["run", "a.obj", "b.obj", "--out", "o"]) else { panic!("not run") };
    let spec = super::morph::morpher_spec(args.morpher, &args.morph.diffusion, &args.morph.classical).expect("spec");
    let MorpherSpec::Classical(classical) = spec else { panic!("the default morpher is the classical one") };
    assert_eq!(classical, ClassicalMorpher::default());
    assert_eq!(args.morph.multiview.settings(args.morpher), MultiviewSettings::default());
    let Command::Run(args) = parse(&["run", "a.obj", "b.obj", "--out", "o", "--morpher", "diffusion", "--model", "sd"])
    else {
        panic!("not run")
    };
    let spec = super::morph::morpher_spec(args.morpher, &args.morph.diffusion, &args.morph.classical).expect("spec");
    let MorpherSpec::Diffusion(diffusion) = spec else { panic!("asked for diffusion") };
    assert_eq!(diffusion, DiffusionSettings { model: "sd".into(), ..DiffusionSettings::default() });
}

#[test]
fn the_app_starts_at_the_library_run_settings() {
    let state = StudioState::default();
    let run = RunSettings::default();
    assert_eq!(state.views, run.views);
    assert_eq!(state.morph.frames, run.frames);
    assert_eq!(state.splats, run.splats);
    let splat_stage = srif_studio::pipeline::stages::splats::FitSplats::default();
    assert_eq!((&state.splat_extract, state.splat_device), (&splat_stage.extract, splat_stage.device));
    assert_eq!(state.flow, run.flow);
    assert_eq!(state.morph.classical, ClassicalMorpher::default());
    assert_eq!(state.morph.multiview, MultiviewSettings::default());
}

#[test]
fn the_stage_commands_at_their_defaults_chain_into_what_srif_run_makes() {
    let run = RunSettings::default();
    let Command::Render(args) = parse(&["render", "a.obj", "b.obj", "--out", "o"]) else { panic!("not render") };
    assert_eq!(args.settings(), run.views);
    let Command::Morph(args) = parse(&["morph", "a.obj", "b.obj", "--out", "o"]) else { panic!("not morph") };
    assert_eq!((args.frames, args.render_views, args.size), (run.frames, run.views.views, run.views.size));
    let spec = super::morph::morpher_spec(args.morpher, &args.morph.diffusion, &args.morph.classical).expect("spec");
    assert!(matches!(spec, MorpherSpec::Classical(c) if c == ClassicalMorpher::default()));
    let Command::Splats(args) = parse(&["splats", "m", "--source", "a.obj", "--out", "o"]) else {
        panic!("not splats")
    };
    // On a morph of the run's default kind the fit is the run's.
    let made_for_hull = srif_studio::pipeline::stages::splats::FitSplats::fit_for(
        srif_studio::pipeline::morph::consistency::DEFAULT_MULTIVIEW,
    );
    assert_eq!(args.settings(made_for_hull), run.splats);
    let Command::Screenshot(args) = parse(&["screenshot", "--out", "s.png"]) else { panic!("not screenshot") };
    assert_eq!((args.views, args.size), (run.views.views, run.views.size));
    let view = srif_studio::app::viewport::ViewSettings::default();
    assert_eq!((args.layout, args.shading, args.tab), (view.layout, view.shading, StudioState::default().tab));
}

#[test]
fn the_splat_fit_follows_the_kind_of_in_betweens_it_is_given() {
    use srif_studio::pipeline::morph::MorphResult;
    use srif_studio::pipeline::morph::consistency::Multiview;
    use srif_studio::pipeline::splats::train::SplatSettings;
    use srif_studio::pipeline::stages::splats::{FitSplats, morph_multiview};
    let plan = |extra: &[&str]| {
        let mut words = vec!["run", "a.obj", "b.obj", "--out", "o"];
        words.extend_from_slice(extra);
        let Command::Run(args) = parse(&words) else { panic!("not run") };
        args.plan().splats
    };
    // The run's default morph leaves each view's own: the plain fit, the run's.
    let per_view = plan(&[]);
    assert_eq!(per_view, FitSplats::per_view_fit());
    assert_eq!(per_view, RunSettings::default().splats);
    assert!(!per_view.opacity_bump && !per_view.end_fade);
    // The hull's in-betweens get the fit made for them: the bump, the end fade, the heavier
    // mask, a longer fit; flags still override either.
    let hull = plan(&["--multiview", "hull"]);
    assert_eq!(hull, FitSplats::reconciled_fit());
    assert!(hull.opacity_bump && hull.end_fade && hull.loss.mask > SplatSettings::default().loss.mask);
    assert!(per_view.iterations < hull.iterations);
    assert!(!plan(&["--multiview", "hull", "--opacity-bump", "false"]).opacity_bump);
    assert!(plan(&["--opacity-bump"]).opacity_bump);
    assert!(plan(&["--end-fade", "--mask-weight", "2"]).end_fade);
    assert_eq!(plan(&["--multiview", "hull", "--mask-weight", "2"]).loss.mask, 2.0);
    assert_eq!(plan(&["--multiview", "hull", "--splat-iterations", "900"]).iterations, 900);
    let full = plan(&["--full", "--multiview", "hull"]);
    assert_eq!(
        (full.iterations, full.size),
        (RunSettings::paper().splats.iterations, RunSettings::paper().splats.size)
    );
    assert!(full.opacity_bump && full.end_fade);
    // `srif splats` reads the kind from the morph's record; one without a record is per view.
    let morph = |settings: serde_json::Value| MorphResult {
        views: Vec::new(),
        alphas: Vec::new(),
        morpher: "classical".into(),
        settings,
        size: [8, 8],
    };
    let hull_settings = MultiviewSettings { mode: Multiview::Hull, ..Default::default() };
    let recorded = morph(serde_json::json!({ "multiview": hull_settings }));
    assert_eq!(morph_multiview(&recorded), Multiview::Hull);
    assert_eq!(FitSplats::fit_for_morph(&recorded), FitSplats::reconciled_fit());
    assert_eq!(morph_multiview(&morph(serde_json::json!({}))), Multiview::None);
    assert_eq!(morph_multiview(&morph(serde_json::json!({ "multiview": "garbled" }))), Multiview::None);
    // Switching the app's hull asks the fit what the kind asks, its length kept.
    let preview = RunSettings::preview().splats;
    let switched = FitSplats::with_behaviour_for(preview.clone(), Multiview::Hull);
    assert_eq!((switched.iterations, switched.opacity_bump, switched.end_fade), (preview.iterations, true, true));
    assert_eq!(switched.loss, FitSplats::reconciled_fit().loss);
    assert_eq!(FitSplats::with_behaviour_for(switched, Multiview::None), preview);
}

#[test]
fn register_and_eval_fit_the_flow_stage_at_its_own_defaults() {
    let Command::Register(args) = parse(&["register", "a.obj", "b.obj", "--out", "o"]) else { panic!("not register") };
    assert_eq!(args.flow.settings(), FlowSettings::default());
    assert_eq!(args.refine.settings(), Some(RefineSettings::default()));
    let Command::Eval(args) = parse(&["eval", "pairs.txt", "--out", "o"]) else { panic!("not eval") };
    assert_eq!(args.flow.settings(), FlowSettings::default());
    assert_eq!(args.refine.settings(), Some(RefineSettings::default()));
    // The run's flow is the flow stage's but for its length (the paper's 4000 steps take half an
    // hour on 2 cores): nothing else may drift apart.
    let run = RunSettings::default().flow;
    let stage = FlowSettings::default();
    assert_eq!(FlowSettings { steps: stage.steps, decay_every: stage.decay_every, ..run }, stage);
    assert_eq!(run.decay_every, FlowSettings::half_way_decay(run.steps));
}

#[test]
fn the_apps_slots_run_the_stages_srif_run_plans() {
    use srif_studio::app::stages::flow::FlowKey;
    use srif_studio::app::stages::views::ViewsKey;
    use srif_studio::pipeline::stages::register::FlowAndRefine;
    let Command::Run(args) = parse(&["run", "a.obj", "b.obj", "--out", "o"]) else { panic!("not run") };
    let plan = super::run::resolve(&args).expect("a plan");
    let state = StudioState::default();
    // The app's views slot renders with the stage `srif run` renders with.
    let views =
        ViewsKey { source_generation: 1, target_generation: 1, alignment: state.alignment, settings: state.views };
    use srif_studio::pipeline::stages::views::RenderViews;
    assert_eq!(Some(&views.stage()), plan.stage::<RenderViews>());
    // The flow and refinement: `srif run`'s at its own length (see above), the app's at the flow
    // stage's, and otherwise the same stage, lift and warp landmarks included.
    let register = plan.stage::<FlowAndRefine>().expect("a flow stage");
    assert_eq!(*register, FlowAndRefine::with_flow(register.flow));
    // With no flags every stage is the registry's default, the one the library runs.
    assert_eq!(plan.settings(), srif_studio::pipeline::run_folder::RunSettings::default().stage_settings());
    let flow = FlowKey {
        source_generation: 1,
        target_generation: 1,
        alignment: state.alignment,
        settings: state.flow,
        guidance: Some(1),
        landmarks: 0,
        lift: None,
    };
    assert_eq!(flow.stage(), FlowAndRefine::with_flow(state.flow));
    // Lifted landmarks asked of the app turn the stage's lift on, as `--lift-landmarks` does.
    let lifted = FlowKey { lift: Some((50, 1)), ..flow }.stage();
    let Command::Run(args) = parse(&["run", "a.obj", "b.obj", "--out", "o", "--lift-landmarks", "50"]) else {
        panic!("not run")
    };
    let plan = super::run::resolve(&args).expect("a plan");
    let register = plan.stage::<FlowAndRefine>().expect("a flow stage");
    assert_eq!(FlowAndRefine { flow: register.flow, ..lifted }, *register);
}

/// A run folder (in a temporary folder named `name`) whose report records `made` as its stage's
/// settings, every other stage at the run's defaults, and the plan `srif run --resume` makes of
/// it with the flags `extra`.
fn resumed_with<S>(
    name: &str,
    made: &S,
) -> (std::path::PathBuf, impl Fn(&[&str]) -> srif_studio::pipeline::run_folder::runner::RunPlan)
where
    S: srif_studio::pipeline::stages::FolderStage + serde::Serialize,
{
    let dir = std::env::temp_dir().join(format!("srif-resume-{name}-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("a folder");
    let assets = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("assets");
    let mut stages = RunSettings::default().stage_settings();
    stages.insert(made.info().id.into(), serde_json::to_value(made).expect("json"));
    let report = serde_json::json!({
        "format": "srif-run/2",
        "source": assets.join("teapot_a.obj"),
        "target": assets.join("teapot_b.obj"),
        "settings": stages,
        "stages": [],
        "finished": false,
    });
    std::fs::write(dir.join("report.json"), report.to_string()).expect("write");
    let folder = dir.to_string_lossy().into_owned();
    let resumed = move |extra: &[&str]| {
        let args: Vec<&str> = ["run", "--resume", folder.as_str()].into_iter().chain(extra.iter().copied()).collect();
        let Command::Run(args) = parse(&args) else { panic!("not run") };
        super::run::resolve(&args).expect("a plan")
    };
    (dir, resumed)
}

/// `srif run --resume` continues a run with its own flow options (a run folder's report records
/// them): the warp and lift options not given on the command line are the run's, those given
/// replace them.
#[test]
fn srif_run_resume_keeps_the_runs_own_flow_options_unless_given() {
    use srif_studio::pipeline::stages::register::FlowAndRefine;
    let made = FlowAndRefine { warp_landmarks: 50, lift_landmarks: 30, landmark_consensus: 0.0, ..Default::default() };
    let (dir, resumed) = resumed_with("flow", &made);
    let flow = |extra: &[&str]| resumed(extra).stage::<FlowAndRefine>().expect("a flow stage").clone();
    let kept = flow(&[]);
    assert_eq!((kept.warp_landmarks, kept.lift_landmarks, kept.landmark_consensus), (50, 30, 0.0));
    let given = flow(&["--warp-landmarks", "70", "--landmark-consensus", "0.2"]);
    assert_eq!((given.warp_landmarks, given.lift_landmarks, given.landmark_consensus), (70, 30, 0.2));
    let _ = std::fs::remove_dir_all(&dir);
}

/// `srif run --resume` with a stage flag reruns from that stage with the flag's value and the
/// run's own settings for the rest (a seed given on resume was once silently ignored).
#[test]
fn srif_run_resume_lays_the_stage_flags_given_over_the_runs_own_settings() {
    use srif_studio::pipeline::stages::register::FlowAndRefine;
    use srif_studio::pipeline::stages::splats::FitSplats;
    let made = FlowAndRefine {
        flow: FlowSettings { seed: 3, steps: 120, ..RunSettings::default().flow },
        ..Default::default()
    };
    let (dir, resumed) = resumed_with("seed", &made);
    let flow = |extra: &[&str]| resumed(extra).stage::<FlowAndRefine>().expect("a flow stage").flow;
    assert_eq!((flow(&[]).seed, flow(&[]).steps), (3, 120));
    let given = flow(&["--flow-seed", "9"]);
    assert_eq!((given.seed, given.steps, given.decay_every), (9, 120, made.flow.decay_every));
    // A splat flag reaches the splat stage; the flow stage keeps what the run made it with.
    let plan = resumed(&["--node-arap", "0.25", "--splat-seed", "4"]);
    let fit = plan.stage::<FitSplats>().expect("a splat stage").fit.clone();
    assert_eq!((fit.arap, fit.seed), (0.25, 4));
    assert_eq!(fit.iterations, RunSettings::default().splats.iterations);
    assert_eq!(plan.stage::<FlowAndRefine>().expect("a flow stage").flow.seed, 3);
    // The morph is the run's own: a morpher flag on resume is refused, --full is a clap conflict.
    let folder = dir.to_string_lossy().into_owned();
    let Command::Run(args) = parse(&["run", "--resume", folder.as_str(), "--morpher", "diffusion"]) else {
        panic!("not run")
    };
    let err = super::run::resolve(&args).err().expect("refused").to_string();
    assert!(err.contains("--morpher"), "{err}");
    // So is a setting of the morph's (it has a clap default, so it is told from an absent one
    // by comparing with the flags parsed from nothing).
    for flag in [
        &["--blend", "splat"][..],
        &["--multiview", "hull"],
        &["--min-component", "0.2"],
        &["--prompt-source", "a cow"],
    ] {
        let Command::Run(args) = parse(&[&["run", "--resume", folder.as_str()][..], flag].concat()) else {
            panic!("not run")
        };
        let err = super::run::resolve(&args).err().expect("refused").to_string();
        assert!(err.contains("morph's flags do not apply"), "{flag:?}: {err}");
    }
    assert!(Cli::try_parse_from(["srif", "run", "--resume", folder.as_str(), "--full"]).is_err());
    let _ = std::fs::remove_dir_all(&dir);
}

/// `srif run --resume` keeps the splat stage's own extraction (a folder fitted with a polish
/// would otherwise be keyed anew and refitted) and device, unless a flag gives one.
#[test]
fn srif_run_resume_keeps_the_runs_own_splat_extraction_unless_given() {
    use srif_studio::pipeline::splats::extract::ExtractSettings;
    use srif_studio::pipeline::splats::train::DeviceChoice;
    use srif_studio::pipeline::stages::splats::FitSplats;
    let made = FitSplats {
        extract: ExtractSettings { polish_iterations: 40, ..Default::default() },
        device: DeviceChoice::Auto,
        ..Default::default()
    };
    let (dir, resumed) = resumed_with("extract", &made);
    let splats = |extra: &[&str]| resumed(extra).stage::<FitSplats>().expect("a splat stage").clone();
    assert_eq!(splats(&[]), made);
    let given = splats(&["--polish", "7", "--device", "cpu"]);
    assert_eq!((given.extract.polish_iterations, given.device), (7, DeviceChoice::Cpu));
    assert_eq!(ExtractSettings { polish_iterations: 40, ..given.extract }, made.extract);
    // A new run: the stage's defaults, and the flags over them.
    let Command::Run(args) = parse(&["run", "a.obj", "b.obj", "--out", "o", "--polish", "5"]) else {
        panic!("not run")
    };
    let fresh = super::run::resolve(&args).expect("a plan").stage::<FitSplats>().expect("a splat stage").clone();
    assert_eq!(
        fresh,
        FitSplats { extract: ExtractSettings { polish_iterations: 5, ..Default::default() }, ..Default::default() }
    );
    let _ = std::fs::remove_dir_all(&dir);
}

/// The refinement's extremity matching: on for a new run and `srif register`, off with
/// `--extremities false`; a resumed run made before it (its record has none) keeps doing
/// without, and so its key, unless `--extremities true` asks for it.
#[test]
fn extremity_matching_is_on_by_default_and_a_run_made_without_keeps_without() {
    use srif_studio::pipeline::refine::ExtremitySettings;
    use srif_studio::pipeline::stages::register::FlowAndRefine;
    let default = Some(ExtremitySettings::default());
    assert_eq!(RefineSettings::default().extremities, default);
    let Command::Register(args) = parse(&["register", "a.obj", "b.obj", "--out", "o", "--extremities", "false"]) else {
        panic!("not register")
    };
    let off = args.refine.settings().expect("a refinement");
    assert_eq!(off, RefineSettings { extremities: None, ..RefineSettings::default() });
    let Command::Run(args) = parse(&["run", "a.obj", "b.obj", "--out", "o"]) else { panic!("not run") };
    let fresh = super::run::resolve(&args).expect("a plan");
    assert_eq!(fresh.stage::<FlowAndRefine>().expect("a flow stage").refine.extremities, default);
    // A record from before the setting: its refinement reads without the matching.
    let mut record = serde_json::to_value(FlowAndRefine::default()).expect("json");
    record["refine"].as_object_mut().expect("an object").remove("extremities");
    let made: FlowAndRefine = serde_json::from_value(record).expect("an old record reads");
    assert_eq!(made.refine.extremities, None);
    let (dir, resumed) = resumed_with("extremities", &made);
    let extremities =
        |extra: &[&str]| resumed(extra).stage::<FlowAndRefine>().expect("a flow stage").refine.extremities;
    assert_eq!(extremities(&[]), None);
    assert_eq!(extremities(&["--extremities", "true"]), default);
    assert_eq!(extremities(&["--extremities", "false"]), None);
    let _ = std::fs::remove_dir_all(&dir);
}

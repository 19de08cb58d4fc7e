//! `srif run`: every stage into its folder, a second run skips them all, and a stage whose
//! files are damaged is redone (and only from there on).

mod common;

use std::path::{Path, PathBuf};
use std::process::Command;

fn asset(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("assets").join(name)
}

fn run(out: &Path) -> (serde_json::Value, String) {
    run_with(out, &[])
}

fn run_with(out: &Path, extra: &[&str]) -> (serde_json::Value, String) {
    let o = Command::new(env!("CARGO_BIN_EXE_srif"))
        .args(["run"])
        .arg(asset("teapot_a.obj"))
        .arg(asset("teapot_b.obj"))
        .arg("--out")
        .arg(out)
        .args([
            "--views",
            "4",
            "--size",
            "48",
            "--frames",
            "4",
            "--splat-iterations",
            "40",
            "--splat-warmup",
            "10",
            "--gaussians",
            "300",
            "--nodes",
            "16",
        ])
        .args(["--splat-size", "32", "--flow-steps", "12", "--flow-hidden", "16"])
        .args(extra)
        .env("XDG_RUNTIME_DIR", std::env::var("XDG_RUNTIME_DIR").unwrap_or_else(|_| "/tmp".into()))
        .output()
        .expect("srif runs");
    let stdout = String::from_utf8_lossy(&o.stdout).into_owned();
    assert!(o.status.success(), "srif run failed:\n{stdout}\n{}", String::from_utf8_lossy(&o.stderr));
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).expect("report")).expect("json");
    (report, stdout)
}

fn statuses(report: &serde_json::Value) -> Vec<(String, String)> {
    report["stages"]
        .as_array()
        .expect("stages")
        .iter()
        .map(|s| (s["stage"].as_str().unwrap_or("").to_string(), s["status"].as_str().unwrap_or("").to_string()))
        .collect()
}

#[test]
fn run_resumes_and_redoes_only_what_is_damaged() {
    if !common::have_gpu() {
        return;
    }
    let dir = tempfile::tempdir().expect("tempdir");
    let out = dir.path().join("pair");
    let (first, _) = run(&out);
    let names: Vec<String> = statuses(&first).into_iter().map(|(n, s)| format!("{n}:{s}")).collect();
    assert_eq!(names, ["views:ran", "morph:ran", "splats:ran", "flow:ran"]);
    // `srif status` reads the folder back: every stage done, with its key and figures.
    let status = Command::new(env!("CARGO_BIN_EXE_srif")).arg("status").arg(&out).output().expect("srif status");
    let text = String::from_utf8_lossy(&status.stdout);
    assert!(status.status.success(), "{text}");
    for stage in ["views", "morph", "splats", "flow"] {
        let line =
            text.lines().find(|l| l.trim_start().starts_with(stage)).unwrap_or_else(|| panic!("{stage}: {text}"));
        assert!(line.contains("done") && line.contains("key "), "{line}");
    }
    // The refinement ran inside the flow's folder: its own line, with its figures.
    let refine = text.lines().find(|l| l.trim_start().starts_with("refine")).unwrap_or_else(|| panic!("{text}"));
    assert!(refine.contains("done") && refine.contains("chamfer_after"), "{refine}");
    assert!(refine.contains("\"extremities\":{\"anchors\":"), "what the extremity matching found: {refine}");
    assert!(text.contains("psnr_mean"), "the splat figures are shown: {text}");
    for f in [
        "splats/tracks/frame00.ply",
        "splats/tracks/frame03.ply",
        "views/cameras.json",
        "morph/morph.json",
        "splats/model.safetensors",
        "splats/splats/frame01.ply",
        "splats/guidance/frame01.ply",
        "register/registered.obj",
        "register/report.json",
    ] {
        assert!(out.join(f).is_file(), "{f} missing");
    }
    // Two interior frames of four: the flow trained through both clouds.
    let reg: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("register/report.json")).expect("register report"))
            .expect("json");
    assert_eq!(reg["guidance_clouds"], 2);
    // The typed readers take both reports back: every figure the run wrote, and the run's
    // own settings and input hashes.
    let typed =
        srif_studio::pipeline::register::RegisterReport::read(&out.join("register/report.json")).expect("typed");
    let figures = typed.run.as_ref().expect("a registration that ran has figures");
    assert_eq!((figures.guidance_clouds, figures.steps_done), (2, 12));
    // A new run's refinement matches the shapes' extremities and says what it found.
    let refinement = figures.refinement.as_ref().expect("a refinement");
    assert!(refinement.settings.is_some_and(|s| s.extremities.is_some()));
    assert!(refinement.extremities.is_some(), "the extremity matching's figures");
    assert_eq!(typed.file_vertices.map(|f| f.source), Some(792));
    let run_report = srif_studio::pipeline::run_folder::RunReport::read(&out).expect("run report");
    assert!(run_report.finished && run_report.stages.len() == 4);
    assert_eq!(run_report.run_settings().flow.steps, 12);
    assert_eq!(run_report.settings["flow"]["flow"]["steps"], 12, "the settings keyed by stage");
    assert_eq!(
        run_report.source_sha256.as_deref(),
        Some(srif_studio::app::session::file_sha256(&asset("teapot_a.obj")).expect("hash").as_str())
    );
    assert!(run_report.source.is_absolute());
    // The splat report is typed too: what the folder's reader returns is the file, its settings
    // the run's, and one that is not a splat report is refused naming the file.
    let splat_report = srif_studio::pipeline::splats::SplatReport::read(&out.join("splats")).expect("splat report");
    assert_eq!(splat_report.settings, run_report.run_settings().splats);
    assert_eq!((splat_report.times.len(), splat_report.views.len()), (4, 4));
    assert_eq!(splat_report.mask_iou_min_per_frame.len(), 4);
    assert!(splat_report.psnr_mean > 0.0 && splat_report.seconds.total > 0.0);
    let read_back = srif_studio::pipeline::splats::read_splats(&out.join("splats")).expect("splats");
    assert_eq!(read_back.report, splat_report);
    let broken = dir.path().join("broken_splats");
    std::fs::create_dir_all(&broken).expect("dir");
    for (text, why) in [
        (r#"{"format": "srif-morph/1"}"#, "not a splat report"),
        (r#"{"format": "srif-splats/1", "settings": {}, "views": "four", "times": []}"#, "not a splat report"),
        ("{", "not JSON"),
    ] {
        std::fs::write(broken.join("report.json"), text).expect("write");
        let err = srif_studio::pipeline::splats::SplatReport::read(&broken).expect_err("refused").to_string();
        assert!(err.contains("report.json") && err.contains(why), "{err}");
    }
    // teapot_a's OBJ repeats vertices (792 in the file, welded to 529 inside): the results are
    // written per vertex of the file.
    let file_vertices = srif_studio::pipeline::inputs::load_shape(&asset("teapot_a.obj"), false)
        .expect("teapot")
        .loaded
        .mesh
        .vertex_count();
    assert_eq!(file_vertices, 792);
    assert_eq!(std::fs::read_to_string(out.join("register/s2t.txt")).expect("s2t").lines().count(), file_vertices);
    let registered = srif_studio::geometry::io::load_mesh(&out.join("register/registered.obj"), &Default::default())
        .expect("registered")
        .mesh;
    assert_eq!(registered.vertex_count(), file_vertices);

    let (second, stdout) = run(&out);
    assert!(statuses(&second).iter().all(|(_, s)| s == "skipped"), "a second run redid work: {stdout}");

    // A damaged model: the splat stage runs again, the stages before it do not.
    let model = out.join("splats/model.safetensors");
    let bytes = std::fs::read(&model).expect("model");
    std::fs::write(&model, &bytes[..bytes.len() / 3]).expect("truncate");
    let (third, stdout) = run(&out);
    let s = statuses(&third);
    assert_eq!(s[0].1, "skipped");
    assert_eq!(s[1].1, "skipped");
    assert_eq!(s[2].1, "ran", "{stdout}");
    assert!(third["stages"][2]["reason"].as_str().unwrap_or("").contains("do not read back"), "{}", third["stages"][2]);
    assert!(srif_studio::pipeline::splats::io::load_model(&model).is_ok());

    // Changed settings redo the stage they belong to and everything after it.
    let o = Command::new(env!("CARGO_BIN_EXE_srif"))
        .args(["run"])
        .arg(asset("teapot_a.obj"))
        .arg(asset("teapot_b.obj"))
        .arg("--out")
        .arg(&out)
        .args([
            "--views",
            "4",
            "--size",
            "48",
            "--frames",
            "4",
            "--splat-iterations",
            "40",
            "--splat-warmup",
            "10",
            "--gaussians",
            "300",
            "--nodes",
            "16",
        ])
        .args(["--splat-size", "32", "--flow-steps", "13", "--flow-hidden", "16"])
        .output()
        .expect("srif runs");
    assert!(o.status.success());
    let fourth: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).expect("report")).expect("json");
    let s = statuses(&fourth);
    assert_eq!((s[2].1.as_str(), s[3].1.as_str()), ("skipped", "ran"));
    assert!(fourth["stages"][3]["reason"].as_str().unwrap_or("").contains("changed"));

    // Lifted landmarks (off by default) are part of the flow's key, and what they did is in its
    // report: the views' matches, the landmarks taken, the matches' own map per file vertex.
    // The warp's landmarks are off here: where the fit passes their gate, the lifted matches
    // only vote on them (the consensus) and are no landmarks of their own.
    let lift = ["--lift-landmarks", "30", "--lift-min-views", "2", "--warp-landmarks", "0"];
    let (fifth, stdout) = run_with(&out, &lift);
    let s = statuses(&fifth);
    assert_eq!((s[0].1.as_str(), s[2].1.as_str(), s[3].1.as_str()), ("skipped", "skipped", "ran"), "{stdout}");
    let typed =
        srif_studio::pipeline::register::RegisterReport::read(&out.join("register/report.json")).expect("typed");
    let figures = typed.run.expect("figures");
    assert!(figures.lift_matched.is_some_and(|m| m >= 30) && figures.lift_landmarks == 30, "{figures:?}");
    let lifted = std::fs::read_to_string(out.join("register/s2t_lift.txt")).expect("s2t_lift");
    assert_eq!(lifted.lines().count(), file_vertices);
    let (sixth, _) = run_with(&out, &lift);
    assert!(statuses(&sixth).iter().all(|(_, s)| s == "skipped"));
}

#[test]
fn commands_that_could_not_do_what_was_asked_exit_non_zero_naming_the_file() {
    if !common::have_gpu() {
        return;
    }
    let dir = tempfile::tempdir().expect("tempdir");
    let nan = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/nan.obj");
    let srif = |args: &[&std::ffi::OsStr]| {
        // With backtraces asked for, as many developers' shells have: still one line.
        let o =
            Command::new(env!("CARGO_BIN_EXE_srif")).args(args).env("RUST_BACKTRACE", "1").output().expect("srif runs");
        (o.status.success(), String::from_utf8_lossy(&o.stderr).into_owned())
    };
    let shot = dir.path().join("shot.png");
    let (ok, err) = srif(&[
        "screenshot".as_ref(),
        "--out".as_ref(),
        shot.as_os_str(),
        nan.as_os_str(),
        asset("teapot_b.obj").as_os_str(),
    ]);
    assert!(!ok, "a screenshot whose source did not load must fail");
    assert!(err.contains("nan.obj") && err.contains("non-finite"), "{err}");
    let missing = dir.path().join("no_such_morph");
    let (ok, err) = srif(&[
        "splats".as_ref(),
        missing.as_os_str(),
        "--source".as_ref(),
        asset("teapot_a.obj").as_os_str(),
        "--out".as_ref(),
        dir.path().join("o").as_os_str(),
    ]);
    assert!(!ok);
    assert!(err.contains("no_such_morph"), "{err}");
    assert!(err.starts_with("error: ") && err.trim_end().lines().count() == 1, "not one line: {err}");
    // An output that cannot be written: the file and the OS's reason, once.
    let blocked = dir.path().join("not_a_dir");
    std::fs::write(&blocked, "a file").expect("write");
    let out_obj = blocked.join("x.obj");
    let (ok, err) = srif(&["convert".as_ref(), asset("teapot_a.obj").as_os_str(), out_obj.as_os_str()]);
    assert!(!ok);
    assert!(err.contains("not_a_dir/x.obj") && err.trim_end().lines().count() == 1, "{err}");
    assert_eq!(err.matches("Not a directory").count(), 1, "the cause repeated: {err}");
    let (ok, err) = srif(&[
        "run".as_ref(),
        nan.as_os_str(),
        asset("teapot_b.obj").as_os_str(),
        "--out".as_ref(),
        dir.path().join("r").as_os_str(),
    ]);
    assert!(!ok);
    assert!(err.contains("nan.obj"), "{err}");
}

/// Every stage folder that claims to be complete (has its stage.json) reads back.
fn complete_stages_read_back(out: &Path) -> usize {
    let mut complete = 0;
    if out.join("views/stage.json").is_file() {
        srif_studio::pipeline::views::read_views(&out.join("views")).expect("complete views read back");
        complete += 1;
    }
    if out.join("morph/stage.json").is_file() {
        srif_studio::pipeline::morph::read_morph(&out.join("morph")).expect("complete morph reads back");
        complete += 1;
    }
    if out.join("splats/stage.json").is_file() {
        srif_studio::pipeline::splats::read_splats(&out.join("splats")).expect("complete splats read back");
        complete += 1;
    }
    if out.join("register/stage.json").is_file() {
        srif_studio::pipeline::flow::weights::FlowWeights::load(&out.join("register/flow.safetensors"))
            .expect("complete flow reads back");
        complete += 1;
    }
    complete
}

#[test]
fn kill_9_at_random_moments_leaves_every_finished_stage_readable_and_the_run_resumes() {
    if !common::have_gpu() {
        return;
    }
    let dir = tempfile::tempdir().expect("tempdir");
    let out = dir.path().join("pair");
    let args = |c: &mut Command| {
        c.args(["run"]).arg(asset("teapot_a.obj")).arg(asset("teapot_b.obj")).arg("--out").arg(&out);
        c.args([
            "--views",
            "4",
            "--size",
            "48",
            "--frames",
            "4",
            "--splat-iterations",
            "1500",
            "--splat-warmup",
            "20",
            "--gaussians",
            "400",
            "--nodes",
            "16",
        ]);
        c.args(["--splat-size", "32", "--flow-steps", "40", "--flow-hidden", "16"]);
    };
    let mut rng = srif_studio::pipeline::flow::net::SeededRng::new(99);
    let mut seen = Vec::new();
    for _ in 0..5 {
        let mut c = Command::new(env!("CARGO_BIN_EXE_srif"));
        args(&mut c);
        let mut child =
            c.stdout(std::process::Stdio::null()).stderr(std::process::Stdio::null()).spawn().expect("spawn");
        std::thread::sleep(std::time::Duration::from_millis(50 + (rng.next_f32() * 1200.0) as u64));
        // SIGKILL: no destructor, no flush, nothing gets to tidy up.
        let _ = child.kill();
        let _ = child.wait();
        seen.push(complete_stages_read_back(&out));
    }
    let mut c = Command::new(env!("CARGO_BIN_EXE_srif"));
    args(&mut c);
    let o = c.output().expect("srif runs");
    assert!(o.status.success(), "the run after the kills failed: {}", String::from_utf8_lossy(&o.stderr));
    assert_eq!(complete_stages_read_back(&out), 4);
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).expect("report")).expect("json");
    let skipped = report["stages"].as_array().expect("stages").iter().filter(|s| s["status"] == "skipped").count();
    // What was complete before the last kill is not redone.
    assert!(skipped >= *seen.iter().max().unwrap_or(&0), "skipped {skipped}, complete before: {seen:?}");
    println!("complete stages after each kill: {seen:?}; skipped on resume: {skipped}");
}

#[test]
fn no_adapter_is_one_line_naming_what_to_install() {
    // Metal does not exist on Linux (and GL/Vulkan are not asked for): no adapter at all.
    if cfg!(target_os = "macos") {
        return;
    }
    let dir = tempfile::tempdir().expect("tempdir");
    for args in [vec!["render", "--views", "4", "--size", "32"], vec!["screenshot"]] {
        let mut c = Command::new(env!("CARGO_BIN_EXE_srif"));
        c.arg(args[0]);
        if args[0] == "render" {
            c.arg(asset("teapot_a.obj"))
                .arg(asset("teapot_b.obj"))
                .arg("--out")
                .arg(dir.path().join("v"))
                .args(&args[1..]);
        } else {
            c.arg("--out").arg(dir.path().join("s.png"));
        }
        let o = c.env("WGPU_BACKEND", "metal").output().expect("srif runs");
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success(), "{}: exit 0 without an adapter", args[0]);
        assert!(err.contains("no GPU adapter") && err.contains("mesa"), "{}: {err}", args[0]);
        assert!(!err.contains("panicked"), "{}: {err}", args[0]);
    }
}

#[test]
fn kill_9_during_register_leaves_the_earlier_outputs_readable() {
    let dir = tempfile::tempdir().expect("tempdir");
    let out = dir.path().join("reg");
    let register = |steps: &str| {
        let mut c = Command::new(env!("CARGO_BIN_EXE_srif"));
        c.arg("register").arg(asset("teapot_a.obj")).arg(asset("teapot_b.obj")).arg("--out").arg(&out);
        c.args(["--steps", steps, "--points", "200", "--hidden", "16"]);
        c
    };
    let o = register("5").output().expect("srif runs");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let readable = || {
        srif_studio::pipeline::flow::weights::FlowWeights::load(&out.join("flow.safetensors"))
            .expect("flow.safetensors reads back");
        load_mesh_ok(&out.join("registered.obj"));
        load_mesh_ok(&out.join("registered.ply"));
        let _: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).expect("report"))
                .expect("report is JSON");
    };
    let mut rng = srif_studio::pipeline::flow::net::SeededRng::new(3);
    for _ in 0..4 {
        let mut child = register("60")
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::null())
            .spawn()
            .expect("spawn");
        std::thread::sleep(std::time::Duration::from_millis(100 + (rng.next_f32() * 1500.0) as u64));
        let _ = child.kill();
        let _ = child.wait();
        readable();
    }
}

fn load_mesh_ok(path: &Path) {
    srif_studio::geometry::io::load_mesh(path, &Default::default())
        .unwrap_or_else(|e| panic!("{} does not read back: {e}", path.display()));
}

/// The splat fit's behaviours each have a flag (the t = 0 anchor on by default, the others off,
/// as the figures decided); the splat report and the model file record what ran.
/// `srif run --device gpu` (the whole rasteriser as compute shaders, lavapipe here) gives what
/// the CPU path gives, within float rounding carried through a short fit: the splat report's
/// figures, the guidance clouds' sizes and the registered map.
#[test]
fn a_run_on_the_device_gives_the_cpu_run_s_results() {
    if !common::have_gpu() {
        return;
    }
    let dir = tempfile::tempdir().expect("tempdir");
    let (cpu, gpu) = (dir.path().join("cpu"), dir.path().join("gpu"));
    run_with(&cpu, &["--device", "cpu"]);
    run_with(&gpu, &["--device", "gpu"]);
    let report = |out: &Path| srif_studio::pipeline::splats::SplatReport::read(&out.join("splats")).expect("report");
    let (a, b) = (report(&cpu), report(&gpu));
    assert!(b.device != "cpu", "{}", b.device);
    assert!((a.psnr_mean - b.psnr_mean).abs() < 0.05, "PSNR {} on the CPU, {} on the device", a.psnr_mean, b.psnr_mean);
    assert_eq!(a.mask_iou_min_per_frame.len(), b.mask_iou_min_per_frame.len());
    for (x, y) in a.mask_iou_min_per_frame.iter().zip(&b.mask_iou_min_per_frame) {
        assert!((x - y).abs() < 0.01, "worst-view mask IoU {x} against {y}");
    }
    let map = |out: &Path| std::fs::read_to_string(out.join("register/s2t.txt")).expect("s2t");
    let (ma, mb) = (map(&cpu), map(&gpu));
    let (la, lb): (Vec<&str>, Vec<&str>) = (ma.split_whitespace().collect(), mb.split_whitespace().collect());
    assert_eq!(la.len(), lb.len());
    let same = la.iter().zip(&lb).filter(|(x, y)| x == y).count();
    assert!(same * 10 >= la.len() * 9, "{same} of {} source vertices map alike", la.len());
    // The flow trained on the device too, and its report says so.
    let flow_device = |out: &Path| {
        let r =
            srif_studio::pipeline::register::RegisterReport::read(&out.join("register/report.json")).expect("report");
        r.run.expect("figures").flow_device
    };
    assert_eq!(flow_device(&cpu), "cpu");
    assert_eq!(flow_device(&gpu), b.device, "the flow's device against the splats'");
}

#[test]
fn splat_behaviour_flags_reach_the_fit_and_are_recorded() {
    if !common::have_gpu() {
        return;
    }
    use srif_studio::pipeline::splats::io::load_model;
    let dir = tempfile::tempdir().expect("tempdir");
    let settings = |out: &Path| -> serde_json::Value {
        let report: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(out.join("splats/report.json")).expect("splat report"))
                .expect("json");
        report["settings"].clone()
    };
    let default = dir.path().join("default");
    run(&default);
    let s = settings(&default);
    assert_eq!(
        (
            s["anchor_start"].as_bool(),
            s["colour_over_time"].as_bool(),
            s["densify_every"].as_u64(),
            s["end_frame_weight"].as_f64()
        ),
        (Some(true), Some(false), Some(0), Some(1.0)),
        "{s}"
    );
    let model = load_model(&default.join("splats/model.safetensors")).expect("model");
    assert_eq!(model.net.anchor_time, Some(0.0));
    assert!(model.f_dc_rate.is_none());
    // The anchored warp leaves frame 0 exactly at rest.
    let (rest, at_zero) = (model.splats(None).0, model.splats(Some(0.0)).0);
    assert!(rest.iter().zip(&at_zero).all(|(a, b)| a.mean.distance(b.mean) < 1e-5));

    let old = dir.path().join("old");
    run_with(&old, &["--free-start", "--colour-over-time", "--densify", "--end-frame-weight", "2"]);
    let s = settings(&old);
    assert_eq!(
        (
            s["anchor_start"].as_bool(),
            s["colour_over_time"].as_bool(),
            s["densify_every"].as_u64(),
            s["end_frame_weight"].as_f64()
        ),
        (Some(false), Some(true), Some(250), Some(2.0)),
        "{s}"
    );
    let model = load_model(&old.join("splats/model.safetensors")).expect("model");
    assert_eq!(model.net.anchor_time, None);
    assert!(model.f_dc_rate.is_some());

    // The fit on the wgpu device (lavapipe here) and the flattening term are recorded too; the
    // CPU fit says it was the CPU.
    let report = |out: &Path| srif_studio::pipeline::splats::SplatReport::read(&out.join("splats")).expect("report");
    assert_eq!(report(&default).device, "cpu");
    assert_eq!(report(&default).settings.flatten, 0.0);
    let on_device = dir.path().join("device");
    run_with(&on_device, &["--device", "gpu", "--flatten", "0.5"]);
    let r = report(&on_device);
    assert!(r.device != "cpu" && r.device.contains('('), "{}", r.device);
    assert_eq!(r.settings.flatten, 0.5);
    assert!(r.psnr_mean > 5.0, "the device fit reproduces its frames somewhat ({} dB)", r.psnr_mean);
}

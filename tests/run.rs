//! `srif run`: every stage into its folder, a second run skips them all, and a stage whose
//! files are damaged is redone (and only from there on).

use std::path::{Path, PathBuf};
use std::process::Command;

fn asset(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("assets").join(name)
}

fn run(out: &Path) -> (serde_json::Value, String) {
    let o = Command::new(env!("CARGO_BIN_EXE_srif"))
        .args(["run"])
        .arg(asset("teapot_a.obj"))
        .arg(asset("teapot_b.obj"))
        .arg("--out")
        .arg(out)
        .args(["--views", "4", "--size", "48", "--frames", "4", "--splat-iterations", "40", "--splat-warmup", "10", "--gaussians", "300", "--nodes", "16"])
        .args(["--splat-size", "32", "--flow-steps", "12", "--flow-hidden", "16"])
        .env("XDG_RUNTIME_DIR", std::env::var("XDG_RUNTIME_DIR").unwrap_or_else(|_| "/tmp".into()))
        .output()
        .expect("srif runs");
    let stdout = String::from_utf8_lossy(&o.stdout).into_owned();
    assert!(o.status.success(), "srif run failed:\n{stdout}\n{}", String::from_utf8_lossy(&o.stderr));
    let report: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).expect("report")).expect("json");
    (report, stdout)
}

fn statuses(report: &serde_json::Value) -> Vec<(String, String)> {
    report["stages"].as_array().expect("stages").iter().map(|s| (s["stage"].as_str().unwrap_or("").to_string(), s["status"].as_str().unwrap_or("").to_string())).collect()
}

#[test]
fn run_resumes_and_redoes_only_what_is_damaged() {
    let dir = tempfile::tempdir().expect("tempdir");
    let out = dir.path().join("pair");
    let (first, _) = run(&out);
    let names: Vec<String> = statuses(&first).into_iter().map(|(n, s)| format!("{n}:{s}")).collect();
    assert_eq!(names, ["views:ran", "morph:ran", "splats:ran", "flow:ran"]);
    for f in ["views/cameras.json", "morph/morph.json", "splats/model.safetensors", "splats/splats/frame01.ply", "splats/guidance/frame01.ply", "register/registered.obj", "register/report.json"] {
        assert!(out.join(f).is_file(), "{f} missing");
    }
    // Two interior frames of four: the flow trained through both clouds.
    let reg: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(out.join("register/report.json")).expect("register report")).expect("json");
    assert_eq!(reg["guidance_clouds"], 2);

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
        .args(["--views", "4", "--size", "48", "--frames", "4", "--splat-iterations", "40", "--splat-warmup", "10", "--gaussians", "300", "--nodes", "16"])
        .args(["--splat-size", "32", "--flow-steps", "13", "--flow-hidden", "16"])
        .output()
        .expect("srif runs");
    assert!(o.status.success());
    let fourth: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).expect("report")).expect("json");
    let s = statuses(&fourth);
    assert_eq!((s[2].1.as_str(), s[3].1.as_str()), ("skipped", "ran"));
    assert!(fourth["stages"][3]["reason"].as_str().unwrap_or("").contains("changed"));
}

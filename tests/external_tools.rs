//! Our files through other people's readers: every GLB we write through the Khronos
//! glTF-Validator (0 errors, 0 warnings), and the splat stage's 3DGS PLY through plyfile, the
//! Python reader splat tools use. `.ci/run` installs both (npm into bench/tools, pip); without
//! them each test says why it did not run.

use srif_studio::geometry::io::{LoadOptions, load_mesh, save_mesh};
use srif_studio::geometry::{Mesh, Texture};
use std::path::{Path, PathBuf};
use std::process::Command;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn srif(args: &[&std::ffi::OsStr]) {
    let o = Command::new(env!("CARGO_BIN_EXE_srif")).args(args).env("XDG_RUNTIME_DIR", std::env::var("XDG_RUNTIME_DIR").unwrap_or_else(|_| "/tmp".into())).output().expect("srif runs");
    assert!(o.status.success(), "srif {args:?}: {}", String::from_utf8_lossy(&o.stderr));
}

#[test]
fn every_glb_we_write_passes_the_khronos_validator() {
    let validator = root().join("bench/tools/node_modules/gltf-validator");
    let node_ok = Command::new("node").arg("--version").output().is_ok_and(|o| o.status.success());
    if !(node_ok && validator.is_dir()) {
        eprintln!("skipped: needs node and bench/tools/node_modules/gltf-validator (bash .ci/run installs it)");
        return;
    }
    let dir = tempfile::tempdir().expect("tempdir");
    let d = dir.path();
    let a = root().join("assets/teapot_a.obj");
    let b = root().join("assets/teapot_b.obj");
    // 1. srif convert.
    let converted = d.join("convert.glb");
    srif(&["convert".as_ref(), a.as_os_str(), converted.as_os_str()]);
    // 2. A registration's morph (morph targets + animation) and the mesh at t.
    let run = d.join("run");
    srif(&["register".as_ref(), a.as_os_str(), b.as_os_str(), "--out".as_ref(), run.as_os_str(), "--steps".as_ref(), "5".as_ref(), "--points".as_ref(), "100".as_ref(), "--hidden".as_ref(), "16".as_ref()]);
    let morph = d.join("morph.glb");
    let at_t = d.join("at_t.obj");
    srif(&["export".as_ref(), run.as_os_str(), "--glb".as_ref(), morph.as_os_str(), "--frames".as_ref(), "6".as_ref(), "--t".as_ref(), "0.5".as_ref(), "--obj".as_ref(), at_t.as_os_str()]);
    let at_t_glb = d.join("at_t.glb");
    srif(&["convert".as_ref(), at_t.as_os_str(), at_t_glb.as_os_str()]);
    // 3. A textured mesh (UVs and a base-colour image), as File > Export writes with a texture.
    let mut mesh: Mesh = load_mesh(&a, &LoadOptions { weld: true, weld_tolerance: 0.0 }).expect("teapot").mesh;
    mesh.uvs = Some(mesh.positions.iter().map(|p| glam::Vec2::new(p.x.fract().abs(), p.y.fract().abs())).collect());
    mesh.texture = Some(Texture { source_path: None, image: image::RgbaImage::from_fn(16, 16, |x, y| image::Rgba([(x * 16) as u8, (y * 16) as u8, 128, 255])) });
    let textured = d.join("textured.glb");
    save_mesh(&mesh, &textured).expect("textured glb");
    // 4. The splat stage has no GLB; a point cloud does.
    let cloud = Mesh { positions: mesh.positions.clone(), ..Default::default() };
    let points = d.join("points.glb");
    save_mesh(&cloud, &points).expect("points glb");

    // And a damaged one, so a validator that accepts anything fails this test.
    let broken = d.join("broken.glb");
    let bytes = std::fs::read(&converted).expect("read");
    std::fs::write(&broken, &bytes[..bytes.len() * 2 / 3]).expect("write");
    let files = [&converted, &morph, &at_t_glb, &textured, &points, &broken];
    let o = Command::new("node").arg(root().join("bench/tools/validate_gltf.mjs")).args(files.iter().map(|p| p.as_os_str())).output().expect("node runs");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let text = String::from_utf8_lossy(&o.stdout);
    let reports: Vec<serde_json::Value> = text.lines().map(|l| serde_json::from_str(l).expect("a JSON line")).collect();
    assert_eq!(reports.len(), files.len(), "{text}");
    let (broken_report, reports) = reports.split_last().expect("reports");
    assert!(broken_report["errors"].as_u64().unwrap_or(0) > 0, "the validator passed a truncated file: {broken_report}");
    for r in reports {
        println!("{r}");
        assert_eq!((r["errors"].as_u64(), r["warnings"].as_u64()), (Some(0), Some(0)), "{}: {}", r["file"], r["messages"]);
    }
}

#[test]
fn splat_frames_read_in_plyfile_with_the_3dgs_attribute_names() {
    let have = Command::new("python3").args(["-c", "import plyfile"]).output().is_ok_and(|o| o.status.success());
    if !have {
        eprintln!("skipped: needs python3 with plyfile (bash .ci/run installs it)");
        return;
    }
    use srif_studio::pipeline::splats::io::{GAUSSIAN_PLY_PROPERTIES, GaussianCloud, write_gaussian_ply};
    let dir = tempfile::tempdir().expect("tempdir");
    let cloud = GaussianCloud {
        means: (0..40).map(|i| glam::Vec3::new(i as f32 * 0.1, -0.5, 0.25)).collect(),
        f_dc: vec![glam::Vec3::new(0.3, -0.2, 0.1); 40],
        opacity_logits: vec![1.5; 40],
        log_scales: vec![glam::Vec3::new(-3.0, -2.5, -4.0); 40],
        rotations: vec![[0.9, 0.1, -0.2, 0.3]; 40],
    };
    let path = dir.path().join("frame00.ply");
    write_gaussian_ply(&cloud, &path).expect("write");
    let o = Command::new("python3").arg(root().join("bench/tools/read_splat_ply.py")).arg(&path).output().expect("python runs");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let r: serde_json::Value = serde_json::from_slice(&o.stdout).expect("json");
    assert_eq!(r["count"], 40);
    let names: Vec<&str> = r["properties"].as_array().expect("names").iter().filter_map(|v| v.as_str()).collect();
    assert_eq!(names, GAUSSIAN_PLY_PROPERTIES.to_vec());
    assert!(r["types"].as_array().expect("types").iter().all(|t| t == "f4"), "{}", r["types"]);
    let first = &r["first"];
    assert_eq!(first["x"].as_f64(), Some(0.0));
    assert!((first["y"].as_f64().unwrap_or(0.0) + 0.5).abs() < 1e-6);
    assert!((first["opacity"].as_f64().unwrap_or(0.0) - 1.5).abs() < 1e-6);
    assert!((first["scale_2"].as_f64().unwrap_or(0.0) + 4.0).abs() < 1e-6);
    // Written normalised, in w x y z order.
    let q = [0.9f64, 0.1, -0.2, 0.3];
    let n = q.iter().map(|v| v * v).sum::<f64>().sqrt();
    assert!((first["rot_0"].as_f64().unwrap_or(0.0) - q[0] / n).abs() < 1e-6);
    assert!((first["rot_3"].as_f64().unwrap_or(0.0) - q[3] / n).abs() < 1e-6);
    let _ = Path::new("");
}

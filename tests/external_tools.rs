//! Our files through other people's readers and players: every GLB we write through the Khronos
//! glTF-Validator (0 errors, 0 warnings); the morph GLB played by three.js in headless Chromium
//! and compared with `srif export --t 0.5 --obj`; the OBJ (with MTL and texture) and the morph
//! GLB imported by Blender in background mode; the splat stage's 3DGS PLY through plyfile, the
//! Python reader splat tools use. `.ci/run` installs them all (Debian, npm into bench/tools,
//! pip) and names in `SRIF_EXTERNAL_TOOLS` the ones it installed: those tests must run. Elsewhere
//! a test whose tool is missing says so and does not run.

use srif_studio::geometry::io::{LoadOptions, load_mesh, save_mesh};
use srif_studio::geometry::{Mesh, Texture};
use std::path::{Path, PathBuf};
use std::process::Command;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn srif(args: &[&std::ffi::OsStr]) {
    let o = Command::new(env!("CARGO_BIN_EXE_srif"))
        .args(args)
        .env("XDG_RUNTIME_DIR", std::env::var("XDG_RUNTIME_DIR").unwrap_or_else(|_| "/tmp".into()))
        .output()
        .expect("srif runs");
    assert!(o.status.success(), "srif {args:?}: {}", String::from_utf8_lossy(&o.stderr));
}

/// Whether `tool` can run here; when `.ci/run` says it installed it, it must.
fn have(tool: &str, available: bool, needs: &str) -> bool {
    let promised = std::env::var("SRIF_EXTERNAL_TOOLS").is_ok_and(|v| v.split_whitespace().any(|t| t == tool));
    if !available {
        assert!(!promised, "SRIF_EXTERNAL_TOOLS names {tool}, but {needs} is not there");
        eprintln!("skipped: needs {needs} (bash .ci/run installs it)");
    }
    available
}

fn runs(program: &str, arg: &str) -> bool {
    Command::new(program).arg(arg).output().is_ok_and(|o| o.status.success())
}

/// The `v` lines of an OBJ, read here without our loader.
fn obj_vertices(path: &Path) -> Vec<[f64; 3]> {
    let text = std::fs::read_to_string(path).expect("read obj");
    text.lines()
        .filter_map(|l| l.strip_prefix("v "))
        .map(|l| {
            let v: Vec<f64> = l.split_whitespace().take(3).map(|x| x.parse().expect("a number")).collect();
            [v[0], v[1], v[2]]
        })
        .collect()
}

fn max_abs_difference(a: &[[f64; 3]], b: &[[f64; 3]]) -> f64 {
    assert_eq!(a.len(), b.len());
    a.iter().zip(b).flat_map(|(p, q)| (0..3).map(move |k| (p[k] - q[k]).abs())).fold(0.0, f64::max)
}

/// teapot_a with UVs and a 16×16 base-colour image.
fn textured_teapot() -> Mesh {
    let mut mesh: Mesh =
        load_mesh(&root().join("assets/teapot_a.obj"), &LoadOptions { weld: true, weld_tolerance: 0.0 })
            .expect("teapot")
            .mesh;
    mesh.uvs = Some(mesh.positions.iter().map(|p| glam::Vec2::new(p.x.fract().abs(), p.y.fract().abs())).collect());
    mesh.texture = Some(Texture {
        source_path: None,
        image: image::RgbaImage::from_fn(16, 16, |x, y| image::Rgba([(x * 16) as u8, (y * 16) as u8, 128, 255])),
    });
    mesh
}

/// A registration of a textured teapot (UVs, a 16×16 base-colour image) onto the other
/// teapot, exported as the OBJ at t = 0, at t = 0.5 (with MTL and texture) and as the morph GLB
/// with `frames` frames (odd, so t = 0.5 is a keyframe).
struct Exports {
    _dir: tempfile::TempDir,
    at_zero: PathBuf,
    at_half: PathBuf,
    morph: PathBuf,
}

fn textured_teapot_exports(frames: usize) -> Exports {
    let dir = tempfile::tempdir().expect("tempdir");
    let d = dir.path().to_path_buf();
    let mesh = textured_teapot();
    let source = d.join("textured_source.obj");
    save_mesh(&mesh, &source).expect("textured obj");
    let run = d.join("run");
    let target = root().join("assets/teapot_b.obj");
    srif(&[
        "register".as_ref(),
        source.as_os_str(),
        target.as_os_str(),
        "--out".as_ref(),
        run.as_os_str(),
        "--steps".as_ref(),
        "30".as_ref(),
        "--points".as_ref(),
        "200".as_ref(),
        "--hidden".as_ref(),
        "16".as_ref(),
    ]);
    let out = d.join("out");
    std::fs::create_dir_all(&out).expect("mkdir");
    let (at_zero, at_half, morph) = (out.join("at_zero.obj"), out.join("at_half.obj"), out.join("morph.glb"));
    let frames = frames.to_string();
    srif(&[
        "export".as_ref(),
        run.as_os_str(),
        "--glb".as_ref(),
        morph.as_os_str(),
        "--frames".as_ref(),
        frames.as_ref(),
        "--t".as_ref(),
        "0.5".as_ref(),
        "--obj".as_ref(),
        at_half.as_os_str(),
    ]);
    srif(&["export".as_ref(), run.as_os_str(), "--t".as_ref(), "0".as_ref(), "--obj".as_ref(), at_zero.as_os_str()]);
    Exports { _dir: dir, at_zero, at_half, morph }
}

#[test]
fn three_js_plays_the_morph_glb_to_the_mesh_we_export_at_half() {
    let chromium = std::env::var("CHROMIUM").unwrap_or_else(|_| "chromium".into());
    if !(have("node", runs("node", "--version"), "node")
        && have(
            "three",
            root().join("bench/tools/node_modules/three/build/three.module.js").is_file(),
            "bench/tools/node_modules/three",
        )
        && have("chromium", runs(&chromium, "--version"), "chromium"))
    {
        return;
    }
    let e = textured_teapot_exports(5);
    let out = e.morph.parent().expect("dir").to_path_buf();
    let o = Command::new("node")
        .arg(root().join("bench/tools/three_morph.mjs"))
        .arg(&e.morph)
        .arg("0.5")
        .arg(&out)
        .output()
        .expect("node runs");
    assert!(o.status.success(), "three_morph.mjs: {}", String::from_utf8_lossy(&o.stderr));
    let r: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("three_result.json")).expect("result")).expect("json");
    println!(
        "three.js r{}: clip {} of {} s at {} s, influences {}",
        r["three_revision"], r["clip"], r["duration"], r["time"], r["influences"]
    );
    assert_eq!(r["morph_targets"], 4);
    assert!((r["duration"].as_f64().unwrap_or(0.0) - 3.0).abs() < 1e-6, "{}", r["duration"]);
    // t = 0.5 is keyframe 2 of 5: the second target fully on, the others off.
    let influences: Vec<f64> =
        r["influences"].as_array().expect("influences").iter().filter_map(|v| v.as_f64()).collect();
    assert_eq!(influences.len(), 4);
    for (j, w) in influences.iter().enumerate() {
        assert!((w - if j == 1 { 1.0 } else { 0.0 }).abs() < 1e-4, "influences {influences:?}");
    }
    let flat: Vec<f64> = r["positions"].as_array().expect("positions").iter().filter_map(|v| v.as_f64()).collect();
    let three: Vec<[f64; 3]> = flat.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect();
    let ours = obj_vertices(&e.at_half);
    assert_eq!(three.len(), ours.len(), "vertex count");
    let error = max_abs_difference(&three, &ours);
    let moved = max_abs_difference(&obj_vertices(&e.at_zero), &ours);
    println!(
        "three.js at t = 0.5 vs srif export --t 0.5: max |difference| {error:.2e} (the shape moves {moved:.3} from t = 0)"
    );
    assert!(moved > 1e-3, "the morph hardly moves ({moved}), so this test would prove nothing");
    assert!(error < 1e-5, "three.js's vertices differ from the exported mesh by {error}");
    // The picture has the shape in it: a good share of pixels differ from the background.
    let png = image::open(out.join("three_morph.png")).expect("png").to_rgba8();
    let background = png.get_pixel(0, 0).0;
    let lit = png.pixels().filter(|p| p.0.iter().zip(background).any(|(a, b)| a.abs_diff(b) > 24)).count();
    assert!(lit * 50 > (png.width() * png.height()) as usize, "the render is (nearly) empty: {lit} shape pixels");
}

#[test]
fn blender_imports_the_textured_obj_and_the_morph_glb() {
    let blender = std::env::var("BLENDER").unwrap_or_else(|_| "blender".into());
    if !have("blender", runs(&blender, "--version"), "blender (with python3-numpy for its glTF importer)") {
        return;
    }
    let e = textured_teapot_exports(5);
    let report_path = e.morph.with_file_name("blender.json");
    let o = Command::new(&blender)
        .args(["-b", "--factory-startup", "--python-exit-code", "1", "--python"])
        .arg(root().join("bench/tools/blender_check.py"))
        .arg("--")
        .arg(&e.at_half)
        .arg(&e.morph)
        .arg("0.5")
        .arg(&report_path)
        .output()
        .expect("blender runs");
    let log = String::from_utf8_lossy(&o.stdout).to_string() + &String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success() && report_path.is_file(), "blender_check.py failed: {log}");
    let r: serde_json::Value = serde_json::from_slice(&std::fs::read(&report_path).expect("report")).expect("json");
    let ours = obj_vertices(&e.at_half);
    let text = std::fs::read_to_string(&e.at_half).expect("obj");
    let faces = text.lines().filter(|l| l.starts_with("f ")).count();
    let (obj, glb) = (&r["obj"], &r["glb"]);
    println!(
        "Blender {}: OBJ {} vertices, UVs {}, images {}; GLB shape keys {}, frames {} at {} fps",
        r["blender"],
        obj["vertices"],
        obj["uv_layers"],
        obj["images"],
        glb["shape_keys"],
        glb["frame_range"],
        glb["fps"]
    );
    for m in [obj, glb] {
        assert_eq!(m["vertices"].as_u64(), Some(ours.len() as u64));
        assert_eq!(m["faces"].as_u64(), Some(faces as u64));
        assert_eq!(m["uv_layers"].as_array().map(Vec::len), Some(1), "{}", m["uv_layers"]);
    }
    // The MTL's texture found and loaded, at its size.
    let images = obj["images"].as_array().expect("images");
    assert_eq!(images.len(), 1, "{}", obj["images"]);
    assert_eq!(images[0]["size"], serde_json::json!([16, 16]));
    assert_eq!(images[0]["pixels"].as_u64(), Some(16 * 16 * 4));
    // One shape key per morph target after the basis; the action spans the 3 s animation.
    let keys: Vec<&str> = glb["shape_keys"].as_array().expect("keys").iter().filter_map(|v| v.as_str()).collect();
    assert_eq!(keys.len(), 1 + 4, "{keys:?}");
    let fps = glb["fps"].as_f64().expect("fps");
    let range: Vec<f64> = glb["frame_range"].as_array().expect("range").iter().filter_map(|v| v.as_f64()).collect();
    assert_eq!(range.len(), 2);
    assert!(((range[1] - range[0]) - 3.0 * fps).abs() < 1.0, "frame range {range:?} at {fps} fps");
    // Played to t = 0.5, Blender's GLB is the OBJ we export at t = 0.5 (both turned Z-up).
    let blender_positions = |m: &serde_json::Value| -> Vec<[f64; 3]> {
        m["positions"]
            .as_array()
            .expect("positions")
            .iter()
            .map(|p| [0, 1, 2].map(|k| p[k].as_f64().unwrap_or(f64::NAN)))
            .collect()
    };
    let ours_z_up: Vec<[f64; 3]> = ours.iter().map(|p| [p[0], -p[2], p[1]]).collect();
    let obj_error = max_abs_difference(&blender_positions(obj), &ours_z_up);
    let glb_error = max_abs_difference(&blender_positions(glb), &ours_z_up);
    println!("Blender vs srif export --t 0.5: OBJ {obj_error:.2e}, GLB at frame {} {glb_error:.2e}", glb["frame"]);
    assert!(obj_error < 1e-5 && glb_error < 1e-5, "OBJ {obj_error}, GLB {glb_error}");
}
#[test]
fn every_glb_we_write_passes_the_khronos_validator() {
    if !(have("node", runs("node", "--version"), "node")
        && have(
            "gltf-validator",
            root().join("bench/tools/node_modules/gltf-validator").is_dir(),
            "bench/tools/node_modules/gltf-validator",
        ))
    {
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
    srif(&[
        "register".as_ref(),
        a.as_os_str(),
        b.as_os_str(),
        "--out".as_ref(),
        run.as_os_str(),
        "--steps".as_ref(),
        "5".as_ref(),
        "--points".as_ref(),
        "100".as_ref(),
        "--hidden".as_ref(),
        "16".as_ref(),
    ]);
    let morph = d.join("morph.glb");
    let at_t = d.join("at_t.obj");
    srif(&[
        "export".as_ref(),
        run.as_os_str(),
        "--glb".as_ref(),
        morph.as_os_str(),
        "--frames".as_ref(),
        "6".as_ref(),
        "--t".as_ref(),
        "0.5".as_ref(),
        "--obj".as_ref(),
        at_t.as_os_str(),
    ]);
    let at_t_glb = d.join("at_t.glb");
    srif(&["convert".as_ref(), at_t.as_os_str(), at_t_glb.as_os_str()]);
    // 3. A textured mesh (UVs and a base-colour image), as File > Export writes with a texture.
    let mesh = textured_teapot();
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
    // 5. The morph of a textured source (morph targets, animation, UVs and its image).
    let textured_exports = textured_teapot_exports(5);
    let files = [&converted, &morph, &at_t_glb, &textured, &points, &textured_exports.morph, &broken];
    let o = Command::new("node")
        .arg(root().join("bench/tools/validate_gltf.mjs"))
        .args(files.iter().map(|p| p.as_os_str()))
        .output()
        .expect("node runs");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let text = String::from_utf8_lossy(&o.stdout);
    let reports: Vec<serde_json::Value> = text.lines().map(|l| serde_json::from_str(l).expect("a JSON line")).collect();
    assert_eq!(reports.len(), files.len(), "{text}");
    let (broken_report, reports) = reports.split_last().expect("reports");
    assert!(
        broken_report["errors"].as_u64().unwrap_or(0) > 0,
        "the validator passed a truncated file: {broken_report}"
    );
    for r in reports {
        println!("{r}");
        assert_eq!(
            (r["errors"].as_u64(), r["warnings"].as_u64()),
            (Some(0), Some(0)),
            "{}: {}",
            r["file"],
            r["messages"]
        );
    }
}

#[test]
fn splat_frames_read_in_plyfile_with_the_3dgs_attribute_names() {
    let plyfile = Command::new("python3").args(["-c", "import plyfile"]).output().is_ok_and(|o| o.status.success());
    if !have("plyfile", plyfile, "python3 with plyfile") {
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
    let o = Command::new("python3")
        .arg(root().join("bench/tools/read_splat_ply.py"))
        .arg(&path)
        .output()
        .expect("python runs");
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
}

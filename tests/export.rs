//! Taking a registration away: meshes at t, the morph as glTF, GIF and PNG sweeps.

mod common;

use image::AnimationDecoder;
use srif_studio::geometry::io::{LoadOptions, load_mesh};
use std::path::PathBuf;
use std::process::Command;

fn srif(args: &[&str], paths: &[&PathBuf]) -> std::process::Output {
    let mut c = Command::new(env!("CARGO_BIN_EXE_srif"));
    c.args(args);
    for p in paths {
        c.arg(p);
    }
    c.output().unwrap()
}

#[test]
fn export_writes_meshes_morph_glb_gif_and_png_frames() {
    if !common::have_gpu() {
        return;
    }
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let (a, b) =
        (root.join("tests/data/gt-dev/wuson_anim0_bind.obj"), root.join("tests/data/gt-dev/wuson_anim0_t03.obj"));
    let out = Command::new(env!("CARGO_BIN_EXE_srif"))
        .arg("register")
        .arg(&a)
        .arg(&b)
        .args(["--steps", "6", "--points", "150", "--hidden", "16", "--no-weld", "--out"])
        .arg(&run)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));

    let (obj, glb, gif, pngs) = (
        dir.path().join("t1.obj"),
        dir.path().join("morph.glb"),
        dir.path().join("sweep.gif"),
        dir.path().join("frames"),
    );
    let out = srif(&["export"], &[&run]);
    assert!(!out.status.success(), "nothing to export is an error");
    let out = Command::new(env!("CARGO_BIN_EXE_srif"))
        .arg("export")
        .arg(&run)
        .args(["--t", "1", "--frames", "5", "--size", "96", "--obj"])
        .arg(&obj)
        .arg("--glb")
        .arg(&glb)
        .arg("--gif")
        .arg(&gif)
        .arg("--png-dir")
        .arg(&pngs)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));

    // The OBJ at t = 1 is the registered mesh.
    let exported = load_mesh(&obj, &LoadOptions::default()).unwrap().mesh;
    let registered = load_mesh(&run.join("registered.obj"), &LoadOptions::default()).unwrap().mesh;
    assert_eq!(exported.faces, registered.faces);
    let worst =
        exported.positions.iter().zip(&registered.positions).map(|(p, q)| p.distance(*q)).fold(0.0f32, f32::max);
    assert!(worst < 1e-4, "t = 1 equals registered.obj ({worst})");

    // The GLB parses back with 4 morph targets and a 5-keyframe animation.
    let (doc, buffers, _) = gltf::import(&glb).unwrap();
    let prim = doc.meshes().next().unwrap().primitives().next().unwrap();
    assert_eq!(prim.morph_targets().count(), 4);
    let anim = doc.animations().next().unwrap();
    let channel = anim.channels().next().unwrap();
    assert_eq!(channel.target().property(), gltf::animation::Property::MorphTargetWeights);
    let reader = channel.reader(|b| Some(&buffers[b.index()]));
    assert_eq!(reader.read_inputs().unwrap().count(), 5);

    // The GIF has the requested frames, and so does the PNG folder; the morph moves.
    let decoder =
        image::codecs::gif::GifDecoder::new(std::io::BufReader::new(std::fs::File::open(&gif).unwrap())).unwrap();
    let frames = decoder.into_frames().collect_frames().unwrap();
    assert_eq!(frames.len(), 5);
    assert_eq!(std::fs::read_dir(&pngs).unwrap().count(), 5);
    let first = image::open(pngs.join("frame_000.png")).unwrap().to_rgba8();
    let last = image::open(pngs.join("frame_004.png")).unwrap().to_rgba8();
    let differing = first.pixels().zip(last.pixels()).filter(|(p, q)| p.0 != q.0).count();
    assert!(differing > 50, "the first and last frames differ ({differing} pixels)");
}

/// `srif register` welds repeated vertices internally but writes every per-vertex result in the
/// files' own vertex order, and `srif export` reads it back the same way (issue #27: a file with
/// repeated vertices used to get maps over the welded vertices, shifted for most of the file).
#[test]
fn register_and_export_write_per_vertex_results_in_the_files_vertex_order() {
    if !common::have_gpu() {
        return;
    }
    use srif_studio::pipeline::inputs::load_shape;
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    // The Utah teapot's OBJ repeats vertices along its patch seams (792 in the file, 529 apart).
    let (a, b) = (root.join("assets/teapot_a.obj"), root.join("assets/teapot_b.obj"));
    let source = load_shape(&a, true).unwrap();
    let order = source.loaded.file_order.clone().expect("teapot_a repeats vertices");
    let file_vertices = order.file_vertices();
    assert!(file_vertices > source.loaded.mesh.vertex_count());
    let target_vertices = load_shape(&b, false).unwrap().loaded.mesh.vertex_count();
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let out = Command::new(env!("CARGO_BIN_EXE_srif"))
        .arg("register")
        .arg(&a)
        .arg(&b)
        .args(["--steps", "6", "--points", "150", "--hidden", "16", "--out"])
        .arg(&run)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let read_map = |name: &str| -> Vec<usize> {
        std::fs::read_to_string(run.join(name)).unwrap().lines().map(|l| l.trim().parse().unwrap()).collect()
    };
    let (s2t, t2s) = (read_map("s2t.txt"), read_map("t2s.txt"));
    assert_eq!(s2t.len(), file_vertices, "one line per vertex of the source file");
    assert_eq!(t2s.len(), target_vertices);
    assert!(s2t.iter().all(|&j| j < target_vertices) && t2s.iter().all(|&i| i < file_vertices));
    let registered = load_mesh(&run.join("registered.obj"), &LoadOptions::default()).unwrap().mesh;
    assert_eq!(registered.vertex_count(), file_vertices);
    assert_eq!(registered.faces, order.file.faces, "the file's own faces");
    for (i, &w) in order.welded_of.iter().enumerate() {
        let twin = order.first_file_vertex[w as usize] as usize;
        assert_eq!(s2t[i], s2t[twin], "file vertex {i} and its twin {twin} go to the same place");
        assert_eq!(registered.positions[i], registered.positions[twin]);
    }
    // t2s names file vertices: the first of each welded group.
    assert!(t2s.iter().all(|&i| order.first_file_vertex[order.welded_of[i] as usize] as usize == i));
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("report.json")).unwrap()).unwrap();
    assert_eq!(report["file_vertices"]["source"].as_u64(), Some(file_vertices as u64));

    // The export at t = 1 is the registered mesh, in the same order.
    let obj = dir.path().join("t1.obj");
    let export_at_1 = || {
        Command::new(env!("CARGO_BIN_EXE_srif"))
            .arg("export")
            .arg(&run)
            .args(["--t", "1", "--obj"])
            .arg(&obj)
            .output()
            .unwrap()
    };
    let out = export_at_1();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let exported = load_mesh(&obj, &LoadOptions::default()).unwrap().mesh;
    assert_eq!((exported.vertex_count(), &exported.faces), (file_vertices, &registered.faces));
    let worst =
        exported.positions.iter().zip(&registered.positions).map(|(p, q)| p.distance(*q)).fold(0.0f32, f32::max);
    assert!(worst < 1e-3, "export at t = 1 differs from registered.obj by {worst}");

    // A report that is not one (a field of the wrong type, another format): refused, naming it.
    let report_path = run.join("report.json");
    for (field, value) in [("source_vertices", "many"), ("format", "srif-register/0")] {
        let mut broken = report.clone();
        broken[field] = value.into();
        std::fs::write(&report_path, serde_json::to_string(&broken).unwrap()).unwrap();
        let out = export_at_1();
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success() && err.contains("report.json"), "{err}");
    }
}

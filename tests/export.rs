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
    let (a, b) = (root.join("tests/data/gt-dev/wuson_anim0_bind.obj"), root.join("tests/data/gt-dev/wuson_anim0_t03.obj"));
    let out = Command::new(env!("CARGO_BIN_EXE_srif"))
        .arg("register")
        .arg(&a)
        .arg(&b)
        .args(["--steps", "6", "--points", "150", "--hidden", "16", "--no-weld", "--out"])
        .arg(&run)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));

    let (obj, glb, gif, pngs) = (dir.path().join("t1.obj"), dir.path().join("morph.glb"), dir.path().join("sweep.gif"), dir.path().join("frames"));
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
    let worst = exported.positions.iter().zip(&registered.positions).map(|(p, q)| p.distance(*q)).fold(0.0f32, f32::max);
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
    let decoder = image::codecs::gif::GifDecoder::new(std::io::BufReader::new(std::fs::File::open(&gif).unwrap())).unwrap();
    let frames = decoder.into_frames().collect_frames().unwrap();
    assert_eq!(frames.len(), 5);
    assert_eq!(std::fs::read_dir(&pngs).unwrap().count(), 5);
    let first = image::open(pngs.join("frame_000.png")).unwrap().to_rgba8();
    let last = image::open(pngs.join("frame_004.png")).unwrap().to_rgba8();
    let differing = first.pixels().zip(last.pixels()).filter(|(p, q)| p.0 != q.0).count();
    assert!(differing > 50, "the first and last frames differ ({differing} pixels)");
}

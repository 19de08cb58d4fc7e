//! glTF rules our GLB writer must keep (what the Khronos validator checks for them): animation
//! data in views without a target, vertex attributes in ARRAY_BUFFER views, indices in
//! ELEMENT_ARRAY_BUFFER views, and sampler inputs with their bounds.

use std::path::PathBuf;
use std::process::Command;

#[test]
fn the_morph_glb_keeps_animation_data_out_of_vertex_buffer_views() {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let (a, b) =
        (root.join("tests/data/gt-dev/wuson_anim0_bind.obj"), root.join("tests/data/gt-dev/wuson_anim0_t01.obj"));
    let out = Command::new(env!("CARGO_BIN_EXE_srif"))
        .arg("register")
        .args([&a, &b])
        .args(["--steps", "3", "--points", "100", "--hidden", "8", "--no-weld", "--no-refine", "--out"])
        .arg(&run)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let glb = dir.path().join("morph.glb");
    let out = Command::new(env!("CARGO_BIN_EXE_srif"))
        .arg("export")
        .arg(&run)
        .args(["--frames", "4", "--glb"])
        .arg(&glb)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let doc = gltf::Gltf::open(&glb).unwrap();
    let anim = doc.animations().next().expect("an animation");
    for sampler in anim.samplers() {
        for acc in [sampler.input(), sampler.output()] {
            let view = acc.view().unwrap();
            assert!(view.target().is_none(), "animation accessor {} sits in a targeted view", acc.index());
        }
        assert!(sampler.input().min().is_some() && sampler.input().max().is_some(), "sampler input needs min/max");
    }
    let prim = doc.meshes().next().unwrap().primitives().next().unwrap();
    for (_, acc) in prim.attributes() {
        assert_eq!(acc.view().unwrap().target(), Some(gltf::buffer::Target::ArrayBuffer));
    }
    for target in prim.morph_targets() {
        assert_eq!(target.positions().unwrap().view().unwrap().target(), Some(gltf::buffer::Target::ArrayBuffer));
    }
    assert_eq!(prim.indices().unwrap().view().unwrap().target(), Some(gltf::buffer::Target::ElementArrayBuffer));
    // No view is shared between accessors of different kinds.
    let mut uses = std::collections::HashMap::new();
    for acc in doc.accessors() {
        *uses.entry(acc.view().unwrap().index()).or_insert(0) += 1;
    }
    assert!(uses.values().all(|&n| n == 1), "one accessor per view");
}

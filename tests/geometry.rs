//! Mesh I/O, validation, normalisation and alignment.

use glam::{Quat, Vec2, Vec3};
use srif_studio::geometry::io::{GlbBuilder, LoadOptions, MeshIoError, PlyEncoding, load_mesh, save_mesh, save_ply};
use srif_studio::geometry::transform::{Alignment, CenterMode, NormalizedMesh, unit_sphere_normalization};
use srif_studio::geometry::validate::{InvalidMesh, Warning};
use srif_studio::geometry::{Mesh, Texture, align, spatial};
use std::path::{Path, PathBuf};

fn data(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data").join(name)
}
fn asset(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("assets").join(name)
}

/// A torus with normals, UVs, colours and a small texture: every attribute a format can carry.
fn rich_mesh() -> Mesh {
    let mut m = srif_studio::geometry::primitives::torus(400);
    let n = m.positions.len();
    m.normals = Some(m.compute_vertex_normals());
    m.uvs = Some((0..n).map(|i| Vec2::new((i % 17) as f32 / 16.0, (i % 5) as f32 / 4.0)).collect());
    m.colors = Some((0..n).map(|i| [(i % 3) as f32 / 2.0, (i % 4) as f32 / 3.0, 1.0]).collect());
    let img = image::RgbaImage::from_fn(8, 4, |x, y| image::Rgba([(x * 30) as u8, (y * 60) as u8, 7, 255]));
    m.texture = Some(Texture { source_path: None, image: img });
    m.name = "rich".into();
    m
}

fn assert_close(a: &[Vec3], b: &[Vec3], tol: f32) {
    assert_eq!(a.len(), b.len());
    for (i, (p, q)) in a.iter().zip(b).enumerate() {
        assert!(p.distance(*q) <= tol, "vertex {i}: {p} vs {q}");
    }
}

#[test]
fn obj_round_trip_keeps_geometry_uvs_normals_and_texture() {
    let dir = tempfile::tempdir().unwrap();
    let m = rich_mesh();
    let path = dir.path().join("rich.obj");
    save_mesh(&m, &path).unwrap();
    assert!(dir.path().join("rich.mtl").is_file() && dir.path().join("rich_diffuse.png").is_file());
    let back = load_mesh(&path, &LoadOptions::default()).unwrap().mesh;
    assert_eq!(back.positions, m.positions, "OBJ writes shortest round-trip floats");
    assert_eq!(back.faces, m.faces);
    assert_eq!(back.uvs, m.uvs);
    assert_close(back.normals.as_ref().unwrap(), m.normals.as_ref().unwrap(), 1e-6);
    let c0 = back.colors.as_ref().unwrap();
    assert_eq!(c0, m.colors.as_ref().unwrap());
    assert_eq!(back.texture.as_ref().unwrap().image, m.texture.as_ref().unwrap().image);
}

#[test]
fn ply_round_trip_binary_and_ascii() {
    let dir = tempfile::tempdir().unwrap();
    let m = rich_mesh();
    for (name, enc) in [("b.ply", PlyEncoding::BinaryLittleEndian), ("a.ply", PlyEncoding::Ascii)] {
        let path = dir.path().join(name);
        save_ply(&m, &path, enc).unwrap();
        let back = load_mesh(&path, &LoadOptions::default()).unwrap().mesh;
        assert_close(&back.positions, &m.positions, 1e-5);
        assert_eq!(back.faces, m.faces, "{name}");
        let (u0, u1) = (back.uvs.unwrap(), m.uvs.clone().unwrap());
        assert!(u0.iter().zip(&u1).all(|(a, b)| a.distance(*b) < 1e-6), "{name} uvs");
        // Colours are stored as bytes: within half a step.
        let (c0, c1) = (back.colors.unwrap(), m.colors.clone().unwrap());
        assert!(c0.iter().zip(&c1).all(|(a, b)| (0..3).all(|k| (a[k] - b[k]).abs() <= 0.5 / 255.0 + 1e-6)));
    }
}

#[test]
fn off_and_glb_round_trip() {
    let dir = tempfile::tempdir().unwrap();
    let m = rich_mesh();
    let off = dir.path().join("m.off");
    save_mesh(&m, &off).unwrap();
    let back = load_mesh(&off, &LoadOptions::default()).unwrap().mesh;
    assert_eq!(back.positions, m.positions);
    assert_eq!(back.faces, m.faces);

    let glb = dir.path().join("m.glb");
    save_mesh(&m, &glb).unwrap();
    let back = load_mesh(&glb, &LoadOptions::default()).unwrap().mesh;
    assert_eq!(back.positions, m.positions);
    assert_eq!(back.faces, m.faces);
    let (u0, u1) = (back.uvs.unwrap(), m.uvs.clone().unwrap());
    assert!(u0.iter().zip(&u1).all(|(a, b)| a.distance(*b) < 1e-6), "glTF flips v on write and read");
    assert_close(back.normals.as_ref().unwrap(), m.normals.as_ref().unwrap(), 1e-6);
    assert_eq!(back.texture.unwrap().image, m.texture.unwrap().image);
    // The file is valid glTF for other tools too.
    let parsed = gltf::Gltf::open(&glb).unwrap();
    assert_eq!(parsed.meshes().count(), 1);
}

#[test]
fn gltf_node_transforms_are_applied() {
    let dir = tempfile::tempdir().unwrap();
    let mut b = GlbBuilder::new();
    let pos = b.add_f32(&[0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0], 3, true);
    let idx = b.add_indices(&[0, 1, 2]);
    // Parent scales by 2, child translates by (1, 2, 3): world = 2 * (p + t).
    let doc = serde_json::json!({
        "asset": { "version": "2.0" }, "scene": 0, "scenes": [{ "nodes": [0] }],
        "nodes": [ { "scale": [2.0, 2.0, 2.0], "children": [1] }, { "translation": [1.0, 2.0, 3.0], "mesh": 0 } ],
        "meshes": [{ "primitives": [{ "attributes": { "POSITION": pos }, "indices": idx }] }],
    });
    let path = dir.path().join("nodes.glb");
    std::fs::write(&path, b.finish(doc)).unwrap();
    let m = load_mesh(&path, &LoadOptions::default()).unwrap().mesh;
    assert_close(&m.positions, &[Vec3::new(2.0, 4.0, 6.0), Vec3::new(4.0, 4.0, 6.0), Vec3::new(2.0, 6.0, 6.0)], 1e-6);
}

#[test]
fn teapot_welds_from_792_to_529_vertices() {
    let raw = load_mesh(&asset("teapot_a.obj"), &LoadOptions::default()).unwrap();
    assert_eq!(raw.mesh.vertex_count(), 792);
    let welded = load_mesh(&asset("teapot_a.obj"), &LoadOptions { weld: true, weld_tolerance: 0.0 }).unwrap();
    assert_eq!(welded.mesh.vertex_count(), 529);
    assert_eq!(welded.mesh.face_count(), raw.mesh.face_count());
    assert!(welded.report.warnings.contains(&Warning::Welded { removed: 263 }));
    let other = load_mesh(&asset("teapot_b.obj"), &LoadOptions::default()).unwrap();
    assert_eq!(other.mesh.vertex_count(), 529);
    // What welding did is kept, so results can go back to the file's vertex order.
    let order = welded.file_order.as_ref().expect("a file order after welding");
    assert_eq!((order.file_vertices(), order.first_file_vertex.len()), (792, 529));
    assert_eq!(order.file.faces, raw.mesh.faces);
    for (i, &w) in order.welded_of.iter().enumerate() {
        assert_eq!(raw.mesh.positions[i], welded.mesh.positions[w as usize], "file vertex {i}");
    }
    assert_eq!(order.to_file(&welded.mesh.positions), raw.mesh.positions);
    assert_eq!(order.to_welded(&raw.mesh.positions), welded.mesh.positions);
    assert!(other.file_order.is_none() && raw.file_order.is_none());
}

#[test]
fn maps_between_welded_meshes_go_back_to_the_files_vertex_order() {
    use srif_studio::geometry::map_in_file_order;
    // File a: 4 vertices, vertex 3 repeats vertex 1. File b: 3 vertices, vertex 0 repeats 2.
    let quad = |positions: Vec<Vec3>, faces: Vec<[u32; 3]>| Mesh { positions, faces, ..Default::default() };
    let (p, q, r) = (Vec3::ZERO, Vec3::X, Vec3::Y);
    let mut a = quad(vec![p, q, r, q], vec![[0, 1, 2], [0, 2, 3]]);
    let mut b = quad(vec![r, p, r, q], vec![[1, 3, 2], [1, 3, 0]]);
    let oa = a.weld_keeping_file_order(0.0).expect("a welds");
    let ob = b.weld_keeping_file_order(0.0).expect("b welds");
    assert_eq!((a.vertex_count(), b.vertex_count()), (3, 3));
    assert_eq!(oa.welded_of, vec![0, 1, 2, 1]);
    assert_eq!(ob.welded_of, vec![0, 1, 0, 2]);
    // Welded a -> welded b: a's (p, q, r) to b's (p = 1, q = 2, r = 0).
    let welded_map = vec![1, 2, 0];
    let file_map = map_in_file_order(&welded_map, Some(&oa), Some(&ob));
    // Every file vertex of a, twins included, to the first file vertex of b at that position.
    assert_eq!(file_map, vec![1, 3, 0, 3]);
    assert_eq!(map_in_file_order(&welded_map, None, None), welded_map);
    assert_eq!(oa.file_mesh("a", &a.positions).positions, vec![p, q, r, q]);
}

#[test]
fn malformed_files_give_clear_errors() {
    let err = |name: &str| {
        let e = load_mesh(&data(name), &LoadOptions::default()).expect_err(name);
        let text = e.to_string();
        assert!(text.contains(name), "error for {name} names the file: {text}");
        e
    };
    assert!(matches!(err("empty.obj"), MeshIoError::Invalid { problem: InvalidMesh::Empty, .. }));
    match err("nan.obj") {
        MeshIoError::Invalid { problem: InvalidMesh::NonFinite { index, .. }, .. } => assert_eq!(index, 2),
        e => panic!("nan.obj: {e}"),
    }
    let bad = err("bad_index.obj");
    assert!(bad.to_string().contains("vertex that does not exist"), "{bad}");
    match err("bad_index.off") {
        MeshIoError::Invalid {
            problem: InvalidMesh::FaceIndexOutOfRange { face: 0, index: 7, vertex_count: 3 },
            ..
        } => {}
        e => panic!("bad_index.off: {e}"),
    }
    assert!(matches!(err("truncated.ply"), MeshIoError::Parse { format: "PLY", .. }));
    assert!(matches!(err("garbage.ply"), MeshIoError::Parse { format: "PLY", .. }));
    assert!(matches!(err("points.xyz"), MeshIoError::UnknownFormat { .. }));
    let missing = err("does_not_exist.obj");
    assert!(matches!(missing, MeshIoError::Io { .. }));
}

#[test]
fn odd_meshes_load_with_warnings() {
    let nm = load_mesh(&data("nonmanifold.obj"), &LoadOptions::default()).unwrap();
    assert!(nm.report.warnings.contains(&Warning::NonManifoldEdges(1)), "{:?}", nm.report.warnings);
    let dg = load_mesh(&data("degenerate.obj"), &LoadOptions::default()).unwrap();
    assert!(dg.report.warnings.contains(&Warning::DegenerateFaces(1)), "{:?}", dg.report.warnings);
    let cloud = load_mesh(&data("cloud.ply"), &LoadOptions::default()).unwrap();
    assert!(cloud.mesh.is_point_cloud());
    assert_eq!(cloud.mesh.vertex_count(), 4);
    assert_eq!(cloud.mesh.colors.as_ref().unwrap()[1], [0.0, 1.0, 0.0]);
    assert!(cloud.report.warnings.contains(&Warning::PointCloud));
    let quad = load_mesh(&data("quad.off"), &LoadOptions::default()).unwrap();
    assert_eq!(quad.mesh.face_count(), 2, "polygons are fan-triangulated");
    assert!((quad.mesh.area() - 1.0).abs() < 1e-6);
}

#[test]
fn failed_write_leaves_no_file_and_overwrite_is_whole() {
    let dir = tempfile::tempdir().unwrap();
    let m = rich_mesh();
    let missing_dir = dir.path().join("no/such/dir/m.ply");
    assert!(save_mesh(&m, &missing_dir).is_err());
    let path = dir.path().join("m.ply");
    save_mesh(&m, &path).unwrap();
    let mut small = m.clone();
    small.faces.truncate(3);
    save_mesh(&small, &path).unwrap();
    assert_eq!(load_mesh(&path, &LoadOptions::default()).unwrap().mesh.face_count(), 3);
    let leftovers: Vec<_> = std::fs::read_dir(dir.path())
        .unwrap()
        .flatten()
        .filter(|e| e.file_name().to_string_lossy().ends_with(".tmp"))
        .collect();
    assert!(leftovers.is_empty(), "temporary files are renamed or removed");
}

#[test]
fn normalisation_puts_shape_in_unit_sphere_and_inverts() {
    let m = load_mesh(&asset("teapot_b.obj"), &LoadOptions::default()).unwrap().mesh;
    for mode in [CenterMode::BoundingBox, CenterMode::Centroid] {
        let n = NormalizedMesh::new(&m, mode).unwrap();
        let max_r = n.mesh.positions.iter().map(|p| p.length()).fold(0.0f32, f32::max);
        assert!((max_r - 1.0).abs() < 1e-5, "max radius {max_r}");
        let c = match mode {
            CenterMode::BoundingBox => n.mesh.bbox().unwrap().center(),
            CenterMode::Centroid => n.mesh.positions.iter().copied().sum::<Vec3>() / n.mesh.vertex_count() as f32,
        };
        assert!(c.length() < 1e-5, "{mode:?} centre {c}");
        let back: Vec<Vec3> = n.mesh.positions.iter().map(|&p| n.original_from_normalized().apply(p)).collect();
        assert_close(&back, &m.positions, 1e-5);
    }
    assert!(unit_sphere_normalization(&[Vec3::ONE, Vec3::ONE], CenterMode::BoundingBox).is_none());
}

#[test]
fn alignment_snaps_flips_and_mirrors_winding() {
    let mut a = Alignment::default();
    for _ in 0..4 {
        a.snap_quarter_turn(1, true);
    }
    assert!(a.rotation().angle_between(Quat::IDENTITY) < 1e-4, "four quarter turns are identity: {:?}", a.euler_deg);
    a.snap_quarter_turn(2, true);
    assert!(a.apply(Vec3::X).distance(Vec3::Y) < 1e-5);
    let mut f = Alignment::default();
    f.flip[0] = true;
    assert!(f.mirrors());
    assert_eq!(f.apply(Vec3::new(1.0, 2.0, 3.0)), Vec3::new(-1.0, 2.0, 3.0));
    let tri = Mesh { positions: vec![Vec3::ZERO, Vec3::X, Vec3::Y], faces: vec![[0, 1, 2]], ..Default::default() };
    let n0 = tri.compute_vertex_normals()[0];
    let flipped = f.apply_to_mesh(&tri);
    assert_eq!(flipped.faces[0], [0, 2, 1], "mirroring reverses winding so normals stay outward");
    assert!((flipped.compute_vertex_normals()[0] - n0).length() < 1e-6);
}

#[test]
fn pca_and_icp_recover_a_rigid_motion() {
    let m = load_mesh(&asset("teapot_b.obj"), &LoadOptions::default()).unwrap().mesh;
    let src = NormalizedMesh::new(&m, CenterMode::BoundingBox).unwrap().mesh.positions;
    // The target is the source rotated and moved; the right alignment undoes that.
    let q = Quat::from_euler(glam::EulerRot::XYZ, 0.5, -1.1, 0.3);
    let tgt: Vec<Vec3> = src.iter().map(|&p| q * p + Vec3::new(0.1, -0.05, 0.2)).collect();
    let before = spatial::chamfer_squared(&src, &tgt).unwrap();
    let pca = align::pca_align(&src, &tgt, &Alignment::default()).unwrap();
    let moved: Vec<Vec3> = tgt.iter().map(|&p| pca.apply(p)).collect();
    let after_pca = spatial::chamfer_squared(&src, &moved).unwrap();
    assert!(after_pca < before * 0.2, "PCA: {before} -> {after_pca}");
    let icp = align::icp_align(&src, &tgt, &pca, 50, false).unwrap();
    let moved: Vec<Vec3> = tgt.iter().map(|&p| icp.alignment.apply(p)).collect();
    let after_icp = spatial::chamfer_squared(&src, &moved).unwrap();
    assert!(after_icp < 1e-6, "ICP ends on the exact overlay: {after_icp}");
    assert!(icp.rms_after <= icp.rms_before);
}

#[test]
fn chamfer_matches_brute_force() {
    let a: Vec<Vec3> =
        (0..200).map(|i| Vec3::new((i as f32 * 0.37).sin(), (i as f32 * 0.11).cos(), (i % 7) as f32 * 0.1)).collect();
    let b: Vec<Vec3> =
        (0..150).map(|i| Vec3::new((i as f32 * 0.23).cos(), (i as f32 * 0.41).sin(), (i % 5) as f32 * 0.2)).collect();
    let brute = |x: &[Vec3], y: &[Vec3]| {
        x.iter().map(|p| y.iter().map(|q| p.distance_squared(*q)).fold(f32::MAX, f32::min) as f64).sum::<f64>()
            / x.len() as f64
    };
    let expected = (brute(&a, &b) + brute(&b, &a)) as f32;
    let got = spatial::chamfer_squared(&a, &b).unwrap();
    assert!((got - expected).abs() < 1e-5 * expected.max(1.0), "{got} vs {expected}");
}

#[test]
fn obj_keeps_file_vertex_order_and_splits_seams_after_file_vertices() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("seam.obj");
    // Faces use vertices in the order 3, 1, 2, 4; vertex 4 appears with two UVs (a seam);
    // vertex 5 is used by no face.
    std::fs::write(
        &path,
        "v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nv 5 5 5\nvt 0 0\nvt 1 0\nvt 1 1\nvt 0 1\nvt 0.5 0.5\n\
         f 3/3 1/1 2/2\nf 3/3 4/4 1/1\nf 4/5 1/1 3/3\n",
    )
    .unwrap();
    let m = load_mesh(&path, &LoadOptions::default()).unwrap().mesh;
    assert_eq!(m.vertex_count(), 6, "five file vertices plus one seam copy");
    assert_eq!(m.positions[..5], [Vec3::ZERO, Vec3::X, Vec3::new(1.0, 1.0, 0.0), Vec3::Y, Vec3::splat(5.0)]);
    assert_eq!(m.positions[5], Vec3::Y);
    assert_eq!(m.faces, vec![[2, 0, 1], [2, 3, 0], [5, 0, 2]]);
    let uvs = m.uvs.as_ref().unwrap();
    assert_eq!((uvs[3], uvs[5]), (Vec2::new(0.0, 1.0), Vec2::new(0.5, 0.5)));
    let welded = load_mesh(&path, &LoadOptions { weld: true, weld_tolerance: 0.0 }).unwrap();
    assert_eq!(welded.mesh.vertex_count(), 5);
    assert_eq!(welded.mesh.faces[2], [3, 0, 2], "the seam copy folds back into file vertex 4");
    assert!(welded.report.warnings.contains(&Warning::UnreferencedVertices(1)));
}

#[test]
fn matched_area_gives_the_target_the_sources_area_and_centroid() {
    // The straight and the bent tube: one isometric shape, normalised by different boxes.
    let load = |name: &str| {
        let m = load_mesh(&data(&format!("gt-synth/{name}.obj")), &LoadOptions { weld: false, weld_tolerance: 0.0 })
            .expect(name)
            .mesh;
        NormalizedMesh::new(&m, CenterMode::BoundingBox).expect("normalise").mesh
    };
    let (straight, bent) = (load("tube_straight"), load("tube_bent"));
    let ratio = bent.area() / straight.area();
    assert!(ratio > 1.1, "per-shape normalisation scales the two poses differently (area ratio {ratio})");
    let turned =
        Alignment { euler_deg: [0.0, 30.0, 0.0], flip: [true, false, false], scale: 0.7, translation: [0.3, 0.0, 0.0] };
    let matched = turned.with_matched_area(&straight, &bent).expect("areas");
    assert_eq!((matched.euler_deg, matched.flip), (turned.euler_deg, turned.flip), "rotation and flips kept");
    let aligned = matched.apply_to_mesh(&bent);
    assert!((aligned.area() / straight.area() - 1.0).abs() < 1e-4, "areas {} vs {}", aligned.area(), straight.area());
    let (_, aligned_centroid) = aligned.area_and_centroid().expect("area");
    let (_, source_centroid) = straight.area_and_centroid().expect("area");
    assert!(aligned_centroid.distance(source_centroid) < 1e-4);
    assert!(Alignment::default().with_matched_area(&straight, &Mesh::default()).is_none(), "no area: None");
}

#[test]
fn the_synthetic_pairs_are_ground_truth_pairs() {
    // Same vertex order and faces, so ground truth is the identity. The figure's parts move
    // rigidly; the rope's rings change a little with the curvature they slide to; the tube is
    // skinned, so it shrinks on the inside of its joints as skinned meshes do (mean and worst
    // relative change of an edge's length, as measured when they were made).
    for (a, b, mean_limit, worst_limit) in [
        ("tube_straight", "tube_bent", 0.03, 0.18),
        ("rope_a", "rope_slid", 0.015, 0.05),
        ("figure_a", "figure_b", 1e-4, 1e-3),
    ] {
        let load = |n: &str| {
            load_mesh(&data(&format!("gt-synth/{n}.obj")), &LoadOptions { weld: false, weld_tolerance: 0.0 })
                .expect(n)
                .mesh
        };
        let (ma, mb) = (load(a), load(b));
        assert_eq!(ma.faces, mb.faces, "{a}/{b}: the same triangulation");
        let changes: Vec<f32> = ma
            .faces
            .iter()
            .flat_map(|f| [(f[0], f[1]), (f[1], f[2]), (f[2], f[0])])
            .map(|(i, j)| {
                let la = ma.positions[i as usize].distance(ma.positions[j as usize]);
                let lb = mb.positions[i as usize].distance(mb.positions[j as usize]);
                (lb / la - 1.0).abs()
            })
            .collect();
        let mean = changes.iter().sum::<f32>() / changes.len() as f32;
        let worst = changes.iter().copied().fold(0.0f32, f32::max);
        assert!(
            mean < mean_limit && worst < worst_limit,
            "{a}/{b}: edges change length by {:.2} % on average, {:.1} % at worst",
            mean * 100.0,
            worst * 100.0
        );
        assert!(ma.positions.iter().zip(&mb.positions).any(|(p, q)| p.distance(*q) > 0.1), "{a}/{b}: the pose changes");
    }
}

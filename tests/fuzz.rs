//! Seeded mutations of real files in every format the app reads: never a panic, every failure
//! an error naming the file. Mutations: bit flips, truncation, duplicated byte ranges, huge
//! counts in headers, NaN/Inf/overflowing numbers, negative and huge indices.

mod common;

use srif_studio::geometry::io::{LoadOptions, PlyEncoding, load_mesh, save_mesh, save_ply};
use srif_studio::pipeline::flow::net::SeededRng;
use std::path::{Path, PathBuf};

fn asset(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("assets").join(name)
}

fn pick(rng: &mut SeededRng, n: usize) -> usize {
    ((rng.next_f32() * n as f32) as usize).min(n.saturating_sub(1))
}

/// Numbers that break parsers and allocators.
const NASTY: [&str; 10] =
    ["nan", "inf", "-inf", "1e39", "-1", "2147483647", "4294967296", "99999999999999999999", "-2147483648", "0"];

/// One seeded mutation of `bytes`.
fn mutate(bytes: &[u8], rng: &mut SeededRng) -> Vec<u8> {
    let mut b = bytes.to_vec();
    if b.is_empty() {
        return b;
    }
    match pick(rng, 6) {
        0 => {
            for _ in 0..1 + pick(rng, 8) {
                let i = pick(rng, b.len());
                b[i] ^= 1 << pick(rng, 8);
            }
        }
        1 => b.truncate(pick(rng, b.len())),
        2 => {
            let start = pick(rng, b.len());
            let len = pick(rng, (b.len() - start).min(4096)) + 1;
            let chunk = b[start..(start + len).min(b.len())].to_vec();
            let at = pick(rng, b.len());
            b.splice(at..at, chunk);
        }
        3 | 4 => {
            // Replace a run of digits (a count, an index or a coordinate) with a nasty number.
            let digits: Vec<usize> =
                (0..b.len()).filter(|&i| b[i].is_ascii_digit() && (i == 0 || !b[i - 1].is_ascii_digit())).collect();
            if digits.is_empty() {
                return b;
            }
            let start = digits[pick(rng, digits.len())];
            let end = (start..b.len()).find(|&i| !b[i].is_ascii_digit() && b[i] != b'.').unwrap_or(b.len());
            b.splice(start..end, NASTY[pick(rng, NASTY.len())].bytes());
        }
        _ => {
            // Raw little-endian garbage over a 4-byte word (binary counts and floats).
            let i = pick(rng, b.len().saturating_sub(4).max(1));
            let word: [u8; 4] = match pick(rng, 4) {
                0 => f32::NAN.to_le_bytes(),
                1 => f32::INFINITY.to_le_bytes(),
                2 => u32::MAX.to_le_bytes(),
                _ => 0x7fff_ffffu32.to_le_bytes(),
            };
            for (k, w) in word.iter().enumerate() {
                if i + k < b.len() {
                    b[i + k] = *w;
                }
            }
        }
    }
    b
}

/// Seeds of every format: real files, small enough for thousands of cases.
fn seeds(dir: &Path) -> Vec<(String, Vec<u8>)> {
    let teapot =
        load_mesh(&asset("teapot_a.obj"), &LoadOptions { weld: true, weld_tolerance: 0.0 }).expect("teapot").mesh;
    let mut out = vec![("teapot.obj".to_string(), std::fs::read(asset("teapot_a.obj")).expect("obj"))];
    let ply_bin = dir.join("seed_bin.ply");
    save_ply(&teapot, &ply_bin, PlyEncoding::BinaryLittleEndian).expect("ply");
    out.push(("teapot_bin.ply".into(), std::fs::read(&ply_bin).expect("read")));
    let ply_ascii = dir.join("seed_ascii.ply");
    save_ply(&teapot, &ply_ascii, PlyEncoding::Ascii).expect("ply");
    out.push(("teapot_ascii.ply".into(), std::fs::read(&ply_ascii).expect("read")));
    for ext in ["off", "glb"] {
        let p = dir.join(format!("seed.{ext}"));
        save_mesh(&teapot, &p).expect("save");
        out.push((format!("teapot.{ext}"), std::fs::read(&p).expect("read")));
    }
    out
}

#[test]
fn mutated_mesh_files_give_errors_naming_the_file_and_never_panic() {
    let dir = tempfile::tempdir().expect("tempdir");
    let seeds = seeds(dir.path());
    let mut rng = SeededRng::new(2026);
    let cases_per_format = 500;
    let (mut loaded, mut failed) = (0, 0);
    for (name, bytes) in &seeds {
        for case in 0..cases_per_format {
            let mutated = mutate(bytes, &mut rng);
            let path = dir.path().join(format!("case{case}_{name}"));
            std::fs::write(&path, &mutated).expect("write");
            let result = std::panic::catch_unwind(|| {
                load_mesh(&path, &LoadOptions { weld: case % 2 == 0, weld_tolerance: 0.0 })
            });
            match result {
                Err(_) => panic!("{name} case {case}: the loader panicked (input kept at {})", path.display()),
                Ok(Ok(m)) => {
                    // Whatever loads is usable: finite coordinates, faces inside the vertex list.
                    let n = m.mesh.positions.len() as u32;
                    assert!(
                        m.mesh.positions.iter().all(|p| p.is_finite()),
                        "{name} case {case}: non-finite coordinates loaded"
                    );
                    assert!(
                        m.mesh.faces.iter().flatten().all(|&i| i < n),
                        "{name} case {case}: a face index out of range loaded"
                    );
                    loaded += 1;
                }
                Ok(Err(e)) => {
                    let msg = e.to_string();
                    assert!(
                        msg.contains(&format!("case{case}_{name}")),
                        "{name} case {case}: the error does not name the file: {msg}"
                    );
                    failed += 1;
                }
            }
            let _ = std::fs::remove_file(&path);
        }
    }
    println!("{loaded} mutated files loaded, {failed} failed with an error");
    assert!(failed > seeds.len() * cases_per_format / 4, "most mutations should be caught ({failed})");
}

/// Peak resident memory of this process (Linux), in MB.
fn peak_rss_mb() -> Option<f64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    line.split_whitespace().nth(1)?.parse::<f64>().ok().map(|kb| kb / 1024.0)
}

#[test]
fn headers_claiming_billions_of_elements_do_not_allocate_them() {
    let dir = tempfile::tempdir().expect("tempdir");
    let cases: [(&str, &[u8]); 6] = [
        ("huge.ply", b"ply\nformat binary_little_endian 1.0\nelement vertex 2147483647\nproperty float x\nproperty float y\nproperty float z\nend_header\n\0\0\0\0"),
        ("huge_faces.ply", b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\nelement face 4294967295\nproperty list uchar int vertex_indices\nend_header\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n"),
        ("huge.off", b"OFF\n2147483647 2147483647 0\n0 0 0\n"),
        ("huge_index.off", b"OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2147483647\n"),
        ("huge_index.obj", b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 2147483647\n"),
        ("negative_index.obj", b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 -2147483648\n"),
    ];
    for (name, bytes) in cases {
        let path = dir.path().join(name);
        std::fs::write(&path, bytes).expect("write");
        let err = load_mesh(&path, &LoadOptions::default()).expect_err(name).to_string();
        assert!(err.contains(name), "{name}: {err}");
    }
    if let Some(mb) = peak_rss_mb() {
        // 2^31 vertices would be 24 GB of positions; the whole test process stays far below.
        assert!(mb < 1024.0, "peak memory {mb:.0} MB");
    }
}

#[test]
fn mutated_splat_files_and_morph_folders_fail_cleanly() {
    use srif_studio::pipeline::splats::io::{GaussianCloud, read_gaussian_ply, write_gaussian_ply};
    let dir = tempfile::tempdir().expect("tempdir");
    let cloud = GaussianCloud {
        means: (0..50).map(|i| glam::Vec3::splat(i as f32 * 0.01)).collect(),
        f_dc: vec![glam::Vec3::ZERO; 50],
        opacity_logits: vec![0.0; 50],
        log_scales: vec![glam::Vec3::splat(-3.0); 50],
        rotations: vec![[1.0, 0.0, 0.0, 0.0]; 50],
    };
    let seed = dir.path().join("seed.ply");
    write_gaussian_ply(&cloud, &seed).expect("write");
    let bytes = std::fs::read(&seed).expect("read");
    let mut rng = SeededRng::new(7);
    for case in 0..400 {
        let path = dir.path().join(format!("splat{case}.ply"));
        std::fs::write(&path, mutate(&bytes, &mut rng)).expect("write");
        match std::panic::catch_unwind(|| read_gaussian_ply(&path)) {
            Err(_) => panic!("case {case}: the splat reader panicked"),
            Ok(Ok(c)) => assert!(c.means.iter().all(|p| p.is_finite())),
            Ok(Err(e)) => assert!(e.to_string().contains(&format!("splat{case}.ply")), "{e}"),
        }
    }
    // A morph folder with a mutated morph.json: an error naming it, never a panic.
    let morph = dir.path().join("morph");
    std::fs::create_dir_all(morph.join("view00")).expect("mkdir");
    let img = image::RgbaImage::from_pixel(8, 8, image::Rgba([200, 200, 200, 255]));
    for j in 0..2 {
        img.save(morph.join(format!("view00/frame{j:02}.png"))).expect("png");
    }
    let good = br#"{"format": "srif-morph/1", "frames": 2, "views": [0], "size": [8, 8], "morpher": "test", "settings": {}, "alphas": [0.0, 1.0]}"#;
    std::fs::write(morph.join("morph.json"), good).expect("json");
    assert!(srif_studio::pipeline::morph::read_morph(&morph).is_ok());
    for case in 0..300 {
        std::fs::write(morph.join("morph.json"), mutate(good, &mut rng)).expect("json");
        match std::panic::catch_unwind(|| srif_studio::pipeline::morph::read_morph(&morph)) {
            Err(_) => panic!("case {case}: read_morph panicked"),
            Ok(Ok(_)) => {}
            Ok(Err(e)) => assert!(e.to_string().contains("morph"), "{e}"),
        }
    }
}

#[test]
fn mutated_sessions_open_with_errors_or_warnings_and_never_panic() {
    let fixture = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/session-v1");
    let dir = tempfile::tempdir().expect("tempdir");
    let session = dir.path().join("session");
    std::fs::create_dir_all(session.join("views")).expect("mkdir");
    let copy_all = || {
        for entry in std::fs::read_dir(&fixture).expect("fixture") {
            let p = entry.expect("entry").path();
            if p.is_file() {
                std::fs::copy(&p, session.join(p.file_name().expect("name"))).expect("copy");
            }
        }
        for entry in std::fs::read_dir(fixture.join("views")).expect("views") {
            let p = entry.expect("entry").path();
            std::fs::copy(&p, session.join("views").join(p.file_name().expect("name"))).expect("copy");
        }
    };
    let json = std::fs::read(fixture.join("session.json")).expect("session.json");
    let mut rng = SeededRng::new(5);
    let files = ["flow.safetensors", "flow.json", "report.json", "registered.ply", "flow_result.ply"];
    for case in 0..300 {
        copy_all();
        match case % 3 {
            0 => std::fs::write(session.join("session.json"), mutate(&json, &mut rng)).expect("write"),
            1 => {
                let f = session.join(files[pick(&mut rng, files.len())]);
                let bytes = std::fs::read(&f).expect("read");
                std::fs::write(&f, mutate(&bytes, &mut rng)).expect("write");
            }
            _ => {
                let _ = std::fs::remove_file(session.join(files[pick(&mut rng, files.len())]));
            }
        }
        match std::panic::catch_unwind(|| srif_studio::app::session::read_session(&session)) {
            Err(_) => panic!("case {case}: reading the session panicked"),
            Ok(Err(e)) => assert!(!e.is_empty()),
            Ok(Ok(_)) => {}
        }
    }
}

#[test]
fn the_app_opens_damaged_sessions_with_messages() {
    if !common::have_gpu() {
        return;
    }
    use srif_studio::app::AppOptions;
    use srif_studio::app::screenshot::{app_harness, settle};
    let fixture = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/session-v1");
    let mut rng = SeededRng::new(17);
    let files = ["flow.safetensors", "flow.json", "report.json", "registered.ply", "session.json"];
    for case in 0..10 {
        let dir = tempfile::tempdir().expect("tempdir");
        let session = dir.path().join("s");
        std::fs::create_dir_all(session.join("views")).expect("mkdir");
        for entry in std::fs::read_dir(&fixture)
            .expect("fixture")
            .chain(std::fs::read_dir(fixture.join("views")).expect("views"))
        {
            let p = entry.expect("entry").path();
            if p.is_file() {
                let rel = p.strip_prefix(&fixture).expect("inside");
                std::fs::copy(&p, session.join(rel)).expect("copy");
            }
        }
        let f = session.join(files[case % files.len()]);
        let bytes = std::fs::read(&f).expect("read");
        std::fs::write(&f, mutate(&bytes, &mut rng)).expect("write");
        let options =
            AppOptions { session: Some(session), views_auto: Some(false), blocking_load: true, ..Default::default() };
        let mut harness = app_harness(options, 1000.0, 700.0);
        settle(&mut harness, std::time::Duration::from_secs(60));
        harness.run_steps(2);
        // Either it restored something or it said why; the app is still there either way.
        assert!(!harness.state().messages.is_empty(), "case {case}: no message at all");
    }
}

#[test]
fn mutated_npy_morphs_and_guidance_clouds_fail_cleanly() {
    use srif_studio::pipeline::morph::import::{read_npy, write_npy};
    use srif_studio::pipeline::morph::{MorphFrames, MorphResult};
    use srif_studio::pipeline::views::ViewCamera;
    let dir = tempfile::tempdir().expect("tempdir");
    // A real .npy as the reference packs it: [frames, views, H, W, 3].
    let views: Vec<MorphFrames> = [0usize, 5]
        .iter()
        .map(|&i| {
            let frames: Vec<image::RgbaImage> = (0..3)
                .map(|j| {
                    image::RgbaImage::from_fn(8, 8, |x, y| {
                        image::Rgba([(x * 30) as u8, (y * 30) as u8, (j * 80) as u8, 255])
                    })
                })
                .collect();
            let masks = frames.iter().map(srif_studio::pipeline::morph::mask_of).collect();
            MorphFrames { camera: ViewCamera::fibonacci(i, 8, 8), frames, masks }
        })
        .collect();
    let morph = MorphResult {
        views,
        alphas: vec![0.0, 0.5, 1.0],
        morpher: "test".into(),
        settings: serde_json::json!({}),
        size: [8, 8],
    };
    let seed = dir.path().join("seed.npy");
    write_npy(&morph, &seed).expect("npy");
    let bytes = std::fs::read(&seed).expect("read");
    assert!(read_npy(&seed, Some(&[0, 5])).is_ok());
    let mut rng = SeededRng::new(8);
    for case in 0..400 {
        let path = dir.path().join(format!("m{case}.npy"));
        std::fs::write(&path, mutate(&bytes, &mut rng)).expect("write");
        match std::panic::catch_unwind(|| read_npy(&path, Some(&[0, 5]))) {
            Err(_) => panic!("case {case}: the .npy reader panicked"),
            Ok(Ok(_)) => {}
            Ok(Err(e)) => assert!(e.to_string().contains(&format!("m{case}.npy")), "{e}"),
        }
    }
    // Guidance folders with one mutated cloud: an error naming it, or clouds that are usable.
    let gdir = dir.path().join("guidance");
    std::fs::create_dir_all(&gdir).expect("mkdir");
    let cloud = srif_studio::geometry::Mesh {
        positions: (0..200)
            .map(|i| glam::Vec3::new((i as f32 * 0.37).sin(), (i as f32 * 0.11).cos(), i as f32 * 0.005))
            .collect(),
        ..Default::default()
    };
    for f in 1..3 {
        save_ply(&cloud, &gdir.join(format!("frame{f:02}.ply")), PlyEncoding::BinaryLittleEndian).expect("ply");
    }
    let good = std::fs::read(gdir.join("frame01.ply")).expect("read");
    for case in 0..200 {
        std::fs::write(gdir.join("frame01.ply"), mutate(&good, &mut rng)).expect("write");
        match std::panic::catch_unwind(|| srif_studio::pipeline::register::load_guidance(&gdir, 100)) {
            Err(_) => panic!("case {case}: loading guidance panicked"),
            Ok(Ok(clouds)) => assert!(clouds.iter().all(|c| c.points.iter().all(|p| p.is_finite()))),
            Ok(Err(e)) => assert!(e.to_string().contains("frame01.ply"), "{e}"),
        }
    }
}

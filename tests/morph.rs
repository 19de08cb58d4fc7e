//! Stage 2: the classical morpher against known answers, the morph folder, imports (and every
//! malformed case), the SC-GS export.

use srif_studio::pipeline::morph::classical::ClassicalMorpher;
use srif_studio::pipeline::morph::import::{ImportSource, import, read_folders, read_npy, write_npy};
use srif_studio::pipeline::morph::{
    MorphFrames, MorphResult, Morpher, ViewPair, default_alphas, read_morph, scgs::write_scgs, write_morph,
};
use srif_studio::pipeline::views::ViewCamera;
use std::sync::atomic::AtomicBool;

const SIZE: u32 = 160;

/// A shape's image: `inside(x, y)` pixels coloured by height (as the renders are), black elsewhere.
fn shape_image(inside: impl Fn(f32, f32) -> bool) -> image::RgbaImage {
    image::RgbaImage::from_fn(SIZE, SIZE, |x, y| {
        let (fx, fy) = (x as f32 + 0.5, y as f32 + 0.5);
        if inside(fx, fy) {
            let g = (60.0 + fy * 1.1) as u8;
            image::Rgba([g, g, (fx * 1.3) as u8, 255])
        } else {
            image::Rgba([0, 0, 0, 255])
        }
    })
}

fn disc(cx: f32, cy: f32, r: f32) -> image::RgbaImage {
    shape_image(|x, y| (x - cx).powi(2) + (y - cy).powi(2) <= r * r)
}

fn square(cx: f32, cy: f32, half: f32, angle_deg: f32) -> image::RgbaImage {
    let (s, c) = angle_deg.to_radians().sin_cos();
    shape_image(|x, y| {
        let (dx, dy) = (x - cx, y - cy);
        let (u, v) = (c * dx + s * dy, -s * dx + c * dy);
        u.abs() <= half && v.abs() <= half
    })
}

/// Area (pixels) and centroid of a mask.
fn silhouette(mask: &image::GrayImage) -> (f32, glam::Vec2) {
    let mut n = 0.0;
    let mut sum = glam::Vec2::ZERO;
    for (x, y, p) in mask.enumerate_pixels() {
        if p.0[0] > 127 {
            n += 1.0;
            sum += glam::Vec2::new(x as f32 + 0.5, y as f32 + 0.5);
        }
    }
    (n, sum / n.max(1.0))
}

fn non_black(img: &image::RgbaImage) -> image::GrayImage {
    srif_studio::pipeline::morph::mask_of(img)
}

fn morph_pair(a: &image::RgbaImage, b: &image::RgbaImage, frames: usize) -> MorphFrames {
    let pair = ViewPair { camera: ViewCamera::fibonacci(0, SIZE, SIZE), source: a.clone(), target: b.clone() };
    let alphas = default_alphas(frames).unwrap();
    ClassicalMorpher::default().morph(&[pair], &alphas, &|_, _| {}, &AtomicBool::new(false)).unwrap().remove(0)
}

/// The halfway image of a cross-dissolve, for comparison: what a morph must not be.
fn cross_dissolve(a: &image::RgbaImage, b: &image::RgbaImage) -> image::RgbaImage {
    image::RgbaImage::from_fn(SIZE, SIZE, |x, y| {
        let (p, q) = (a.get_pixel(x, y).0, b.get_pixel(x, y).0);
        image::Rgba([0, 1, 2, 3].map(|k| ((p[k] as u16 + q[k] as u16) / 2) as u8))
    })
}

fn check_halfway(
    a: &image::RgbaImage,
    b: &image::RgbaImage,
    expected_area: f32,
    expected_centroid: glam::Vec2,
    what: &str,
) {
    let m = morph_pair(a, b, 3);
    assert_eq!(&m.frames[0], a, "{what}: frame 0 is the source image bit for bit");
    assert_eq!(&m.frames[2], b, "{what}: the last frame is the target image bit for bit");
    let (area, centroid) = silhouette(&m.masks[1]);
    assert!(centroid.distance(expected_centroid) < 2.0, "{what}: centroid {centroid} vs {expected_centroid}");
    assert!((area / expected_area - 1.0).abs() < 0.05, "{what}: area {area} vs {expected_area}");
    // The frame's own non-black pixels agree with its mask.
    let (frame_area, _) = silhouette(&non_black(&m.frames[1]));
    assert!((frame_area / area - 1.0).abs() < 0.02, "{what}: frame {frame_area} vs mask {area}");
    // A cross-dissolve fails the same test: both shapes show, half bright.
    let (cd_area, cd_centroid) = silhouette(&non_black(&cross_dissolve(a, b)));
    assert!(
        (cd_area / expected_area - 1.0).abs() > 0.05 || cd_centroid.distance(expected_centroid) > 2.0,
        "{what}: a cross-dissolve would pass ({cd_area})"
    );
}

#[test]
fn a_disc_moved_and_scaled_morphs_through_the_in_between_disc() {
    let (a, b) = (disc(50.0, 60.0, 18.0), disc(104.0, 74.0, 28.0));
    let r = 23.0f32;
    check_halfway(&a, &b, std::f32::consts::PI * r * r, glam::Vec2::new(77.0, 67.0), "disc");
}

#[test]
fn a_square_morphs_into_its_rotated_copy_keeping_its_area() {
    let (a, b) = (square(80.0, 80.0, 32.0, 0.0), square(80.0, 80.0, 32.0, 30.0));
    check_halfway(&a, &b, 64.0 * 64.0, glam::Vec2::new(80.0, 80.0), "square");
}

fn small_result(frames: usize, views: &[usize]) -> MorphResult {
    let views = views
        .iter()
        .enumerate()
        .map(|(k, &cam)| {
            let fr: Vec<image::RgbaImage> =
                (0..frames).map(|j| disc(40.0 + 10.0 * j as f32, 50.0 + k as f32, 15.0)).collect();
            let ms = fr.iter().map(non_black).collect();
            MorphFrames { camera: ViewCamera::fibonacci(cam, SIZE, SIZE), frames: fr, masks: ms }
        })
        .collect();
    MorphResult {
        views,
        alphas: default_alphas(frames).unwrap(),
        morpher: "test".into(),
        settings: serde_json::json!({}),
        size: [SIZE, SIZE],
    }
}

#[test]
fn morph_folders_and_npy_files_round_trip() {
    let dir = tempfile::tempdir().unwrap();
    let r = small_result(4, &[0, 5, 6]);
    write_morph(&r, &dir.path().join("m"), None).unwrap();
    let back = read_morph(&dir.path().join("m")).unwrap();
    assert_eq!(back.alphas, r.alphas);
    assert_eq!(back.views.iter().map(|v| v.camera.index).collect::<Vec<_>>(), [0, 5, 6]);
    for (a, b) in back.views.iter().zip(&r.views) {
        assert_eq!(a.frames, b.frames);
        assert_eq!(a.masks, b.masks);
    }
    assert!(dir.path().join("m/view05/frame03.png").is_file() && dir.path().join("m/view05/mask03.png").is_file());
    let npy = dir.path().join("m.npy");
    write_npy(&r, &npy).unwrap();
    let from_npy = read_npy(&npy, Some(&[0, 5, 6])).unwrap();
    for (a, b) in from_npy.views.iter().zip(&r.views) {
        assert_eq!(a.frames, b.frames, "the npy holds the frames in [frames, views, H, W, 3] order");
    }
    // Without a views list, 16 views mean the reference's subset, in its order.
    let sixteen = small_result(2, &[0, 5, 6, 7, 8, 9, 12, 15, 16, 18, 19, 21, 22, 28, 29, 30]);
    write_npy(&sixteen, &npy).unwrap();
    let back = read_npy(&npy, None).unwrap();
    assert_eq!(back.views[6].camera.index, 12);
    assert_eq!(back.views[6].frames, sixteen.views[6].frames);
}

#[test]
fn frame_folders_import_in_frame_number_order() {
    let dir = tempfile::tempdir().unwrap();
    let frames = [0usize, 1, 2, 10, 11];
    let mut folders = Vec::new();
    for v in 0..2 {
        let f = dir.path().join(format!("v{v}"));
        std::fs::create_dir_all(&f).unwrap();
        // Written out of order, with names whose text order is not their number order.
        for &j in frames.iter().rev() {
            disc(30.0 + j as f32 * 5.0, 60.0, 12.0).save(f.join(format!("{j}.png"))).unwrap();
        }
        std::fs::write(f.join("notes.txt"), "not a frame").unwrap();
        folders.push(f);
    }
    let r = read_folders(&folders, &[3, 7]).unwrap();
    assert_eq!(r.frame_count(), 5);
    for (k, &j) in frames.iter().enumerate() {
        assert_eq!(r.views[1].frames[k], disc(30.0 + j as f32 * 5.0, 60.0, 12.0), "frame {k} is file {j}.png");
    }
    assert_eq!(r.views[1].camera.index, 7);
}

fn err(r: Result<MorphResult, srif_studio::pipeline::morph::MorphError>) -> String {
    match r {
        Ok(_) => panic!("expected an error"),
        Err(e) => e.to_string(),
    }
}

#[test]
fn malformed_imports_give_errors_naming_the_file() {
    use npyz::WriterBuilder;
    let dir = tempfile::tempdir().unwrap();
    let write = |name: &str, shape: &[u64], f32s: bool| {
        let p = dir.path().join(name);
        let mut file = std::fs::File::create(&p).unwrap();
        let n: u64 = shape.iter().product();
        if f32s {
            let mut w =
                npyz::WriteOptions::<f32>::new().default_dtype().shape(shape).writer(&mut file).begin_nd().unwrap();
            w.extend((0..n).map(|_| 0.5f32)).unwrap();
            w.finish().unwrap();
        } else {
            let mut w =
                npyz::WriteOptions::<u8>::new().default_dtype().shape(shape).writer(&mut file).begin_nd().unwrap();
            w.extend((0..n).map(|_| 7u8)).unwrap();
            w.finish().unwrap();
        }
        p
    };
    let e = err(read_npy(&write("f.npy", &[2, 1, 4, 4, 3], true), Some(&[0])));
    assert!(e.contains("f.npy") && e.contains("uint8"), "{e}");
    let e = err(read_npy(&write("rank.npy", &[2, 4, 4, 3], false), Some(&[0])));
    assert!(e.contains("rank.npy") && e.contains("5 axes"), "{e}");
    let e = err(read_npy(&write("rgba.npy", &[2, 1, 4, 4, 4], false), Some(&[0])));
    assert!(e.contains("expected 3"), "{e}");
    let e = err(read_npy(&write("views.npy", &[2, 3, 4, 4, 3], false), Some(&[0, 5])));
    assert!(e.contains("views.npy") && e.contains("3 views"), "{e}");
    let e = err(read_npy(&write("one.npy", &[1, 1, 4, 4, 3], false), Some(&[0])));
    assert!(e.contains("at least 2"), "{e}");
    // A header that claims far more than the file holds is refused before allocating.
    let p = write("huge.npy", &[2, 1, 4, 4, 3], false);
    let bytes = std::fs::read(&p).unwrap();
    // Whatever spacing the writer uses, swap the shape tuple for a far larger one.
    let key = b"'shape': (".as_slice();
    let at = bytes.windows(key.len()).position(|w| w == key).unwrap() + key.len() - 1;
    let close = at + bytes[at..].iter().position(|&c| c == b')').unwrap() + 1;
    let (old, new) = (&bytes[at..close], b"(9, 9, 4096, 4096, 3)".as_slice());
    let newline = bytes.iter().position(|&c| c == b'\n').unwrap();
    let mut header = bytes[..at].to_vec();
    header.extend_from_slice(new);
    header.extend_from_slice(&bytes[at + old.len()..newline - (new.len() - old.len())]);
    assert!(
        bytes[newline - (new.len() - old.len())..newline].iter().all(|&c| c == b' '),
        "the padding absorbs the longer shape"
    );
    header.extend_from_slice(&bytes[newline..]);
    std::fs::write(&p, &header).unwrap();
    let e = err(read_npy(&p, Some(&(0..9).collect::<Vec<_>>())));
    assert!(e.contains("huge.npy") && e.contains("claims"), "{e}");
    let e = err(read_npy(&dir.path().join("missing.npy"), None));
    assert!(e.contains("missing.npy"), "{e}");

    // Folders: a size mismatch, a missing frame, a file that is not an image, a wrong list.
    let mk = |name: &str, frames: usize, size: u32| {
        let f = dir.path().join(name);
        std::fs::create_dir_all(&f).unwrap();
        for j in 0..frames {
            image::RgbaImage::new(size, size).save(f.join(format!("frame_{j}.png"))).unwrap();
        }
        f
    };
    let (a, b) = (mk("a", 3, 8), mk("b", 3, 9));
    let e = err(read_folders(&[a.clone(), b.clone()], &[0, 1]));
    assert!(e.contains("frame_0.png") && e.contains("9x9"), "{e}");
    let c = mk("c", 2, 8);
    let e = err(read_folders(&[a.clone(), c.clone()], &[0, 1]));
    assert!(e.contains(&c.display().to_string()) && e.contains("2 frames"), "{e}");
    let d = mk("d", 3, 8);
    std::fs::write(d.join("frame_1.png"), "not a png").unwrap();
    let e = err(read_folders(&[a.clone(), d.clone()], &[0, 1]));
    assert!(e.contains("frame_1.png") && e.contains("not a readable image"), "{e}");
    let e = err(read_folders(&[a.clone(), mk("e", 3, 8)], &[0]));
    assert!(e.contains("--views"), "{e}");
    let e = err(read_folders(&[a.clone(), mk("f", 3, 8)], &[4, 4]));
    assert!(e.contains("twice"), "{e}");
    let e = err(import(&ImportSource::MorphFolder(dir.path().join("nothing"))));
    assert!(e.contains("morph.json"), "{e}");
}

#[test]
fn the_scgs_export_has_the_reference_layout_and_cameras() {
    let dir = tempfile::tempdir().unwrap();
    let r = small_result(3, &[0, 5]);
    let points = vec![glam::Vec3::new(0.1, 0.2, 0.3); 7];
    write_scgs(&r, dir.path(), &points).unwrap();
    let json = |p: &str| -> serde_json::Value {
        serde_json::from_str(&std::fs::read_to_string(dir.path().join(p)).unwrap()).unwrap()
    };
    let ds = json("dataset.json");
    assert_eq!(ds["count"], 6);
    assert_eq!(ds["train_ids"].as_array().unwrap().len(), 6);
    assert_eq!(json("metadata.json")["inter2_view1"]["time_id"], 2);
    assert_eq!(json("scene.json")["near"], 0.00837);
    let cam = json("camera/inter1_view1.json");
    let focal = cam["focal_length"].as_f64().unwrap();
    assert!((focal - 80.0 / 15f64.to_radians().tan()).abs() < 1e-6, "focal = W/2 / tan 15°: {focal}");
    assert_eq!(cam["principal_point"], serde_json::json!([80.0, 80.0]));
    // The orientation's third row is the viewing direction: from the eye to the origin.
    let eye = glam::Vec3::from_slice(
        &cam["position"].as_array().unwrap().iter().map(|v| v.as_f64().unwrap() as f32).collect::<Vec<_>>(),
    );
    let fwd: Vec<f32> = cam["orientation"][2].as_array().unwrap().iter().map(|v| v.as_f64().unwrap() as f32).collect();
    assert!(glam::Vec3::from_slice(&fwd).distance(-eye.normalize()) < 1e-5);
    assert_eq!(eye, ViewCamera::fibonacci(5, SIZE, SIZE).eye);
    for (s, side) in [(1, 160), (2, 80), (4, 40), (8, 20), (16, 10)] {
        let img = image::open(dir.path().join(format!("rgb/{s}x/inter0_view0.png"))).unwrap();
        assert_eq!((img.width(), img.height()), (side, side));
    }
    let npy = npyz::NpyFile::new(std::fs::File::open(dir.path().join("points.npy")).unwrap()).unwrap();
    assert_eq!(npy.shape(), &[7, 3]);
    let v: Vec<f32> = npy.into_vec().unwrap();
    assert_eq!(&v[..3], &[0.1, 0.2, 0.3]);
}

/// A disc cut by the frame's edge slides into the frame: with the small-piece clean-up off, the
/// coherent blend's in-betweens are one piece each, growing from the cut disc's area to the whole
/// disc's and moving steadily; the old splat blend brings the cut part back as fragments.
#[test]
fn a_shape_cut_by_the_frame_edge_morphs_without_fragments() {
    use srif_studio::pipeline::morph::classical::{Blend, mask_components};
    let (a, b) = (disc(150.0, 80.0, 30.0), disc(60.0, 80.0, 30.0));
    let pair = ViewPair { camera: ViewCamera::fibonacci(0, SIZE, SIZE), source: a.clone(), target: b.clone() };
    let alphas = default_alphas(5).unwrap();
    let pieces = |mask: &image::GrayImage| {
        let on: Vec<bool> = mask.pixels().map(|p| p.0[0] > 127).collect();
        mask_components(&on, SIZE as usize, SIZE as usize).1.len()
    };
    let raw = ClassicalMorpher { min_component: 0.0, ..Default::default() };
    assert_eq!(raw.blend, Blend::Coherent);
    let m = raw.morph(std::slice::from_ref(&pair), &alphas, &|_, _| {}, &AtomicBool::new(false)).unwrap().remove(0);
    let (area_a, _) = silhouette(&non_black(&a));
    let (area_b, _) = silhouette(&non_black(&b));
    let mut last_x = f32::INFINITY;
    for j in 1..4 {
        assert_eq!(pieces(&m.masks[j]), 1, "frame {j}");
        let (area, centroid) = silhouette(&m.masks[j]);
        assert!(area > 0.95 * area_a && area < 1.05 * area_b, "frame {j}: area {area}, the ends {area_a} and {area_b}");
        // Steadily: each frame's centre a fair part of the way on from the last.
        assert!(centroid.x < last_x - 10.0 && (centroid.y - 80.0).abs() < 2.0, "frame {j}: centroid {centroid}");
        last_x = centroid.x;
    }
    let old = ClassicalMorpher::first_morpher();
    let m = old.morph(&[pair], &alphas, &|_, _| {}, &AtomicBool::new(false)).unwrap().remove(0);
    let old_pieces: Vec<usize> = (1..4).map(|j| pieces(&m.masks[j])).collect();
    assert!(
        old_pieces.iter().any(|&p| p > 1),
        "the first morpher's in-betweens were one piece each here too: {old_pieces:?}"
    );
}

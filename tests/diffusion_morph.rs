//! The diffusion morpher end to end on the tiny random model (issue #13): LoRA training lowers
//! its loss, inversion followed by sampling comes back near the start latent, a whole morph of
//! one view pair is deterministic for a seed with the renders as its end frames, cancel stops
//! it, and a folder that is not a model is refused by name.

mod common;

use burn::prelude::*;
use srif_studio::pipeline::morph::diffusion::morpher::{DiffusionMorpher, DiffusionSettings, calls_per_pair};
use srif_studio::pipeline::morph::diffusion::scheduler::Sampler;
use srif_studio::pipeline::morph::diffusion::sd::tiny::{TINY_SEED, write_tiny_model};
use srif_studio::pipeline::morph::{MorphError, Morpher, ViewPair};
use srif_studio::pipeline::views::ViewCamera;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};

fn tiny_morpher(dir: &std::path::Path, settings: DiffusionSettings) -> DiffusionMorpher {
    write_tiny_model(dir, TINY_SEED).unwrap();
    DiffusionMorpher::load(DiffusionSettings { model: dir.to_path_buf(), ..settings }).unwrap()
}

/// A grey-ramp disc (source) or square (target) on black, like the height-coded renders.
fn render(square: bool, side: u32) -> image::RgbaImage {
    image::RgbaImage::from_fn(side, side, |x, y| {
        let (u, v) = (x as f32 / side as f32 - 0.5, y as f32 / side as f32 - 0.5);
        let inside = if square { u.abs() < 0.3 && v.abs() < 0.3 } else { u * u + v * v < 0.12 };
        let level = (255.0 * (0.3 + y as f32 / side as f32 * 0.7)) as u8;
        if inside { image::Rgba([level, level, 255 - level, 255]) } else { image::Rgba([0, 0, 0, 255]) }
    })
}

fn pair() -> ViewPair {
    let camera = ViewCamera::fibonacci(0, 24, 24);
    ViewPair { camera, source: render(false, 24), target: render(true, 24) }
}

fn values<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data().try_to_vec::<f32>().unwrap()
}

#[test]
fn lora_training_lowers_the_loss() {
    let dir = tempfile::tempdir().unwrap();
    let m = tiny_morpher(
        dir.path(),
        DiffusionSettings { lora_steps: 60, lora_rank: 4, lora_lr: 3e-3, ..Default::default() },
    );
    let image = m.image_tensor(&pair().source);
    let latent = m.latent_of(&image);
    let embedding = m.text_embedding("a photo of a cow").unwrap();
    let (lora, losses) = m.train_lora(&image, &embedding, 3, &mut || Ok(())).unwrap();
    assert_eq!(losses.len(), 60);
    assert!(losses.iter().all(|l| l.is_finite()));
    let fresh = m.fresh_lora(4);
    // The same fixed draws before and after: the fit must have improved.
    let (before, after) =
        (m.lora_loss(&latent, &embedding, &fresh, 99, 24), m.lora_loss(&latent, &embedding, &lora, 99, 24));
    println!("LoRA loss on fixed draws: {before:.4} -> {after:.4}");
    assert!(after < 0.97 * before, "{before} -> {after}");
}

/// The tiny model with its noise prediction made to depend weakly on the latent (conv_out
/// scaled down), as a trained model's does between neighbouring timesteps: with the random
/// weights as they are, eps changes so much from one step to the next that no inversion can
/// be undone (DDIM inversion assumes eps(x_t) ~ eps(x_t-1)).
fn smooth_tiny_morpher(dir: &std::path::Path, settings: DiffusionSettings) -> DiffusionMorpher {
    write_tiny_model(dir, TINY_SEED).unwrap();
    let path = dir.join("unet/diffusion_pytorch_model.safetensors");
    let bytes = std::fs::read(&path).unwrap();
    let file = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let tensors: Vec<(String, Vec<usize>, Vec<f32>)> = file
        .tensors()
        .into_iter()
        .map(|(k, v)| {
            let scale = if k == "conv_out.weight" { 0.02 } else { 1.0 };
            let values =
                v.data().chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]) * scale).collect();
            (k, v.shape().to_vec(), values)
        })
        .collect();
    srif_studio::pipeline::morph::diffusion::sd::weights::write_safetensors(&path, &tensors).unwrap();
    DiffusionMorpher::load(DiffusionSettings { model: dir.to_path_buf(), ..settings }).unwrap()
}

#[test]
fn inversion_then_sampling_returns_near_the_start() {
    let dir = tempfile::tempdir().unwrap();
    // Measured: DDIM 0.018; PNDM 0.22, because DiffMorpher's inversion steps to the repeated
    // timestep twice while PLMS sampling steps from it once.
    for (sampler, bound) in [(Sampler::Ddim, 0.03), (Sampler::Pndm, 0.3)] {
        let m =
            smooth_tiny_morpher(dir.path(), DiffusionSettings { sampler, inference_steps: 50, ..Default::default() });
        let latent = m.latent_of(&m.image_tensor(&pair().target));
        let embedding = m.text_embedding("shape").unwrap();
        let lora = m.fresh_lora(4);
        let noise = m.invert(latent.clone(), &embedding, &lora, &mut || Ok(())).unwrap();
        let back = m
            .sample(
                noise.clone(),
                &embedding,
                &lora,
                &mut srif_studio::pipeline::morph::diffusion::sd::unet::AttnControl::Plain,
                usize::MAX,
                &mut || Ok(()),
            )
            .unwrap();
        let (z, n, b) = (values(latent), values(noise), values(back));
        let norm = |v: &[f32]| v.iter().map(|x| (*x as f64).powi(2)).sum::<f64>().sqrt();
        let moved = norm(&z.iter().zip(&n).map(|(a, b)| a - b).collect::<Vec<_>>()) / norm(&z);
        let error = norm(&z.iter().zip(&b).map(|(a, b)| a - b).collect::<Vec<_>>()) / norm(&z);
        println!("{sampler:?}: the noise is {moved:.2} away (relative), the round trip {error:.4}");
        assert!(moved > 0.5, "inversion adds noise");
        assert!(error < bound, "{sampler:?}: round trip error {error}");
    }
}

#[test]
fn a_morph_is_deterministic_with_the_renders_at_its_ends() {
    let dir = tempfile::tempdir().unwrap();
    let settings = DiffusionSettings {
        lora_steps: 4,
        lora_rank: 4,
        inference_steps: 8,
        prompt_source: "a cow".into(),
        prompt_target: "a shape".into(),
        ..Default::default()
    };
    let m = tiny_morpher(dir.path(), settings.clone());
    let alphas = [0.0, 0.4, 0.7, 1.0];
    let calls = AtomicUsize::new(0);
    let total = AtomicUsize::new(0);
    let progress = |done: usize, all: usize| {
        calls.store(done, Ordering::Relaxed);
        total.store(all, Ordering::Relaxed);
    };
    let cancel = AtomicBool::new(false);
    let p = pair();
    let first = m.morph(std::slice::from_ref(&p), &alphas, &progress, &cancel).unwrap();
    assert_eq!(m.progress_unit(), "UNet calls");
    let expected = calls_per_pair(&settings, 2);
    assert_eq!((calls.load(Ordering::Relaxed), total.load(Ordering::Relaxed)), (expected, expected));
    let frames = &first[0].frames;
    assert_eq!(frames.len(), 4);
    assert_eq!(frames[0], p.source);
    assert_eq!(frames[3], p.target);
    assert!(frames[1..3].iter().all(|f| f.dimensions() == (24, 24)));
    assert_ne!(frames[1], frames[2], "different alphas give different frames");
    assert_eq!(first[0].masks.len(), 4);
    let second = m.morph(std::slice::from_ref(&p), &alphas, &|_, _| {}, &cancel).unwrap();
    assert_eq!(second[0].frames, first[0].frames, "same seed, same frames");

    let other = tiny_morpher(dir.path(), DiffusionSettings { seed: 5, ..settings });
    let third = other.morph(std::slice::from_ref(&p), &alphas, &|_, _| {}, &cancel).unwrap();
    assert_ne!(third[0].frames[1], first[0].frames[1], "another seed, another LoRA fit");
}

#[test]
fn cancel_stops_and_bad_folders_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let m = tiny_morpher(
        dir.path(),
        DiffusionSettings { lora_steps: 50, inference_steps: 8, lora_rank: 4, ..Default::default() },
    );
    let cancel = AtomicBool::new(false);
    let result = m.morph(
        &[pair()],
        &[0.0, 0.5, 1.0],
        &|done, _| {
            if done == 3 {
                cancel.store(true, Ordering::Relaxed);
            }
        },
        &cancel,
    );
    assert!(matches!(result, Err(MorphError::Cancelled)));

    let empty = tempfile::tempdir().unwrap();
    let err = DiffusionMorpher::load(DiffusionSettings { model: empty.path().to_path_buf(), ..Default::default() })
        .err()
        .unwrap();
    assert!(err.to_string().contains("no 'unet/' folder"), "{err}");
    let err = DiffusionMorpher::load(DiffusionSettings {
        model: dir.path().to_path_buf(),
        inference_steps: 0,
        ..Default::default()
    })
    .err()
    .unwrap();
    // Refused by the described range, which names the setting.
    assert!(err.to_string().contains("inference steps 0: choose 1"), "{err}");
}

#[test]
fn srif_morph_with_the_diffusion_morpher() {
    if !common::have_gpu() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let model = dir.path().join("sd");
    write_tiny_model(&model, TINY_SEED).unwrap();
    let assets = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("assets");
    let srif = |extra: &[&str]| {
        std::process::Command::new(env!("CARGO_BIN_EXE_srif"))
            .arg("morph")
            .arg(assets.join("teapot_a.obj"))
            .arg(assets.join("teapot_b.obj"))
            .arg("--out")
            .arg(dir.path().join("out"))
            .args(["--render-views", "4", "--size", "32", "--frames", "3", "--morpher", "diffusion"])
            .args(extra)
            .env("XDG_RUNTIME_DIR", std::env::var("XDG_RUNTIME_DIR").unwrap_or_else(|_| "/tmp".into()))
            .output()
            .unwrap()
    };
    let o = srif(&[]);
    assert!(!o.status.success());
    assert!(
        String::from_utf8_lossy(&o.stderr).contains("--morpher diffusion needs --model"),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    let model_arg = model.display().to_string();
    let o = srif(&[
        "--model",
        &model_arg,
        "--lora-steps",
        "2",
        "--inference-steps",
        "4",
        "--lora-rank",
        "4",
        "--sampler",
        "ddim",
        "--prompt-source",
        "a teapot",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let morph = srif_studio::pipeline::morph::read_morph(&dir.path().join("out")).unwrap();
    assert_eq!((morph.morpher.as_str(), morph.views.len(), morph.frame_count()), ("diffusion", 4, 3));
    assert_eq!(morph.settings["sampler"], "ddim");
    assert_eq!(morph.settings["prompt_source"], "a teapot");
    assert_eq!(morph.settings["lora_steps"], 2);
}

fn grey(level: u8) -> image::RgbaImage {
    image::RgbaImage::from_pixel(8, 8, image::Rgba([level, level, level, 255]))
}

#[test]
fn reschedule_spreads_the_change_evenly() {
    use srif_studio::pipeline::morph::diffusion::morpher::reschedule;
    let alphas = [0.0, 1.0 / 3.0, 2.0 / 3.0, 1.0];
    // Frames changing evenly keep their alphas.
    let even: Vec<_> = [0u8, 60, 120, 180].into_iter().map(grey).collect();
    for (a, b) in reschedule(&alphas, &even).iter().zip(&alphas) {
        assert!((a - b).abs() < 1e-6, "{a} vs {b}");
    }
    // All the change in the first third: the new alphas crowd into it. Squared differences
    // (0.8)^2 = 0.64, then 0.0004 and 0.0004: cumulative 0, 0.64, 0.6404, 0.6408 of 0.6408.
    let front: Vec<_> = [0u8, 204, 209, 214].into_iter().map(grey).collect();
    let moved = reschedule(&alphas, &front);
    let d = |a: f64, b: f64| ((a - b) / 255.0).powi(2);
    let c = [0.0, d(204.0, 0.0), d(204.0, 0.0) + d(209.0, 204.0), d(204.0, 0.0) + d(209.0, 204.0) + d(214.0, 209.0)];
    let expected_1 = (c[3] / 3.0) / c[1] / 3.0;
    let expected_2 = (2.0 * c[3] / 3.0) / c[1] / 3.0;
    assert_eq!(moved[0], 0.0);
    assert!((moved[3] - 1.0).abs() < 1e-6);
    assert!((moved[1] as f64 - expected_1).abs() < 1e-6, "{moved:?}");
    assert!((moved[2] as f64 - expected_2).abs() < 1e-6, "{moved:?}");
    // Identical frames: nothing to spread.
    assert_eq!(reschedule(&alphas, &[grey(9), grey(9), grey(9), grey(9)]), alphas.to_vec());
}

#[test]
fn a_rescheduled_morph_records_each_views_alphas() {
    let dir = tempfile::tempdir().unwrap();
    let settings =
        DiffusionSettings { lora_steps: 2, lora_rank: 4, inference_steps: 4, reschedule: true, ..Default::default() };
    let m = tiny_morpher(dir.path(), settings.clone());
    let alphas = [0.0, 0.25, 0.5, 0.75, 1.0];
    let last = AtomicUsize::new(0);
    let out =
        m.morph(&[pair()], &alphas, &|done, _| last.store(done, Ordering::Relaxed), &AtomicBool::new(false)).unwrap();
    assert_eq!(last.load(Ordering::Relaxed), calls_per_pair(&settings, 3), "two sampling passes counted");
    assert_eq!(out[0].frames.len(), 5);
    let recorded = m.settings()["view_alphas"][0]["alphas"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().unwrap())
        .collect::<Vec<_>>();
    assert_eq!(recorded.len(), 5);
    assert_eq!((recorded[0], recorded[4]), (0.0, 1.0));
    assert!(recorded.windows(2).all(|w| w[0] <= w[1]), "{recorded:?}");
}

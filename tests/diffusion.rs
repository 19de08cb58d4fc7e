//! The diffusion morpher's parts that need no network (issue #13). Schedules and samplers:
//! tables against values computed by hand (and with NumPy in float64), the PLMS multistep
//! coefficients read off one-hot noise predictions, round trips with an exact noise oracle.
//! Interpolation: slerp and AdaIN against closed forms and their endpoint behaviour.

use srif_studio::pipeline::morph::diffusion::interpolate::{channel_mean_std, lerp, slerp, slerp_adain};
use srif_studio::pipeline::morph::diffusion::scheduler::*;

fn sd() -> NoiseSchedule {
    NoiseSchedule::new(&ScheduleConfig::sd21_base()).unwrap()
}

/// A clean latent and the noise an oracle model always predicts.
fn oracle() -> (Vec<f32>, Vec<f32>) {
    ((0..16).map(|i| (i as f32 * 0.37).sin()).collect(), (0..16).map(|i| (i as f32 * 1.91).cos()).collect())
}

/// x_t = sqrt(a) x0 + sqrt(1 - a) n.
fn noisy(x0: &[f32], noise: &[f32], a: f64) -> Vec<f32> {
    scale_add(x0, a.sqrt(), noise, (1.0 - a).sqrt())
}

fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
    a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0, f32::max)
}

#[test]
fn scaled_linear_schedule_of_sd21_base() {
    let s = sd();
    assert_eq!(s.train_timesteps(), 1000);
    // beta_0 = 0.00085 exactly; beta_1 = (sqrt(0.00085) + (sqrt(0.012) - sqrt(0.00085)) / 999)^2
    // = 0.0292352^2 = 8.54699e-4, so alpha-bar_1 = 0.99915 * (1 - 8.54699e-4) = 0.9982960.
    assert!((s.alphas_cumprod[0] - 0.99915).abs() < 1e-12);
    assert!((s.alphas_cumprod[1] - 0.998_296_03).abs() < 1e-8);
    // Further along (NumPy, float64): t = 500, 961, 981, 999.
    for (t, want) in [(500, 0.276_332_68), (961, 0.007_281_727), (981, 0.005_775_500), (999, 0.004_660_099)] {
        assert!((s.alphas_cumprod[t] - want).abs() < 1e-8, "alpha-bar {t}: {}", s.alphas_cumprod[t]);
    }
    assert_eq!(s.final_alpha_cumprod, s.alphas_cumprod[0], "set_alpha_to_one is false");
    assert_eq!(s.alpha(-19), s.alphas_cumprod[0]);
    let linear = NoiseSchedule::new(&ScheduleConfig {
        beta_schedule: "linear".into(),
        set_alpha_to_one: true,
        ..ScheduleConfig::sd21_base()
    })
    .unwrap();
    assert!((linear.alphas_cumprod[1] - 0.99915 * (1.0 - (0.00085 + 0.01115 / 999.0))).abs() < 1e-12);
    assert_eq!(linear.final_alpha_cumprod, 1.0);
}

#[test]
fn timesteps_of_both_samplers() {
    let s = sd();
    let ddim = s.timesteps(Sampler::Ddim, 50);
    assert_eq!(ddim.len(), 50);
    assert_eq!((ddim[0], ddim[1], ddim[48], ddim[49]), (981, 961, 21, 1));
    assert!(ddim.windows(2).all(|w| w[0] - w[1] == 20));
    let pndm = s.timesteps(Sampler::Pndm, 50);
    assert_eq!(pndm.len(), 51, "PNDM with skip_prk_steps repeats one timestep");
    assert_eq!(&pndm[..5], &[981, 961, 961, 941, 921]);
    assert_eq!(pndm[50], 1);
    assert_eq!(s.timesteps(Sampler::Pndm, 10), vec![901, 801, 801, 701, 601, 501, 401, 301, 201, 101, 1]);
    assert_eq!(s.timesteps(Sampler::Ddim, 1), vec![1]);
}

/// Read PLMS's combination of noise predictions off a zero latent: with x = 0 a step returns
/// -c(t) * (combined eps), and with one-hot predictions the combination is the coefficients.
#[test]
fn plms_multistep_coefficients() {
    let s = sd();
    let steps = 50;
    let times = s.timesteps(Sampler::Pndm, steps);
    let onehot = |k: usize| -> Vec<f32> { (0..8).map(|i| if i == k { 1.0 } else { 0.0 }).collect() };
    let zero = vec![0.0f32; 8];
    let mut state = SamplerState::new(Sampler::Pndm, steps);
    let mut got: Vec<Vec<f64>> = Vec::new();
    let mut pairs: Vec<(i64, i64)> = Vec::new();
    for (k, &t) in times.iter().take(7).enumerate() {
        // The step's own (t, prev): the second call redoes the first step (981 -> 961).
        let (from, to) = if k == 1 { (t + 20, t) } else { (t, t - 20) };
        pairs.push((from, to));
        let out = state.step(&s, &onehot(k), t, &zero);
        let (a_t, a_p) = (s.alpha(from), s.alpha(to));
        let c = (a_p - a_t) / (a_t * (1.0 - a_p).sqrt() + (a_t * (1.0 - a_t) * a_p).sqrt());
        got.push(out.iter().map(|v| -(*v as f64) / c).collect());
    }
    assert_eq!(&pairs[..3], &[(981, 961), (981, 961), (961, 941)]);
    let want: [&[(usize, f64)]; 7] = [
        &[(0, 1.0)],
        &[(0, 0.5), (1, 0.5)],
        &[(2, 1.5), (0, -0.5)],
        &[(3, 23.0 / 12.0), (2, -16.0 / 12.0), (0, 5.0 / 12.0)],
        &[(4, 55.0 / 24.0), (3, -59.0 / 24.0), (2, 37.0 / 24.0), (0, -9.0 / 24.0)],
        &[(5, 55.0 / 24.0), (4, -59.0 / 24.0), (3, 37.0 / 24.0), (2, -9.0 / 24.0)],
        &[(6, 55.0 / 24.0), (5, -59.0 / 24.0), (4, 37.0 / 24.0), (3, -9.0 / 24.0)],
    ];
    for (k, (row, w)) in got.iter().zip(want).enumerate() {
        let mut expect = [0.0f64; 8];
        for &(i, v) in w {
            expect[i] = v;
        }
        for i in 0..8 {
            assert!((row[i] - expect[i]).abs() < 1e-5, "step {k}, prediction {i}: {} vs {}", row[i], expect[i]);
        }
    }
    // The second step starts again from the first step's input, not from what it is given.
    let mut state = SamplerState::new(Sampler::Pndm, steps);
    let x0 = vec![1.0f32; 8];
    let eps = vec![0.1f32; 8];
    let _ = state.step(&s, &eps, 981, &x0);
    let from_kept = state.step(&s, &eps, 961, &vec![123.0f32; 8]);
    let plain = SamplerState::new(Sampler::Ddim, steps).step(&s, &eps, 981, &x0);
    for (a, b) in from_kept.iter().zip(&plain) {
        assert!((a - b).abs() < 1e-5, "{a} vs {b}");
    }
}

/// With a model that always predicts the true noise of x_t = sqrt(a_t) x0 + sqrt(1 - a_t) n,
/// DDIM inversion carries the latent to the noisiest timestep exactly and DDIM sampling brings
/// it back; PLMS sampling from that exact noisy latent comes back too (its coefficients sum to
/// one, so equal predictions pass through unchanged).
#[test]
fn oracle_round_trips() {
    let s = sd();
    let steps = 50;
    let (x0, noise) = oracle();
    let at = |a: f64| noisy(&x0, &noise, a);
    // Inversion starts below the first timestep, at the final alpha (step 1 - 20 < 0).
    let clean = at(s.final_alpha_cumprod);
    let times = s.timesteps(Sampler::Ddim, steps);
    let mut x = clean.clone();
    for &t in times.iter().rev() {
        x = invert_step(&s, Sampler::Ddim, steps, &noise, t, &x);
    }
    let top = at(s.alpha(981));
    assert!(max_abs_diff(&x, &top) < 1e-4, "DDIM inversion: {}", max_abs_diff(&x, &top));
    for sampler in [Sampler::Ddim, Sampler::Pndm] {
        let mut x = top.clone();
        let mut state = SamplerState::new(sampler, steps);
        for &t in &s.timesteps(sampler, steps) {
            x = state.step(&s, &noise, t, &x);
        }
        assert!(max_abs_diff(&x, &clean) < 1e-4, "{sampler:?} sampling: {}", max_abs_diff(&x, &clean));
    }
}

/// DiffMorpher's inversion over PNDM's timesteps steps to the repeated timestep twice: it is
/// DDIM inversion plus one more 941 -> 961 move at 961, so it overshoots the oracle's noisy
/// latent (kept for parity with the reference, and why DDIM is offered).
#[test]
fn reference_inversion_steps_twice_at_the_repeated_timestep() {
    let s = sd();
    let steps = 50;
    let (x0, noise) = oracle();
    let clean = noisy(&x0, &noise, s.final_alpha_cumprod);
    let mut reference = clean.clone();
    for &t in s.timesteps(Sampler::Pndm, steps).iter().rev() {
        reference = invert_step(&s, Sampler::Pndm, steps, &noise, t, &reference);
    }
    let mut by_hand = clean.clone();
    for &t in s.timesteps(Sampler::Ddim, steps).iter().rev() {
        by_hand = s.ddim_move(&by_hand, &noise, t - 20, t);
        if t == 961 {
            by_hand = s.ddim_move(&by_hand, &noise, 941, 961);
        }
    }
    let gap = max_abs_diff(&reference, &by_hand);
    assert!(gap < 1e-5, "{gap}");
    let overshoot = max_abs_diff(&reference, &noisy(&x0, &noise, s.alpha(981)));
    assert!(overshoot > 1e-3, "the doubled step moves it off the oracle: {overshoot}");
}

#[test]
fn configs_read_and_refused() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("scheduler_config.json");
    std::fs::write(
        &path,
        r#"{"_class_name": "PNDMScheduler", "_diffusers_version": "0.8.0", "beta_end": 0.012, "beta_schedule": "scaled_linear",
            "beta_start": 0.00085, "clip_sample": false, "num_train_timesteps": 1000, "prediction_type": "epsilon",
            "set_alpha_to_one": false, "skip_prk_steps": true, "steps_offset": 1, "trained_betas": null}"#,
    )
    .unwrap();
    assert_eq!(ScheduleConfig::load(&path).unwrap(), ScheduleConfig::sd21_base());
    let v = ScheduleConfig { prediction_type: "v_prediction".into(), ..ScheduleConfig::sd21_base() };
    assert!(NoiseSchedule::new(&v).unwrap_err().to_string().contains("v_prediction"));
    let cosine = ScheduleConfig { beta_schedule: "squaredcos_cap_v2".into(), ..ScheduleConfig::sd21_base() };
    assert!(NoiseSchedule::new(&cosine).unwrap_err().to_string().contains("squaredcos_cap_v2"));
    std::fs::write(&path, "{\"beta_start\": 1}").unwrap();
    let e = ScheduleConfig::load(&path).unwrap_err().to_string();
    assert!(e.contains("scheduler_config.json") && e.contains("not a scheduler config"), "{e}");
    assert!(ScheduleConfig::load(&dir.path().join("missing.json")).is_err());
}

#[test]
fn slerp_follows_the_great_circle() {
    // Orthogonal unit vectors: the midpoint is (e1 + e2) / sqrt(2), a third of the way is
    // (cos 30°, sin 30°).
    let (e1, e2) = (vec![1.0f32, 0.0, 0.0], vec![0.0f32, 1.0, 0.0]);
    let mid = slerp(&e1, &e2, 0.5);
    let h = std::f32::consts::FRAC_1_SQRT_2;
    assert!((mid[0] - h).abs() < 1e-6 && (mid[1] - h).abs() < 1e-6 && mid[2] == 0.0, "{mid:?}");
    let third = slerp(&e1, &e2, 1.0 / 3.0);
    assert!((third[0] - 0.8660254).abs() < 1e-6 && (third[1] - 0.5).abs() < 1e-6, "{third:?}");
    // The ends are the inputs exactly, and equal norms are kept along the way.
    let a: Vec<f32> = (0..64).map(|i| (i as f32 * 0.7).sin()).collect();
    let b: Vec<f32> = (0..64).map(|i| (i as f32 * 1.3 + 0.4).cos()).collect();
    let norm = |v: &[f32]| v.iter().map(|x| x * x).sum::<f32>().sqrt();
    let b_scaled: Vec<f32> = b.iter().map(|x| x * norm(&a) / norm(&b)).collect();
    assert_eq!(slerp(&a, &b, 0.0), a);
    let end = slerp(&a, &b, 1.0);
    assert!(end.iter().zip(&b).all(|(x, y)| (x - y).abs() < 1e-6));
    for alpha in [0.1, 0.37, 0.8] {
        let v = slerp(&a, &b_scaled, alpha);
        assert!((norm(&v) - norm(&a)).abs() < 1e-4 * norm(&a), "alpha {alpha}: {} vs {}", norm(&v), norm(&a));
    }
    // Parallel latents do not divide by zero (the cosine is clamped).
    let same = slerp(&a, &a, 0.5);
    assert!(same.iter().all(|x| x.is_finite()));
    assert!(same.iter().zip(&a).all(|(x, y)| (x - y).abs() < 1e-3), "the same latent stays put");
}

#[test]
fn adain_gives_each_channel_the_blended_statistics() {
    let channels = 4;
    let plane = 64;
    let p0: Vec<f32> = (0..channels * plane)
        .map(|i| (i as f32 * 0.31).sin() * (1.0 + (i / plane) as f32) + (i / plane) as f32)
        .collect();
    let p1: Vec<f32> =
        (0..channels * plane).map(|i| (i as f32 * 0.77).cos() * 0.5 - (i / plane) as f32 * 0.3).collect();
    let (s0, s1) = (channel_mean_std(&p0, channels), channel_mean_std(&p1, channels));
    // The statistics themselves, by hand for one channel: unbiased variance + 1e-5.
    let c0 = &p0[..plane];
    let m: f64 = c0.iter().map(|&v| v as f64).sum::<f64>() / plane as f64;
    let var: f64 = c0.iter().map(|&v| (v as f64 - m).powi(2)).sum::<f64>() / (plane - 1) as f64;
    assert!((s0[0].0 - m).abs() < 1e-12 && (s0[0].1 - (var + 1e-5).sqrt()).abs() < 1e-12);
    for alpha in [0.0, 0.3, 1.0] {
        let out = slerp_adain(&p0, &p1, channels, alpha);
        for (c, got) in channel_mean_std(&out, channels).iter().enumerate() {
            let want_mean = (1.0 - alpha) * s0[c].0 + alpha * s1[c].0;
            let want_std = (1.0 - alpha) * s0[c].1 + alpha * s1[c].1;
            assert!((got.0 - want_mean).abs() < 1e-5, "alpha {alpha} channel {c}: mean {} vs {want_mean}", got.0);
            // Instance norm uses the biased variance, the statistics the unbiased one: the std
            // comes out larger by sqrt(n / (n - 1)), 0.8 % for 64 values.
            let ratio = got.1 / want_std;
            assert!(
                (ratio - (plane as f64 / (plane - 1) as f64).sqrt()).abs() < 1e-3,
                "alpha {alpha} channel {c}: std ratio {ratio}"
            );
        }
    }
    // At alpha 0 AdaIN returns the source latent up to that same factor about each mean.
    let out = slerp_adain(&p0, &p1, channels, 0.0);
    let worst = max_abs_diff(&out, &p0);
    assert!(worst < 0.05, "{worst}");
    assert_eq!(lerp(&[1.0, 2.0], &[3.0, -2.0], 0.25), vec![1.5, 1.0]);
}

//! The diffusion morpher's schedules and samplers (issue #13): tables against values computed
//! by hand (and with NumPy in float64), the PLMS multistep coefficients read off one-hot noise
//! predictions, and round trips with an exact noise oracle.

use srif_studio::pipeline::morph::diffusion::scheduler::*;

fn sd() -> NoiseSchedule {
    NoiseSchedule::new(&ScheduleConfig::sd21_base()).unwrap()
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
    let linear = NoiseSchedule::new(&ScheduleConfig { beta_schedule: "linear".into(), set_alpha_to_one: true, ..ScheduleConfig::sd21_base() }).unwrap();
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
    let x0: Vec<f32> = (0..16).map(|i| (i as f32 * 0.37).sin()).collect();
    let noise: Vec<f32> = (0..16).map(|i| (i as f32 * 1.91).cos()).collect();
    let at = |a: f64| x0.scale_add(a.sqrt(), &noise, (1.0 - a).sqrt());
    let max_err = |a: &[f32], b: &[f32]| a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0, f32::max);
    // Inversion starts below the first timestep, at the final alpha (step 1 - 20 < 0).
    let clean = at(s.final_alpha_cumprod);
    let times = s.timesteps(Sampler::Ddim, steps);
    let mut x = clean.clone();
    for &t in times.iter().rev() {
        x = invert_step(&s, Sampler::Ddim, steps, &noise, t, &x);
    }
    let top = at(s.alpha(981));
    assert!(max_err(&x, &top) < 1e-4, "DDIM inversion: {}", max_err(&x, &top));
    for sampler in [Sampler::Ddim, Sampler::Pndm] {
        let mut x = top.clone();
        let mut state = SamplerState::new(sampler, steps);
        for &t in &s.timesteps(sampler, steps) {
            x = state.step(&s, &noise, t, &x);
        }
        assert!(max_err(&x, &clean) < 1e-4, "{sampler:?} sampling: {}", max_err(&x, &clean));
    }
}

/// DiffMorpher's inversion over PNDM's timesteps steps to the repeated timestep twice: it is
/// DDIM inversion plus one more 941 -> 961 move at 961, so it overshoots the oracle's noisy
/// latent (kept for parity with the reference, and why DDIM is offered).
#[test]
fn reference_inversion_steps_twice_at_the_repeated_timestep() {
    let s = sd();
    let steps = 50;
    let x0: Vec<f32> = (0..16).map(|i| (i as f32 * 0.37).sin()).collect();
    let noise: Vec<f32> = (0..16).map(|i| (i as f32 * 1.91).cos()).collect();
    let clean = x0.scale_add(s.final_alpha_cumprod.sqrt(), &noise, (1.0 - s.final_alpha_cumprod).sqrt());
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
    let gap = reference.iter().zip(&by_hand).map(|(a, b)| (a - b).abs()).fold(0.0, f32::max);
    assert!(gap < 1e-5, "{gap}");
    let top = x0.scale_add(s.alpha(981).sqrt(), &noise, (1.0 - s.alpha(981)).sqrt());
    let overshoot = reference.iter().zip(&top).map(|(a, b)| (a - b).abs()).fold(0.0, f32::max);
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

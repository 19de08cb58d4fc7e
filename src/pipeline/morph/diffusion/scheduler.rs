//! Noise schedules and samplers of a latent diffusion model (the part of DiffMorpher that needs
//! no network): the training schedule read from a diffusers `scheduler/scheduler_config.json`,
//! the sampling timesteps, and one step of each sampler, over any latent type that can form
//! `a·x + b·y`.
//!
//! Two samplers, because the paper and the code differ: the paper says DDIM, but DiffMorpher
//! keeps the scheduler Stable Diffusion 2.1-base ships, a PNDM scheduler with `skip_prk_steps`,
//! so its frames are sampled by the pseudo linear multistep method (PLMS) over 51 timesteps
//! (981, 961, 961, 941, ..., 1: the second is repeated), while its inversion applies the DDIM
//! formula over those same timesteps in reverse. [`Sampler::Pndm`] reproduces that (the
//! default, for parity); [`Sampler::Ddim`] is deterministic DDIM (eta 0) with its exact inverse.

use serde::Deserialize;
use std::path::Path;

/// Latents as the samplers need them: `a·self + b·other`.
pub trait Latent: Clone {
    fn scale_add(&self, a: f64, other: &Self, b: f64) -> Self;
}

impl Latent for Vec<f32> {
    fn scale_add(&self, a: f64, other: &Self, b: f64) -> Self {
        scale_add(self, a, other, b)
    }
}

/// a·x + b·y element by element, in f64 (the latent blends, the samplers on host latents).
pub fn scale_add(x: &[f32], a: f64, y: &[f32], b: f64) -> Vec<f32> {
    x.iter().zip(y).map(|(&u, &v)| (a * u as f64 + b * v as f64) as f32).collect()
}

#[derive(Debug, thiserror::Error)]
pub enum ScheduleError {
    #[error("{}: {message}", path.display())]
    File { path: std::path::PathBuf, message: String },
    #[error("scheduler config: {0}")]
    Config(String),
}

/// The fields of a diffusers scheduler config that the samplers use (others are ignored).
#[derive(Clone, Debug, Deserialize, PartialEq)]
pub struct ScheduleConfig {
    #[serde(rename = "_class_name", default)]
    pub class_name: Option<String>,
    pub num_train_timesteps: usize,
    pub beta_start: f64,
    pub beta_end: f64,
    pub beta_schedule: String,
    #[serde(default)]
    pub trained_betas: Option<Vec<f64>>,
    #[serde(default)]
    pub set_alpha_to_one: bool,
    #[serde(default)]
    pub steps_offset: usize,
    #[serde(default = "epsilon")]
    pub prediction_type: String,
}

fn epsilon() -> String {
    "epsilon".into()
}

impl ScheduleConfig {
    /// Stable Diffusion 2.1-base's own (`PNDMScheduler`, scaled linear betas 0.00085 to 0.012,
    /// skip_prk_steps, steps_offset 1, epsilon prediction).
    pub fn sd21_base() -> ScheduleConfig {
        ScheduleConfig {
            class_name: Some("PNDMScheduler".into()),
            num_train_timesteps: 1000,
            beta_start: 0.00085,
            beta_end: 0.012,
            beta_schedule: "scaled_linear".into(),
            trained_betas: None,
            set_alpha_to_one: false,
            steps_offset: 1,
            prediction_type: "epsilon".into(),
        }
    }

    /// Read `scheduler_config.json` (diffusers' name for it) from a model's `scheduler/` folder.
    pub fn load(path: &Path) -> Result<ScheduleConfig, ScheduleError> {
        let file_err = |message: String| ScheduleError::File { path: path.to_path_buf(), message };
        let text = std::fs::read_to_string(path).map_err(|e| file_err(e.to_string()))?;
        serde_json::from_str(&text).map_err(|e| file_err(format!("not a scheduler config: {e}")))
    }
}

/// The training noise schedule: cumulative products of (1 - beta) per training timestep.
#[derive(Clone, Debug)]
pub struct NoiseSchedule {
    pub alphas_cumprod: Vec<f64>,
    /// The "previous" alpha product past timestep 0 (1 with set_alpha_to_one, else step 0's).
    pub final_alpha_cumprod: f64,
    pub steps_offset: usize,
}

impl NoiseSchedule {
    pub fn new(config: &ScheduleConfig) -> Result<NoiseSchedule, ScheduleError> {
        let n = config.num_train_timesteps;
        if n < 2 {
            return Err(ScheduleError::Config(format!("num_train_timesteps {n}: needs at least 2")));
        }
        if config.prediction_type != "epsilon" {
            return Err(ScheduleError::Config(format!(
                "prediction_type '{}': only 'epsilon' models are supported (Stable Diffusion 2.1-base is one; the 768 px 2.1 predicts v)",
                config.prediction_type
            )));
        }
        let ramp = |a: f64, b: f64| -> Vec<f64> { (0..n).map(|i| a + (b - a) * i as f64 / (n - 1) as f64).collect() };
        let betas: Vec<f64> = match config.beta_schedule.as_str() {
            "linear" => ramp(config.beta_start, config.beta_end),
            "scaled_linear" => {
                ramp(config.beta_start.sqrt(), config.beta_end.sqrt()).into_iter().map(|b| b * b).collect()
            }
            "trained_betas" | "custom" => config
                .trained_betas
                .clone()
                .ok_or_else(|| ScheduleError::Config("beta schedule with no trained_betas".into()))?,
            other => {
                return Err(ScheduleError::Config(format!(
                    "beta_schedule '{other}' is not supported (linear, scaled_linear)"
                )));
            }
        };
        if betas.len() != n || betas.iter().any(|b| !(0.0..1.0).contains(b)) {
            return Err(ScheduleError::Config("betas must be in [0, 1), one per training timestep".into()));
        }
        let mut product = 1.0;
        let alphas_cumprod: Vec<f64> = betas
            .iter()
            .map(|b| {
                product *= 1.0 - b;
                product
            })
            .collect();
        let final_alpha_cumprod = if config.set_alpha_to_one { 1.0 } else { alphas_cumprod[0] };
        Ok(NoiseSchedule { alphas_cumprod, final_alpha_cumprod, steps_offset: config.steps_offset })
    }

    pub fn train_timesteps(&self) -> usize {
        self.alphas_cumprod.len()
    }

    /// Alpha product at a timestep; negative timesteps are past the end ([`Self::final_alpha_cumprod`]).
    pub fn alpha(&self, t: i64) -> f64 {
        if t < 0 {
            self.final_alpha_cumprod
        } else {
            self.alphas_cumprod[(t as usize).min(self.alphas_cumprod.len() - 1)]
        }
    }

    /// Training-timestep spacing between sampling steps.
    fn step_ratio(&self, steps: usize) -> usize {
        self.train_timesteps() / steps.max(1)
    }

    /// The sampling timesteps, noisiest first: DDIM's `steps` evenly spaced ("leading", plus the
    /// offset), PNDM's with skip_prk_steps the same less the last, then its second-to-last
    /// repeated and the last ([981, 961, 961, 941, ..., 1] for 50 steps of SD 2.1-base).
    pub fn timesteps(&self, sampler: Sampler, steps: usize) -> Vec<i64> {
        let steps = steps.clamp(1, self.train_timesteps());
        let ratio = self.step_ratio(steps) as i64;
        let ascending: Vec<i64> = (0..steps as i64).map(|i| i * ratio + self.steps_offset as i64).collect();
        match sampler {
            Sampler::Ddim => ascending.into_iter().rev().collect(),
            Sampler::Pndm => {
                let mut t: Vec<i64> = ascending[..steps - 1].to_vec();
                if steps >= 2 {
                    t.push(ascending[steps - 2]);
                }
                t.push(ascending[steps - 1]);
                t.into_iter().rev().collect()
            }
        }
    }

    /// DDIM's deterministic update from timestep `from` to `to` (either direction) given the
    /// model's noise prediction: x0 = (x - sqrt(1 - a_from) eps) / sqrt(a_from), then
    /// x_to = sqrt(a_to) x0 + sqrt(1 - a_to) eps.
    pub fn ddim_move<L: Latent>(&self, x: &L, eps: &L, from: i64, to: i64) -> L {
        let (a_from, a_to) = (self.alpha(from), self.alpha(to));
        // x_to = c_x x + c_e eps with the x0 estimate folded in.
        let c_x = (a_to / a_from).sqrt();
        let c_e = (1.0 - a_to).sqrt() - (a_to * (1.0 - a_from) / a_from).sqrt();
        x.scale_add(c_x, eps, c_e)
    }
}

/// Which sampler turns noise into a frame.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Sampler {
    /// PLMS over PNDM's timesteps, as DiffMorpher runs it with SD 2.1-base.
    #[default]
    Pndm,
    /// Deterministic DDIM, as the paper describes.
    Ddim,
}

/// PNDM's formula for one step from `t` to `prev` (diffusers' `_get_prev_sample`, eq. 9 of
/// the PNDM paper): x_prev = sqrt(a_prev / a_t) x - (a_prev - a_t) eps / (a_t sqrt(1 - a_prev) + sqrt(a_t (1 - a_t) a_prev)).
/// Algebraically the same as DDIM's step.
fn pndm_prev<L: Latent>(schedule: &NoiseSchedule, x: &L, eps: &L, t: i64, prev: i64) -> L {
    let (a_t, a_prev) = (schedule.alpha(t), schedule.alpha(prev));
    let sample_coeff = (a_prev / a_t).sqrt();
    let denom = a_t * (1.0 - a_prev).sqrt() + (a_t * (1.0 - a_t) * a_prev).sqrt();
    x.scale_add(sample_coeff, eps, -(a_prev - a_t) / denom)
}

/// The state a sampler keeps between its steps (PLMS remembers earlier noise predictions).
pub struct SamplerState<L> {
    sampler: Sampler,
    steps: usize,
    counter: usize,
    history: Vec<L>,
    first_sample: Option<L>,
}

impl<L: Latent> SamplerState<L> {
    pub fn new(sampler: Sampler, steps: usize) -> SamplerState<L> {
        SamplerState { sampler, steps: steps.max(1), counter: 0, history: Vec::new(), first_sample: None }
    }

    /// One sampling step at timestep `t` (the timesteps of [`NoiseSchedule::timesteps`], in
    /// order) with the model's noise prediction `eps` for latent `x`.
    pub fn step(&mut self, schedule: &NoiseSchedule, eps: &L, t: i64, x: &L) -> L {
        let ratio = schedule.step_ratio(self.steps) as i64;
        match self.sampler {
            Sampler::Ddim => schedule.ddim_move(x, eps, t, t - ratio),
            Sampler::Pndm => {
                // PLMS with a second-order start: the first call steps with eps alone and keeps
                // x; the second (at the repeated timestep) redoes that step from the kept x with
                // the mean of both predictions; later calls use Adams-Bashforth of order 2, 3, 4.
                let (mut t, mut prev) = (t, t - ratio);
                if self.counter == 1 {
                    prev = t;
                    t += ratio;
                } else {
                    if self.history.len() > 3 {
                        self.history.remove(0);
                    }
                    self.history.push(eps.clone());
                }
                let h = &self.history;
                let k = h.len();
                let mut sample = x.clone();
                let combined = match (k, self.counter) {
                    (1, 0) => {
                        self.first_sample = Some(x.clone());
                        eps.clone()
                    }
                    (1, _) => {
                        if let Some(kept) = self.first_sample.take() {
                            sample = kept;
                        }
                        eps.scale_add(0.5, &h[0], 0.5)
                    }
                    (2, _) => h[1].scale_add(1.5, &h[0], -0.5),
                    (3, _) => h[2].scale_add(23.0 / 12.0, &h[1], -16.0 / 12.0).scale_add(1.0, &h[0], 5.0 / 12.0),
                    _ => h[k - 1]
                        .scale_add(55.0 / 24.0, &h[k - 2], -59.0 / 24.0)
                        .scale_add(1.0, &h[k - 3], 37.0 / 24.0)
                        .scale_add(1.0, &h[k - 4], -9.0 / 24.0),
                };
                self.counter += 1;
                pndm_prev(schedule, &sample, &combined, t, prev)
            }
        }
    }
}

/// One inversion step at timestep `t` (the sampling timesteps in reverse order), from the less
/// noisy latent `x` to the noisier one. DDIM: exactly the inverse of its sampling step, from
/// t - ratio to t. PNDM: DiffMorpher's inversion, which applies the DDIM formula from
/// min(t - ratio, 999) to t whatever the timestep list (so the repeated timestep is stepped to
/// twice).
pub fn invert_step<L: Latent>(schedule: &NoiseSchedule, sampler: Sampler, steps: usize, eps: &L, t: i64, x: &L) -> L {
    let ratio = schedule.step_ratio(steps) as i64;
    let from = match sampler {
        Sampler::Ddim => t - ratio,
        Sampler::Pndm => (t - ratio).min(schedule.train_timesteps() as i64 - 1),
    };
    schedule.ddim_move(x, eps, from, t)
}

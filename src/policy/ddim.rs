//! DDIM sampling as iDP3 configures diffusers' `DDIMScheduler`: betas
//! `squaredcos_cap_v2`, `set_alpha_to_one`, `steps_offset` 0, eta 0.
//! With prediction type `sample` the network predicts x0; eps is computed
//! from the UNCLIPPED x0, then x0 is clipped, then
//! `x_prev = sqrt(a_prev) * x0_clipped + sqrt(1 - a_prev) * eps`
//! (diffusers ≥ 0.12). diffusers 0.11.1, the version the official iDP3
//! README pins, used the model output itself as the noise direction for
//! `sample` prediction: `x_prev = sqrt(a_prev) * x0_clipped + sqrt(1 -
//! a_prev) * x0` ([`SampleDirection::ModelOutput`]); a checkpoint validated
//! in that environment is deployed with it.

use super::PolicyError;

/// What the network predicts.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Deserialize, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum PredictionType {
    /// The clean sample x0 (iDP3's choice).
    Sample,
    /// The noise eps.
    Epsilon,
}

/// The noise direction of a DDIM step for prediction type `sample` (for
/// `epsilon` both are the model output).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Deserialize, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum SampleDirection {
    /// eps derived from the unclipped x0: diffusers ≥ 0.12.
    #[default]
    Epsilon,
    /// The model output (the unclipped x0) itself: diffusers ≤ 0.11.1.
    ModelOutput,
}

/// A DDIM scheduler: the cumulative alphas of the training schedule and the
/// inference timesteps (descending).
#[derive(Debug, Clone, PartialEq)]
pub struct DdimScheduler {
    /// Cumulative product of `1 - beta` per training timestep.
    pub alphas_cumprod: Vec<f64>,
    /// Inference timesteps, descending (e.g. 45, 40, …, 0).
    pub timesteps: Vec<usize>,
    /// Training timesteps per inference step.
    pub step_ratio: usize,
    /// What the network predicts.
    pub prediction: PredictionType,
    /// Clip x0 to `[-clip, clip]` (`None`: no clipping).
    pub clip: Option<f64>,
    /// The noise direction for `sample` prediction.
    pub direction: SampleDirection,
}

impl DdimScheduler {
    /// The `squaredcos_cap_v2` schedule (alpha_bar(t) = cos²((t + 0.008) / 1.008 · π/2),
    /// betas capped at 0.999) with `train_steps` training and `inference_steps`
    /// evenly spaced inference timesteps.
    pub fn squaredcos_cap_v2(
        train_steps: usize,
        inference_steps: usize,
        prediction: PredictionType,
        clip: Option<f64>,
    ) -> Result<Self, PolicyError> {
        if train_steps == 0 || inference_steps == 0 || inference_steps > train_steps {
            return Err(PolicyError::Invalid {
                name: "steps",
                why: format!("need 0 < inference ({inference_steps}) <= train ({train_steps})"),
            });
        }
        let alpha_bar = |t: f64| {
            ((t + 0.008) / 1.008 * std::f64::consts::FRAC_PI_2)
                .cos()
                .powi(2)
        };
        let mut acc = 1.0;
        let alphas_cumprod = (0..train_steps)
            .map(|i| {
                let beta = (1.0
                    - alpha_bar((i + 1) as f64 / train_steps as f64)
                        / alpha_bar(i as f64 / train_steps as f64))
                .min(0.999);
                acc *= 1.0 - beta;
                acc
            })
            .collect();
        let step_ratio = train_steps / inference_steps;
        let timesteps = (0..inference_steps).rev().map(|k| k * step_ratio).collect();
        Ok(Self {
            alphas_cumprod,
            timesteps,
            step_ratio,
            prediction,
            clip,
            direction: SampleDirection::Epsilon,
        })
    }

    /// One denoising step at timestep `t`: `sample` (x_t) becomes x_{t-Δ} in
    /// place, given the network output at (x_t, t). Allocates nothing.
    /// A `t` past the training schedule steps as its last timestep.
    pub fn step(&self, model_output: &[f32], t: usize, sample: &mut [f32]) {
        let t = t.min(self.alphas_cumprod.len().saturating_sub(1));
        let a_t = self.alphas_cumprod[t];
        let a_prev = if t >= self.step_ratio {
            self.alphas_cumprod[t - self.step_ratio]
        } else {
            1.0
        };
        let (sa, sb) = (a_t.sqrt(), (1.0 - a_t).sqrt());
        let (spa, spb) = (a_prev.sqrt(), (1.0 - a_prev).sqrt());
        for (x, m) in sample.iter_mut().zip(model_output) {
            let (xf, mf) = (*x as f64, *m as f64);
            let (x0, eps) = match (self.prediction, self.direction) {
                (PredictionType::Sample, SampleDirection::Epsilon) => (mf, (xf - sa * mf) / sb),
                (PredictionType::Sample, SampleDirection::ModelOutput) => (mf, mf),
                (PredictionType::Epsilon, _) => ((xf - sb * mf) / sa, mf),
            };
            // eps comes from the unclipped x0; only x0 is clipped
            let x0 = match self.clip {
                Some(c) => x0.clamp(-c, c),
                None => x0,
            };
            *x = (spa * x0 + spb * eps) as f32;
        }
    }
}

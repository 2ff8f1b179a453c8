//! DDIM (diffusers 0.11.1 `DDIMScheduler`, eta 0, `set_alpha_to_one=True`, `steps_offset=0`,
//! `leading` spacing): for T = 100 and 8 steps the timesteps are 84, 72, …, 0, and the last step
//! returns the clipped x̂0.

use crate::schedulers::NoiseSchedule;

/// The DDIM sampler.
#[derive(Debug, Clone)]
pub struct Ddim {
    schedule: NoiseSchedule,
    timesteps: Vec<u32>,
    step_ratio: u32,
    clip_sample: bool,
}

impl Ddim {
    /// `num_inference_steps` steps over the schedule.
    pub fn new(schedule: NoiseSchedule, num_inference_steps: usize, clip_sample: bool) -> Self {
        let t = schedule.len();
        let n = num_inference_steps.clamp(1, t);
        let step_ratio = (t / n) as u32;
        let timesteps = (0..n as u32).rev().map(|i| i * step_ratio).collect();
        Self {
            schedule,
            timesteps,
            step_ratio,
            clip_sample,
        }
    }

    /// The visited timesteps, first to last.
    pub fn timesteps(&self) -> &[u32] {
        &self.timesteps
    }

    /// x_t → x_{t−Δ} in place.
    pub fn step(&self, eps: &[f32], t: u32, sample: &mut [f32]) {
        let ac = &self.schedule.alphas_cumprod;
        let a_t = ac[t as usize];
        let a_prev = if t >= self.step_ratio {
            ac[(t - self.step_ratio) as usize]
        } else {
            1.0
        };
        let b_t = 1.0f32 - a_t;
        let sqrt_b_t = b_t.sqrt();
        let sqrt_a_t = a_t.sqrt();
        let sqrt_a_prev = a_prev.sqrt();
        // σ = 0 (eta 0): the direction term is sqrt(1 − ᾱ_prev − 0).
        let dir = (1.0f32 - a_prev - 0.0).sqrt();
        for (x, e) in sample.iter_mut().zip(eps) {
            let mut x0 = (*x - sqrt_b_t * e) / sqrt_a_t;
            if self.clip_sample {
                x0 = x0.clamp(-1.0, 1.0);
            }
            // The direction uses the model's (unclipped) ε, as the reference does.
            *x = sqrt_a_prev * x0 + dir * e;
        }
    }
}

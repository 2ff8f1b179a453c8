//! DDPM (diffusers 0.11.1 `DDPMScheduler`, `fixed_small` variance). As in 0.11.1 the step always
//! treats `t − 1` as the previous timestep (exact when the step count equals T).

use crate::schedulers::NoiseSchedule;

/// The DDPM sampler.
#[derive(Debug, Clone)]
pub struct Ddpm {
    schedule: NoiseSchedule,
    timesteps: Vec<u32>,
    clip_sample: bool,
}

impl Ddpm {
    /// `num_inference_steps` steps over the schedule (`arange(0, T, T/N)` reversed).
    pub fn new(schedule: NoiseSchedule, num_inference_steps: usize, clip_sample: bool) -> Self {
        let t = schedule.len();
        let n = num_inference_steps.clamp(1, t);
        let ratio = (t / n) as u32;
        let timesteps = (0..t as u32).step_by(ratio as usize).rev().collect();
        Self {
            schedule,
            timesteps,
            clip_sample,
        }
    }

    /// The visited timesteps, first to last.
    pub fn timesteps(&self) -> &[u32] {
        &self.timesteps
    }

    /// x_t → x_{t−1} in place; `noise` (standard normal, same length) is required for `t > 0`.
    pub fn step(&self, eps: &[f32], t: u32, sample: &mut [f32], noise: Option<&[f32]>) {
        let s = &self.schedule;
        let ti = t as usize;
        let a_t = s.alphas_cumprod[ti];
        let a_prev = if ti > 0 {
            s.alphas_cumprod[ti - 1]
        } else {
            1.0
        };
        let b_t = 1.0f32 - a_t;
        let b_prev = 1.0f32 - a_prev;
        let (sqrt_b_t, sqrt_a_t) = (b_t.sqrt(), a_t.sqrt());
        let c_x0 = a_prev.sqrt() * s.betas[ti] / b_t;
        let c_xt = s.alphas[ti].sqrt() * b_prev / b_t;
        let std = if ti > 0 {
            ((1.0f32 - a_prev) / (1.0f32 - a_t) * s.betas[ti])
                .max(1e-20)
                .sqrt()
        } else {
            0.0
        };
        for (i, (x, e)) in sample.iter_mut().zip(eps).enumerate() {
            let mut x0 = (*x - sqrt_b_t * e) / sqrt_a_t;
            if self.clip_sample {
                x0 = x0.clamp(-1.0, 1.0);
            }
            let mut prev = c_x0 * x0 + c_xt * *x;
            if ti > 0 {
                let z = noise.map_or(0.0, |n| n[i]);
                prev += std * z;
            }
            *x = prev;
        }
    }
}

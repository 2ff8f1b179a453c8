//! The `squaredcos_cap_v2` (cosine) schedule of betas and cumulative alphas.

/// β, α and ᾱ for `num_train_timesteps` steps.
#[derive(Debug, Clone, PartialEq)]
pub struct NoiseSchedule {
    /// β_i (f32).
    pub betas: Vec<f32>,
    /// α_i = 1 − β_i (f32).
    pub alphas: Vec<f32>,
    /// ᾱ_i = ∏ α_j, accumulated in f64 and rounded to f32 per entry, as `torch.cumprod` does on
    /// the CPU.
    pub alphas_cumprod: Vec<f32>,
}

impl NoiseSchedule {
    /// diffusers' `betas_for_alpha_bar` with the cosine ᾱ(s) = cos((s + 0.008)/1.008 · π/2)²
    /// and β capped at 0.999.
    pub fn squaredcos_cap_v2(num_train_timesteps: usize) -> Self {
        let alpha_bar = |s: f64| {
            ((s + 0.008) / 1.008 * std::f64::consts::PI / 2.0)
                .cos()
                .powi(2)
        };
        let n = num_train_timesteps as f64;
        let betas: Vec<f32> = (0..num_train_timesteps)
            .map(|i| {
                let t1 = i as f64 / n;
                let t2 = (i + 1) as f64 / n;
                (1.0 - alpha_bar(t2) / alpha_bar(t1)).min(0.999) as f32
            })
            .collect();
        Self::from_betas(betas)
    }

    /// The `linear` schedule (`beta_start` … `beta_end`, `torch.linspace` in f32).
    pub fn linear(num_train_timesteps: usize, beta_start: f64, beta_end: f64) -> Self {
        let n = num_train_timesteps;
        let betas = (0..n)
            .map(|i| {
                if n == 1 {
                    beta_start as f32
                } else {
                    (beta_start + (beta_end - beta_start) * i as f64 / (n - 1) as f64) as f32
                }
            })
            .collect();
        Self::from_betas(betas)
    }

    fn from_betas(betas: Vec<f32>) -> Self {
        let alphas: Vec<f32> = betas.iter().map(|b| 1.0f32 - b).collect();
        let mut acc = 1.0f64;
        let alphas_cumprod = alphas
            .iter()
            .map(|a| {
                acc *= *a as f64;
                acc as f32
            })
            .collect();
        Self {
            betas,
            alphas,
            alphas_cumprod,
        }
    }

    /// Number of training timesteps.
    pub fn len(&self) -> usize {
        self.betas.len()
    }

    /// Whether the schedule is empty.
    pub fn is_empty(&self) -> bool {
        self.betas.is_empty()
    }
}

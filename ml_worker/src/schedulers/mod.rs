//! The noise schedulers of diffusers 0.11.1 that the reference uses, reproduced in f32 exactly as
//! PyTorch computes them (`docs/policy.md` §1.4): the `squaredcos_cap_v2` schedule,
//! DDIM (eta 0, `leading` spacing) and DDPM (`fixed_small` variance), epsilon prediction with the
//! predicted sample clipped to [−1, 1].
//!
//! The sample is tiny (horizon × action dim values), so the update runs on plain `f32` slices,
//! where each operation is the same single-precision operation PyTorch performs.

pub mod ddim;
pub mod ddpm;
pub mod schedule;

pub use ddim::Ddim;
pub use ddpm::Ddpm;
pub use schedule::NoiseSchedule;

/// One of the two samplers.
#[derive(Debug, Clone)]
pub enum Sampler {
    /// Deterministic DDIM.
    Ddim(Ddim),
    /// Stochastic DDPM (needs a noise tensor per step but the last).
    Ddpm(Ddpm),
}

impl Sampler {
    /// The timesteps in the order they are visited.
    pub fn timesteps(&self) -> &[u32] {
        match self {
            Self::Ddim(d) => d.timesteps(),
            Self::Ddpm(d) => d.timesteps(),
        }
    }

    /// One update of `sample` in place from the model output `eps` at timestep `t`. `noise` is
    /// used by DDPM (ignored by DDIM); it must be given for every DDPM step with `t > 0`.
    pub fn step(&self, eps: &[f32], t: u32, sample: &mut [f32], noise: Option<&[f32]>) {
        match self {
            Self::Ddim(d) => d.step(eps, t, sample),
            Self::Ddpm(d) => d.step(eps, t, sample, noise),
        }
    }
}

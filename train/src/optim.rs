//! The optimiser and its companions, as PyTorch and diffusion_policy compute them: AdamW
//! (decoupled weight decay), the cosine schedule with linear warm-up of diffusers'
//! `get_scheduler("cosine")`, and diffusion_policy's EMA of the weights. Unlike candle-nn's
//! AdamW, whose moments are private, the state here can be saved and restored, so an
//! interrupted run resumes exactly.

use std::collections::HashMap;
use std::path::Path;

use candle_core::{Device, Tensor, Var, backprop::GradStore};
use rayon::prelude::*;

use crate::graph::fused::with_values;

use crate::error::{Result, TrainError};

/// AdamW's settings.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct AdamWConfig {
    /// Base learning rate (scaled by the schedule each step).
    pub lr: f64,
    /// First-moment decay.
    pub beta1: f64,
    /// Second-moment decay.
    pub beta2: f64,
    /// Denominator guard.
    pub eps: f64,
    /// Decoupled weight decay.
    pub weight_decay: f64,
}

impl AdamWConfig {
    /// diffusion_policy's / RoboManipBaselines' setting: betas (0.95, 0.999), ε 1e-8, decay 1e-6.
    pub fn diffusion_policy(lr: f64) -> Self {
        Self {
            lr,
            beta1: 0.95,
            beta2: 0.999,
            eps: 1e-8,
            weight_decay: 1e-6,
        }
    }
}

/// AdamW over named variables.
#[derive(Debug)]
pub struct AdamW {
    config: AdamWConfig,
    vars: Vec<(String, Var)>,
    m: Vec<Tensor>,
    v: Vec<Tensor>,
    step: usize,
}

impl AdamW {
    /// An optimiser over `vars` with zero moments.
    pub fn new(vars: Vec<(String, Var)>, config: AdamWConfig) -> Result<Self> {
        let m = vars
            .iter()
            .map(|(_, v)| v.as_tensor().zeros_like())
            .collect::<candle_core::Result<Vec<_>>>()?;
        Ok(Self {
            config,
            v: m.clone(),
            m,
            vars,
            step: 0,
        })
    }

    /// Steps taken.
    pub fn steps(&self) -> usize {
        self.step
    }

    /// One step at learning rate `lr` with the gradients of `grads` (a variable without a
    /// gradient is left as it is, moments included, as PyTorch skips a parameter whose `.grad`
    /// is None).
    pub fn step(&mut self, grads: &GradStore, lr: f64) -> Result<()> {
        self.step += 1;
        let c = self.config;
        let bc1 = 1.0 - c.beta1.powi(self.step as i32);
        let bc2 = 1.0 - c.beta2.powi(self.step as i32);
        for (i, (_, var)) in self.vars.iter().enumerate() {
            let Some(g) = grads.get(var.as_tensor()) else {
                continue;
            };
            // One pass over the parameter (PyTorch's `_single_tensor_adamw` in f32): ten tensor
            // operations per parameter made the update 4× PyTorch's at the paper size.
            let n = var.elem_count();
            let (mut p, mut m, mut v) = (vec![0f32; n], vec![0f32; n], vec![0f32; n]);
            let (b1, b2) = (c.beta1 as f32, c.beta2 as f32);
            let decay = (1.0 - lr * c.weight_decay) as f32;
            let (step, sq_bc2, eps) = ((lr / bc1) as f32, bc2.sqrt() as f32, c.eps as f32);
            with_values(var.as_tensor(), |pv| {
                with_values(g, |gv| {
                    with_values(&self.m[i], |mv| {
                        with_values(&self.v[i], |vv| {
                            let chunk = 1 << 14;
                            p.par_chunks_mut(chunk)
                                .zip(m.par_chunks_mut(chunk).zip(v.par_chunks_mut(chunk)))
                                .enumerate()
                                .for_each(|(k, (po, (mo, vo)))| {
                                    let base = k * chunk;
                                    for j in 0..po.len() {
                                        let (gj, at) = (gv[base + j], base + j);
                                        let mj = b1 * mv[at] + (1.0 - b1) * gj;
                                        let vj = b2 * vv[at] + (1.0 - b2) * gj * gj;
                                        po[j] =
                                            pv[at] * decay - step * mj / (vj.sqrt() / sq_bc2 + eps);
                                        mo[j] = mj;
                                        vo[j] = vj;
                                    }
                                });
                        })
                    })
                })
            })????;
            let shape = var.shape().clone();
            var.set(&Tensor::from_vec(p, shape.clone(), &Device::Cpu)?)?;
            self.m[i] = Tensor::from_vec(m, shape.clone(), &Device::Cpu)?;
            self.v[i] = Tensor::from_vec(v, shape, &Device::Cpu)?;
        }
        Ok(())
    }

    /// The moments as named tensors (`m.<name>`, `v.<name>`) and the step count.
    pub fn state(&self) -> (HashMap<String, Tensor>, usize) {
        let mut out = HashMap::new();
        for (i, (k, _)) in self.vars.iter().enumerate() {
            out.insert(format!("m.{k}"), self.m[i].clone());
            out.insert(format!("v.{k}"), self.v[i].clone());
        }
        (out, self.step)
    }

    /// Restores [`Self::state`].
    pub fn restore(&mut self, state: &HashMap<String, Tensor>, step: usize) -> Result<()> {
        for (i, (k, var)) in self.vars.iter().enumerate() {
            for (prefix, slot) in [("m", &mut self.m[i]), ("v", &mut self.v[i])] {
                let t = state.get(&format!("{prefix}.{k}")).ok_or_else(|| {
                    TrainError::Config(format!(
                        "the optimiser state has no {prefix}.{k}: it belongs to another network"
                    ))
                })?;
                if t.dims() != var.dims() {
                    return Err(TrainError::Config(format!(
                        "optimiser state {prefix}.{k} is {:?}, the parameter {:?}",
                        t.dims(),
                        var.dims()
                    )));
                }
                *slot = t.clone();
            }
        }
        self.step = step;
        Ok(())
    }

    /// Saves [`Self::state`] to a safetensors file.
    pub fn save(&self, path: &Path) -> Result<()> {
        let (state, _) = self.state();
        candle_core::safetensors::save(&state, path).map_err(|e| TrainError::file(path, e))
    }
}

/// diffusers' cosine schedule with linear warm-up, as a factor of the base rate at optimiser
/// step `step` (0-based; PyTorch's LambdaLR applies factor 0 to the very first step).
pub fn cosine_with_warmup(step: usize, warmup: usize, total: usize) -> f64 {
    if step < warmup {
        return step as f64 / warmup.max(1) as f64;
    }
    let progress = (step - warmup) as f64 / (total.saturating_sub(warmup)).max(1) as f64;
    (0.5 * (1.0 + (std::f64::consts::PI * progress).cos())).max(0.0)
}

/// diffusion_policy's `EMAModel` (update_after_step 0, inv_gamma 1, power 0.75, min 0,
/// max 0.9999): an exponential moving average of the weights whose decay grows with the step.
#[derive(Debug)]
pub struct Ema {
    shadow: Vec<(String, Tensor)>,
    updates: usize,
    power: f64,
    max: f64,
}

impl Ema {
    /// The average starting at the current weights.
    pub fn new(vars: &[(String, Var)]) -> Result<Self> {
        Ok(Self {
            shadow: vars
                .iter()
                .map(|(k, v)| Ok((k.clone(), v.as_tensor().copy()?)))
                .collect::<candle_core::Result<Vec<_>>>()?,
            updates: 0,
            power: 0.75,
            max: 0.9999,
        })
    }

    /// The decay of update `n` (0-based): 0 for the first two, then `1 − (1 + n − 1)^−power`.
    pub fn decay(&self, n: usize) -> f64 {
        let k = n.saturating_sub(1);
        if k == 0 {
            return 0.0;
        }
        (1.0 - (1.0 + k as f64).powf(-self.power)).clamp(0.0, self.max)
    }

    /// Folds the current weights in (after each optimiser step).
    pub fn update(&mut self, vars: &[(String, Var)]) -> Result<()> {
        let d = self.decay(self.updates) as f32;
        for ((_, s), (_, v)) in self.shadow.iter_mut().zip(vars) {
            // One pass, as the update above.
            let out: Vec<f32> = with_values(s, |sv| {
                with_values(v.as_tensor(), |pv| {
                    sv.iter()
                        .zip(pv)
                        .map(|(&a, &b)| d * a + (1.0 - d) * b)
                        .collect()
                })
            })??;
            *s = Tensor::from_vec(out, s.shape().clone(), &Device::Cpu)?;
        }
        self.updates += 1;
        Ok(())
    }

    /// Updates so far.
    pub fn updates(&self) -> usize {
        self.updates
    }

    /// The averaged weights by name.
    pub fn weights(&self) -> HashMap<String, Tensor> {
        self.shadow.iter().cloned().collect()
    }

    /// Restores saved averaged weights and the update count.
    pub fn restore(&mut self, weights: &HashMap<String, Tensor>, updates: usize) -> Result<()> {
        for (k, s) in &mut self.shadow {
            *s = weights
                .get(k)
                .ok_or_else(|| TrainError::Config(format!("the saved EMA has no {k}")))?
                .clone();
        }
        self.updates = updates;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn adamw_matches_the_closed_form_of_its_first_steps() {
        // One scalar, gradient 2 each step: after step 1 the update is lr·sign(g) (bias-corrected).
        let var = Var::new(&[1.0f32], &Device::Cpu).unwrap();
        let mut opt = AdamW::new(
            vec![("x".into(), var.clone())],
            AdamWConfig {
                lr: 0.1,
                beta1: 0.9,
                beta2: 0.999,
                eps: 1e-8,
                weight_decay: 0.01,
            },
        )
        .unwrap();
        let loss = (var.as_tensor() * 2.0).unwrap().sum_all().unwrap();
        let g = loss.backward().unwrap();
        opt.step(&g, 0.1).unwrap();
        let x = var.as_tensor().to_vec1::<f32>().unwrap()[0];
        let want = 1.0 * (1.0 - 0.1 * 0.01) - 0.1;
        assert!((x - want as f32).abs() < 1e-6, "{x} vs {want}");
        // The state round-trips.
        let (state, steps) = opt.state();
        let mut other = AdamW::new(vec![("x".into(), var.clone())], opt.config).unwrap();
        other.restore(&state, steps).unwrap();
        assert_eq!(other.steps(), 1);
    }

    #[test]
    fn adamw_matches_the_textbook_update_over_several_steps() {
        let var = Var::new(&[0.5f32, -1.0, 2.0], &Device::Cpu).unwrap();
        let cfg = AdamWConfig::diffusion_policy(0.01);
        let mut opt = AdamW::new(vec![("x".into(), var.clone())], cfg).unwrap();
        let (mut p, mut m, mut v) = ([0.5f64, -1.0, 2.0], [0f64; 3], [0f64; 3]);
        for t in 1..=5 {
            // loss = Σ x³ → g = 3x².
            let loss = var.as_tensor().powf(3.0).unwrap().sum_all().unwrap();
            let g = loss.backward().unwrap();
            opt.step(&g, 0.01).unwrap();
            for j in 0..3 {
                let gj = 3.0 * p[j] * p[j];
                m[j] = 0.95 * m[j] + 0.05 * gj;
                v[j] = 0.999 * v[j] + 0.001 * gj * gj;
                let (mh, vh) = (
                    m[j] / (1.0 - 0.95f64.powi(t)),
                    v[j] / (1.0 - 0.999f64.powi(t)),
                );
                p[j] = p[j] * (1.0 - 0.01 * 1e-6) - 0.01 * mh / (vh.sqrt() + 1e-8);
            }
        }
        let got = var.as_tensor().to_vec1::<f32>().unwrap();
        for j in 0..3 {
            assert!((got[j] as f64 - p[j]).abs() < 1e-5, "{got:?} vs {p:?}");
        }
    }

    #[test]
    fn cosine_schedule_warms_up_then_decays_to_zero() {
        assert_eq!(cosine_with_warmup(0, 10, 110), 0.0);
        assert!((cosine_with_warmup(5, 10, 110) - 0.5).abs() < 1e-12);
        assert!((cosine_with_warmup(10, 10, 110) - 1.0).abs() < 1e-12);
        assert!((cosine_with_warmup(60, 10, 110) - 0.5).abs() < 1e-12);
        assert!(cosine_with_warmup(110, 10, 110).abs() < 1e-12);
    }

    #[test]
    fn ema_decay_follows_diffusion_policy() {
        let var = Var::new(&[0.0f32], &Device::Cpu).unwrap();
        let vars = vec![("x".to_string(), var.clone())];
        let mut ema = Ema::new(&vars).unwrap();
        assert_eq!(ema.decay(0), 0.0);
        assert_eq!(ema.decay(1), 0.0);
        assert!((ema.decay(2) - (1.0 - 2f64.powf(-0.75))).abs() < 1e-12);
        assert_eq!(ema.decay(10_000_000_000), 0.9999);
        var.set(&Tensor::new(&[4.0f32], &Device::Cpu).unwrap())
            .unwrap();
        ema.update(&vars).unwrap();
        assert_eq!(ema.weights()["x"].to_vec1::<f32>().unwrap(), vec![4.0]);
    }
}

//! diffusion_policy's `ConditionalUnet1D` (FiLM with scale and bias) under LeRobot's names
//! (`diffusion.unet.…`: `conv1`/`conv2` blocks, the down/up resampling convolutions directly
//! at `….2`), which the runtime's LeRobot loader reads.

use candle_core::{DType, Tensor};

use crate::error::Result;
use crate::graph::fused::mish;
use crate::graph::layers::{Conv1d, GroupNorm, Linear, Upsample1d};
use crate::params::Scope;
use ml_worker::nn::models::unet1d::{UNetSpec, sinusoidal_embedding};

/// `Conv1d → GroupNorm → Mish`.
#[derive(Debug, Clone)]
struct Conv1dBlock {
    conv: Conv1d,
    norm: GroupNorm,
}

impl Conv1dBlock {
    fn new(s: &Scope, input: usize, out: usize, k: usize, groups: usize) -> Result<Self> {
        Ok(Self {
            conv: Conv1d::new(&s.pp("block.0"), input, out, k, 1, k / 2)?,
            norm: GroupNorm::new(&s.pp("block.1"), groups, out)?,
        })
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        mish(&self.norm.forward(&self.conv.forward(x)?)?)
    }
}

/// `ConditionalResidualBlock1D`.
#[derive(Debug, Clone)]
struct ResBlock {
    conv1: Conv1dBlock,
    conv2: Conv1dBlock,
    film: Linear,
    residual: Option<Conv1d>,
    out: usize,
}

impl ResBlock {
    fn new(s: &Scope, input: usize, out: usize, spec: &UNetSpec) -> Result<Self> {
        let (k, g) = (spec.kernel_size, spec.n_groups);
        Ok(Self {
            conv1: Conv1dBlock::new(&s.pp("conv1"), input, out, k, g)?,
            conv2: Conv1dBlock::new(&s.pp("conv2"), out, out, k, g)?,
            film: Linear::new(&s.pp("cond_encoder.1"), spec.cond_dim(), 2 * out, true)?,
            residual: if input != out {
                Some(Conv1d::new(&s.pp("residual_conv"), input, out, 1, 1, 0)?)
            } else {
                None
            },
            out,
        })
    }

    /// `x (B, in, L)`, `cond (B, cond_dim)` → `(B, out, L)`.
    fn forward(&self, x: &Tensor, cond: &Tensor) -> Result<Tensor> {
        let h = self.conv1.forward(x)?;
        let e = self.film.forward(&mish(cond)?)?;
        let b = e.dim(0)?;
        let e = e.reshape((b, 2, self.out, 1))?;
        let scale = e.narrow(1, 0, 1)?.squeeze(1)?;
        let bias = e.narrow(1, 1, 1)?.squeeze(1)?;
        let h = h.broadcast_mul(&scale)?.broadcast_add(&bias)?;
        let h = self.conv2.forward(&h)?;
        Ok(match &self.residual {
            Some(r) => (h + r.forward(x)?)?,
            None => (h + x)?,
        })
    }
}

/// The conditional U-Net.
#[derive(Debug, Clone)]
pub struct UNet {
    spec: UNetSpec,
    step1: Linear,
    step2: Linear,
    down: Vec<(ResBlock, ResBlock, Option<Conv1d>)>,
    mid: [ResBlock; 2],
    up: Vec<(ResBlock, ResBlock, Upsample1d)>,
    final_block: Conv1dBlock,
    final_conv: Conv1d,
}

impl UNet {
    /// The U-Net under `s` (`diffusion.unet`).
    pub fn new(s: &Scope, spec: UNetSpec) -> Result<Self> {
        let e = spec.step_embed_dim;
        let mut all = vec![spec.input_dim];
        all.extend_from_slice(&spec.down_dims);
        let levels = spec.down_dims.len();
        let mut down = Vec::with_capacity(levels);
        for i in 0..levels {
            let (din, dout) = (all[i], all[i + 1]);
            let ls = s.pp(format!("down_modules.{i}"));
            down.push((
                ResBlock::new(&ls.pp("0"), din, dout, &spec)?,
                ResBlock::new(&ls.pp("1"), dout, dout, &spec)?,
                if i + 1 < levels {
                    Some(Conv1d::new(&ls.pp("2"), dout, dout, 3, 2, 1)?)
                } else {
                    None
                },
            ));
        }
        let mid_dim = all[levels];
        let mid = [
            ResBlock::new(&s.pp("mid_modules.0"), mid_dim, mid_dim, &spec)?,
            ResBlock::new(&s.pp("mid_modules.1"), mid_dim, mid_dim, &spec)?,
        ];
        let mut up = Vec::with_capacity(levels - 1);
        for (i, lvl) in (1..levels).rev().enumerate() {
            let (din, dout) = (all[lvl], all[lvl + 1]);
            let ls = s.pp(format!("up_modules.{i}"));
            up.push((
                ResBlock::new(&ls.pp("0"), dout * 2, din, &spec)?,
                ResBlock::new(&ls.pp("1"), din, din, &spec)?,
                Upsample1d::new(&ls.pp("2"), din)?,
            ));
        }
        let d0 = spec.down_dims[0];
        Ok(Self {
            step1: Linear::new(&s.pp("diffusion_step_encoder.1"), e, 4 * e, true)?,
            step2: Linear::new(&s.pp("diffusion_step_encoder.3"), 4 * e, e, true)?,
            down,
            mid,
            up,
            final_block: Conv1dBlock::new(&s.pp("final_conv.0"), d0, d0, spec.kernel_size, 8)?,
            final_conv: Conv1d::new(&s.pp("final_conv.1"), d0, spec.input_dim, 1, 1, 0)?,
            spec,
        })
    }

    /// The shape it was built with.
    pub fn spec(&self) -> &UNetSpec {
        &self.spec
    }

    /// The sinusoidal embeddings of one timestep per batch element: `(B, step_embed_dim)`.
    pub fn step_features(&self, timesteps: &[u32]) -> Result<Tensor> {
        let e = self.spec.step_embed_dim;
        let v: Vec<f32> = timesteps
            .iter()
            .flat_map(|&t| sinusoidal_embedding(t, e))
            .collect();
        Ok(Tensor::from_vec(
            v,
            (timesteps.len(), e),
            &candle_core::Device::Cpu,
        )?)
    }

    /// `sample (B, T, Da)`, one timestep per element, `global_cond (B, G)` → ε̂ `(B, T, Da)`.
    pub fn forward(
        &self,
        sample: &Tensor,
        timesteps: &[u32],
        global_cond: &Tensor,
    ) -> Result<Tensor> {
        let temb = self.step_features(timesteps)?;
        let temb = self.step2.forward(&mish(&self.step1.forward(&temb)?)?)?;
        let cond = Tensor::cat(&[&temb, &global_cond.to_dtype(DType::F32)?], 1)?;
        let mut x = sample.transpose(1, 2)?.contiguous()?;
        let mut skips = Vec::with_capacity(self.down.len());
        for (r0, r1, resample) in &self.down {
            x = r1.forward(&r0.forward(&x, &cond)?, &cond)?;
            skips.push(x.clone());
            if let Some(d) = resample {
                x = d.forward(&x)?;
            }
        }
        for m in &self.mid {
            x = m.forward(&x, &cond)?;
        }
        for (r0, r1, upsample) in &self.up {
            let skip = skips.pop().expect("one skip per down level");
            x = Tensor::cat(&[&x, &skip], 1)?;
            x = r1.forward(&r0.forward(&x, &cond)?, &cond)?;
            x = upsample.forward(&x)?;
        }
        let y = self.final_conv.forward(&self.final_block.forward(&x)?)?;
        Ok(y.transpose(1, 2)?.contiguous()?)
    }
}

//! diffusion_policy's `ConditionalUnet1D` with FiLM (`cond_predict_scale=True`), and its quirks:
//! both up stages upsample, the first skip (`h0`) is never used, skips are concatenated as
//! `(x, skip)`, and `final_conv` uses 8 groups.
//!
//! Each block's FiLM projection is `Linear(Mish(cat(temb, g)))`, and Mish is elementwise, so it
//! splits into `W_t·Mish(temb) + (W_g·Mish(g) + b)`. The second half depends only on the global
//! condition: [`UNet1D::prepare`] computes it once per inference and every denoising step reuses
//! it (an exact optimisation; only the summation order differs).

use candle_core::{Module, Tensor};
use candle_nn::Linear;

use crate::error::{ModelError, Result};
use crate::nn::kernels::norm::{Activation, FusedGroupNorm};
use crate::nn::layers::conv1d::{GemmConv1d as Conv1d, GemmConvTranspose1d};
use crate::nn::layers::{conv_transpose1d, conv1d, group_norm, linear_sized, mish};
use crate::weights::Scope;

/// The U-Net's shape.
#[derive(Debug, Clone, PartialEq)]
pub struct UNetSpec {
    /// Action dimension (7 for the UR5e: 6 joints and the gripper).
    pub input_dim: usize,
    /// Width of the global condition.
    pub global_cond_dim: usize,
    /// Channels per level (`[256, 512, 1024]` for the paper).
    pub down_dims: Vec<usize>,
    /// Convolution kernel (5).
    pub kernel_size: usize,
    /// GroupNorm groups (8).
    pub n_groups: usize,
    /// Width of the diffusion step embedding (128).
    pub step_embed_dim: usize,
}

impl UNetSpec {
    /// Width of the FiLM input: step embedding then global condition.
    pub fn cond_dim(&self) -> usize {
        self.step_embed_dim + self.global_cond_dim
    }
}

/// `Conv1d → GroupNorm → Mish`.
#[derive(Debug, Clone)]
struct Conv1dBlock {
    conv: Conv1d,
    /// GroupNorm and Mish, fused.
    norm: FusedGroupNorm,
}

impl Conv1dBlock {
    fn load(s: &Scope, input: usize, out: usize, k: usize, groups: usize) -> Result<Self> {
        Ok(Self {
            conv: conv1d(&s.pp("block.0"), input, out, k, 1, k / 2)?,
            norm: group_norm(&s.pp("block.1"), out, groups, Activation::Mish)?,
        })
    }

    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        self.norm.forward(&self.conv.forward(x)?)
    }

    fn use_bf16_weights(&mut self) -> candle_core::Result<()> {
        self.conv.use_bf16_weights()
    }
}

/// `ConditionalResidualBlock1D` with FiLM scale and bias.
#[derive(Debug, Clone)]
struct ResBlock {
    block0: Conv1dBlock,
    block1: Conv1dBlock,
    /// FiLM weight columns that multiply the step embedding: `(2·out, step_embed_dim)`.
    film_t: Tensor,
    /// FiLM weight columns that multiply the global condition, and the bias.
    film_g: Linear,
    residual: Option<Conv1d>,
    out: usize,
}

impl ResBlock {
    fn load(s: &Scope, input: usize, out: usize, spec: &UNetSpec) -> Result<Self> {
        let (k, g) = (spec.kernel_size, spec.n_groups);
        let w = s.get("cond_encoder.1.weight", &[2 * out, spec.cond_dim()])?;
        let b = s.get("cond_encoder.1.bias", &[2 * out])?;
        let film_t = w.narrow(1, 0, spec.step_embed_dim)?.contiguous()?;
        let film_g = w
            .narrow(1, spec.step_embed_dim, spec.global_cond_dim)?
            .contiguous()?;
        let residual = if input != out {
            Some(conv1d(&s.pp("residual_conv"), input, out, 1, 1, 0)?)
        } else {
            None
        };
        Ok(Self {
            block0: Conv1dBlock::load(&s.pp("blocks.0"), input, out, k, g)?,
            block1: Conv1dBlock::load(&s.pp("blocks.1"), out, out, k, g)?,
            film_t,
            film_g: Linear::new(film_g, Some(b)),
            residual,
            out,
        })
    }

    /// `x (B, in, L)`, `mish_temb (B, E)`, `film_const (B, 2·out)` → `(B, out, L)`.
    fn forward(
        &self,
        x: &Tensor,
        mish_temb: &Tensor,
        film_const: &Tensor,
    ) -> candle_core::Result<Tensor> {
        let h = self.block0.forward(x)?;
        let e = (mish_temb.matmul(&self.film_t.t()?)? + film_const)?;
        let b = e.dims()[0];
        let e = e.reshape((b, 2, self.out, 1))?;
        let scale = e.narrow(1, 0, 1)?.squeeze(1)?;
        let bias = e.narrow(1, 1, 1)?.squeeze(1)?;
        let h = h.broadcast_mul(&scale)?.broadcast_add(&bias)?;
        let h = self.block1.forward(&h)?;
        match &self.residual {
            Some(r) => h + r.forward(x)?,
            None => h + x,
        }
    }

    fn film_const(&self, mish_g: &Tensor) -> candle_core::Result<Tensor> {
        self.film_g.forward(mish_g)
    }

    fn use_bf16_weights(&mut self) -> candle_core::Result<()> {
        self.block0.use_bf16_weights()?;
        self.block1.use_bf16_weights()?;
        if let Some(r) = &mut self.residual {
            r.use_bf16_weights()?;
        }
        Ok(())
    }
}

/// One down or up level: two residual blocks and an optional resampling convolution.
#[derive(Debug, Clone)]
struct Level<R> {
    res: [ResBlock; 2],
    resample: Option<R>,
}

/// The conditional U-Net.
#[derive(Debug, Clone)]
pub struct UNet1D {
    spec: UNetSpec,
    step_lin1: Linear,
    step_lin2: Linear,
    down: Vec<Level<Conv1d>>,
    mid: [ResBlock; 2],
    up: Vec<Level<GemmConvTranspose1d>>,
    final_block: Conv1dBlock,
    final_conv: Conv1d,
}

/// The part of the FiLM projections that depends only on the global condition, computed once
/// per inference by [`UNet1D::prepare`].
#[derive(Debug, Clone)]
pub struct PreparedCondition {
    down: Vec<[Tensor; 2]>,
    mid: [Tensor; 2],
    up: Vec<[Tensor; 2]>,
}

impl UNet1D {
    /// Opt-in reduced precision: every 1-D convolution of the residual blocks, the
    /// resampling and the final block multiplies with bf16-rounded weights (the FiLM
    /// projections and the step MLP stay f32). An
    /// approximation: `bench policy` measures how far its actions move.
    pub fn use_bf16_weights(&mut self) -> candle_core::Result<()> {
        for level in &mut self.down {
            for r in &mut level.res {
                r.use_bf16_weights()?;
            }
            if let Some(c) = &mut level.resample {
                c.use_bf16_weights()?;
            }
        }
        for r in &mut self.mid {
            r.use_bf16_weights()?;
        }
        for level in &mut self.up {
            for r in &mut level.res {
                r.use_bf16_weights()?;
            }
            if let Some(u) = &mut level.resample {
                u.use_bf16_weights();
            }
        }
        self.final_block.use_bf16_weights()?;
        self.final_conv.use_bf16_weights()
    }

    /// Loads the U-Net under `s` (`model` in RoboManipBaselines checkpoints).
    pub fn load(s: &Scope, spec: UNetSpec) -> Result<Self> {
        if spec.down_dims.len() < 2 {
            return Err(ModelError::Metadata {
                source_name: s.source_name().to_string(),
                what: format!("down_dims {:?} needs at least two levels", spec.down_dims),
            });
        }
        let e = spec.step_embed_dim;
        let step_lin1 = linear_sized(&s.pp("diffusion_step_encoder.1"), e, 4 * e)?;
        let step_lin2 = linear_sized(&s.pp("diffusion_step_encoder.3"), 4 * e, e)?;
        let mut all = vec![spec.input_dim];
        all.extend_from_slice(&spec.down_dims);
        let levels = spec.down_dims.len();
        let mut down = Vec::with_capacity(levels);
        for i in 0..levels {
            let (din, dout) = (all[i], all[i + 1]);
            let ls = s.pp(format!("down_modules.{i}"));
            let last = i == levels - 1;
            down.push(Level {
                res: [
                    ResBlock::load(&ls.pp("0"), din, dout, &spec)?,
                    ResBlock::load(&ls.pp("1"), dout, dout, &spec)?,
                ],
                resample: if last {
                    None
                } else {
                    Some(conv1d(&ls.pp("2.conv"), dout, dout, 3, 2, 1)?)
                },
            });
        }
        let mid_dim = *spec.down_dims.last().expect("checked");
        let mid = [
            ResBlock::load(&s.pp("mid_modules.0"), mid_dim, mid_dim, &spec)?,
            ResBlock::load(&s.pp("mid_modules.1"), mid_dim, mid_dim, &spec)?,
        ];
        let mut up = Vec::with_capacity(levels - 1);
        // reversed(in_out[1:]): (dim_in, dim_out) from the deepest level up.
        for (i, lvl) in (1..levels).rev().enumerate() {
            let (din, dout) = (all[lvl], all[lvl + 1]);
            let ls = s.pp(format!("up_modules.{i}"));
            up.push(Level {
                res: [
                    ResBlock::load(&ls.pp("0"), dout * 2, din, &spec)?,
                    ResBlock::load(&ls.pp("1"), din, din, &spec)?,
                ],
                // The reference's `is_last` is never true here: every up level upsamples.
                resample: Some(conv_transpose1d(&ls.pp("2.conv"), din)?),
            });
        }
        let d0 = spec.down_dims[0];
        let final_block = Conv1dBlock::load(&s.pp("final_conv.0"), d0, d0, spec.kernel_size, 8)?;
        let final_conv = conv1d(&s.pp("final_conv.1"), d0, spec.input_dim, 1, 1, 0)?;
        Ok(Self {
            spec,
            step_lin1,
            step_lin2,
            down,
            mid,
            up,
            final_block,
            final_conv,
        })
    }

    /// The shape this U-Net was built with.
    pub fn spec(&self) -> &UNetSpec {
        &self.spec
    }

    /// Computes the global-condition half of every FiLM projection. `global_cond`: `(B, G)`.
    pub fn prepare(&self, global_cond: &Tensor) -> candle_core::Result<PreparedCondition> {
        let mg = mish(global_cond)?;
        let pair = |r: &[ResBlock; 2]| -> candle_core::Result<[Tensor; 2]> {
            Ok([r[0].film_const(&mg)?, r[1].film_const(&mg)?])
        };
        Ok(PreparedCondition {
            down: self
                .down
                .iter()
                .map(|l| pair(&l.res))
                .collect::<candle_core::Result<_>>()?,
            mid: pair(&self.mid)?,
            up: self
                .up
                .iter()
                .map(|l| pair(&l.res))
                .collect::<candle_core::Result<_>>()?,
        })
    }

    /// The diffusion step encoder's output for timestep `t`, `(B, E)`.
    pub fn step_embedding(&self, t: u32, batch: usize) -> candle_core::Result<Tensor> {
        let pe = sinusoidal_embedding(t, self.spec.step_embed_dim);
        let pe = Tensor::from_vec(pe, (1, self.spec.step_embed_dim), &candle_core::Device::Cpu)?
            .repeat((batch, 1))?;
        self.step_lin2
            .forward(&mish(&self.step_lin1.forward(&pe)?)?)
    }

    /// ε prediction for `x (B, horizon, input_dim)` at timestep `t` (on the compute pool, see
    /// [`crate::pool::on_pool`]).
    pub fn forward(
        &self,
        x: &Tensor,
        t: u32,
        cond: &PreparedCondition,
    ) -> candle_core::Result<Tensor> {
        crate::pool::on_pool(|| {
            let b = x.dims()[0];
            let temb = self.step_embedding(t, b)?;
            let mt = mish(&temb)?;
            let mut x = x.transpose(1, 2)?.contiguous()?;
            let mut skips = Vec::with_capacity(self.down.len());
            for (lvl, c) in self.down.iter().zip(&cond.down) {
                x = lvl.res[0].forward(&x, &mt, &c[0])?;
                x = lvl.res[1].forward(&x, &mt, &c[1])?;
                skips.push(x.clone());
                if let Some(d) = &lvl.resample {
                    x = d.forward(&x)?;
                }
            }
            x = self.mid[0].forward(&x, &mt, &cond.mid[0])?;
            x = self.mid[1].forward(&x, &mt, &cond.mid[1])?;
            for (lvl, c) in self.up.iter().zip(&cond.up) {
                let skip = skips.pop().expect("one skip per down level");
                x = Tensor::cat(&[&x, &skip], 1)?;
                x = lvl.res[0].forward(&x, &mt, &c[0])?;
                x = lvl.res[1].forward(&x, &mt, &c[1])?;
                if let Some(u) = &lvl.resample {
                    x = u.forward(&x)?;
                }
            }
            let x = self.final_conv.forward(&self.final_block.forward(&x)?)?;
            x.transpose(1, 2)?.contiguous()
        })
    }

    /// Number of parameters (for reports).
    pub fn parameter_count(&self) -> usize {
        fn lin(l: &Linear) -> usize {
            l.weight().elem_count() + l.bias().map_or(0, |b| b.elem_count())
        }
        fn conv(c: &Conv1d) -> usize {
            c.parameter_count()
        }
        fn block(b: &Conv1dBlock) -> usize {
            conv(&b.conv) + 2 * b.norm_channels()
        }
        fn res(r: &ResBlock) -> usize {
            block(&r.block0)
                + block(&r.block1)
                + r.film_t.elem_count()
                + lin(&r.film_g)
                + r.residual.as_ref().map_or(0, conv)
        }
        let mut n = lin(&self.step_lin1) + lin(&self.step_lin2);
        for l in &self.down {
            n += res(&l.res[0]) + res(&l.res[1]) + l.resample.as_ref().map_or(0, conv);
        }
        n += res(&self.mid[0]) + res(&self.mid[1]);
        for l in &self.up {
            n += res(&l.res[0]) + res(&l.res[1]);
            if let Some(u) = &l.resample {
                n += u.parameter_count();
            }
        }
        n + block(&self.final_block) + conv(&self.final_conv)
    }
}

impl Conv1dBlock {
    fn norm_channels(&self) -> usize {
        self.conv.dims().0
    }
}

/// `SinusoidalPosEmb(dim)` of the integer timestep `t`, in f32 as PyTorch computes it:
/// `freq_i = exp(i·(−ln(10000)/(half−1)))`, then `[sin(t·freq), cos(t·freq)]`.
pub fn sinusoidal_embedding(t: u32, dim: usize) -> Vec<f32> {
    let half = dim / 2;
    let c = -((10000f64).ln() / (half as f64 - 1.0)) as f32;
    let t = t as f32;
    let mut out = vec![0f32; dim];
    for i in 0..half {
        let arg = t * (i as f32 * c).exp();
        out[i] = arg.sin();
        out[half + i] = arg.cos();
    }
    out
}

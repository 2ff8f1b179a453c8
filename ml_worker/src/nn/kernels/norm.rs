//! A fused GroupNorm (+ activation) kernel for contiguous f32 CPU tensors: two passes over the
//! data instead of candle's chain of about ten elementwise and reduction ops, each of which
//! allocates and walks the whole feature map. Exact up to summation order (statistics in f64).

use candle_core::{CpuStorage, CustomOp1, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

use super::contiguous_f32;

/// The activation applied after the affine normalisation.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Activation {
    /// None.
    Identity,
    /// `max(x, 0)`.
    Relu,
    /// `x·tanh(softplus(x))`.
    Mish,
}

/// GroupNorm over `(B, C, …)` with per-channel weight and bias, then an activation.
#[derive(Debug, Clone)]
pub struct FusedGroupNorm {
    weight: Vec<f32>,
    bias: Vec<f32>,
    groups: usize,
    eps: f64,
    act: Activation,
}

impl FusedGroupNorm {
    /// From the layer's affine parameters (`(C,)` tensors).
    pub fn new(
        weight: &Tensor,
        bias: &Tensor,
        groups: usize,
        eps: f64,
        act: Activation,
    ) -> Result<Self> {
        Ok(Self {
            weight: weight.to_vec1::<f32>()?,
            bias: bias.to_vec1::<f32>()?,
            groups,
            eps,
            act,
        })
    }

    /// Applies the kernel.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        x.apply_op1_no_bwd(self)
    }
}

/// Mish, `x·tanh(softplus(x))`, through one exponential instead of three transcendental
/// functions (they were a sixth of a U-Net step): with `e = eˣ`, `tanh(ln(1 + e)) =
/// ((1 + e)² − 1)/((1 + e)² + 1) = n/(n + 2)` for `n = e·(e + 2)`. Above 20 it is `x` to f32
/// precision (and `e` would overflow past 88).
#[inline]
pub fn mish(x: f32) -> f32 {
    if x > 20.0 {
        return x;
    }
    let e = x.exp();
    let n = e * (e + 2.0);
    x * (n / (n + 2.0))
}

/// `dst = act(src · scale + shift)`, the last pass of both normalisations.
#[inline]
fn affine_then(act: Activation, src: &[f32], dst: &mut [f32], scale: f32, shift: f32) {
    match act {
        Activation::Identity => {
            for (d, s) in dst.iter_mut().zip(src) {
                *d = s * scale + shift;
            }
        }
        Activation::Relu => {
            for (d, s) in dst.iter_mut().zip(src) {
                *d = (s * scale + shift).max(0.0);
            }
        }
        Activation::Mish => {
            for (d, s) in dst.iter_mut().zip(src) {
                *d = mish(s * scale + shift);
            }
        }
    }
}

/// Runs `f` on each `(index, (input run, output run))` of `len` values: on rayon's pool when the
/// tensor is large enough to pay for the hand-off.
fn for_each_run<F>(x: &[f32], out: &mut [f32], len: usize, f: F)
where
    F: Fn((usize, (&[f32], &mut [f32]))) + Send + Sync,
{
    if x.len() >= PARALLEL_GROUP_NORM {
        x.par_chunks(len)
            .zip(out.par_chunks_mut(len))
            .enumerate()
            .for_each(f);
    } else {
        x.chunks(len)
            .zip(out.chunks_mut(len))
            .enumerate()
            .for_each(f);
    }
}

/// Tensors at least this large are normalised group by group on rayon's pool (below it the
/// hand-off costs more than it saves).
const PARALLEL_GROUP_NORM: usize = 16 * 1024;

impl CustomOp1 for FusedGroupNorm {
    fn name(&self) -> &'static str {
        "fused-group-norm"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = contiguous_f32(storage, layout, "fused group norm")?;
        let dims = layout.shape().dims();
        if dims.len() < 3 {
            candle_core::bail!("fused group norm: rank ≥ 3 needed, got {dims:?}");
        }
        let c = dims[1];
        if c != self.weight.len() || !c.is_multiple_of(self.groups) {
            candle_core::bail!(
                "fused group norm: {c} channels for {} weights in {} groups",
                self.weight.len(),
                self.groups
            );
        }
        let spatial: usize = dims[2..].iter().product();
        let cpg = c / self.groups;
        let group_len = cpg * spatial;
        let mut out = vec![0f32; x.len()];
        // Groups are contiguous: group (bi, g) is the `bi · groups + g`-th run of group_len.
        let norm = |(i, (xs, dst)): (usize, (&[f32], &mut [f32]))| {
            let g = i % self.groups;
            let mean = xs.iter().map(|v| *v as f64).sum::<f64>() / group_len as f64;
            let var = xs
                .iter()
                .map(|v| {
                    let d = *v as f64 - mean;
                    d * d
                })
                .sum::<f64>()
                / group_len as f64;
            let inv = (1.0 / (var + self.eps).sqrt()) as f32;
            let mean = mean as f32;
            for ci in 0..cpg {
                let ch = g * cpg + ci;
                let scale = self.weight[ch] * inv;
                let shift = self.bias[ch] - mean * scale;
                let src = &xs[ci * spatial..(ci + 1) * spatial];
                let dst = &mut dst[ci * spatial..(ci + 1) * spatial];
                affine_then(self.act, src, dst, scale, shift);
            }
        };
        for_each_run(x, &mut out, group_len, norm);
        Ok((CpuStorage::F32(out), layout.shape().clone()))
    }
}

/// BatchNorm in eval mode (+ activation) as one pass: per channel `y = x·α + β` with
/// `α = (1 / √(var + ε))·w` and `β = b − mean·α`, as PyTorch's CPU inference kernel computes it,
/// instead of candle's four broadcast ops and a ReLU, each allocating a whole feature map.
#[derive(Debug, Clone)]
pub struct FusedBatchNorm {
    alpha: Vec<f32>,
    beta: Vec<f32>,
    act: Activation,
}

impl FusedBatchNorm {
    /// From the layer's running statistics and affine parameters (`(C,)` tensors).
    pub fn new(
        mean: &Tensor,
        var: &Tensor,
        weight: &Tensor,
        bias: &Tensor,
        eps: f64,
        act: Activation,
    ) -> Result<Self> {
        let (m, v) = (mean.to_vec1::<f32>()?, var.to_vec1::<f32>()?);
        let (w, b) = (weight.to_vec1::<f32>()?, bias.to_vec1::<f32>()?);
        let alpha: Vec<f32> = w
            .iter()
            .zip(&v)
            .map(|(w, v)| (1.0 / (v + eps as f32).sqrt()) * w)
            .collect();
        let beta = b
            .iter()
            .zip(&m)
            .zip(&alpha)
            .map(|((b, m), a)| b - m * a)
            .collect();
        Ok(Self { alpha, beta, act })
    }

    /// Applies the kernel.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        x.apply_op1_no_bwd(self)
    }

    /// The folded per-channel `(α, β)`, for a convolution to apply in its epilogue.
    pub fn folded(&self) -> (&[f32], &[f32]) {
        (&self.alpha, &self.beta)
    }
}

impl CustomOp1 for FusedBatchNorm {
    fn name(&self) -> &'static str {
        "fused-batch-norm"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = contiguous_f32(storage, layout, "fused batch norm")?;
        let dims = layout.shape().dims();
        if dims.len() < 2 || dims[1] != self.alpha.len() {
            candle_core::bail!(
                "fused batch norm: (B, {}, …) input needed, got {dims:?}",
                self.alpha.len()
            );
        }
        let c = dims[1];
        let spatial: usize = dims[2..].iter().product::<usize>().max(1);
        let mut out = vec![0f32; x.len()];
        let apply = |(i, (src, dst)): (usize, (&[f32], &mut [f32]))| {
            affine_then(self.act, src, dst, self.alpha[i % c], self.beta[i % c]);
        };
        for_each_run(x, &mut out, spatial, apply);
        Ok((CpuStorage::F32(out), layout.shape().clone()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn one_exponential_mish_is_the_three_function_one_to_rounding() {
        let mut worst: f64 = 0.0;
        for i in -40_000..=40_000 {
            let x = i as f32 * 1e-3;
            let xd = x as f64;
            let want = xd * (xd.max(0.0) + (-xd.abs()).exp().ln_1p()).tanh();
            let got = mish(x) as f64;
            worst = worst.max((got - want).abs() / want.abs().max(1e-30).max(1e-6));
        }
        assert!(worst < 4e-7, "relative error {worst}");
        assert_eq!(mish(100.0), 100.0);
        assert_eq!(mish(f32::MAX), f32::MAX);
        assert!(mish(-100.0).abs() < 1e-30);
    }
}

//! A fused GroupNorm (+ activation) kernel for contiguous f32 CPU tensors: two passes over the
//! data instead of candle's chain of about ten elementwise and reduction ops, each of which
//! allocates and walks the whole feature map. Exact up to summation order (statistics in f64).

use candle_core::{CpuStorage, CustomOp1, Layout, Result, Shape, Tensor};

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

/// The values of a contiguous f32 CPU tensor (the kernels here take no other).
fn contiguous_f32<'a>(storage: &'a CpuStorage, layout: &Layout, op: &str) -> Result<&'a [f32]> {
    let CpuStorage::F32(data) = storage else {
        candle_core::bail!("{op}: f32 input needed");
    };
    let (start, end) = layout
        .contiguous_offsets()
        .ok_or_else(|| candle_core::Error::Msg(format!("{op}: contiguous input needed")))?;
    Ok(&data[start..end])
}

#[inline]
fn mish(x: f32) -> f32 {
    let sp = x.max(0.0) + (-x.abs()).exp().ln_1p();
    x * sp.tanh()
}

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
        let (b, c) = (dims[0], dims[1]);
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
        for bi in 0..b {
            for g in 0..self.groups {
                let off = (bi * c + g * cpg) * spatial;
                let xs = &x[off..off + group_len];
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
                    let o = off + ci * spatial;
                    let src = &x[o..o + spatial];
                    let dst = &mut out[o..o + spatial];
                    match self.act {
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
            }
        }
        Ok((CpuStorage::F32(out), layout.shape().clone()))
    }
}

/// Unfolds `(1, C, H, W)` into the `(C·k·k, Ho·Wo)` patch matrix of a k×k convolution with
/// `stride` and zero `padding`, so the convolution is one matrix product with the
/// `(C_out, C·k·k)` kernel: a single large GEMM instead of candle's tiled per-patch products,
/// which is what small feature maps at batch 1 need.
#[derive(Debug, Clone, Copy)]
pub struct Im2Col {
    /// Kernel size.
    pub k: usize,
    /// Stride.
    pub stride: usize,
    /// Zero padding.
    pub padding: usize,
}

impl Im2Col {
    /// Output size for an `h`×`w` input.
    pub fn out_hw(&self, h: usize, w: usize) -> (usize, usize) {
        (
            (h + 2 * self.padding - self.k) / self.stride + 1,
            (w + 2 * self.padding - self.k) / self.stride + 1,
        )
    }
}

impl CustomOp1 for Im2Col {
    fn name(&self) -> &'static str {
        "im2col-2d"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = contiguous_f32(storage, layout, "im2col")?;
        let &[b, c, h, w] = layout.shape().dims() else {
            candle_core::bail!("im2col: (1, C, H, W) input needed");
        };
        if b != 1 {
            candle_core::bail!("im2col: batch 1 only, got {b}");
        }
        let (k, s, p) = (self.k, self.stride, self.padding);
        let (ho, wo) = self.out_hw(h, w);
        let cols = ho * wo;
        let mut out = vec![0f32; c * k * k * cols];
        for ci in 0..c {
            let plane = &x[ci * h * w..(ci + 1) * h * w];
            for ky in 0..k {
                for kx in 0..k {
                    let row = (ci * k + ky) * k + kx;
                    let dst = &mut out[row * cols..(row + 1) * cols];
                    for oy in 0..ho {
                        let iy = (oy * s + ky) as isize - p as isize;
                        if iy < 0 || iy >= h as isize {
                            continue;
                        }
                        let src = &plane[iy as usize * w..(iy as usize + 1) * w];
                        let d = &mut dst[oy * wo..(oy + 1) * wo];
                        for (ox, dv) in d.iter_mut().enumerate() {
                            let ix = (ox * s + kx) as isize - p as isize;
                            if ix >= 0 && ix < w as isize {
                                *dv = src[ix as usize];
                            }
                        }
                    }
                }
            }
        }
        Ok((CpuStorage::F32(out), Shape::from((c * k * k, cols))))
    }
}

/// A bias-free 2-D convolution as im2col + one GEMM (batch 1), the batch > 1 case falling back
/// to candle's convolution.
#[derive(Debug, Clone)]
pub struct GemmConv2d {
    kernel: Tensor,
    fallback: candle_nn::Conv2d,
    unfold: Im2Col,
    c_out: usize,
}

impl GemmConv2d {
    /// From a `(C_out, C_in, k, k)` kernel.
    pub fn new(weight: Tensor, stride: usize, padding: usize) -> Result<Self> {
        let (c_out, c_in, k, _) = weight.dims4()?;
        let kernel = weight.reshape((c_out, c_in * k * k))?.contiguous()?;
        let fallback = candle_nn::Conv2d::new(
            weight,
            None,
            candle_nn::Conv2dConfig {
                padding,
                stride,
                ..Default::default()
            },
        );
        Ok(Self {
            kernel,
            fallback,
            unfold: Im2Col { k, stride, padding },
            c_out,
        })
    }

    /// `(B, C_in, H, W)` → `(B, C_out, Ho, Wo)`.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let (b, _, h, w) = x.dims4()?;
        if b != 1 {
            return candle_nn::Module::forward(&self.fallback, x);
        }
        let (ho, wo) = self.unfold.out_hw(h, w);
        let cols = if self.unfold.k == 1 && self.unfold.stride == 1 && self.unfold.padding == 0 {
            x.reshape((x.dims()[1], h * w))?
        } else {
            x.contiguous()?.apply_op1_no_bwd(&self.unfold)?
        };
        self.kernel.matmul(&cols)?.reshape((1, self.c_out, ho, wo))
    }
}

/// Unfolds `(1, C, L)` into the `(C·k, Lo)` patch matrix of a 1-D convolution.
#[derive(Debug, Clone, Copy)]
struct Im2Col1d {
    k: usize,
    stride: usize,
    padding: usize,
}

impl Im2Col1d {
    fn out_len(&self, l: usize) -> usize {
        (l + 2 * self.padding - self.k) / self.stride + 1
    }
}

impl CustomOp1 for Im2Col1d {
    fn name(&self) -> &'static str {
        "im2col-1d"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = contiguous_f32(storage, layout, "im2col-1d")?;
        let &[b, c, l] = layout.shape().dims() else {
            candle_core::bail!("im2col-1d: (1, C, L) input needed");
        };
        if b != 1 {
            candle_core::bail!("im2col-1d: batch 1 only, got {b}");
        }
        let lo = self.out_len(l);
        let mut out = vec![0f32; c * self.k * lo];
        for ci in 0..c {
            let src = &x[ci * l..(ci + 1) * l];
            for kk in 0..self.k {
                let dst = &mut out[(ci * self.k + kk) * lo..(ci * self.k + kk + 1) * lo];
                for (o, d) in dst.iter_mut().enumerate() {
                    let i = (o * self.stride + kk) as isize - self.padding as isize;
                    if i >= 0 && i < l as isize {
                        *d = src[i as usize];
                    }
                }
            }
        }
        Ok((CpuStorage::F32(out), Shape::from((c * self.k, lo))))
    }
}

/// A 1-D convolution with bias as im2col + one GEMM against the kernel reshaped once at load
/// (batch 1; other batch sizes use candle's convolution). At batch 1 the U-Net is bound by
/// reading its weights, so each weight is streamed exactly once per call.
#[derive(Debug, Clone)]
pub struct GemmConv1d {
    kernel: Tensor,
    /// The kernel in bf16 when the opt-in reduced precision is on (batch 1 only).
    kernel_bf16: Option<crate::nn::bf16::Bf16MatMul>,
    bias: Tensor,
    fallback: candle_nn::Conv1d,
    unfold: Im2Col1d,
    c_out: usize,
}

impl GemmConv1d {
    /// From a `(C_out, C_in, k)` kernel and a `(C_out,)` bias.
    pub fn new(weight: Tensor, bias: Tensor, stride: usize, padding: usize) -> Result<Self> {
        let (c_out, c_in, k) = weight.dims3()?;
        let kernel = weight.reshape((c_out, c_in * k))?.contiguous()?;
        let fallback = candle_nn::Conv1d::new(
            weight,
            Some(bias.clone()),
            candle_nn::Conv1dConfig {
                padding,
                stride,
                ..Default::default()
            },
        );
        Ok(Self {
            kernel,
            kernel_bf16: None,
            bias: bias.reshape((c_out, 1))?,
            fallback,
            unfold: Im2Col1d { k, stride, padding },
            c_out,
        })
    }

    /// The kernel as stored, `(C_out, C_in, k)`.
    pub fn weight(&self) -> &Tensor {
        self.fallback.weight()
    }

    /// From now on multiplies (at batch 1) with the kernel rounded to bf16: half the weight
    /// traffic, an approximation (see [`crate::nn::bf16`]).
    pub fn use_bf16_weights(&mut self) -> Result<()> {
        let (rows, cols) = self.kernel.dims2()?;
        let values = self.kernel.flatten_all()?.to_vec1::<f32>()?;
        self.kernel_bf16 = Some(crate::nn::bf16::Bf16MatMul(
            crate::nn::bf16::Bf16Matrix::from_f32(&values, rows, cols),
        ));
        Ok(())
    }

    /// `(B, C_in, L)` → `(B, C_out, Lo)`.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let (b, c, l) = x.dims3()?;
        if b != 1 {
            return candle_nn::Module::forward(&self.fallback, x);
        }
        let lo = self.unfold.out_len(l);
        let cols = if self.unfold.k == 1 && self.unfold.stride == 1 && self.unfold.padding == 0 {
            x.reshape((c, l))?
        } else {
            x.contiguous()?.apply_op1_no_bwd(&self.unfold)?
        };
        let product = match &self.kernel_bf16 {
            Some(op) => cols.contiguous()?.apply_op1_no_bwd(op)?,
            None => self.kernel.matmul(&cols)?,
        };
        product
            .broadcast_add(&self.bias)?
            .reshape((1, self.c_out, lo))
    }
}

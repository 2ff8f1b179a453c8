//! 1-D convolutions (and the transposed one of the U-Net's up path) as one patch unfold and one
//! matrix product, instead of candle's direct loops.

use candle_core::{CpuStorage, CustomOp1, Layout, Result, Shape, Tensor};

use crate::nn::kernels::contiguous_f32;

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

/// A 1-D convolution with bias as im2col + one product against the kernel packed once at load
/// ([`crate::nn::kernels::packed`]). At the U-Net's batch of 1 it is bound by reading its weights, so the
/// kernel is held only packed and each weight is streamed exactly once per sample.
#[derive(Debug, Clone)]
pub struct GemmConv1d {
    kernel: crate::nn::kernels::packed::PackedMatMul,
    bias: Tensor,
    unfold: Im2Col1d,
    dims: (usize, usize, usize),
}

impl GemmConv1d {
    /// From a `(C_out, C_in, k)` kernel and a `(C_out,)` bias.
    pub fn new(weight: Tensor, bias: Tensor, stride: usize, padding: usize) -> Result<Self> {
        let (c_out, c_in, k) = weight.dims3()?;
        let values = weight.flatten_all()?.to_vec1::<f32>()?;
        Ok(Self {
            kernel: crate::nn::kernels::packed::PackedMatMul(
                crate::nn::kernels::packed::PackedMatrix::from_f32(&values, c_out, c_in * k),
            ),
            bias: bias.reshape((c_out, 1))?,
            unfold: Im2Col1d { k, stride, padding },
            dims: (c_out, c_in, k),
        })
    }

    /// The kernel's shape, `(C_out, C_in, k)`.
    pub fn dims(&self) -> (usize, usize, usize) {
        self.dims
    }

    /// Parameters: kernel and bias.
    pub fn parameter_count(&self) -> usize {
        let (o, i, k) = self.dims;
        o * i * k + o
    }

    /// From now on multiplies with the kernel rounded to bf16: half the weight traffic, an
    /// approximation (see [`crate::nn::kernels::packed`]).
    pub fn use_bf16_weights(&mut self) -> Result<()> {
        self.kernel.0 = self.kernel.0.to_bf16();
        Ok(())
    }

    /// `(B, C_in, L)` → `(B, C_out, Lo)`, one sample at a time.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let (b, c, l) = x.dims3()?;
        let lo = self.unfold.out_len(l);
        let mut outs = Vec::with_capacity(b);
        for s in 0..b {
            let xs = x.get(s)?;
            let cols = if self.unfold.k == 1 && self.unfold.stride == 1 && self.unfold.padding == 0
            {
                xs.reshape((c, l))?
            } else {
                xs.contiguous()?
                    .reshape((1, c, l))?
                    .apply_op1_no_bwd(&self.unfold)?
            };
            outs.push(
                cols.contiguous()?
                    .apply_op1_no_bwd(&self.kernel)?
                    .broadcast_add(&self.bias)?,
            );
        }
        Tensor::stack(&outs, 0)?.reshape((b, self.dims.0, lo))
    }
}

/// A 1-D transposed convolution with bias (the U-Net's `Upsample1d`) as one product against the
/// kernel packed once at load, then an overlap-add: `Y (C_out·k × L) = Wᵀ · X (C_in × L)`,
/// `out[o, l·stride + j − padding] += Y[o·k + j, l]`. candle's own transposed convolution took
/// 4.5 ms of each 23 ms U-Net step at the paper's size.
#[derive(Debug, Clone)]
pub struct GemmConvTranspose1d {
    kernel: crate::nn::kernels::packed::PackedMatMul,
    bias: Vec<f32>,
    c_in: usize,
    c_out: usize,
    k: usize,
    stride: usize,
    padding: usize,
}

impl GemmConvTranspose1d {
    /// From PyTorch's `(C_in, C_out, k)` kernel and a `(C_out,)` bias.
    pub fn new(weight: Tensor, bias: Tensor, stride: usize, padding: usize) -> Result<Self> {
        let (c_in, c_out, k) = weight.dims3()?;
        let w = weight.flatten_all()?.to_vec1::<f32>()?;
        // Row o·k + j of Wᵀ holds weight[·, o, j].
        let mut wt = vec![0f32; c_out * k * c_in];
        for ci in 0..c_in {
            for o in 0..c_out {
                for j in 0..k {
                    wt[(o * k + j) * c_in + ci] = w[(ci * c_out + o) * k + j];
                }
            }
        }
        Ok(Self {
            kernel: crate::nn::kernels::packed::PackedMatMul(
                crate::nn::kernels::packed::PackedMatrix::from_f32(&wt, c_out * k, c_in),
            ),
            bias: bias.to_vec1::<f32>()?,
            c_in,
            c_out,
            k,
            stride,
            padding,
        })
    }

    /// Parameters: kernel and bias.
    pub fn parameter_count(&self) -> usize {
        self.c_in * self.c_out * self.k + self.c_out
    }

    /// From now on multiplies with the kernel rounded to bf16 (see [`crate::nn::kernels::packed`]).
    pub fn use_bf16_weights(&mut self) {
        self.kernel.0 = self.kernel.0.to_bf16();
    }

    /// `(B, C_in, L)` → `(B, C_out, (L − 1)·stride − 2·padding + k)`, one sample at a time.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let (b, c, l) = x.dims3()?;
        if c != self.c_in {
            candle_core::bail!(
                "transposed conv: {c} input channels for a {}-channel kernel",
                self.c_in
            );
        }
        let full = (l - 1) * self.stride + self.k;
        if full < 2 * self.padding + 1 {
            candle_core::bail!("transposed conv: input of length {l} is too short");
        }
        let lo = full - 2 * self.padding;
        let mut out = vec![0f32; b * self.c_out * lo];
        for s in 0..b {
            let xs = x.get(s)?.contiguous()?.flatten_all()?.to_vec1::<f32>()?;
            let y = self.kernel.0.matmul(&xs, l);
            let dst = &mut out[s * self.c_out * lo..(s + 1) * self.c_out * lo];
            for o in 0..self.c_out {
                let row = &mut dst[o * lo..(o + 1) * lo];
                row.fill(self.bias[o]);
                for j in 0..self.k {
                    let src = &y[(o * self.k + j) * l..(o * self.k + j + 1) * l];
                    for (i, v) in src.iter().enumerate() {
                        let p = i * self.stride + j;
                        if p >= self.padding && p - self.padding < lo {
                            row[p - self.padding] += v;
                        }
                    }
                }
            }
        }
        Tensor::from_vec(out, (b, self.c_out, lo), x.device())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::test_values::{max_abs_diff, values as vals};

    #[test]
    fn transposed_convolution_as_a_product_matches_candles() {
        let dev = candle_core::Device::Cpu;
        let (c_in, c_out, k, l) = (5, 3, 4, 6);
        let w = Tensor::from_vec(vals(c_in * c_out * k, 1), (c_in, c_out, k), &dev).unwrap();
        let b = Tensor::from_vec(vals(c_out, 2), c_out, &dev).unwrap();
        let x = Tensor::from_vec(vals(2 * c_in * l, 3), (2, c_in, l), &dev).unwrap();
        let ours = GemmConvTranspose1d::new(w.clone(), b.clone(), 2, 1)
            .unwrap()
            .forward(&x)
            .unwrap();
        let reference = x
            .conv_transpose1d(&w, 1, 0, 2, 1, 1)
            .unwrap()
            .broadcast_add(&b.reshape((1, c_out, 1)).unwrap())
            .unwrap();
        assert_eq!(ours.dims(), reference.dims());
        assert_eq!(ours.dims(), &[2, c_out, (l - 1) * 2 - 2 + k]);
        let d = max_abs_diff(&ours, &reference);
        assert!(d < 1e-5, "{d}");
    }
}

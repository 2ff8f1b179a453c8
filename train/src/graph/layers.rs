//! Differentiable layers, each a PyTorch module's computation with PyTorch's parameter names
//! and default initialisation (uniform in ±1/√fan_in).

use candle_core::{D, Tensor};
use rand::Rng;

use crate::error::Result;
use crate::params::{Init, Scope};

/// `nn.Linear`: `x Wᵀ + b` over the last dimension.
#[derive(Debug, Clone)]
pub struct Linear {
    w: Tensor,
    b: Option<Tensor>,
}

impl Linear {
    /// `weight (out, in)` and, with `bias`, `bias (out)` under `s`.
    pub fn new(s: &Scope, input: usize, out: usize, bias: bool) -> Result<Self> {
        let bound = 1.0 / (input as f64).sqrt();
        Ok(Self {
            w: s.var("weight", &[out, input], Init::Uniform(bound))?,
            b: if bias {
                Some(s.var("bias", &[out], Init::Uniform(bound))?)
            } else {
                None
            },
        })
    }

    /// Applies it to `(…, in)` (leading dimensions folded into one product, so the weight is
    /// never broadcast, which would copy it once per row block).
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let dims = x.dims().to_vec();
        let input = *dims.last().expect("at least one dimension");
        let rows: usize = dims[..dims.len() - 1].iter().product();
        let mut out_dims = dims.clone();
        *out_dims.last_mut().expect("at least one dimension") = self.w.dim(0)?;
        let y = x
            .reshape((rows, input))?
            .matmul(&self.w.t()?)?
            .reshape(out_dims)?;
        Ok(match &self.b {
            Some(b) => y.broadcast_add(b)?,
            None => y,
        })
    }
}

/// `nn.Conv2d` (no groups, no dilation).
#[derive(Debug, Clone)]
pub struct Conv2d {
    w: Tensor,
    b: Option<Tensor>,
    stride: usize,
    padding: usize,
}

impl Conv2d {
    /// `weight (out, in, k, k)` (and `bias (out)`) under `s`.
    pub fn new(
        s: &Scope,
        input: usize,
        out: usize,
        k: usize,
        stride: usize,
        padding: usize,
        bias: bool,
    ) -> Result<Self> {
        let bound = 1.0 / ((input * k * k) as f64).sqrt();
        Ok(Self {
            w: s.var("weight", &[out, input, k, k], Init::Uniform(bound))?,
            b: if bias {
                Some(s.var("bias", &[out], Init::Uniform(bound))?)
            } else {
                None
            },
            stride,
            padding,
        })
    }

    /// Applies it to `(B, in, H, W)`.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let y = conv2d_unfolded(x, &self.w, self.padding, self.stride)?;
        Ok(match &self.b {
            Some(b) => y.broadcast_add(&b.reshape((1, (), 1, 1))?)?,
            None => y,
        })
    }
}

/// `nn.Conv1d` (no groups, no dilation).
#[derive(Debug, Clone)]
pub struct Conv1d {
    w: Tensor,
    b: Tensor,
    stride: usize,
    padding: usize,
}

impl Conv1d {
    /// `weight (out, in, k)` and `bias (out)` under `s`.
    pub fn new(
        s: &Scope,
        input: usize,
        out: usize,
        k: usize,
        stride: usize,
        padding: usize,
    ) -> Result<Self> {
        let bound = 1.0 / ((input * k) as f64).sqrt();
        Ok(Self {
            w: s.var("weight", &[out, input, k], Init::Uniform(bound))?,
            b: s.var("bias", &[out], Init::Uniform(bound))?,
            stride,
            padding,
        })
    }

    /// Applies it to `(B, in, L)`.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let y = crate::graph::conv2d::conv1d(x, &self.w, self.stride, self.padding)?;
        Ok(y.broadcast_add(&self.b.reshape((1, (), 1))?)?)
    }
}

/// A 1-D convolution composed of candle's operations: the product of the kernel `(O, C, k)`
/// with the input's unfolded columns `(B, C·k, L')`. candle's own `conv1d` backward goes
/// through `conv_transpose1d`, whose output length underflows (a panic in checked builds) when
/// the padding exceeds the input length minus one, as at the U-Net's deepest level; narrow,
/// stack and matmul have exact backward passes. A stride is the stride-1 result sampled every
/// `stride` positions. Kept as the reference the fused [`crate::graph::conv2d::conv1d`] the
/// layers use is tested against.
pub fn conv1d_unfolded(x: &Tensor, w: &Tensor, padding: usize, stride: usize) -> Result<Tensor> {
    let (b, c, l) = x.dims3()?;
    let (o, _, k) = w.dims3()?;
    let xp = if padding > 0 {
        x.pad_with_zeros(2, padding, padding)?
    } else {
        x.clone()
    };
    let lo = l + 2 * padding + 1 - k;
    // Columns `(C·k, B·L')`: one plain product with the kernel, never broadcast over the batch
    // (a broadcast operand is copied once per batch element, forward and backward).
    let cols = if k == 1 {
        xp.transpose(0, 1)?.reshape((c, b * lo))?
    } else {
        let views = (0..k)
            .map(|j| xp.narrow(2, j, lo))
            .collect::<candle_core::Result<Vec<_>>>()?;
        Tensor::stack(&views, 2)?
            .permute((1, 2, 0, 3))?
            .reshape((c * k, b * lo))?
    };
    let y = w
        .reshape((o, c * k))?
        .matmul(&cols)?
        .reshape((o, b, lo))?
        .transpose(0, 1)?
        .contiguous()?;
    if stride == 1 {
        return Ok(y);
    }
    let out = (lo - 1) / stride + 1;
    let y = y.pad_with_zeros(2, 0, out * stride - lo)?;
    Ok(y.reshape((b, o, out, stride))?
        .narrow(3, 0, 1)?
        .squeeze(3)?)
}

/// candle's `conv2d`, with its backward's shape bug avoided: that backward derives the
/// transposed convolution's output padding from the height alone, which gives the input's
/// gradient the wrong width when `(H + 2p − k) mod stride` differs between the axes (a 3×4 map
/// at stride 2). The axis with the smaller remainder gets that many zero rows or columns
/// appended first: the output is unchanged (the floor in its size absorbs them, and no window
/// reaches them), and both axes then have the same output padding. Kept as the reference the
/// unfolded convolution is tested against.
pub fn conv2d_candle(x: &Tensor, w: &Tensor, padding: usize, stride: usize) -> Result<Tensor> {
    let (_, _, h, wd) = x.dims4()?;
    let k = w.dim(2)?;
    let rem = |n: usize| (n + 2 * padding - k) % stride;
    let (rh, rw) = (rem(h), rem(wd));
    let x = if rh < rw {
        x.pad_with_zeros(2, 0, rw - rh)?
    } else if rw < rh {
        x.pad_with_zeros(3, 0, rh - rw)?
    } else {
        x.clone()
    };
    Ok(x.conv2d(w, padding, stride, 1, 1)?)
}

/// A 2-D convolution as the input's columns `(B·Ho·Wo, k·k·C)` times the kernel, per chunk of
/// images, forward and backward in one operation ([`crate::graph::conv2d::conv2d`]).
/// candle's own `conv2d` backward is a naive transposed convolution, much slower, and mis-shapes
/// the input gradient of some strided convolutions ([`conv2d_candle`]).
pub fn conv2d_unfolded(x: &Tensor, w: &Tensor, padding: usize, stride: usize) -> Result<Tensor> {
    crate::graph::conv2d::conv2d(x, w, stride, padding)
}

/// `nn.ConvTranspose1d(c, c, 4, stride 2, padding 1)`, the U-Net's upsampling, which doubles
/// the length. candle has no backward for `conv_transpose1d`, so it is computed as what it
/// is: the input with a zero between neighbours, padded by `k − 1 − p = 2` on both sides, and an
/// ordinary convolution with the kernel's in/out axes swapped and its taps reversed.
#[derive(Debug, Clone)]
pub struct Upsample1d {
    /// PyTorch's layout `(in, out, 4)`.
    w: Tensor,
    b: Tensor,
}

impl Upsample1d {
    /// `weight (c, c, 4)` and `bias (c)` under `s`.
    pub fn new(s: &Scope, c: usize) -> Result<Self> {
        // PyTorch computes a transposed convolution's fan-in from weight.size(1) · k.
        let bound = 1.0 / ((c * 4) as f64).sqrt();
        Ok(Self {
            w: s.var("weight", &[c, c, 4], Init::Uniform(bound))?,
            b: s.var("bias", &[c], Init::Uniform(bound))?,
        })
    }

    /// `(B, c, L)` → `(B, c, 2L)`.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let (b, c, l) = x.dims3()?;
        let spread = Tensor::stack(&[x, &x.zeros_like()?], 3)?
            .reshape((b, c, 2 * l))?
            .narrow(2, 0, 2 * l - 1)?
            .pad_with_zeros(2, 2, 2)?;
        let taps = Tensor::new(&[3u32, 2, 1, 0], x.device())?;
        let kernel = self
            .w
            .transpose(0, 1)?
            .contiguous()?
            .index_select(&taps, 2)?;
        let y = crate::graph::conv2d::conv1d(&spread, &kernel, 1, 0)?;
        Ok(y.broadcast_add(&self.b.reshape((1, (), 1))?)?)
    }
}

/// `nn.GroupNorm(groups, c)` with PyTorch's ε = 1e-5 ([`crate::graph::fused::group_norm`]).
#[derive(Debug, Clone)]
pub struct GroupNorm {
    w: Tensor,
    b: Tensor,
    groups: usize,
}

impl GroupNorm {
    /// `weight (c)` and `bias (c)` under `s`.
    pub fn new(s: &Scope, groups: usize, c: usize) -> Result<Self> {
        let w = s.var("weight", &[c], Init::Ones)?;
        let b = s.var("bias", &[c], Init::Zeros)?;
        Ok(Self { w, b, groups })
    }

    /// Normalises `(B, c, …)`.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        crate::graph::fused::group_norm(x, &self.w, &self.b, self.groups, 1e-5, false)
    }

    /// `relu(norm(x))` in one pass.
    pub fn forward_relu(&self, x: &Tensor) -> Result<Tensor> {
        crate::graph::fused::group_norm(x, &self.w, &self.b, self.groups, 1e-5, true)
    }
}

/// Inverted dropout with a mask from the trainer's seeded generator (candle's own dropout draws
/// from an unseedable generator): kept values are scaled by `1/(1 − p)`.
pub fn dropout(x: &Tensor, p: f64, rng: Option<&mut rand::rngs::StdRng>) -> Result<Tensor> {
    let Some(rng) = rng.filter(|_| p > 0.0) else {
        return Ok(x.clone());
    };
    let scale = (1.0 / (1.0 - p)) as f32;
    let mask: Vec<f32> = (0..x.elem_count())
        .map(|_| if rng.random::<f64>() < p { 0.0 } else { scale })
        .collect();
    let mask = Tensor::from_vec(mask, x.shape(), x.device())?;
    Ok((x * mask)?)
}

/// Softmax over `dim`, composed of operations with a backward (candle's fused last-dimension
/// softmax has none).
pub fn softmax(x: &Tensor, dim: usize) -> Result<Tensor> {
    Ok(candle_nn::ops::softmax(x, dim)?)
}

/// The mean over the two spatial axes of `(B, C, H, W)`: `(B, C)`.
pub fn global_average_pool(x: &Tensor) -> Result<Tensor> {
    Ok(x.mean(D::Minus1)?.mean(D::Minus1)?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::params::Params;
    use crate::test_util::{close, randn};
    use candle_core::{DType, Device, Var};

    #[test]
    fn strided_convolution_has_gradients_of_the_right_shape_on_uneven_maps() {
        let p = Params::seeded(1);
        let conv = Conv2d::new(&p.pp("c"), 2, 3, 3, 2, 1, false).unwrap();
        for (h, w) in [(3, 4), (4, 3), (5, 5), (6, 9)] {
            let x = Var::from_tensor(&randn(&[1, 2, h, w], 9)).unwrap();
            let y = conv2d_candle(x.as_tensor(), &conv.w, 1, 2).unwrap();
            let want = x.as_tensor().conv2d(&conv.w, 1, 2, 1, 1).unwrap();
            close(&y, &want, 1e-6);
            let g = y.sqr().unwrap().sum_all().unwrap().backward().unwrap();
            assert_eq!(g.get(x.as_tensor()).unwrap().dims(), &[1, 2, h, w]);
        }
    }

    #[test]
    fn unfolded_2d_convolution_equals_candles_with_gradients() {
        for (h, w, k, pad, stride) in [
            (9, 12, 3, 1, 1),
            (9, 12, 3, 1, 2),
            (8, 7, 7, 3, 2),
            (5, 6, 1, 0, 2),
            (6, 6, 1, 0, 1),
        ] {
            let x = Var::from_tensor(&randn(&[2, 3, h, w], (h * w) as u64)).unwrap();
            let k_ = Var::from_tensor(&randn(&[4, 3, k, k], k as u64)).unwrap();
            let got = conv2d_unfolded(x.as_tensor(), k_.as_tensor(), pad, stride).unwrap();
            let want = conv2d_candle(x.as_tensor(), k_.as_tensor(), pad, stride).unwrap();
            assert_eq!(got.dims(), want.dims(), "{h}x{w} k{k} s{stride}");
            close(&got, &want, 1e-4);
            let g1 = got.sqr().unwrap().sum_all().unwrap().backward().unwrap();
            let g2 = want.sqr().unwrap().sum_all().unwrap().backward().unwrap();
            for v in [&x, &k_] {
                close(
                    g1.get(v.as_tensor()).unwrap(),
                    g2.get(v.as_tensor()).unwrap(),
                    1e-2,
                );
            }
        }
    }

    #[test]
    fn unfolded_convolution_equals_candles() {
        for (l, k, pad, stride) in [(8, 5, 2, 1), (8, 3, 1, 2), (7, 3, 1, 2), (6, 1, 0, 1)] {
            let x = randn(&[2, 3, l], l as u64);
            let w = randn(&[4, 3, k], k as u64);
            let got = conv1d_unfolded(&x, &w, pad, stride).unwrap();
            let want = x.conv1d(&w, pad, stride, 1, 1).unwrap();
            assert_eq!(got.dims(), want.dims());
            close(&got, &want, 1e-5);
        }
    }

    #[test]
    fn upsample_equals_candles_transposed_convolution() {
        let p = Params::seeded(3);
        let up = Upsample1d::new(&p.pp("up"), 5).unwrap();
        let x = randn(&[2, 5, 6], 1);
        let got = up.forward(&x).unwrap();
        let want = x
            .conv_transpose1d(&up.w, 1, 0, 2, 1, 1)
            .unwrap()
            .broadcast_add(&up.b.reshape((1, 5, 1)).unwrap())
            .unwrap();
        assert_eq!(got.dims(), &[2, 5, 12]);
        close(&got, &want, 1e-5);
    }

    #[test]
    fn dropout_keeps_the_expectation_and_repeats_for_a_seed() {
        use rand::SeedableRng;
        let x = Tensor::ones(10_000, DType::F32, &Device::Cpu).unwrap();
        let mut a = rand::rngs::StdRng::seed_from_u64(5);
        let mut b = rand::rngs::StdRng::seed_from_u64(5);
        let ya = dropout(&x, 0.25, Some(&mut a)).unwrap();
        let yb = dropout(&x, 0.25, Some(&mut b)).unwrap();
        close(&ya, &yb, 0.0);
        let mean = ya.mean_all().unwrap().to_scalar::<f32>().unwrap();
        assert!((mean - 1.0).abs() < 0.03, "{mean}");
        close(&dropout(&x, 0.25, None).unwrap(), &x, 0.0);
    }
}

//! The ResNet18 trunk (torchvision's `resnet18` without its pooling and classifier), with
//! GroupNorm (robomimic's `obs_encoder_group_norm`) or eval-mode BatchNorm.
//!
//! Two key layouts exist: the `nn.Sequential(*children[:-2])` numbering of robomimic and LeRobot
//! (`0` conv1, `1` bn1, `4`–`7` layer1–4) and torchvision's own names (`conv1`, `bn1`,
//! `layer1`–`layer4`). The base width is read from `conv1`'s weight, so reduced-width test
//! networks load through the same code.

use candle_core::Tensor;

use crate::nn::kernels::max_pool::MaxPool3x3s2;
use crate::nn::kernels::prefetch::{self, Prefetch};
use crate::nn::layers::conv2d::GemmConv2d as Conv2d;

use crate::error::Result;
use crate::nn::layers::{ChannelNorm, NormKind, conv2d_no_bias};
use crate::weights::Scope;

/// How the trunk's modules are named in the checkpoint.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ResNetKeys {
    /// `0`, `1`, `4`, `5`, `6`, `7` (a `Sequential` of torchvision's children).
    Sequential,
    /// `conv1`, `bn1`, `layer1` … `layer4` (a torchvision `ResNet`).
    Named,
}

impl ResNetKeys {
    fn conv1(self) -> &'static str {
        match self {
            Self::Sequential => "0",
            Self::Named => "conv1",
        }
    }
    fn bn1(self) -> &'static str {
        match self {
            Self::Sequential => "1",
            Self::Named => "bn1",
        }
    }
    fn layer(self, i: usize) -> String {
        match self {
            Self::Sequential => format!("{}", i + 4),
            Self::Named => format!("layer{}", i + 1),
        }
    }
}

/// torchvision's `BasicBlock`.
#[derive(Debug, Clone)]
struct BasicBlock {
    conv1: Conv2d,
    bn1: ChannelNorm,
    conv2: Conv2d,
    bn2: ChannelNorm,
    downsample: Option<(Conv2d, ChannelNorm)>,
}

impl BasicBlock {
    fn load(s: &Scope, input: usize, out: usize, stride: usize, norm: NormKind) -> Result<Self> {
        let downsample = if stride != 1 || input != out {
            Some((
                conv2d_no_bias(&s.pp("downsample.0"), input, out, 1, stride, 0)?,
                ChannelNorm::load(&s.pp("downsample.1"), out, norm)?,
            ))
        } else {
            None
        };
        Ok(Self {
            conv1: conv2d_no_bias(&s.pp("conv1"), input, out, 3, stride, 1)?,
            bn1: ChannelNorm::load(&s.pp("bn1"), out, norm)?,
            conv2: conv2d_no_bias(&s.pp("conv2"), out, out, 3, 1, 1)?,
            bn2: ChannelNorm::load(&s.pp("bn2"), out, norm)?,
            downsample,
        })
    }

    /// The packed kernels in the order the block reads them.
    fn packed_bytes(&self) -> impl Iterator<Item = &[u8]> {
        let down = self.downsample.iter().flat_map(|(c, _)| c.packed_bytes());
        self.conv1
            .packed_bytes()
            .chain(down)
            .chain(self.conv2.packed_bytes())
    }

    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let h = conv_norm(&self.conv1, &self.bn1, x, None, true)?;
        let skip = match &self.downsample {
            Some((conv, bn)) => conv_norm(conv, bn, x, None, false)?,
            None => x.clone(),
        };
        conv_norm(&self.conv2, &self.bn2, &h, Some(&skip), true)
    }
}

/// `relu?(norm(conv(x)) + residual)`: in the convolution's epilogue for eval BatchNorm (a
/// per-channel affine map), as separate passes for GroupNorm (whose statistics need the
/// whole output first).
fn conv_norm(
    conv: &Conv2d,
    norm: &ChannelNorm,
    x: &Tensor,
    residual: Option<&Tensor>,
    relu: bool,
) -> candle_core::Result<Tensor> {
    if let Some(affine) = norm.folded() {
        return conv.forward_fused(x, Some(affine), residual, relu);
    }
    let h = conv.forward(x)?;
    match residual {
        None => norm.forward(&h, relu),
        Some(r) => {
            let y = (norm.forward(&h, false)? + r)?;
            if relu { y.relu() } else { Ok(y) }
        }
    }
}

/// The ResNet18 trunk: conv1 7×7/2, norm, ReLU, max-pool 3/2, four stages of two basic blocks.
#[derive(Debug, Clone)]
pub struct ResNet18 {
    conv1: Conv2d,
    bn1: ChannelNorm,
    blocks: Vec<BasicBlock>,
    width: usize,
    /// Whether the last stage's weights are prefetched while the middle stages run (on by
    /// default; a measurement switch, values never depend on it).
    prefetch_last_stage: bool,
}

impl ResNet18 {
    /// Loads the trunk under `s` in the given key layout.
    pub fn load(s: &Scope, keys: ResNetKeys, norm: NormKind) -> Result<Self> {
        let conv1_key = format!("{}.weight", keys.conv1());
        // The base width (64 for the real network) is conv1's output channels.
        let width = match s.shape_of(&conv1_key) {
            Some(d) if d.len() == 4 => d[0],
            _ => return Err(s.get(&conv1_key, &[64, 3, 7, 7]).unwrap_err()),
        };
        let conv1 = conv2d_no_bias(&s.pp(keys.conv1()), 3, width, 7, 2, 3)?;
        let bn1 = ChannelNorm::load(&s.pp(keys.bn1()), width, norm)?;
        let mut blocks = Vec::with_capacity(8);
        let mut input = width;
        for stage in 0..4 {
            let out = width << stage;
            let stride = if stage == 0 { 1 } else { 2 };
            let ls = s.pp(keys.layer(stage));
            blocks.push(BasicBlock::load(&ls.pp("0"), input, out, stride, norm)?);
            blocks.push(BasicBlock::load(&ls.pp("1"), out, out, 1, norm)?);
            input = out;
        }
        Ok(Self {
            conv1,
            bn1,
            blocks,
            width,
            prefetch_last_stage: true,
        })
    }

    /// Turns the last stage's prefetch on (the default) or off (to measure what it buys).
    pub fn set_prefetch(&mut self, on: bool) {
        self.prefetch_last_stage = on;
    }

    /// Channels of the output feature map (512 for the standard width).
    pub fn out_channels(&self) -> usize {
        self.width * 8
    }

    /// Feature-map size for an input of `h`×`w` pixels.
    pub fn out_size(h: usize, w: usize) -> (usize, usize) {
        let conv = |n: usize, k: usize, s: usize, p: usize| (n + 2 * p - k) / s + 1;
        let (mut h, mut w) = (conv(h, 7, 2, 3), conv(w, 7, 2, 3));
        (h, w) = (conv(h, 3, 2, 1), conv(w, 3, 2, 1));
        for _ in 0..3 {
            (h, w) = (conv(h, 3, 2, 1), conv(w, 3, 2, 1));
        }
        (h, w)
    }

    /// `x`: `(B, 3, H, W)` → `(B, 8·width, H/32, W/32)`.
    pub fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let h = conv_norm(&self.conv1, &self.bn1, x, None, true)?;
        // Max-pool 3/2 with padding 1.
        let mut h = h.contiguous()?.apply_op1_no_bwd(&MaxPool3x3s2)?;
        // The last stage's weights (three quarters of the trunk's) are read for few
        // multiply-adds, so they are fetched into the cache while stages 2 and 3 compute (from
        // the second pass on: the kernels are packed by the first).
        let (early, rest) = self.blocks.split_at(2);
        let (middle, last) = rest.split_at(rest.len().saturating_sub(2));
        for b in early {
            h = b.forward(&h)?;
        }
        let run_middle = |h: Tensor| middle.iter().try_fold(h, |h, b| b.forward(&h));
        h = if self.prefetch_last_stage {
            let plan = Prefetch::new(last.iter().flat_map(BasicBlock::packed_bytes));
            prefetch::during(&plan, || run_middle(h))?
        } else {
            run_middle(h)?
        };
        for b in last {
            h = b.forward(&h)?;
        }
        Ok(h)
    }
}

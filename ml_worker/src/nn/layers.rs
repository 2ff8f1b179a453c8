//! Small layers shared by the networks: linear, 1-D and 2-D convolutions, normalisations and the
//! activations, each loaded from a checkpoint scope with its expected shape.

use candle_core::{D, Module, Tensor};
use candle_nn::{
    BatchNorm, Conv1d, Conv1dConfig, Conv2d, Conv2dConfig, ConvTranspose1d, ConvTranspose1dConfig,
    GroupNorm, Linear,
};

use crate::error::Result;
use crate::weights::Scope;

/// PyTorch's default epsilon for GroupNorm and BatchNorm.
pub const NORM_EPS: f64 = 1e-5;

/// `nn.Linear(in, out)`; the widths come from the stored weight.
pub fn linear(s: &Scope, bias: bool) -> Result<Linear> {
    let w = s.get_any("weight")?;
    let (out, _) = w.dims2()?;
    let b = if bias {
        Some(s.get("bias", &[out])?)
    } else {
        None
    };
    Ok(Linear::new(w, b))
}

/// `nn.Linear(in, out)` with the widths given (checked against the stored weight).
pub fn linear_sized(s: &Scope, input: usize, out: usize) -> Result<Linear> {
    let w = s.get("weight", &[out, input])?;
    let b = s.get("bias", &[out])?;
    Ok(Linear::new(w, Some(b)))
}

/// `nn.Conv1d(in, out, k, stride, padding)` with bias.
pub fn conv1d(
    s: &Scope,
    input: usize,
    out: usize,
    k: usize,
    stride: usize,
    padding: usize,
) -> Result<Conv1d> {
    let w = s.get("weight", &[out, input, k])?;
    let b = s.get("bias", &[out])?;
    Ok(Conv1d::new(
        w,
        Some(b),
        Conv1dConfig {
            padding,
            stride,
            ..Default::default()
        },
    ))
}

/// `nn.ConvTranspose1d(c, c, 4, stride 2, padding 1)`: weight `[in, out, k]`.
pub fn conv_transpose1d(s: &Scope, channels: usize) -> Result<ConvTranspose1d> {
    let w = s.get("weight", &[channels, channels, 4])?;
    let b = s.get("bias", &[channels])?;
    Ok(ConvTranspose1d::new(
        w,
        Some(b),
        ConvTranspose1dConfig {
            padding: 1,
            stride: 2,
            ..Default::default()
        },
    ))
}

/// `nn.Conv2d(in, out, k, stride, padding, bias=False)`.
pub fn conv2d_no_bias(
    s: &Scope,
    input: usize,
    out: usize,
    k: usize,
    stride: usize,
    padding: usize,
) -> Result<Conv2d> {
    let w = s.get("weight", &[out, input, k, k])?;
    Ok(Conv2d::new(
        w,
        None,
        Conv2dConfig {
            padding,
            stride,
            ..Default::default()
        },
    ))
}

/// A normalisation layer over channels: GroupNorm (the diffusion policy's encoders) or
/// BatchNorm in eval mode with its running statistics (LeRobot's and ImageNet backbones).
#[derive(Debug, Clone)]
pub enum ChannelNorm {
    /// `nn.GroupNorm(groups, C)`.
    Group(GroupNorm),
    /// `nn.BatchNorm2d(C)` in eval mode.
    Batch(BatchNorm),
}

/// Which normalisation a backbone uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum NormKind {
    /// GroupNorm with `C / group_size` groups (robomimic replaces BatchNorm by GroupNorm(C/16, C)).
    Group {
        /// Channels per group (16 in the reference).
        group_size: usize,
    },
    /// BatchNorm with running statistics.
    Batch,
}

impl ChannelNorm {
    /// Loads the normalisation of `channels` channels.
    pub fn load(s: &Scope, channels: usize, kind: NormKind) -> Result<Self> {
        let w = s.get("weight", &[channels])?;
        let b = s.get("bias", &[channels])?;
        Ok(match kind {
            NormKind::Group { group_size } => {
                let groups = (channels / group_size).max(1);
                Self::Group(GroupNorm::new(w, b, channels, groups, NORM_EPS)?)
            }
            NormKind::Batch => {
                let rm = s.get("running_mean", &[channels])?;
                let rv = s.get("running_var", &[channels])?;
                Self::Batch(BatchNorm::new(channels, rm, rv, w, b, NORM_EPS)?)
            }
        })
    }
}

impl Module for ChannelNorm {
    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        match self {
            Self::Group(g) => g.forward(x),
            // Eval mode: the running statistics.
            Self::Batch(b) => candle_nn::ModuleT::forward_t(b, x, false),
        }
    }
}

/// `nn.GroupNorm(groups, C)` for 1-D feature maps.
pub fn group_norm(s: &Scope, channels: usize, groups: usize) -> Result<GroupNorm> {
    let w = s.get("weight", &[channels])?;
    let b = s.get("bias", &[channels])?;
    Ok(GroupNorm::new(w, b, channels, groups, NORM_EPS)?)
}

/// Mish, `x·tanh(softplus(x))`, with PyTorch's softplus threshold (linear above 20) so that
/// large inputs neither overflow nor lose precision.
pub fn mish(x: &Tensor) -> candle_core::Result<Tensor> {
    // softplus(x) = max(x, 0) + ln(1 + e^{-|x|}): exact for all x and never overflows.
    let sp = (x.relu()? + (x.abs()?.neg()?.exp()? + 1.0)?.log()?)?;
    x * sp.tanh()?
}

/// Softmax over the last dimension.
pub fn softmax_last(x: &Tensor) -> candle_core::Result<Tensor> {
    candle_nn::ops::softmax(x, D::Minus1)
}

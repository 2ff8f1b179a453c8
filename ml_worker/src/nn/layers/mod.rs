//! Small layers shared by the networks: linear, 1-D and 2-D convolutions, normalisations and the
//! activations, each loaded from a checkpoint scope with its expected shape.

pub mod conv1d;
pub mod conv2d;
pub mod lstm;
pub mod spatial_softmax;

use candle_core::{D, Tensor};
use candle_nn::Linear;

use crate::nn::kernels::norm::{Activation, FusedBatchNorm, FusedGroupNorm};
use conv1d::{GemmConv1d, GemmConvTranspose1d};
use conv2d::{ChannelAffine, GemmConv2d};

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
) -> Result<GemmConv1d> {
    let w = s.get("weight", &[out, input, k])?;
    let b = s.get("bias", &[out])?;
    Ok(GemmConv1d::new(w, b, stride, padding)?)
}

/// `nn.ConvTranspose1d(c, c, 4, stride 2, padding 1)`: weight `[in, out, k]`.
pub fn conv_transpose1d(s: &Scope, channels: usize) -> Result<GemmConvTranspose1d> {
    let w = s.get("weight", &[channels, channels, 4])?;
    let b = s.get("bias", &[channels])?;
    Ok(GemmConvTranspose1d::new(w, b, 2, 1)?)
}

/// `nn.Conv2d(in, out, k, stride, padding, bias=False)`.
pub fn conv2d_no_bias(
    s: &Scope,
    input: usize,
    out: usize,
    k: usize,
    stride: usize,
    padding: usize,
) -> Result<GemmConv2d> {
    let w = s.get("weight", &[out, input, k, k])?;
    Ok(GemmConv2d::new(w, stride, padding)?)
}

/// A normalisation layer over channels: GroupNorm (the diffusion policy's encoders) or
/// BatchNorm in eval mode with its running statistics (LeRobot's and ImageNet backbones).
#[derive(Debug, Clone)]
pub enum ChannelNorm {
    /// `nn.GroupNorm(groups, C)`, as one fused kernel with or without the ReLU that follows.
    Group {
        /// Without activation.
        plain: FusedGroupNorm,
        /// Followed by ReLU.
        relu: FusedGroupNorm,
    },
    /// `nn.BatchNorm2d(C)` in eval mode, as one fused kernel with or without the ReLU.
    Batch {
        /// Without activation.
        plain: FusedBatchNorm,
        /// Followed by ReLU.
        relu: FusedBatchNorm,
    },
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
                Self::Group {
                    plain: FusedGroupNorm::new(&w, &b, groups, NORM_EPS, Activation::Identity)?,
                    relu: FusedGroupNorm::new(&w, &b, groups, NORM_EPS, Activation::Relu)?,
                }
            }
            NormKind::Batch => {
                let rm = s.get("running_mean", &[channels])?;
                let rv = s.get("running_var", &[channels])?;
                let norm = |act| FusedBatchNorm::new(&rm, &rv, &w, &b, NORM_EPS, act);
                Self::Batch {
                    plain: norm(Activation::Identity)?,
                    relu: norm(Activation::Relu)?,
                }
            }
        })
    }
}

impl ChannelNorm {
    /// Eval BatchNorm's folded `(α, β)` (a per-channel affine map a convolution can apply in
    /// its epilogue); `None` for GroupNorm, whose statistics depend on the input.
    pub fn folded(&self) -> Option<ChannelAffine<'_>> {
        match self {
            Self::Batch { plain, .. } => Some(plain.folded()),
            Self::Group { .. } => None,
        }
    }

    /// Normalises `x`, then applies ReLU when `relu`.
    pub fn forward(&self, x: &Tensor, relu: bool) -> candle_core::Result<Tensor> {
        match (self, relu) {
            (Self::Group { plain, .. }, false) => plain.forward(x),
            (Self::Group { relu, .. }, true) => relu.forward(x),
            // Eval mode: the running statistics.
            (Self::Batch { plain, .. }, false) => plain.forward(x),
            (Self::Batch { relu, .. }, true) => relu.forward(x),
        }
    }
}

/// `nn.GroupNorm(groups, C)` followed by `act`, as one fused kernel.
pub fn group_norm(
    s: &Scope,
    channels: usize,
    groups: usize,
    act: Activation,
) -> Result<FusedGroupNorm> {
    let w = s.get("weight", &[channels])?;
    let b = s.get("bias", &[channels])?;
    if groups == 0 || !channels.is_multiple_of(groups) {
        return Err(crate::error::ModelError::Metadata {
            source_name: s.source_name().to_string(),
            what: format!(
                "`{}`: {groups} groups do not divide {channels} channels",
                s.key("weight")
            ),
        });
    }
    Ok(FusedGroupNorm::new(&w, &b, groups, NORM_EPS, act)?)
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

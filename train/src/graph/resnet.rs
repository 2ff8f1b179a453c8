//! torchvision's ResNet18 trunk with GroupNorm (`C / group_size` groups, as diffusion_policy
//! replaces every BatchNorm), in either key layout the runtime reads: the `Sequential` numbering
//! of robomimic and LeRobot (`0` conv1, `1` norm, `4`–`7` the stages) or torchvision's names.
//! GroupNorm rather than BatchNorm because training batches here are small and BatchNorm's
//! running statistics would then describe a few samples.

use candle_core::Tensor;

use crate::error::Result;
use crate::graph::fused::max_pool_3x3_s2;
use crate::graph::layers::{Conv2d, GroupNorm};
use crate::params::Scope;

pub use ml_worker::nn::models::resnet::ResNetKeys;

fn names(keys: ResNetKeys) -> (&'static str, &'static str, fn(usize) -> String) {
    match keys {
        ResNetKeys::Sequential => ("0", "1", |i| format!("{}", i + 4)),
        ResNetKeys::Named => ("conv1", "bn1", |i| format!("layer{}", i + 1)),
    }
}

fn norm(s: &Scope, c: usize, group_size: usize) -> Result<GroupNorm> {
    GroupNorm::new(s, (c / group_size).max(1), c)
}

#[derive(Debug, Clone)]
struct BasicBlock {
    conv1: Conv2d,
    bn1: GroupNorm,
    conv2: Conv2d,
    bn2: GroupNorm,
    downsample: Option<(Conv2d, GroupNorm)>,
}

impl BasicBlock {
    fn new(s: &Scope, input: usize, out: usize, stride: usize, gs: usize) -> Result<Self> {
        let downsample = if stride != 1 || input != out {
            Some((
                Conv2d::new(&s.pp("downsample.0"), input, out, 1, stride, 0, false)?,
                norm(&s.pp("downsample.1"), out, gs)?,
            ))
        } else {
            None
        };
        Ok(Self {
            conv1: Conv2d::new(&s.pp("conv1"), input, out, 3, stride, 1, false)?,
            bn1: norm(&s.pp("bn1"), out, gs)?,
            conv2: Conv2d::new(&s.pp("conv2"), out, out, 3, 1, 1, false)?,
            bn2: norm(&s.pp("bn2"), out, gs)?,
            downsample,
        })
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let h = self.bn1.forward_relu(&self.conv1.forward(x)?)?;
        let h = self.bn2.forward(&self.conv2.forward(&h)?)?;
        let skip = match &self.downsample {
            Some((c, n)) => n.forward(&c.forward(x)?)?,
            None => x.clone(),
        };
        crate::graph::fused::add_relu(&h, &skip)
    }
}

/// The trunk: conv 7×7/2, norm, ReLU, max-pool 3/2, four stages of two basic blocks.
#[derive(Debug, Clone)]
pub struct ResNet18 {
    conv1: Conv2d,
    bn1: GroupNorm,
    blocks: Vec<BasicBlock>,
    width: usize,
}

impl ResNet18 {
    /// The trunk under `s` with base `width` (64 in torchvision) and GroupNorm groups of
    /// `group_size` channels.
    pub fn new(s: &Scope, keys: ResNetKeys, width: usize, group_size: usize) -> Result<Self> {
        let (c1, n1, layer) = names(keys);
        let mut blocks = Vec::with_capacity(8);
        let mut input = width;
        for stage in 0..4 {
            let out = width << stage;
            let ls = s.pp(layer(stage));
            let stride = if stage == 0 { 1 } else { 2 };
            blocks.push(BasicBlock::new(
                &ls.pp("0"),
                input,
                out,
                stride,
                group_size,
            )?);
            blocks.push(BasicBlock::new(&ls.pp("1"), out, out, 1, group_size)?);
            input = out;
        }
        Ok(Self {
            conv1: Conv2d::new(&s.pp(c1), 3, width, 7, 2, 3, false)?,
            bn1: norm(&s.pp(n1), width, group_size)?,
            blocks,
            width,
        })
    }

    /// Channels of the last stage (8 × width).
    pub fn out_channels(&self) -> usize {
        self.width * 8
    }

    /// `(B, 3, H, W)` → `(B, 8·width, ⌈H/32⌉, ⌈W/32⌉)`.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let mut h = max_pool_3x3_s2(&self.bn1.forward_relu(&self.conv1.forward(x)?)?)?;
        for b in &self.blocks {
            h = b.forward(&h)?;
        }
        Ok(h)
    }
}

//! One camera's encoder in the diffusion policy: ResNet18 trunk → SpatialSoftmax → Linear(64, 64)
//! → ReLU (robomimic's `VisualCore` followed by the `ObservationEncoder`'s activation; LeRobot's
//! `DiffusionRgbEncoder` computes the same).

use candle_core::{Module, Tensor};
use candle_nn::Linear;

use crate::error::Result;
use crate::nn::layers::spatial_softmax::SpatialSoftmax;
use crate::nn::layers::{NormKind, linear};
use crate::nn::models::resnet::{ResNet18, ResNetKeys};
use crate::weights::Scope;

/// A camera encoder.
#[derive(Debug, Clone)]
pub struct RgbEncoder {
    trunk: ResNet18,
    pool: SpatialSoftmax,
    out: Linear,
    out_dim: usize,
}

impl RgbEncoder {
    /// robomimic / RoboManipBaselines layout under `obs_encoder.obs_nets.<cam>`, for crops of
    /// `crop_hw` pixels.
    pub fn load_robomimic(s: &Scope, crop_hw: (usize, usize), norm: NormKind) -> Result<Self> {
        let trunk = ResNet18::load(&s.pp("backbone.nets"), ResNetKeys::Sequential, norm)?;
        let (fh, fw) = ResNet18::out_size(crop_hw.0, crop_hw.1);
        let pool = SpatialSoftmax::load_robomimic(&s.pp("pool"), trunk.out_channels(), fh * fw)?;
        let out = linear(&s.pp("nets.3"), true)?;
        Self::assemble(trunk, pool, out, s, "nets.3.weight")
    }

    /// LeRobot layout under `diffusion.rgb_encoder[.i]`.
    pub fn load_lerobot(s: &Scope, crop_hw: (usize, usize), norm: NormKind) -> Result<Self> {
        let trunk = ResNet18::load(&s.pp("backbone"), ResNetKeys::Sequential, norm)?;
        let (fh, fw) = ResNet18::out_size(crop_hw.0, crop_hw.1);
        let pool = SpatialSoftmax::load_lerobot(&s.pp("pool"), trunk.out_channels(), fh * fw)?;
        let out = linear(&s.pp("out"), true)?;
        Self::assemble(trunk, pool, out, s, "out.weight")
    }

    /// Checks that the output linear (`out_key`) takes the keypoints' width.
    fn assemble(
        trunk: ResNet18,
        pool: SpatialSoftmax,
        out: Linear,
        s: &Scope,
        out_key: &str,
    ) -> Result<Self> {
        let pool_dim = pool.out_dim();
        let w = out.weight().dims().to_vec();
        let out_dim = w[0];
        if w[1] != pool_dim {
            return Err(s.mismatch(out_key, w, vec![out_dim, pool_dim]));
        }
        Ok(Self {
            trunk,
            pool,
            out,
            out_dim,
        })
    }

    /// Feature width (64 in the reference).
    pub fn out_dim(&self) -> usize {
        self.out_dim
    }

    /// `(B, 3, h, w)` normalised, cropped images → `(B, out_dim)` features.
    pub fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let f = self.trunk.forward(x)?;
        let kp = self.pool.forward(&f)?;
        self.out.forward(&kp)?.relu()
    }
}

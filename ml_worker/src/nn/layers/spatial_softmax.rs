//! robomimic's `SpatialSoftmax`: a 1×1 conv to 32 keypoint maps, a softmax over each map, and the
//! expected (x, y) position of each keypoint, flattened as `[kp0x, kp0y, kp1x, kp1y, …]`.

use candle_core::{Module, Tensor};
use candle_nn::{Conv2d, Conv2dConfig};

use crate::error::{ModelError, Result};
use crate::nn::layers::softmax_last;
use crate::weights::Scope;

/// Keypoint expectation over a feature map.
#[derive(Debug, Clone)]
pub struct SpatialSoftmax {
    conv: Conv2d,
    /// `(HW, 2)`: the x and y of each position (from the checkpoint's buffers).
    pos_grid: Tensor,
    temperature: f64,
    keypoints: usize,
    positions: usize,
}

impl SpatialSoftmax {
    /// robomimic's layout: `nets.{weight,bias}`, `pos_x [1,HW]`, `pos_y [1,HW]`, `temperature [1]`.
    pub fn load_robomimic(s: &Scope, in_channels: usize, positions: usize) -> Result<Self> {
        let conv = Self::conv(&s.pp("nets"), in_channels)?;
        let keypoints = conv.weight().dims()[0];
        let pos_x = s.get("pos_x", &[1, positions])?;
        let pos_y = s.get("pos_y", &[1, positions])?;
        let temperature = s.get("temperature", &[1])?.to_vec1::<f32>()?[0] as f64;
        if temperature <= 0.0 {
            return Err(ModelError::Metadata {
                source_name: s.source_name().to_string(),
                what: format!(
                    "`{}` = {temperature} must be positive",
                    s.key("temperature")
                ),
            });
        }
        let pos_grid = Tensor::cat(&[pos_x.t()?, pos_y.t()?], 1)?.contiguous()?;
        Ok(Self {
            conv,
            pos_grid,
            temperature,
            keypoints,
            positions,
        })
    }

    /// LeRobot's layout: `nets.{weight,bias}` and `pos_grid [HW, 2]`, no temperature.
    pub fn load_lerobot(s: &Scope, in_channels: usize, positions: usize) -> Result<Self> {
        let conv = Self::conv(&s.pp("nets"), in_channels)?;
        let keypoints = conv.weight().dims()[0];
        let pos_grid = s.get("pos_grid", &[positions, 2])?;
        Ok(Self {
            conv,
            pos_grid,
            temperature: 1.0,
            keypoints,
            positions,
        })
    }

    fn conv(s: &Scope, in_channels: usize) -> Result<Conv2d> {
        let w = s.get_any("weight")?;
        let kp = w.dims()[0];
        let w = s.get("weight", &[kp, in_channels, 1, 1])?;
        let b = s.get("bias", &[kp])?;
        Ok(Conv2d::new(w, Some(b), Conv2dConfig::default()))
    }

    /// Output width: two coordinates per keypoint.
    pub fn out_dim(&self) -> usize {
        2 * self.keypoints
    }

    /// `(B, C, H, W)` → `(B, 2·keypoints)`.
    pub fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let b = x.dims()[0];
        let f = self.conv.forward(x)?;
        let f = f.reshape((b * self.keypoints, self.positions))?;
        let f = if self.temperature == 1.0 {
            f
        } else {
            (f / self.temperature)?
        };
        let a = softmax_last(&f)?;
        // (B·K, HW) × (HW, 2) → (B·K, 2): each row is (E[x], E[y]) for one keypoint.
        let kp = a.matmul(&self.pos_grid)?;
        kp.reshape((b, self.out_dim()))
    }
}

//! The diffusion policy as LeRobot's `DiffusionPolicy` lays it out: one `DiffusionRgbEncoder`
//! per camera (`diffusion.rgb_encoder.<i>`: ResNet18-GroupNorm trunk → SpatialSoftmax with 32
//! keypoints → Linear(64, 64) → ReLU) and the conditional U-Net (`diffusion.unet`). The global
//! condition is, per observation step, `[state, camera features…, environment state]`,
//! flattened over the steps (LeRobot's order, which the runtime reproduces).

use candle_core::{Device, Tensor};

use crate::error::Result;
use crate::graph::layers::{Conv2d, Linear, softmax};
use crate::graph::resnet::{ResNet18, ResNetKeys};
use crate::graph::unet::UNet;
use crate::params::{Params, Scope};
use ml_worker::nn::models::unet1d::UNetSpec;

/// Keypoints of the spatial softmax (LeRobot's and robomimic's default).
pub const KEYPOINTS: usize = 32;
/// Width of a camera's feature (Linear(64, 64)).
pub const CAMERA_FEATURE: usize = 64;

/// The size of the ResNet18 trunk's output for an input of `h × w` (five halvings, rounding up).
pub fn trunk_out_size(h: usize, w: usize) -> (usize, usize) {
    let (mut h, mut w) = (h, w);
    for _ in 0..5 {
        h = h.div_ceil(2);
        w = w.div_ceil(2);
    }
    (h, w)
}

/// numpy's `meshgrid(linspace(−1, 1, w), linspace(−1, 1, h))` as `(h·w, 2)` columns x, y.
pub fn position_grid(h: usize, w: usize) -> Result<Tensor> {
    let lin = |n: usize, i: usize| -> f32 {
        if n == 1 {
            -1.0
        } else {
            (-1.0 + 2.0 * i as f64 / (n - 1) as f64) as f32
        }
    };
    let mut v = Vec::with_capacity(h * w * 2);
    for r in 0..h {
        for c in 0..w {
            v.push(lin(w, c));
            v.push(lin(h, r));
        }
    }
    Ok(Tensor::from_vec(v, (h * w, 2), &Device::Cpu)?)
}

/// One camera's encoder.
#[derive(Debug, Clone)]
pub struct RgbEncoder {
    trunk: ResNet18,
    keypoints: Conv2d,
    pos_grid: Tensor,
    out: Linear,
}

impl RgbEncoder {
    /// The encoder under `s` for crops of `crop_hw`.
    pub fn new(
        s: &Scope,
        width: usize,
        group_size: usize,
        crop_hw: (usize, usize),
    ) -> Result<Self> {
        let trunk = ResNet18::new(&s.pp("backbone"), ResNetKeys::Sequential, width, group_size)?;
        let (fh, fw) = trunk_out_size(crop_hw.0, crop_hw.1);
        let keypoints = Conv2d::new(
            &s.pp("pool.nets"),
            trunk.out_channels(),
            KEYPOINTS,
            1,
            1,
            0,
            true,
        )?;
        let pos_grid = s.pp("pool").buffer("pos_grid", position_grid(fh, fw)?);
        Ok(Self {
            trunk,
            keypoints,
            pos_grid,
            out: Linear::new(&s.pp("out"), 2 * KEYPOINTS, CAMERA_FEATURE, true)?,
        })
    }

    /// `(N, 3, h, w)` normalised crops → `(N, 64)`.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let f = self.keypoints.forward(&self.trunk.forward(x)?)?;
        let (n, k, h, w) = f.dims4()?;
        let a = softmax(&f.reshape((n * k, h * w))?, 1)?;
        let kp = a.matmul(&self.pos_grid)?.reshape((n, k * 2))?;
        Ok(self.out.forward(&kp)?.relu()?)
    }
}

/// The sizes of a policy network.
#[derive(Debug, Clone, PartialEq)]
pub struct PolicyShape {
    /// Cameras, in condition order.
    pub cameras: usize,
    /// Width of `observation.state` (7).
    pub state_dim: usize,
    /// Width of `observation.environment_state` (0 when not conditioned).
    pub env_dim: usize,
    /// Observation steps (2).
    pub n_obs_steps: usize,
    /// ResNet base width (64 in the paper).
    pub resnet_width: usize,
    /// GroupNorm group size in the encoders (16).
    pub group_size: usize,
    /// The crop the encoders see, (height, width).
    pub crop_hw: (usize, usize),
    /// The U-Net's shape (its `global_cond_dim` follows from the above).
    pub unet: UNetSpec,
}

impl PolicyShape {
    /// The per-step feature width.
    pub fn step_feature_dim(&self) -> usize {
        self.state_dim + self.cameras * CAMERA_FEATURE + self.env_dim
    }
}

/// A policy's inputs for a batch, normalised as the trainer normalised them.
#[derive(Debug, Clone)]
pub struct PolicyObs {
    /// `(B, To, state_dim)`.
    pub state: Tensor,
    /// Per camera `(B, To, 3, h, w)` crops.
    pub images: Vec<Tensor>,
    /// `(B, To, env_dim)` when conditioned.
    pub env: Option<Tensor>,
}

/// The policy network.
#[derive(Debug, Clone)]
pub struct PolicyNet {
    shape: PolicyShape,
    encoders: Vec<RgbEncoder>,
    unet: UNet,
}

impl PolicyNet {
    /// The network's parameters in `params` (`diffusion.rgb_encoder.<i>`, `diffusion.unet`).
    pub fn new(params: &Params, shape: PolicyShape) -> Result<Self> {
        let s = params.pp("diffusion");
        let encoders = (0..shape.cameras)
            .map(|i| {
                RgbEncoder::new(
                    &s.pp(format!("rgb_encoder.{i}")),
                    shape.resnet_width,
                    shape.group_size,
                    shape.crop_hw,
                )
            })
            .collect::<Result<Vec<_>>>()?;
        let mut spec = shape.unet.clone();
        spec.global_cond_dim = shape.step_feature_dim() * shape.n_obs_steps;
        let unet = UNet::new(&s.pp("unet"), spec)?;
        let mut shape = shape;
        shape.unet = unet.spec().clone();
        Ok(Self {
            shape,
            encoders,
            unet,
        })
    }

    /// Its shape (with the U-Net's condition width filled in).
    pub fn shape(&self) -> &PolicyShape {
        &self.shape
    }

    /// The U-Net.
    pub fn unet(&self) -> &UNet {
        &self.unet
    }

    /// The global condition `(B, To · step_feature_dim)`.
    pub fn global_condition(&self, obs: &PolicyObs) -> Result<Tensor> {
        let (b, to, _) = obs.state.dims3()?;
        let mut parts = vec![obs.state.clone()];
        for (enc, img) in self.encoders.iter().zip(&obs.images) {
            let (_, _, c, h, w) = img.dims5()?;
            let f = enc.forward(&img.reshape((b * to, c, h, w))?)?;
            parts.push(f.reshape((b, to, CAMERA_FEATURE))?);
        }
        if let Some(env) = &obs.env {
            parts.push(env.clone());
        }
        Ok(Tensor::cat(&parts, 2)?.reshape((b, ()))?)
    }

    /// ε̂ for noisy action sequences `(B, T, Da)` at `timesteps`.
    pub fn predict_noise(
        &self,
        noisy: &Tensor,
        timesteps: &[u32],
        obs: &PolicyObs,
    ) -> Result<Tensor> {
        let gc = self.global_condition(obs)?;
        self.unet.forward(noisy, timesteps, &gc)
    }
}

//! Seeded random-initialised models, for running without a checkpoint: the paper's policy and
//! estimator at full size (so the cost is the real one), or reduced widths for tests. Their
//! motions are meaningless; [`SyntheticModel::WARNING`] says so, and whoever runs one must
//! print it. The action normalisation is a small box around the pose the arm holds when the
//! worker starts, so whatever the random network outputs stays near that pose and every chunk
//! still passes the servo's limits.

use candle_core::{Device, Tensor};
use dlo_config::StatePart;

use crate::error::Result;
use crate::estimator::{EstimatorMeta, MaterialEstimator};
use crate::inputs::{GripperScale, StateLayout};
use crate::nn::layers::NormKind;
use crate::nn::models::resnet::ResNet18;
use crate::nn::models::unet1d::UNetSpec;
use crate::normalize::{ImageNorm, Normalizer};
use crate::policy::{DiffusionPolicy, EncoderLayout, ObsEntry, PolicySpec, SamplerSpec};
use crate::weights::TensorStore;

/// The widths of a synthetic model.
#[derive(Debug, Clone, PartialEq)]
pub struct SyntheticModel {
    /// Camera names.
    pub cameras: Vec<String>,
    /// ResNet18 stem width (64; 512 features after the last stage).
    pub resnet_width: usize,
    /// SpatialSoftmax keypoints (32).
    pub keypoints: usize,
    /// Camera feature width after the encoder's Linear (64).
    pub camera_features: usize,
    /// U-Net channels per level ([256, 512, 1024]).
    pub down_dims: Vec<usize>,
    /// Step embedding width (128).
    pub step_embed_dim: usize,
    /// Estimator LSTM width (256).
    pub lstm_hidden: usize,
    /// Estimator attention and classifier width (128).
    pub estimator_mlp: usize,
    /// Estimator window (10).
    pub window: usize,
    /// Image size before cropping, (width, height): (160, 120).
    pub image_size: (usize, usize),
    /// Center crop, (height, width): (96, 128).
    pub crop_hw: (usize, usize),
    /// Action spacing, s.
    pub action_dt: f64,
    /// Half-width of the box the actions are confined to around the start pose (rad for the
    /// joints, stroke fraction for the gripper).
    pub action_half_range: f64,
    /// Seed of every weight.
    pub seed: u64,
}

/// Material names, in the estimator's output order.
pub const MATERIALS: [&str; 4] = dlo_config::Material::NAMES;

impl SyntheticModel {
    /// Printed whenever a synthetic model drives the robot.
    pub const WARNING: &'static str = "NO CHECKPOINT: running a seeded RANDOM-INITIALISED model of the paper's size. Its motions are MEANINGLESS (confined to a small box around the start pose and still held to every servo limit); configure worker.checkpoint for a trained policy";

    /// The paper's configuration: 2 cameras (`front`, `hand`), 160×120 resized, 128×96 crop,
    /// `down_dims` [256, 512, 1024], horizon 16, DDIM 8, estimator window 10.
    pub fn paper(seed: u64) -> Self {
        Self {
            cameras: vec!["front".into(), "hand".into()],
            resnet_width: 64,
            keypoints: 32,
            camera_features: 64,
            down_dims: vec![256, 512, 1024],
            step_embed_dim: 128,
            lstm_hidden: 256,
            estimator_mlp: 128,
            window: 10,
            image_size: (160, 120),
            crop_hw: (96, 128),
            action_dt: 0.06,
            action_half_range: 0.02,
            seed,
        }
    }

    /// Reduced widths with the paper's topology, small enough for tests on 2 cores.
    pub fn tiny(seed: u64) -> Self {
        Self {
            resnet_width: 8,
            keypoints: 8,
            camera_features: 16,
            down_dims: vec![16, 32],
            step_embed_dim: 16,
            lstm_hidden: 16,
            estimator_mlp: 16,
            window: 4,
            image_size: (40, 30),
            crop_hw: (24, 32),
            ..Self::paper(seed)
        }
    }

    /// The policy's spec, its actions confined to `action_half_range` around `pose` (6 joints
    /// and the gripper).
    pub fn policy_spec(&self, pose: &[f64; 7]) -> PolicySpec {
        let h = self.action_half_range;
        let mut min: Vec<f64> = pose[..6].iter().map(|q| q - h).collect();
        // The gripper box stays inside its stroke [0, 1].
        min.push((pose[6] - h).clamp(0.0, 1.0 - 2.0 * h));
        let state_min: Vec<f64> = pose[..6].iter().map(|q| q - std::f64::consts::PI).collect();
        let mut state_range = vec![2.0 * std::f64::consts::PI; 6];
        let mut state_min = state_min;
        state_min.push(0.0);
        state_range.push(1.0);
        let mut obs = vec![
            ObsEntry::LowDim {
                key: "state".into(),
                dim: 7,
                layout: StateLayout::new(vec![StatePart::Joints, StatePart::Gripper], "synthetic"),
                norm: Normalizer::limits(state_min, state_range),
            },
            ObsEntry::LowDim {
                key: "material".into(),
                dim: MATERIALS.len(),
                layout: StateLayout::new(vec![StatePart::Material], "synthetic"),
                norm: Normalizer::Identity,
            },
            ObsEntry::LowDim {
                key: "task".into(),
                dim: 3,
                layout: StateLayout::new(vec![StatePart::Task], "synthetic"),
                norm: Normalizer::Identity,
            },
        ];
        for c in &self.cameras {
            obs.push(ObsEntry::Camera {
                key: format!("{c}_rgb_image"),
                camera: c.clone(),
            });
        }
        PolicySpec {
            source: format!("synthetic model (seed {})", self.seed),
            obs,
            action_dim: 7,
            horizon: 16,
            n_obs_steps: 2,
            n_action_steps: 8,
            image_size: self.image_size,
            crop_hw: self.crop_hw,
            image_norm: vec![ImageNorm::MinusOneToOne; self.cameras.len()],
            encoder_norm: NormKind::Group { group_size: 16 },
            encoder_layout: EncoderLayout::Robomimic,
            unet: UNetSpec {
                input_dim: 7,
                global_cond_dim: 0,
                down_dims: self.down_dims.clone(),
                kernel_size: 5,
                n_groups: 8,
                step_embed_dim: self.step_embed_dim,
            },
            sampler: SamplerSpec {
                ddim: true,
                num_train_timesteps: 100,
                num_inference_steps: 8,
                cosine: true,
                beta_start: 1e-4,
                beta_end: 0.02,
                clip_sample: true,
            },
            action_norm: Normalizer::limits(min, vec![2.0 * h; 7]),
            action_dt: self.action_dt,
            gripper: GripperScale::Fraction,
            gripper_origin: "synthetic model".into(),
        }
    }

    /// The policy, its actions confined around `pose`.
    pub fn policy(&self, pose: &[f64; 7]) -> Result<DiffusionPolicy> {
        let spec = self.policy_spec(pose);
        let mut store = TensorStore::synthetic(spec.source.clone(), self.seed);
        // The tensors whose shapes the loaders read rather than state.
        let (fh, fw) = ResNet18::out_size(self.crop_hw.0, self.crop_hw.1);
        let trunk_out = 8 * self.resnet_width;
        for c in &self.cameras {
            let p = format!("obs_encoder.obs_nets.{c}_rgb_image");
            self.insert(
                &mut store,
                &format!("{p}.backbone.nets.0.weight"),
                &[self.resnet_width, 3, 7, 7],
            )?;
            self.insert(
                &mut store,
                &format!("{p}.pool.nets.weight"),
                &[self.keypoints, trunk_out, 1, 1],
            )?;
            let (pos_x, pos_y) = pixel_grid(fh, fw)?;
            store.insert(format!("{p}.pool.pos_x"), pos_x);
            store.insert(format!("{p}.pool.pos_y"), pos_y);
            store.insert(
                format!("{p}.pool.temperature"),
                Tensor::new(&[1f32], &Device::Cpu)?,
            );
            self.insert(
                &mut store,
                &format!("{p}.nets.3.weight"),
                &[self.camera_features, 2 * self.keypoints],
            )?;
        }
        DiffusionPolicy::new(spec, &store)
    }

    /// The estimator (BatchNorm ResNet18 per camera, joint MLP, LSTM, additive attention).
    pub fn estimator(&self) -> Result<MaterialEstimator> {
        let mut store = TensorStore::synthetic(
            format!("synthetic estimator (seed {})", self.seed),
            self.seed,
        );
        // The joint MLP's width, as in the reference estimator.
        let joint_feat = 64;
        for i in 0..self.cameras.len() {
            let p = format!("image_encoders.{i}");
            self.insert(
                &mut store,
                &format!("{p}.conv1.weight"),
                &[self.resnet_width, 3, 7, 7],
            )?;
            store.insert(
                format!("{p}.bn1.running_mean"),
                Tensor::zeros(self.resnet_width, candle_core::DType::F32, &Device::Cpu)?,
            );
        }
        let frame = 8 * self.resnet_width * self.cameras.len() + joint_feat;
        let (hid, mlp) = (self.lstm_hidden, self.estimator_mlp);
        self.insert(&mut store, "joint_mlp.0.weight", &[joint_feat, 7])?;
        self.insert(&mut store, "joint_mlp.2.weight", &[joint_feat, joint_feat])?;
        self.insert(&mut store, "lstm.weight_ih_l0", &[4 * hid, frame])?;
        self.insert(&mut store, "attn.0.weight", &[mlp, hid])?;
        self.insert(&mut store, "classifier.0.weight", &[mlp, hid])?;
        self.insert(&mut store, "classifier.3.weight", &[MATERIALS.len(), mlp])?;
        let meta = EstimatorMeta {
            format: "dlo-servo-estimator-1".into(),
            window: self.window,
            cameras: self.cameras.clone(),
            materials: MATERIALS.iter().map(|m| m.to_string()).collect(),
            image_size: [self.image_size.0, self.image_size.1],
            image_crop_size: [self.crop_hw.1, self.crop_hw.0],
            image_norm: "imagenet".into(),
            joint_norm: "none".into(),
            gripper_units: dlo_config::GripperUnits::Fraction,
            pooling: "attention".into(),
            group_size: 16,
        };
        MaterialEstimator::from_parts(meta, &store, "synthetic estimator")
    }

    fn insert(&self, store: &mut TensorStore, key: &str, shape: &[usize]) -> Result<()> {
        store.insert(key, TensorStore::init_like_torch(key, shape, self.seed)?);
        Ok(())
    }
}

/// robomimic's SpatialSoftmax buffers: `meshgrid(linspace(−1, 1, w), linspace(−1, 1, h))`,
/// each flattened to `[1, h·w]`.
fn pixel_grid(h: usize, w: usize) -> Result<(Tensor, Tensor)> {
    let lin = |n: usize, i: usize| {
        if n > 1 {
            -1.0 + 2.0 * i as f32 / (n - 1) as f32
        } else {
            0.0
        }
    };
    let mut xs = Vec::with_capacity(h * w);
    let mut ys = Vec::with_capacity(h * w);
    for r in 0..h {
        for c in 0..w {
            xs.push(lin(w, c));
            ys.push(lin(h, r));
        }
    }
    Ok((
        Tensor::from_vec(xs, (1, h * w), &Device::Cpu)?,
        Tensor::from_vec(ys, (1, h * w), &Device::Cpu)?,
    ))
}

//! The estimator at run time: its metadata, the network, and the window of per-frame LSTM input
//! projections. Each new observation costs one encoder pass per camera and one input projection;
//! the window's older frames are reused (exact: the encoders are deterministic and per-sample,
//! and a frame's projection depends on that frame alone).

use std::collections::VecDeque;
use std::path::Path;

use candle_core::{Device, Tensor};
use serde::Deserialize;

use crate::checkpoint::{load_safetensors, read_file};
use crate::error::{ModelError, Result};
use crate::image::RgbImage;
use crate::inputs::GripperScale;
use crate::nn::models::estimator_net::{Estimate, EstimatorNet, Pooling};
use crate::normalize::ImageNorm;
use crate::weights::TensorStore;
use dlo_config::GripperUnits;

/// `estimator_meta.json`, written beside `estimator.safetensors` by the estimator's trainer
/// (format `dlo-servo-estimator-1`, see `tools/policy_reference.py, `MaterialEstimator``).
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EstimatorMeta {
    /// Format tag.
    pub format: String,
    /// Observations the LSTM runs over (10).
    pub window: usize,
    /// Camera names, in encoder order.
    pub cameras: Vec<String>,
    /// Material names, in output order.
    pub materials: Vec<String>,
    /// Input size before cropping, [width, height].
    pub image_size: [usize; 2],
    /// Center crop, [width, height].
    pub image_crop_size: [usize; 2],
    /// `imagenet` (mean/std on [0, 1]) or `minus_one_one` (`x/255·2 − 1`).
    pub image_norm: String,
    /// `none`: raw joint positions (rad) and gripper.
    pub joint_norm: String,
    /// The gripper's units in the joint input: `fraction` (0–1, the default) or `register`
    /// (Robotiq 0–255, as RoboManipBaselines' UR5e datasets store it).
    #[serde(default = "EstimatorMeta::default_gripper_units")]
    pub gripper_units: GripperUnits,
    /// How the LSTM's outputs are pooled: `attention` (the default), or the ablations `last`
    /// (its last hidden state) and `mean` (its mean over the window).
    #[serde(default = "EstimatorMeta::default_pooling")]
    pub pooling: String,
    /// Channels per GroupNorm group in GroupNorm encoders (16, diffusion_policy's choice, when
    /// absent; a reduced-width network trained here records its own).
    #[serde(default = "EstimatorMeta::default_group_size")]
    pub group_size: usize,
}

impl EstimatorMeta {
    fn default_gripper_units() -> GripperUnits {
        GripperUnits::Fraction
    }

    fn default_pooling() -> String {
        "attention".into()
    }

    fn default_group_size() -> usize {
        16
    }

    /// The resolved gripper scale (`auto` is refused when the estimator is loaded).
    pub fn gripper_scale(&self) -> GripperScale {
        match self.gripper_units {
            GripperUnits::Register => GripperScale::Register,
            GripperUnits::Fraction | GripperUnits::Auto => GripperScale::Fraction,
        }
    }
}

/// The running estimator.
#[derive(Debug, Clone)]
pub struct MaterialEstimator {
    meta: EstimatorMeta,
    net: EstimatorNet,
    norm: ImageNorm,
    /// The window's frames as their LSTM input projections, oldest first.
    frames: VecDeque<Vec<f32>>,
}

impl MaterialEstimator {
    /// Loads `dir/estimator.safetensors` and `dir/estimator_meta.json`.
    pub fn load(dir: &Path) -> Result<Self> {
        let meta_path = dir.join("estimator_meta.json");
        let meta: EstimatorMeta =
            serde_json::from_slice(&read_file(&meta_path)?).map_err(|e| ModelError::File {
                path: meta_path.clone(),
                what: format!("not a valid estimator metadata file: {e}"),
            })?;
        let store = load_safetensors(&dir.join("estimator.safetensors"))?;
        Self::from_parts(meta, &store, &meta_path.display().to_string())
    }

    /// The estimator from its metadata and weights; `source` names the metadata in errors.
    pub fn from_parts(meta: EstimatorMeta, store: &TensorStore, source: &str) -> Result<Self> {
        let bad = |what: String| ModelError::Metadata {
            source_name: source.to_string(),
            what,
        };
        if meta.format != "dlo-servo-estimator-1" {
            return Err(bad(format!(
                "format {:?} is not dlo-servo-estimator-1",
                meta.format
            )));
        }
        if meta.window == 0 {
            return Err(bad("window must be at least 1".into()));
        }
        if meta.joint_norm != "none" {
            return Err(bad(format!(
                "joint_norm {:?} is not supported (none)",
                meta.joint_norm
            )));
        }
        if meta.gripper_units == GripperUnits::Auto {
            return Err(bad(
                "gripper_units \"auto\": an estimator states its units, \"fraction\" or \"register\"".into(),
            ));
        }
        let norm = match meta.image_norm.as_str() {
            "imagenet" => ImageNorm::IMAGENET,
            "minus_one_one" => ImageNorm::MinusOneToOne,
            other => return Err(bad(format!("image_norm {other:?} is not supported"))),
        };
        let pooling = Pooling::parse(&meta.pooling).map_err(bad)?;
        if meta.group_size == 0 {
            return Err(bad("group_size must be at least 1".into()));
        }
        let net = EstimatorNet::load_with(&store.pp(""), pooling, meta.group_size)?;
        if net.cameras() != meta.cameras.len() {
            return Err(bad(format!(
                "{} cameras listed, the weights have {} encoders",
                meta.cameras.len(),
                net.cameras()
            )));
        }
        if net.materials() != meta.materials.len() {
            return Err(bad(format!(
                "{} materials listed, the classifier has {} outputs",
                meta.materials.len(),
                net.materials()
            )));
        }
        Ok(Self {
            meta,
            net,
            norm,
            frames: VecDeque::new(),
        })
    }

    /// The metadata.
    pub fn meta(&self) -> &EstimatorMeta {
        &self.meta
    }

    /// The network.
    pub fn net(&self) -> &EstimatorNet {
        &self.net
    }

    /// Turns the trunks' last-stage prefetch on (the default) or off: a measurement switch
    /// (`examples/estimator_parts.rs` times the update both ways); values never depend on it.
    pub fn set_prefetch(&mut self, on: bool) {
        self.net.set_prefetch(on);
    }

    /// Forgets the window (a new episode).
    pub fn reset(&mut self) {
        self.frames.clear();
    }

    /// Prepares a camera frame for the estimator's encoders.
    pub fn prepare(&self, image: &RgbImage) -> Result<Tensor> {
        let [w, h] = self.meta.image_size;
        let [cw, ch] = self.meta.image_crop_size;
        image.to_tensor((w, h), (ch, cw), &self.norm)
    }

    /// Adds one observation (one prepared image per camera, the joints in rad and the gripper as
    /// a fraction of the stroke) and estimates
    /// over the window. Until the window is full the first observation stands in for the
    /// missing older ones, as the reference's buffers do at start-up. Runs on the compute pool
    /// ([`crate::pool::on_pool`]).
    pub fn update(&mut self, images: &[Tensor], joints: &[f64]) -> Result<Estimate> {
        crate::pool::on_pool(|| {
            if joints.len() != self.net.joint_dim() || joints.iter().any(|v| !v.is_finite()) {
                return Err(ModelError::Input {
                    name: "estimator joints".into(),
                    what: format!("{} finite values needed", self.net.joint_dim()),
                });
            }
            // Joints in rad, the gripper (index 6) from the runtime's fraction to the
            // estimator's units.
            let scale = self.meta.gripper_scale();
            let j: Vec<f32> = joints
                .iter()
                .enumerate()
                .map(|(i, v)| if i == 6 { scale.from_fraction(*v) } else { *v } as f32)
                .collect();
            let j = Tensor::from_vec(j, (1, joints.len()), &Device::Cpu)?;
            // The frames that stay in the window (all but the oldest, once it is full): the
            // LSTM's run over them does not depend on the new frame, so it goes beside the
            // cameras' encoder passes, on whichever thread is free first.
            let window = self.meta.window;
            let kept = if self.frames.is_empty() {
                0
            } else {
                (self.frames.len() + 1).min(window) - 1
            };
            let older: Vec<&[f32]> = self
                .frames
                .iter()
                .skip(self.frames.len() - kept)
                .map(Vec::as_slice)
                .collect();
            let (z, prefix) = rayon::join(
                // The window keeps each frame's LSTM input projection, computed once.
                || self.net.frame_projection(images, &j),
                || self.net.window_prefix(&older),
            );
            let (z, prefix) = (z?, prefix?);
            if self.frames.is_empty() {
                for _ in 1..window {
                    self.frames.push_back(z.clone());
                }
            }
            self.frames.push_back(z);
            while self.frames.len() > window {
                self.frames.pop_front();
            }
            let all: Vec<&[f32]> = self.frames.iter().map(Vec::as_slice).collect();
            if kept == 0 {
                // The first observation stands in for the older ones: nothing ran ahead.
                return self.net.classify_projected(&all);
            }
            self.net.classify_after(prefix, &all[all.len() - 1..])
        })
    }
}

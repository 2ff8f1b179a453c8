//! The diffusion policy: camera encoders, global condition, U-Net and sampler, with the
//! normalisation of its checkpoint format. Everything about shapes and order comes from a
//! [`PolicySpec`] read from the checkpoint's metadata.

use std::time::Instant;

use candle_core::{Device, Tensor};

use dlo_config::StatePart;

use crate::error::{ModelError, Result};
use crate::inputs::{GripperScale, InputOptions, StateLayout};
use crate::nn::layers::NormKind;
use crate::nn::models::unet1d::{UNet1D, UNetSpec};
use crate::nn::models::visual_core::RgbEncoder;
use crate::normalize::{ImageNorm, Normalizer};
use crate::schedulers::{Ddim, Ddpm, NoiseSchedule, Sampler};
use crate::weights::TensorStore;

/// One entry of the per-step observation vector, in the checkpoint's order.
#[derive(Debug, Clone, PartialEq)]
pub enum ObsEntry {
    /// A low-dimensional key.
    LowDim {
        /// Key name in the checkpoint.
        key: String,
        /// Width.
        dim: usize,
        /// What its values are, in order (see [`crate::inputs`]).
        layout: StateLayout,
        /// Its normalisation (of the whole vector, as the trainer normalised it).
        norm: Normalizer,
    },
    /// A camera: its encoder's features.
    Camera {
        /// Key name in the checkpoint.
        key: String,
        /// Camera name (`front`, `hand`, …).
        camera: String,
    },
}

/// The sampler a checkpoint was trained for.
#[derive(Debug, Clone, PartialEq)]
pub struct SamplerSpec {
    /// DDIM (true) or DDPM.
    pub ddim: bool,
    /// Training timesteps (100).
    pub num_train_timesteps: usize,
    /// Inference steps (8 for DDIM, 100 for DDPM).
    pub num_inference_steps: usize,
    /// `squaredcos_cap_v2` (true) or `linear`.
    pub cosine: bool,
    /// Linear schedule bounds.
    pub beta_start: f64,
    /// Linear schedule bounds.
    pub beta_end: f64,
    /// Clip x̂0 to [−1, 1].
    pub clip_sample: bool,
}

impl SamplerSpec {
    /// Builds the sampler.
    pub fn build(&self) -> Sampler {
        let schedule = if self.cosine {
            NoiseSchedule::squaredcos_cap_v2(self.num_train_timesteps)
        } else {
            NoiseSchedule::linear(self.num_train_timesteps, self.beta_start, self.beta_end)
        };
        if self.ddim {
            Sampler::Ddim(Ddim::new(
                schedule,
                self.num_inference_steps,
                self.clip_sample,
            ))
        } else {
            Sampler::Ddpm(Ddpm::new(
                schedule,
                self.num_inference_steps,
                self.clip_sample,
            ))
        }
    }
}

/// Which checkpoint layout the weights use.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum EncoderLayout {
    /// robomimic keys under `obs_encoder.obs_nets.<key>`.
    Robomimic,
    /// LeRobot keys under `diffusion.rgb_encoder[.i]`.
    LeRobot {
        /// One encoder per camera (`rgb_encoder.<i>`) or one shared.
        separate: bool,
    },
}

/// Everything about a policy's shapes, order and normalisation, from its metadata.
#[derive(Debug, Clone, PartialEq)]
pub struct PolicySpec {
    /// Where the spec came from (for errors).
    pub source: String,
    /// Per-step observation entries, in order.
    pub obs: Vec<ObsEntry>,
    /// Action width.
    pub action_dim: usize,
    /// Prediction horizon (16).
    pub horizon: usize,
    /// Observation steps (2).
    pub n_obs_steps: usize,
    /// Actions executed per chunk (8).
    pub n_action_steps: usize,
    /// Network input size before cropping, (width, height).
    pub image_size: (usize, usize),
    /// Center crop, (height, width).
    pub crop_hw: (usize, usize),
    /// Pixel normalisation, per camera in `cameras()` order.
    pub image_norm: Vec<ImageNorm>,
    /// Encoder normalisation layers.
    pub encoder_norm: NormKind,
    /// Encoder key layout.
    pub encoder_layout: EncoderLayout,
    /// U-Net shape.
    pub unet: UNetSpec,
    /// Sampler.
    pub sampler: SamplerSpec,
    /// Action normalisation.
    pub action_norm: Normalizer,
    /// Time between actions, s (`skip · env dt`).
    pub action_dt: f64,
    /// The units of the gripper in the state input and the action.
    pub gripper: GripperScale,
    /// How `gripper` was decided (printed at start-up).
    pub gripper_origin: String,
}

/// The action column of the gripper: actions are six joints and the gripper.
pub const ACTION_GRIPPER: usize = 6;

/// The names the state input goes by: RoboManipBaselines' and LeRobot's.
pub const STATE_KEYS: [&str; 2] = ["state", "observation.state"];

impl PolicySpec {
    /// Camera names in the order the condition uses them.
    pub fn cameras(&self) -> Vec<&str> {
        self.obs
            .iter()
            .filter_map(|e| match e {
                ObsEntry::Camera { camera, .. } => Some(camera.as_str()),
                _ => None,
            })
            .collect()
    }

    /// Whether any low-dimensional input carries `part` (a Specialist has no material or task).
    pub fn uses(&self, part: StatePart) -> bool {
        self.obs.iter().any(|e| match e {
            ObsEntry::LowDim { layout, .. } => layout.has(part),
            ObsEntry::Camera { .. } => false,
        })
    }

    /// Applies `[worker] state_layout` and `gripper_units` to the spec a loader read: the
    /// configured layout replaces the detected one of the state input, and the gripper units
    /// are resolved from the configuration or the action statistics. Then checks that every
    /// low-dimensional input has a layout of its width.
    pub fn configure_inputs(&mut self, options: &InputOptions) -> Result<()> {
        let source = self.source.clone();
        let err = |what: String| ModelError::Metadata {
            source_name: source.clone(),
            what,
        };
        if !options.state_layout.is_empty() {
            let layout = StateLayout::configured(&options.state_layout);
            let entry = self.obs.iter_mut().find_map(|e| match e {
                ObsEntry::LowDim {
                    key,
                    layout: l,
                    dim,
                    ..
                } if STATE_KEYS.contains(&key.as_str()) => Some((l, *dim)),
                _ => None,
            });
            match entry {
                Some((l, dim)) if layout.width() == dim => *l = layout,
                Some((_, dim)) => {
                    return Err(err(format!(
                        "worker.state_layout is {} = {} values; the checkpoint's state has {dim}",
                        layout.describe(),
                        layout.width()
                    )));
                }
                None => {
                    return Err(err(
                        "worker.state_layout is set but the checkpoint has no state input".into(),
                    ));
                }
            }
        }
        self.check_layouts()?;
        let index = (self.action_dim > ACTION_GRIPPER).then_some(ACTION_GRIPPER);
        let (scale, origin) =
            GripperScale::resolve(options.gripper_units, &self.action_norm, index);
        // The state's gripper column must agree: one scale serves both.
        for e in &self.obs {
            if let ObsEntry::LowDim {
                key, layout, norm, ..
            } = e
                && options.gripper_units == dlo_config::GripperUnits::Auto
                && let Some(at) = layout.offset(StatePart::Gripper)
                && let Some(high) = norm.typical_high(at)
                && (high > crate::inputs::REGISTER_DETECT_ABOVE)
                    != (scale == GripperScale::Register)
            {
                return Err(err(format!(
                    "the gripper in `{key}` reaches {high:.3} but the action's is read as {}; set [worker] gripper_units = \"fraction\" or \"register\"",
                    scale.describe()
                )));
            }
        }
        self.gripper = scale;
        self.gripper_origin = origin;
        Ok(())
    }

    /// Every low-dimensional input has a layout of its width.
    pub fn check_layouts(&self) -> Result<()> {
        for e in &self.obs {
            if let ObsEntry::LowDim {
                key, dim, layout, ..
            } = e
                && layout.width() != *dim
            {
                return Err(ModelError::Metadata {
                    source_name: self.source.clone(),
                    what: format!(
                        "cannot tell what the {dim} values of `{key}` are ({}); say it with [worker] state_layout = [\"joints\", \"gripper\", \"material\", \"task\"] (the parts it has, in order)",
                        layout.origin
                    ),
                });
            }
        }
        Ok(())
    }

    /// The lines that say how the checkpoint's inputs are fed (printed at start-up).
    pub fn describe_inputs(&self) -> Vec<String> {
        let mut lines: Vec<String> = self
            .obs
            .iter()
            .map(|e| match e {
                ObsEntry::LowDim {
                    key, dim, layout, ..
                } => format!(
                    "input `{key}` ({dim}) = {} ({})",
                    layout.describe(),
                    layout.origin
                ),
                ObsEntry::Camera { key, camera } => format!("input `{key}` = camera {camera}"),
            })
            .collect();
        lines.push(format!(
            "gripper in {} ({})",
            self.gripper.describe(),
            self.gripper_origin
        ));
        lines
    }

    /// Warnings about inputs the checkpoint's statistics make fragile: a min–max column that
    /// hardly varied in the training data (under 1e-4, diffusion_policy's `range_eps`), so a
    /// measured value slightly off it reaches the network hugely scaled.
    pub fn input_warnings(&self) -> Vec<String> {
        self.obs
            .iter()
            .filter_map(|e| match e {
                ObsEntry::LowDim { key, norm, .. } => Some((key, norm.narrow_columns(1e-4))),
                ObsEntry::Camera { .. } => None,
            })
            .flat_map(|(key, narrow)| {
                narrow.into_iter().map(move |(i, d)| {
                    format!(
                        "input `{key}` column {i} spans only {d:.1e} in the training statistics: a measured value {d:.1e} off them reaches the network scaled by {:.1e}; retrain with `dlo-servo train` (it widens such columns) or collect data in which it varies",
                        2.0 / d.max(1e-8)
                    )
                })
            })
            .collect()
    }

    /// One action row of the network's normalised sample in the runtime's units (joints in
    /// rad, the gripper as a fraction of the stroke).
    pub fn action_from_normalized(&self, row: &[f32]) -> Vec<f64> {
        let mut a = self.action_norm.denormalize(row);
        if let Some(g) = a.get_mut(ACTION_GRIPPER) {
            *g = self.gripper.to_fraction(*g);
        }
        a
    }

    /// One action row in the runtime's units, normalised as the network sees it.
    pub fn action_to_normalized(&self, row: &[f64]) -> Vec<f32> {
        let mut a = row.to_vec();
        if let Some(g) = a.get_mut(ACTION_GRIPPER) {
            *g = self.gripper.from_fraction(*g);
        }
        self.action_norm.normalize(&a)
    }

    /// A low-dimensional input's values for `step` in the checkpoint's units, before its
    /// normalisation; None when the step lacks a part (reported by the caller).
    fn assemble(
        &self,
        layout: &StateLayout,
        step: &ObsStep,
    ) -> std::result::Result<Vec<f64>, String> {
        let mut v = Vec::with_capacity(layout.width());
        for part in &layout.parts {
            match part {
                StatePart::Joints => {
                    let j = step.joints.get(..6).ok_or("fewer than 6 joints observed")?;
                    v.extend_from_slice(j);
                }
                StatePart::Gripper => {
                    let g = step.joints.get(6).ok_or("no gripper position observed")?;
                    v.push(self.gripper.from_fraction(*g));
                }
                StatePart::Material => {
                    if step.material.len() != part.width() {
                        return Err(format!(
                            "{} material probabilities given",
                            step.material.len()
                        ));
                    }
                    v.extend(step.material.iter().map(|&p| p as f64));
                }
                StatePart::Task => {
                    if step.task.len() != part.width() {
                        return Err(format!("{} task values given", step.task.len()));
                    }
                    v.extend(step.task.iter().map(|&p| p as f64));
                }
            }
        }
        Ok(v)
    }

    /// Width of one step's observation features, given the encoders' feature width.
    pub fn obs_feature_dim(&self, camera_feature_dim: usize) -> usize {
        self.obs
            .iter()
            .map(|e| match e {
                ObsEntry::LowDim { dim, .. } => *dim,
                ObsEntry::Camera { .. } => camera_feature_dim,
            })
            .sum()
    }
}

/// One observation step as the policy consumes it.
#[derive(Debug, Clone)]
pub struct ObsStep {
    /// Joint positions (rad) and the gripper as a fraction of the stroke (the runtime's units;
    /// the policy converts the gripper to the checkpoint's).
    pub joints: Vec<f64>,
    /// Material probabilities.
    pub material: Vec<f32>,
    /// Task one-hot.
    pub task: Vec<f32>,
    /// Per camera (in `PolicySpec::cameras()` order): the normalised, cropped `(1, 3, h, w)`
    /// image, or its already computed features `(1, F)` (the previous step's, reused).
    pub cameras: Vec<CameraInput>,
}

/// A camera's input for one step.
#[derive(Debug, Clone)]
pub enum CameraInput {
    /// The prepared image (see [`crate::image::RgbImage::to_tensor`]).
    Image(Tensor),
    /// Features computed earlier by [`DiffusionPolicy::encode`] (exact reuse: the encoders are
    /// deterministic and per-sample).
    Features(Tensor),
}

/// A prefix of the action sequence held fixed while denoising (real-time chunking).
#[derive(Debug, Clone)]
pub struct Inpaint {
    /// First horizon row held.
    pub start: usize,
    /// The held rows, in the runtime's units (joints rad, gripper fraction).
    pub actions: Vec<Vec<f64>>,
}

/// What one inference produced, with its intermediate values for inspection and parity tests.
#[derive(Debug, Clone)]
pub struct Prediction {
    /// The executed actions (`n_action_steps` of them), in the runtime's units.
    pub actions: Vec<Vec<f64>>,
    /// The full normalised sample `(horizon, action_dim)`, row-major.
    pub sample: Vec<f32>,
    /// The global condition.
    pub global_cond: Vec<f32>,
    /// The camera features per step and camera (for reuse in the next inference).
    pub features: Vec<Vec<Tensor>>,
    /// ε at each denoising step (kept only when asked for).
    pub eps_trace: Vec<Vec<f32>>,
    /// x after each denoising step (kept only when asked for).
    pub x_trace: Vec<Vec<f32>>,
    /// Time in the encoders, s.
    pub encode_s: f64,
    /// Time denoising, s.
    pub denoise_s: f64,
}

/// The loaded policy.
#[derive(Debug, Clone)]
pub struct DiffusionPolicy {
    spec: PolicySpec,
    encoders: Vec<RgbEncoder>,
    unet: UNet1D,
    sampler: Sampler,
    feature_dim: usize,
}

impl DiffusionPolicy {
    /// Builds the policy from its spec and weights. The U-Net must be under `model.` (the RMB
    /// layout; the LeRobot loader renames its keys to it).
    pub fn new(spec: PolicySpec, store: &TensorStore) -> Result<Self> {
        let cameras: Vec<String> = spec.cameras().iter().map(|s| s.to_string()).collect();
        let mut encoders = Vec::with_capacity(cameras.len());
        for e in &spec.obs {
            let ObsEntry::Camera { key, .. } = e else {
                continue;
            };
            let enc = match spec.encoder_layout {
                EncoderLayout::Robomimic => RgbEncoder::load_robomimic(
                    &store.pp(format!("obs_encoder.obs_nets.{key}")),
                    spec.crop_hw,
                    spec.encoder_norm,
                )?,
                EncoderLayout::LeRobot { separate } => {
                    let scope = if separate {
                        store.pp(format!("diffusion.rgb_encoder.{}", encoders.len()))
                    } else {
                        store.pp("diffusion.rgb_encoder")
                    };
                    RgbEncoder::load_lerobot(&scope, spec.crop_hw, spec.encoder_norm)?
                }
            };
            encoders.push(enc);
        }
        let feature_dim = encoders.first().map_or(0, RgbEncoder::out_dim);
        if let Some(bad) = encoders.iter().find(|e| e.out_dim() != feature_dim) {
            return Err(ModelError::Metadata {
                source_name: spec.source.clone(),
                what: format!(
                    "camera encoders give {feature_dim} and {} features; all must agree",
                    bad.out_dim()
                ),
            });
        }
        // The global condition's width follows from the entries and the encoders' widths (read
        // from the weights); the U-Net's FiLM weights are then checked against it.
        spec.check_layouts()?;
        let mut spec = spec;
        spec.unet.global_cond_dim = spec.obs_feature_dim(feature_dim) * spec.n_obs_steps;
        if spec.image_norm.len() != cameras.len() {
            return Err(ModelError::Metadata {
                source_name: spec.source.clone(),
                what: format!(
                    "{} image normalisations for {} cameras",
                    spec.image_norm.len(),
                    cameras.len()
                ),
            });
        }
        if !spec.horizon.is_multiple_of(4)
            || spec.n_obs_steps - 1 + spec.n_action_steps > spec.horizon
        {
            return Err(ModelError::Metadata {
                source_name: spec.source.clone(),
                what: format!(
                    "horizon {} must be a multiple of 4 and hold n_obs_steps − 1 + n_action_steps = {}",
                    spec.horizon,
                    spec.n_obs_steps - 1 + spec.n_action_steps
                ),
            });
        }
        let unet = UNet1D::load(&store.pp("model"), spec.unet.clone())?;
        let sampler = spec.sampler.build();
        Ok(Self {
            spec,
            encoders,
            unet,
            sampler,
            feature_dim,
        })
    }

    /// The spec.
    pub fn spec(&self) -> &PolicySpec {
        &self.spec
    }

    /// The U-Net.
    pub fn unet(&self) -> &UNet1D {
        &self.unet
    }

    /// Opt-in reduced precision for the U-Net's convolutions ([`UNet1D::use_bf16_weights`]).
    pub fn use_bf16_weights(&mut self) -> Result<()> {
        Ok(self.unet.use_bf16_weights()?)
    }

    /// The sampler.
    pub fn sampler(&self) -> &Sampler {
        &self.sampler
    }

    /// Replaces the sampler (for example DDPM on a DDIM checkpoint in a test).
    pub fn set_sampler(&mut self, sampler: Sampler) {
        self.sampler = sampler;
    }

    /// Features of camera `camera` for a prepared image (computed on the compute pool, see
    /// [`crate::pool::on_pool`]).
    pub fn encode(&self, camera: usize, image: &Tensor) -> Result<Tensor> {
        crate::pool::on_pool(|| {
            let enc = self.encoders.get(camera).ok_or_else(|| ModelError::Input {
                name: format!("camera {camera}"),
                what: format!("the policy has {} cameras", self.encoders.len()),
            })?;
            Ok(enc.forward(image)?)
        })
    }

    /// Number of noise values one inference needs: the initial sample (plus one per DDPM step
    /// with t > 0, see [`DiffusionPolicy::predict`]).
    pub fn sample_len(&self) -> usize {
        self.spec.horizon * self.spec.action_dim
    }

    /// Noise values [`DiffusionPolicy::predict`] consumes: the initial sample, plus for DDPM one
    /// sample per step with t > 0.
    pub fn noise_len(&self) -> usize {
        let n = self.sample_len();
        match &self.sampler {
            Sampler::Ddim(_) => n,
            Sampler::Ddpm(_) => {
                n * (1 + self.sampler.timesteps().iter().filter(|t| **t > 0).count())
            }
        }
    }

    /// The global condition and per-step camera features for `steps` (oldest first).
    pub fn global_condition(&self, steps: &[ObsStep]) -> Result<(Vec<f32>, Vec<Vec<Tensor>>)> {
        if steps.len() != self.spec.n_obs_steps {
            return Err(ModelError::Input {
                name: "observations".into(),
                what: format!(
                    "{} steps given, the policy conditions on {}",
                    steps.len(),
                    self.spec.n_obs_steps
                ),
            });
        }
        // Every image of every step is encoded first, side by side on rayon's pool (one
        // encoder pass alone is too small to keep two threads busy); given features pass through.
        let mut encoded: Vec<Vec<Option<Result<Tensor>>>> = {
            use rayon::prelude::*;
            steps
                .par_iter()
                .map(|step| {
                    step.cameras
                        .par_iter()
                        .enumerate()
                        .map(|(ci, c)| {
                            Some(match c {
                                CameraInput::Image(img) => self.encode(ci, img),
                                CameraInput::Features(f) => Ok(f.clone()),
                            })
                        })
                        .collect()
                })
                .collect()
        };
        let mut cond = Vec::with_capacity(self.spec.unet.global_cond_dim);
        let mut features = Vec::with_capacity(steps.len());
        for (si, step) in steps.iter().enumerate() {
            let mut cam_i = 0;
            let mut step_feats = Vec::with_capacity(self.encoders.len());
            for e in &self.spec.obs {
                match e {
                    ObsEntry::LowDim {
                        key,
                        dim,
                        layout,
                        norm,
                    } => {
                        let raw =
                            self.spec
                                .assemble(layout, step)
                                .map_err(|what| ModelError::Input {
                                    name: format!("{key} (step {si})"),
                                    what,
                                })?;
                        let v = norm.normalize(&raw);
                        if v.len() != *dim {
                            return Err(ModelError::Input {
                                name: format!("{key} (step {si})"),
                                what: format!("{} values, the checkpoint expects {dim}", v.len()),
                            });
                        }
                        if let Some(bad) = v.iter().position(|x| !x.is_finite()) {
                            return Err(ModelError::Input {
                                name: format!("{key} (step {si})"),
                                what: format!("value {bad} is not finite"),
                            });
                        }
                        cond.extend_from_slice(&v);
                    }
                    ObsEntry::Camera { camera, .. } => {
                        let f = encoded[si]
                            .get_mut(cam_i)
                            .and_then(Option::take)
                            .ok_or_else(|| ModelError::Input {
                                name: format!("camera {camera} (step {si})"),
                                what: format!(
                                    "{} camera inputs given, the policy has {}",
                                    step.cameras.len(),
                                    self.encoders.len()
                                ),
                            })??;
                        let fv = f.flatten_all()?.to_vec1::<f32>()?;
                        if fv.len() != self.feature_dim {
                            return Err(ModelError::Input {
                                name: format!("camera {camera} features (step {si})"),
                                what: format!("{} values, expected {}", fv.len(), self.feature_dim),
                            });
                        }
                        cond.extend_from_slice(&fv);
                        step_feats.push(f);
                        cam_i += 1;
                    }
                }
            }
            features.push(step_feats);
        }
        Ok((cond, features))
    }

    /// One inference. `noise` holds the initial sample (`sample_len()` standard-normal values)
    /// followed, for DDPM, by one such block per step with t > 0. `inpaint` holds a prefix
    /// fixed before every model call and in the result. `trace` keeps ε and x of every step.
    /// Runs on the compute pool ([`crate::pool::on_pool`]).
    pub fn predict(
        &self,
        steps: &[ObsStep],
        noise: &[f32],
        inpaint: Option<&Inpaint>,
        trace: bool,
    ) -> Result<Prediction> {
        crate::pool::on_pool(|| {
            let t0 = Instant::now();
            let (global_cond, features) = self.global_condition(steps)?;
            let encode_s = t0.elapsed().as_secs_f64();
            let t1 = Instant::now();
            let n = self.sample_len();
            let ts = self.sampler.timesteps().to_vec();
            let needed = self.noise_len();
            if noise.len() < needed {
                return Err(ModelError::Input {
                    name: "noise".into(),
                    what: format!("{} values given, {needed} needed", noise.len()),
                });
            }
            let (h, a) = (self.spec.horizon, self.spec.action_dim);
            let held: Option<(usize, Vec<f32>)> = match inpaint {
                None => None,
                Some(p) => {
                    if p.start + p.actions.len() > h {
                        return Err(ModelError::Input {
                            name: "inpaint".into(),
                            what: format!(
                                "rows {}..{} exceed the horizon {h}",
                                p.start,
                                p.start + p.actions.len()
                            ),
                        });
                    }
                    let mut v = Vec::with_capacity(p.actions.len() * a);
                    for row in &p.actions {
                        if row.len() != a || row.iter().any(|x| !x.is_finite()) {
                            return Err(ModelError::Input {
                                name: "inpaint".into(),
                                what: format!("each row needs {a} finite values"),
                            });
                        }
                        v.extend(self.spec.action_to_normalized(row));
                    }
                    Some((p.start, v))
                }
            };
            let apply_hold = |x: &mut [f32]| {
                if let Some((start, v)) = &held {
                    x[start * a..start * a + v.len()].copy_from_slice(v);
                }
            };
            let dev = Device::Cpu;
            let gc = Tensor::from_vec(global_cond.clone(), (1, global_cond.len()), &dev)?;
            let prepared = self.unet.prepare(&gc)?;
            let mut x = noise[..n].to_vec();
            let mut eps_trace = Vec::new();
            let mut x_trace = Vec::new();
            let mut z_at = n;
            for &t in &ts {
                apply_hold(&mut x);
                let xt = Tensor::from_vec(x.clone(), (1, h, a), &dev)?;
                let eps = self.unet.forward(&xt, t, &prepared)?;
                let eps = eps.flatten_all()?.to_vec1::<f32>()?;
                let z = match self.sampler {
                    Sampler::Ddpm(_) if t > 0 => {
                        let z = &noise[z_at..z_at + n];
                        z_at += n;
                        Some(z)
                    }
                    _ => None,
                };
                self.sampler.step(&eps, t, &mut x, z);
                if trace {
                    eps_trace.push(eps);
                    x_trace.push(x.clone());
                }
            }
            apply_hold(&mut x);
            let first = self.spec.n_obs_steps - 1;
            let actions = (first..first + self.spec.n_action_steps)
                .map(|r| self.spec.action_from_normalized(&x[r * a..(r + 1) * a]))
                .collect();
            Ok(Prediction {
                actions,
                sample: x,
                global_cond,
                features,
                eps_trace,
                x_trace,
                encode_s,
                denoise_s: t1.elapsed().as_secs_f64(),
            })
        })
    }
}

//! `train policy`: the material–task conditioned diffusion policy, trained as diffusion_policy
//! and RoboManipBaselines train it (ε-prediction MSE over the whole horizon, DDPM noise with
//! the squared-cosine schedule over 100 steps, AdamW with cosine warm-up per batch, EMA of the
//! weights, random crops), written as a LeRobot `pretrained_model/` the runtime loads.
//!
//! Conditioning: `none` (the paper's Specialist, usually with one material and task), `task`
//! (Task-only: the task one-hot as `observation.environment_state`) or `task+material` (Oracle:
//! the material one-hot, then the task one-hot; the Estimated policy runs these weights with
//! the estimator's probabilities in the material's place).

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use std::time::Instant;

use candle_core::{Device, Tensor};
use dlo_config::{Material, Task};
use ml_worker::nn::models::unet1d::UNetSpec;
use ml_worker::normalize::{ImageNorm, Normalizer};
use ml_worker::schedulers::NoiseSchedule;
use rand::{Rng, SeedableRng};
use rand_distr::Distribution;
use serde::{Deserialize, Serialize};

use crate::batch::{PolicyBatch, PolicyBatching, Window, policy_windows};
use crate::data::{Dataset, Episode, Selection};
use crate::epochs::{EpochPlan, EpochSettings, run_epochs};
use crate::error::{Result, TrainError};
use crate::graph::policy_net::{PolicyNet, PolicyObs, PolicyShape};
use crate::optim::{AdamW, AdamWConfig, Ema};
use crate::params::Params;
use crate::progress::{EpochReport, Progress};
use crate::run_state::{
    Loaded, TrainingState, last_checkpoint, load_split, point_last, resume_if_asked, save_tensors,
    vec_tensor, write_json, write_training_state,
};

/// What the policy is conditioned on besides the observations.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum Conditioning {
    /// Nothing (Specialist).
    #[serde(rename = "none")]
    None,
    /// The task one-hot (Task-only).
    #[serde(rename = "task")]
    Task,
    /// The material one-hot and the task one-hot (Oracle; Estimated at run time).
    #[serde(rename = "task+material")]
    TaskMaterial,
}

impl std::str::FromStr for Conditioning {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        match s {
            "none" => Ok(Self::None),
            "task" => Ok(Self::Task),
            "task+material" => Ok(Self::TaskMaterial),
            other => Err(format!(
                "conditioning {other:?} is not one of none, task, task+material"
            )),
        }
    }
}

impl Conditioning {
    /// Width of the environment state (0, 3 or 7).
    pub fn env_dim(self) -> usize {
        match self {
            Self::None => 0,
            Self::Task => Task::ALL.len(),
            Self::TaskMaterial => Material::ALL.len() + Task::ALL.len(),
        }
    }

    /// The environment state of an episode: material one-hot (Oracle), then task one-hot.
    pub fn env_state(self, material: Material, task: Task) -> Vec<f64> {
        let mut v = Vec::with_capacity(self.env_dim());
        if self == Self::TaskMaterial {
            v.extend(
                Material::ALL
                    .iter()
                    .map(|&m| f64::from(u8::from(m == material))),
            );
        }
        if self != Self::None {
            v.extend(Task::ALL.iter().map(|&t| f64::from(u8::from(t == task))));
        }
        v
    }
}

/// Everything a policy training run is set by (saved beside each checkpoint as
/// `train_config.json`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PolicyTrainConfig {
    /// The preset this started from (`paper`, `sim`, `tiny`).
    pub size: String,
    /// Conditioning.
    pub conditioning: Conditioning,
    /// Only episodes of this material (Specialist).
    pub only_material: Option<Material>,
    /// Only episodes of this task (Specialist).
    pub only_task: Option<Task>,
    /// Train on episodes marked failed too.
    pub include_failed: bool,
    /// Encoder input size before cropping, [width, height].
    pub image_size: [usize; 2],
    /// Crop, [height, width] (LeRobot's order).
    pub crop_shape: [usize; 2],
    /// ResNet18 base width (64 in the paper).
    pub resnet_width: usize,
    /// GroupNorm group size in the encoders.
    pub group_size: usize,
    /// U-Net widths.
    pub down_dims: Vec<usize>,
    /// U-Net convolution width.
    pub kernel_size: usize,
    /// U-Net GroupNorm groups.
    pub n_groups: usize,
    /// Step-embedding width.
    pub diffusion_step_embed_dim: usize,
    /// Prediction horizon.
    pub horizon: usize,
    /// Observation steps.
    pub n_obs_steps: usize,
    /// Actions executed per chunk.
    pub n_action_steps: usize,
    /// Training diffusion steps.
    pub num_train_timesteps: usize,
    /// DDIM steps at inference.
    pub num_inference_steps: usize,
    /// Batch size.
    pub batch_size: usize,
    /// Epochs.
    pub epochs: usize,
    /// Stop after this many optimiser steps (a short run), if set.
    pub max_steps: Option<usize>,
    /// Base learning rate.
    pub lr: f64,
    /// Warm-up steps of the cosine schedule.
    pub warmup_steps: usize,
    /// AdamW weight decay.
    pub weight_decay: f64,
    /// Keep an EMA of the weights and save it (diffusion_policy's default).
    pub use_ema: bool,
    /// Write a checkpoint every this many epochs (and at the end).
    pub checkpoint_every: usize,
    /// Seed of every random draw.
    pub seed: u64,
}

impl PolicyTrainConfig {
    /// The paper's setting, for a machine with an accelerator: ResNet18 at full width on
    /// RoboManipBaselines' 320×240 → 288×216 crops, U-Net 256-512-1024, batch 256, lr 5e-5,
    /// 250 epochs.
    pub fn paper() -> Self {
        Self {
            size: "paper".into(),
            conditioning: Conditioning::TaskMaterial,
            only_material: None,
            only_task: None,
            include_failed: false,
            image_size: [320, 240],
            crop_shape: [216, 288],
            resnet_width: 64,
            group_size: 16,
            down_dims: vec![256, 512, 1024],
            kernel_size: 5,
            n_groups: 8,
            diffusion_step_embed_dim: 128,
            horizon: 16,
            n_obs_steps: 2,
            n_action_steps: 8,
            num_train_timesteps: 100,
            num_inference_steps: 8,
            batch_size: 256,
            epochs: 250,
            max_steps: None,
            lr: 5e-5,
            warmup_steps: 500,
            weight_decay: 1e-6,
            use_ema: true,
            checkpoint_every: 25,
            seed: 42,
        }
    }

    /// Sized for a 2-core CPU: 96×72 frames cropped to 64×88, ResNet18 at a quarter width
    /// (16–128 channels), U-Net 64-128-256, batch 32, lr 1e-4 (RoboManipBaselines' rate for its
    /// batch of 64), 6400 optimiser steps (under 2 h on a 2-core Zen 3 with the release build,
    /// about 1.05 s per step: nine epochs of the twelve cells × 8 expert episodes; 30 epochs
    /// cap a smaller dataset). Everything else is the paper's.
    pub fn sim() -> Self {
        Self {
            size: "sim".into(),
            image_size: [96, 72],
            crop_shape: [64, 88],
            resnet_width: 16,
            down_dims: vec![64, 128, 256],
            batch_size: 32,
            epochs: 30,
            max_steps: Some(6400),
            lr: 1e-4,
            warmup_steps: 200,
            checkpoint_every: 5,
            ..Self::paper()
        }
    }

    /// A few seconds on one core (tests and CI): 32×24 frames, width 4, U-Net 8-16-32.
    pub fn tiny() -> Self {
        Self {
            size: "tiny".into(),
            image_size: [32, 24],
            crop_shape: [20, 28],
            resnet_width: 4,
            group_size: 2,
            down_dims: vec![8, 16, 32],
            diffusion_step_embed_dim: 16,
            batch_size: 8,
            epochs: 2,
            lr: 1e-3,
            warmup_steps: 2,
            checkpoint_every: 1,
            ..Self::paper()
        }
    }

    /// A preset by name.
    pub fn preset(name: &str) -> Result<Self> {
        match name {
            "paper" => Ok(Self::paper()),
            "sim" => Ok(Self::sim()),
            "tiny" => Ok(Self::tiny()),
            other => Err(TrainError::Config(format!(
                "size {other:?} is not one of paper, sim, tiny"
            ))),
        }
    }

    /// Checks what the networks need of the numbers.
    pub fn validate(&self) -> Result<()> {
        let bad = |s: String| Err(TrainError::Config(s));
        let [w, h] = self.image_size;
        let [ch, cw] = self.crop_shape;
        if ch > h || cw > w || ch == 0 || cw == 0 {
            return bad(format!(
                "crop_shape {:?} (height, width) must fit image_size {:?} (width, height)",
                self.crop_shape, self.image_size
            ));
        }
        if self.down_dims.len() < 2 || !self.horizon.is_multiple_of(1 << (self.down_dims.len() - 1))
        {
            return bad(format!(
                "horizon {} must be divisible by 2^(levels−1) of down_dims {:?} (two levels at least)",
                self.horizon, self.down_dims
            ));
        }
        if self.n_obs_steps == 0 || self.n_obs_steps > self.horizon {
            return bad(format!(
                "n_obs_steps {} must be 1..=horizon",
                self.n_obs_steps
            ));
        }
        if self.n_action_steps == 0 || self.n_obs_steps - 1 + self.n_action_steps > self.horizon {
            return bad(format!(
                "n_action_steps {} with n_obs_steps {} does not fit horizon {}",
                self.n_action_steps, self.n_obs_steps, self.horizon
            ));
        }
        if self.group_size == 0 || self.n_groups == 0 {
            return bad("group_size and n_groups must be at least 1".into());
        }
        if !self.resnet_width.is_multiple_of(self.group_size)
            && self.resnet_width >= self.group_size
        {
            return bad(format!(
                "resnet_width {} must be a multiple of group_size {}",
                self.resnet_width, self.group_size
            ));
        }
        if self
            .down_dims
            .iter()
            .any(|d| !d.is_multiple_of(self.n_groups))
            || !self.down_dims[0].is_multiple_of(8)
        {
            return bad(format!(
                "down_dims {:?} must be multiples of n_groups {} (and the first of 8)",
                self.down_dims, self.n_groups
            ));
        }
        if self.batch_size == 0 || self.epochs == 0 || self.checkpoint_every == 0 {
            return bad("batch_size, epochs and checkpoint_every must be at least 1".into());
        }
        if !(self.lr > 0.0 && self.lr.is_finite()) {
            return bad(format!("lr {} must be positive", self.lr));
        }
        if self.num_inference_steps == 0 || self.num_inference_steps > self.num_train_timesteps {
            return bad("num_inference_steps must be 1..=num_train_timesteps".into());
        }
        Ok(())
    }
}

/// The network shape `cfg` gives for `cameras` cameras.
pub fn shape_for(cfg: &PolicyTrainConfig, cameras: usize) -> PolicyShape {
    {
        let s = cfg;
        PolicyShape {
            cameras,
            state_dim: 7,
            env_dim: s.conditioning.env_dim(),
            n_obs_steps: s.n_obs_steps,
            resnet_width: s.resnet_width,
            group_size: s.group_size,
            crop_hw: (s.crop_shape[0], s.crop_shape[1]),
            unet: UNetSpec {
                input_dim: 7,
                global_cond_dim: 0,
                down_dims: s.down_dims.clone(),
                kernel_size: s.kernel_size,
                n_groups: s.n_groups,
                step_embed_dim: s.diffusion_step_embed_dim,
            },
        }
    }
}

/// The normalisation statistics of the training episodes, as LeRobot keeps them.
#[derive(Debug, Clone, PartialEq)]
pub struct PolicyStats {
    /// `observation.state` min/max.
    pub state: (Vec<f64>, Vec<f64>),
    /// `action` min/max.
    pub action: (Vec<f64>, Vec<f64>),
    /// Per camera, per channel mean and std of pixel values in [0, 1] (at the training size).
    pub images: Vec<([f32; 3], [f32; 3])>,
}

impl PolicyStats {
    /// Computes them over `episodes`.
    pub fn of(episodes: &[Episode]) -> Self {
        let minmax = |pick: &dyn Fn(&Episode) -> &Vec<[f32; 7]>| {
            let (mut lo, mut hi) = (vec![f64::INFINITY; 7], vec![f64::NEG_INFINITY; 7]);
            for e in episodes {
                for row in pick(e) {
                    for i in 0..7 {
                        lo[i] = lo[i].min(row[i] as f64);
                        hi[i] = hi[i].max(row[i] as f64);
                    }
                }
            }
            (lo, hi)
        };
        let cameras = episodes.first().map_or(0, |e| e.images.len());
        let images = (0..cameras)
            .map(|c| {
                let (mut sum, mut sq, mut n) = ([0f64; 3], [0f64; 3], 0f64);
                for e in episodes {
                    for img in &e.images[c] {
                        for px in img.data.chunks_exact(3) {
                            for k in 0..3 {
                                let v = px[k] as f64 / 255.0;
                                sum[k] += v;
                                sq[k] += v * v;
                            }
                        }
                        n += (img.data.len() / 3) as f64;
                    }
                }
                let mean = sum.map(|s| s / n.max(1.0));
                let mut std = [0f32; 3];
                for k in 0..3 {
                    std[k] = (sq[k] / n.max(1.0) - mean[k] * mean[k]).max(0.0).sqrt() as f32;
                }
                (mean.map(|m| m as f32), std)
            })
            .collect();
        Self {
            state: widen_constant_columns(minmax(&|e| &e.state)),
            action: minmax(&|e| &e.action),
            images,
        }
    }

    /// The normalisers the runtime builds from these statistics.
    pub fn normalizers(&self) -> (Normalizer, Normalizer, Vec<ImageNorm>) {
        (
            Normalizer::MinMax {
                min: self.state.0.clone(),
                max: self.state.1.clone(),
            },
            Normalizer::MinMax {
                min: self.action.0.clone(),
                max: self.action.1.clone(),
            },
            self.images
                .iter()
                .map(|(mean, std)| ImageNorm::MeanStd {
                    mean: *mean,
                    std: *std,
                    eps: 1e-8,
                })
                .collect(),
        )
    }
}

/// State columns narrower than this are widened (diffusion_policy's `range_eps`).
pub const STATE_RANGE_EPS: f64 = 1e-4;

/// diffusion_policy's rule for a state column that (almost) never changes in the data (a wrist
/// joint the expert holds still): a joint's limits become its midpoint ± 1 rad, so the network
/// sees the deviation from it in radians; the gripper's (a fraction of the stroke, as `collect`
/// writes it) become its whole stroke, 0–1, which also keeps the runtime's reading of its units
/// right. Kept as they are, limits a few f32 steps
/// apart would divide a measured deviation of 1 mrad by ~1e-6 (LeRobot's MIN_MAX), a huge input
/// the network never saw. The action keeps its exact limits: a constant action column then
/// stays constant.
fn widen_constant_columns((mut lo, mut hi): (Vec<f64>, Vec<f64>)) -> (Vec<f64>, Vec<f64>) {
    for (i, (l, h)) in lo.iter_mut().zip(hi.iter_mut()).enumerate() {
        if *h - *l < STATE_RANGE_EPS {
            (*l, *h) = if i == ml_worker::policy::ACTION_GRIPPER && (0.0..=1.0).contains(l) {
                (0.0, 1.0)
            } else {
                let mid = 0.5 * (*l + *h);
                (mid - 1.0, mid + 1.0)
            };
        }
    }
    (lo, hi)
}

/// `x_t = √ᾱ_t x₀ + √(1 − ᾱ_t) ε` per batch element.
pub fn add_noise(
    schedule: &NoiseSchedule,
    clean: &Tensor,
    noise: &Tensor,
    timesteps: &[u32],
) -> Result<Tensor> {
    let b = timesteps.len();
    let a: Vec<f32> = timesteps
        .iter()
        .map(|&t| schedule.alphas_cumprod[t as usize].sqrt())
        .collect();
    let s: Vec<f32> = timesteps
        .iter()
        .map(|&t| (1.0 - schedule.alphas_cumprod[t as usize]).sqrt())
        .collect();
    let a = Tensor::from_vec(a, (b, 1, 1), &Device::Cpu)?;
    let s = Tensor::from_vec(s, (b, 1, 1), &Device::Cpu)?;
    Ok((clean.broadcast_mul(&a)? + noise.broadcast_mul(&s)?)?)
}

/// The training loss of one batch: MSE between the noise and its prediction.
pub fn denoising_loss(
    net: &PolicyNet,
    schedule: &NoiseSchedule,
    batch: &PolicyBatch,
    timesteps: &[u32],
    noise: &Tensor,
) -> Result<Tensor> {
    let noisy = add_noise(schedule, &batch.action, noise, timesteps)?;
    let obs = PolicyObs {
        state: batch.state.clone(),
        images: batch.images.clone(),
        env: batch.env.clone(),
    };
    let pred = net.predict_noise(&noisy, timesteps, &obs)?;
    Ok(candle_nn::loss::mse(&pred, noise)?)
}

/// Timesteps uniform over the schedule and standard-normal noise of `(B, horizon, 7)`.
pub fn draw_noise(
    rng: &mut rand::rngs::StdRng,
    batch: usize,
    horizon: usize,
    steps: usize,
) -> Result<(Vec<u32>, Tensor)> {
    let t: Vec<u32> = (0..batch)
        .map(|_| rng.random_range(0..steps as u32))
        .collect();
    let n: Vec<f32> = (0..batch * horizon * 7)
        .map(|_| rand_distr::StandardNormal.sample(rng))
        .collect();
    Ok((t, Tensor::from_vec(n, (batch, horizon, 7), &Device::Cpu)?))
}

/// Where a run writes and what it resumes from.
#[derive(Debug, Clone)]
pub struct PolicyRun {
    /// The training dataset.
    pub data: PathBuf,
    /// A separate validation dataset (else episodes are held out of `data`).
    pub val: Option<PathBuf>,
    /// Output directory.
    pub out: PathBuf,
    /// Continue from the last checkpoint in `out`.
    pub resume: bool,
    /// End this call after this many epochs in all (the schedule still spans the configured
    /// epochs, so a later `resume` continues the same run): training in slices of time.
    pub stop_after_epochs: Option<usize>,
    /// The settings.
    pub config: PolicyTrainConfig,
}

/// What a finished run produced.
#[derive(Debug, Clone)]
pub struct PolicyRunSummary {
    /// The last checkpoint's `pretrained_model/` (what `run --checkpoint` takes).
    pub pretrained_model: PathBuf,
    /// Optimiser steps taken in all.
    pub steps: usize,
    /// Mean training loss of the first and the last epoch run in this call.
    pub first_loss: f64,
    /// See `first_loss`.
    pub last_loss: f64,
    /// Validation loss after the last epoch.
    pub val_loss: f64,
    /// Trainable values.
    pub parameters: usize,
    /// Seconds per optimiser step (mean over this call).
    pub seconds_per_step: f64,
}

/// Trains a policy.
pub fn train(run: &PolicyRun, progress: &mut dyn Progress) -> Result<PolicyRunSummary> {
    let cfg = &run.config;
    cfg.validate()?;
    let selection = Selection {
        material: cfg.only_material,
        task: cfg.only_task,
        include_failed: cfg.include_failed,
    };
    let size = (cfg.image_size[0], cfg.image_size[1]);
    let Loaded {
        data,
        train: train_eps,
        val: val_eps,
    } = load_split(
        &run.data,
        run.val.as_deref(),
        &selection,
        size,
        cfg.seed,
        progress,
    )?;
    let stats = PolicyStats::of(&data.episodes);
    let (state_norm, action_norm, image_norm) = stats.normalizers();
    let env_norm = Normalizer::MinMax {
        min: vec![0.0; cfg.conditioning.env_dim()],
        max: vec![1.0; cfg.conditioning.env_dim()],
    };
    let cond = cfg.conditioning;
    let batching = PolicyBatching {
        horizon: cfg.horizon,
        n_obs: cfg.n_obs_steps,
        crop_hw: (cfg.crop_shape[0], cfg.crop_shape[1]),
        state_norm: &state_norm,
        action_norm: &action_norm,
        image_norm: &image_norm,
        env: if cond == Conditioning::None {
            None
        } else {
            Some(cond)
        },
        env_norm: &env_norm,
    };

    let params = Params::seeded(cfg.seed);
    let net = PolicyNet::new(&params, shape_for(cfg, data.cameras.len()))?;
    let vars = params.vars();
    let mut opt = AdamW::new(
        vars.clone(),
        AdamWConfig {
            weight_decay: cfg.weight_decay,
            ..AdamWConfig::diffusion_policy(cfg.lr)
        },
    )?;
    let mut ema = Ema::new(&vars)?;
    let schedule = NoiseSchedule::squaredcos_cap_v2(cfg.num_train_timesteps);
    let windows = policy_windows(&train_eps, cfg.horizon, cfg.n_obs_steps, cfg.n_action_steps);
    let val_windows = policy_windows(&val_eps, cfg.horizon, cfg.n_obs_steps, cfg.n_action_steps);
    if windows.is_empty() {
        return Err(TrainError::Dataset {
            path: run.data.clone(),
            what: "no training window: the episodes are shorter than the horizon allows".into(),
        });
    }
    let checkpoints = run.out.join("checkpoints");
    let first_epoch = resume_if_asked(
        run.resume,
        &checkpoints,
        &params,
        &mut opt,
        &mut ema,
        progress,
    )?;
    let plan = EpochPlan::new(
        &EpochSettings {
            seed: cfg.seed,
            batch_size: cfg.batch_size,
            epochs: cfg.epochs,
            max_steps: cfg.max_steps,
            stop_after_epochs: run.stop_after_epochs,
            lr: cfg.lr,
            warmup_steps: cfg.warmup_steps,
            use_ema: cfg.use_ema,
        },
        windows.len(),
        first_epoch,
    );
    progress.message(&format!(
        "{} parameters; {} windows, {} steps per epoch, {} steps in all",
        params.count(),
        windows.len(),
        plan.steps_per_epoch,
        plan.total_steps
    ));
    let mut first_loss = f64::NAN;
    let mut last_loss = f64::NAN;
    let mut val_loss = f64::NAN;
    let mut last_dir = None;
    let run_start = Instant::now();
    let steps_at_start = opt.steps();
    run_epochs(
        &plan,
        &windows,
        &vars,
        &mut opt,
        &mut ema,
        progress,
        |chunk, rng| {
            let batch = batching.batch(&train_eps, chunk, Some(&mut *rng))?;
            let (timesteps, noise) =
                draw_noise(rng, chunk.len(), cfg.horizon, cfg.num_train_timesteps)?;
            denoising_loss(&net, &schedule, &batch, &timesteps, &noise)
        },
        |end, trained, progress| {
            if first_loss.is_nan() {
                first_loss = end.train_loss;
            }
            last_loss = end.train_loss;
            // Validation with the weights that are saved (the EMA's, where kept).
            let current = params.snapshot()?;
            if cfg.use_ema {
                params.assign(&trained.ema.weights())?;
            }
            val_loss = validation_loss(&net, &schedule, &batching, &val_eps, &val_windows, cfg)?;
            let checkpoint = if (end.epoch + 1) % cfg.checkpoint_every == 0 || end.last {
                let dir = checkpoints.join(format!("{:04}", end.epoch + 1));
                let state = TrainingState {
                    epoch: end.epoch,
                    step: trained.opt.steps(),
                    ema_updates: trained.ema.updates(),
                };
                let saved = params.snapshot()?;
                write_checkpoint(&dir, cfg, &data, &stats, &net, &saved)?;
                write_training_state(&dir, &state, trained.opt, trained.ema, &current)?;
                point_last(&checkpoints, &dir)?;
                last_dir = Some(dir.join("pretrained_model"));
                Some(dir.join("pretrained_model"))
            } else {
                None
            };
            params.assign(&current.into_iter().collect())?;
            progress.epoch(&EpochReport {
                epoch: end.epoch,
                train_loss: end.train_loss,
                val_loss,
                val_accuracy: None,
                confusion: None,
                checkpoint,
            });
            Ok(())
        },
    )?;
    let steps_run = opt.steps() - steps_at_start;
    let pretrained_model = match last_dir {
        Some(d) => d,
        None => last_checkpoint(&checkpoints)?
            .map(|(_, d)| d.join("pretrained_model"))
            .ok_or_else(|| {
                TrainError::Config("no epoch was run and no checkpoint exists".into())
            })?,
    };
    Ok(PolicyRunSummary {
        pretrained_model,
        steps: opt.steps(),
        first_loss,
        last_loss,
        val_loss,
        parameters: params.count(),
        seconds_per_step: run_start.elapsed().as_secs_f64() / steps_run.max(1) as f64,
    })
}

/// The validation loss: center crops, and noise and timesteps from a fixed seed, so epochs are
/// compared on the same draws.
fn validation_loss(
    net: &PolicyNet,
    schedule: &NoiseSchedule,
    batching: &PolicyBatching,
    episodes: &[Episode],
    windows: &[Window],
    cfg: &PolicyTrainConfig,
) -> Result<f64> {
    let mut rng = rand::rngs::StdRng::seed_from_u64(cfg.seed ^ 0x5eed);
    let (mut sum, mut n) = (0.0, 0usize);
    for chunk in windows.chunks(cfg.batch_size) {
        let batch = batching.batch(episodes, chunk, None)?;
        let (t, noise) = draw_noise(&mut rng, chunk.len(), cfg.horizon, cfg.num_train_timesteps)?;
        let loss = denoising_loss(net, schedule, &batch, &t, &noise)?;
        sum += loss.to_scalar::<f32>()? as f64 * chunk.len() as f64;
        n += chunk.len();
    }
    Ok(sum / n.max(1) as f64)
}

/// Writes `dir/pretrained_model/` as LeRobot ≥ 0.4 lays it out: `config.json` (type diffusion),
/// `model.safetensors` (`diffusion.*`), the normaliser statistics in the processor files, and
/// `train_config.json` (this run's settings and the dataset's identity). Written into a
/// temporary directory and renamed, so a checkpoint is complete or absent.
pub fn write_checkpoint(
    dir: &Path,
    cfg: &PolicyTrainConfig,
    data: &Dataset,
    stats: &PolicyStats,
    net: &PolicyNet,
    weights: &BTreeMap<String, Tensor>,
) -> Result<()> {
    let final_dir = dir.join("pretrained_model");
    let tmp = dir.join("pretrained_model.partial");
    let _ = std::fs::remove_dir_all(&tmp);
    std::fs::create_dir_all(&tmp).map_err(|e| TrainError::file(&tmp, e))?;
    let model: HashMap<String, Tensor> = weights
        .iter()
        .map(|(k, v)| (k.clone(), v.clone()))
        .collect();
    save_tensors(&tmp.join("model.safetensors"), &model)?;
    let mut pre = HashMap::new();
    pre.insert(
        "observation.state.min".to_string(),
        vec_tensor(&stats.state.0)?,
    );
    pre.insert(
        "observation.state.max".to_string(),
        vec_tensor(&stats.state.1)?,
    );
    pre.insert("action.min".to_string(), vec_tensor(&stats.action.0)?);
    pre.insert("action.max".to_string(), vec_tensor(&stats.action.1)?);
    let mut features = serde_json::Map::new();
    features.insert(
        "observation.state".into(),
        serde_json::json!({"type": "STATE", "shape": [7]}),
    );
    let [w, h] = cfg.image_size;
    for (cam, (mean, std)) in data.cameras.iter().zip(&stats.images) {
        let key = format!("observation.images.{cam}");
        pre.insert(
            format!("{key}.mean"),
            Tensor::from_vec(mean.to_vec(), (3, 1, 1), &Device::Cpu)?,
        );
        pre.insert(
            format!("{key}.std"),
            Tensor::from_vec(std.to_vec(), (3, 1, 1), &Device::Cpu)?,
        );
        features.insert(
            key,
            serde_json::json!({"type": "VISUAL", "shape": [3, h, w]}),
        );
    }
    let mut norm_map =
        serde_json::json!({"VISUAL": "MEAN_STD", "STATE": "MIN_MAX", "ACTION": "MIN_MAX"});
    let env_dim = cfg.conditioning.env_dim();
    if env_dim > 0 {
        pre.insert(
            "observation.environment_state.min".into(),
            vec_tensor(&vec![0.0; env_dim])?,
        );
        pre.insert(
            "observation.environment_state.max".into(),
            vec_tensor(&vec![1.0; env_dim])?,
        );
        features.insert(
            "observation.environment_state".into(),
            serde_json::json!({"type": "ENV", "shape": [env_dim]}),
        );
        norm_map["ENV"] = "MIN_MAX".into();
    }
    let pre_file = "policy_preprocessor_step_3_normalizer_processor.safetensors";
    let post_file = "policy_postprocessor_step_0_unnormalizer_processor.safetensors";
    save_tensors(&tmp.join(pre_file), &pre)?;
    let post: HashMap<String, Tensor> = pre
        .iter()
        .filter(|(k, _)| k.starts_with("action."))
        .map(|(k, v)| (k.clone(), v.clone()))
        .collect();
    save_tensors(&tmp.join(post_file), &post)?;
    let features = serde_json::Value::Object(features);
    write_json(
        &tmp.join("policy_preprocessor.json"),
        &serde_json::json!({"name": "policy_preprocessor", "steps": [
            {"registry_name": "rename_observations_processor", "config": {"rename_map": {}}},
            {"registry_name": "to_batch_processor", "config": {}},
            {"registry_name": "device_processor", "config": {"device": "cpu", "float_dtype": null}},
            {"registry_name": "normalizer_processor",
             "config": {"eps": 1e-8, "features": features, "norm_map": norm_map},
             "state_file": pre_file}]}),
    )?;
    write_json(
        &tmp.join("policy_postprocessor.json"),
        &serde_json::json!({"name": "policy_postprocessor", "steps": [
            {"registry_name": "unnormalizer_processor",
             "config": {"eps": 1e-8, "features": {"action": {"type": "ACTION", "shape": [7]}}, "norm_map": norm_map},
             "state_file": post_file},
            {"registry_name": "device_processor", "config": {"device": "cpu"}}]}),
    )?;
    let spec = net.shape();
    write_json(
        &tmp.join("config.json"),
        &serde_json::json!({
            "type": "diffusion",
            "n_obs_steps": cfg.n_obs_steps,
            "input_features": features,
            "output_features": {"action": {"type": "ACTION", "shape": [7]}},
            "normalization_mapping": norm_map,
            "device": "cpu",
            "use_amp": false,
            "horizon": cfg.horizon,
            "n_action_steps": cfg.n_action_steps,
            "drop_n_last_frames": cfg.horizon - cfg.n_action_steps - cfg.n_obs_steps + 1,
            "vision_backbone": "resnet18",
            "resize_shape": [h, w],
            "crop_ratio": 1.0,
            "crop_shape": cfg.crop_shape,
            "crop_is_random": true,
            "pretrained_backbone_weights": null,
            "use_group_norm": true,
            "spatial_softmax_num_keypoints": crate::graph::policy_net::KEYPOINTS,
            "use_separate_rgb_encoder_per_camera": true,
            "down_dims": cfg.down_dims,
            "kernel_size": cfg.kernel_size,
            "n_groups": cfg.n_groups,
            "diffusion_step_embed_dim": cfg.diffusion_step_embed_dim,
            "use_film_scale_modulation": true,
            "noise_scheduler_type": "DDIM",
            "num_train_timesteps": cfg.num_train_timesteps,
            "beta_schedule": "squaredcos_cap_v2",
            "beta_start": 1e-4,
            "beta_end": 0.02,
            "prediction_type": "epsilon",
            "clip_sample": true,
            "clip_sample_range": 1.0,
            "num_inference_steps": cfg.num_inference_steps,
            "fps": data.fps,
            "dlo_group_size": spec.group_size,
            "dlo_resnet_width": spec.resnet_width,
            "dlo_conditioning": cfg.conditioning,
        }),
    )?;
    write_json(
        &tmp.join("train_config.json"),
        &serde_json::json!({"config": cfg, "dataset": data.identity}),
    )?;
    let _ = std::fs::remove_dir_all(&final_dir);
    std::fs::rename(&tmp, &final_dir).map_err(|e| TrainError::file(&final_dir, e))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_state_column_that_never_moves_is_normalised_by_its_deviation_in_radians() {
        // Wrist 2 held at −π/2 (two neighbouring f32 values), the base moving; the action alike.
        let q = -std::f32::consts::FRAC_PI_2;
        let ep = Episode {
            index: 0,
            material: Material::Cotton,
            task: Task::C,
            success: Some(true),
            state: (0..10)
                .map(|i| {
                    let w = if i % 2 == 0 { q } else { q.next_up() };
                    [0.1 * i as f32, 0.0, 0.0, 0.0, w, 0.0, 1.0]
                })
                .collect(),
            action: (0..10).map(|_| [0.0, 0.0, 0.0, 0.0, q, 0.0, 1.0]).collect(),
            images: vec![],
        };
        let stats = PolicyStats::of(&[ep]);
        let (state, action, _) = stats.normalizers();
        let base = state.normalize(&[0.9, 0.0, 0.0, 0.0, q as f64 + 1e-3, 0.0, 1.0]);
        assert!(
            (base[0] - 1.0).abs() < 1e-6,
            "a moving column keeps its limits"
        );
        // 1 mrad off the held wrist reads as about 0.001, not 1e-3 / 1e-7.
        assert!((base[4] - 1e-3).abs() < 1e-4, "{}", base[4]);
        assert!((stats.state.1[4] - stats.state.0[4] - 2.0).abs() < 1e-9);
        // The gripper, closed throughout, spans its stroke.
        assert_eq!((stats.state.0[6], stats.state.1[6]), (0.0, 1.0));
        // The action's constant column is left exact: it denormalises to the held value.
        assert_eq!(stats.action.0[4], stats.action.1[4]);
        assert_eq!(action.denormalize(&[0.0; 7])[4], q as f64);
    }
}

//! `train estimator`: the online material estimator, trained with cross-entropy on the
//! episode's material over windows of consecutive observations, and written as the runtime
//! loads it (`estimator.safetensors` + `estimator_meta.json`, format `dlo-servo-estimator-1`).
//! The paper's ablations are settings: pooling without attention (`last`, `mean`), a higher
//! dropout, and reduced encoder and LSTM widths (`projection`, `hidden`).

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use std::time::Instant;

use candle_core::Tensor;
use dlo_config::Material;
use ml_worker::nn::models::estimator_net::Pooling;
use ml_worker::normalize::ImageNorm;
use serde::{Deserialize, Serialize};

use crate::batch::{Window, estimator_batch, estimator_windows};
use crate::data::{Dataset, Episode, Selection};
use crate::epochs::{EpochPlan, EpochSettings, run_epochs};
use crate::error::{Result, TrainError};
use crate::graph::estimator_net::{EstimatorNet, EstimatorShape};
use crate::optim::{AdamW, AdamWConfig, Ema};
use crate::params::Params;
use crate::progress::{EpochReport, Progress};
use crate::run_state::{
    Loaded, TrainingState, last_checkpoint, load_split, point_last, resume_if_asked, save_tensors,
    write_json, write_training_state,
};

/// Everything an estimator training run is set by (saved as `train_config.json`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EstimatorTrainConfig {
    /// The preset this started from (`paper`, `small`, `sim`, `tiny`).
    pub size: String,
    /// Observations per window (10 in the paper).
    pub window: usize,
    /// A window ends at every this many frames.
    pub window_stride: usize,
    /// Input size before cropping, [width, height].
    pub image_size: [usize; 2],
    /// Crop, [width, height] (the estimator metadata's order; centred at run time, random in
    /// training).
    pub image_crop_size: [usize; 2],
    /// ResNet18 base width.
    pub resnet_width: usize,
    /// GroupNorm group size.
    pub group_size: usize,
    /// The Linear after each camera's trunk (the reduced encoder width), if any.
    pub projection: Option<usize>,
    /// Joint MLP width.
    pub joint_feature: usize,
    /// LSTM hidden size.
    pub hidden: usize,
    /// Attention width.
    pub attention: usize,
    /// Classifier hidden width.
    pub classifier: usize,
    /// `attention`, `last` or `mean`.
    pub pooling: String,
    /// Dropout before the classifier's output layer.
    pub dropout: f64,
    /// Batch size (windows).
    pub batch_size: usize,
    /// Epochs.
    pub epochs: usize,
    /// Stop after this many optimiser steps, if set.
    pub max_steps: Option<usize>,
    /// Base learning rate.
    pub lr: f64,
    /// Warm-up steps.
    pub warmup_steps: usize,
    /// AdamW weight decay.
    pub weight_decay: f64,
    /// A checkpoint every this many epochs (and at the end).
    pub checkpoint_every: usize,
    /// Seed of every random draw.
    pub seed: u64,
}

impl EstimatorTrainConfig {
    /// The paper's estimator: ResNet18 at full width per camera on 128×96 frames (crop
    /// 120×88), LSTM 256, attention 128, dropout 0.15.
    pub fn paper() -> Self {
        Self {
            size: "paper".into(),
            window: 10,
            window_stride: 1,
            image_size: [128, 96],
            image_crop_size: [120, 88],
            resnet_width: 64,
            group_size: 16,
            projection: None,
            joint_feature: 64,
            hidden: 256,
            attention: 128,
            classifier: 128,
            pooling: "attention".into(),
            dropout: 0.15,
            batch_size: 64,
            epochs: 50,
            max_steps: None,
            lr: 3e-4,
            warmup_steps: 200,
            weight_decay: 1e-4,
            checkpoint_every: 5,
            seed: 42,
        }
    }

    /// The paper's smallest variant (which generalised best): each camera's feature narrowed
    /// to 64 and an LSTM of 64.
    pub fn small() -> Self {
        Self {
            size: "small".into(),
            projection: Some(64),
            hidden: 64,
            attention: 32,
            classifier: 64,
            ..Self::paper()
        }
    }

    /// For a 2-core CPU: 64×48 frames cropped to 56×40, ResNet18 at a quarter width, the
    /// small variant's widths, windows ending at every 6th frame (at 10 fps the 10-frame
    /// windows still overlap; 96 episodes of 250 frames give 4041 windows, and the 8 epochs
    /// take about 30 min on a 2-core Zen 3 with the release build).
    pub fn sim() -> Self {
        Self {
            size: "sim".into(),
            window_stride: 6,
            image_size: [64, 48],
            image_crop_size: [56, 40],
            resnet_width: 16,
            projection: Some(64),
            hidden: 64,
            attention: 32,
            classifier: 64,
            batch_size: 16,
            epochs: 8,
            // 1e-3 with 50 warm-up steps stayed at the uniform prediction (loss ln 4) for four
            // epochs on the expert's twelve cells; 3e-4 after 200 left it within the first.
            lr: 3e-4,
            warmup_steps: 200,
            checkpoint_every: 2,
            ..Self::paper()
        }
    }

    /// Seconds on one core (tests and CI).
    pub fn tiny() -> Self {
        Self {
            size: "tiny".into(),
            window: 4,
            window_stride: 2,
            image_size: [32, 24],
            image_crop_size: [28, 20],
            resnet_width: 4,
            group_size: 2,
            projection: Some(16),
            joint_feature: 32,
            hidden: 32,
            attention: 16,
            classifier: 32,
            batch_size: 8,
            epochs: 8,
            lr: 1e-2,
            warmup_steps: 2,
            checkpoint_every: 1,
            ..Self::paper()
        }
    }

    /// A preset by name.
    pub fn preset(name: &str) -> Result<Self> {
        match name {
            "paper" => Ok(Self::paper()),
            "small" => Ok(Self::small()),
            "sim" => Ok(Self::sim()),
            "tiny" => Ok(Self::tiny()),
            other => Err(TrainError::Config(format!(
                "size {other:?} is not one of paper, small, sim, tiny"
            ))),
        }
    }

    /// The pooling this names.
    pub fn pooling(&self) -> Result<Pooling> {
        Pooling::parse(&self.pooling).map_err(TrainError::Config)
    }

    /// Checks the numbers.
    pub fn validate(&self) -> Result<()> {
        let bad = |s: String| Err(TrainError::Config(s));
        self.pooling()?;
        let [w, h] = self.image_size;
        let [cw, ch] = self.image_crop_size;
        if cw > w || ch > h || cw == 0 || ch == 0 {
            return bad(format!(
                "image_crop_size {:?} must fit image_size {:?} (both width, height)",
                self.image_crop_size, self.image_size
            ));
        }
        if self.group_size == 0 || self.resnet_width == 0 || self.hidden == 0 {
            return bad("group_size, resnet_width and hidden must be at least 1".into());
        }
        if self.window == 0 || self.window_stride == 0 {
            return bad("window and window_stride must be at least 1".into());
        }
        if !(0.0..1.0).contains(&self.dropout) {
            return bad(format!("dropout {} must be in [0, 1)", self.dropout));
        }
        if self.batch_size == 0 || self.epochs == 0 || self.checkpoint_every == 0 {
            return bad("batch_size, epochs and checkpoint_every must be at least 1".into());
        }
        if !(self.lr > 0.0 && self.lr.is_finite()) {
            return bad(format!("lr {} must be positive", self.lr));
        }
        Ok(())
    }
}

/// The network shape `cfg` gives for `cameras` cameras.
pub fn shape_for(cfg: &EstimatorTrainConfig, cameras: usize) -> Result<EstimatorShape> {
    Ok(EstimatorShape {
        cameras,
        resnet_width: cfg.resnet_width,
        group_size: cfg.group_size,
        projection: cfg.projection,
        joint_dim: 7,
        joint_feature: cfg.joint_feature,
        hidden: cfg.hidden,
        attention: cfg.attention,
        classifier: cfg.classifier,
        materials: Material::ALL.len(),
        pooling: cfg.pooling()?,
        dropout: cfg.dropout,
    })
}

/// Where a run writes and what it resumes from.
#[derive(Debug, Clone)]
pub struct EstimatorRun {
    /// The training dataset.
    pub data: PathBuf,
    /// A separate validation dataset (held-out episodes; else 4 % of `data`'s are held out).
    pub val: Option<PathBuf>,
    /// Output directory.
    pub out: PathBuf,
    /// Continue from the last checkpoint in `out`.
    pub resume: bool,
    /// End this call after this many epochs in all (see the policy's run).
    pub stop_after_epochs: Option<usize>,
    /// The settings.
    pub config: EstimatorTrainConfig,
}

/// Validation figures.
#[derive(Debug, Clone, PartialEq)]
pub struct Evaluation {
    /// Mean cross-entropy.
    pub loss: f64,
    /// Per-sample (per-window) accuracy.
    pub accuracy: f64,
    /// Rows true material, columns predicted.
    pub confusion: Vec<Vec<usize>>,
}

/// What a finished run produced.
#[derive(Debug, Clone)]
pub struct EstimatorRunSummary {
    /// The last checkpoint's directory (what the runtime's estimator loader takes).
    pub checkpoint: PathBuf,
    /// Optimiser steps in all.
    pub steps: usize,
    /// The last validation.
    pub validation: Evaluation,
    /// Trainable values.
    pub parameters: usize,
    /// Seconds per optimiser step (mean over this call).
    pub seconds_per_step: f64,
}

/// The images' normalisation (`minus_one_one`: `x/255·2 − 1`, networks trained from scratch).
const IMAGE_NORM: ImageNorm = ImageNorm::MinusOneToOne;

/// Per-sample accuracy and the confusion matrix of `predicted` against `truth`.
pub fn confusion(truth: &[u32], predicted: &[u32], classes: usize) -> (f64, Vec<Vec<usize>>) {
    let mut m = vec![vec![0usize; classes]; classes];
    let mut right = 0;
    for (&t, &p) in truth.iter().zip(predicted) {
        m[t as usize][p as usize] += 1;
        right += usize::from(t == p);
    }
    (right as f64 / truth.len().max(1) as f64, m)
}

/// Loss, accuracy and confusion of `net` on `windows` (center crops, no dropout).
pub fn evaluate(
    net: &EstimatorNet,
    cfg: &EstimatorTrainConfig,
    episodes: &[Episode],
    windows: &[Window],
) -> Result<Evaluation> {
    let (ch, cw) = (cfg.image_crop_size[1], cfg.image_crop_size[0]);
    let (mut loss, mut truth, mut pred) = (0.0, Vec::new(), Vec::new());
    for chunk in windows.chunks(cfg.batch_size) {
        let b = estimator_batch(episodes, chunk, cfg.window, (ch, cw), &IMAGE_NORM, None)?;
        let frames = net.frame_features(&b.images, &b.joints)?;
        let out = net.classify(&frames, None)?;
        loss += EstimatorNet::loss(&out.logits, &b.labels)?.to_scalar::<f32>()? as f64
            * chunk.len() as f64;
        pred.extend(EstimatorNet::predictions(&out.logits)?);
        truth.extend(b.labels);
    }
    let (accuracy, confusion) = confusion(&truth, &pred, Material::ALL.len());
    Ok(Evaluation {
        loss: loss / truth.len().max(1) as f64,
        accuracy,
        confusion,
    })
}

/// Trains an estimator.
pub fn train(run: &EstimatorRun, progress: &mut dyn Progress) -> Result<EstimatorRunSummary> {
    let cfg = &run.config;
    cfg.validate()?;
    // The label is the material, whether or not the episode succeeded.
    let selection = Selection {
        include_failed: true,
        ..Selection::default()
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
    let mut seen = [0usize; 4];
    for e in &train_eps {
        seen[e.material.index()] += 1;
    }
    let missing: Vec<&str> = Material::ALL
        .iter()
        .filter(|m| seen[m.index()] == 0)
        .map(|m| m.name())
        .collect();
    if !missing.is_empty() {
        progress.message(&format!(
            "warning: no training episode of {missing:?}; the estimator cannot learn to recognise it (collect with --keep-failed to keep every material's episodes)"
        ));
    }
    let params = Params::seeded(cfg.seed);
    let net = EstimatorNet::new(&params, shape_for(cfg, data.cameras.len())?)?;
    let vars = params.vars();
    let mut opt = AdamW::new(
        vars.clone(),
        AdamWConfig {
            lr: cfg.lr,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            weight_decay: cfg.weight_decay,
        },
    )?;
    // Kept so the training state has the policy's layout; the estimator saves its own weights.
    let mut ema = Ema::new(&vars)?;
    let windows = estimator_windows(&train_eps, cfg.window, cfg.window_stride);
    let val_windows = estimator_windows(&val_eps, cfg.window, cfg.window_stride);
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
            use_ema: false,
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
    let (ch, cw) = (cfg.image_crop_size[1], cfg.image_crop_size[0]);
    let mut validation = None;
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
            let b = estimator_batch(
                &train_eps,
                chunk,
                cfg.window,
                (ch, cw),
                &IMAGE_NORM,
                Some(&mut *rng),
            )?;
            let frames = net.frame_features(&b.images, &b.joints)?;
            let out = net.classify(&frames, Some(rng))?;
            EstimatorNet::loss(&out.logits, &b.labels)
        },
        |end, trained, progress| {
            let v = evaluate(&net, cfg, &val_eps, &val_windows)?;
            let checkpoint = if (end.epoch + 1) % cfg.checkpoint_every == 0 || end.last {
                let dir = checkpoints.join(format!("{:04}", end.epoch + 1));
                let weights = params.snapshot()?;
                write_checkpoint(&dir, cfg, &data, &weights)?;
                let state = TrainingState {
                    epoch: end.epoch,
                    step: trained.opt.steps(),
                    ema_updates: trained.ema.updates(),
                };
                write_training_state(&dir, &state, trained.opt, trained.ema, &weights)?;
                point_last(&checkpoints, &dir)?;
                last_dir = Some(dir.clone());
                Some(dir)
            } else {
                None
            };
            progress.epoch(&EpochReport {
                epoch: end.epoch,
                train_loss: end.train_loss,
                val_loss: v.loss,
                val_accuracy: Some(v.accuracy),
                confusion: Some(v.confusion.clone()),
                checkpoint,
            });
            validation = Some(v);
            Ok(())
        },
    )?;
    let checkpoint = match last_dir {
        Some(d) => d,
        None => last_checkpoint(&checkpoints)?
            .map(|(_, d)| d)
            .ok_or_else(|| {
                TrainError::Config("no epoch was run and no checkpoint exists".into())
            })?,
    };
    let validation = match validation {
        Some(v) => v,
        None => evaluate(&net, cfg, &val_eps, &val_windows)?,
    };
    let steps_run = opt.steps() - steps_at_start;
    Ok(EstimatorRunSummary {
        checkpoint,
        steps: opt.steps(),
        validation,
        parameters: params.count(),
        seconds_per_step: run_start.elapsed().as_secs_f64() / steps_run.max(1) as f64,
    })
}

/// Writes `dir/estimator.safetensors`, `dir/estimator_meta.json` (what the runtime's
/// estimator loader reads) and `dir/train_config.json`, each through a temporary name.
pub fn write_checkpoint(
    dir: &Path,
    cfg: &EstimatorTrainConfig,
    data: &Dataset,
    weights: &BTreeMap<String, Tensor>,
) -> Result<()> {
    std::fs::create_dir_all(dir).map_err(|e| TrainError::file(dir, e))?;
    let tensors: HashMap<String, Tensor> = weights
        .iter()
        .map(|(k, v)| (k.clone(), v.clone()))
        .collect();
    let tmp = dir.join("estimator.safetensors.partial");
    save_tensors(&tmp, &tensors)?;
    let path = dir.join("estimator.safetensors");
    std::fs::rename(&tmp, &path).map_err(|e| TrainError::file(&path, e))?;
    write_json(
        &dir.join("estimator_meta.json"),
        &serde_json::json!({
            "format": "dlo-servo-estimator-1",
            "window": cfg.window,
            "cameras": data.cameras,
            "materials": Material::NAMES,
            "image_size": cfg.image_size,
            "image_crop_size": cfg.image_crop_size,
            "image_norm": "minus_one_one",
            "joint_norm": "none",
            "gripper_units": "fraction",
            "pooling": cfg.pooling,
            "group_size": cfg.group_size,
        }),
    )?;
    write_json(
        &dir.join("train_config.json"),
        &serde_json::json!({"config": cfg, "dataset": data.identity}),
    )
}

/// Accuracy and confusion of a trained estimator checkpoint (`dir` as [`train`] writes it) on
/// every window of `data` (center crops, no dropout), with the settings it was trained with.
pub fn evaluate_checkpoint(dir: &Path, data: &Path, stride: Option<usize>) -> Result<Evaluation> {
    let cfg_path = dir.join("train_config.json");
    let text = std::fs::read(&cfg_path).map_err(|e| TrainError::file(&cfg_path, e))?;
    let v: serde_json::Value =
        serde_json::from_slice(&text).map_err(|e| TrainError::file(&cfg_path, e))?;
    let mut cfg: EstimatorTrainConfig =
        serde_json::from_value(v["config"].clone()).map_err(|e| {
            TrainError::file(
                &cfg_path,
                format!("not an estimator's training settings: {e}"),
            )
        })?;
    if let Some(s) = stride {
        cfg.window_stride = s;
    }
    let weights_path = dir.join("estimator.safetensors");
    let weights = candle_core::safetensors::load(&weights_path, &candle_core::Device::Cpu)
        .map_err(|e| TrainError::file(&weights_path, e))?;
    let selection = Selection {
        include_failed: true,
        ..Selection::default()
    };
    let ds = Dataset::load(data, &selection, (cfg.image_size[0], cfg.image_size[1]))?;
    let params = Params::with_initial(weights, 0);
    let net = EstimatorNet::new(&params, shape_for(&cfg, ds.cameras.len())?)?;
    let windows = estimator_windows(&ds.episodes, cfg.window, cfg.window_stride);
    evaluate(&net, &cfg, &ds.episodes, &windows)
}

//! RoboManipBaselines checkpoints: `policy_{last,best}.ckpt` (`torch.save(policy.state_dict())`)
//! and `model_meta_info.pkl` next to it (`docs/policy.md` §2.1).

use std::path::{Path, PathBuf};

use crate::checkpoint::pickle::{self, PyValue};
use crate::checkpoint::{load_pth, read_file};
use crate::error::{ModelError, Result};
use crate::inputs::{GripperScale, InputOptions, StateLayout};
use crate::nn::layers::NormKind;
use crate::nn::models::unet1d::UNetSpec;
use crate::normalize::{ImageNorm, Normalizer};
use crate::policy::{DiffusionPolicy, EncoderLayout, ObsEntry, PolicySpec, SamplerSpec};
use crate::weights::TensorStore;
use dlo_config::StatePart;

/// The real UR5e environment's step (RealEnvBase: `dt = 0.02` s), used when the metadata does
/// not state one.
pub const DEFAULT_ENV_DT: f64 = 0.02;

/// The files of one RMB checkpoint directory.
#[derive(Debug, Clone)]
pub struct RmbFiles {
    /// The weights.
    pub ckpt: PathBuf,
    /// The metadata.
    pub meta: PathBuf,
}

impl RmbFiles {
    /// `path` is a `.ckpt` file (the metadata is beside it) or a directory holding
    /// `policy_last.ckpt` (or `policy_best.ckpt`) and `model_meta_info.pkl`.
    pub fn locate(path: &Path) -> Result<Self> {
        let (dir, ckpt) = if path.is_dir() {
            let ckpt = ["policy_last.ckpt", "policy_best.ckpt"]
                .iter()
                .map(|n| path.join(n))
                .find(|p| p.exists())
                .ok_or_else(|| ModelError::File {
                    path: path.to_path_buf(),
                    what: "holds neither policy_last.ckpt nor policy_best.ckpt".into(),
                })?;
            (path.to_path_buf(), ckpt)
        } else {
            (
                path.parent().unwrap_or(Path::new(".")).to_path_buf(),
                path.to_path_buf(),
            )
        };
        Ok(Self {
            ckpt,
            meta: dir.join("model_meta_info.pkl"),
        })
    }
}

/// Loads the policy of an RMB checkpoint, its inputs detected.
pub fn load(path: &Path) -> Result<DiffusionPolicy> {
    load_with(path, &InputOptions::default())
}

/// Loads the policy of an RMB checkpoint with the configured input mapping.
pub fn load_with(path: &Path, options: &InputOptions) -> Result<DiffusionPolicy> {
    let files = RmbFiles::locate(path)?;
    let meta = read_meta(&files.meta)?;
    let mut spec = spec_from_meta(&meta, &files.meta.display().to_string())?;
    spec.configure_inputs(options)?;
    let store = load_pth(&files.ckpt)?;
    check_no_normalizer(&store)?;
    DiffusionPolicy::new(spec, &store)
}

/// Decodes `model_meta_info.pkl`.
pub fn read_meta(path: &Path) -> Result<PyValue> {
    let bytes = read_file(path)?;
    pickle::loads(&bytes).map_err(|e| ModelError::File {
        path: path.to_path_buf(),
        what: format!("not a readable model_meta_info pickle: {e}"),
    })
}

fn check_no_normalizer(store: &TensorStore) -> Result<()> {
    // The fork RMB uses bypasses the policy-internal normaliser; if one is stored it must be
    // the identity, or the actions would be normalised twice.
    for k in store.keys() {
        if k.starts_with("normalizer.") && k.ends_with(".scale") {
            let t = store.get_any(k)?.flatten_all()?.to_vec1::<f32>()?;
            if t.iter().any(|v| (*v - 1.0).abs() > 1e-6) {
                return Err(ModelError::Metadata {
                    source_name: store.name().to_string(),
                    what: format!(
                        "`{k}` is not the identity; this checkpoint normalises inside the policy, which RoboManipBaselines checkpoints do not"
                    ),
                });
            }
        }
    }
    Ok(())
}

/// Builds the spec from the decoded metadata.
pub fn spec_from_meta(meta: &PyValue, source: &str) -> Result<PolicySpec> {
    let err = |what: String| ModelError::Metadata {
        source_name: source.to_string(),
        what,
    };
    let get = |v: &'_ PyValue, path: &str| -> Result<PyValue> {
        let mut cur = v.clone();
        for p in path.split('/') {
            cur = cur
                .get(p)
                .cloned()
                .ok_or_else(|| err(format!("`{path}` is missing")))?;
        }
        Ok(cur)
    };
    let num = |path: &str| -> Result<f64> {
        get(meta, path)?
            .as_f64()
            .ok_or_else(|| err(format!("`{path}` is not a number")))
    };
    let usize_of = |path: &str| -> Result<usize> { Ok(num(path)? as usize) };
    let vec_of = |path: &str| -> Result<Vec<f64>> {
        get(meta, path)?
            .as_f64_vec()
            .ok_or_else(|| err(format!("`{path}` is not a list of numbers")))
    };
    let args = "policy/args";
    let policy_name = get(meta, "policy/name")?;
    if policy_name.as_str() != Some("DiffusionPolicy") {
        return Err(err(format!(
            "policy/name is {policy_name:?}; only DiffusionPolicy checkpoints are supported"
        )));
    }
    let backbone = get(meta, "policy/backbone")
        .ok()
        .and_then(|b| b.as_str().map(str::to_string));
    if backbone.as_deref().is_some_and(|b| b != "cnn") {
        return Err(err(format!(
            "policy/backbone is {backbone:?}; only the cnn (ConditionalUnet1D) backbone is supported"
        )));
    }
    let shape_meta = get(meta, &format!("{args}/shape_meta/obs"))?;
    let state_norm = norm_from(meta, "state", source)?;
    let mut obs = Vec::new();
    for key in shape_meta.keys() {
        let entry = shape_meta.get(key).expect("listed key");
        let kind = entry
            .get("type")
            .and_then(PyValue::as_str)
            .unwrap_or("low_dim");
        let shape = entry
            .get("shape")
            .and_then(PyValue::as_f64_vec)
            .ok_or_else(|| err(format!("shape_meta/obs/{key}/shape is missing")))?;
        match kind {
            "rgb" => {
                let camera = key
                    .strip_suffix("_rgb_image")
                    .ok_or_else(|| err(format!("rgb key `{key}` does not end in _rgb_image")))?;
                obs.push(ObsEntry::Camera {
                    key: key.to_string(),
                    camera: camera.to_string(),
                });
            }
            "low_dim" => {
                let dim = shape.iter().product::<f64>() as usize;
                let (layout, norm) = match key {
                    "state" => (state_layout(meta, dim, source)?, state_norm.clone()),
                    "material" | "material_probs" => (
                        StateLayout::new(vec![StatePart::Material], format!("the key `{key}`")),
                        Normalizer::Identity,
                    ),
                    "task" | "task_onehot" => (
                        StateLayout::new(vec![StatePart::Task], format!("the key `{key}`")),
                        Normalizer::Identity,
                    ),
                    other => {
                        return Err(err(format!(
                            "low-dim observation `{other}` is not one this runtime can supply (state, material, task)"
                        )));
                    }
                };
                if let Some(d) = norm.dim()
                    && d != dim
                {
                    return Err(err(format!(
                        "state statistics have {d} dimensions, shape_meta says {dim}"
                    )));
                }
                obs.push(ObsEntry::LowDim {
                    key: key.to_string(),
                    dim,
                    layout,
                    norm,
                });
            }
            other => {
                return Err(err(format!(
                    "observation `{key}` has unsupported type {other}"
                )));
            }
        }
    }
    let action_dim = get(meta, &format!("{args}/shape_meta/action/shape"))?
        .as_f64_vec()
        .and_then(|v| v.first().copied())
        .ok_or_else(|| err("policy/args/shape_meta/action/shape is missing".into()))?
        as usize;
    let n_obs_steps = usize_of(&format!("{args}/n_obs_steps"))?;
    let horizon = usize_of(&format!("{args}/horizon"))?;
    let n_action_steps = usize_of(&format!("{args}/n_action_steps"))?;
    let size = vec_of("data/image_size")?;
    if size.len() != 2 {
        return Err(err(format!(
            "data/image_size {size:?} is not [width, height]"
        )));
    }
    let crop = get(meta, &format!("{args}/crop_shape"))
        .ok()
        .and_then(|c| c.as_f64_vec());
    let image_size = (size[0] as usize, size[1] as usize);
    let has_crop = matches!(&crop, Some(c) if c.len() == 2);
    let crop_hw = match crop {
        Some(c) if c.len() == 2 => (c[0] as usize, c[1] as usize),
        // Checkpoints before 2025-04-04 have no crop.
        _ => (image_size.1, image_size.0),
    };
    let group_norm = get(meta, &format!("{args}/obs_encoder_group_norm"))
        .ok()
        .and_then(|v| v.as_bool())
        .unwrap_or(true);
    let group_size = get(meta, &format!("{args}/obs_encoder_group_size"))
        .ok()
        .and_then(|v| v.as_f64())
        .map_or(16, |v| v as usize);
    let down_dims: Vec<usize> = vec_of(&format!("{args}/down_dims"))?
        .into_iter()
        .map(|v| v as usize)
        .collect();
    let cams = obs
        .iter()
        .filter(|e| matches!(e, ObsEntry::Camera { .. }))
        .count();
    let unet = UNetSpec {
        input_dim: action_dim,
        // Set from the entries and the encoders' widths when the weights are loaded.
        global_cond_dim: 0,
        down_dims,
        kernel_size: usize_of(&format!("{args}/kernel_size"))?,
        n_groups: usize_of(&format!("{args}/n_groups"))?,
        step_embed_dim: usize_of(&format!("{args}/diffusion_step_embed_dim"))?,
    };
    if get(meta, &format!("{args}/cond_predict_scale"))
        .ok()
        .and_then(|v| v.as_bool())
        == Some(false)
    {
        return Err(err(
            "cond_predict_scale is False; only FiLM with scale and bias is supported".into(),
        ));
    }
    let sched = "policy/noise_scheduler_args";
    let scheduler = get(meta, "policy/scheduler")
        .ok()
        .and_then(|v| v.as_str().map(str::to_string))
        .unwrap_or_else(|| "ddpm".into());
    let beta_schedule = get(meta, &format!("{sched}/beta_schedule"))?
        .as_str()
        .map(str::to_string)
        .unwrap_or_default();
    let cosine = match beta_schedule.as_str() {
        "squaredcos_cap_v2" => true,
        "linear" => false,
        other => return Err(err(format!("beta_schedule {other} is not supported"))),
    };
    let prediction = get(meta, &format!("{sched}/prediction_type"))
        .ok()
        .and_then(|v| v.as_str().map(str::to_string))
        .unwrap_or_else(|| "epsilon".into());
    if prediction != "epsilon" {
        return Err(err(format!(
            "prediction_type {prediction} is not supported (epsilon only)"
        )));
    }
    let num_train_timesteps = usize_of(&format!("{sched}/num_train_timesteps"))?;
    let sampler = SamplerSpec {
        ddim: match scheduler.as_str() {
            "ddim" => true,
            "ddpm" => false,
            other => return Err(err(format!("scheduler {other} is not supported"))),
        },
        num_train_timesteps,
        // Absent (older checkpoints): diffusion_policy denoises over every training step.
        num_inference_steps: get(meta, &format!("{args}/num_inference_steps"))
            .ok()
            .and_then(|v| v.as_f64())
            .map_or(num_train_timesteps, |v| v as usize),
        cosine,
        beta_start: num(&format!("{sched}/beta_start")).unwrap_or(1e-4),
        beta_end: num(&format!("{sched}/beta_end")).unwrap_or(0.02),
        clip_sample: get(meta, &format!("{sched}/clip_sample"))
            .ok()
            .and_then(|v| v.as_bool())
            .unwrap_or(true),
    };
    let skip = num("data/skip").unwrap_or(1.0);
    let env_dt = num("env/dt").unwrap_or(DEFAULT_ENV_DT);
    let action_norm = norm_from(meta, "action", source)?;
    // Images were in [0, 1] before 2025-04-03 (`docs/policy.md` §2.1, version drift). Gaussian statistics date a
    // checkpoint before 2025-04-01, so [0, 1] for certain; no crop dates it before 2025-04-04,
    // which is [0, 1] for all but that last day.
    let zero_one = matches!(action_norm, Normalizer::Gaussian { .. }) || !has_crop;
    if zero_one && !matches!(action_norm, Normalizer::Gaussian { .. }) {
        tracing::warn!(
            "{source}: no crop_shape in the metadata dates this checkpoint before 2025-04-04; images are given in [0, 1] as RoboManipBaselines did until 2025-04-03 (a checkpoint of 2025-04-03 itself expects [-1, 1])"
        );
    }
    let image_norm = if zero_one {
        ImageNorm::ZERO_ONE
    } else {
        ImageNorm::MinusOneToOne
    };
    Ok(PolicySpec {
        source: source.to_string(),
        obs,
        action_dim,
        horizon,
        n_obs_steps,
        n_action_steps,
        image_size,
        crop_hw,
        image_norm: vec![image_norm; cams],
        encoder_norm: if group_norm {
            NormKind::Group { group_size }
        } else {
            NormKind::Batch
        },
        encoder_layout: EncoderLayout::Robomimic,
        unet,
        sampler,
        action_norm,
        action_dt: skip * env_dt,
        // Resolved by `PolicySpec::configure_inputs` from the action statistics.
        gripper: GripperScale::Fraction,
        gripper_origin: "not resolved".into(),
    })
}

/// What the `state` input holds: the trainer's recorded `state/keys` (RMB concatenates them in
/// that order), else detected from its width. An undetectable width is kept with the reason,
/// for `[worker] state_layout` to settle.
fn state_layout(meta: &PyValue, dim: usize, source: &str) -> Result<StateLayout> {
    let keys = meta
        .get("state")
        .and_then(|s| s.get("keys"))
        .and_then(PyValue::as_str_vec);
    let layout = match keys {
        Some(keys) if !keys.is_empty() => {
            StateLayout::from_keys(&keys).map_err(|what| ModelError::Metadata {
                source_name: source.to_string(),
                what,
            })?
        }
        _ => StateLayout::detect(dim).unwrap_or_else(|why| StateLayout::new(vec![], why)),
    };
    Ok(layout)
}

fn norm_from(meta: &PyValue, which: &str, source: &str) -> Result<Normalizer> {
    let err = |what: String| ModelError::Metadata {
        source_name: source.to_string(),
        what,
    };
    let m = meta
        .get(which)
        .ok_or_else(|| err(format!("`{which}` statistics are missing")))?;
    let kind = m
        .get("norm_config")
        .and_then(|c| c.get("type"))
        .and_then(PyValue::as_str)
        .unwrap_or("gaussian");
    let vec = |k: &str| -> Result<Vec<f64>> {
        m.get(k)
            .and_then(PyValue::as_f64_vec)
            .ok_or_else(|| err(format!("`{which}/{k}` is missing or not numeric")))
    };
    match kind {
        "limits" => {
            let (lo, hi) = m
                .get("norm_config")
                .map(|c| {
                    (
                        c.get("out_min").and_then(PyValue::as_f64).unwrap_or(-1.0),
                        c.get("out_max").and_then(PyValue::as_f64).unwrap_or(1.0),
                    )
                })
                .unwrap_or((-1.0, 1.0));
            if lo != -1.0 || hi != 1.0 {
                return Err(err(format!(
                    "`{which}` limits normalisation maps to [{lo}, {hi}]; the diffusion policy needs [-1, 1]"
                )));
            }
            Ok(Normalizer::limits(vec("min")?, vec("range")?))
        }
        "gaussian" => Ok(Normalizer::Gaussian {
            mean: vec("mean")?,
            std: vec("std")?,
        }),
        other => Err(err(format!(
            "`{which}` normalisation {other} is not supported"
        ))),
    }
}

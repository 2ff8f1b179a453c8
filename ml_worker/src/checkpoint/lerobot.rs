//! LeRobot diffusion checkpoints (`pretrained_model/`): `config.json`, `model.safetensors` and the
//! normaliser statistics, either in the processor files of LeRobot ≥ 0.4 (named by the
//! `state_file` entries of `policy_preprocessor.json` / `policy_postprocessor.json`) or inside
//! `model.safetensors` (≤ 0.3). The U-Net keys are mapped onto the RoboManipBaselines layout
//! (`docs/policy.md` §2.2) so one implementation serves both.

use std::path::Path;

use serde_json::Value;

use crate::checkpoint::{load_safetensors, read_file};
use crate::error::{ModelError, Result};
use crate::inputs::{GripperScale, InputOptions, StateLayout};
use crate::nn::layers::NormKind;
use crate::nn::models::unet1d::UNetSpec;
use crate::normalize::{ImageNorm, Normalizer};
use crate::policy::{DiffusionPolicy, EncoderLayout, ObsEntry, PolicySpec, SamplerSpec};
use crate::weights::TensorStore;

/// LeRobot's recording rate when a dataset does not say otherwise (RMB's converter uses 30 fps).
pub const DEFAULT_FPS: f64 = 30.0;

/// The state input LeRobot's diffusion policy reads (other `STATE` features are not its inputs).
pub const OBS_STATE: &str = "observation.state";
/// The environment-state input, conditioned on after the cameras; here the material and task.
pub const OBS_ENV_STATE: &str = "observation.environment_state";

/// Loads a LeRobot `pretrained_model` directory, its inputs detected.
pub fn load(dir: &Path) -> Result<DiffusionPolicy> {
    load_with(dir, &InputOptions::default())
}

/// Loads a LeRobot `pretrained_model` directory with the configured input mapping.
pub fn load_with(dir: &Path, options: &InputOptions) -> Result<DiffusionPolicy> {
    let cfg_path = dir.join("config.json");
    let cfg: Value =
        serde_json::from_slice(&read_file(&cfg_path)?).map_err(|e| ModelError::File {
            path: cfg_path.clone(),
            what: format!("not valid JSON: {e}"),
        })?;
    let source = cfg_path.display().to_string();
    let err = |what: String| ModelError::Metadata {
        source_name: source.clone(),
        what,
    };
    if cfg.get("type").and_then(Value::as_str) != Some("diffusion") {
        return Err(err("`type` is not \"diffusion\"".into()));
    }
    let mut store = load_safetensors(&dir.join("model.safetensors"))?;
    // Statistics: processor files (≥ 0.4) or buffers in the model (≤ 0.3).
    let stats = match processor_stats(dir, "policy_preprocessor.json", "normalizer_processor")? {
        Some(s) => s,
        None => legacy_stats(&store),
    };
    let post = processor_stats(dir, "policy_postprocessor.json", "unnormalizer_processor")?
        .unwrap_or_else(|| stats.clone());
    let uint = |k: &str| -> Result<usize> {
        cfg.get(k)
            .and_then(Value::as_u64)
            .map(|v| v as usize)
            .ok_or_else(|| err(format!("`{k}` is missing or not an integer")))
    };
    let num = |k: &str, d: f64| cfg.get(k).and_then(Value::as_f64).unwrap_or(d);
    let norm_map = cfg
        .get("normalization_mapping")
        .cloned()
        .unwrap_or(Value::Null);
    let mode = |kind: &str, default: &str| -> String {
        norm_map
            .get(kind)
            .and_then(Value::as_str)
            .unwrap_or(default)
            .to_string()
    };
    let features = cfg
        .get("input_features")
        .and_then(Value::as_object)
        .ok_or_else(|| {
            err("`input_features` is missing (configs before 2025 are not supported)".into())
        })?;
    let mut obs = Vec::new();
    let mut env_state = None;
    let mut image_norm = Vec::new();
    let mut image_shape = None;
    // LeRobot's condition order: state, then the cameras in config order (then env state).
    for (name, f) in features {
        let ty = f.get("type").and_then(Value::as_str).unwrap_or("");
        let shape = usize_list(f.get("shape")).ok_or_else(|| {
            err(format!(
                "`input_features.{name}.shape` is not a list of sizes"
            ))
        })?;
        if ty == "STATE" && name == OBS_STATE {
            let norm = low_dim_norm(&stats, name, &mode("STATE", "MIN_MAX"), &source)?;
            let dim: usize = shape.iter().product();
            obs.insert(
                0,
                ObsEntry::LowDim {
                    key: name.clone(),
                    dim,
                    layout: StateLayout::detect(dim)
                        .unwrap_or_else(|why| StateLayout::new(vec![], why)),
                    norm,
                },
            );
        } else if ty == "STATE" {
            tracing::warn!(
                "{source}: input feature `{name}` is ignored, as LeRobot's diffusion policy does (its state is `{OBS_STATE}` alone)"
            );
        } else if ty == "VISUAL" {
            let camera = name
                .strip_prefix("observation.images.")
                .unwrap_or(name)
                .trim_end_matches("_rgb")
                .to_string();
            image_norm.push(match mode("VISUAL", "MEAN_STD").as_str() {
                "MEAN_STD" => {
                    let mean = stat3(&stats, &format!("{name}.mean"), &source)?;
                    let std = stat3(&stats, &format!("{name}.std"), &source)?;
                    ImageNorm::MeanStd {
                        mean,
                        std,
                        eps: 1e-8,
                    }
                }
                "IDENTITY" => ImageNorm::MeanStd {
                    mean: [0.0; 3],
                    std: [1.0; 3],
                    eps: 0.0,
                },
                other => {
                    return Err(err(format!(
                        "image normalisation {other} is not supported (MEAN_STD, IDENTITY)"
                    )));
                }
            });
            if shape.len() != 3 {
                return Err(err(format!(
                    "`{name}` has shape {shape:?}, [3, height, width] is needed"
                )));
            }
            image_shape = Some(shape.clone());
            obs.push(ObsEntry::Camera {
                key: name.clone(),
                camera,
            });
        } else if ty == "ENV" && name == OBS_ENV_STATE {
            let dim: usize = shape.iter().product();
            let layout = StateLayout::detect_conditioning(dim).map_err(|why| {
                err(format!(
                    "`{name}`: {why}; this runtime supplies the material probabilities and the task one-hot there"
                ))
            })?;
            env_state = Some(ObsEntry::LowDim {
                key: name.clone(),
                dim,
                layout,
                norm: low_dim_norm(&stats, name, &mode("ENV", "MIN_MAX"), &source)?,
            });
        } else if ty == "ENV" {
            tracing::warn!(
                "{source}: input feature `{name}` is ignored, as LeRobot's diffusion policy does (its environment state is `{OBS_ENV_STATE}` alone)"
            );
        }
    }
    // LeRobot's condition: state, the cameras, then the environment state.
    obs.extend(env_state);
    let shape = image_shape.ok_or_else(|| err("no VISUAL input feature".into()))?;
    let (h, w) = (shape[1], shape[2]);
    // Both are [height, width] in LeRobot's config; absent (null) means the input's size.
    let crop_hw = hw_pair(&cfg, "crop_shape", &source)?.unwrap_or((h, w));
    let (rh, rw) = hw_pair(&cfg, "resize_shape", &source)?.unwrap_or((h, w));
    let image_size = (rw, rh);
    let action_dim = cfg
        .pointer("/output_features/action/shape/0")
        .and_then(Value::as_u64)
        .ok_or_else(|| err("`output_features.action.shape` is missing".into()))?
        as usize;
    let action_norm = low_dim_norm(&post, "action", &mode("ACTION", "MIN_MAX"), &source)?;
    let use_gn = cfg
        .get("use_group_norm")
        .and_then(Value::as_bool)
        .unwrap_or(true);
    let pretrained = cfg
        .get("pretrained_backbone_weights")
        .is_some_and(|v| !v.is_null());
    let encoder_norm = if use_gn && !pretrained {
        NormKind::Group {
            group_size: cfg
                .get("dlo_group_size")
                .and_then(Value::as_u64)
                .unwrap_or(16) as usize,
        }
    } else {
        NormKind::Batch
    };
    let separate = cfg
        .get("use_separate_rgb_encoder_per_camera")
        .and_then(Value::as_bool)
        .unwrap_or(false);
    if cfg
        .get("use_film_scale_modulation")
        .and_then(Value::as_bool)
        == Some(false)
    {
        return Err(err(
            "use_film_scale_modulation is false; FiLM with scale is required".into(),
        ));
    }
    let ddim = match cfg
        .get("noise_scheduler_type")
        .and_then(Value::as_str)
        .unwrap_or("DDPM")
    {
        "DDIM" => true,
        "DDPM" => false,
        other => {
            return Err(err(format!(
                "noise_scheduler_type {other} is not supported"
            )));
        }
    };
    let t_train = uint("num_train_timesteps")?;
    let sampler = SamplerSpec {
        ddim,
        num_train_timesteps: t_train,
        num_inference_steps: cfg
            .get("num_inference_steps")
            .and_then(Value::as_u64)
            .map_or(t_train, |v| v as usize),
        cosine: match cfg
            .get("beta_schedule")
            .and_then(Value::as_str)
            .unwrap_or("")
        {
            "squaredcos_cap_v2" => true,
            "linear" => false,
            other => return Err(err(format!("beta_schedule {other} is not supported"))),
        },
        beta_start: num("beta_start", 1e-4),
        beta_end: num("beta_end", 0.02),
        clip_sample: cfg
            .get("clip_sample")
            .and_then(Value::as_bool)
            .unwrap_or(true),
    };
    if cfg
        .get("prediction_type")
        .and_then(Value::as_str)
        .unwrap_or("epsilon")
        != "epsilon"
    {
        return Err(err("prediction_type must be epsilon".into()));
    }
    let down_dims = usize_list(cfg.get("down_dims"))
        .ok_or_else(|| err("`down_dims` is missing or not a list of sizes".into()))?;
    let mut spec = PolicySpec {
        source: source.clone(),
        obs,
        action_dim,
        horizon: uint("horizon")?,
        n_obs_steps: uint("n_obs_steps")?,
        n_action_steps: uint("n_action_steps")?,
        image_size,
        crop_hw,
        image_norm,
        encoder_norm,
        encoder_layout: EncoderLayout::LeRobot { separate },
        unet: UNetSpec {
            input_dim: action_dim,
            global_cond_dim: 0,
            down_dims,
            kernel_size: uint("kernel_size")?,
            n_groups: uint("n_groups")?,
            step_embed_dim: uint("diffusion_step_embed_dim")?,
        },
        sampler,
        action_norm,
        action_dt: 1.0 / num("fps", DEFAULT_FPS),
        // Resolved by `PolicySpec::configure_inputs` from the action statistics.
        gripper: GripperScale::Fraction,
        gripper_origin: "not resolved".into(),
    };
    spec.configure_inputs(options)?;
    remap_unet(&mut store);
    DiffusionPolicy::new(spec, &store)
}

/// A JSON list of non-negative integers (None when absent or anything else).
fn usize_list(v: Option<&Value>) -> Option<Vec<usize>> {
    v?.as_array()?
        .iter()
        .map(|x| x.as_u64().map(|n| n as usize))
        .collect()
}

/// A `[height, width]` entry of the config (None when absent or null).
fn hw_pair(cfg: &Value, key: &str, source: &str) -> Result<Option<(usize, usize)>> {
    let Some(v) = cfg.get(key).filter(|v| !v.is_null()) else {
        return Ok(None);
    };
    match usize_list(Some(v)).as_deref() {
        Some(&[h, w]) => Ok(Some((h, w))),
        _ => Err(ModelError::Metadata {
            source_name: source.to_string(),
            what: format!("`{key}` = {v} is not [height, width]"),
        }),
    }
}

/// Statistics of the processor step `registry` in `json` (None when the file is absent).
fn processor_stats(dir: &Path, json: &str, registry: &str) -> Result<Option<TensorStore>> {
    let path = dir.join(json);
    if !path.exists() {
        return Ok(None);
    }
    let v: Value = serde_json::from_slice(&read_file(&path)?).map_err(|e| ModelError::File {
        path: path.clone(),
        what: format!("not valid JSON: {e}"),
    })?;
    let step = v
        .get("steps")
        .and_then(Value::as_array)
        .and_then(|s| {
            s.iter()
                .find(|st| st.get("registry_name").and_then(Value::as_str) == Some(registry))
        })
        .ok_or_else(|| ModelError::File {
            path: path.clone(),
            what: format!("has no `{registry}` step"),
        })?;
    let file = step
        .get("state_file")
        .and_then(Value::as_str)
        .ok_or_else(|| ModelError::File {
            path: path.clone(),
            what: format!("the `{registry}` step names no state_file"),
        })?;
    Ok(Some(load_safetensors(&dir.join(file))?))
}

/// LeRobot ≤ 0.3 keeps the statistics as buffers in the model: `normalize_inputs.buffer_<f>.<s>`
/// and `unnormalize_outputs.buffer_action.<s>`; they are mapped to the processor naming.
fn legacy_stats(store: &TensorStore) -> TensorStore {
    let mut out = TensorStore::new(store.name(), Default::default()).expect("empty store");
    for k in store.keys() {
        for prefix in ["normalize_inputs.buffer_", "unnormalize_outputs.buffer_"] {
            if let Some(rest) = k.strip_prefix(prefix) {
                let (feat, stat) = rest.rsplit_once('.').unwrap_or((rest, ""));
                let feat = feat
                    .replacen("observation_images_", "observation.images.", 1)
                    .replacen("observation_state", "observation.state", 1);
                if let Ok(t) = store.get_any(k) {
                    out.insert(format!("{feat}.{stat}"), t);
                }
            }
        }
    }
    out
}

fn low_dim_norm(stats: &TensorStore, name: &str, mode: &str, source: &str) -> Result<Normalizer> {
    let v = |s: &str| -> Result<Vec<f64>> {
        let t = stats.get_any(&format!("{name}.{s}"))?;
        Ok(t.flatten_all()?
            .to_vec1::<f32>()?
            .into_iter()
            .map(f64::from)
            .collect())
    };
    match mode {
        "MIN_MAX" => Ok(Normalizer::MinMax {
            min: v("min")?,
            max: v("max")?,
        }),
        "MEAN_STD" => Ok(Normalizer::MeanStd {
            mean: v("mean")?,
            std: v("std")?,
        }),
        "IDENTITY" => Ok(Normalizer::Identity),
        other => Err(ModelError::Metadata {
            source_name: source.to_string(),
            what: format!("normalisation {other} of `{name}` is not supported"),
        }),
    }
}

fn stat3(stats: &TensorStore, key: &str, source: &str) -> Result<[f32; 3]> {
    let t = stats.get_any(key)?.flatten_all()?.to_vec1::<f32>()?;
    t.try_into().map_err(|t: Vec<f32>| ModelError::Metadata {
        source_name: source.to_string(),
        what: format!(
            "`{key}` has {} values, 3 (one per channel) are needed",
            t.len()
        ),
    })
}

/// Renames `diffusion.unet.*` to the RoboManipBaselines `model.*` layout (§4.3).
fn remap_unet(store: &mut TensorStore) {
    let keys: Vec<String> = store
        .keys()
        .into_iter()
        .filter(|k| k.starts_with("diffusion.unet."))
        .map(str::to_string)
        .collect();
    for k in keys {
        let t = store.remove(&k).expect("listed");
        let mut r = k["diffusion.unet.".len()..].to_string();
        r = r.replace(".conv1.block.", ".blocks.0.block.");
        r = r.replace(".conv2.block.", ".blocks.1.block.");
        for part in ["down_modules", "up_modules"] {
            for i in 0..8 {
                for p in ["weight", "bias"] {
                    r = r.replace(
                        &format!("{part}.{i}.2.{p}"),
                        &format!("{part}.{i}.2.conv.{p}"),
                    );
                }
            }
        }
        store.insert(format!("model.{r}"), t);
    }
}

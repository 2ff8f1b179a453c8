//! What every training run shares: the train/validation split, per-epoch random generators,
//! and checkpoints with the training state beside them (weights, optimiser moments, EMA, step),
//! so that `--resume` continues exactly where a run stopped.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor};
use rand::SeedableRng;
use rand::seq::SliceRandom;
use serde::{Deserialize, Serialize};

use crate::data::{Dataset, Episode, Selection};
use crate::error::{Result, TrainError};
use crate::optim::{AdamW, Ema};
use crate::params::Params;
use crate::progress::Progress;

/// Splits `episodes` into training and validation sets: RoboManipBaselines' 4 % after a seeded
/// shuffle, at least one; with fewer than five episodes every episode is in both (as RMB's split
/// overlaps when a dataset is tiny).
pub fn split(n: usize, seed: u64) -> (Vec<usize>, Vec<usize>) {
    let mut idx: Vec<usize> = (0..n).collect();
    idx.shuffle(&mut rand::rngs::StdRng::seed_from_u64(seed));
    if n < 5 {
        return (idx.clone(), idx);
    }
    let val = (n as f64 * 0.04).ceil().max(1.0) as usize;
    let train = idx[..n - val].to_vec();
    (train, idx[n - val..].to_vec())
}

/// One epoch's random generator: a resumed run draws exactly what an uninterrupted one would.
pub fn epoch_rng(seed: u64, epoch: usize) -> rand::rngs::StdRng {
    rand::rngs::StdRng::seed_from_u64(seed ^ (epoch as u64 + 1).wrapping_mul(0x9e37_79b9_7f4a_7c15))
}

/// The training state saved with each checkpoint.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct TrainingState {
    /// The epoch that ended (0-based).
    pub epoch: usize,
    /// Optimiser steps taken.
    pub step: usize,
    /// EMA updates taken.
    pub ema_updates: usize,
}

/// Writes pretty JSON.
pub fn write_json(path: &Path, v: &serde_json::Value) -> Result<()> {
    let text = serde_json::to_string_pretty(v).map_err(|e| TrainError::file(path, e))?;
    std::fs::write(path, text).map_err(|e| TrainError::file(path, e))
}

/// Writes a safetensors file.
pub fn save_tensors(path: &Path, tensors: &HashMap<String, Tensor>) -> Result<()> {
    candle_core::safetensors::save(tensors, path).map_err(|e| TrainError::file(path, e))
}

/// A 1-D f32 tensor of `v`.
pub fn vec_tensor(v: &[f64]) -> Result<Tensor> {
    let f: Vec<f32> = v.iter().map(|&x| x as f32).collect();
    Ok(Tensor::from_vec(f, v.len(), &Device::Cpu)?)
}

/// Saves the training state beside a checkpoint (`dir/training_state/`).
pub fn write_training_state(
    dir: &Path,
    state: &TrainingState,
    opt: &AdamW,
    ema: &Ema,
    current: &BTreeMap<String, Tensor>,
) -> Result<()> {
    let ts = dir.join("training_state");
    std::fs::create_dir_all(&ts).map_err(|e| TrainError::file(&ts, e))?;
    opt.save(&ts.join("optimizer.safetensors"))?;
    save_tensors(&ts.join("ema.safetensors"), &ema.weights())?;
    save_tensors(
        &ts.join("weights.safetensors"),
        &current
            .iter()
            .map(|(k, v)| (k.clone(), v.clone()))
            .collect(),
    )?;
    write_json(
        &ts.join("state.json"),
        &serde_json::to_value(state).map_err(|e| TrainError::file(&ts, e))?,
    )
}

/// The checkpoint directories under `checkpoints` with a complete training state, the
/// latest last.
pub fn last_checkpoint(checkpoints: &Path) -> Result<Option<(usize, PathBuf)>> {
    let Ok(rd) = std::fs::read_dir(checkpoints) else {
        return Ok(None);
    };
    let mut best = None;
    for e in rd.flatten() {
        let name = e.file_name().to_string_lossy().to_string();
        if let Ok(n) = name.parse::<usize>()
            && e.path().join("training_state/state.json").exists()
            && best.as_ref().is_none_or(|(b, _)| n > *b)
        {
            best = Some((n, e.path()));
        }
    }
    Ok(best.map(|(n, p)| (n - 1, p)))
}

/// Restores the training state of checkpoint `dir`.
pub fn resume_from(
    dir: &Path,
    params: &Params,
    opt: &mut AdamW,
    ema: &mut Ema,
) -> Result<TrainingState> {
    let ts = dir.join("training_state");
    let load = |name: &str| -> Result<HashMap<String, Tensor>> {
        let p = ts.join(name);
        candle_core::safetensors::load(&p, &Device::Cpu).map_err(|e| TrainError::file(&p, e))
    };
    let state_path = ts.join("state.json");
    let state: TrainingState = serde_json::from_slice(
        &std::fs::read(&state_path).map_err(|e| TrainError::file(&state_path, e))?,
    )
    .map_err(|e| TrainError::file(&state_path, e))?;
    params.assign(&load("weights.safetensors")?)?;
    opt.restore(&load("optimizer.safetensors")?, state.step)?;
    ema.restore(&load("ema.safetensors")?, state.ema_updates)?;
    Ok(state)
}

/// Points `checkpoints/last` at `dir` (LeRobot's layout).
pub fn point_last(checkpoints: &Path, dir: &Path) -> Result<()> {
    let link = checkpoints.join("last");
    let _ = std::fs::remove_file(&link);
    let target = dir.file_name().map(PathBuf::from).unwrap_or_default();
    #[cfg(unix)]
    std::os::unix::fs::symlink(&target, &link).map_err(|e| TrainError::file(&link, e))?;
    Ok(())
}

/// A run's episodes: the training dataset, and the training and validation episodes.
#[derive(Debug)]
pub struct Loaded {
    /// The training dataset (its cameras, rate and identity; every selected episode).
    pub data: Dataset,
    /// The episodes trained on.
    pub train: Vec<Episode>,
    /// The episodes validated on.
    pub val: Vec<Episode>,
}

/// Loads `data` (and `val`, whose cameras must agree) with `selection` at `size`, cameras in
/// name order (the order the runtime's loaders read them in), and splits off validation
/// episodes when there is no `val` ([`split`]).
pub fn load_split(
    data: &Path,
    val: Option<&Path>,
    selection: &Selection,
    size: (usize, usize),
    seed: u64,
    progress: &mut dyn Progress,
) -> Result<Loaded> {
    let t0 = std::time::Instant::now();
    let mut data = Dataset::load(data, selection, size)?;
    sort_cameras(&mut data);
    let val = match val {
        Some(v) => {
            let mut d = Dataset::load(v, selection, size)?;
            sort_cameras(&mut d);
            if d.cameras != data.cameras {
                return Err(TrainError::Dataset {
                    path: v.to_path_buf(),
                    what: format!(
                        "cameras {:?} differ from the training set's {:?}",
                        d.cameras, data.cameras
                    ),
                });
            }
            Some(d)
        }
        None => None,
    };
    progress.message(&format!(
        "loaded {} episodes, {} frames, cameras {:?} in {:.1} s",
        data.episodes.len(),
        data.frames(),
        data.cameras,
        t0.elapsed().as_secs_f64()
    ));
    let (train, val) = match val {
        Some(v) => (data.episodes.clone(), v.episodes),
        None => {
            let (tr, va) = split(data.episodes.len(), seed);
            if tr == va {
                progress.message("fewer than 5 episodes: validating on the training episodes");
            }
            (
                tr.iter().map(|&i| data.episodes[i].clone()).collect(),
                va.iter().map(|&i| data.episodes[i].clone()).collect(),
            )
        }
    };
    Ok(Loaded { data, train, val })
}

/// Puts a dataset's cameras (and every episode's frames with them) in name order.
fn sort_cameras(d: &mut Dataset) {
    let mut order: Vec<usize> = (0..d.cameras.len()).collect();
    order.sort_by(|&a, &b| d.cameras[a].cmp(&d.cameras[b]));
    d.cameras = order.iter().map(|&i| d.cameras[i].clone()).collect();
    for e in &mut d.episodes {
        let mut slots: Vec<Option<Vec<_>>> = std::mem::take(&mut e.images)
            .into_iter()
            .map(Some)
            .collect();
        e.images = order
            .iter()
            .map(|&i| slots[i].take().expect("once"))
            .collect();
    }
}

/// With `resume`, restores the last checkpoint's training state under `checkpoints` and returns
/// the epoch to start at (0 without one, said so).
pub fn resume_if_asked(
    resume: bool,
    checkpoints: &Path,
    params: &Params,
    opt: &mut AdamW,
    ema: &mut Ema,
    progress: &mut dyn Progress,
) -> Result<usize> {
    if !resume {
        return Ok(0);
    }
    match last_checkpoint(checkpoints)? {
        Some((epoch, dir)) => {
            let state = resume_from(&dir, params, opt, ema)?;
            progress.message(&format!(
                "resumed from {} (epoch {}, step {})",
                dir.display(),
                state.epoch + 1,
                state.step
            ));
            Ok(epoch + 1)
        }
        None => {
            progress.message("--resume: no checkpoint yet, starting afresh");
            Ok(0)
        }
    }
}

//! The open-loop action error of a policy checkpoint on a dataset's episodes, through the
//! runtime's own loader and inference kernels: at every `stride`-th frame the policy sees the
//! recorded observations (that frame and the one before, as the training windows hold them),
//! one DDIM sample is drawn, and the actions the runtime would execute (rows
//! `n_obs_steps − 1 …`, `n_action_steps` of them) are compared with the demonstration's.
//!
//! diffusion_policy logs the same figure while it trains (`train_action_mse_error`); it tells
//! a policy that has not learned the demonstrations (so no closed-loop trial can succeed) from
//! one that has, without a simulator. Beside it stands the error of holding the newest observed
//! state for the whole chunk: a policy that does not beat it has not learned where the arm goes.

use std::path::{Path, PathBuf};

use dlo_config::{Material, Task};
use ml_worker::policy::{CameraInput, ObsStep};
use rand::SeedableRng;
use rand_distr::{Distribution, StandardNormal};

use crate::data::{Dataset, Episode, Selection};
use crate::error::{Result, TrainError};

/// Columns of an action: six joints (rad) and the gripper (fraction of its stroke).
pub const ACTION_COLUMNS: usize = 7;

/// Squared and largest errors of predicted actions against demonstrated ones, per column.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ActionError {
    /// Observation windows the policy was run on.
    pub windows: usize,
    /// Action rows compared.
    pub rows: usize,
    policy_sq: [f64; ACTION_COLUMNS],
    hold_sq: [f64; ACTION_COLUMNS],
    policy_max: [f64; ACTION_COLUMNS],
}

impl ActionError {
    /// Adds one compared row: the policy's `predicted` action, the demonstration's `demo`, and
    /// `held`, the newest observed state the window started from.
    pub fn add(&mut self, predicted: &[f64], demo: &[f32; 7], held: &[f32; 7]) {
        for j in 0..ACTION_COLUMNS {
            let e = predicted[j] - demo[j] as f64;
            let h = held[j] as f64 - demo[j] as f64;
            self.policy_sq[j] += e * e;
            self.hold_sq[j] += h * h;
            self.policy_max[j] = self.policy_max[j].max(e.abs());
        }
        self.rows += 1;
    }

    /// Adds everything `other` holds.
    pub fn merge(&mut self, other: &ActionError) {
        self.windows += other.windows;
        self.rows += other.rows;
        for j in 0..ACTION_COLUMNS {
            self.policy_sq[j] += other.policy_sq[j];
            self.hold_sq[j] += other.hold_sq[j];
            self.policy_max[j] = self.policy_max[j].max(other.policy_max[j]);
        }
    }

    /// Root-mean-square error of the policy's actions per column (NaN without rows).
    pub fn policy_rms(&self) -> [f64; ACTION_COLUMNS] {
        self.rms(&self.policy_sq)
    }

    /// Root-mean-square error of holding the newest observed state, per column.
    pub fn hold_rms(&self) -> [f64; ACTION_COLUMNS] {
        self.rms(&self.hold_sq)
    }

    /// The policy's largest error per column.
    pub fn policy_max(&self) -> [f64; ACTION_COLUMNS] {
        self.policy_max
    }

    fn rms(&self, sq: &[f64; ACTION_COLUMNS]) -> [f64; ACTION_COLUMNS] {
        let n = self.rows as f64;
        std::array::from_fn(|j| (sq[j] / n).sqrt())
    }
}

/// A checkpoint's open-loop error on a dataset, per cell and over all.
#[derive(Debug, Clone)]
pub struct PolicyEvaluation {
    /// The `pretrained_model/` directory evaluated.
    pub checkpoint: PathBuf,
    /// Per (material, task) cell the dataset holds, in the tables' order (materials, then
    /// tasks).
    pub cells: Vec<(Material, Task, ActionError)>,
    /// Over every cell.
    pub total: ActionError,
}

/// The `pretrained_model/` directory of `dir`: itself, or `dir/pretrained_model` for a
/// checkpoint directory (`OUT/checkpoints/NNNN`, `OUT/checkpoints/last`).
pub fn pretrained_model_dir(dir: &Path) -> PathBuf {
    let inner = dir.join("pretrained_model");
    if !dir.join("config.json").exists() && inner.join("config.json").exists() {
        inner
    } else {
        dir.to_path_buf()
    }
}

/// Runs the checkpoint in `dir` on every `stride`-th frame of every episode of `data`
/// (failed ones included), the DDIM noise drawn from `seed`.
pub fn evaluate_checkpoint(
    dir: &Path,
    data: &Path,
    stride: usize,
    seed: u64,
) -> Result<PolicyEvaluation> {
    if stride == 0 {
        return Err(TrainError::Config(
            "the frame stride must be at least 1".into(),
        ));
    }
    let checkpoint = pretrained_model_dir(dir);
    let policy = ml_worker::checkpoint::lerobot::load(&checkpoint)?;
    let spec = policy.spec().clone();
    let selection = Selection {
        include_failed: true,
        ..Selection::default()
    };
    let ds = Dataset::load(data, &selection, spec.image_size)?;
    let cameras: Vec<usize> = spec
        .cameras()
        .iter()
        .map(|c| {
            ds.cameras.iter().position(|d| d == c).ok_or_else(|| TrainError::Dataset {
                path: data.to_path_buf(),
                what: format!(
                    "the policy sees camera {c}, the dataset has {:?}; evaluate on a dataset recorded with the policy's cameras",
                    ds.cameras
                ),
            })
        })
        .collect::<Result<_>>()?;
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    let mut cells: Vec<(Material, Task, ActionError)> = Vec::new();
    let first = spec.n_obs_steps - 1;
    let a = spec.action_dim;
    for ep in &ds.episodes {
        let at = match cells
            .iter()
            .position(|(m, t, _)| (*m, *t) == (ep.material, ep.task))
        {
            Some(i) => i,
            None => {
                cells.push((ep.material, ep.task, ActionError::default()));
                cells.len() - 1
            }
        };
        let cell = &mut cells[at].2;
        for t in (0..ep.len()).step_by(stride) {
            let steps = observation_steps(ep, t, spec.n_obs_steps, &cameras, &spec)?;
            let noise: Vec<f32> = (0..policy.noise_len())
                .map(|_| StandardNormal.sample(&mut rng))
                .collect();
            let p = policy.predict(&steps, &noise, None, false)?;
            cell.windows += 1;
            let rows = spec.n_action_steps.min(ep.len() - t);
            for i in 0..rows {
                let r = first + i;
                let row = spec.action_from_normalized(&p.sample[r * a..(r + 1) * a]);
                cell.add(&row, &ep.action[t + i], &ep.state[t]);
            }
        }
    }
    cells.sort_by_key(|(m, t, _)| (m.index(), t.index()));
    let mut total = ActionError::default();
    for (_, _, c) in &cells {
        total.merge(c);
    }
    Ok(PolicyEvaluation {
        checkpoint,
        cells,
        total,
    })
}

/// The policy's observation steps ending at frame `t` (oldest first; frames before the
/// episode repeat its first, as in training), the episode's own material and task as condition.
fn observation_steps(
    ep: &Episode,
    t: usize,
    n_obs: usize,
    cameras: &[usize],
    spec: &ml_worker::policy::PolicySpec,
) -> Result<Vec<ObsStep>> {
    let mut material = vec![0.0f32; Material::ALL.len()];
    material[ep.material.index()] = 1.0;
    let mut task = vec![0.0f32; Task::ALL.len()];
    task[ep.task.index()] = 1.0;
    (0..n_obs)
        .map(|k| {
            let f = t.saturating_sub(n_obs - 1 - k);
            let images = cameras
                .iter()
                .enumerate()
                .map(|(i, &c)| {
                    ep.images[c][f]
                        .to_tensor(spec.image_size, spec.crop_hw, &spec.image_norm[i])
                        .map(CameraInput::Image)
                })
                .collect::<ml_worker::Result<Vec<_>>>()?;
            Ok(ObsStep {
                joints: ep.state[f].iter().map(|&v| v as f64).collect(),
                material: material.clone(),
                task: task.clone(),
                cameras: images,
            })
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn errors_are_root_mean_squares_per_column_and_merge() {
        let mut e = ActionError::default();
        let demo = [1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.5];
        let held = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.5];
        e.add(&[1.3, 0.0, 0.0, 0.0, 0.0, 0.0, 0.5], &demo, &held);
        e.add(&[0.6, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0], &demo, &held);
        // Column 0: errors 0.3 and −0.4, so √((0.09 + 0.16)/2); the gripper's 0 and −0.5 alike.
        let rms = e.policy_rms();
        assert!((rms[0] - (0.125f64).sqrt()).abs() < 1e-6);
        assert!((rms[6] - (0.125f64).sqrt()).abs() < 1e-6);
        assert_eq!(rms[1], 0.0);
        assert!((e.policy_max()[0] - 0.4).abs() < 1e-6);
        // Holding 0 where the demonstration is at 1: error 1 on both rows.
        assert!((e.hold_rms()[0] - 1.0).abs() < 1e-12);
        assert_eq!(e.hold_rms()[6], 0.0);

        let mut f = ActionError {
            windows: 1,
            ..ActionError::default()
        };
        f.add(&[1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.5], &demo, &held);
        let mut all = e.clone();
        all.merge(&f);
        assert_eq!((all.windows, all.rows), (1, 3));
        // (0.09 + 0.16 + 0)/3.
        assert!((all.policy_rms()[0] - (0.25f64 / 3.0).sqrt()).abs() < 1e-6);
        assert!((all.policy_max()[0] - 0.4).abs() < 1e-6);
        assert!(ActionError::default().policy_rms()[0].is_nan());
    }
}

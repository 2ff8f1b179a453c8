//! Training samples and their batches.
//!
//! Policy samples are diffusion_policy's windows (RoboManipBaselines uses the same): a window of
//! `horizon` frames may start up to `n_obs_steps − 1` frames before an episode and end up to
//! `n_action_steps − 1` frames after it, indices clipped to the episode (the first and last
//! frames repeat). Estimator samples are windows of `window` frames ending at every frame, the
//! first frame standing in for frames before the episode, as the runtime's estimator fills its
//! window at start-up.

use candle_core::{Device, Tensor};
use ml_worker::image::RgbImage;
use ml_worker::normalize::{ImageNorm, Normalizer};
use rand::Rng;

use crate::data::Episode;
use crate::error::Result;
use crate::policy::Conditioning;

/// A window: an episode and the frame it starts at (may be negative).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Window {
    /// Index into the dataset's episodes.
    pub episode: usize,
    /// First frame (clipped to the episode when read).
    pub start: isize,
}

impl Window {
    /// The frame index of window step `i`, clipped to the episode of `len` frames.
    pub fn frame(&self, i: usize, len: usize) -> usize {
        (self.start + i as isize).clamp(0, len as isize - 1) as usize
    }
}

/// diffusion_policy's `create_indices` windows over `episodes`.
pub fn policy_windows(
    episodes: &[Episode],
    horizon: usize,
    n_obs: usize,
    n_action: usize,
) -> Vec<Window> {
    let mut out = Vec::new();
    for (e, ep) in episodes.iter().enumerate() {
        let first = -(n_obs as isize - 1);
        let last = ep.len() as isize - horizon as isize + n_action as isize - 1;
        out.extend((first..=last).map(|start| Window { episode: e, start }));
    }
    out
}

/// Estimator windows of `window` frames ending at every `stride`-th frame of each episode.
pub fn estimator_windows(episodes: &[Episode], window: usize, stride: usize) -> Vec<Window> {
    let mut out = Vec::new();
    for (e, ep) in episodes.iter().enumerate() {
        let mut end = 0;
        while end < ep.len() {
            out.push(Window {
                episode: e,
                start: end as isize - window as isize + 1,
            });
            end += stride.max(1);
        }
    }
    out
}

/// Where a crop of `crop_hw` sits in an image of `(width, height)`: uniform over the valid
/// offsets (diffusion_policy's `CropRandomizer` in training) or centred as torchvision's
/// `center_crop` (evaluation, and the runtime).
pub fn crop_offset(
    size: (usize, usize),
    crop_hw: (usize, usize),
    rng: Option<&mut rand::rngs::StdRng>,
) -> (usize, usize) {
    let (h_free, w_free) = (size.1 - crop_hw.0, size.0 - crop_hw.1);
    match rng {
        Some(r) => (r.random_range(0..=h_free), r.random_range(0..=w_free)),
        None => {
            // The rounding of the runtime's center crop (`RgbImage::view`).
            (
                round_half_even(h_free as f64 / 2.0),
                round_half_even(w_free as f64 / 2.0),
            )
        }
    }
}

fn round_half_even(x: f64) -> usize {
    let r = x.round();
    if (x - x.trunc()).abs() == 0.5 && (r as i64) % 2 != 0 {
        (r - 1.0) as usize
    } else {
        r as usize
    }
}

/// Appends the normalised `(3, ch, cw)` crop of `img` at `(top, left)` to `out`.
pub fn push_crop(
    out: &mut Vec<f32>,
    img: &RgbImage,
    top: usize,
    left: usize,
    crop_hw: (usize, usize),
    norm: &ImageNorm,
) {
    let (ch, cw) = crop_hw;
    for c in 0..3 {
        for y in 0..ch {
            let row = ((top + y) * img.width + left) * 3;
            out.extend((0..cw).map(|x| norm.apply(img.data[row + x * 3 + c], c)));
        }
    }
}

/// A policy batch, normalised.
#[derive(Debug, Clone)]
pub struct PolicyBatch {
    /// `(B, To, 7)`.
    pub state: Tensor,
    /// Per camera `(B, To, 3, ch, cw)`.
    pub images: Vec<Tensor>,
    /// `(B, To, E)` when conditioned.
    pub env: Option<Tensor>,
    /// `(B, horizon, 7)`.
    pub action: Tensor,
}

/// How a policy batch is assembled.
#[derive(Debug, Clone)]
pub struct PolicyBatching<'a> {
    /// Prediction horizon.
    pub horizon: usize,
    /// Observation steps.
    pub n_obs: usize,
    /// Encoder input crop, (height, width).
    pub crop_hw: (usize, usize),
    /// State normalisation.
    pub state_norm: &'a Normalizer,
    /// Action normalisation.
    pub action_norm: &'a Normalizer,
    /// Per camera image normalisation.
    pub image_norm: &'a [ImageNorm],
    /// What the environment state holds (None: no environment state).
    pub env: Option<Conditioning>,
    /// Its normalisation.
    pub env_norm: &'a Normalizer,
}

impl PolicyBatching<'_> {
    /// The batch of `windows`; `rng` draws random crops (training), None centres them.
    pub fn batch(
        &self,
        episodes: &[Episode],
        windows: &[Window],
        mut rng: Option<&mut rand::rngs::StdRng>,
    ) -> Result<PolicyBatch> {
        let b = windows.len();
        let cameras = episodes[0].images.len();
        let (mut state, mut action, mut env) = (Vec::new(), Vec::new(), Vec::new());
        let mut images = vec![Vec::new(); cameras];
        let mut env_dim = 0;
        for w in windows {
            let ep = &episodes[w.episode];
            for i in 0..self.n_obs {
                let f = w.frame(i, ep.len());
                let s: Vec<f64> = ep.state[f].iter().map(|&v| v as f64).collect();
                state.extend(self.state_norm.normalize(&s));
                for (c, out) in images.iter_mut().enumerate() {
                    let img = &ep.images[c][f];
                    let (top, left) =
                        crop_offset((img.width, img.height), self.crop_hw, rng.as_deref_mut());
                    push_crop(out, img, top, left, self.crop_hw, &self.image_norm[c]);
                }
                if let Some(c) = self.env {
                    let e = c.env_state(ep.material, ep.task);
                    env_dim = e.len();
                    env.extend(self.env_norm.normalize(&e));
                }
            }
            for i in 0..self.horizon {
                let f = w.frame(i, ep.len());
                let a: Vec<f64> = ep.action[f].iter().map(|&v| v as f64).collect();
                action.extend(self.action_norm.normalize(&a));
            }
        }
        let dev = Device::Cpu;
        let (ch, cw) = self.crop_hw;
        Ok(PolicyBatch {
            state: Tensor::from_vec(state, (b, self.n_obs, 7), &dev)?,
            images: images
                .into_iter()
                .map(|v| Tensor::from_vec(v, (b, self.n_obs, 3, ch, cw), &dev))
                .collect::<candle_core::Result<Vec<_>>>()?,
            env: if self.env.is_some() {
                Some(Tensor::from_vec(env, (b, self.n_obs, env_dim), &dev)?)
            } else {
                None
            },
            action: Tensor::from_vec(action, (b, self.horizon, 7), &dev)?,
        })
    }
}

/// An estimator batch.
#[derive(Debug, Clone)]
pub struct EstimatorBatch {
    /// Per camera `(B, W, 3, ch, cw)`.
    pub images: Vec<Tensor>,
    /// `(B, W, 7)`: joints in rad and the gripper 0–1, as the runtime feeds them.
    pub joints: Tensor,
    /// The material of each window.
    pub labels: Vec<u32>,
}

/// The estimator batch of `windows` (`window` frames each); `rng` draws random crops.
pub fn estimator_batch(
    episodes: &[Episode],
    windows: &[Window],
    window: usize,
    crop_hw: (usize, usize),
    norm: &ImageNorm,
    mut rng: Option<&mut rand::rngs::StdRng>,
) -> Result<EstimatorBatch> {
    let b = windows.len();
    let cameras = episodes[0].images.len();
    let mut images = vec![Vec::new(); cameras];
    let mut joints = Vec::with_capacity(b * window * 7);
    let mut labels = Vec::with_capacity(b);
    for w in windows {
        let ep = &episodes[w.episode];
        labels.push(ep.material.index() as u32);
        for i in 0..window {
            let f = w.frame(i, ep.len());
            joints.extend_from_slice(&ep.state[f]);
            for (c, out) in images.iter_mut().enumerate() {
                let img = &ep.images[c][f];
                let (top, left) = crop_offset((img.width, img.height), crop_hw, rng.as_deref_mut());
                push_crop(out, img, top, left, crop_hw, norm);
            }
        }
    }
    let dev = Device::Cpu;
    let (ch, cw) = crop_hw;
    Ok(EstimatorBatch {
        images: images
            .into_iter()
            .map(|v| Tensor::from_vec(v, (b, window, 3, ch, cw), &dev))
            .collect::<candle_core::Result<Vec<_>>>()?,
        joints: Tensor::from_vec(joints, (b, window, 7), &dev)?,
        labels,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use dlo_config::{Material, Task};

    fn episode(len: usize) -> Episode {
        Episode {
            index: 0,
            material: Material::Cotton,
            task: Task::C,
            success: Some(true),
            state: (0..len).map(|i| [i as f32; 7]).collect(),
            action: (0..len).map(|i| [i as f32; 7]).collect(),
            images: vec![],
        }
    }

    #[test]
    fn policy_windows_pad_as_diffusion_policy() {
        // L = 20, horizon 16, To 2, Ta 8: starts −1 … 11, L − 7 = 13 windows.
        let w = policy_windows(&[episode(20)], 16, 2, 8);
        assert_eq!(w.len(), 13);
        assert_eq!(w[0].start, -1);
        assert_eq!(w[12].start, 11);
        assert_eq!(w[0].frame(0, 20), 0);
        assert_eq!(w[12].frame(15, 20), 19);
    }

    #[test]
    fn estimator_windows_end_at_every_frame() {
        let w = estimator_windows(&[episode(12)], 10, 1);
        assert_eq!(w.len(), 12);
        assert_eq!(w[0].start, -9);
        assert_eq!(w[0].frame(0, 12), 0);
        assert_eq!(w[11].frame(9, 12), 11);
        assert_eq!(estimator_windows(&[episode(12)], 10, 4).len(), 3);
    }

    #[test]
    fn center_crop_matches_torchvision_rounding() {
        // (72 − 64)/2 = 4; (96 − 87)/2 = 4.5 → 4 (half to even).
        assert_eq!(crop_offset((96, 72), (64, 87), None), (4, 4));
        assert_eq!(crop_offset((96, 72), (63, 85), None), (4, 6));
    }
}

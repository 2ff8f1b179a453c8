//! The online material estimator (`docs/policy.md` §4): per observation a ResNet18
//! feature (global average pool) per camera and an MLP on the joint state, concatenated and fed
//! to a single-layer LSTM over the last observations (zero initial state), attention pooling over
//! its outputs, and an MLP to the material logits.
//!
//! Key layout (PyTorch module names of the reference estimator, `tools/policy_reference.py, `MaterialEstimator``):
//! `image_encoders.<i>.*` (torchvision ResNet18 names, BatchNorm or GroupNorm), `joint_mlp.{0,2}`,
//! `lstm.{weight,bias}_{ih,hh}_l0` (gates i, f, g, o), attention either additive
//! (`attn.0` Linear(H, A), tanh, `attn.2` Linear(A, 1, bias=False)) or linear (`attn` Linear(H, 1)),
//! and `classifier.{0,3}` (Linear, ReLU, Dropout, Linear). Every width is read from the weights.
//! When the classifier's input is 2H it sees `[context, h_T]`.
//!
//! The paper's ablations load too: without attention pooling the context is the LSTM's last
//! hidden state or its mean over the window ([`Pooling`], which the metadata names, since no
//! key tells them apart), and a reduced encoder width is a Linear after each camera's ResNet
//! (`image_projections.<i>`, detected by its keys) that narrows the LSTM's input.

use candle_core::{D, Device, Module, Tensor};
use candle_nn::Linear;

use crate::error::{ModelError, Result};
use crate::nn::layers::lstm::{LstmState, SplitLstm};
use crate::nn::layers::{NormKind, linear, softmax_last};
use crate::nn::models::resnet::{ResNet18, ResNetKeys};
use crate::weights::Scope;

/// How the LSTM's outputs over the window become one context vector.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Pooling {
    /// Attention pooling (`attn.*` keys): `Σ_t α_t h_t`.
    Attention,
    /// The last hidden state `h_T` (no attention).
    Last,
    /// The mean of the hidden states over the window (no attention).
    Mean,
}

impl Pooling {
    /// The pooling a metadata file names: `attention`, `last` or `mean`.
    pub fn parse(name: &str) -> std::result::Result<Self, String> {
        match name {
            "attention" => Ok(Self::Attention),
            "last" => Ok(Self::Last),
            "mean" => Ok(Self::Mean),
            other => Err(format!(
                "pooling {other:?} is not one of attention, last, mean"
            )),
        }
    }
}

/// How the attention scores are computed.
#[derive(Debug, Clone)]
enum Attention {
    /// `vᵀ tanh(W h + b)`.
    Additive { w: Linear, v: Linear },
    /// `wᵀ h + b`.
    Linear(Linear),
}

/// A camera's trunk output, globally average-pooled (torchvision's `AdaptiveAvgPool2d(1)`) and
/// flattened, then projected where the estimator narrows it: `(1, width)`.
fn camera_features(
    trunk: &ResNet18,
    projection: Option<&Linear>,
    image: &Tensor,
) -> candle_core::Result<Tensor> {
    let pooled = trunk.forward(image)?.mean(D::Minus1)?.mean(D::Minus1)?;
    match projection {
        Some(p) => p.forward(&pooled),
        None => Ok(pooled),
    }
}

/// The LSTM's run over a window's older frames ([`EstimatorNet::window_prefix`]).
#[derive(Debug, Clone)]
pub struct WindowPrefix {
    /// Their hidden states, oldest first (steps × hidden).
    hidden: Vec<f32>,
    /// The state after the last of them.
    state: LstmState,
}

/// The estimator's output for one window.
#[derive(Debug, Clone, PartialEq)]
pub struct Estimate {
    /// Material probabilities (softmax of the logits).
    pub probabilities: Vec<f32>,
    /// The pooled LSTM context (the feature the paper clusters).
    pub pooled: Vec<f32>,
}

/// The estimator network (stateless: the window of per-frame inputs is kept by the caller).
#[derive(Debug, Clone)]
pub struct EstimatorNet {
    encoders: Vec<ResNet18>,
    /// Per camera, the Linear after its ResNet (all or none).
    projections: Vec<Linear>,
    joint1: Linear,
    joint2: Linear,
    lstm: SplitLstm,
    /// None: pooling without weights ([`Pooling::Last`] or [`Pooling::Mean`]).
    attention: Option<Attention>,
    pooling: Pooling,
    cls1: Linear,
    cls2: Linear,
    hidden: usize,
    frame_dim: usize,
    joint_dim: usize,
    concat_last: bool,
}

impl EstimatorNet {
    /// Loads an estimator with attention pooling under `s` ([`Self::load_pooled`]).
    pub fn load(s: &Scope) -> Result<Self> {
        Self::load_pooled(s, Pooling::Attention)
    }

    /// [`Self::load_with`] with GroupNorm groups of 16 channels (torchvision/diffusion_policy's
    /// `C / 16` groups).
    pub fn load_pooled(s: &Scope, pooling: Pooling) -> Result<Self> {
        Self::load_with(s, pooling, 16)
    }

    /// Loads the estimator under `s` with `pooling`; cameras are `image_encoders.0`, `.1`, …
    /// as present, each with `image_projections.<i>` when the estimator narrows its features.
    /// Encoders without BatchNorm statistics use GroupNorm with `C / group_size` groups.
    pub fn load_with(s: &Scope, pooling: Pooling, group_size: usize) -> Result<Self> {
        let mut encoders = Vec::new();
        while s.contains(&format!("image_encoders.{}.conv1.weight", encoders.len())) {
            let es = s.pp(format!("image_encoders.{}", encoders.len()));
            let norm = if es.contains("bn1.running_mean") {
                NormKind::Batch
            } else {
                NormKind::Group { group_size }
            };
            encoders.push(ResNet18::load(&es, ResNetKeys::Named, norm)?);
        }
        let projections = if s.contains("image_projections.0.weight") {
            (0..encoders.len())
                .map(|i| {
                    let key = format!("image_projections.{i}");
                    let out = s
                        .shape_of(&format!("{key}.weight"))
                        .and_then(|d| d.first().copied())
                        .unwrap_or(0);
                    crate::nn::layers::linear_sized(&s.pp(key), encoders[i].out_channels(), out)
                })
                .collect::<Result<Vec<_>>>()?
        } else {
            vec![]
        };
        let camera_widths: Vec<usize> = if projections.is_empty() {
            encoders.iter().map(ResNet18::out_channels).collect()
        } else {
            projections.iter().map(|p| p.weight().dims()[0]).collect()
        };
        let joint1 = linear(&s.pp("joint_mlp.0"), true)?;
        let joint2 = linear(&s.pp("joint_mlp.2"), true)?;
        let joint_dim = joint1.weight().dims()[1];
        let joint_out = joint2.weight().dims()[0];
        let image_dim: usize = camera_widths.iter().sum();
        let frame_dim = image_dim + joint_out;
        let w_ih = s.get_any("lstm.weight_ih_l0")?;
        let (four_h, input) = w_ih.dims2()?;
        if input != frame_dim || four_h % 4 != 0 {
            return Err(s.mismatch(
                "lstm.weight_ih_l0",
                vec![four_h, input],
                vec![four_h, frame_dim],
            ));
        }
        let hidden = four_h / 4;
        let values = |k: &str, shape: &[usize]| -> Result<Vec<f32>> {
            Ok(s.get(&format!("lstm.{k}"), shape)?
                .flatten_all()?
                .to_vec1::<f32>()?)
        };
        // One part of the input per camera and one for the joints: each camera's share of the
        // projection is computed right after its encoder pass, on its thread.
        let widths: Vec<usize> = camera_widths.iter().copied().chain([joint_out]).collect();
        let lstm = SplitLstm::in_parts(
            &values("weight_ih_l0", &[four_h, frame_dim])?,
            &values("weight_hh_l0", &[four_h, hidden])?,
            &values("bias_ih_l0", &[four_h])?,
            &values("bias_hh_l0", &[four_h])?,
            &widths,
            hidden,
        );
        let has_attention = s.contains("attn.0.weight") || s.contains("attn.weight");
        let attention = match (pooling, has_attention) {
            (Pooling::Attention, _) if s.contains("attn.0.weight") => {
                let w = linear(&s.pp("attn.0"), true)?;
                let a = w.weight().dims()[0];
                Some(Attention::Additive {
                    w,
                    v: Linear::new(s.get("attn.2.weight", &[1, a])?, None),
                })
            }
            (Pooling::Attention, true) => Some(Attention::Linear(crate::nn::layers::linear_sized(
                &s.pp("attn"),
                hidden,
                1,
            )?)),
            (Pooling::Attention, false) => {
                return Err(ModelError::Metadata {
                    source_name: s.source_name().to_string(),
                    what: "no attn.* keys: an estimator without attention pooling names its \
                           pooling in its metadata (\"pooling\": \"last\" or \"mean\")"
                        .into(),
                });
            }
            (_, true) => {
                return Err(ModelError::Metadata {
                    source_name: s.source_name().to_string(),
                    what: format!(
                        "the metadata says pooling {pooling:?} but the weights have attn.* keys: \
                         an attention-pooled estimator says \"pooling\": \"attention\""
                    ),
                });
            }
            (_, false) => None,
        };
        let cls1 = linear(&s.pp("classifier.0"), true)?;
        let cls2 = linear(&s.pp("classifier.3"), true)?;
        let cls_in = cls1.weight().dims()[1];
        let concat_last = match cls_in {
            n if n == hidden => false,
            n if n == 2 * hidden => true,
            _ => {
                return Err(s.mismatch(
                    "classifier.0.weight",
                    cls1.weight().dims().to_vec(),
                    vec![cls1.weight().dims()[0], hidden],
                ));
            }
        };
        Ok(Self {
            encoders,
            projections,
            joint1,
            joint2,
            lstm,
            attention,
            pooling,
            cls1,
            cls2,
            hidden,
            frame_dim,
            joint_dim,
            concat_last,
        })
    }

    /// Cameras the estimator expects.
    pub fn cameras(&self) -> usize {
        self.encoders.len()
    }

    /// Joint-state width.
    pub fn joint_dim(&self) -> usize {
        self.joint_dim
    }

    /// Width of one frame's LSTM input.
    pub fn frame_dim(&self) -> usize {
        self.frame_dim
    }

    /// How the window is pooled.
    pub fn pooling(&self) -> Pooling {
        self.pooling
    }

    /// Turns each camera trunk's last-stage prefetch on (the default) or off.
    pub fn set_prefetch(&mut self, on: bool) {
        for e in &mut self.encoders {
            e.set_prefetch(on);
        }
    }

    /// Width of each camera's features in the LSTM input (narrower than the ResNet's where the
    /// estimator projects them).
    pub fn camera_width(&self) -> usize {
        self.projections.first().map_or_else(
            || self.encoders.first().map_or(0, ResNet18::out_channels),
            |p| p.weight().dims()[0],
        )
    }

    /// LSTM hidden width (the pooled feature's width).
    pub fn hidden(&self) -> usize {
        self.hidden
    }

    /// Number of materials.
    pub fn materials(&self) -> usize {
        self.cls2.weight().dims()[0]
    }

    /// One frame's LSTM input: `images[c]` is `(1, 3, H, W)` normalised for camera `c`, `joints`
    /// is `(1, joint_dim)`. Returns `(1, frame_dim)`. Runs on the compute pool
    /// ([`crate::pool::on_pool`]).
    pub fn frame_features(&self, images: &[Tensor], joints: &Tensor) -> Result<Tensor> {
        crate::pool::on_pool(|| {
            self.check_images(images)?;
            // The cameras' encoders run side by side on rayon's pool (each pass's own operations
            // are too small to keep two threads busy alone).
            use rayon::prelude::*;
            let mut parts = self
                .encoders
                .par_iter()
                .zip(images)
                .enumerate()
                .map(|(c, (enc, img))| camera_features(enc, self.projections.get(c), img))
                .collect::<candle_core::Result<Vec<Tensor>>>()?;
            parts.push(self.joint_features(joints)?);
            Ok(Tensor::cat(&parts, 1)?)
        })
    }

    /// [`Self::project`] of [`Self::frame_features`], the same values, with each camera's share
    /// of the projection computed on its encoder's thread as soon as its pass ends.
    pub fn frame_projection(&self, images: &[Tensor], joints: &Tensor) -> Result<Vec<f32>> {
        crate::pool::on_pool(|| {
            self.check_images(images)?;
            use rayon::prelude::*;
            let mut shares = self
                .encoders
                .par_iter()
                .zip(images)
                .enumerate()
                .map(|(c, (enc, img))| {
                    let f = camera_features(enc, self.projections.get(c), img)?;
                    Ok(self
                        .lstm
                        .project_part(c, &f.flatten_all()?.to_vec1::<f32>()?))
                })
                .collect::<Result<Vec<Vec<f32>>>>()?;
            let j = self.joint_features(joints)?;
            shares.push(
                self.lstm
                    .project_part(self.encoders.len(), &j.flatten_all()?.to_vec1::<f32>()?),
            );
            Ok(self.lstm.combine(&shares))
        })
    }

    /// The joint MLP: `(1, joint_dim)` → `(1, joint features)`.
    fn joint_features(&self, joints: &Tensor) -> candle_core::Result<Tensor> {
        self.joint2
            .forward(&self.joint1.forward(joints)?.relu()?)?
            .relu()
    }

    /// Refuses a camera count other than the encoders'.
    fn check_images(&self, images: &[Tensor]) -> Result<()> {
        if images.len() != self.encoders.len() {
            return Err(ModelError::Input {
                name: "estimator images".into(),
                what: format!(
                    "{} camera images given, the estimator has {} encoders",
                    images.len(),
                    self.encoders.len()
                ),
            });
        }
        Ok(())
    }

    /// Refuses projections of the wrong width.
    fn check_projections(&self, projected: &[&[f32]]) -> Result<()> {
        match projected.iter().find(|z| z.len() != 4 * self.hidden) {
            Some(bad) => Err(ModelError::Input {
                name: "estimator window".into(),
                what: format!(
                    "a projection of {} values, {} needed",
                    bad.len(),
                    4 * self.hidden
                ),
            }),
            None => Ok(()),
        }
    }

    /// One frame's LSTM input projection (`W_ih x + b_ih + b_hh`), which a window keeps with
    /// the frame: `frame` is `(1, frame_dim)`.
    pub fn project(&self, frame: &Tensor) -> Result<Vec<f32>> {
        let x = frame.flatten_all()?.to_vec1::<f32>()?;
        if x.len() != self.frame_dim {
            return Err(ModelError::Input {
                name: "estimator frame".into(),
                what: format!("{} values, {} needed", x.len(), self.frame_dim),
            });
        }
        Ok(self.lstm.project(&x))
    }

    /// Runs the LSTM over `frames` (oldest first, each `(1, frame_dim)`), pools and classifies.
    pub fn classify(&self, frames: &[Tensor]) -> Result<Estimate> {
        let projected = frames
            .iter()
            .map(|f| self.project(f))
            .collect::<Result<Vec<_>>>()?;
        let refs: Vec<&[f32]> = projected.iter().map(Vec::as_slice).collect();
        self.classify_projected(&refs)
    }

    /// [`Self::classify`] over frames given by their input projections ([`Self::project`]).
    pub fn classify_projected(&self, projected: &[&[f32]]) -> Result<Estimate> {
        if projected.is_empty() {
            return Err(ModelError::Input {
                name: "estimator window".into(),
                what: "no frames".into(),
            });
        }
        self.classify_after(self.window_prefix(&[])?, projected)
    }

    /// The LSTM over a window's older frames (given by their projections), which does not
    /// depend on the frames still to come: [`Self::classify_after`] finishes the window.
    pub fn window_prefix(&self, projected: &[&[f32]]) -> Result<WindowPrefix> {
        self.check_projections(projected)?;
        let mut state = LstmState::zero(self.hidden);
        let hidden = self.lstm.steps(projected, &mut state);
        Ok(WindowPrefix { hidden, state })
    }

    /// Runs the LSTM on from `prefix` over `rest` (at least one frame), pools and classifies:
    /// the same values as [`Self::classify_projected`] over the whole window.
    pub fn classify_after(&self, prefix: WindowPrefix, rest: &[&[f32]]) -> Result<Estimate> {
        if rest.is_empty() {
            return Err(ModelError::Input {
                name: "estimator window".into(),
                what: "no newest frame".into(),
            });
        }
        self.check_projections(rest)?;
        let WindowPrefix {
            mut hidden,
            mut state,
        } = prefix;
        hidden.extend(self.lstm.steps(rest, &mut state));
        let steps = hidden.len() / self.hidden;
        let hs = Tensor::from_vec(hidden, (steps, self.hidden), &Device::Cpu)?;
        let context = match (&self.attention, self.pooling) {
            (Some(attention), _) => {
                let scores = match attention {
                    Attention::Additive { w, v } => v.forward(&w.forward(&hs)?.tanh()?)?,
                    Attention::Linear(l) => l.forward(&hs)?,
                }; // (T, 1)
                let alpha = softmax_last(&scores.t()?)?; // (1, T)
                alpha.matmul(&hs)? // (1, H)
            }
            (None, Pooling::Mean) => hs.mean_keepdim(0)?,
            (None, _) => hs.narrow(0, steps - 1, 1)?,
        };
        let cls_in = if self.concat_last {
            let last = hs.narrow(0, steps - 1, 1)?;
            Tensor::cat(&[&context, &last], 1)?
        } else {
            context.clone()
        };
        let logits = self.cls2.forward(&self.cls1.forward(&cls_in)?.relu()?)?;
        let probabilities = softmax_last(&logits)?.squeeze(0)?.to_vec1::<f32>()?;
        Ok(Estimate {
            probabilities,
            pooled: context.squeeze(0)?.to_vec1::<f32>()?,
        })
    }
}

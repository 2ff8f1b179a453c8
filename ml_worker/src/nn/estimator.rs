//! The online material estimator (`../shared/reference/policy.md` §5): per observation a ResNet18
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

use candle_core::{D, Module, Tensor};
use candle_nn::rnn::{LSTM, LSTMConfig, RNN};
use candle_nn::{Linear, VarBuilder};

use crate::error::{ModelError, Result};
use crate::nn::layers::{NormKind, linear, softmax_last};
use crate::nn::resnet::{ResNet18, ResNetKeys};
use crate::weights::Scope;

/// How the attention scores are computed.
#[derive(Debug, Clone)]
enum Attention {
    /// `vᵀ tanh(W h + b)`.
    Additive { w: Linear, v: Linear },
    /// `wᵀ h + b`.
    Linear(Linear),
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
    joint1: Linear,
    joint2: Linear,
    lstm: LSTM,
    attention: Attention,
    cls1: Linear,
    cls2: Linear,
    hidden: usize,
    frame_dim: usize,
    joint_dim: usize,
    concat_last: bool,
}

impl EstimatorNet {
    /// Loads the estimator under `s`; cameras are `image_encoders.0`, `.1`, … as present.
    pub fn load(s: &Scope) -> Result<Self> {
        let mut encoders = Vec::new();
        while s.contains(&format!("image_encoders.{}.conv1.weight", encoders.len())) {
            let es = s.pp(format!("image_encoders.{}", encoders.len()));
            let norm = if es.contains("bn1.running_mean") {
                NormKind::Batch
            } else {
                NormKind::Group { group_size: 16 }
            };
            encoders.push(ResNet18::load(&es, ResNetKeys::Named, norm)?);
        }
        let joint1 = linear(&s.pp("joint_mlp.0"), true)?;
        let joint2 = linear(&s.pp("joint_mlp.2"), true)?;
        let joint_dim = joint1.weight().dims()[1];
        let joint_out = joint2.weight().dims()[0];
        let image_dim: usize = encoders.iter().map(ResNet18::out_channels).sum();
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
        let mut map = std::collections::HashMap::new();
        for k in ["weight_ih_l0", "weight_hh_l0", "bias_ih_l0", "bias_hh_l0"] {
            let shape: Vec<usize> = match k {
                "weight_ih_l0" => vec![four_h, frame_dim],
                "weight_hh_l0" => vec![four_h, hidden],
                _ => vec![four_h],
            };
            map.insert(k.to_string(), s.get(&format!("lstm.{k}"), &shape)?);
        }
        let vb = VarBuilder::from_tensors(map, candle_core::DType::F32, &candle_core::Device::Cpu);
        let lstm = LSTM::new(frame_dim, hidden, LSTMConfig::default(), vb)?;
        let attention = if s.contains("attn.0.weight") {
            let w = linear(&s.pp("attn.0"), true)?;
            let a = w.weight().dims()[0];
            Attention::Additive {
                w,
                v: Linear::new(s.get("attn.2.weight", &[1, a])?, None),
            }
        } else {
            Attention::Linear(crate::nn::layers::linear_sized(&s.pp("attn"), hidden, 1)?)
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
            joint1,
            joint2,
            lstm,
            attention,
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

    /// LSTM hidden width (the pooled feature's width).
    pub fn hidden(&self) -> usize {
        self.hidden
    }

    /// Number of materials.
    pub fn materials(&self) -> usize {
        self.cls2.weight().dims()[0]
    }

    /// One frame's LSTM input: `images[c]` is `(1, 3, H, W)` normalised for camera `c`, `joints`
    /// is `(1, joint_dim)`. Returns `(1, frame_dim)`.
    pub fn frame_features(&self, images: &[Tensor], joints: &Tensor) -> Result<Tensor> {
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
        // The cameras' encoders run side by side on rayon's pool (each pass's own operations
        // are too small to keep two threads busy alone).
        use rayon::prelude::*;
        let mut parts = self
            .encoders
            .par_iter()
            .zip(images)
            .map(|(enc, img)| {
                let f = enc.forward(img)?;
                // Global average pool (torchvision's AdaptiveAvgPool2d(1)) and flatten.
                f.mean(D::Minus1)?.mean(D::Minus1)
            })
            .collect::<candle_core::Result<Vec<Tensor>>>()?;
        let j = self
            .joint2
            .forward(&self.joint1.forward(joints)?.relu()?)?
            .relu()?;
        parts.push(j);
        Ok(Tensor::cat(&parts, 1)?)
    }

    /// Runs the LSTM over `frames` (oldest first, each `(1, frame_dim)`), pools and classifies.
    pub fn classify(&self, frames: &[Tensor]) -> Result<Estimate> {
        if frames.is_empty() {
            return Err(ModelError::Input {
                name: "estimator window".into(),
                what: "no frames".into(),
            });
        }
        let x = Tensor::cat(frames, 0)?.unsqueeze(0)?; // (1, T, I)
        let states = self.lstm.seq(&x)?;
        let hs = self.lstm.states_to_tensor(&states)?.squeeze(0)?; // (T, H)
        let scores = match &self.attention {
            Attention::Additive { w, v } => v.forward(&w.forward(&hs)?.tanh()?)?,
            Attention::Linear(l) => l.forward(&hs)?,
        }; // (T, 1)
        let alpha = softmax_last(&scores.t()?)?; // (1, T)
        let context = alpha.matmul(&hs)?; // (1, H)
        let cls_in = if self.concat_last {
            let last = hs.narrow(0, frames.len() - 1, 1)?;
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

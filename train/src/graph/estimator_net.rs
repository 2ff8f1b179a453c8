//! The material estimator as the runtime loads it (`estimator.safetensors`): per camera a
//! ResNet18 trunk with GroupNorm and global average pooling (`image_encoders.<i>`, torchvision's
//! names), optionally narrowed by a Linear (`image_projections.<i>`, the paper's reduced encoder
//! width), an MLP on the joints (`joint_mlp.{0,2}`), a single-layer LSTM over the window
//! (`lstm.*_l0`, gates i, f, g, o, zero initial state), pooling of its outputs (additive
//! attention `attn.{0,2}`, or the ablations: the last hidden state, the mean), and the
//! classifier `classifier.{0,3}` (Linear, ReLU, Dropout, Linear) to the material logits.

use candle_core::{D, Tensor};

use crate::error::Result;
use crate::graph::layers::{Linear, dropout, global_average_pool, softmax};
use crate::graph::resnet::{ResNet18, ResNetKeys};
use crate::params::{Init, Params};
use ml_worker::nn::models::estimator_net::Pooling;

/// The sizes and switches of an estimator.
#[derive(Debug, Clone, PartialEq)]
pub struct EstimatorShape {
    /// Cameras.
    pub cameras: usize,
    /// ResNet base width (64 in torchvision).
    pub resnet_width: usize,
    /// GroupNorm group size (16).
    pub group_size: usize,
    /// The Linear after each camera's trunk, when the encoder width is reduced.
    pub projection: Option<usize>,
    /// Joint input width (7: six joints and the gripper).
    pub joint_dim: usize,
    /// Joint MLP width (64).
    pub joint_feature: usize,
    /// LSTM hidden size.
    pub hidden: usize,
    /// Additive attention width.
    pub attention: usize,
    /// Classifier hidden width.
    pub classifier: usize,
    /// Materials (4).
    pub materials: usize,
    /// How the LSTM's outputs are pooled.
    pub pooling: Pooling,
    /// Dropout before the classifier's last layer (0.15 in the paper).
    pub dropout: f64,
}

/// The estimator's output for a batch of windows.
#[derive(Debug, Clone)]
pub struct EstimatorOut {
    /// `(B, materials)` logits.
    pub logits: Tensor,
    /// `(B, hidden)` pooled context.
    pub pooled: Tensor,
}

/// The estimator network.
#[derive(Debug, Clone)]
pub struct EstimatorNet {
    shape: EstimatorShape,
    trunks: Vec<ResNet18>,
    projections: Vec<Linear>,
    joint1: Linear,
    joint2: Linear,
    w_ih: Tensor,
    w_hh: Tensor,
    b_ih: Tensor,
    b_hh: Tensor,
    attention: Option<(Linear, Linear)>,
    cls1: Linear,
    cls2: Linear,
}

impl EstimatorNet {
    /// The network's parameters in `params`.
    pub fn new(params: &Params, shape: EstimatorShape) -> Result<Self> {
        let s = params.pp("");
        let trunks = (0..shape.cameras)
            .map(|i| {
                ResNet18::new(
                    &s.pp(format!("image_encoders.{i}")),
                    ResNetKeys::Named,
                    shape.resnet_width,
                    shape.group_size,
                )
            })
            .collect::<Result<Vec<_>>>()?;
        let trunk_out = shape.resnet_width * 8;
        let projections = match shape.projection {
            Some(p) => (0..shape.cameras)
                .map(|i| Linear::new(&s.pp(format!("image_projections.{i}")), trunk_out, p, true))
                .collect::<Result<Vec<_>>>()?,
            None => vec![],
        };
        let per_camera = shape.projection.unwrap_or(trunk_out);
        let input = per_camera * shape.cameras + shape.joint_feature;
        let h = shape.hidden;
        let bound = Init::Uniform(1.0 / (h as f64).sqrt());
        let l = s.pp("lstm");
        let attention = match shape.pooling {
            Pooling::Attention => Some((
                Linear::new(&s.pp("attn.0"), h, shape.attention, true)?,
                Linear::new(&s.pp("attn.2"), shape.attention, 1, false)?,
            )),
            Pooling::Last | Pooling::Mean => None,
        };
        Ok(Self {
            trunks,
            projections,
            joint1: Linear::new(
                &s.pp("joint_mlp.0"),
                shape.joint_dim,
                shape.joint_feature,
                true,
            )?,
            joint2: Linear::new(
                &s.pp("joint_mlp.2"),
                shape.joint_feature,
                shape.joint_feature,
                true,
            )?,
            w_ih: l.var("weight_ih_l0", &[4 * h, input], bound)?,
            w_hh: l.var("weight_hh_l0", &[4 * h, h], bound)?,
            b_ih: l.var("bias_ih_l0", &[4 * h], bound)?,
            b_hh: l.var("bias_hh_l0", &[4 * h], bound)?,
            attention,
            cls1: Linear::new(&s.pp("classifier.0"), h, shape.classifier, true)?,
            cls2: Linear::new(
                &s.pp("classifier.3"),
                shape.classifier,
                shape.materials,
                true,
            )?,
            shape,
        })
    }

    /// Its shape.
    pub fn shape(&self) -> &EstimatorShape {
        &self.shape
    }

    /// Per-frame LSTM inputs: images per camera `(B, T, 3, h, w)` and joints `(B, T, 7)` →
    /// `(B, T, input)`.
    pub fn frame_features(&self, images: &[Tensor], joints: &Tensor) -> Result<Tensor> {
        let (b, t, _) = joints.dims3()?;
        let mut parts = Vec::with_capacity(images.len() + 1);
        for (i, (trunk, img)) in self.trunks.iter().zip(images).enumerate() {
            let (_, _, c, h, w) = img.dims5()?;
            let mut f = global_average_pool(&trunk.forward(&img.reshape((b * t, c, h, w))?)?)?;
            if let Some(p) = self.projections.get(i) {
                f = p.forward(&f)?;
            }
            parts.push(f.reshape((b, t, ()))?);
        }
        let j = self.joint1.forward(joints)?.relu()?;
        parts.push(self.joint2.forward(&j)?.relu()?);
        Ok(Tensor::cat(&parts, 2)?)
    }

    /// Classifies windows of per-frame inputs `(B, T, input)`; `rng` switches dropout on.
    pub fn classify(
        &self,
        frames: &Tensor,
        rng: Option<&mut rand::rngs::StdRng>,
    ) -> Result<EstimatorOut> {
        let (b, t, _) = frames.dims3()?;
        let h = self.shape.hidden;
        let xz = frames
            .broadcast_matmul(&self.w_ih.t()?)?
            .broadcast_add(&(&self.b_ih + &self.b_hh)?)?;
        let mut hs = Tensor::zeros((b, h), candle_core::DType::F32, frames.device())?;
        let mut cs = hs.clone();
        let mut outs = Vec::with_capacity(t);
        for step in 0..t {
            let z = (xz.narrow(1, step, 1)?.squeeze(1)? + hs.matmul(&self.w_hh.t()?)?)?;
            let gates = z.chunk(4, 1)?;
            let i = candle_nn::ops::sigmoid(&gates[0])?;
            let f = candle_nn::ops::sigmoid(&gates[1])?;
            let g = gates[2].tanh()?;
            let o = candle_nn::ops::sigmoid(&gates[3])?;
            cs = ((f * &cs)? + (i * g)?)?;
            hs = (o * cs.tanh()?)?;
            outs.push(hs.clone());
        }
        let seq = Tensor::stack(&outs, 1)?;
        let pooled = match (&self.attention, self.shape.pooling) {
            (Some((w, v)), _) => {
                let e = v.forward(&w.forward(&seq)?.tanh()?)?; // (B, T, 1)
                let a = softmax(&e, 1)?;
                seq.broadcast_mul(&a)?.sum(1)?
            }
            (None, Pooling::Mean) => seq.mean(1)?,
            (None, _) => hs,
        };
        let z = self.cls1.forward(&pooled)?.relu()?;
        let z = dropout(&z, self.shape.dropout, rng)?;
        Ok(EstimatorOut {
            logits: self.cls2.forward(&z)?,
            pooled,
        })
    }

    /// Cross-entropy of `logits (B, M)` against `labels`, the batch mean.
    pub fn loss(logits: &Tensor, labels: &[u32]) -> Result<Tensor> {
        let target = Tensor::new(labels, logits.device())?;
        Ok(candle_nn::loss::cross_entropy(logits, &target)?)
    }

    /// The most probable material per row of `logits`.
    pub fn predictions(logits: &Tensor) -> Result<Vec<u32>> {
        Ok(logits.argmax(D::Minus1)?.to_vec1::<u32>()?)
    }
}

//! The networks, layer by layer as `docs/policy.md` §1 and §4 specify them, built from
//! a [`crate::weights::TensorStore`] so that every weight is looked up by its PyTorch key.

pub mod conv2d;
pub mod conv_gemm;
pub mod estimator;
pub mod fused;
pub mod kernel_set;
pub mod layers;
pub mod lstm;
pub mod packed;
pub mod prefetch;
pub mod resnet;
pub mod spatial_softmax;
#[cfg(test)]
mod test_values;
pub mod unet1d;
pub mod unfold;
pub mod visual_core;

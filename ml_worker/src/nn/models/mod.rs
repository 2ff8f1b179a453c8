//! The networks of the method, assembled from [`crate::nn::layers`]: the ResNet18 trunk, the
//! policy's visual core (ResNet18-GroupNorm + SpatialSoftmax), the conditional 1-D U-Net, and
//! the material estimator's network.

pub mod estimator_net;
pub mod resnet;
pub mod unet1d;
pub mod visual_core;

//! The networks as differentiable candle graphs, under the parameter names the runtime's
//! loaders read. Only operations with a backward pass in candle are used; where candle has none
//! (the U-Net's transposed convolution, ResNet's overlapping max-pool) the layer is written as an
//! equivalent composition of operations that have one ([`layers`]).

pub mod conv2d;
pub mod estimator_net;
pub mod fused;
pub mod layers;
pub mod policy_net;
pub mod resnet;
mod strided_product;
pub mod unet;

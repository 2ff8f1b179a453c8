//! The networks as differentiable candle graphs, under the parameter names the runtime's
//! loaders read. Where candle has no backward pass for a layer (the U-Net's transposed
//! convolution) it is written as an equivalent composition of operations that have one
//! ([`layers`]); where candle's is wrong or costs too much, the layer is one operation with a
//! backward of its own: the 2-D convolution ([`conv2d`]), GroupNorm, add+ReLU and the stem's
//! max-pool ([`fused`]).

pub mod conv2d;
pub mod estimator_net;
pub mod fused;
pub mod layers;
pub mod policy_net;
pub mod resnet;
pub mod unet;

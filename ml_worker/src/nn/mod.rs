//! The networks, layer by layer as `docs/policy.md` §1 and §4 specify them, built from
//! a [`crate::weights::TensorStore`] so that every weight is looked up by its PyTorch key.
//!
//! Three levels: [`models`] (the networks), [`layers`] (linear, convolutions, normalisations,
//! LSTM, SpatialSoftmax, each loaded from a checkpoint scope) and the crate-private kernels under
//! them. [`kernel_set`] chooses and reports which kernel set runs.

pub mod kernel_set;
pub(crate) mod kernels;
pub mod layers;
pub mod models;
pub mod strided_product;
#[cfg(test)]
mod test_values;

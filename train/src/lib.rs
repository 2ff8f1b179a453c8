//! Training of the method's two networks in candle autograd: the diffusion policy
//! ([`policy`]) and the material estimator ([`estimator`]), from LeRobot v3.0 datasets as
//! `dlo-servo collect` writes them, to checkpoints the runtime loads unchanged (the policy as a
//! LeRobot `pretrained_model/`, the estimator as `estimator.safetensors` + `estimator_meta.json`).
//!
//! The networks are rebuilt here as differentiable graphs ([`graph`]) under the parameter names
//! the runtime's loaders read; the runtime's fast inference kernels stay inference-only, and the
//! tests tie the two paths together (the trained weights give the same outputs through both).
//! Everything random (initialisation, noise, timesteps, crops, dropout, shuffling) comes from a
//! seeded generator, so a run on one thread is repeatable.
//!
//! This crate never touches the robot or the servo.

pub mod batch;
pub mod data;
pub mod epochs;
pub mod error;
pub mod estimator;
pub mod graph;
pub mod optim;
pub mod params;
pub mod policy;
pub mod policy_eval;
pub mod progress;
pub mod run_state;
#[cfg(test)]
mod test_util;

pub use error::{Result, TrainError};

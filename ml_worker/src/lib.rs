//! The ML sidecar of dlo-servo: the online material estimator and the material-conditioned
//! diffusion policy, in candle, loading PyTorch checkpoints as their trainers write them.
//!
//! It never touches the robot: it reads robot state and the servo's committed prefix from the
//! state ring and hands validated chunks to the servo through the chunk ring.
//! `docs/policy.md` is the specification it follows.

pub mod checkpoint;
pub mod error;
pub mod estimator;
pub mod image;
pub mod inputs;
pub mod nn;
pub mod normalize;
pub mod policy;
pub mod pool;
pub mod rendered;
pub mod schedulers;
pub mod synth;
pub mod weights;
pub mod worker;

pub use error::{ModelError, Result};

//! Demonstrations as datasets the trainers read.
//!
//! An episode is a sequence of frames taken at a fixed rate: the measured joints and gripper
//! (`observation.state`), what the servo commanded at that instant (`action`), what the tool's
//! force/torque sensor read (`eef_wrench`), one image per camera, and the episode's task and
//! material. [`lerobot`] writes them as a LeRobot v3.0
//! dataset (the layout `LeRobotDataset` loads offline), reads that layout back and checks every
//! invariant a reader relies on; [`rmb`] (feature `rmb`) writes RoboManipBaselines episodes and
//! [`rmb_check`] reads them back and checks them;
//! [`video`] writes and reads the camera streams of the layouts that keep them as H.264 files.
//!
//! Each episode is written to temporary files and renamed into place, and the dataset's
//! metadata is rewritten after it, so a collection killed between episodes leaves every
//! completed one readable.
//!
//! This crate knows nothing of the robot, the servo or the simulator: the caller hands it
//! frames. It never writes outside the dataset directory it was given.

pub mod error;
pub mod frame;
pub mod lerobot;
#[cfg(feature = "rmb")]
pub mod rmb;
#[cfg(feature = "rmb")]
pub mod rmb_check;
pub mod stats;
pub mod video;

pub use error::{DatasetError, Result};
pub use frame::{
    CameraImage, EpisodeMeta, FrameData, MAX_SIM_VARY, STATE_DIM, STATE_NAMES, SimWorld,
    WRENCH_DIM, WRENCH_NAMES,
};

//! The robot side of the servo: the backend trait the RT thread drives, and the in-process
//! virtual UR5e (a deterministic simulated controller on a virtual clock, for tests and benches).
//! The RTDE client and the simulated controller on loopback come with the RTDE work.

pub mod dashboard;
pub mod gripper;
pub mod rtde;
pub mod rtde_backend;
pub mod sim;
pub mod urscript;
pub mod virtual_ur5e;

use crate::servo::{RobotFeedback, ServoOutput};

/// Why a backend could not exchange a cycle with the robot.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum BackendError {
    /// The connection is gone.
    #[error("robot connection lost: {0}")]
    Disconnected(&'static str),
    /// No package arrived in time.
    #[error("no robot package for {waited_ms:.1} ms")]
    Timeout {
        /// How long it waited, ms.
        waited_ms: f64,
    },
}

/// A robot the servo thread can drive, one controller cycle at a time.
pub trait RobotBackend {
    /// Waits for the robot's next cycle (a virtual clock returns at once) and returns its state.
    fn receive(&mut self) -> Result<RobotFeedback, BackendError>;
    /// Sends the command for the next cycle.
    fn send(&mut self, out: &ServoOutput) -> Result<(), BackendError>;
    /// Re-establishes a lost link (called off the tick, after the servo faulted, when the
    /// operator asks to re-arm). Backends that cannot reconnect say so.
    fn reconnect(&mut self) -> Result<(), BackendError> {
        Err(BackendError::Disconnected(
            "this robot backend cannot reconnect",
        ))
    }
}

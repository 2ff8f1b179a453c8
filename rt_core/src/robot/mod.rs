//! The robot side of the servo: the backend trait the RT thread drives, and the in-process
//! virtual UR5e (a deterministic simulated controller on a virtual clock, for tests and benches).
//! The real UR link (RTDE, our servo program, dashboard, gripper) is the `ur_link` crate, the
//! simulated controller on loopback the `sim` crate.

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
    /// Like [`RobotBackend::receive`], but gives up after `wait` with `Ok(None)` so the servo
    /// thread can tick on its own deadline when a package is late (the backend still reports
    /// a dead link with an error once its own link timeout has passed).
    fn receive_within(
        &mut self,
        wait: std::time::Duration,
    ) -> Result<Option<RobotFeedback>, BackendError> {
        let _ = wait;
        self.receive().map(Some)
    }
    /// How many controller cycles the robot continues our last target at its velocity when no
    /// new one arrives (0: it holds the target). The servo thread mirrors that dead-reckoning.
    fn max_dead_reckoning(&self) -> u32 {
        0
    }
    /// Re-establishes a lost link (called off the tick, after the servo faulted, when the
    /// operator asks to re-arm). Backends that cannot reconnect say so.
    fn reconnect(&mut self) -> Result<(), BackendError> {
        Err(BackendError::Disconnected(
            "this robot backend cannot reconnect",
        ))
    }
}

//! What the servo publishes: per-tick telemetry for the logger, events (state changes, chunk
//! verdicts, faults) and the status the worker conditions on. All are plain `Copy` values so they
//! cross the rings without allocating.

use crate::chunk::{ChunkError, Condition, WorkerLatency};
use crate::{JOINTS, Joints};

/// Actions of the committed prefix handed back to the worker.
pub const PREFIX_LEN: usize = 16;

/// The servo's state machine.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
#[repr(u8)]
pub enum ServoState {
    /// Not commanding the robot.
    #[default]
    Disarmed,
    /// Commanding a fixed pose, waiting for chunks.
    Holding,
    /// Following a chunk.
    Tracking,
    /// Out of chunks: braking to a hold within the limits.
    Stopping,
    /// Stopped by a fault; needs an explicit re-arm.
    Faulted,
}

/// Why the servo faulted.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum FaultCause {
    /// No valid chunk for longer than the starvation timeout.
    #[error("starved: no valid chunk for {waited_s:.3} s (servo.starvation_timeout_s)")]
    Starvation {
        /// How long it waited, s.
        waited_s: f64,
    },
    /// The robot does not follow the command.
    #[error(
        "joint {joint} is {deviation:.4} rad from its command, over servo.max_tracking_deviation_rad = {limit:.4}"
    )]
    TrackingDeviation {
        /// Joint index.
        joint: usize,
        /// |commanded − measured|, rad.
        deviation: f64,
        /// Limit, rad.
        limit: f64,
    },
    /// The controller reports a protective stop.
    #[error("robot in protective stop")]
    ProtectiveStop,
    /// The controller reports an emergency stop.
    #[error("robot in emergency stop")]
    EmergencyStop,
    /// The servo program on the controller is not running.
    #[error("servo program not running on the controller")]
    ProgramNotRunning,
    /// The connection to the controller is lost.
    #[error("connection to the robot lost")]
    ConnectionLost,
    /// The robot reported a non-finite joint position.
    #[error("robot reported a non-finite position on joint {joint}")]
    BadMeasurement {
        /// Joint index.
        joint: usize,
    },
    /// The servo computed a non-finite command (a bug; the command was not sent).
    #[error("servo computed a non-finite command on joint {joint}; not sent")]
    NonFiniteCommand {
        /// Joint index.
        joint: usize,
    },
}

impl FaultCause {
    /// The variant's name, stable across message wording (reports and tests match on it).
    pub fn kind(&self) -> &'static str {
        match self {
            FaultCause::Starvation { .. } => "Starvation",
            FaultCause::TrackingDeviation { .. } => "TrackingDeviation",
            FaultCause::ProtectiveStop => "ProtectiveStop",
            FaultCause::EmergencyStop => "EmergencyStop",
            FaultCause::ProgramNotRunning => "ProgramNotRunning",
            FaultCause::ConnectionLost => "ConnectionLost",
            FaultCause::BadMeasurement { .. } => "BadMeasurement",
            FaultCause::NonFiniteCommand { .. } => "NonFiniteCommand",
        }
    }
}

/// A discrete event, in the order it happened.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ServoEvent {
    /// The state machine moved.
    StateChanged {
        /// Robot time, s.
        t: f64,
        /// Previous state.
        from: ServoState,
        /// New state.
        to: ServoState,
    },
    /// A chunk was spliced in.
    ChunkAccepted {
        /// Robot time, s.
        t: f64,
        /// Sequence number.
        seq: u64,
        /// Robot time at which the new reference takes over (the end of the committed part), s.
        splice_t: f64,
        /// Actions dropped because they were due before the splice point.
        dropped_actions: usize,
        /// Time from the observation to now, s.
        age_s: f64,
        /// Worker latency figures.
        latency: WorkerLatency,
    },
    /// A chunk was refused.
    ChunkRejected {
        /// Robot time, s.
        t: f64,
        /// Sequence number.
        seq: u64,
        /// Why.
        error: ChunkError,
    },
    /// A chunk arrived while the servo was not armed and was discarded.
    ChunkDiscarded {
        /// Robot time, s.
        t: f64,
        /// Sequence number.
        seq: u64,
        /// The state it arrived in.
        state: ServoState,
    },
    /// The queue ran dry; the servo brakes to a hold.
    Starved {
        /// Robot time, s.
        t: f64,
    },
    /// A fault.
    Fault {
        /// Robot time, s.
        t: f64,
        /// Cause.
        cause: FaultCause,
    },
    /// Robot cycles went by without a tick (robot timestamps jumped).
    MissedCycles {
        /// Robot time, s.
        t: f64,
        /// How many.
        count: u64,
    },
    /// A re-arm request was refused.
    ArmRefused {
        /// Robot time, s.
        t: f64,
        /// Why.
        reason: ArmRefusal,
    },
}

impl ServoEvent {
    /// Robot time of the event, s.
    pub fn t(&self) -> f64 {
        match self {
            ServoEvent::StateChanged { t, .. }
            | ServoEvent::ChunkAccepted { t, .. }
            | ServoEvent::ChunkRejected { t, .. }
            | ServoEvent::ChunkDiscarded { t, .. }
            | ServoEvent::Starved { t }
            | ServoEvent::Fault { t, .. }
            | ServoEvent::MissedCycles { t, .. }
            | ServoEvent::ArmRefused { t, .. } => *t,
        }
    }

    /// The fault and its robot time, when this is a fault.
    pub fn fault(&self) -> Option<(f64, FaultCause)> {
        if let ServoEvent::Fault { t, cause } = self {
            Some((*t, *cause))
        } else {
            None
        }
    }

    /// The refusal, when this is a rejected chunk.
    pub fn rejection(&self) -> Option<ChunkError> {
        if let ServoEvent::ChunkRejected { error, .. } = self {
            Some(*error)
        } else {
            None
        }
    }
}

/// Why an arm request was refused.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum ArmRefusal {
    /// The servo is armed already (holding, tracking or stopping).
    #[error("already armed")]
    AlreadyArmed,
    /// The measured pose cannot be held (outside a box, or not finite).
    #[error("{0}")]
    Pose(crate::limiter::PoseError),
    /// The robot reports a safety stop or no running program.
    #[error("robot not ready: {0}")]
    RobotNotReady(FaultCause),
    /// The robot is still moving.
    #[error("robot still moving ({speed:.3} rad/s on joint {joint}): wait for it to stop")]
    StillMoving {
        /// Joint index.
        joint: usize,
        /// Measured speed, rad/s.
        speed: f64,
    },
}

/// One tick, for the logger.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct TickTelemetry {
    /// Tick counter since start.
    pub tick: u64,
    /// Robot time, s.
    pub t: f64,
    /// Trajectory time, s (the clock of chunks and the reference: see [`ServoStatus::t`]).
    pub t_traj: f64,
    /// Speed scale the controller reported, 0..1.
    pub speed_scale: f64,
    /// State after the tick.
    pub state: ServoState,
    /// Measured joint positions, rad.
    pub measured_q: Joints,
    /// The tool's force/torque sensor as the robot reported it with `measured_q`
    /// ([`crate::servo::RobotFeedback::tcp_force`]).
    pub tcp_force: [f64; 6],
    /// Commanded position, rad.
    pub cmd_q: Joints,
    /// Commanded velocity, rad/s.
    pub cmd_v: Joints,
    /// Commanded acceleration, rad/s².
    pub cmd_a: Joints,
    /// Commanded jerk, rad/s³.
    pub cmd_j: Joints,
    /// Reference (chunk target) position, rad.
    pub ref_q: Joints,
    /// Commanded gripper target.
    pub gripper: f64,
    /// Limits that shaped the command ([`crate::limiter::ActiveLimits`] bits).
    pub active_limits: u8,
    /// Sequence number of the chunk being tracked (0 = none).
    pub chunk_seq: u64,
    /// Time until the reference runs out, s (0 when none).
    pub queue_horizon_s: f64,
    /// Condition vector of the tracked chunk.
    pub condition: Condition,
    /// The tick was sent to the robot as a motion command.
    pub streaming: bool,
}

/// The servo's status for the worker: where the robot is and what is already committed.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ServoStatus {
    /// Trajectory time, s: the clock every time in this status and in a chunk is on. It is
    /// robot time while the controller runs at full speed and advances by its speed scale
    /// (the speed slider) otherwise, so a chunk timed on it keeps its shape at any slider
    /// setting and a paused robot pauses the policy's clock too.
    pub t: f64,
    /// Robot time, s.
    pub robot_t: f64,
    /// Speed scale the controller reported, 0..1.
    pub speed_scale: f64,
    /// State.
    pub state: ServoState,
    /// Measured joint positions, rad.
    pub measured_q: Joints,
    /// Commanded joint positions, rad (what [`crate::chunk::validate`] compares a chunk's start to).
    pub cmd_q: Joints,
    /// Commanded joint velocities, rad/s.
    pub cmd_v: Joints,
    /// Gripper command.
    pub gripper: f64,
    /// Last accepted chunk sequence number (0 = none).
    pub last_seq: u64,
    /// A chunk computed now takes effect only after this time, s (now + commit horizon).
    pub commit_until: f64,
    /// Time until the reference runs out, s (0 unless tracking): the worker starts a new chunk
    /// when this falls below its threshold.
    pub queue_horizon_s: f64,
    /// Time of the first prefix sample, s.
    pub prefix_t0: f64,
    /// Spacing of the prefix samples, s (the tracked chunk's Δ).
    pub prefix_dt: f64,
    /// Valid prefix samples.
    pub prefix_len: usize,
    /// The reference the servo will follow, sampled from `prefix_t0` every `prefix_dt`
    /// (6 joints + gripper), so the next chunk can be conditioned on it.
    pub prefix: [[f64; JOINTS + 1]; PREFIX_LEN],
}

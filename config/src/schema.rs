//! The configuration schema: one struct per TOML table, units in the key names' docs.

use serde::{Deserialize, Serialize};

use crate::ur5e::JOINTS;

/// A whole run's configuration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Config {
    /// Which robot to talk to.
    pub robot: RobotConfig,
    /// The servo loop: timing, chunk handling, limits.
    pub servo: ServoConfig,
    /// Real-time thread set-up.
    pub rt: RtConfig,
}

/// Which robot backend to drive.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RobotKind {
    /// The simulated UR5e.
    Sim,
    /// A real UR5e controller.
    Ur5e,
}

/// `[robot]`
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RobotConfig {
    /// `sim` or `ur5e`.
    pub kind: RobotKind,
    /// Controller address.
    pub host: String,
    /// Added to every controller port (RTDE 30004, dashboard 29999, scripts 30001–30003,
    /// gripper 63352); 0 for a real controller, other values run simulators side by side.
    pub port_offset: u16,
}

/// `[servo]`
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ServoConfig {
    /// Servo tick period, s: 0.002 (e-Series) or 0.008 (CB3).
    pub period_s: f64,
    /// How far ahead of now the servo's trajectory is fixed: a new chunk changes only what comes
    /// after it, s.
    pub commit_horizon_s: f64,
    /// How long the servo may hold for want of a chunk before it faults, s.
    pub starvation_timeout_s: f64,
    /// Largest allowed |commanded − measured| joint position before the servo faults, rad.
    pub max_tracking_deviation_rad: f64,
    /// Largest allowed distance between a chunk's first kept waypoint and where the servo's
    /// trajectory is at that time, rad (a chunk starting further away is rejected, never jumped to).
    pub max_chunk_start_deviation_rad: f64,
    /// Oldest observation a chunk may be computed from, s before now.
    pub max_chunk_age_s: f64,
    /// Largest clock offset tolerated for an observation timestamp in the future, s.
    pub max_clock_skew_s: f64,
    /// Chunks the worker → servo ring holds.
    pub chunk_ring_capacity: usize,
    /// Joint and gripper limits.
    pub limits: LimitsConfig,
    /// Cartesian box the tool centre point must stay in.
    pub workspace: WorkspaceConfig,
}

/// `[servo.limits]`, per joint, base to wrist 3.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LimitsConfig {
    /// Lower end of the position box, rad.
    pub position_min: [f64; JOINTS],
    /// Upper end of the position box, rad.
    pub position_max: [f64; JOINTS],
    /// Maximum |velocity|, rad/s.
    pub velocity: [f64; JOINTS],
    /// Maximum |acceleration|, rad/s².
    pub acceleration: [f64; JOINTS],
    /// Maximum |jerk|, rad/s³.
    pub jerk: [f64; JOINTS],
    /// Maximum rate of the gripper target, fraction of full stroke per second.
    pub gripper_rate: f64,
}

/// `[servo.workspace]`, in the robot base frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WorkspaceConfig {
    /// Lower corner of the TCP box, m.
    pub min: [f64; 3],
    /// Upper corner of the TCP box, m.
    pub max: [f64; 3],
    /// TCP offset in the flange frame, m.
    pub tool_offset: [f64; 3],
}

/// `[rt]`
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RtConfig {
    /// SCHED_FIFO priority of the servo thread (1–99), when the process may use it.
    pub fifo_priority: i32,
    /// CPU the servo thread is pinned to; none leaves it unpinned.
    pub cpu: Option<usize>,
    /// Lock all memory (`mlockall`) so the servo never takes a page fault.
    pub lock_memory: bool,
    /// Hold `/dev/cpu_dma_latency` at 0 while running (keeps CPUs out of deep idle states).
    pub hold_dma_latency: bool,
}

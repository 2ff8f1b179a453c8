//! The action chunk: the unit of work the ML worker hands to the servo, and its validation.
//!
//! A chunk is a fixed-capacity value (no heap) so that it can cross the lock-free ring and be
//! read in the servo tick without allocating. Timing contract: action `i` is due at
//! `t_obs + (i + 1)·dt` on the robot clock.

pub use crate::contract::{ACTION_DIM, MATERIALS, TASKS};
use crate::contract::{JOINTS, Joints, Limits};

/// Most actions one chunk can carry.
pub const MAX_ACTIONS: usize = 32;

/// The condition vector a chunk was computed with.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Condition {
    /// Material probabilities from the estimator (or a one-hot in oracle mode).
    pub material: [f32; MATERIALS],
    /// Task one-hot.
    pub task: [f32; TASKS],
}

/// The worker's own timing of a chunk, s.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct WorkerLatency {
    /// Estimator time.
    pub estimate_s: f64,
    /// Denoising time.
    pub denoise_s: f64,
    /// From observation to push into the ring.
    pub total_s: f64,
}

/// A timestamped action chunk.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Chunk {
    /// Sequence number, increasing by at least one per chunk.
    pub seq: u64,
    /// Robot time of the newest observation the chunk was computed from, s.
    pub t_obs: f64,
    /// Action spacing Δ, s.
    pub dt: f64,
    /// Number of valid actions.
    pub len: usize,
    /// Actions; only the first `len` are meaningful.
    pub actions: [[f64; ACTION_DIM]; MAX_ACTIONS],
    /// Condition vector.
    pub condition: Condition,
    /// Worker timing.
    pub latency: WorkerLatency,
}

impl Chunk {
    /// A chunk from a flat action buffer with `dim` values per action. Fails on a wrong
    /// dimension, an empty buffer or more than [`MAX_ACTIONS`] actions.
    pub fn from_flat(
        seq: u64,
        t_obs: f64,
        dt: f64,
        dim: usize,
        flat: &[f64],
    ) -> Result<Self, ChunkError> {
        if dim != ACTION_DIM {
            return Err(ChunkError::WrongActionDim {
                got: dim,
                expected: ACTION_DIM,
            });
        }
        if !flat.len().is_multiple_of(dim) {
            return Err(ChunkError::RaggedActions {
                values: flat.len(),
                dim,
            });
        }
        let n = flat.len() / dim;
        let mut actions = [[0.0; ACTION_DIM]; MAX_ACTIONS];
        if n == 0 {
            return Err(ChunkError::Empty);
        }
        if n > MAX_ACTIONS {
            return Err(ChunkError::TooManyActions {
                len: n,
                max: MAX_ACTIONS,
            });
        }
        for (k, a) in flat.chunks_exact(dim).enumerate() {
            actions[k].copy_from_slice(a);
        }
        Ok(Self {
            seq,
            t_obs,
            dt,
            len: n,
            actions,
            condition: Condition::default(),
            latency: WorkerLatency::default(),
        })
    }

    /// A chunk from action rows.
    pub fn from_actions(
        seq: u64,
        t_obs: f64,
        dt: f64,
        rows: &[[f64; ACTION_DIM]],
    ) -> Result<Self, ChunkError> {
        Self::from_flat(seq, t_obs, dt, ACTION_DIM, rows.as_flattened())
    }

    /// The valid actions.
    pub fn actions(&self) -> &[[f64; ACTION_DIM]] {
        &self.actions[..self.len.min(MAX_ACTIONS)]
    }

    /// Due time of action `i` on the robot clock, s.
    #[inline]
    pub fn due(&self, i: usize) -> f64 {
        self.t_obs + (i as f64 + 1.0) * self.dt
    }

    /// Joint targets of action `i`.
    #[inline]
    pub fn joints(&self, i: usize) -> Joints {
        let a = &self.actions[i];
        [a[0], a[1], a[2], a[3], a[4], a[5]]
    }
}

/// Why a chunk was refused. Every cause has its own variant so the worker, the logs and the
/// fault suite can tell them apart.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum ChunkError {
    /// No actions.
    #[error("chunk has no actions")]
    Empty,
    /// More actions than a chunk holds.
    #[error(
        "chunk has {len} actions, more than the {max} a chunk holds: shorten the policy horizon"
    )]
    TooManyActions {
        /// Actions given.
        len: usize,
        /// Capacity.
        max: usize,
    },
    /// Wrong number of values per action.
    #[error(
        "actions have {got} values, expected {expected} (6 joints + gripper): check the checkpoint's action dimension"
    )]
    WrongActionDim {
        /// Values per action given.
        got: usize,
        /// Values per action expected.
        expected: usize,
    },
    /// The flat buffer is not a whole number of actions.
    #[error("{values} values do not split into actions of {dim}")]
    RaggedActions {
        /// Values given.
        values: usize,
        /// Values per action.
        dim: usize,
    },
    /// A NaN or infinite value.
    #[error(
        "action {action} value {element} is not finite ({value}): the policy output is corrupt"
    )]
    NonFinite {
        /// Action index.
        action: usize,
        /// Value index within the action.
        element: usize,
        /// The value.
        value: f64,
    },
    /// Action spacing not finite, not positive, shorter than a servo tick or longer than 1 s.
    #[error(
        "action spacing {dt} s is outside [{min}, 1] s: check skip × env_dt in the checkpoint metadata"
    )]
    BadSpacing {
        /// Spacing given.
        dt: f64,
        /// The servo period.
        min: f64,
    },
    /// The observation timestamp is not finite.
    #[error("observation timestamp is not finite ({t_obs})")]
    NonFiniteTimestamp {
        /// Timestamp given.
        t_obs: f64,
    },
    /// The observation is in the future of the robot clock.
    #[error(
        "observation time {t_obs:.4} s is {ahead:.4} s ahead of the robot clock: stamp observations with the robot's timestamp"
    )]
    FromTheFuture {
        /// Timestamp given.
        t_obs: f64,
        /// How far ahead, s.
        ahead: f64,
    },
    /// The observation is older than allowed.
    #[error("observation is {age:.3} s old, older than servo.max_chunk_age_s = {max:.3} s")]
    TooOld {
        /// Age, s.
        age: f64,
        /// Limit, s.
        max: f64,
    },
    /// Every action is due before the splice point.
    #[error(
        "all actions are due by {last_due:.4} s, before the splice point {splice:.4} s: the chunk arrived too late"
    )]
    AllActionsPast {
        /// Due time of the last action.
        last_due: f64,
        /// Earliest time a new chunk can take effect.
        splice: f64,
    },
    /// A joint target outside the position box.
    #[error(
        "action {action} joint {joint} = {value:.4} rad is outside the box [{min:.4}, {max:.4}] rad"
    )]
    OutsidePositionBox {
        /// Action index.
        action: usize,
        /// Joint index.
        joint: usize,
        /// Target.
        value: f64,
        /// Box lower end.
        min: f64,
        /// Box upper end.
        max: f64,
    },
    /// Gripper target outside [0, 1].
    #[error("action {action} gripper target {value} is outside [0, 1]")]
    GripperOutOfRange {
        /// Action index.
        action: usize,
        /// Target.
        value: f64,
    },
    /// A waypoint's TCP lies outside the workspace box.
    #[error("action {action} puts the TCP at ({:.3}, {:.3}, {:.3}) m, outside the workspace box", .tcp[0], .tcp[1], .tcp[2])]
    OutsideWorkspace {
        /// Action index.
        action: usize,
        /// TCP position, m.
        tcp: [f64; 3],
    },
    /// Consecutive waypoints further apart than the velocity limit allows.
    #[error(
        "action {action} joint {joint} needs {speed:.3} rad/s from the previous waypoint, over the {limit:.3} rad/s limit"
    )]
    StepTooFast {
        /// Action index.
        action: usize,
        /// Joint index.
        joint: usize,
        /// Speed needed, rad/s.
        speed: f64,
        /// Limit, rad/s.
        limit: f64,
    },
    /// The first kept waypoint is too far from where the robot is going to be.
    #[error(
        "chunk starts {distance:.3} rad from the current trajectory on joint {joint}, more than servo.max_chunk_start_deviation_rad = {limit:.3} rad: never jumped to"
    )]
    FarFromPose {
        /// Joint index.
        joint: usize,
        /// Distance, rad.
        distance: f64,
        /// Limit, rad.
        limit: f64,
    },
    /// Sequence number not newer than the last accepted chunk.
    #[error(
        "sequence number {seq} is not newer than the last accepted {last} (duplicate or out of order)"
    )]
    StaleSequence {
        /// Sequence number given.
        seq: u64,
        /// Last accepted.
        last: u64,
    },
}

impl ChunkError {
    /// The variant's name, stable across message wording (reports and tests match on it).
    pub fn kind(&self) -> &'static str {
        match self {
            ChunkError::Empty => "Empty",
            ChunkError::TooManyActions { .. } => "TooManyActions",
            ChunkError::WrongActionDim { .. } => "WrongActionDim",
            ChunkError::RaggedActions { .. } => "RaggedActions",
            ChunkError::NonFinite { .. } => "NonFinite",
            ChunkError::BadSpacing { .. } => "BadSpacing",
            ChunkError::NonFiniteTimestamp { .. } => "NonFiniteTimestamp",
            ChunkError::FromTheFuture { .. } => "FromTheFuture",
            ChunkError::TooOld { .. } => "TooOld",
            ChunkError::AllActionsPast { .. } => "AllActionsPast",
            ChunkError::OutsidePositionBox { .. } => "OutsidePositionBox",
            ChunkError::GripperOutOfRange { .. } => "GripperOutOfRange",
            ChunkError::OutsideWorkspace { .. } => "OutsideWorkspace",
            ChunkError::StepTooFast { .. } => "StepTooFast",
            ChunkError::FarFromPose { .. } => "FarFromPose",
            ChunkError::StaleSequence { .. } => "StaleSequence",
        }
    }
}

/// Validation settings, from the servo configuration.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ChunkRules {
    /// Servo period (smallest action spacing), s.
    pub period: f64,
    /// Oldest observation allowed, s.
    pub max_age: f64,
    /// Largest timestamp lead over the robot clock, s.
    pub max_skew: f64,
    /// Largest start deviation, rad.
    pub max_start_deviation: f64,
    /// How far ahead of now a new chunk takes effect, s.
    pub commit_horizon: f64,
}

impl ChunkRules {
    /// Rules from the validated configuration.
    pub fn from_config(servo: &dlo_config::ServoConfig) -> Self {
        Self {
            period: servo.period_s,
            max_age: servo.max_chunk_age_s,
            max_skew: servo.max_clock_skew_s,
            max_start_deviation: servo.max_chunk_start_deviation_rad,
            commit_horizon: servo.commit_horizon_s,
        }
    }
}

/// Checks that need no kinematics: shape, finiteness, spacing, timestamps, the position box and
/// waypoint-to-waypoint speed. Cheap enough for the servo tick, which repeats them on every chunk
/// it pops. `now` is the robot time.
pub fn check_basic(
    chunk: &Chunk,
    rules: &ChunkRules,
    limits: &Limits,
    now: f64,
) -> Result<(), ChunkError> {
    if chunk.len == 0 {
        return Err(ChunkError::Empty);
    }
    if chunk.len > MAX_ACTIONS {
        return Err(ChunkError::TooManyActions {
            len: chunk.len,
            max: MAX_ACTIONS,
        });
    }
    for (action, a) in chunk.actions().iter().enumerate() {
        for (element, &value) in a.iter().enumerate() {
            if !value.is_finite() {
                return Err(ChunkError::NonFinite {
                    action,
                    element,
                    value,
                });
            }
        }
    }
    if !(chunk.dt.is_finite() && chunk.dt >= rules.period && chunk.dt <= 1.0) {
        return Err(ChunkError::BadSpacing {
            dt: chunk.dt,
            min: rules.period,
        });
    }
    if !chunk.t_obs.is_finite() {
        return Err(ChunkError::NonFiniteTimestamp { t_obs: chunk.t_obs });
    }
    if chunk.t_obs > now + rules.max_skew {
        return Err(ChunkError::FromTheFuture {
            t_obs: chunk.t_obs,
            ahead: chunk.t_obs - now,
        });
    }
    if now - chunk.t_obs > rules.max_age {
        return Err(ChunkError::TooOld {
            age: now - chunk.t_obs,
            max: rules.max_age,
        });
    }
    let splice = now + rules.commit_horizon;
    let last_due = chunk.due(chunk.len - 1);
    if last_due <= splice + rules.period {
        return Err(ChunkError::AllActionsPast { last_due, splice });
    }
    for (action, a) in chunk.actions().iter().enumerate() {
        for (joint, l) in limits.axes.iter().enumerate() {
            let value = a[joint];
            if value < l.q_min || value > l.q_max {
                return Err(ChunkError::OutsidePositionBox {
                    action,
                    joint,
                    value,
                    min: l.q_min,
                    max: l.q_max,
                });
            }
            if action > 0 {
                let speed = (value - chunk.actions[action - 1][joint]).abs() / chunk.dt;
                if speed > l.v_max {
                    return Err(ChunkError::StepTooFast {
                        action,
                        joint,
                        speed,
                        limit: l.v_max,
                    });
                }
            }
        }
        let g = a[JOINTS];
        if !(0.0..=1.0).contains(&g) {
            return Err(ChunkError::GripperOutOfRange { action, value: g });
        }
    }
    Ok(())
}

/// The full check the worker runs before pushing into the ring: [`check_basic`], the TCP of every
/// waypoint inside the workspace box, and the first action close to `pose` (the servo's latest
/// commanded position, from the state ring).
pub fn validate(
    chunk: &Chunk,
    rules: &ChunkRules,
    limits: &Limits,
    now: f64,
    pose: &Joints,
) -> Result<(), ChunkError> {
    check_basic(chunk, rules, limits, now)?;
    for (action, _) in chunk.actions().iter().enumerate() {
        let p = limits.kinematics.tcp(&chunk.joints(action));
        if !limits.workspace.contains(&p) {
            return Err(ChunkError::OutsideWorkspace {
                action,
                tcp: [p.x, p.y, p.z],
            });
        }
    }
    check_start(&chunk.joints(0), pose, rules.max_start_deviation)
}

/// The chunk's first kept waypoint must lie within `limit` of where the trajectory is.
pub fn check_start(first: &Joints, pose: &Joints, limit: f64) -> Result<(), ChunkError> {
    for joint in 0..JOINTS {
        let distance = (first[joint] - pose[joint]).abs();
        if distance > limit {
            return Err(ChunkError::FarFromPose {
                joint,
                distance,
                limit,
            });
        }
    }
    Ok(())
}

//! Published UR5e hardware limits that every configured limit is checked against.
//!
//! Each constant carries its source, because a validation error quotes it: an operator who is told a
//! value is too large should also be told who says so.

use std::f64::consts::PI;

/// Number of arm joints.
pub const JOINTS: usize = 6;

/// Joint position range: ±360° on every joint.
pub const POSITION_MAX: f64 = 2.0 * PI;
/// Source of [`POSITION_MAX`].
pub const POSITION_SOURCE: &str = "UR5e User Manual: ±360° on every joint";

/// Joint speed: 180°/s on every joint.
pub const VELOCITY_MAX: f64 = PI;
/// Source of [`VELOCITY_MAX`].
pub const VELOCITY_SOURCE: &str = "UR5e User Manual: 180°/s on every joint";

/// UR publishes no joint acceleration limit; ur_rtde refuses accelerations above 40 rad/s².
pub const ACCELERATION_MAX: f64 = 40.0;
/// Source of [`ACCELERATION_MAX`].
pub const ACCELERATION_SOURCE: &str =
    "no published UR5e limit; ur_rtde's UR_JOINT_ACCELERATION_MAX is 40 rad/s²";

/// UR publishes no jerk limit; this is our own ceiling (25 × the acceleration ceiling per second),
/// well above anything a smooth servoj stream needs.
pub const JERK_MAX: f64 = 1000.0;
/// Source of [`JERK_MAX`].
pub const JERK_SOURCE: &str = "no published UR5e limit; dlo-servo caps jerk at 1000 rad/s³";

/// The e-Series controller period (500 Hz).
pub const PERIOD_E_SERIES: f64 = 0.002;
/// The CB3 controller period (125 Hz).
pub const PERIOD_CB3: f64 = 0.008;

/// Reach of the UR5e from the shoulder axis, metres (datasheet: 850 mm).
pub const REACH: f64 = 0.85;

/// Smallest configurable acceleration limit, rad/s²: the servo's worst-case braking look-ahead
/// grows as 1/acceleration, and this keeps it bounded (a π rad/s stop in at most 6.3 s).
pub const ACCELERATION_MIN: f64 = 0.5;
/// Smallest configurable jerk limit, rad/s³, for the same reason as [`ACCELERATION_MIN`].
pub const JERK_MIN: f64 = 10.0;

//! The plain types the servo shares with every other crate: the joint count and a joint
//! vector, the width of an action, how many materials and tasks the method knows, the limits
//! and which of them acted, and why a pose is refused. The worker, viz and the binary import
//! them from here, not from the servo modules whose behaviour they describe.

/// Number of arm joints.
pub const JOINTS: usize = 6;
/// Joint values of the arm, base to wrist 3.
pub type Joints = [f64; JOINTS];
/// Values per action: 6 joint targets (rad) and the gripper target (fraction of stroke, 0 = open).
pub const ACTION_DIM: usize = JOINTS + 1;
/// Materials the estimator tells apart (silicone, thick acrylic, thin acrylic, cotton), in
/// `dlo_config::Material`'s order.
pub const MATERIALS: usize = dlo_config::Material::ALL.len();
/// Tasks of the method (crank groove, vertical S, horizontal S), in `dlo_config::Task`'s order.
pub const TASKS: usize = dlo_config::Task::ALL.len();

pub use crate::limiter::{ActiveLimits, Limits, PoseError};

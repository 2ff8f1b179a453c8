//! Output fields of the simulated controller: each standard name resolved once, at setup, to
//! the piece of state it reads.

use ur_link::rtde::fields;
use ur_link::rtde::types::{RtdeType, Value};

use crate::state::{SimState, Snapshot};

/// A resolved output field.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum OutField {
    /// `timestamp`.
    Timestamp,
    /// `control_step`.
    ControlStep,
    /// `actual_q`.
    ActualQ,
    /// `actual_qd`.
    ActualQd,
    /// `target_q`.
    TargetQ,
    /// `target_qd`.
    TargetQd,
    /// `target_qdd`.
    TargetQdd,
    /// `actual_TCP_pose` / `target_TCP_pose`.
    TcpPose,
    /// `actual_TCP_force`: what the held DLO puts on the tool.
    TcpForce,
    /// `tcp_force_scalar`: the magnitude of its force.
    TcpForceScalar,
    /// `robot_mode`.
    RobotMode,
    /// `safety_mode` / `safety_status`.
    SafetyMode,
    /// `runtime_state`.
    RuntimeState,
    /// `robot_status_bits`.
    RobotStatusBits,
    /// `safety_status_bits`.
    SafetyStatusBits,
    /// `speed_scaling`: the trajectory limiter's own scaling (1 here: nothing limits).
    SpeedScaling,
    /// `target_speed_fraction`: the speed slider.
    TargetSpeedFraction,
    /// `joint_mode` (253 = running).
    JointMode,
    /// `actual_execution_time`.
    ExecutionTime,
    /// `output_int_register_N`.
    OutInt(usize),
    /// `output_double_register_N`.
    OutDouble(usize),
    /// `input_int_register_N` read back.
    InInt(usize),
    /// `input_double_register_N` read back.
    InDouble(usize),
    /// A standard field this simulator does not model: zero of its type.
    Zero(RtdeType),
}

impl OutField {
    /// Resolves a field name; `None` when the controller would answer `NOT_FOUND`.
    pub fn resolve(name: &str) -> Option<(OutField, RtdeType)> {
        let t = fields::output_type(name)?;
        let f = match name {
            "timestamp" => OutField::Timestamp,
            "control_step" => OutField::ControlStep,
            "actual_q" => OutField::ActualQ,
            "actual_qd" => OutField::ActualQd,
            "target_q" => OutField::TargetQ,
            "target_qd" => OutField::TargetQd,
            "target_qdd" => OutField::TargetQdd,
            "actual_TCP_pose" | "target_TCP_pose" => OutField::TcpPose,
            "actual_TCP_force" => OutField::TcpForce,
            "tcp_force_scalar" => OutField::TcpForceScalar,
            "robot_mode" => OutField::RobotMode,
            "safety_mode" | "safety_status" => OutField::SafetyMode,
            "runtime_state" => OutField::RuntimeState,
            "robot_status_bits" => OutField::RobotStatusBits,
            "safety_status_bits" => OutField::SafetyStatusBits,
            "speed_scaling" => OutField::SpeedScaling,
            "target_speed_fraction" => OutField::TargetSpeedFraction,
            "joint_mode" => OutField::JointMode,
            "actual_execution_time" => OutField::ExecutionTime,
            _ => {
                if let Some(n) = fields::output_int_register(name) {
                    OutField::OutInt(n)
                } else if let Some(n) = fields::output_double_register(name) {
                    OutField::OutDouble(n)
                } else if let Some(n) = fields::input_int_register(name) {
                    OutField::InInt(n)
                } else if let Some(n) = fields::input_double_register(name) {
                    OutField::InDouble(n)
                } else {
                    OutField::Zero(t)
                }
            }
        };
        Some((f, t))
    }

    /// The field's value in a step's snapshot.
    pub fn value(&self, s: &Snapshot) -> Value {
        match *self {
            OutField::Timestamp => Value::Double(s.t),
            OutField::ControlStep => Value::Uint64(s.step),
            OutField::ActualQ => Value::Vector6d(s.q),
            OutField::ActualQd => Value::Vector6d(s.qd),
            OutField::TargetQ => Value::Vector6d(s.target_q),
            OutField::TargetQd => Value::Vector6d(s.qd),
            OutField::TargetQdd => Value::Vector6d(s.qdd),
            OutField::TcpPose => Value::Vector6d(s.tcp),
            OutField::TcpForce => Value::Vector6d(s.tcp_force),
            OutField::TcpForceScalar => {
                let f = &s.tcp_force;
                Value::Double((f[0] * f[0] + f[1] * f[1] + f[2] * f[2]).sqrt())
            }
            OutField::RobotMode => Value::Int32(s.robot_mode),
            OutField::SafetyMode => Value::Int32(s.safety_mode),
            OutField::RuntimeState => Value::Uint32(s.runtime_state),
            OutField::RobotStatusBits => Value::Uint32(s.robot_status_bits),
            OutField::SafetyStatusBits => Value::Uint32(s.safety_status_bits),
            OutField::SpeedScaling => Value::Double(s.speed_scaling),
            OutField::TargetSpeedFraction => Value::Double(s.target_speed_fraction),
            OutField::JointMode => Value::Vector6Int32([253; 6]),
            OutField::ExecutionTime => Value::Double(0.0002),
            OutField::OutInt(n) => Value::Int32(s.outputs.int[n]),
            OutField::OutDouble(n) => Value::Double(s.outputs.double[n]),
            OutField::InInt(n) => Value::Int32(s.inputs.int[n]),
            OutField::InDouble(n) => Value::Double(s.inputs.double[n]),
            OutField::Zero(t) => t.zero(),
        }
    }
}

/// Applies one input field's value to the state (registers, speed slider); other standard
/// inputs are accepted and ignored.
pub fn apply_input(s: &mut SimState, name: &str, v: &Value) {
    if let (Some(n), Value::Int32(x)) = (fields::input_int_register(name), v) {
        s.inputs.int[n] = *x;
        s.input_int_written[n] = s.t;
    } else if let (Some(n), Value::Double(x)) = (fields::input_double_register(name), v) {
        s.inputs.double[n] = *x;
    } else if let ("speed_slider_fraction", Value::Double(x)) = (name, v)
        && x.is_finite()
    {
        s.set_speed_slider(*x);
    }
}

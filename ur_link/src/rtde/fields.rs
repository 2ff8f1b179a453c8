//! The standard RTDE field names and their types (`docs/ur_link.md` §2; UR's RTDE guide; URCL's
//! `g_type_list`). Registers are generated: `input_int_register_0..47`, `output_double_register_0..47`,
//! `input_bit_register_64..127`, and so on.

use super::types::RtdeType;
use RtdeType::*;

/// Standard output fields (controller → client), without the generated registers.
const OUTPUTS: &[(&str, RtdeType)] = &[
    ("timestamp", Double),
    ("target_q", Vector6d),
    ("target_qd", Vector6d),
    ("target_qdd", Vector6d),
    ("target_current", Vector6d),
    ("target_moment", Vector6d),
    ("actual_q", Vector6d),
    ("actual_qd", Vector6d),
    ("actual_current", Vector6d),
    ("actual_current_window", Vector6d),
    ("joint_control_output", Vector6d),
    ("actual_TCP_pose", Vector6d),
    ("actual_TCP_speed", Vector6d),
    ("actual_TCP_force", Vector6d),
    ("target_TCP_pose", Vector6d),
    ("target_TCP_speed", Vector6d),
    ("actual_digital_input_bits", Uint64),
    ("joint_temperatures", Vector6d),
    ("actual_execution_time", Double),
    ("robot_mode", Int32),
    ("joint_mode", Vector6Int32),
    ("safety_mode", Int32),
    ("safety_status", Int32),
    ("actual_tool_accelerometer", Vector3d),
    ("speed_scaling", Double),
    ("target_speed_fraction", Double),
    ("actual_momentum", Double),
    ("actual_main_voltage", Double),
    ("actual_robot_voltage", Double),
    ("actual_robot_current", Double),
    ("actual_joint_voltage", Vector6d),
    ("actual_digital_output_bits", Uint64),
    ("runtime_state", Uint32),
    ("elbow_position", Vector3d),
    ("elbow_velocity", Vector3d),
    ("robot_status_bits", Uint32),
    ("safety_status_bits", Uint32),
    ("analog_io_types", Uint32),
    ("standard_analog_input0", Double),
    ("standard_analog_input1", Double),
    ("standard_analog_output0", Double),
    ("standard_analog_output1", Double),
    ("io_current", Double),
    ("euromap67_input_bits", Uint32),
    ("euromap67_output_bits", Uint32),
    ("euromap67_24V_voltage", Double),
    ("euromap67_24V_current", Double),
    ("tool_mode", Uint32),
    ("tool_analog_input_types", Uint32),
    ("tool_analog_input0", Double),
    ("tool_analog_input1", Double),
    ("tool_output_voltage", Int32),
    ("tool_output_current", Double),
    ("tool_temperature", Double),
    ("tcp_force_scalar", Double),
    ("output_bit_registers0_to_31", Uint32),
    ("output_bit_registers32_to_63", Uint32),
    ("input_bit_registers0_to_31", Uint32),
    ("input_bit_registers32_to_63", Uint32),
    ("tcp_offset", Vector6d),
    ("payload", Double),
    ("payload_cog", Vector3d),
    ("payload_inertia", Vector6d),
    ("script_control_line", Uint32),
    ("ft_raw_wrench", Vector6d),
    ("joint_position_deviation_ratio", Double),
    ("collision_detection_ratio", Double),
    ("time_scale_source", Int32),
    ("actual_current_as_torque", Vector6d),
    ("control_step", Uint64),
];

/// Standard input fields (client → controller), without the generated registers.
const INPUTS: &[(&str, RtdeType)] = &[
    ("speed_slider_mask", Uint32),
    ("speed_slider_fraction", Double),
    ("standard_digital_output_mask", Uint8),
    ("standard_digital_output", Uint8),
    ("configurable_digital_output_mask", Uint8),
    ("configurable_digital_output", Uint8),
    ("tool_digital_output_mask", Uint8),
    ("tool_digital_output", Uint8),
    ("standard_analog_output_mask", Uint8),
    ("standard_analog_output_type", Uint8),
    ("standard_analog_output_0", Double),
    ("standard_analog_output_1", Double),
    ("input_bit_registers0_to_31", Uint32),
    ("input_bit_registers32_to_63", Uint32),
    ("external_force_torque", Vector6d),
];

/// Parses `prefix` + a number in `range`.
fn register(name: &str, prefix: &str, range: std::ops::RangeInclusive<u32>) -> Option<u32> {
    let n: u32 = name.strip_prefix(prefix)?.parse().ok()?;
    range.contains(&n).then_some(n)
}

fn generated(name: &str, dir: &str) -> Option<RtdeType> {
    if register(name, &format!("{dir}_int_register_"), 0..=47).is_some() {
        Some(Int32)
    } else if register(name, &format!("{dir}_double_register_"), 0..=47).is_some() {
        Some(Double)
    } else if register(name, &format!("{dir}_bit_register_"), 64..=127).is_some() {
        Some(Bool)
    } else {
        None
    }
}

/// Type of a standard output field, or `None` (the controller answers `NOT_FOUND`).
pub fn output_type(name: &str) -> Option<RtdeType> {
    OUTPUTS
        .iter()
        .find(|(n, _)| *n == name)
        .map(|(_, t)| *t)
        .or_else(|| generated(name, "output"))
        .or_else(|| {
            // Inputs can be read back as outputs (input registers are readable).
            generated(name, "input")
        })
}

/// Type of a standard input field, or `None` (`NOT_FOUND`).
pub fn input_type(name: &str) -> Option<RtdeType> {
    INPUTS
        .iter()
        .find(|(n, _)| *n == name)
        .map(|(_, t)| *t)
        .or_else(|| generated(name, "input"))
}

/// Index of an input int register (`input_int_register_N`).
pub fn input_int_register(name: &str) -> Option<usize> {
    register(name, "input_int_register_", 0..=47).map(|n| n as usize)
}

/// Index of an input double register.
pub fn input_double_register(name: &str) -> Option<usize> {
    register(name, "input_double_register_", 0..=47).map(|n| n as usize)
}

/// Index of an output int register.
pub fn output_int_register(name: &str) -> Option<usize> {
    register(name, "output_int_register_", 0..=47).map(|n| n as usize)
}

/// Index of an output double register.
pub fn output_double_register(name: &str) -> Option<usize> {
    register(name, "output_double_register_", 0..=47).map(|n| n as usize)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn standard_names_resolve_with_their_types() {
        assert_eq!(output_type("actual_q"), Some(Vector6d));
        assert_eq!(output_type("joint_mode"), Some(Vector6Int32));
        assert_eq!(output_type("runtime_state"), Some(Uint32));
        assert_eq!(output_type("output_int_register_47"), Some(Int32));
        assert_eq!(output_type("output_int_register_48"), None);
        assert_eq!(output_type("output_bit_register_64"), Some(Bool));
        assert_eq!(output_type("output_bit_register_63"), None);
        assert_eq!(input_type("input_double_register_24"), Some(Double));
        assert_eq!(input_type("external_force_torque"), Some(Vector6d));
        assert_eq!(input_type("actual_q"), None);
        assert_eq!(input_int_register("input_int_register_24"), Some(24));
    }
}

//! The controller's status numbers as RTDE reports them (`robot_mode`, `safety_mode`,
//! `runtime_state`, `robot_status_bits`, `safety_status_bits`), by name, for the backend that
//! reads them and the simulator that writes them. Values as UR's client libraries define them.

/// `robot_mode`.
pub mod robot_mode {
    /// No controller.
    pub const NO_CONTROLLER: i32 = -1;
    /// Disconnected.
    pub const DISCONNECTED: i32 = 0;
    /// Confirm safety.
    pub const CONFIRM_SAFETY: i32 = 1;
    /// Booting.
    pub const BOOTING: i32 = 2;
    /// Powered off.
    pub const POWER_OFF: i32 = 3;
    /// Powered on, brakes engaged.
    pub const POWER_ON: i32 = 4;
    /// Powered, brakes engaged, idle.
    pub const IDLE: i32 = 5;
    /// Backdrive (brakes released by hand).
    pub const BACKDRIVE: i32 = 6;
    /// Brakes released, ready to move.
    pub const RUNNING: i32 = 7;
}

/// `safety_mode`.
pub mod safety_mode {
    /// Normal.
    pub const NORMAL: i32 = 1;
    /// Reduced mode.
    pub const REDUCED: i32 = 2;
    /// Protective stop (unlock on the dashboard).
    pub const PROTECTIVE_STOP: i32 = 3;
    /// Recovery mode.
    pub const RECOVERY: i32 = 4;
    /// Safeguard stop.
    pub const SAFEGUARD_STOP: i32 = 5;
    /// System emergency stop.
    pub const SYSTEM_EMERGENCY_STOP: i32 = 6;
    /// Robot emergency stop (the teach pendant's button).
    pub const ROBOT_EMERGENCY_STOP: i32 = 7;
    /// Safety violation.
    pub const VIOLATION: i32 = 8;
    /// Safety fault.
    pub const FAULT: i32 = 9;

    /// Either emergency stop.
    pub fn is_emergency_stop(mode: i64) -> bool {
        mode == SYSTEM_EMERGENCY_STOP as i64 || mode == ROBOT_EMERGENCY_STOP as i64
    }
}

/// `runtime_state` (of the controller's program).
pub mod runtime_state {
    /// Stopping.
    pub const STOPPING: u32 = 0;
    /// Stopped.
    pub const STOPPED: u32 = 1;
    /// Playing.
    pub const PLAYING: u32 = 2;
    /// Pausing.
    pub const PAUSING: u32 = 3;
    /// Paused.
    pub const PAUSED: u32 = 4;
    /// Resuming.
    pub const RESUMING: u32 = 5;
}

/// `robot_status_bits`: bit masks.
pub mod robot_status {
    /// Powered on.
    pub const POWER_ON: u32 = 1 << 0;
    /// A program is running.
    pub const PROGRAM_RUNNING: u32 = 1 << 1;
    /// The teach button is pressed.
    pub const TEACH_BUTTON: u32 = 1 << 2;
    /// The power button is pressed.
    pub const POWER_BUTTON: u32 = 1 << 3;
}

/// `safety_status_bits`: bit masks.
pub mod safety_status {
    /// Normal.
    pub const NORMAL: u32 = 1 << 0;
    /// Reduced mode.
    pub const REDUCED: u32 = 1 << 1;
    /// Protective stop.
    pub const PROTECTIVE_STOPPED: u32 = 1 << 2;
    /// Recovery mode.
    pub const RECOVERY: u32 = 1 << 3;
    /// Safeguard stop.
    pub const SAFEGUARD_STOPPED: u32 = 1 << 4;
    /// System emergency stop.
    pub const SYSTEM_EMERGENCY_STOPPED: u32 = 1 << 5;
    /// Robot emergency stop.
    pub const ROBOT_EMERGENCY_STOPPED: u32 = 1 << 6;
    /// Emergency stopped (either).
    pub const EMERGENCY_STOPPED: u32 = 1 << 7;
    /// Safety violation.
    pub const VIOLATION: u32 = 1 << 8;
    /// Safety fault.
    pub const FAULT: u32 = 1 << 9;
    /// Stopped due to safety.
    pub const STOPPED_DUE_TO_SAFETY: u32 = 1 << 10;
}

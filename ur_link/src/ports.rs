//! The controller's ports: where each UR interface listens.

/// RTDE (Real-Time Data Exchange).
pub const RTDE_PORT: u16 = 30004;
/// The dashboard server (power, brakes, program, modes).
pub const DASHBOARD_PORT: u16 = 29999;
/// The primary client interface (accepts URScript).
pub const PRIMARY_PORT: u16 = 30001;
/// The secondary client interface (accepts URScript; where our servo program is uploaded).
pub const SECONDARY_PORT: u16 = 30002;
/// The real-time client interface (accepts URScript).
pub const REALTIME_PORT: u16 = 30003;
/// The Robotiq URCap's gripper socket.
pub const ROBOTIQ_PORT: u16 = 63352;

/// The controller's TCP ports (UR's standard numbers, shifted together to run several
/// simulated controllers side by side).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Ports {
    /// RTDE.
    pub rtde: u16,
    /// Dashboard server.
    pub dashboard: u16,
    /// Primary interface (script).
    pub primary: u16,
    /// Secondary interface (script).
    pub secondary: u16,
    /// Real-time interface (script).
    pub realtime: u16,
    /// Robotiq gripper socket.
    pub gripper: u16,
}

impl Ports {
    /// The standard ports shifted by `offset`.
    pub fn with_offset(offset: u16) -> Self {
        Self {
            rtde: RTDE_PORT + offset,
            dashboard: DASHBOARD_PORT + offset,
            primary: PRIMARY_PORT + offset,
            secondary: SECONDARY_PORT + offset,
            realtime: REALTIME_PORT + offset,
            gripper: ROBOTIQ_PORT.wrapping_add(offset),
        }
    }
}

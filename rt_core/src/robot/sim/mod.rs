//! The simulated UR5e controller: RTDE, dashboard, script and gripper servers on loopback over a
//! 500 Hz simulation of the arm (see [`state`]). Start it with [`SimController::start`]; it stops
//! when dropped.

pub mod outputs;
pub mod server;
pub mod state;

pub use server::{Ports, SimController, SimFault, SimOptions};

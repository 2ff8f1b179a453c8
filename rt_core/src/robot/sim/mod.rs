//! The simulated UR5e controller: RTDE, dashboard, script and gripper servers on loopback over a
//! 500 Hz simulation of the arm (see [`state`]).

pub mod state;

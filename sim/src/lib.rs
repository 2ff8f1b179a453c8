//! sim: the simulated UR5e controller on loopback, for the servo, the fault suite and any RTDE
//! client (SDU's ur_rtde runs against it unchanged), and the cameras of its scene.
//!
//! RTDE, dashboard, script and gripper servers ([`server`]) over a 500 Hz simulation of the arm,
//! its safety system and our servo program ([`state`]); the outputs a client can subscribe to
//! ([`outputs`]); the scene's cameras ([`scene`]). Start it with [`SimController::start`]; it
//! stops when dropped. It speaks the protocols with `ur_link`'s codec, from the controller's
//! side.

pub mod dlo;
pub mod expert_episode;
pub mod ik;
pub mod lockstep;
pub mod outputs;
pub mod scene;
pub mod server;
pub mod state;

pub use server::{SimController, SimFault, SimHandle, SimOptions, WorldSpec};
pub use ur_link::Ports;

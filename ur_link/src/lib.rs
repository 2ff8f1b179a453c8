//! ur_link: the link to a real UR e-Series controller, as the servo and the run use it.
//!
//! - [`rtde`]: UR's Real-Time Data Exchange protocol (types, standard fields, codec, client);
//! - [`rtde_backend`]: the servo's [`rt_core::robot::RobotBackend`] over RTDE, clocked by the
//!   controller's output packages, driving our URScript servo program ([`urscript`]);
//! - [`dashboard`]: the dashboard server client (power, brakes, program, modes);
//! - [`gripper`]: the Robotiq 2F-85 socket client;
//! - [`ports`]: where each interface listens; [`status`]: the controller's status numbers.
//!
//! The simulated controller (`sim`) speaks the same protocols from the other side, with the
//! codec of this crate.

pub mod dashboard;
pub mod gripper;
pub mod ports;
pub mod rtde;
pub mod rtde_backend;
pub mod status;
pub mod urscript;

pub use ports::Ports;

//! rt_core: the hard real-time 500 Hz joint servo of dlo-servo.
//!
//! It turns timestamped action chunks from the ML worker into a smooth, limited joint command
//! stream: chunk validation, the lock-free rings, the C²-continuous splice, the limiter (jerk,
//! acceleration, velocity, position box with braking planned ahead, TCP workspace box), the servo
//! state machine and the real-time thread that runs it.
//!
//! What it must never do: allocate, lock or block inside the servo tick. Everything the tick
//! needs is allocated when the servo is built; `tests/no_alloc.rs` proves it with a counting
//! allocator.

pub mod kinematics;
pub mod limiter;

/// Number of arm joints.
pub const JOINTS: usize = 6;
/// Joint values of the arm, base to wrist 3.
pub type Joints = [f64; JOINTS];
pub mod audit;
pub mod chunk;
pub mod rings;
pub mod robot;
pub mod rt_thread;
pub mod scripted;
pub mod servo;
pub mod telemetry;
pub mod tracking;
pub mod trajectory;

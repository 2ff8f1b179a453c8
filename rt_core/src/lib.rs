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

pub mod audit;
pub mod chunk;
pub mod contract;
pub mod kinematics;
pub mod limiter;
pub mod rings;
pub mod robot;
pub mod rt_thread;
pub mod scripted;
pub mod servo;
pub mod telemetry;
pub mod tracking;
pub mod trajectory;

pub use contract::{JOINTS, Joints};

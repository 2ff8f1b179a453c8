//! The DLO world's physics: the four materials ([`material`]), the rod model ([`rod`], its
//! banded solver in [`banded`]) and the groove boards it lies on ([`board`]).
//! `docs/dlo_world.md` describes the models, their parameters and their tests.

pub mod banded;
pub mod board;
pub mod material;
pub mod rod;

pub use board::{Board, Profile, crank_centreline, s_centreline};
pub use material::DloParams;
pub use rod::{FreeSpace, Locale, Obstacle, Rod, RodSettings, StepReport, Vec3};

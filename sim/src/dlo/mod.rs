//! The DLO world's physics: the four materials ([`material`]), the rod model ([`rod`], its
//! banded solver in [`banded`]), the groove boards it lies on ([`board`]), the success test
//! of a laid DLO ([`success`]) and one episode's world of all of them ([`world`]).
//! `docs/dlo_world.md` describes the models, their parameters and their tests.

pub mod banded;
pub mod board;
pub mod expert;
pub mod material;
pub mod rod;
pub mod self_contact;
pub mod success;
pub mod world;

pub use board::{Board, Profile, crank_centreline, s_centreline};
pub use expert::{Expert, ExpertCommand, ExpertPhase, ExpertSettings, LookAhead};
pub use material::{DloParams, PlasticSet};
pub use rod::{FreeSpace, Locale, Obstacle, Rod, RodSettings, StepReport, Vec3};
pub use world::{InitialState, World, WorldEvent};

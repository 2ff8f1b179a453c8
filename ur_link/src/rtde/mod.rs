//! UR's Real-Time Data Exchange protocol: types, standard fields, the codec, and the client the
//! servo uses.

pub mod client;
pub mod codec;
pub mod fields;
pub mod types;

pub use codec::{
    ClientPackage, ControllerPackage, FrameReader, Recipe, RtdeError, TextMessage, UrVersion,
};
pub use types::{RtdeType, Value};

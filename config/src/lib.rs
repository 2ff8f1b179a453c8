//! Typed configuration of dlo-servo.
//!
//! A run is configured by one TOML file. Every table refuses unknown keys (a misspelt limit must
//! never be silently ignored), and [`Config::validate`] checks every value against the UR5e's
//! published limits: configured limits may be tighter than the robot's, never looser. Errors name
//! the key, the value, the allowed range and where the bound comes from.
//!
//! This crate uses only serde and toml; every other crate of the workspace depends on it.

mod schema;
pub mod ur5e;
mod validate;

pub use schema::*;
pub use validate::Violation;

use std::path::{Path, PathBuf};

/// The built-in profile for the simulated UR5e on loopback (the embedded default).
pub const SIM_PROFILE: &str = include_str!("../sim.toml");
/// The built-in profile for a real UR5e (e-Series, 500 Hz).
pub const UR5E_PROFILE: &str = include_str!("../ur5e.toml");

/// Why a configuration could not be used.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// The file could not be read.
    #[error(
        "cannot read config file {path}: {source} (give an existing TOML file, or leave --config out for the built-in sim profile)"
    )]
    Read {
        /// File that was asked for.
        path: PathBuf,
        /// Underlying I/O error.
        source: std::io::Error,
    },
    /// The text is not valid TOML for this schema (syntax, type, unknown or missing key).
    #[error("{origin}: {message}")]
    Parse {
        /// File name or profile name.
        origin: String,
        /// toml's message, which names the key and shows the line.
        message: String,
    },
    /// The values parsed but break a limit.
    #[error("{origin}: {} invalid value(s):\n{}", .violations.len(), validate::list(.violations))]
    Invalid {
        /// File name or profile name.
        origin: String,
        /// Every violation found, not only the first.
        violations: Vec<Violation>,
    },
}

/// Which built-in profile to start from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Profile {
    /// Simulated UR5e on loopback.
    Sim,
    /// Real UR5e.
    Ur5e,
}

impl Config {
    /// Parses TOML text without range checks; `origin` names it in errors. Call
    /// [`Config::validate`] after applying command-line overrides.
    pub fn parse_toml(text: &str, origin: &str) -> Result<Self, ConfigError> {
        toml::from_str(text).map_err(|e| ConfigError::Parse {
            origin: origin.to_string(),
            message: e.to_string(),
        })
    }

    /// Reads and parses a TOML file without range checks.
    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read {
            path: path.to_path_buf(),
            source,
        })?;
        Self::parse_toml(&text, &path.display().to_string())
    }

    /// Parses and validates TOML text.
    pub fn from_toml_str(text: &str, origin: &str) -> Result<Self, ConfigError> {
        let config = Self::parse_toml(text, origin)?;
        config.validate(origin)?;
        Ok(config)
    }

    /// Reads, parses and validates a TOML file.
    pub fn from_file(path: &Path) -> Result<Self, ConfigError> {
        let config = Self::load(path)?;
        config.validate(&path.display().to_string())?;
        Ok(config)
    }

    /// One of the built-in profiles, parsed but not validated: the UR5e profile needs the
    /// controller's address before it validates.
    pub fn builtin(profile: Profile) -> Self {
        let (text, name) = match profile {
            Profile::Sim => (SIM_PROFILE, "built-in profile config/sim.toml"),
            Profile::Ur5e => (UR5E_PROFILE, "built-in profile config/ur5e.toml"),
        };
        match Self::parse_toml(text, name) {
            Ok(c) => c,
            Err(e) => panic!("{e}"),
        }
    }

    /// Checks every value; `origin` names the configuration in the error.
    pub fn validate(&self, origin: &str) -> Result<(), ConfigError> {
        let violations = self.violations();
        if violations.is_empty() {
            Ok(())
        } else {
            Err(ConfigError::Invalid {
                origin: origin.to_string(),
                violations,
            })
        }
    }

    /// Every limit this configuration breaks; empty when it is valid.
    pub fn violations(&self) -> Vec<Violation> {
        validate::check(self)
    }
}

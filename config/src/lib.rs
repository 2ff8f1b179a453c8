//! Typed configuration of dlo-servo.
//!
//! A run is configured by one TOML file, which sets only what it changes over a built-in
//! profile (its [`BASE_KEY`] names which; `docs/configuration.md` describes the merge). Every
//! table refuses unknown keys (a misspelt limit must never be silently ignored), and
//! [`Config::validate`] checks every value of the merged result against the UR5e's published
//! limits: configured limits may be tighter than the robot's, never looser. Errors name the file,
//! the key, the value, the allowed range and where the bound comes from.
//!
//! This crate uses only serde and toml; every other crate of the workspace depends on it.

mod layered;
mod schema;
pub mod ur5e;
mod validate;

pub use layered::BASE_KEY;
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
    /// Parses TOML text without range checks; `origin` names it in errors. The text is an
    /// override file: it sets only what it changes over its base profile (its `base` key, else
    /// the profile of its `robot.kind`, else sim), and a complete profile is one that changes
    /// everything. Call [`Config::validate`] after applying command-line overrides.
    pub fn parse_toml(text: &str, origin: &str) -> Result<Self, ConfigError> {
        Self::parse_layered(text, origin).map(|(config, _)| config)
    }

    /// [`Config::parse_toml`], also returning how errors should name the merged result
    /// (`FILE over built-in profile config/sim.toml`).
    pub fn parse_layered(text: &str, origin: &str) -> Result<(Self, String), ConfigError> {
        let layered = layered::layer(text, origin)?;
        let described = format!("{origin} over {}", layered.base.origin());
        match toml::Value::Table(layered.merged).try_into::<Config>() {
            Ok(config) => Ok((config, described)),
            Err(e) => Err(ConfigError::Parse {
                origin: described,
                message: e.to_string().trim_end().to_string(),
            }),
        }
    }

    /// Reads and parses a TOML file (an override file, see [`Config::parse_toml`]) without
    /// range checks.
    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        Self::load_layered(path).map(|(config, _)| config)
    }

    /// [`Config::load`], also returning how errors should name the merged result.
    pub fn load_layered(path: &Path) -> Result<(Self, String), ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read {
            path: path.to_path_buf(),
            source,
        })?;
        Self::parse_layered(&text, &path.display().to_string())
    }

    /// Parses and validates TOML text.
    pub fn from_toml_str(text: &str, origin: &str) -> Result<Self, ConfigError> {
        let (config, described) = Self::parse_layered(text, origin)?;
        config.validate(&described)?;
        Ok(config)
    }

    /// Reads, parses and validates a TOML file.
    pub fn from_file(path: &Path) -> Result<Self, ConfigError> {
        let (config, described) = Self::load_layered(path)?;
        config.validate(&described)?;
        Ok(config)
    }

    /// One of the built-in profiles, parsed but not validated: the UR5e profile needs the
    /// controller's address before it validates.
    pub fn builtin(profile: Profile) -> Self {
        match toml::from_str(profile.text()) {
            Ok(c) => c,
            Err(e) => panic!("{}: {e}", profile.origin()),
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

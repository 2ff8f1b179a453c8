//! Override files: a configuration file sets only what it changes, over a built-in profile.
//!
//! Operators keep small files ("this cell's tighter velocity limits", "this PC's cameras") and
//! should not have to copy a whole profile to change one key. A file names its base with a
//! top-level `base = "sim"` or `base = "ur5e"`; without it the base is the UR5e profile when the
//! file says `robot.kind = "ur5e"`, else the sim profile. The file's tables merge into the base
//! key by key; arrays and plain values replace the base's whole value; `[cameras]` is the one
//! exception: a file that names any camera replaces the base's set of cameras (a PC with other
//! cameras must not inherit device nodes it does not have). The merged result is what is parsed
//! and validated, so a limit is checked whether it came from the file or from the base.

use toml::{Table, Value};

use crate::{ConfigError, Profile};

/// The top-level key that names an override file's base profile.
pub const BASE_KEY: &str = "base";

/// A file's text merged over its base profile.
pub(crate) struct Layered {
    /// The merged table, ready to deserialize (serde's errors name the dotted key).
    pub merged: Table,
    /// The base profile it was merged over.
    pub base: Profile,
}

/// Parses `text` (named `origin` in errors) and merges it over its base profile.
pub(crate) fn layer(text: &str, origin: &str) -> Result<Layered, ConfigError> {
    let mut own: Table = text
        .parse()
        .map_err(|e: toml::de::Error| ConfigError::Parse {
            origin: origin.to_string(),
            message: e.to_string(),
        })?;
    let base = match own.remove(BASE_KEY) {
        None => {
            let kind = own
                .get("robot")
                .and_then(|r| r.get("kind"))
                .and_then(Value::as_str);
            if kind == Some("ur5e") {
                Profile::Ur5e
            } else {
                Profile::Sim
            }
        }
        Some(Value::String(s)) if s == "sim" => Profile::Sim,
        Some(Value::String(s)) if s == "ur5e" => Profile::Ur5e,
        Some(other) => {
            return Err(ConfigError::Parse {
                origin: origin.to_string(),
                message: format!(
                    "base = {other}: the base profile is \"sim\" or \"ur5e\" (leave it out for \
                     the sim profile, or the UR5e profile when robot.kind = \"ur5e\")"
                ),
            });
        }
    };
    let mut merged: Table = base
        .text()
        .parse()
        .unwrap_or_else(|e| panic!("{}: {e}", base.origin()));
    merge(&mut merged, &own);
    Ok(Layered { merged, base })
}

/// Merges `over` into `into`: tables key by key, every other value replaced whole.
fn merge(into: &mut Table, over: &Table) {
    for (key, value) in over {
        match (into.get_mut(key), value) {
            (Some(Value::Table(base)), Value::Table(file)) if key != "cameras" => merge(base, file),
            _ => {
                into.insert(key.clone(), value.clone());
            }
        }
    }
}

impl Profile {
    /// The profile's TOML text.
    pub fn text(self) -> &'static str {
        match self {
            Profile::Sim => crate::SIM_PROFILE,
            Profile::Ur5e => crate::UR5E_PROFILE,
        }
    }

    /// How errors name the profile.
    pub fn origin(self) -> &'static str {
        match self {
            Profile::Sim => "built-in profile config/sim.toml",
            Profile::Ur5e => "built-in profile config/ur5e.toml",
        }
    }
}

//! Typed configuration: the robot, policy and training files in `configs/`.
//!
//! Each file is TOML read with serde into the structs of [`robot`], [`policy`] and [`train`].
//! Loading rejects unknown keys (a misspelt key is an error, not a silently ignored default) and
//! impossible values (a non-positive focal length, a non-orthonormal rotation, joint limits with
//! `min > max`...). Every error names the file, the key and the reason, so a user can fix the file
//! without reading code.
//!
//! These are plain data types with checks: nothing here depends on Burn or a transport, so the
//! robot side, training and export all read the same structs.

pub mod policy;
pub mod robot;
pub mod train;

use std::path::{Path, PathBuf};

pub use policy::PolicyConfig;
pub use robot::RobotConfig;
pub use train::TrainConfig;

/// A configuration file that could not be used.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ConfigError {
    /// The file could not be read.
    #[error("{}: cannot read: {source}", .file.display())]
    Io {
        file: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// The file is not valid TOML for this configuration (syntax, an unknown or missing key, a
    /// wrong type). The message names the key and the line.
    #[error("{}: {message}", .file.display())]
    Parse { file: PathBuf, message: String },
    /// A key holds an impossible value.
    #[error("{}: `{key}`: {reason}", .file.display())]
    Invalid { file: PathBuf, key: String, reason: String },
}

impl ConfigError {
    /// The key the error is about, where one is known.
    pub fn key(&self) -> Option<&str> {
        match self {
            ConfigError::Invalid { key, .. } => Some(key),
            _ => None,
        }
    }
}

/// An impossible value, before the file name is attached.
#[derive(Debug, Clone, PartialEq)]
pub struct Invalid {
    /// Dotted path of the key, e.g. `cameras[top].intrinsics.fx`.
    pub key: String,
    /// Why the value is impossible, with the value.
    pub reason: String,
}

impl Invalid {
    pub(crate) fn new(key: impl Into<String>, reason: impl Into<String>) -> Self {
        Self { key: key.into(), reason: reason.into() }
    }

    pub(crate) fn into_error(self, file: &Path) -> ConfigError {
        ConfigError::Invalid { file: file.to_path_buf(), key: self.key, reason: self.reason }
    }
}

/// A configuration that can check its own values.
pub trait Validate {
    /// The first impossible value found, if any.
    fn validate(&self) -> Result<(), Invalid>;
}

/// Reads, parses and validates one configuration file.
pub fn load<T>(path: impl AsRef<Path>) -> Result<T, ConfigError>
where
    T: serde::de::DeserializeOwned + Validate,
{
    let path = path.as_ref();
    let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Io { file: path.to_path_buf(), source })?;
    parse(path, &text)
}

/// Parses and validates configuration text; `path` names it in errors.
pub fn parse<T>(path: &Path, text: &str) -> Result<T, ConfigError>
where
    T: serde::de::DeserializeOwned + Validate,
{
    let value: T = toml::from_str(text)
        .map_err(|e| ConfigError::Parse { file: path.to_path_buf(), message: e.to_string().trim_end().to_string() })?;
    value.validate().map_err(|e| e.into_error(path))?;
    Ok(value)
}

// Small checks shared by the three files. Each returns the error for `key`.

pub(crate) fn positive(key: &str, v: f64) -> Result<(), Invalid> {
    if v.is_finite() && v > 0.0 {
        Ok(())
    } else {
        Err(Invalid::new(key, format!("must be a positive number, got {v}")))
    }
}

/// `v` must be positive and at most `max`: a safety limit past `max` stops being one (`why`).
pub(crate) fn bounded(key: &str, v: f64, max: f64, why: &str) -> Result<(), Invalid> {
    positive(key, v)?;
    if v <= max { Ok(()) } else { Err(Invalid::new(key, format!("{v} is above {max}: {why}"))) }
}

pub(crate) fn non_negative(key: &str, v: f64) -> Result<(), Invalid> {
    if v.is_finite() && v >= 0.0 {
        Ok(())
    } else {
        Err(Invalid::new(key, format!("must be a non-negative number, got {v}")))
    }
}

pub(crate) fn at_least(key: &str, v: usize, min: usize) -> Result<(), Invalid> {
    if v >= min { Ok(()) } else { Err(Invalid::new(key, format!("must be at least {min}, got {v}"))) }
}

pub(crate) fn fraction(key: &str, v: f64, inclusive_one: bool) -> Result<(), Invalid> {
    let ok = v.is_finite() && v >= 0.0 && if inclusive_one { v <= 1.0 } else { v < 1.0 };
    let upper = if inclusive_one { "1]" } else { "1)" };
    if ok { Ok(()) } else { Err(Invalid::new(key, format!("must lie in [0, {upper}, got {v}"))) }
}

pub(crate) fn ordered(key: &str, lo: f64, hi: f64) -> Result<(), Invalid> {
    if lo.is_finite() && hi.is_finite() && lo < hi {
        Ok(())
    } else {
        Err(Invalid::new(key, format!("min must be below max, got min {lo} and max {hi}")))
    }
}

pub(crate) fn unique_names<'a>(key: &str, names: impl Iterator<Item = &'a str>) -> Result<(), Invalid> {
    let mut seen: Vec<&str> = Vec::new();
    for n in names {
        if n.is_empty() {
            return Err(Invalid::new(key, "names must not be empty"));
        }
        if seen.contains(&n) {
            return Err(Invalid::new(key, format!("name `{n}` appears twice")));
        }
        seen.push(n);
    }
    Ok(())
}

//! The run config: TOML, `deny_unknown_fields`, every field defaulting to the paper's
//! value (`configs/paper.toml`, embedded in the binary), validated as a whole.

use serde::{Deserialize, Serialize};
use sim::config::{ConfigErrors, EnvConfig};
use std::path::Path;

/// The paper config (Table 1 and ENVIRONMENT.md), as shipped in `configs/paper.toml`.
pub const PAPER_TOML: &str = include_str!("../../configs/paper.toml");

/// A whole run's config. Later sections (learning, workers) join `env` here.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Config {
    /// The environment (`[env]`, defined in `sim`).
    pub env: EnvConfig,
}

/// Why a config could not be used.
#[derive(Debug, thiserror::Error)]
pub enum ConfigLoadError {
    /// The file could not be read.
    #[error("cannot read config {path}")]
    Io {
        path: String,
        #[source]
        source: std::io::Error,
    },
    /// Not TOML.
    #[error("{origin}: not valid TOML: {message}")]
    Syntax { origin: String, message: String },
    /// A field that does not exist or has the wrong type.
    #[error("{origin}: {path}: {message}")]
    Field { origin: String, path: String, message: String },
    /// Values that break a rule.
    #[error("{origin}: invalid config:\n{errors}")]
    Invalid { origin: String, errors: ConfigErrors },
    /// The resolved config could not be written as TOML.
    #[error("cannot write config as TOML: {0}")]
    Serialize(String),
}

impl Config {
    /// The embedded paper config.
    pub fn paper() -> Self {
        Self::from_toml_str(PAPER_TOML, "configs/paper.toml (embedded)").expect("the embedded paper config is valid")
    }

    /// Parses and validates TOML text; `origin` names it in errors (a path, "inline").
    pub fn from_toml_str(text: &str, origin: &str) -> Result<Self, ConfigLoadError> {
        let value: toml::Value = toml::from_str(text).map_err(|e| ConfigLoadError::Syntax {
            origin: origin.to_string(),
            message: e.to_string().trim_end().to_string(),
        })?;
        let cfg: Config = serde_path_to_error::deserialize(value).map_err(|e| ConfigLoadError::Field {
            origin: origin.to_string(),
            path: e.path().to_string(),
            message: strip_location(&e.inner().to_string()),
        })?;
        cfg.validate().map_err(|errors| ConfigLoadError::Invalid { origin: origin.to_string(), errors })?;
        Ok(cfg)
    }

    /// Reads, parses and validates a TOML file.
    pub fn load(path: &Path) -> Result<Self, ConfigLoadError> {
        let text = std::fs::read_to_string(path)
            .map_err(|source| ConfigLoadError::Io { path: path.display().to_string(), source })?;
        Self::from_toml_str(&text, &path.display().to_string())
    }

    /// Checks every value of every section.
    pub fn validate(&self) -> Result<(), ConfigErrors> {
        self.env.validate("env.")
    }

    /// The config as TOML, every field written out.
    pub fn to_toml(&self) -> Result<String, ConfigLoadError> {
        toml::to_string(self).map_err(|e| ConfigLoadError::Serialize(e.to_string()))
    }
}

/// toml's value deserializer appends "\nin `path`"; the path is already in our message.
fn strip_location(message: &str) -> String {
    match message.rsplit_once("\nin `") {
        Some((head, _)) => head.trim_end().to_string(),
        None => message.trim_end().to_string(),
    }
}

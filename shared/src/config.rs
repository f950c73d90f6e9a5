//! The run config: TOML, `deny_unknown_fields`, every field defaulting to the paper's
//! value (`configs/paper.toml`, embedded in the binary), validated as a whole.

use serde::{Deserialize, Serialize};
use sim::config::{ConfigError, ConfigErrors, EnvConfig};
use std::path::Path;

/// The paper config (Table 1 and ENVIRONMENT.md), as shipped in `configs/paper.toml`.
pub const PAPER_TOML: &str = include_str!("../../configs/paper.toml");

/// A whole run's config. Later sections (MAPPO, workers) join these.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Config {
    /// The environment (`[env]`, defined in `sim`).
    pub env: EnvConfig,
    /// The networks (`[model]`, LEARNING.md).
    pub model: ModelConfig,
}

/// What the critic outputs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CriticOutput {
    /// One value per agent: V_i = w^T [rho(mean_j phi_j); phi_i] + b.
    PerAgent,
    /// The paper's V(s) = w^T rho(mean_j phi_j) + b, broadcast to every agent.
    Shared,
}

/// `[model]`: the networks of LEARNING.md.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ModelConfig {
    /// Hidden width of the GATv2 layer per head. Default 128.
    pub gat_hidden: usize,
    /// GATv2 attention heads (concatenated). Default 1.
    pub gat_heads: usize,
    /// Negative slope of the LeakyReLU inside the attention. Default 0.2.
    pub gat_negative_slope: f64,
    /// Hidden widths of each agent type's head (ELU). Default [256, 256].
    pub head_hidden: Vec<usize>,
    /// Widths of the critic's per-agent phi (ELU). Default [128, 128].
    pub critic_phi_hidden: Vec<usize>,
    /// Widths of the critic's pooled rho (ELU). Default [256, 256].
    pub critic_rho_hidden: Vec<usize>,
    /// `"per_agent"` or `"shared"`. Default `"per_agent"`.
    pub critic_output: CriticOutput,
    /// softplus(x + b) = this at x = 0: BenchMARL's "biased_softplus_1.0". Default 1.0.
    pub scale_softplus_at_zero: f64,
    /// Floor of the TanhNormal scale. Default 1e-4.
    pub scale_min: f64,
}

impl Default for ModelConfig {
    fn default() -> Self {
        ModelConfig {
            gat_hidden: 128,
            gat_heads: 1,
            gat_negative_slope: 0.2,
            head_hidden: vec![256, 256],
            critic_phi_hidden: vec![128, 128],
            critic_rho_hidden: vec![256, 256],
            critic_output: CriticOutput::PerAgent,
            scale_softplus_at_zero: 1.0,
            scale_min: 1e-4,
        }
    }
}

impl ModelConfig {
    /// Checks every value, paths under `model.`.
    pub fn validate(&self) -> Vec<ConfigError> {
        let mut errors = Vec::new();
        let mut fail = |field: &str, value: String, rule: &str| {
            errors.push(ConfigError { path: format!("model.{field}"), value, rule: rule.to_string() })
        };
        for (field, v) in [("gat_hidden", self.gat_hidden), ("gat_heads", self.gat_heads)] {
            if v == 0 || v > 65536 {
                fail(field, v.to_string(), "must be in 1..=65536");
            }
        }
        if !(self.gat_negative_slope.is_finite() && (0.0..1.0).contains(&self.gat_negative_slope)) {
            fail("gat_negative_slope", self.gat_negative_slope.to_string(), "must lie in [0, 1)");
        }
        for (field, v) in [
            ("head_hidden", &self.head_hidden),
            ("critic_phi_hidden", &self.critic_phi_hidden),
            ("critic_rho_hidden", &self.critic_rho_hidden),
        ] {
            if v.is_empty() || v.iter().any(|&w| w == 0 || w > 65536) {
                fail(field, format!("{v:?}"), "must hold at least one width, each in 1..=65536");
            }
        }
        if !(self.scale_softplus_at_zero.is_finite() && self.scale_softplus_at_zero > 0.0) {
            fail("scale_softplus_at_zero", self.scale_softplus_at_zero.to_string(), "must be a finite number > 0");
        }
        if !(self.scale_min.is_finite() && self.scale_min > 0.0) {
            fail("scale_min", self.scale_min.to_string(), "must be a finite number > 0");
        }
        errors
    }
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
        let mut errors = match self.env.validate("env.") {
            Ok(()) => Vec::new(),
            Err(ConfigErrors(e)) => e,
        };
        errors.extend(self.model.validate());
        if errors.is_empty() { Ok(()) } else { Err(ConfigErrors(errors)) }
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

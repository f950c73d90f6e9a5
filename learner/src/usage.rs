//! What every command shares, below the command line: [`UsageError`] (exit status 2)
//! with [`usage_bail!`](crate::usage_bail) and [`usage_ensure!`](crate::usage_ensure),
//! [`exit_status`], and [`ConfigArgs`] (`--config` and `--set`). A leaf module, so the
//! parts the commands call need nothing of the command line above them.

use std::path::PathBuf;

/// A mistake in how skein was called (a flag, a combination of flags, a `--set`, a
/// config): `skein` exits with status 2 for it, and 1 for failures while running.
#[derive(Debug)]
pub struct UsageError(pub String);

impl std::fmt::Display for UsageError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::error::Error for UsageError {}

/// Returns early with a [`UsageError`] (exit status 2), formatted like `anyhow::bail!`.
#[macro_export]
macro_rules! usage_bail {
    ($($arg:tt)*) => {
        return Err(anyhow::Error::new($crate::usage::UsageError(format!($($arg)*))))
    };
}

/// Like `anyhow::ensure!`, with a [`UsageError`] (exit status 2).
#[macro_export]
macro_rules! usage_ensure {
    ($cond:expr, $($arg:tt)*) => {
        if !$cond {
            $crate::usage_bail!($($arg)*);
        }
    };
}

/// The exit status for an error: 2 when its chain holds a usage error or a config that
/// could not be used (file, TOML, field, `--set`, rule), else 1.
pub fn exit_status(e: &anyhow::Error) -> u8 {
    let usage = e.chain().any(|c| {
        c.is::<UsageError>()
            || c.is::<shared::config::ConfigLoadError>()
            || c.is::<sim::config::ConfigErrors>()
            || matches!(
                c.downcast_ref::<actor::eval::EvalError>(),
                Some(actor::eval::EvalError::Empty { .. } | actor::eval::EvalError::TooLong { .. })
            )
    });
    if usage { 2 } else { 1 }
}

/// `--config FILE` and `--set KEY=VALUE`, for every command that builds a config.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct ConfigArgs {
    /// Config file (default: the embedded paper config, reward scheme R4).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Override a config field, e.g. `--set env.safety.filter=braking` (repeatable).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub sets: Vec<String>,
}

impl ConfigArgs {
    /// The config: the file (or the paper's), then every `--set`, validated.
    pub fn resolve(&self) -> anyhow::Result<shared::config::Config> {
        Ok(shared::config::Config::resolve(self.config.as_deref(), &self.sets)?)
    }
}

//! `skein config check` and `skein config show`.

use anyhow::Context;
use shared::config::{Config, ConfigLoadError};
use std::path::Path;
use std::process::ExitCode;

/// Validates a file: prints the resolved config on success; prints every error and
/// returns exit code 1 otherwise.
pub fn check(file: &Path) -> anyhow::Result<ExitCode> {
    match Config::load(file) {
        Ok(cfg) => {
            println!("# {}: valid", file.display());
            print!("{}", cfg.to_toml()?);
            Ok(ExitCode::SUCCESS)
        }
        Err(e @ ConfigLoadError::Io { .. }) => Err(e.into()),
        Err(e) => {
            eprintln!("{e}");
            Ok(ExitCode::from(1))
        }
    }
}

/// Prints the resolved config (the file's, or the embedded paper config) as TOML.
pub fn show(file: Option<&Path>) -> anyhow::Result<ExitCode> {
    let cfg = match file {
        Some(f) => Config::load(f).with_context(|| format!("config {}", f.display()))?,
        None => Config::paper(),
    };
    print!("{}", cfg.to_toml()?);
    Ok(ExitCode::SUCCESS)
}

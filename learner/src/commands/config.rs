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

/// Prints the resolved config (the file's, or the embedded paper config) as TOML. For a
/// file, a header first lists every key whose value differs from the embedded paper
/// config, with the paper's value and the file's own comment on that key (its why).
pub fn show(file: Option<&Path>) -> anyhow::Result<ExitCode> {
    let cfg = match file {
        Some(f) => Config::load(f).with_context(|| format!("config {}", f.display()))?,
        None => Config::paper(),
    };
    if let Some(f) = file {
        let source = std::fs::read_to_string(f).with_context(|| format!("cannot read {}", f.display()))?;
        print!("{}", differences(&cfg, &f.display().to_string(), &source)?);
    }
    print!("{}", cfg.to_toml()?);
    Ok(ExitCode::SUCCESS)
}

/// The header of `show`: one comment line per key of `cfg` that differs from the paper
/// config, `key = value (paper: value): comment`.
fn differences(cfg: &Config, name: &str, source: &str) -> anyhow::Result<String> {
    let comments = key_comments(source);
    let diffs = crate::run::run_dir::differing_keys(cfg, &Config::paper())?;
    let count = match diffs.len() {
        1 => "1 key differs".to_string(),
        n => format!("{n} keys differ"),
    };
    let mut out = format!("# {name}: {count} from the embedded paper config (configs/paper.toml)\n");
    for (key, ours, paper) in diffs {
        let show = |v: Option<toml::Value>| v.map_or("(none)".to_string(), |v| v.to_string());
        let why = comments.get(&key).map_or("(no comment in the file)", String::as_str);
        out.push_str(&format!("#   {key} = {} (paper: {}): {why}\n", show(ours), show(paper)));
    }
    out.push('\n');
    Ok(out)
}

/// The trailing `# comment` of every `key = value` line of a TOML file, by dotted key
/// (`[table]` headers give the prefix). Lines whose value holds a `#` inside a string
/// are rare in configs; their comment is taken from the last `#`.
fn key_comments(source: &str) -> std::collections::HashMap<String, String> {
    let mut table = String::new();
    let mut out = std::collections::HashMap::new();
    for line in source.lines() {
        let line = line.trim();
        if let Some(header) = line.strip_prefix('[') {
            table = header.split(']').next().unwrap_or("").trim().to_string();
            continue;
        }
        let (Some((key, rest)), Some((_, comment))) = (line.split_once('='), line.rsplit_once('#')) else { continue };
        if key.contains('#') || !rest.contains('#') {
            continue;
        }
        let key = key.trim();
        let full = if table.is_empty() { key.to_string() } else { format!("{table}.{key}") };
        out.insert(full, comment.trim().to_string());
    }
    out
}

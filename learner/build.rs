//! Embeds the git revision skein was built from (`SKEIN_GIT_REVISION`, "unknown" outside
//! a git checkout or without git), so a run directory can say which code wrote it.

use std::path::{Component, Path, PathBuf};
use std::process::Command;

/// `to` relative to the directory `from` (both absolute); `to` itself where they share
/// no root.
fn relative(from: &Path, to: &Path) -> PathBuf {
    let (a, b): (Vec<Component>, Vec<Component>) = (from.components().collect(), to.components().collect());
    let common = a.iter().zip(&b).take_while(|(x, y)| x == y).count();
    if common == 0 {
        return to.to_path_buf();
    }
    let mut out: PathBuf = a[common..].iter().map(|_| Component::ParentDir).collect();
    out.extend(&b[common..]);
    out
}

fn git(args: &[&str]) -> Option<String> {
    let out = Command::new("git").args(args).output().ok()?;
    out.status.success().then(|| String::from_utf8_lossy(&out.stdout).trim().to_string())
}

fn main() {
    let revision = git(&["rev-parse", "HEAD"]).filter(|r| !r.is_empty());
    let text = match &revision {
        // Uncommitted changes to tracked files at build time: "-dirty".
        Some(r) => match git(&["status", "--porcelain", "--untracked-files=no"]) {
            Some(s) if !s.is_empty() => format!("{r}-dirty"),
            _ => r.clone(),
        },
        None => "unknown".to_string(),
    };
    println!("cargo:rustc-env=SKEIN_GIT_REVISION={text}");
    // Rebuild when HEAD moves (checkout, commit) or the index changes (add, commit). The
    // paths are relative to this package: checkouts that share a CARGO_TARGET_DIR share
    // this script's output too, and each must look at its own git files (absolute paths
    // would make one checkout's build report another's revision).
    if let Some(dir) = git(&["rev-parse", "--absolute-git-dir"]) {
        let mut files: Vec<String> = ["HEAD", "index", "packed-refs"].iter().map(|f| f.to_string()).collect();
        files.extend(git(&["symbolic-ref", "-q", "HEAD"]));
        let here = std::env::var("CARGO_MANIFEST_DIR").unwrap_or_default();
        // Only files that exist: a missing one would rerun this script on every build.
        for f in files.iter().map(|f| format!("{dir}/{f}")).filter(|p| Path::new(p).exists()) {
            println!("cargo:rerun-if-changed={}", relative(Path::new(&here), Path::new(&f)).display());
        }
    }
    println!("cargo:rerun-if-changed=build.rs");
}

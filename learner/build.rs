//! Embeds the git revision skein was built from (`SKEIN_GIT_REVISION`, "unknown" outside
//! a git checkout or without git), so a run directory can say which code wrote it.

use std::process::Command;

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
    // Rebuild when HEAD moves (checkout, commit) or the index changes (add, commit).
    if let Some(dir) = git(&["rev-parse", "--absolute-git-dir"]) {
        let mut files: Vec<String> = ["HEAD", "index", "packed-refs"].iter().map(|f| f.to_string()).collect();
        files.extend(git(&["symbolic-ref", "-q", "HEAD"]));
        // Only files that exist: a missing one would rerun this script on every build.
        for f in files.iter().map(|f| format!("{dir}/{f}")).filter(|p| std::path::Path::new(p).exists()) {
            println!("cargo:rerun-if-changed={f}");
        }
    }
    println!("cargo:rerun-if-changed=build.rs");
}

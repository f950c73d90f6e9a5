//! Scratch directories of the integration tests (this crate's and the `tests` crate's,
//! which includes this file by path), in Cargo's directory for them (`target/tmp`, which
//! `cargo clean` empties): removed when the test that made one passes, kept when it fails
//! so that its run directory (train.log, metrics, checkpoints) can be read, and its path
//! printed then. Before, every `cargo test` left ~100 MB of run directories in /tmp.

#![allow(dead_code)] // each test file uses a part of it

use std::ops::Deref;
use std::path::{Path, PathBuf};

/// A directory under `CARGO_TARGET_TMPDIR`, named `skein-<kind>-<pid>-<name>`, whatever
/// was there before removed. Dereferences to its path.
pub struct Scratch(PathBuf);

impl Scratch {
    /// The path, fresh and not created (for commands that must create it themselves).
    pub fn path(kind: &str, name: &str) -> Self {
        let d = Path::new(env!("CARGO_TARGET_TMPDIR")).join(format!("skein-{kind}-{}-{name}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        Scratch(d)
    }

    /// The directory, fresh and created.
    pub fn dir(kind: &str, name: &str) -> Self {
        let s = Self::path(kind, name);
        std::fs::create_dir_all(&s.0).unwrap_or_else(|e| panic!("creating {}: {e}", s.0.display()));
        s
    }
}

impl Deref for Scratch {
    type Target = Path;
    fn deref(&self) -> &Path {
        &self.0
    }
}

impl AsRef<Path> for Scratch {
    fn as_ref(&self) -> &Path {
        &self.0
    }
}

impl Drop for Scratch {
    fn drop(&mut self) {
        if std::thread::panicking() {
            eprintln!("kept {} of the failed test", self.0.display());
        } else {
            let _ = std::fs::remove_dir_all(&self.0);
        }
    }
}

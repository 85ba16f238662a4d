//! Scratch paths for the unit tests.

use std::path::{Path, PathBuf};

/// A path `name` (not created) in a fresh directory, removed with everything in it when
/// dropped — also when the test fails.
pub struct Tmp {
    _dir: tempfile::TempDir,
    path: PathBuf,
}

impl std::ops::Deref for Tmp {
    type Target = PathBuf;
    fn deref(&self) -> &PathBuf {
        &self.path
    }
}

impl AsRef<Path> for Tmp {
    fn as_ref(&self) -> &Path {
        &self.path
    }
}

pub fn tmp(name: &str) -> Tmp {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join(name);
    Tmp { _dir: dir, path }
}

//! Scratch space for the integration tests: one directory per test binary under Cargo's
//! `target/tmp` (`CARGO_TARGET_TMPDIR`), emptied on first use in a run. Why not `/tmp` with the
//! process id: every run left its files behind (a full suite wrote about 1 GB there a run), and a
//! fixed name per binary means the next run reuses the space instead of adding to it. Files
//! stay after the run, for a look at what a failing test wrote.

// Each test file uses a part of this module; what one file leaves unused is not dead.
#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

/// `name` inside this test binary's scratch directory (made, empty, on the first call).
pub fn path(name: &str) -> PathBuf {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join(env!("CARGO_CRATE_NAME"));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).expect("the test scratch directory under target/tmp");
        dir
    })
    .join(name)
}

/// A fresh, empty directory `name` inside the scratch directory.
pub fn fresh_dir(name: &str) -> PathBuf {
    let dir = path(name);
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("a test scratch directory");
    dir
}

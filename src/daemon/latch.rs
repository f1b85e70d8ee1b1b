//! The e-stop latch on disk (`robot.state_dir`): a crash or a watchdog restart must not
//! clear an emergency stop, so the daemon shell records the latch whenever the control core
//! engages or releases it, and a starting daemon reads it back before its first tick.
//!
//! The file is `<state_dir>/estop.json`, `{"estop_latched": true}`. It is replaced whole
//! (temporary file, fsync, rename, fsync of the directory), so a crash leaves either the old
//! or the new state, never half a file. A file that cannot be read or parsed counts as
//! latched: an operator releasing a latch that was not needed costs a command, a lost latch
//! may cost a collision. A missing file (first start on this robot) counts as released.

use crate::control::Mode;
use serde::{Deserialize, Serialize};
use std::io::Write;
use std::path::{Path, PathBuf};

/// The state file's name inside `robot.state_dir`.
pub const FILE_NAME: &str = "estop.json";

/// What the file holds.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct LatchState {
    estop_latched: bool,
}

#[derive(Debug, thiserror::Error)]
pub enum LatchError {
    #[error("e-stop state file {}: cannot read: {source}", path.display())]
    Read {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("e-stop state file {}: malformed ({reason})", path.display())]
    Malformed { path: PathBuf, reason: String },
    #[error("e-stop state file {}: cannot write: {source}", path.display())]
    Write {
        path: PathBuf,
        source: std::io::Error,
    },
}

/// The state file of one state directory.
#[derive(Clone, Debug)]
pub struct LatchFile {
    dir: PathBuf,
    path: PathBuf,
}

impl LatchFile {
    /// The file in `dir`; `None` for an empty path (persistence off).
    pub fn in_dir(dir: &Path) -> Option<Self> {
        if dir.as_os_str().is_empty() {
            return None;
        }
        Some(Self {
            dir: dir.to_path_buf(),
            path: dir.join(FILE_NAME),
        })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Whether the latch was engaged: `Ok(false)` when there is no file yet, an error when
    /// the file exists but cannot be read or parsed (the caller treats that as latched).
    pub fn load(&self) -> Result<bool, LatchError> {
        let text = match std::fs::read_to_string(&self.path) {
            Ok(t) => t,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(false),
            Err(source) => {
                return Err(LatchError::Read {
                    path: self.path.clone(),
                    source,
                })
            }
        };
        serde_json::from_str::<LatchState>(&text)
            .map(|s| s.estop_latched)
            .map_err(|e| LatchError::Malformed {
                path: self.path.clone(),
                reason: e.to_string(),
            })
    }

    /// Replaces the file atomically with `latched`.
    pub fn store(&self, latched: bool) -> Result<(), LatchError> {
        let write_err = |source| LatchError::Write {
            path: self.path.clone(),
            source,
        };
        let tmp = self.dir.join(format!(".{FILE_NAME}.tmp"));
        let body = serde_json::to_string(&LatchState {
            estop_latched: latched,
        })
        .map_err(|e| write_err(std::io::Error::other(e)))?;
        {
            let mut f = std::fs::File::create(&tmp).map_err(write_err)?;
            f.write_all(body.as_bytes()).map_err(write_err)?;
            f.write_all(b"\n").map_err(write_err)?;
            // The data is on disk before the rename makes it the state.
            f.sync_all().map_err(write_err)?;
        }
        std::fs::rename(&tmp, &self.path).map_err(write_err)?;
        // And the rename itself survives a power cut.
        std::fs::File::open(&self.dir)
            .and_then(|d| d.sync_all())
            .map_err(write_err)
    }
}

/// The daemon's side: writes the file when the core's mode enters or leaves `estop`.
#[derive(Debug)]
pub struct LatchRecorder {
    file: LatchFile,
    recorded: bool,
    /// The last write failed (logged once per failing streak, retried every tick).
    failing: bool,
}

impl LatchRecorder {
    /// `recorded` is what the file says now (or what the daemon started with).
    pub fn new(file: LatchFile, recorded: bool) -> Self {
        Self {
            file,
            recorded,
            failing: false,
        }
    }

    /// The mode after a tick; writes the file when the latch changed. Returns the write
    /// error of a new failing streak (the caller logs it), `None` otherwise.
    pub fn observe(&mut self, mode: Mode) -> Option<LatchError> {
        let latched = mode == Mode::Estop;
        if latched == self.recorded {
            return None;
        }
        match self.file.store(latched) {
            Ok(()) => {
                self.recorded = latched;
                self.failing = false;
                None
            }
            Err(e) => {
                let first = !self.failing;
                self.failing = true;
                first.then_some(e)
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn temp_dir(name: &str) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("odbot-latch-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).expect("temp dir");
        dir
    }

    #[test]
    fn an_empty_state_dir_means_no_persistence() {
        assert!(LatchFile::in_dir(Path::new("")).is_none());
    }

    #[test]
    fn the_latch_round_trips_and_a_missing_file_is_released() {
        let dir = temp_dir("roundtrip");
        let f = LatchFile::in_dir(&dir).expect("file");
        assert!(!f.load().expect("no file yet"));
        f.store(true).expect("store");
        assert!(f.load().expect("load"));
        f.store(false).expect("store");
        assert!(!f.load().expect("load"));
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn a_write_replaces_the_file_whole_and_leaves_no_temporary() {
        let dir = temp_dir("atomic");
        let f = LatchFile::in_dir(&dir).expect("file");
        // A temporary left by a crash mid-write is neither read nor kept.
        std::fs::write(dir.join(format!(".{FILE_NAME}.tmp")), "{\"estop_la").expect("tmp");
        f.store(true).expect("store");
        let names: Vec<String> = std::fs::read_dir(&dir)
            .expect("dir")
            .filter_map(|e| e.ok())
            .map(|e| e.file_name().to_string_lossy().into_owned())
            .collect();
        assert_eq!(names, vec![FILE_NAME.to_string()]);
        let text = std::fs::read_to_string(f.path()).expect("read");
        assert_eq!(text, "{\"estop_latched\":true}\n");
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn a_corrupt_or_unreadable_file_is_an_error_naming_the_file() {
        let dir = temp_dir("corrupt");
        let f = LatchFile::in_dir(&dir).expect("file");
        for body in [
            "",
            "{\"estop_latched\":",
            "yes",
            "{\"estop_latched\":\"no\"}",
        ] {
            std::fs::write(f.path(), body).expect("write");
            let e = f.load().expect_err(body);
            assert!(matches!(e, LatchError::Malformed { .. }), "{body:?}: {e}");
            assert!(e.to_string().contains(FILE_NAME), "{e}");
        }
        // A directory in the file's place cannot be read.
        std::fs::remove_file(f.path()).expect("rm");
        std::fs::create_dir(f.path()).expect("mkdir");
        let e = f.load().expect_err("a directory");
        assert!(matches!(e, LatchError::Read { .. }), "{e}");
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn the_recorder_writes_on_engage_and_release_only() {
        let dir = temp_dir("recorder");
        let f = LatchFile::in_dir(&dir).expect("file");
        let mut r = LatchRecorder::new(f.clone(), false);
        assert!(r.observe(Mode::Auto).is_none());
        assert!(!f.path().exists(), "no change, no write");
        assert!(r.observe(Mode::Estop).is_none());
        assert!(f.load().expect("load"));
        assert!(r.observe(Mode::Hold).is_none());
        assert!(!f.load().expect("load"));
        // A directory that went away: the error is reported once, the write retried.
        let _ = std::fs::remove_dir_all(&dir);
        assert!(r.observe(Mode::Estop).is_some());
        assert!(r.observe(Mode::Estop).is_none());
        std::fs::create_dir_all(&dir).expect("mkdir");
        assert!(r.observe(Mode::Estop).is_none());
        assert!(f.load().expect("written on the retry"));
        let _ = std::fs::remove_dir_all(&dir);
    }
}

//! Crash-safe files of a recording in progress: append-only line logs handed to the kernel on
//! a period (a `kill -9` loses at most the last period; a power cut what the disk had not
//! synced) and synced to disk at the end, and whole files replaced by write-then-rename, so a
//! reader never finds half of one. `odbot record` writes its fixture with these into a staging
//! directory and moves the finished fixture into place only once it is complete.

use super::fixture::{err, RecordError};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Duration;

/// How often a recording's buffered lines and video are handed to the kernel.
pub const FLUSH_PERIOD: Duration = Duration::from_secs(1);

/// An append-only text file of lines.
pub struct LineLog {
    path: PathBuf,
    file: std::io::BufWriter<std::fs::File>,
}

impl LineLog {
    /// Creates (truncates) `path`, starting with `header` when given.
    pub fn create(path: &Path, header: Option<&str>) -> Result<Self, RecordError> {
        let file = std::fs::File::create(path).map_err(|e| err(path, e))?;
        let mut log = Self {
            path: path.to_path_buf(),
            file: std::io::BufWriter::new(file),
        };
        if let Some(h) = header {
            log.append(h)?;
        }
        Ok(log)
    }

    /// Appends `line` and a line end (buffered until the next flush).
    pub fn append(&mut self, line: &str) -> Result<(), RecordError> {
        self.file
            .write_all(line.as_bytes())
            .and_then(|()| self.file.write_all(b"\n"))
            .map_err(|e| err(&self.path, e))
    }

    /// Hands the buffered lines to the kernel.
    pub fn flush(&mut self) -> Result<(), RecordError> {
        self.file.flush().map_err(|e| err(&self.path, e))
    }

    /// Flushes and syncs the file to disk.
    pub fn finish(mut self) -> Result<(), RecordError> {
        self.flush()?;
        self.file
            .get_ref()
            .sync_all()
            .map_err(|e| err(&self.path, e))
    }
}

/// Replaces `path` with `text` atomically: a temporary file in the same directory, synced,
/// renamed over `path`, and the directory synced (so the rename itself is on disk).
pub fn replace_file(path: &Path, text: &str) -> Result<(), RecordError> {
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let tmp = path.with_file_name(format!(".{name}.tmp"));
    let write = || -> std::io::Result<()> {
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(text.as_bytes())?;
        f.sync_all()
    };
    write().map_err(|e| err(&tmp, e))?;
    std::fs::rename(&tmp, path).map_err(|e| err(path, e))?;
    match path.parent().filter(|p| !p.as_os_str().is_empty()) {
        Some(dir) => sync_dir(dir),
        None => sync_dir(Path::new(".")),
    }
}

/// Syncs a directory's entries (new and renamed files) to disk.
pub fn sync_dir(dir: &Path) -> Result<(), RecordError> {
    std::fs::File::open(dir)
        .and_then(|d| d.sync_all())
        .map_err(|e| err(dir, e))
}

/// Where `odbot record --out DIR` writes while recording: `DIR.recording` beside `DIR`.
pub fn staging_dir(out: &Path) -> PathBuf {
    sibling(out, "recording")
}

fn sibling(out: &Path, suffix: &str) -> PathBuf {
    let name = out
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "fixture".into());
    out.with_file_name(format!("{name}.{suffix}"))
}

/// Moves the finished fixture in `staging` to `out`. The fixture `out` held before (its own
/// entries, `entries`) is moved aside to `out.previous` first and deleted only once the new
/// one is in place, so at every moment one complete fixture exists on disk.
pub fn install(staging: &Path, out: &Path, entries: &[&str]) -> Result<(), RecordError> {
    let previous = sibling(out, "previous");
    if previous.exists() {
        // Left by an install cut short after the new fixture was complete: out has it.
        std::fs::remove_dir_all(&previous).map_err(|e| err(&previous, e))?;
    }
    let move_entries = |from: &Path, to: &Path| -> Result<(), RecordError> {
        std::fs::create_dir_all(to).map_err(|e| err(to, e))?;
        for name in entries {
            let src = from.join(name);
            if src.exists() {
                let dst = to.join(name);
                std::fs::rename(&src, &dst).map_err(|e| err(&dst, e))?;
            }
        }
        sync_dir(to)
    };
    if out.exists() {
        move_entries(out, &previous)?;
    }
    move_entries(staging, out)?;
    // Only what the recorder wrote was in staging; anything else stays for a look.
    let _ = std::fs::remove_dir(staging);
    if previous.exists() {
        std::fs::remove_dir_all(&previous).map_err(|e| err(&previous, e))?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn temp(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("odbot-journal-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).expect("temp dir");
        d
    }

    #[test]
    fn a_line_log_hands_lines_over_on_flush_and_a_replaced_file_is_whole() {
        let d = temp("log");
        let path = d.join("gps.log");
        let mut log = LineLog::create(&path, Some("header")).expect("create");
        log.append("1\t$GPGGA").expect("append");
        log.flush().expect("flush");
        // What a kill -9 now would leave: the flushed lines, each ended.
        assert_eq!(
            std::fs::read_to_string(&path).expect("read"),
            "header\n1\t$GPGGA\n"
        );
        log.append("2\t$GPRMC").expect("append");
        log.finish().expect("finish");
        assert!(std::fs::read_to_string(&path)
            .expect("read")
            .ends_with("2\t$GPRMC\n"));

        let toml = d.join("fixture.toml");
        replace_file(&toml, "a = 1\n").expect("write");
        replace_file(&toml, "a = 2\n").expect("replace");
        assert_eq!(std::fs::read_to_string(&toml).expect("read"), "a = 2\n");
        let names: Vec<String> = std::fs::read_dir(&d)
            .expect("dir")
            .map(|e| e.expect("entry").file_name().to_string_lossy().into_owned())
            .collect();
        assert!(!names.iter().any(|n| n.ends_with(".tmp")), "{names:?}");
        let _ = std::fs::remove_dir_all(&d);
    }

    #[test]
    fn install_replaces_the_old_fixture_and_keeps_other_files() {
        let d = temp("install");
        let (out, staging) = (d.join("fix"), staging_dir(&d.join("fix")));
        assert_eq!(staging, d.join("fix.recording"));
        for (dir, text) in [(&out, "old"), (&staging, "new")] {
            std::fs::create_dir_all(dir.join("frames")).expect("mkdir");
            std::fs::write(dir.join("gps.log"), text).expect("write");
            std::fs::write(dir.join("frames").join("frame_000000.png"), text).expect("write");
        }
        std::fs::write(out.join("notes.txt"), "mine").expect("write");
        install(&staging, &out, &["frames", "gps.log", "frames.csv"]).expect("install");
        assert_eq!(
            std::fs::read_to_string(out.join("gps.log")).expect("read"),
            "new"
        );
        assert_eq!(
            std::fs::read_to_string(out.join("frames").join("frame_000000.png")).expect("read"),
            "new"
        );
        assert_eq!(
            std::fs::read_to_string(out.join("notes.txt")).expect("read"),
            "mine",
            "not the fixture's: left alone"
        );
        assert!(!staging.exists() && !d.join("fix.previous").exists());
        let _ = std::fs::remove_dir_all(&d);
    }
}

//! Truth files a sequence is scored against: `labels.txt` (binary, one `0` or `1` per frame,
//! as the public collision data sets ship it) and the truth CSV (`frame,presence,...` with
//! optional `distance_m` and `collision` columns, as `odbot synth` writes it).
//!
//! Every problem is a [`TruthError`] naming the file and the line.

use std::path::{Path, PathBuf};

/// Why a truth file cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum TruthError {
    #[error("{path}: cannot read: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: line {line}: {what}")]
    Line {
        path: PathBuf,
        line: usize,
        what: String,
    },
    #[error("{path}: no labels (the file is empty)")]
    Empty { path: PathBuf },
    #[error("{path}: {labels} labels (one per line) but {video} has {frames} frames")]
    CountMismatch {
        path: PathBuf,
        labels: usize,
        video: String,
        frames: usize,
    },
}

/// Binary labels of a sequence, one per frame (`true` = an obstacle close enough to collide).
#[derive(Clone, Debug, PartialEq)]
pub struct Labels {
    pub path: PathBuf,
    pub labels: Vec<bool>,
}

impl Labels {
    /// Checks that there is one label per frame of `video` (`frames` frames).
    pub fn check_count(&self, frames: usize, video: &Path) -> Result<(), TruthError> {
        if self.labels.len() == frames {
            return Ok(());
        }
        Err(TruthError::CountMismatch {
            path: self.path.clone(),
            labels: self.labels.len(),
            video: video.display().to_string(),
            frames,
        })
    }
}

/// Reads a `labels.txt`: one `0` or `1` per line in frame order (surrounding white space and
/// `\r` are ignored, and so are blank lines at the end of the file; a blank line before a
/// label is an error, as it would shift every label after it by one frame).
pub fn read_labels(path: &Path) -> Result<Labels, TruthError> {
    let text = std::fs::read_to_string(path).map_err(|source| TruthError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    parse_labels(&text, path)
}

/// [`read_labels`] on text already read; `path` names it in errors.
pub fn parse_labels(text: &str, path: &Path) -> Result<Labels, TruthError> {
    let lines: Vec<&str> = text.lines().map(str::trim).collect();
    let used = lines
        .iter()
        .rposition(|l| !l.is_empty())
        .map_or(0, |i| i + 1);
    let mut labels = Vec::with_capacity(used);
    for (i, line) in lines[..used].iter().enumerate() {
        labels.push(match *line {
            "0" => false,
            "1" => true,
            other => {
                return Err(TruthError::Line {
                    path: path.to_path_buf(),
                    line: i + 1,
                    what: format!("expected 0 or 1, found {other:?}"),
                })
            }
        });
    }
    if labels.is_empty() {
        return Err(TruthError::Empty {
            path: path.to_path_buf(),
        });
    }
    Ok(Labels {
        path: path.to_path_buf(),
        labels,
    })
}

/// A truth CSV: per frame the desired presence, and where the file has them the distance to
/// the nearest obstacle in the path and the binary collision label.
#[derive(Clone, Debug, PartialEq)]
pub struct TruthCsv {
    pub path: PathBuf,
    /// Frame numbers as the file gives them (from 0).
    pub frames: Vec<u64>,
    pub presence: Vec<f64>,
    /// `distance_m` column; a non-finite or empty cell (no obstacle in the path) is
    /// `f64::INFINITY`.
    pub distance_m: Option<Vec<f64>>,
    /// `collision` column (0/1).
    pub collision: Option<Vec<bool>>,
}

impl TruthCsv {
    /// The desired presence of frames `0..frames` in frame order; a frame the file does not
    /// list is NaN (left out of the scores).
    pub fn presence_by_frame(&self, frames: usize) -> Vec<f64> {
        self.column_by_frame(frames, &self.presence, f64::NAN)
    }

    pub fn distance_by_frame(&self, frames: usize) -> Option<Vec<f64>> {
        self.distance_m
            .as_ref()
            .map(|d| self.column_by_frame(frames, d, f64::NAN))
    }

    /// The collision labels of frames `0..frames`, when the file has the column and lists
    /// every one of those frames exactly once.
    pub fn collision_by_frame(&self, frames: usize) -> Option<Vec<bool>> {
        let c = self.collision.as_ref()?;
        let mut out = vec![None; frames];
        for (&f, &v) in self.frames.iter().zip(c) {
            if let Some(slot) = usize::try_from(f).ok().and_then(|f| out.get_mut(f)) {
                *slot = Some(v);
            }
        }
        out.into_iter().collect()
    }

    fn column_by_frame<T: Copy>(&self, frames: usize, col: &[T], missing: T) -> Vec<T> {
        let mut out = vec![missing; frames];
        for (&f, &v) in self.frames.iter().zip(col) {
            if let Some(slot) = usize::try_from(f).ok().and_then(|f| out.get_mut(f)) {
                *slot = v;
            }
        }
        out
    }
}

/// Reads a truth CSV: a header with at least `frame` and `presence`; `distance_m` and
/// `collision` are used when present, other columns are ignored.
pub fn read_truth_csv(path: &Path) -> Result<TruthCsv, TruthError> {
    let text = std::fs::read_to_string(path).map_err(|source| TruthError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    parse_truth_csv(&text, path)
}

/// [`read_truth_csv`] on text already read; `path` names it in errors.
pub fn parse_truth_csv(text: &str, path: &Path) -> Result<TruthCsv, TruthError> {
    let line_err = |line: usize, what: String| TruthError::Line {
        path: path.to_path_buf(),
        line,
        what,
    };
    let mut lines = text
        .lines()
        .enumerate()
        .map(|(i, l)| (i + 1, l.trim()))
        .filter(|(_, l)| !l.is_empty());
    let Some((header_line, header)) = lines.next() else {
        return Err(TruthError::Empty {
            path: path.to_path_buf(),
        });
    };
    let cols: Vec<&str> = header.split(',').map(str::trim).collect();
    let find = |name: &str| cols.iter().position(|c| *c == name);
    let (Some(fi), Some(pi)) = (find("frame"), find("presence")) else {
        return Err(line_err(
            header_line,
            "header needs columns frame and presence".into(),
        ));
    };
    let di = find("distance_m");
    let ci = find("collision");
    let mut t = TruthCsv {
        path: path.to_path_buf(),
        frames: Vec::new(),
        presence: Vec::new(),
        distance_m: di.map(|_| Vec::new()),
        collision: ci.map(|_| Vec::new()),
    };
    for (n, line) in lines {
        let f: Vec<&str> = line.split(',').map(str::trim).collect();
        let cell = |i: usize| f.get(i).copied().unwrap_or("");
        let frame = cell(fi)
            .parse::<u64>()
            .map_err(|_| line_err(n, format!("frame {:?} is not a frame number", cell(fi))))?;
        let presence = cell(pi)
            .parse::<f64>()
            .ok()
            .filter(|p| p.is_finite())
            .ok_or_else(|| line_err(n, format!("presence {:?} is not a number", cell(pi))))?;
        t.frames.push(frame);
        t.presence.push(presence);
        if let (Some(i), Some(d)) = (di, t.distance_m.as_mut()) {
            // Empty, "inf" or "nan": no obstacle in the path at this frame.
            let v = match cell(i) {
                "" => f64::INFINITY,
                s => s
                    .parse::<f64>()
                    .map_err(|_| line_err(n, format!("distance_m {s:?} is not a number")))?,
            };
            d.push(if v.is_finite() { v } else { f64::INFINITY });
        }
        if let (Some(i), Some(c)) = (ci, t.collision.as_mut()) {
            c.push(match cell(i) {
                "0" => false,
                "1" => true,
                s => return Err(line_err(n, format!("collision {s:?} is not 0 or 1"))),
            });
        }
    }
    Ok(t)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn p() -> &'static Path {
        Path::new("seq/labels.txt")
    }

    #[test]
    fn labels_read_zeros_and_ones_in_order() {
        let l = parse_labels("0\n1\r\n 1 \n0\n\n\n", p()).unwrap();
        assert_eq!(l.labels, vec![false, true, true, false]);
        assert!(l.check_count(4, Path::new("seq")).is_ok());
    }

    #[test]
    fn a_bad_label_names_file_and_line() {
        let e = parse_labels("0\n1\n2\n", p()).unwrap_err().to_string();
        assert_eq!(e, "seq/labels.txt: line 3: expected 0 or 1, found \"2\"");
        let e = parse_labels("0\n\n1\n", p()).unwrap_err().to_string();
        assert!(e.contains("line 2"), "{e}");
        assert!(matches!(
            parse_labels("\n \n", p()),
            Err(TruthError::Empty { .. })
        ));
    }

    #[test]
    fn a_label_count_that_differs_from_the_frames_is_an_error_naming_both() {
        let l = parse_labels("0\n1\n", p()).unwrap();
        let e = l.check_count(3, Path::new("seq")).unwrap_err().to_string();
        assert_eq!(
            e,
            "seq/labels.txt: 2 labels (one per line) but seq has 3 frames"
        );
    }

    #[test]
    fn truth_csv_reads_the_optional_distance_and_collision_columns() {
        let text =
            "frame,presence,distance_m,collision,kind\n0,0.1,10,0,a\n2,0.6,2.5,1,a\n1,0,,0,a\n";
        let t = parse_truth_csv(text, Path::new("t.csv")).unwrap();
        assert_eq!(t.frames, vec![0, 2, 1]);
        assert_eq!(t.presence_by_frame(3), vec![0.1, 0.0, 0.6]);
        assert_eq!(t.distance_by_frame(3), Some(vec![10.0, f64::INFINITY, 2.5]));
        assert_eq!(t.collision_by_frame(3), Some(vec![false, false, true]));
        // A frame the file does not list: the collision labels are incomplete.
        assert_eq!(t.collision_by_frame(4), None);
        let plain = parse_truth_csv("frame,presence\n0,0.5\n", Path::new("t.csv")).unwrap();
        assert_eq!((plain.distance_m, plain.collision), (None, None));
    }

    #[test]
    fn truth_csv_errors_name_the_line() {
        let e = parse_truth_csv("frame,presence\n0,0.5\n1,x\n", Path::new("t.csv"))
            .unwrap_err()
            .to_string();
        assert_eq!(e, "t.csv: line 3: presence \"x\" is not a number");
        let e = parse_truth_csv("frame,value\n", Path::new("t.csv"))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("line 1") && e.contains("frame and presence"),
            "{e}"
        );
        let e = parse_truth_csv("frame,presence,collision\n0,0.5,2\n", Path::new("t.csv"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("line 2") && e.contains("collision"), "{e}");
    }
}

//! Sequences to evaluate: what an input path expands to, the truth found beside each video,
//! the presence of one sequence (its own [`Perception`], first frame = reference) and its
//! scores.
//!
//! Rules (README, "Evaluating a model"):
//! - a frame directory is one sequence, its truth `labels.txt` and/or `truth.csv` inside it;
//! - a `NAME.y4m`, `NAME.mjpeg` or `NAME.mjpg` file is one sequence, its truth
//!   `NAME.truth.csv` and/or `NAME.labels.txt` beside it;
//! - a directory without frame files is a directory of sequences: each sub-directory with
//!   frames and each video file in it;
//!   other entries (a README, a licence) are ignored; in the order frames are ordered: by
//!   the number in the name (`test_2` before `test_10`), names without a number last.
//!
//! Binary truth is `labels.txt` when there is one, else the truth CSV's `collision` column;
//! continuous truth is the truth CSV's `presence` (and `distance_m` for trigger distances).

use super::metrics::{self, BestF1, Confusion, FalseTrigger, Trigger};
use super::truth::{self, Labels, TruthCsv, TruthError};
use crate::perception::model::Model;
use crate::perception::pipeline::{Perception, PerceptionError};
use crate::video::frames_dir::{frame_order, FrameDir};
use crate::video::{VideoError, VideoKind};
use serde::Serialize;
use std::path::{Path, PathBuf};

/// Why a sequence cannot be evaluated.
#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    #[error(transparent)]
    Truth(#[from] TruthError),
    #[error(transparent)]
    Video(#[from] VideoError),
    #[error("{path}: {source}")]
    Perception {
        path: PathBuf,
        #[source]
        source: PerceptionError,
    },
    #[error("{path}: frame {index}: {reason}")]
    Frame {
        path: PathBuf,
        index: u64,
        reason: String,
    },
    #[error("{path}: cannot read: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: no truth to score against (expected {expected})")]
    NoTruth { path: PathBuf, expected: String },
    #[error("{path}: neither a video (.y4m, .mjpeg, .mjpg, a frame directory) nor a directory of sequences")]
    NotASequence { path: PathBuf },
    #[error("{path}: a directory of sequences, but none of its entries is a frame directory or a video file")]
    NoSequences { path: PathBuf },
}

/// One sequence to evaluate: its video and the truth files found for it.
#[derive(Clone, Debug, PartialEq)]
pub struct SequenceSpec {
    /// The video's file or directory name, as tables and plot files name the sequence.
    pub name: String,
    pub video: PathBuf,
    pub labels: Option<PathBuf>,
    pub truth_csv: Option<PathBuf>,
}

/// The truth files of a video, by the rules in the module doc.
fn truth_files(video: &Path) -> (Option<PathBuf>, Option<PathBuf>) {
    let existing = |p: PathBuf| p.is_file().then_some(p);
    if video.is_dir() {
        return (
            existing(video.join("labels.txt")),
            existing(video.join("truth.csv")),
        );
    }
    let stem = video
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default();
    let beside = |suffix: &str| video.with_file_name(format!("{stem}{suffix}"));
    (
        existing(beside(".labels.txt")),
        existing(beside(".truth.csv")),
    )
}

fn spec_of(video: &Path) -> SequenceSpec {
    let (labels, truth_csv) = truth_files(video);
    SequenceSpec {
        name: video.file_name().map_or_else(
            || video.display().to_string(),
            |n| n.to_string_lossy().into_owned(),
        ),
        video: video.to_path_buf(),
        labels,
        truth_csv,
    }
}

fn is_video_file(path: &Path) -> bool {
    path.is_file()
        && matches!(
            VideoKind::for_path(path),
            Some(VideoKind::Y4m | VideoKind::Mjpeg)
        )
}

fn has_frames(dir: &Path) -> bool {
    FrameDir::open(dir).is_ok()
}

/// The sequences an input path stands for (see the module doc). A sequence without any truth
/// file is an error naming what was looked for.
pub fn expand(input: &Path) -> Result<Vec<SequenceSpec>, EvalError> {
    let specs = if is_video_file(input) || (input.is_dir() && has_frames(input)) {
        vec![spec_of(input)]
    } else if input.is_dir() {
        let entries = std::fs::read_dir(input).map_err(|source| EvalError::Io {
            path: input.to_path_buf(),
            source,
        })?;
        let mut paths = Vec::new();
        for entry in entries {
            let path = entry
                .map_err(|source| EvalError::Io {
                    path: input.to_path_buf(),
                    source,
                })?
                .path();
            if is_video_file(&path) || (path.is_dir() && has_frames(&path)) {
                paths.push(path);
            }
        }
        if paths.is_empty() {
            return Err(EvalError::NoSequences {
                path: input.to_path_buf(),
            });
        }
        let name = |p: &PathBuf| {
            p.file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_default()
        };
        paths.sort_by(|a, b| frame_order(&name(a), &name(b)).then_with(|| a.cmp(b)));
        paths.iter().map(|p| spec_of(p)).collect()
    } else if input.exists() {
        return Err(EvalError::NotASequence {
            path: input.to_path_buf(),
        });
    } else {
        return Err(EvalError::Io {
            path: input.to_path_buf(),
            source: std::io::Error::from(std::io::ErrorKind::NotFound),
        });
    };
    for s in &specs {
        if s.labels.is_none() && s.truth_csv.is_none() {
            let expected = if s.video.is_dir() {
                "labels.txt or truth.csv in the directory".to_string()
            } else {
                format!("{0}.truth.csv or {0}.labels.txt beside it", stem(&s.video))
            };
            return Err(EvalError::NoTruth {
                path: s.video.clone(),
                expected,
            });
        }
    }
    Ok(specs)
}

fn stem(p: &Path) -> String {
    p.file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default()
}

/// The truth files of a sequence, read and checked (before any frame is processed).
#[derive(Clone, Debug)]
pub struct SequenceTruth {
    pub labels: Option<Labels>,
    pub csv: Option<TruthCsv>,
}

impl SequenceTruth {
    /// Reads the spec's truth files; for a frame directory the label count is checked against
    /// the frame files now (a Y4M or MJPEG stream is counted as it is decoded).
    pub fn read(spec: &SequenceSpec) -> Result<Self, EvalError> {
        let labels = spec.labels.as_deref().map(truth::read_labels).transpose()?;
        let csv = spec
            .truth_csv
            .as_deref()
            .map(truth::read_truth_csv)
            .transpose()?;
        if let (Some(l), true) = (&labels, spec.video.is_dir()) {
            let frames = FrameDir::open(&spec.video)?.files().len();
            l.check_count(frames, &spec.video)?;
        }
        Ok(Self { labels, csv })
    }
}

/// The presence of every frame of `video` with a fresh [`Perception`] of `model` (first frame
/// = reference). A frame that cannot be decoded or described is an error naming it.
pub fn presence_of(video: &Path, model: &Model) -> Result<Vec<f64>, EvalError> {
    let mut perception =
        Perception::new(model, None, None).map_err(|source| EvalError::Perception {
            path: video.to_path_buf(),
            source,
        })?;
    let mut presence = Vec::new();
    for frame in crate::video::open(video)? {
        let frame = frame?;
        let r = perception
            .process(&frame.image)
            .map_err(|e| EvalError::Frame {
                path: video.to_path_buf(),
                index: frame.index,
                reason: e.to_string(),
            })?;
        presence.push(r.presence);
    }
    Ok(presence)
}

/// Binary scores of a presence series against labels.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct BinaryScores {
    pub frames: usize,
    pub positives: usize,
    pub auc: Option<f64>,
    pub accuracy: Option<f64>,
    pub precision: Option<f64>,
    pub recall: Option<f64>,
    pub f1: Option<f64>,
    pub best_f1: Option<BestF1>,
    pub confusion: Confusion,
}

impl BinaryScores {
    pub fn of(presence: &[f64], labels: &[bool], threshold: f64) -> Self {
        let c = Confusion::at_threshold(presence, labels, threshold);
        Self {
            frames: c.total(),
            positives: labels.iter().filter(|&&l| l).count(),
            auc: metrics::roc_auc(presence, labels),
            accuracy: c.accuracy(),
            precision: c.precision(),
            recall: c.recall(),
            f1: c.f1(),
            best_f1: metrics::best_f1(presence, labels),
            confusion: c,
        }
    }
}

/// Scores of a presence series against continuous truth (the desired presence).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct ContinuousScores {
    /// Frames with a desired presence (the truth CSV may leave frames out).
    pub frames: usize,
    pub mse: Option<f64>,
    pub trigger: Trigger,
    pub false_trigger: FalseTrigger,
}

impl ContinuousScores {
    /// `desired` per frame, NaN where unknown; `distance_m` per frame when known.
    pub fn of(
        presence: &[f64],
        desired: &[f64],
        distance_m: Option<&[f64]>,
        threshold: f64,
    ) -> Self {
        let (p, d) = known_pairs(presence, desired);
        Self {
            frames: p.len(),
            mse: metrics::mse(&p, &d),
            trigger: metrics::trigger(presence, desired, distance_m, threshold),
            false_trigger: metrics::false_trigger(presence, desired, threshold),
        }
    }
}

/// The (presence, desired) pairs of the frames whose desired presence is known.
pub fn known_pairs(presence: &[f64], desired: &[f64]) -> (Vec<f64>, Vec<f64>) {
    presence
        .iter()
        .zip(desired)
        .filter(|(_, d)| d.is_finite())
        .map(|(p, d)| (*p, *d))
        .unzip()
}

/// One evaluated sequence: the per-frame series and their scores.
#[derive(Clone, Debug)]
pub struct SequenceResult {
    pub spec: SequenceSpec,
    pub presence: Vec<f64>,
    /// Binary truth per frame and the file it came from.
    pub labels: Option<(Vec<bool>, PathBuf)>,
    /// Desired presence per frame (NaN where the CSV has none) and distances.
    pub desired: Option<Vec<f64>>,
    pub distance_m: Option<Vec<f64>>,
    pub binary: Option<BinaryScores>,
    pub continuous: Option<ContinuousScores>,
}

/// Runs `model` over one sequence and scores it at `threshold`.
pub fn evaluate(
    spec: &SequenceSpec,
    truth: &SequenceTruth,
    model: &Model,
    threshold: f64,
) -> Result<SequenceResult, EvalError> {
    let presence = presence_of(&spec.video, model)?;
    let n = presence.len();
    let labels = match (&truth.labels, &truth.csv) {
        (Some(l), _) => {
            l.check_count(n, &spec.video)?;
            Some((l.labels.clone(), l.path.clone()))
        }
        (None, Some(csv)) => csv.collision_by_frame(n).map(|c| (c, csv.path.clone())),
        (None, None) => None,
    };
    let desired = truth.csv.as_ref().map(|c| c.presence_by_frame(n));
    let distance_m = truth.csv.as_ref().and_then(|c| c.distance_by_frame(n));
    let binary = labels
        .as_ref()
        .map(|(l, _)| BinaryScores::of(&presence, l, threshold));
    let continuous = desired
        .as_ref()
        .map(|d| ContinuousScores::of(&presence, d, distance_m.as_deref(), threshold));
    Ok(SequenceResult {
        spec: spec.clone(),
        presence,
        labels,
        desired,
        distance_m,
        binary,
        continuous,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tmp(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("odbot-eval-seq-{}-{name}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    fn touch(p: &Path, text: &str) {
        std::fs::write(p, text).unwrap();
    }

    #[test]
    fn a_directory_of_sequences_expands_in_natural_order_and_skips_other_entries() {
        let root = tmp("expand");
        for name in ["test_10", "test_2"] {
            let d = root.join(name);
            std::fs::create_dir(&d).unwrap();
            touch(&d.join("frame_0.pgm"), "P5 1 1 255\n\0");
            touch(&d.join("labels.txt"), "0\n");
        }
        std::fs::create_dir(root.join("empty")).unwrap();
        touch(&root.join("LICENSE.md"), "x");
        touch(&root.join("a.y4m"), "");
        touch(&root.join("a.truth.csv"), "frame,presence\n");
        let specs = expand(&root).unwrap();
        let names: Vec<&str> = specs.iter().map(|s| s.name.as_str()).collect();
        // Frame order: by the number in the name, names without one last.
        assert_eq!(names, ["test_2", "test_10", "a.y4m"]);
        assert_eq!(specs[2].truth_csv, Some(root.join("a.truth.csv")));
        assert_eq!(specs[0].labels, Some(root.join("test_2/labels.txt")));
        // A sequence directory itself is one sequence.
        assert_eq!(expand(&root.join("test_2")).unwrap().len(), 1);
        // A video without truth is an error naming what was looked for.
        touch(&root.join("b.mjpeg"), "");
        let e = expand(&root).unwrap_err().to_string();
        assert!(e.contains("b.mjpeg") && e.contains("b.truth.csv"), "{e}");
        assert!(matches!(
            expand(&root.join("empty")),
            Err(EvalError::NoSequences { .. })
        ));
    }

    #[test]
    fn a_frame_directory_with_a_label_too_many_fails_before_any_frame_is_processed() {
        let d = tmp("count");
        touch(&d.join("frame_0.pgm"), "P5 1 1 255\n\0");
        touch(&d.join("labels.txt"), "0\n1\n");
        let spec = &expand(&d).unwrap()[0];
        let e = SequenceTruth::read(spec).unwrap_err().to_string();
        assert!(
            e.contains("labels.txt") && e.contains("2 labels") && e.contains("1 frames"),
            "{e}"
        );
    }
}

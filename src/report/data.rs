//! The report's embedded videos and their features: the synthetic training video C, the
//! simulator's rendered validation sequences r1-r3 (the thesis' validation video K's
//! counterpart), and the test videos D and E, each with the thesis figures it answers. The
//! features of every video are computed once per feature set, one video per thread
//! ([`crate::par::map_indexed`]), and shared by the training, presence, ablation and
//! comparison sections.

use super::ReportError;
use crate::perception::dataset;
use crate::perception::features::FeatureSettings;
use crate::perception::train::Dataset;
use crate::synth::{self, SynthKind};
use crate::vision::RgbImage;

/// What a video is for in the thesis' experiments.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Role {
    Training,
    Validation,
    Test,
}

impl Role {
    pub fn name(self) -> &'static str {
        match self {
            Role::Training => "training",
            Role::Validation => "validation",
            Role::Test => "test",
        }
    }
}

/// One video of the report.
#[derive(Clone, Copy, Debug)]
pub struct Video {
    pub kind: SynthKind,
    pub label: &'static str,
    pub role: Role,
    /// The thesis' figures of the same experiment (feature vector, smoothed, presence).
    pub thesis_figures: &'static str,
}

/// The videos, in the order of thesis chapter 10: training, validation, test.
pub const VIDEOS: [Video; 6] = [
    Video {
        kind: SynthKind::C,
        label: "C",
        role: Role::Training,
        thesis_figures: "figures 52-54 (video C)",
    },
    Video {
        kind: SynthKind::Rendered(1),
        label: "r1",
        role: Role::Validation,
        thesis_figures: "figures 56-58 (video K)",
    },
    Video {
        kind: SynthKind::Rendered(2),
        label: "r2",
        role: Role::Validation,
        thesis_figures: "figures 56-58 (video K)",
    },
    Video {
        kind: SynthKind::Rendered(3),
        label: "r3",
        role: Role::Validation,
        thesis_figures: "figures 56-58 (video K)",
    },
    Video {
        kind: SynthKind::D,
        label: "D",
        role: Role::Test,
        thesis_figures: "figures 60-62 (video D)",
    },
    Video {
        kind: SynthKind::E,
        label: "E",
        role: Role::Test,
        thesis_figures: "figures 64-67 (video E)",
    },
];

/// The features of every video of [`VIDEOS`] under one feature set, in [`VIDEOS`] order.
#[derive(Clone, Debug)]
pub struct VideoSets {
    pub settings: FeatureSettings,
    pub sets: Vec<Dataset>,
}

impl VideoSets {
    /// Computes the sets of every feature set in `settings` on `threads` threads, one video
    /// per thread, every `stride`-th frame of each video (1: all, as `odbot train` does; the
    /// report's `--quick` takes every third); `done(video label)` after each. Each video's
    /// frames are made (drawn or rendered) once and described under every feature set:
    /// rendering r1-r3 costs more than describing them. Without a reference refresh a frame's
    /// features depend only on it and the first frame, so a stride changes which frames
    /// there are, not their values.
    pub fn compute(
        settings: &[FeatureSettings],
        stride: usize,
        threads: usize,
        done: &(dyn Fn(&str) + Sync),
    ) -> Result<Vec<Self>, ReportError> {
        let stride = stride.max(1);
        let parts = crate::par::map_indexed(
            VIDEOS.len(),
            threads,
            |i| {
                let frames: Vec<(RgbImage, f64)> = synth::generate(VIDEOS[i].kind)
                    .step_by(stride)
                    .map(|f| (f.image, f.presence))
                    .collect();
                settings
                    .iter()
                    .map(|s| dataset::from_frames(frames.iter().cloned(), *s))
                    .collect::<Result<Vec<Dataset>, _>>()
            },
            |_, i, _| done(VIDEOS[i].label),
        )?;
        let mut out: Vec<Self> = settings
            .iter()
            .map(|&settings| Self {
                settings,
                sets: Vec::with_capacity(VIDEOS.len()),
            })
            .collect();
        for (v, part) in VIDEOS.iter().zip(parts) {
            match part {
                Some(Ok(per_settings)) => {
                    for (o, d) in out.iter_mut().zip(per_settings) {
                        o.sets.push(d);
                    }
                }
                Some(Err(source)) => {
                    return Err(ReportError::Features {
                        what: format!("video {}", v.label),
                        source,
                    })
                }
                None => return Err(ReportError::Missing(format!("video {}", v.label))),
            }
        }
        Ok(out)
    }

    /// The training set (video C).
    pub fn training(&self) -> &Dataset {
        &self.sets[0]
    }

    /// The validation set: r1, r2, r3 concatenated in order, as `odbot train` selects on.
    pub fn validation(&self) -> Dataset {
        let parts: Vec<Dataset> = VIDEOS
            .iter()
            .zip(&self.sets)
            .filter(|(v, _)| v.role == Role::Validation)
            .map(|(_, d)| d.clone())
            .collect();
        dataset::concat(&parts)
    }
}

//! Training and validation data: the feature vectors of a sequence of frames (the first frame
//! is the reference) paired with their desired presence, from any sequence of frames (the
//! thesis' synthetic videos come through [`crate::synth::dataset`], so perception does not
//! depend on the simulator that renders them).

use super::features::{FeatureError, FeatureExtractor, FeatureSettings};
use super::train::Dataset;
use crate::vision::RgbImage;

/// Features of `frames` (in order, first = reference) with their desired presence.
pub fn from_frames(
    frames: impl IntoIterator<Item = (RgbImage, f64)>,
    settings: FeatureSettings,
) -> Result<Dataset, FeatureError> {
    let mut fx = FeatureExtractor::new(settings);
    let mut inputs = Vec::new();
    let mut targets = Vec::new();
    for (img, desired) in frames {
        inputs.push(fx.features(&img)?);
        targets.push(desired);
    }
    Ok(Dataset { inputs, targets })
}

/// Concatenates datasets.
pub fn concat(parts: &[Dataset]) -> Dataset {
    Dataset {
        inputs: parts
            .iter()
            .flat_map(|d| d.inputs.iter().copied())
            .collect(),
        targets: parts
            .iter()
            .flat_map(|d| d.targets.iter().copied())
            .collect(),
    }
}

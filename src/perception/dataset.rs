//! Training and validation data: the feature vectors of a sequence of frames (the first frame
//! is the reference) paired with their desired presence, from any sequence of frames (the
//! thesis' synthetic videos come through [`crate::synth::dataset`], so perception does not
//! depend on the simulator that renders them).

use super::features::{FeatureError, FeatureExtractor, FeatureSettings};
use super::model::RefreshPolicy;
use super::train::Dataset;
use crate::vision::RgbImage;

/// Features of `frames` (in order, first = reference) with their desired presence.
pub fn from_frames(
    frames: impl IntoIterator<Item = (RgbImage, f64)>,
    settings: FeatureSettings,
) -> Result<Dataset, FeatureError> {
    from_frames_refreshed(frames, settings, None)
}

/// Like [`from_frames`], with the reference refreshed by `refresh` as the perception stage
/// does at run time, except that the gate reads the desired presence instead of the
/// network's (the network does not exist yet while its training data is computed; a trained
/// network that tracks the desired presence gates the same frames).
pub fn from_frames_refreshed(
    frames: impl IntoIterator<Item = (RgbImage, f64)>,
    settings: FeatureSettings,
    refresh: Option<RefreshPolicy>,
) -> Result<Dataset, FeatureError> {
    let mut fx = FeatureExtractor::new(settings);
    let mut inputs = Vec::new();
    let mut targets = Vec::new();
    let mut clear_streak = 0;
    for (img, desired) in frames {
        let d = fx.describe(&img)?;
        inputs.push(fx.features_of(&d)?);
        targets.push(desired);
        if let Some(policy) = refresh {
            if desired < policy.below {
                clear_streak += 1;
                if clear_streak >= policy.frames {
                    fx.set_reference(d);
                    clear_streak = 0;
                }
            } else {
                clear_streak = 0;
            }
        }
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

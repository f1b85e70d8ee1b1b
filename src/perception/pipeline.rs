//! The per-frame perception stage: descriptors and features of a frame against the reference
//! frame, then the presence network. One [`Perception`] per camera stream; `odbot presence`,
//! the simulator's vision controller, the daemon and replay all run this same code.
//!
//! Reference frame: the first frame (thesis section 6.2). Optionally (off by default; the
//! thesis' future work) the reference is refreshed from a frame believed obstacle-free: after
//! `frames` consecutive frames whose presence stayed below `below`, the current frame becomes
//! the reference, so slow changes of lighting and scenery do not accumulate into presence.

use super::features::{FeatureError, FeatureExtractor, FeatureSettings, Features, FEATURE_SET};
use super::mlp::{InputMask, PresenceEstimator};
use super::model::Model;
use crate::vision::RgbImage;
use serde::{Deserialize, Serialize};
use thiserror::Error;

/// When to take a new reference frame.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RefreshPolicy {
    /// Presence below which a frame counts as obstacle-free.
    pub below: f64,
    /// Consecutive obstacle-free frames before the current one becomes the reference.
    pub frames: u32,
}

#[derive(Debug, Error)]
pub enum PerceptionError {
    #[error("model was trained on feature set {0:?}; this build computes {FEATURE_SET:?}")]
    FeatureSet(String),
    #[error("model names descriptor settings this build does not know: HTD mode {htd:?}, DCD variant {dcd:?}")]
    Settings { htd: String, dcd: String },
}

/// The result of one frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FrameResult {
    /// The raw Table 5 features.
    pub features: Features,
    /// Obstacle presence in [0, 1].
    pub presence: f64,
    /// Whether this frame became the reference.
    pub new_reference: bool,
}

pub struct Perception {
    features: FeatureExtractor,
    estimator: PresenceEstimator,
    refresh: Option<RefreshPolicy>,
    clear_streak: u32,
}

impl Perception {
    /// Perception with `model`'s descriptor settings; `zero` overrides the model's own
    /// ablation mask when given (`odbot presence --zero`).
    pub fn new(
        model: &Model,
        zero: Option<InputMask>,
        refresh: Option<RefreshPolicy>,
    ) -> Result<Self, PerceptionError> {
        let d = &model.descriptors;
        if d.feature_set != FEATURE_SET {
            return Err(PerceptionError::FeatureSet(d.feature_set.clone()));
        }
        let settings =
            FeatureSettings::from_names(&d.htd_mode, &d.dcd_variant).ok_or_else(|| {
                PerceptionError::Settings {
                    htd: d.htd_mode.clone(),
                    dcd: d.dcd_variant.clone(),
                }
            })?;
        let mut net = model.net.clone();
        if let Some(mask) = zero {
            net.mask = mask;
        }
        Ok(Self {
            features: FeatureExtractor::new(settings),
            estimator: PresenceEstimator::new(net),
            refresh,
            clear_streak: 0,
        })
    }

    pub fn settings(&self) -> FeatureSettings {
        self.features.settings()
    }

    /// Forgets the reference frame: the next frame becomes it.
    pub fn reset_reference(&mut self) {
        self.features.clear_reference();
        self.clear_streak = 0;
    }

    /// Features and presence of one frame.
    pub fn process(&mut self, img: &RgbImage) -> Result<FrameResult, FeatureError> {
        let first = self.features.reference().is_none();
        let described = self.features.describe(img)?;
        let features = self.features.features_of(&described)?;
        let presence = self.estimator.presence(&features);
        let mut new_reference = first;
        if let Some(policy) = self.refresh {
            if presence < policy.below {
                self.clear_streak += 1;
                if self.clear_streak >= policy.frames {
                    self.features.set_reference(described);
                    self.clear_streak = 0;
                    new_reference = true;
                }
            } else {
                self.clear_streak = 0;
            }
        }
        Ok(FrameResult {
            features,
            presence,
            new_reference,
        })
    }
}

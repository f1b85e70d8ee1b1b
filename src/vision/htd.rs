//! Homogeneous Texture Descriptor (placeholder until the implementation lands).

use super::RgbView;
use thiserror::Error;

#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum HtdMode {
    Xm,
    #[default]
    Resample,
}

#[derive(Debug, Error, PartialEq, Eq)]
pub enum HtdError {
    #[error("region is {width}x{height}; the XM mode needs at least 128x128")]
    TooSmall { width: usize, height: usize },
}

#[derive(Clone, Debug, PartialEq, Eq)]
pub struct HomogeneousTexture {
    /// dc, std, 30 energies, 30 deviations (8-bit each).
    pub values: [u8; 62],
}

#[derive(Clone, Copy, Debug, Default)]
pub struct HtdMatch {
    pub rotation_invariant: bool,
    pub scale_invariant: bool,
}

pub struct HtdExtractor {
    pub mode: HtdMode,
}

impl HtdExtractor {
    pub fn new(mode: HtdMode) -> Self {
        Self { mode }
    }
    pub fn extract(&mut self, _view: &RgbView) -> Result<HomogeneousTexture, HtdError> {
        Ok(HomogeneousTexture { values: [0; 62] })
    }
}

pub fn extract(view: &RgbView, mode: HtdMode) -> Result<HomogeneousTexture, HtdError> {
    HtdExtractor::new(mode).extract(view)
}

pub fn distance(_a: &HomogeneousTexture, _b: &HomogeneousTexture, _opts: HtdMatch) -> f64 {
    0.0
}

//! Dominant Color Descriptor (placeholder until the implementation lands).

use super::RgbView;

/// Extraction settings.
#[derive(Clone, Copy, Debug)]
pub struct DcdParams {
    /// MaximumDCNumber (XM default 8).
    pub max_colors: usize,
    /// Compute the 5-bit spatial coherency (MPEG7FEX default: on).
    pub spatial_coherency: bool,
}

impl Default for DcdParams {
    fn default() -> Self {
        Self {
            max_colors: 8,
            spatial_coherency: true,
        }
    }
}

/// One dominant colour, quantised as the MPEG-7 binary form.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct DominantColorEntry {
    /// Percentage 0..31.
    pub percentage: u8,
    /// 5-bit RGB bin index per channel (rgb >> 3).
    pub color: [u8; 3],
    /// Variance bit per LUV component.
    pub variance: [u8; 3],
}

#[derive(Clone, Debug, PartialEq, Eq, Default)]
pub struct DominantColor {
    pub colors: Vec<DominantColorEntry>,
    /// 5-bit spatial coherency; 0 = not computed.
    pub spatial_coherency: u8,
}

/// Matching options.
#[derive(Clone, Copy, Debug, Default)]
pub struct DcdMatch {
    pub variance: bool,
    pub spatial_coherency: bool,
}

/// Reusable extractor holding scratch buffers.
#[derive(Default)]
pub struct DcdExtractor {
    pub params: DcdParams,
}

impl DcdExtractor {
    pub fn new(params: DcdParams) -> Self {
        Self { params }
    }
    pub fn extract(&mut self, _view: &RgbView) -> DominantColor {
        DominantColor::default()
    }
}

pub fn extract(view: &RgbView, params: &DcdParams) -> DominantColor {
    DcdExtractor::new(*params).extract(view)
}

/// XM matching value scaled by 1e9.
pub fn distance(_a: &DominantColor, _b: &DominantColor, _opts: DcdMatch) -> f64 {
    0.0
}

//! Scalable Color Descriptor (placeholder until the implementation lands).

use super::RgbView;

#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ScalableColor {
    /// The 256 signed coefficients in XM order.
    pub coeffs: [i16; 256],
}

#[derive(Default)]
pub struct ScdExtractor {}

impl ScdExtractor {
    pub fn new() -> Self {
        Self {}
    }
    pub fn extract(&mut self, _view: &RgbView) -> ScalableColor {
        ScalableColor { coeffs: [0; 256] }
    }
}

pub fn extract(view: &RgbView) -> ScalableColor {
    ScdExtractor::new().extract(view)
}

/// L1 over the first `n` coefficients (16, 32, 64, 128 or 256).
pub fn distance(_a: &ScalableColor, _b: &ScalableColor, _n: usize) -> f64 {
    0.0
}

//! Edge Histogram Descriptor (placeholder until the implementation lands).

use super::RgbView;

#[derive(Clone, Debug, PartialEq, Eq)]
pub struct EdgeHistogram {
    /// 80 three-bit indices, sub-image major, types vertical, horizontal, 45, 135, non-dir.
    pub bins: [u8; 80],
}

#[derive(Default)]
pub struct EhdExtractor {}

impl EhdExtractor {
    pub fn new() -> Self {
        Self {}
    }
    pub fn extract(&mut self, _view: &RgbView) -> EdgeHistogram {
        EdgeHistogram { bins: [0; 80] }
    }
}

pub fn extract(view: &RgbView) -> EdgeHistogram {
    EhdExtractor::new().extract(view)
}

pub fn distance(_a: &EdgeHistogram, _b: &EdgeHistogram) -> f64 {
    0.0
}

impl EdgeHistogram {
    /// Amount of edges: sum of the 80 reconstructed local bin values.
    pub fn amount(&self) -> f64 {
        0.0
    }
}

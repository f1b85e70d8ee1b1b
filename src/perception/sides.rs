//! Left and right obstacle presence (the thesis' future work, section 11): the same trained
//! network applied to the Table 5 features of two side regions against the reference frame's
//! same regions, so the avoidance can turn away from the more obstructed side and keep
//! navigation from steering into an obstacle at the edge of the view. Owned by
//! [`super::pipeline::Perception`] (`enable_sides`, `process_sides`); the simulator's vision
//! estimator and the daemon call it only when their avoidance policy reads side presences
//! ([`crate::control::avoid::AvoidPolicy::needs_sides`]): it costs two more regions'
//! descriptors per frame.
//!
//! The side regions are the left and right halves of the centre region's row band,
//! `(0, H/4, W/2, H/2)` and `(W/2, H/4, W - W/2, H/2)`, not the thesis' full-height quarter
//! columns `left`/`right`: a half is exactly the centre region's size and straddles the
//! horizon the same way, so the network (trained on the centre, presence = visible obstacle
//! width / 160 px) reads it on the scale it was trained on; and the two halves together cover
//! the whole image width, obstacles cut at the image edges included. The same pixel count
//! as a quarter column, so the cost is the same.
//!
//! Features of a side region, in Table 5 order: DCD vs the reference's same region, DCD vs
//! the whole current frame (the frame's whole-image DCD is shared with the centre features),
//! HTD vs the reference's same region, EHD vs the reference's same region, EHD amount.

use super::features::{
    region_features, Extractors, FeatureError, FeatureSettings, Features, RegionView,
};
use crate::vision::{dcd, ehd, htd, Rect, RgbImage};

/// The two side rectangles of a `width` x `height` frame: left half, right half.
pub fn side_rects(width: usize, height: usize) -> [Rect; 2] {
    let (qh, half) = (height / 4, width / 2);
    [
        Rect::new(0, qh, half, height / 2),
        Rect::new(half, qh, width - half, height / 2),
    ]
}

/// The descriptors of one side region.
#[derive(Clone, Debug)]
pub struct RegionDescriptors {
    pub dcd: dcd::DominantColor,
    pub htd: htd::HomogeneousTexture,
    pub ehd: ehd::EdgeHistogram,
}

impl RegionDescriptors {
    fn view(&self) -> RegionView<'_> {
        RegionView {
            dcd: &self.dcd,
            htd: &self.htd,
            ehd: &self.ehd,
        }
    }
}

/// The descriptors of both side regions of one frame.
#[derive(Clone, Debug)]
pub struct SideDescriptors {
    pub width: usize,
    pub height: usize,
    pub left: RegionDescriptors,
    pub right: RegionDescriptors,
}

/// Presence of the left and right halves of the view, with their raw features.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SidePresence {
    pub left: f64,
    pub right: f64,
    pub left_features: Features,
    pub right_features: Features,
}

/// Describes the side regions frame after frame and holds the reference frame's.
pub struct SideExtractor {
    settings: FeatureSettings,
    x: Extractors,
    reference: Option<SideDescriptors>,
}

impl SideExtractor {
    pub fn new(settings: FeatureSettings) -> Self {
        Self {
            settings,
            x: Extractors::new(settings),
            reference: None,
        }
    }

    fn region(&mut self, img: &RgbImage, rect: Rect) -> Result<RegionDescriptors, FeatureError> {
        let view = img.crop(rect);
        Ok(RegionDescriptors {
            dcd: self.x.dcd.extract(&view),
            htd: self.x.htd.extract(&view)?,
            ehd: self.x.ehd.extract(&view),
        })
    }

    /// Descriptors of both side regions of `img`.
    pub fn describe(&mut self, img: &RgbImage) -> Result<SideDescriptors, FeatureError> {
        let [l, r] = side_rects(img.width(), img.height());
        Ok(SideDescriptors {
            width: img.width(),
            height: img.height(),
            left: self.region(img, l)?,
            right: self.region(img, r)?,
        })
    }

    pub fn reference(&self) -> Option<&SideDescriptors> {
        self.reference.as_ref()
    }

    pub fn set_reference(&mut self, d: SideDescriptors) {
        self.reference = Some(d);
    }

    pub fn clear_reference(&mut self) {
        self.reference = None;
    }

    /// Features of both sides of a described frame against the reference (the first frame
    /// described becomes the reference when none is set); `whole` is the current frame's
    /// whole-image DCD.
    pub fn features_of(
        &mut self,
        d: &SideDescriptors,
        whole: &dcd::DominantColor,
    ) -> Result<[Features; 2], FeatureError> {
        let reference = self.reference.get_or_insert_with(|| d.clone());
        if (reference.width, reference.height) != (d.width, d.height) {
            return Err(FeatureError::SizeChanged {
                got_w: d.width,
                got_h: d.height,
                ref_w: reference.width,
                ref_h: reference.height,
            });
        }
        let one = |cur: &RegionDescriptors, refr: &RegionDescriptors| {
            region_features(cur.view(), refr.view(), whole, &self.settings)
        };
        Ok([
            one(&d.left, &reference.left),
            one(&d.right, &reference.right),
        ])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_halves_tile_the_centre_band_and_match_the_centre_size() {
        for (w, h) in [(320, 240), (321, 241), (32, 32)] {
            let [l, r] = side_rects(w, h);
            let c = crate::vision::Region::Center.rect(w, h);
            assert_eq!((l.x, l.x + l.w), (0, r.x), "{w}x{h}");
            assert_eq!(r.x + r.w, w, "right half reaches the edge");
            assert_eq!((l.y, l.h), (c.y, c.h), "same rows as the centre");
            assert_eq!(l.w, c.w, "same width as the centre");
        }
    }
}

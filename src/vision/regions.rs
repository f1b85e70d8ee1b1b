//! The six image regions of the thesis (section 6.1, figure 13) with the integer rule of
//! `docs/mpeg7.md` section 0, valid for any frame size. Perception and the `descriptors`
//! command both take their rectangles from here, so there is one definition.

use serde::Serialize;

/// An axis-aligned rectangle in pixels: top-left corner and size.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
pub struct Rect {
    pub x: usize,
    pub y: usize,
    pub w: usize,
    pub h: usize,
}

impl Rect {
    pub const fn new(x: usize, y: usize, w: usize, h: usize) -> Self {
        Self { x, y, w, h }
    }
}

/// One of the six regions; the order of [`Region::ALL`] is the order of the golden JSON.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Region {
    Whole,
    Center,
    Left,
    Right,
    Top,
    Bottom,
}

impl Region {
    pub const ALL: [Region; 6] = [
        Region::Whole,
        Region::Center,
        Region::Left,
        Region::Right,
        Region::Top,
        Region::Bottom,
    ];

    /// The region with this name (`whole`, `center`, ...).
    pub fn from_name(name: &str) -> Option<Region> {
        Region::ALL.into_iter().find(|r| r.name() == name)
    }

    /// The name used in JSON and CSV output.
    pub fn name(self) -> &'static str {
        match self {
            Region::Whole => "whole",
            Region::Center => "center",
            Region::Left => "left",
            Region::Right => "right",
            Region::Top => "top",
            Region::Bottom => "bottom",
        }
    }

    /// The region's rectangle in a `width` x `height` frame. Integer division throughout:
    /// center (W/4, H/4, W/2, H/2), left and right W/4 wide, top and bottom H/4 high. Every
    /// region holds a quarter of the frame (up to rounding) and left/top, right/bottom overlap,
    /// as in the thesis.
    pub fn rect(self, width: usize, height: usize) -> Rect {
        let (qw, qh) = (width / 4, height / 4);
        match self {
            Region::Whole => Rect::new(0, 0, width, height),
            Region::Center => Rect::new(qw, qh, width / 2, height / 2),
            Region::Left => Rect::new(0, 0, qw, height),
            Region::Right => Rect::new(width - qw, 0, qw, height),
            Region::Top => Rect::new(0, 0, width, qh),
            Region::Bottom => Rect::new(0, height - qh, width, qh),
        }
    }
}

impl std::fmt::Display for Region {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn camera_frame_regions_match_the_reference_layout() {
        let r = |reg: Region| reg.rect(320, 240);
        assert_eq!(r(Region::Whole), Rect::new(0, 0, 320, 240));
        assert_eq!(r(Region::Center), Rect::new(80, 60, 160, 120));
        assert_eq!(r(Region::Left), Rect::new(0, 0, 80, 240));
        assert_eq!(r(Region::Right), Rect::new(240, 0, 80, 240));
        assert_eq!(r(Region::Top), Rect::new(0, 0, 320, 60));
        assert_eq!(r(Region::Bottom), Rect::new(0, 180, 320, 60));
    }

    #[test]
    fn odd_sizes_stay_inside_the_frame() {
        for (w, h) in [(33, 47), (641, 479), (32, 32), (101, 77)] {
            for reg in Region::ALL {
                let rc = reg.rect(w, h);
                assert!(rc.x + rc.w <= w && rc.y + rc.h <= h, "{reg} {w}x{h}");
                assert!(rc.w >= 8 && rc.h >= 8, "{reg} {w}x{h} too small");
            }
        }
    }
}

//! Pure image maths: frames and regions, colour conversions and the four MPEG-7 visual
//! descriptors with their XM matching functions. No I/O, no clock, no threads; the perception
//! stage and the `descriptors` command call in here.
//!
//! The exact behaviour (constants, quirks, what is reproduced and what is fixed) is specified
//! in `docs/mpeg7.md`; each descriptor module's doc comment says which quirks it keeps.

pub mod color;
pub mod dcd;
pub mod ehd;
#[cfg(test)]
pub(crate) mod golden;
pub mod htd;
pub mod image;
pub mod regions;
pub mod scd;

pub use image::{GrayImage, ImageError, RgbImage, RgbView};
pub use regions::{Rect, Region};

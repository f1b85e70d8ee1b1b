//! Frame conditioning: what the robust feature set does to a camera frame before the MPEG-7
//! descriptors see it. The thesis describes the raw frame; its DCD then reads an auto-exposure
//! step as a new colour, and its EHD and HTD read sensor noise as texture (thesis section 10
//! names the brightness sensitivity of the DCD as its failure). Two cheap steps remove most of
//! both:
//!
//! - **Half resolution** (2x2 box average, each output pixel the rounded mean of four): the
//!   standard deviation of independent pixel noise halves, and every descriptor then reads a
//!   quarter of the pixels, so conditioning pays for itself. A 0.6 m obstacle at 2.7 m is still
//!   45 px wide. Frames smaller than 64x64 are left at full resolution (the descriptors need
//!   32x32).
//! - **Gain normalisation**: every channel is multiplied by `TARGET_MEAN_LEVEL / mean`, the mean
//!   being the frame's mean grey level `(R + G + B) / 3`, so a global brightness change (iris,
//!   exposure, a cloud) leaves the conditioned frame nearly unchanged. The factor is limited to
//!   [`MIN_GAIN`, `MAX_GAIN`] so a black frame is not blown up into noise.
//!
//! The conditioner owns its output buffer: one allocation for the stream, none per frame.

use crate::vision::RgbImage;

/// Mean grey level a gain-normalised frame is scaled to (8-bit levels).
pub const TARGET_MEAN_LEVEL: f64 = 110.0;
/// Smallest gain normalisation applies (a frame brighter than 4x the target is darkened 4x).
pub const MIN_GAIN: f64 = 0.25;
/// Largest gain normalisation applies.
pub const MAX_GAIN: f64 = 4.0;
/// Frames with a side below this stay at full resolution when halving is on.
pub const MIN_SIDE_TO_HALVE_PX: usize = 64;

/// Which conditioning steps run.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub struct Conditioning {
    pub half_resolution: bool,
    pub normalize_gain: bool,
}

impl Conditioning {
    /// No conditioning: the thesis' features on the raw frame.
    pub const NONE: Conditioning = Conditioning {
        half_resolution: false,
        normalize_gain: false,
    };

    /// Whether any step runs.
    pub fn is_active(&self) -> bool {
        self.half_resolution || self.normalize_gain
    }
}

/// Applies a [`Conditioning`] to frame after frame into one reused buffer.
#[derive(Debug)]
pub struct Conditioner {
    steps: Conditioning,
    out: Option<RgbImage>,
}

impl Conditioner {
    pub fn new(steps: Conditioning) -> Self {
        Self { steps, out: None }
    }

    pub fn steps(&self) -> Conditioning {
        self.steps
    }

    /// The conditioned frame last produced by [`Conditioner::apply`], if any step is active.
    pub fn last(&self) -> Option<&RgbImage> {
        self.out.as_ref().filter(|_| self.steps.is_active())
    }

    /// Conditions `img`; returns `img` itself when no step is active.
    pub fn apply<'a>(&'a mut self, img: &'a RgbImage) -> &'a RgbImage {
        if !self.steps.is_active() {
            return img;
        }
        let (w, h) = (img.width(), img.height());
        let halve =
            self.steps.half_resolution && w >= MIN_SIDE_TO_HALVE_PX && h >= MIN_SIDE_TO_HALVE_PX;
        let (ow, oh) = if halve { (w / 2, h / 2) } else { (w, h) };
        let mut out = match self.out.take() {
            Some(o) if (o.width(), o.height()) == (ow, oh) => o,
            // The stream's first frame (or a new size): the one allocation.
            _ => RgbImage::from_fn(ow, oh, |_, _| [0, 0, 0]),
        };
        if halve {
            halve_into(img, &mut out);
        } else {
            out.data_mut().copy_from_slice(img.data());
        }
        if self.steps.normalize_gain {
            normalize_gain(&mut out);
        }
        self.out.insert(out)
    }
}

/// 2x2 box average of `img` into `out` (`out` is `img`'s size halved, rounded down; an odd last
/// row or column is dropped).
fn halve_into(img: &RgbImage, out: &mut RgbImage) {
    let (w, ow) = (img.width(), out.width());
    let (src, dst) = (img.data(), out.data_mut());
    // Exact chunks (two source rows per output row, six source bytes per output pixel and row)
    // keep bounds checks out of the loop; an odd last row or column falls in no chunk.
    let pairs = src.chunks_exact(2 * w * 3).map(|rows| rows.split_at(w * 3));
    for (d, (r0, r1)) in dst.chunks_exact_mut(ow * 3).zip(pairs) {
        for ((d, a), b) in d
            .chunks_exact_mut(3)
            .zip(r0.chunks_exact(6))
            .zip(r1.chunks_exact(6))
        {
            for c in 0..3 {
                let sum = a[c] as u16 + a[c + 3] as u16 + b[c] as u16 + b[c + 3] as u16;
                d[c] = ((sum + 2) / 4) as u8;
            }
        }
    }
}

/// Scales every channel so the frame's mean grey level becomes [`TARGET_MEAN_LEVEL`], through a
/// 256-entry table (rounded, clamped to 255).
fn normalize_gain(img: &mut RgbImage) {
    let data = img.data_mut();
    if data.is_empty() {
        return;
    }
    let sum: u64 = data.iter().map(|&v| v as u64).sum();
    let mean = sum as f64 / data.len() as f64;
    let gain = if mean > 0.0 {
        (TARGET_MEAN_LEVEL / mean).clamp(MIN_GAIN, MAX_GAIN)
    } else {
        MAX_GAIN
    };
    let mut table = [0u8; 256];
    for (v, t) in table.iter_mut().enumerate() {
        *t = (v as f64 * gain).round().min(255.0) as u8;
    }
    for v in data.iter_mut() {
        *v = table[*v as usize];
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn textured(w: usize, h: usize, scale: f64) -> RgbImage {
        RgbImage::from_fn(w, h, |x, y| {
            let v = (40 + (x * 7 + y * 13) % 120) as f64 * scale;
            [v as u8, (v * 0.8) as u8, (v * 0.6) as u8]
        })
    }

    #[test]
    fn no_step_returns_the_frame_itself() {
        let img = textured(64, 64, 1.0);
        let mut c = Conditioner::new(Conditioning::NONE);
        assert!(std::ptr::eq(c.apply(&img), &img));
        assert!(c.last().is_none());
    }

    #[test]
    fn halving_averages_two_by_two_blocks() {
        let img = RgbImage::from_fn(64, 66, |x, y| {
            [(x + y) as u8, 10, if x % 2 == 0 { 0 } else { 3 }]
        });
        let mut c = Conditioner::new(Conditioning {
            half_resolution: true,
            normalize_gain: false,
        });
        let out = c.apply(&img);
        assert_eq!((out.width(), out.height()), (32, 33));
        // Block (x 2..4, y 4..6): R = 6, 7, 7, 8 -> 7; G 10; B (0 + 3 + 0 + 3) / 4 = 1.5 -> 2.
        assert_eq!(out.pixel(1, 2), [7, 10, 2]);
    }

    #[test]
    fn an_odd_last_row_and_column_are_dropped_and_every_block_is_its_rounded_mean() {
        let img = RgbImage::from_fn(65, 67, |x, y| {
            let v = (x * 31 + y * 17) % 256;
            [v as u8, (255 - v) as u8, ((x * y) % 256) as u8]
        });
        let mut c = Conditioner::new(Conditioning {
            half_resolution: true,
            normalize_gain: false,
        });
        let out = c.apply(&img);
        assert_eq!((out.width(), out.height()), (32, 33));
        for y in 0..33 {
            for x in 0..32 {
                let block = [(0, 0), (1, 0), (0, 1), (1, 1)]
                    .map(|(dx, dy)| img.pixel(2 * x + dx, 2 * y + dy));
                let want: [u8; 3] = std::array::from_fn(|ch| {
                    let sum: u32 = block.iter().map(|p| p[ch] as u32).sum();
                    ((sum + 2) / 4) as u8
                });
                assert_eq!(out.pixel(x, y), want, "({x}, {y})");
            }
        }
    }

    #[test]
    fn small_frames_keep_their_resolution() {
        let img = textured(48, 40, 1.0);
        let mut c = Conditioner::new(Conditioning {
            half_resolution: true,
            normalize_gain: false,
        });
        assert_eq!(c.apply(&img), &img);
    }

    #[test]
    fn a_global_brightness_change_is_undone() {
        let mut c = Conditioner::new(Conditioning {
            half_resolution: false,
            normalize_gain: true,
        });
        let base = c.apply(&textured(80, 60, 1.0)).clone();
        let darker = c.apply(&textured(80, 60, 0.7)).clone();
        let mean =
            |i: &RgbImage| i.data().iter().map(|&v| v as f64).sum::<f64>() / i.data().len() as f64;
        assert!(
            (mean(&base) - TARGET_MEAN_LEVEL).abs() < 1.0,
            "{}",
            mean(&base)
        );
        assert!(
            (mean(&darker) - TARGET_MEAN_LEVEL).abs() < 1.5,
            "{}",
            mean(&darker)
        );
        // Pixel by pixel within the rounding of the two scalings.
        let worst = base
            .data()
            .iter()
            .zip(darker.data())
            .map(|(&a, &b)| (a as i32 - b as i32).abs())
            .max()
            .unwrap_or(0);
        assert!(worst <= 3, "largest difference {worst} levels");
    }

    #[test]
    fn a_black_frame_stays_black_and_the_buffer_is_reused() {
        let mut c = Conditioner::new(Conditioning {
            half_resolution: true,
            normalize_gain: true,
        });
        let black = RgbImage::from_fn(64, 64, |_, _| [0, 0, 0]);
        let first = c.apply(&black).data().as_ptr();
        assert!(c.apply(&black).data().iter().all(|&v| v == 0));
        assert_eq!(c.apply(&black).data().as_ptr(), first);
    }
}

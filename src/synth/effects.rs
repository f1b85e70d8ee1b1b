//! The camera's image-level nuisances of the randomised training data, applied to a rendered
//! frame in the order a camera makes them: exposure gain (auto-exposure ramps and steps),
//! motion blur during the exposure, a grey-scale sensor, sensor noise (temporal Gaussian,
//! row and column banding, fixed-pattern), 8-bit quantisation, then JPEG compression.
//!
//! Everything is deterministic: the only randomness is the caller's [`Rng`] (one per frame)
//! and the caller's fixed-pattern offsets (one set per sequence).

use crate::rng::{NormalTable, Rng};
use crate::vision::RgbImage;
use serde::{Deserialize, Serialize};

/// Sensor noise, standard deviations in 8-bit grey levels.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct NoiseSpec {
    /// Temporal noise: fresh per pixel (and per channel of a colour camera) every frame.
    pub gaussian_sigma: f64,
    /// One offset per image row, fresh every frame (line banding of a rolling readout).
    pub row_sigma: f64,
    /// One offset per image column, fresh every frame.
    pub column_sigma: f64,
    /// One offset per pixel that stays the same for the whole sequence (dark-signal
    /// non-uniformity).
    pub fixed_pattern_sigma: f64,
}

impl NoiseSpec {
    pub fn is_none(&self) -> bool {
        self.gaussian_sigma <= 0.0
            && self.row_sigma <= 0.0
            && self.column_sigma <= 0.0
            && self.fixed_pattern_sigma <= 0.0
    }
}

/// A straight motion blur: the frame averaged along a line `length_px` long.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct MotionBlurSpec {
    pub length_px: u32,
    /// Direction in the image, 0 = horizontal, 90 = vertical.
    pub angle_deg: f64,
}

/// What to do to one frame.
#[derive(Clone, Copy, Debug)]
pub struct FrameEffects<'a> {
    /// Exposure: multiplies every channel before noise (1 = unchanged).
    pub gain: f64,
    pub motion_blur: Option<MotionBlurSpec>,
    pub greyscale: bool,
    pub noise: NoiseSpec,
    /// The sequence's fixed-pattern offsets in grey levels, one per pixel (already scaled by
    /// the sigma), from [`fixed_pattern`].
    pub fixed_pattern: Option<&'a [f32]>,
    /// JPEG quality 1-100, `None` = not compressed.
    pub jpeg_quality: Option<u8>,
}

/// An image effect that could not be applied.
#[derive(Debug, thiserror::Error)]
pub enum EffectsError {
    #[error("JPEG round trip at quality {quality}: {reason}")]
    Jpeg { quality: u8, reason: String },
    #[error("frame buffer: {0}")]
    Image(String),
    #[error("fixed pattern has {got} offsets for {expected} pixels")]
    FixedPatternSize { expected: usize, got: usize },
}

/// One offset per pixel of a `width` x `height` frame, N(0, sigma^2), drawn from `seed`.
pub fn fixed_pattern(seed: u64, width: usize, height: usize, sigma: f64) -> Vec<f32> {
    let normal = NormalTable::get();
    let mut rng = Rng::new(seed);
    let n = width * height;
    let mut out = Vec::with_capacity(n + 3);
    while out.len() < n {
        out.extend(normal.four(&mut rng).map(|v| v * sigma as f32));
    }
    out.truncate(n);
    out
}

/// Applies the effects to `img` (RGB, 8 bits per channel).
pub fn apply(
    img: &RgbImage,
    fx: &FrameEffects<'_>,
    rng: &mut Rng,
) -> Result<RgbImage, EffectsError> {
    let (w, h) = (img.width(), img.height());
    if let Some(p) = fx.fixed_pattern {
        if p.len() != w * h {
            return Err(EffectsError::FixedPatternSize {
                expected: w * h,
                got: p.len(),
            });
        }
    }
    let gain = fx.gain as f32;
    let mut buf: Vec<f32> = img.data().iter().map(|&v| v as f32 * gain).collect();
    if let Some(blur) = fx.motion_blur.filter(|b| b.length_px > 1) {
        buf = motion_blur(&buf, w, h, blur);
    }
    if fx.greyscale {
        for p in buf.chunks_exact_mut(3) {
            let y = 0.299 * p[0] + 0.587 * p[1] + 0.114 * p[2];
            p.fill(y);
        }
    }
    add_noise(&mut buf, w, h, fx, rng);
    let bytes: Vec<u8> = buf
        .iter()
        .map(|&v| (v + 0.5).clamp(0.0, 255.0) as u8)
        .collect();
    let out = RgbImage::new(w, h, bytes).map_err(|e| EffectsError::Image(e.to_string()))?;
    match fx.jpeg_quality {
        Some(q) => jpeg_round_trip(&out, q, fx.greyscale),
        None => Ok(out),
    }
}

fn add_noise(buf: &mut [f32], w: usize, h: usize, fx: &FrameEffects<'_>, rng: &mut Rng) {
    let n = fx.noise;
    let normal = NormalTable::get();
    // Row and column offsets first, so the per-pixel draws follow in a fixed order.
    let mut draw = |count: usize, sigma: f64| -> Vec<f32> {
        let mut v = Vec::with_capacity(count + 3);
        while v.len() < count {
            v.extend(normal.four(rng).map(|x| x * sigma as f32));
        }
        v.truncate(count);
        v
    };
    let rows = (n.row_sigma > 0.0).then(|| draw(h, n.row_sigma));
    let cols = (n.column_sigma > 0.0).then(|| draw(w, n.column_sigma));
    let sigma = n.gaussian_sigma as f32;
    let fpn = fx.fixed_pattern.filter(|_| n.fixed_pattern_sigma > 0.0);
    if rows.is_none() && cols.is_none() && sigma <= 0.0 && fpn.is_none() {
        return;
    }
    let mut pending = [0f32; 4];
    let mut left = 0;
    let mut next = |rng: &mut Rng| {
        if left == 0 {
            pending = normal.four(rng);
            left = 4;
        }
        left -= 1;
        pending[left]
    };
    for y in 0..h {
        let row = rows.as_ref().map_or(0.0, |r| r[y]);
        for x in 0..w {
            let i = y * w + x;
            let fixed = row + cols.as_ref().map_or(0.0, |c| c[x]) + fpn.map_or(0.0, |p| p[i]);
            let px = &mut buf[i * 3..i * 3 + 3];
            if fx.greyscale {
                // A mono sensor: one noise value per pixel, so R = G = B stays true.
                let e = fixed + if sigma > 0.0 { sigma * next(rng) } else { 0.0 };
                px.iter_mut().for_each(|v| *v += e);
            } else {
                for v in px.iter_mut() {
                    *v += fixed + if sigma > 0.0 { sigma * next(rng) } else { 0.0 };
                }
            }
        }
    }
}

/// Averages every pixel with its neighbours along the blur line (nearest pixels, clamped at
/// the border).
fn motion_blur(buf: &[f32], w: usize, h: usize, blur: MotionBlurSpec) -> Vec<f32> {
    let (s, c) = blur.angle_deg.to_radians().sin_cos();
    let n = blur.length_px as usize;
    let offsets: Vec<(isize, isize)> = (0..n)
        .map(|k| {
            let t = k as f64 - (n - 1) as f64 / 2.0;
            ((t * c).round() as isize, (t * s).round() as isize)
        })
        .collect();
    let inv = 1.0 / n as f32;
    let mut out = vec![0f32; buf.len()];
    for y in 0..h {
        for x in 0..w {
            let mut acc = [0f32; 3];
            for &(dx, dy) in &offsets {
                let sx = (x as isize + dx).clamp(0, w as isize - 1) as usize;
                let sy = (y as isize + dy).clamp(0, h as isize - 1) as usize;
                let j = (sy * w + sx) * 3;
                for k in 0..3 {
                    acc[k] += buf[j + k];
                }
            }
            let i = (y * w + x) * 3;
            for k in 0..3 {
                out[i + k] = acc[k] * inv;
            }
        }
    }
    out
}

/// Encodes the frame as JPEG and decodes it again (a grey-scale camera's frame as a
/// one-channel JPEG, so R = G = B survives).
fn jpeg_round_trip(img: &RgbImage, quality: u8, grey: bool) -> Result<RgbImage, EffectsError> {
    let quality = quality.clamp(1, 100);
    let err = |reason: String| EffectsError::Jpeg { quality, reason };
    let (w, h) = (img.width() as u32, img.height() as u32);
    let mut bytes = Vec::new();
    let mut enc = image::codecs::jpeg::JpegEncoder::new_with_quality(&mut bytes, quality);
    if grey {
        let luma: Vec<u8> = img.data().chunks_exact(3).map(|p| p[0]).collect();
        enc.encode(&luma, w, h, image::ExtendedColorType::L8)
    } else {
        enc.encode(img.data(), w, h, image::ExtendedColorType::Rgb8)
    }
    .map_err(|e| err(e.to_string()))?;
    let decoded = image::load_from_memory_with_format(&bytes, image::ImageFormat::Jpeg)
        .map_err(|e| err(e.to_string()))?;
    let out = if grey {
        let l = decoded.to_luma8();
        RgbImage::from_gray(w as usize, h as usize, l.as_raw())
    } else {
        RgbImage::new(w as usize, h as usize, decoded.to_rgb8().into_raw())
    };
    out.map_err(|e| err(e.to_string()))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn gradient() -> RgbImage {
        RgbImage::from_fn(64, 48, |x, y| [(x * 3) as u8, (y * 4) as u8, 90])
    }

    fn none() -> FrameEffects<'static> {
        FrameEffects {
            gain: 1.0,
            motion_blur: None,
            greyscale: false,
            noise: NoiseSpec::default(),
            fixed_pattern: None,
            jpeg_quality: None,
        }
    }

    #[test]
    fn no_effects_leave_the_frame_as_it_is() {
        let img = gradient();
        let out = apply(&img, &none(), &mut Rng::new(1)).unwrap();
        assert_eq!(out, img);
    }

    #[test]
    fn noise_has_the_requested_spread_and_row_noise_is_constant_along_a_row() {
        let flat = RgbImage::from_fn(160, 120, |_, _| [128, 128, 128]);
        let fx = FrameEffects {
            noise: NoiseSpec {
                gaussian_sigma: 6.0,
                ..NoiseSpec::default()
            },
            ..none()
        };
        let out = apply(&flat, &fx, &mut Rng::new(2)).unwrap();
        let d: Vec<f64> = out.data().iter().map(|&v| v as f64 - 128.0).collect();
        let var = d.iter().map(|v| v * v).sum::<f64>() / d.len() as f64;
        assert!((var.sqrt() - 6.0).abs() < 0.3, "sigma {}", var.sqrt());
        let rows = FrameEffects {
            noise: NoiseSpec {
                row_sigma: 8.0,
                ..NoiseSpec::default()
            },
            ..none()
        };
        let out = apply(&flat, &rows, &mut Rng::new(3)).unwrap();
        for y in 0..120 {
            let first = out.pixel(0, y);
            assert!((0..160).all(|x| out.pixel(x, y) == first), "row {y}");
        }
        assert!((0..120).any(|y| out.pixel(0, y) != out.pixel(0, 0)));
    }

    #[test]
    fn greyscale_stays_grey_through_noise_and_jpeg() {
        let fx = FrameEffects {
            greyscale: true,
            noise: NoiseSpec {
                gaussian_sigma: 5.0,
                fixed_pattern_sigma: 3.0,
                ..NoiseSpec::default()
            },
            jpeg_quality: Some(40),
            ..none()
        };
        let fpn = fixed_pattern(9, 64, 48, 3.0);
        let fx = FrameEffects {
            fixed_pattern: Some(&fpn),
            ..fx
        };
        let out = apply(&gradient(), &fx, &mut Rng::new(4)).unwrap();
        assert!(out
            .data()
            .chunks_exact(3)
            .all(|p| p[0] == p[1] && p[1] == p[2]));
    }

    #[test]
    fn fixed_pattern_noise_is_the_same_every_frame_and_jpeg_is_lossy_but_repeatable() {
        let flat = RgbImage::from_fn(64, 48, |_, _| [100, 120, 140]);
        let fpn = fixed_pattern(3, 64, 48, 5.0);
        let fx = FrameEffects {
            noise: NoiseSpec {
                fixed_pattern_sigma: 5.0,
                ..NoiseSpec::default()
            },
            fixed_pattern: Some(&fpn),
            ..none()
        };
        let a = apply(&flat, &fx, &mut Rng::new(1)).unwrap();
        let b = apply(&flat, &fx, &mut Rng::new(2)).unwrap();
        assert_eq!(a, b, "fixed over frames whatever the frame's noise draws");
        assert_ne!(a, flat);
        let jpeg = FrameEffects {
            jpeg_quality: Some(10),
            ..none()
        };
        let img = gradient();
        let c = apply(&img, &jpeg, &mut Rng::new(1)).unwrap();
        assert_ne!(c, img);
        assert_eq!(c, apply(&img, &jpeg, &mut Rng::new(9)).unwrap());
        let wrong = fixed_pattern(3, 10, 10, 5.0);
        let bad = FrameEffects {
            fixed_pattern: Some(&wrong),
            ..fx
        };
        assert!(matches!(
            apply(&flat, &bad, &mut Rng::new(1)),
            Err(EffectsError::FixedPatternSize { .. })
        ));
    }

    #[test]
    fn blur_smooths_a_vertical_edge_only_across_it() {
        let edge = RgbImage::from_fn(32, 32, |x, _| if x < 16 { [0; 3] } else { [200; 3] });
        let fx = FrameEffects {
            motion_blur: Some(MotionBlurSpec {
                length_px: 5,
                angle_deg: 0.0,
            }),
            ..none()
        };
        let out = apply(&edge, &fx, &mut Rng::new(5)).unwrap();
        // Horizontal blur of 5 px: the step spreads over the 4 px around it.
        assert_eq!(out.pixel(13, 10), [0; 3]);
        assert_eq!(out.pixel(16, 10), [120; 3]);
        assert_eq!(out.pixel(18, 10), [200; 3]);
        let vertical = FrameEffects {
            motion_blur: Some(MotionBlurSpec {
                length_px: 5,
                angle_deg: 90.0,
            }),
            ..none()
        };
        assert_eq!(apply(&edge, &vertical, &mut Rng::new(5)).unwrap(), edge);
    }
}

//! The camera topic `odbot/<id>/camera`: a JPEG thumbnail of a frame perception saw, behind a
//! 28-byte binary header (frame number, capture time, presence, size), one MQTT message each,
//! so a thumbnail and its presence can never be paired wrongly. Pure: the downscale, the JPEG
//! encoding and the header's encoding and decoding (used by the daemon's thumbnail thread and
//! by `odbot station`). The format is in docs/station.md ("The camera topic").

use crate::io::counter;
use crate::vision::RgbImage;
use std::sync::atomic::{AtomicU64, Ordering};
use thiserror::Error;

/// The header's first bytes: "ODC1" (odbot camera, version 1).
pub const MAGIC: [u8; 4] = *b"ODC1";
/// Header length in bytes; the JPEG starts here.
pub const HEADER_BYTES: usize = 28;

/// One thumbnail as published: the header's fields and the JPEG bytes.
#[derive(Clone, Debug, PartialEq)]
pub struct Thumbnail {
    /// The camera frame's sequence number (from 0, frames delivered).
    pub frame: u64,
    /// Capture time of the frame on the daemon's clock (ms since the Unix epoch live; the
    /// simulation's clock in sim and replay).
    pub captured_ms: u64,
    /// The centre presence perception computed on this frame (`None`: not computed).
    pub presence: Option<f32>,
    pub width: u16,
    pub height: u16,
    pub jpeg: Vec<u8>,
}

#[derive(Debug, Error, PartialEq)]
pub enum CameraTopicError {
    #[error("camera payload of {0} bytes is shorter than the {HEADER_BYTES}-byte header")]
    Short(usize),
    #[error("camera payload does not start with \"ODC1\"")]
    Magic,
    #[error("camera payload: {0}x{1} is not a thumbnail size (1 to 4096 each way)")]
    Size(u16, u16),
    #[error("camera payload: the JPEG is empty or does not start with a JPEG marker")]
    NotJpeg,
    #[error("thumbnail size {0}x{1} must be 1 to 4096 pixels each way")]
    BadTarget(u32, u32),
    #[error("JPEG encoding failed: {0}")]
    Encode(String),
}

impl Thumbnail {
    /// The MQTT payload: the header, then the JPEG.
    pub fn to_payload(&self) -> Vec<u8> {
        let mut out = Vec::with_capacity(HEADER_BYTES + self.jpeg.len());
        out.extend_from_slice(&MAGIC);
        out.extend_from_slice(&self.frame.to_be_bytes());
        out.extend_from_slice(&self.captured_ms.to_be_bytes());
        out.extend_from_slice(&self.presence.unwrap_or(f32::NAN).to_be_bytes());
        out.extend_from_slice(&self.width.to_be_bytes());
        out.extend_from_slice(&self.height.to_be_bytes());
        out.extend_from_slice(&self.jpeg);
        out
    }

    /// Decodes a payload (from the network: any bytes). The JPEG itself is not decoded, only
    /// checked to start with the SOI marker; the browser decodes it.
    pub fn from_payload(payload: &[u8]) -> Result<Thumbnail, CameraTopicError> {
        if payload.len() < HEADER_BYTES {
            return Err(CameraTopicError::Short(payload.len()));
        }
        let (header, jpeg) = payload.split_at(HEADER_BYTES);
        if header[0..4] != MAGIC {
            return Err(CameraTopicError::Magic);
        }
        let u64_at = |i: usize| {
            let mut b = [0u8; 8];
            b.copy_from_slice(&header[i..i + 8]);
            u64::from_be_bytes(b)
        };
        let u16_at = |i: usize| u16::from_be_bytes([header[i], header[i + 1]]);
        let presence = f32::from_be_bytes([header[20], header[21], header[22], header[23]]);
        let (width, height) = (u16_at(24), u16_at(26));
        if !(1..=4096).contains(&width) || !(1..=4096).contains(&height) {
            return Err(CameraTopicError::Size(width, height));
        }
        if !jpeg.starts_with(&[0xFF, 0xD8]) {
            return Err(CameraTopicError::NotJpeg);
        }
        Ok(Thumbnail {
            frame: u64_at(4),
            captured_ms: u64_at(12),
            presence: presence.is_finite().then_some(presence),
            width,
            height,
            jpeg: jpeg.to_vec(),
        })
    }
}

/// Downscales `image` to `width_px` x `height_px` by averaging each output pixel's source
/// area (a box filter: cheap, and no aliasing shimmer on the ground texture), then encodes
/// it as a baseline JPEG at `quality` (1-100).
pub fn encode_jpeg(
    image: &RgbImage,
    width_px: u32,
    height_px: u32,
    quality: u8,
) -> Result<(Vec<u8>, u16, u16), CameraTopicError> {
    if !(1..=4096).contains(&width_px) || !(1..=4096).contains(&height_px) {
        return Err(CameraTopicError::BadTarget(width_px, height_px));
    }
    let small = downscale(image, width_px as usize, height_px as usize);
    let mut jpeg = Vec::with_capacity(small.len() / 4);
    let mut encoder = image::codecs::jpeg::JpegEncoder::new_with_quality(&mut jpeg, quality);
    encoder
        .encode(&small, width_px, height_px, image::ExtendedColorType::Rgb8)
        .map_err(|e| CameraTopicError::Encode(e.to_string()))?;
    // Both fit: checked against 4096 above.
    Ok((jpeg, width_px as u16, height_px as u16))
}

/// Box-filter downscale (or nearest-neighbour upscale, where a source pixel covers several
/// output pixels) into a packed RGB buffer.
fn downscale(image: &RgbImage, w: usize, h: usize) -> Vec<u8> {
    let (sw, sh) = (image.width().max(1), image.height().max(1));
    let src = image.data();
    let mut out = Vec::with_capacity(w * h * 3);
    for y in 0..h {
        let y0 = y * sh / h;
        let y1 = ((y + 1) * sh / h).max(y0 + 1).min(sh);
        for x in 0..w {
            let x0 = x * sw / w;
            let x1 = ((x + 1) * sw / w).max(x0 + 1).min(sw);
            let mut sum = [0u32; 3];
            for sy in y0..y1 {
                let row = &src[(sy * sw + x0) * 3..(sy * sw + x1) * 3];
                for px in row.chunks_exact(3) {
                    sum[0] += px[0] as u32;
                    sum[1] += px[1] as u32;
                    sum[2] += px[2] as u32;
                }
            }
            let n = ((y1 - y0) * (x1 - x0)) as u32;
            out.extend(sum.iter().map(|s| ((s + n / 2) / n) as u8));
        }
    }
    out
}

/// What happened to the thumbnails, for the summary log and the tests: written by the
/// thumbnail thread (encoded, busy drops, encode time) and the MQTT link (sent, link drops).
#[derive(Debug, Default)]
pub struct ThumbnailCounters {
    pub encoded: AtomicU64,
    /// Frames not encoded because the encoder was still busy with the previous one.
    pub dropped_busy: AtomicU64,
    /// Thumbnails not published because the link was down or slow (earlier publishes not yet
    /// written to the socket).
    pub dropped_link: AtomicU64,
    pub sent: AtomicU64,
    /// Payload bytes published (header included).
    pub sent_bytes: AtomicU64,
    /// Sum and maximum of the downscale + encode times, in microseconds.
    pub encode_us_total: AtomicU64,
    pub encode_us_max: AtomicU64,
}

impl ThumbnailCounters {
    pub fn record_encode(&self, us: u64) {
        counter::bump(&self.encoded);
        counter::add(&self.encode_us_total, us);
        self.encode_us_max.fetch_max(us, Ordering::Relaxed);
    }

    /// Mean encode time in microseconds (0 before the first).
    pub fn mean_encode_us(&self) -> u64 {
        let n = counter::get(&self.encoded);
        counter::get(&self.encode_us_total)
            .checked_div(n)
            .unwrap_or(0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn gradient(w: usize, h: usize) -> RgbImage {
        RgbImage::from_fn(w, h, |x, y| [(x * 255 / w) as u8, (y * 255 / h) as u8, 90])
    }

    #[test]
    fn a_thumbnail_survives_its_payload_and_decodes_as_the_size_it_says() {
        let (jpeg, w, h) = encode_jpeg(&gradient(320, 240), 160, 120, 70).expect("encode");
        let t = Thumbnail {
            frame: 1234,
            captured_ms: 1_766_000_000_123,
            presence: Some(0.61),
            width: w,
            height: h,
            jpeg,
        };
        let payload = t.to_payload();
        assert_eq!(&payload[..4], b"ODC1");
        let back = Thumbnail::from_payload(&payload).expect("decode");
        assert_eq!(back, t);
        let img = image::load_from_memory(&back.jpeg).expect("a real JPEG");
        assert_eq!((img.width(), img.height()), (160, 120));
        // 160x120 at quality 70 of a smooth scene: a few kB, which the bandwidth budget
        // in docs/station.md assumes.
        assert!(back.jpeg.len() < 8000, "{} bytes", back.jpeg.len());
        let none = Thumbnail {
            presence: None,
            ..t
        };
        assert_eq!(
            Thumbnail::from_payload(&none.to_payload()).map(|t| t.presence),
            Ok(None)
        );
    }

    #[test]
    fn malformed_payloads_are_errors_not_panics() {
        assert_eq!(
            Thumbnail::from_payload(b""),
            Err(CameraTopicError::Short(0))
        );
        let mut p = Thumbnail {
            frame: 1,
            captured_ms: 2,
            presence: None,
            width: 4,
            height: 4,
            jpeg: vec![0xFF, 0xD8, 0xFF, 0xD9],
        }
        .to_payload();
        assert!(Thumbnail::from_payload(&p).is_ok());
        p[0] = b'X';
        assert_eq!(Thumbnail::from_payload(&p), Err(CameraTopicError::Magic));
        p[0] = b'O';
        p[24] = 0;
        p[25] = 0;
        assert_eq!(
            Thumbnail::from_payload(&p),
            Err(CameraTopicError::Size(0, 4))
        );
        p[25] = 4;
        p[HEADER_BYTES] = 0;
        assert_eq!(Thumbnail::from_payload(&p), Err(CameraTopicError::NotJpeg));
        assert!(encode_jpeg(&gradient(32, 32), 0, 10, 50).is_err());
    }

    #[test]
    fn the_box_filter_averages_each_source_block() {
        // 4x2 -> 2x1: each output pixel is the mean of a 2x2 block.
        let img = RgbImage::new(
            4,
            2,
            [
                [0, 0, 0],
                [100, 100, 100],
                [200, 0, 0],
                [200, 0, 0],
                [100, 100, 100],
                [200, 200, 200],
                [0, 0, 0],
                [0, 0, 0],
            ]
            .concat(),
        )
        .expect("image");
        assert_eq!(downscale(&img, 2, 1), vec![100, 100, 100, 100, 0, 0]);
    }
}

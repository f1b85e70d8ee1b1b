//! The V4L2 camera backend: a UVC webcam (or any V4L2 capture node) delivering YUYV or MJPG
//! frames, converted to the RGB images the perception pipeline describes.
//!
//! The daemon's camera thread owns a [`V4l2Camera`]: it calls [`V4l2Camera::open`] with the
//! [`V4l2Settings`] of its config, then [`V4l2Camera::capture`] in a loop (blocking, up to
//! [`CAPTURE_TIMEOUT_MS`]); each [`CapturedFrame`] carries the RGB image for perception and
//! the bytes exactly as the camera delivered them for the recorder (issue #7).
//!
//! The device access goes through the `v4l` crate and exists only with the cargo feature
//! `v4l2` (its bindings need libclang to build). Everything that can be decided without a
//! device is compiled and tested always:
//! - [`negotiate`]: the choice of pixel format, frame size and frame interval from what a
//!   device offers ([`FormatOffer`]), or an error that lists the offer. The size must be
//!   offered exactly (the camera model and the regions assume the configured size; a
//!   silent rescale would change what the features mean). The frame rate matches an offered
//!   rate within [`FPS_TOLERANCE`] (so 30000/1001 serves 30 fps), the nearest one if several
//!   do, or any rate a stepwise range covers. `auto` tries YUYV first: its pixels carry no
//!   compression artefacts and are the same as a Y4M recording's; MJPG is the fallback for
//!   the modes USB 2 bandwidth reserves for it. (Conversion at 320x240, measured in the test
//!   profile on a loaded 2-core machine: YUYV 0.25 ms, a synthetic MJPG frame 0.36 ms.)
//! - [`FrameConverter`]: YUYV (4:2:2, any `bytesperline` stride) and MJPG to RGB, with the
//!   size checks. YUYV is converted with the integer tables of
//!   [`crate::video::y4m::YuvToRgb`] (BT.601, limited range unless the driver reports full
//!   range), so a frame recorded as Y4M 4:2:2 and the same frame from the camera give
//!   identical pixels. The formula, with `T(v) = round(v * 65536)`:
//!   `Y' = T((Y - 16) * 255 / 219) + 32768`, `c(C) = (C - 128) * 255 / 224`,
//!   `R = clamp((Y' + T(1.402 c(Cr))) >> 16)`,
//!   `G = clamp((Y' + T(-0.344136 c(Cb)) + T(-0.714136 c(Cr))) >> 16)`,
//!   `B = clamp((Y' + T(1.772 c(Cb))) >> 16)` (the coefficients are `2 (1 - Kr)`,
//!   `2 Kb (1 - Kb) / Kg`, `2 Kr (1 - Kr) / Kg`, `2 (1 - Kb)` with Kr 0.299, Kb 0.114; each pixel
//!   of a pair uses the pair's Cb and Cr). MJPG frames are decoded by
//!   [`crate::video::mjpeg`]'s decoder, which inserts the standard Huffman tables into the
//!   frames that omit them (most webcams do).

use crate::video::mjpeg::{self, JpegSplitter, Split};
use crate::video::y4m::{ColorRange, YuvToRgb};
use crate::vision::image::{ImageError, MIN_SIDE_PX};
use crate::vision::RgbImage;
use serde::{Deserialize, Serialize};
use std::fmt;
use std::path::PathBuf;
use thiserror::Error;

/// Longest a [`V4l2Camera::capture`] waits for a frame; then it reports
/// [`CameraError::Timeout`] so the camera thread can log and retry (the daemon's own
/// frame-age failsafe has already stopped the robot long before).
pub const CAPTURE_TIMEOUT_MS: u64 = 1000;

/// Relative difference between the requested and an offered frame rate that still counts
/// as a match (30000/1001 = 29.97 fps serves a request for 30).
pub const FPS_TOLERANCE: f64 = 0.01;

/// What the daemon asks of the camera (the `[camera]` section of the config).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct V4l2Settings {
    /// The capture node, e.g. `/dev/video0`.
    pub device: PathBuf,
    pub width: u32,
    pub height: u32,
    pub fps: u32,
    pub format: FormatPreference,
}

/// Which pixel format to ask the camera for.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum FormatPreference {
    /// YUYV when the device offers the size and rate in it, else MJPG.
    #[default]
    Auto,
    Yuyv,
    Mjpg,
}

impl fmt::Display for FormatPreference {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            FormatPreference::Auto => "auto",
            FormatPreference::Yuyv => "yuyv",
            FormatPreference::Mjpg => "mjpg",
        })
    }
}

/// The pixel formats odbot converts.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PixelFormat {
    /// Packed 4:2:2, `Y0 Cb Y1 Cr` per pixel pair.
    Yuyv,
    /// One JPEG image per frame (fourcc `MJPG`, or `JPEG` on some drivers).
    Mjpg,
}

impl PixelFormat {
    /// The pixel format of a V4L2 fourcc, when odbot can convert it.
    pub fn from_fourcc(fourcc: [u8; 4]) -> Option<Self> {
        match &fourcc {
            b"YUYV" => Some(PixelFormat::Yuyv),
            b"MJPG" | b"JPEG" => Some(PixelFormat::Mjpg),
            _ => None,
        }
    }

    /// The canonical fourcc name (`MJPG` also for a device's `JPEG`).
    pub fn name(self) -> &'static str {
        match self {
            PixelFormat::Yuyv => "YUYV",
            PixelFormat::Mjpg => "MJPG",
        }
    }
}

/// A frame as [`V4l2Camera::capture`] hands it to the daemon.
#[derive(Clone, Debug, PartialEq)]
pub struct CapturedFrame {
    pub image: RgbImage,
    /// The buffer's used bytes exactly as the driver delivered them (for the recorder).
    pub raw: Vec<u8>,
    /// The V4L2 fourcc of `raw`, e.g. `*b"YUYV"`.
    pub fourcc: [u8; 4],
    /// The stream's layout (stride and range of YUYV rows, for the recorder).
    pub layout: FrameLayout,
}

/// A frame interval in seconds per frame, `num / den` (V4L2's `struct v4l2_fract`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Interval {
    pub num: u32,
    pub den: u32,
}

impl Interval {
    /// The interval of `fps` frames per second.
    pub fn from_fps(fps: u32) -> Self {
        Self { num: 1, den: fps }
    }

    /// Frames per second; `None` for a degenerate fraction (a zero term).
    pub fn fps(self) -> Option<f64> {
        (self.num > 0 && self.den > 0).then(|| f64::from(self.den) / f64::from(self.num))
    }

    /// `self <= other` as exact fractions (no zero denominators: callers check).
    fn le(self, other: Interval) -> bool {
        u64::from(self.num) * u64::from(other.den) <= u64::from(other.num) * u64::from(self.den)
    }
}

impl fmt::Display for Interval {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self.fps() {
            Some(fps) if fps.fract() == 0.0 => write!(f, "{fps:.0}"),
            Some(fps) => write!(f, "{fps:.2}"),
            None => write!(f, "{}/{}s", self.num, self.den),
        }
    }
}

/// The frame sizes one entry of `VIDIOC_ENUM_FRAMESIZES` describes.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum SizeOffer {
    Discrete {
        width: u32,
        height: u32,
    },
    /// Every size `min + k * step` up to `max` on each axis (CONTINUOUS is step 1).
    Stepwise {
        min_width: u32,
        max_width: u32,
        step_width: u32,
        min_height: u32,
        max_height: u32,
        step_height: u32,
    },
}

impl SizeOffer {
    fn contains(&self, width: u32, height: u32) -> bool {
        let on_grid = |v: u32, min: u32, max: u32, step: u32| {
            (min..=max).contains(&v) && (v - min).is_multiple_of(step.max(1))
        };
        match *self {
            SizeOffer::Discrete {
                width: w,
                height: h,
            } => w == width && h == height,
            SizeOffer::Stepwise {
                min_width,
                max_width,
                step_width,
                min_height,
                max_height,
                step_height,
            } => {
                on_grid(width, min_width, max_width, step_width)
                    && on_grid(height, min_height, max_height, step_height)
            }
        }
    }
}

impl fmt::Display for SizeOffer {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match *self {
            SizeOffer::Discrete { width, height } => write!(f, "{width}x{height}"),
            SizeOffer::Stepwise {
                min_width,
                max_width,
                step_width,
                min_height,
                max_height,
                step_height,
            } => write!(
                f,
                "{min_width}x{min_height} to {max_width}x{max_height} in steps of \
                 {step_width}x{step_height}"
            ),
        }
    }
}

/// The frame intervals one entry of `VIDIOC_ENUM_FRAMEINTERVALS` describes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum IntervalOffer {
    Discrete(Interval),
    /// Any interval from `min` (fastest) to `max` (slowest); the driver rounds to its step.
    Stepwise {
        min: Interval,
        max: Interval,
    },
}

impl fmt::Display for IntervalOffer {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            IntervalOffer::Discrete(i) => write!(f, "{i}"),
            IntervalOffer::Stepwise { min, max } => write!(f, "{max}-{min}"),
        }
    }
}

/// One frame size (or range) of a format and the intervals offered at it.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct SizeEntry {
    pub size: SizeOffer,
    /// For a stepwise range: the intervals at the requested size. `None` when the driver
    /// does not enumerate intervals (then the requested rate is asked for and the rate the
    /// driver sets is logged).
    pub intervals: Option<Vec<IntervalOffer>>,
}

/// One pixel format a device offers (`VIDIOC_ENUM_FMT`) with its sizes.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct FormatOffer {
    pub fourcc: [u8; 4],
    pub sizes: Vec<SizeEntry>,
}

/// The outcome of [`negotiate`]: what to set on the device.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Negotiated {
    pub format: PixelFormat,
    /// The fourcc as the device spells it (`MJPG` or `JPEG`).
    pub fourcc: [u8; 4],
    pub width: u32,
    pub height: u32,
    pub interval: Interval,
}

/// Why [`negotiate`] found nothing to use. Each message lists what the device offers.
#[derive(Clone, Debug, Error, PartialEq, Eq)]
pub enum NegotiationError {
    #[error("bad camera request: {0}")]
    BadRequest(String),
    #[error("the device offers no {wanted} format; it offers: {offered}")]
    NoUsableFormat {
        wanted: &'static str,
        offered: String,
    },
    #[error("the device offers no {requested} (format {preference}); it offers: {offered}")]
    NoMatchingMode {
        requested: String,
        preference: FormatPreference,
        offered: String,
    },
}

/// Chooses the pixel format, size and interval for `settings` from a device's `offers`
/// (see the module doc for the rules).
pub fn negotiate(
    settings: &V4l2Settings,
    offers: &[FormatOffer],
) -> Result<Negotiated, NegotiationError> {
    let (width, height, fps) = (settings.width, settings.height, settings.fps);
    let min = MIN_SIDE_PX as u32;
    if width < min || height < min {
        return Err(NegotiationError::BadRequest(format!(
            "frame size {width}x{height} is under the smallest accepted {min}x{min}"
        )));
    }
    if fps == 0 {
        return Err(NegotiationError::BadRequest(
            "the frame rate must be at least 1 fps".into(),
        ));
    }
    let order: &[PixelFormat] = match settings.format {
        FormatPreference::Auto => &[PixelFormat::Yuyv, PixelFormat::Mjpg],
        FormatPreference::Yuyv => &[PixelFormat::Yuyv],
        FormatPreference::Mjpg => &[PixelFormat::Mjpg],
    };
    let usable =
        |f: &&FormatOffer| PixelFormat::from_fourcc(f.fourcc).is_some_and(|p| order.contains(&p));
    if !offers.iter().any(|f| usable(&f)) {
        let wanted = match settings.format {
            FormatPreference::Auto => "YUYV or MJPG",
            FormatPreference::Yuyv => "YUYV",
            FormatPreference::Mjpg => "MJPG",
        };
        return Err(NegotiationError::NoUsableFormat {
            wanted,
            offered: describe_offers(offers),
        });
    }
    for &format in order {
        for offer in offers
            .iter()
            .filter(|f| PixelFormat::from_fourcc(f.fourcc) == Some(format))
        {
            // YUYV packs pixel pairs: an odd width cannot be delivered whole.
            if format == PixelFormat::Yuyv && width % 2 == 1 {
                continue;
            }
            for entry in offer
                .sizes
                .iter()
                .filter(|e| e.size.contains(width, height))
            {
                if let Some(interval) = pick_interval(entry.intervals.as_deref(), fps) {
                    return Ok(Negotiated {
                        format,
                        fourcc: offer.fourcc,
                        width,
                        height,
                        interval,
                    });
                }
            }
        }
    }
    Err(NegotiationError::NoMatchingMode {
        requested: format!("{width}x{height} at {fps} fps"),
        preference: settings.format,
        offered: describe_offers(offers),
    })
}

/// The interval to ask for at one size: the requested rate itself when the driver does not
/// enumerate or a stepwise range covers it, else the nearest discrete rate within
/// [`FPS_TOLERANCE`].
fn pick_interval(offered: Option<&[IntervalOffer]>, fps: u32) -> Option<Interval> {
    let wanted = Interval::from_fps(fps);
    let Some(offered) = offered else {
        return Some(wanted);
    };
    let fps_f = f64::from(fps);
    let mut best: Option<(f64, Interval)> = None;
    for offer in offered {
        match *offer {
            IntervalOffer::Stepwise { min, max } => {
                let sane = min.fps().is_some() && max.fps().is_some();
                if sane && min.le(wanted) && wanted.le(max) {
                    return Some(wanted);
                }
            }
            IntervalOffer::Discrete(i) => {
                let Some(rate) = i.fps() else { continue };
                let off = (rate - fps_f).abs() / fps_f;
                if off <= FPS_TOLERANCE && best.is_none_or(|(b, _)| off < b) {
                    best = Some((off, i));
                }
            }
        }
    }
    best.map(|(_, i)| i)
}

/// The offer in one line per format, for error messages and the log:
/// `YUYV: 640x480 (30, 15 fps), 320x240 (30 fps); H264 (not convertible)`.
pub fn describe_offers(offers: &[FormatOffer]) -> String {
    if offers.is_empty() {
        return "no capture formats at all".into();
    }
    let parts: Vec<String> = offers
        .iter()
        .map(|f| {
            let name = fourcc_text(f.fourcc);
            if PixelFormat::from_fourcc(f.fourcc).is_none() {
                return format!("{name} (not convertible by odbot)");
            }
            if f.sizes.is_empty() {
                return format!("{name} (no frame sizes)");
            }
            let sizes: Vec<String> = f
                .sizes
                .iter()
                .map(|e| match &e.intervals {
                    None => format!("{} (rates not listed)", e.size),
                    Some(list) if list.is_empty() => format!("{} (no rates)", e.size),
                    Some(list) => {
                        let rates: Vec<String> = list.iter().map(|i| i.to_string()).collect();
                        format!("{} ({} fps)", e.size, rates.join(", "))
                    }
                })
                .collect();
            format!("{name}: {}", sizes.join(", "))
        })
        .collect();
    parts.join("; ")
}

/// A fourcc as text, non-printable bytes escaped.
pub fn fourcc_text(fourcc: [u8; 4]) -> String {
    fourcc
        .iter()
        .flat_map(|b| b.escape_ascii())
        .map(char::from)
        .collect()
}

/// How the frames of a negotiated stream are laid out in the driver's buffers.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct FrameLayout {
    pub format: PixelFormat,
    pub width: u32,
    pub height: u32,
    /// Bytes from one row's start to the next (`bytesperline`); 0 means packed rows. Ignored
    /// for MJPG.
    pub stride: u32,
    /// YCbCr code range of YUYV frames.
    pub range: ColorRange,
}

/// Why one buffer could not be turned into an RGB frame.
#[derive(Debug, Error)]
pub enum FrameError {
    #[error(
        "short {format} buffer: a {width}x{height} frame (stride {stride}) needs {expected} \
         bytes, the buffer holds {actual}"
    )]
    Short {
        format: &'static str,
        width: u32,
        height: u32,
        stride: usize,
        expected: usize,
        actual: usize,
    },
    #[error("stride of {stride} bytes is under the {min} bytes one {width}-pixel YUYV row needs")]
    BadStride { stride: u32, min: u64, width: u32 },
    #[error("YUYV needs an even width, got {0}")]
    OddWidth(u32),
    #[error("frame size {width}x{height} is under the smallest accepted {min}x{min}")]
    TooSmall { width: u32, height: u32, min: usize },
    #[error("no complete JPEG image in the {len}-byte MJPG buffer")]
    NoJpeg { len: usize },
    #[error("broken MJPG frame: {0}")]
    BrokenJpeg(String),
    #[error("cannot decode MJPG frame: {0}")]
    Decode(String),
    #[error(
        "MJPG frame is {width}x{height}, the stream was negotiated at {want_width}x{want_height}"
    )]
    SizeMismatch {
        width: usize,
        height: usize,
        want_width: u32,
        want_height: u32,
    },
    #[error(transparent)]
    Image(#[from] ImageError),
}

/// Converts the buffers of one negotiated stream to RGB images; holds the conversion tables
/// and the scratch buffer of the MJPG decoder, so a frame costs one allocation (the image).
pub struct FrameConverter {
    layout: FrameLayout,
    /// Row pitch in bytes (YUYV), the stride or the packed row length.
    pitch: usize,
    yuv: YuvToRgb,
    scratch: Vec<u8>,
}

impl FrameConverter {
    /// Checks the layout once for the whole stream.
    pub fn new(layout: FrameLayout) -> Result<Self, FrameError> {
        let (w, h) = (layout.width, layout.height);
        if (w as usize) < MIN_SIDE_PX || (h as usize) < MIN_SIDE_PX {
            return Err(FrameError::TooSmall {
                width: w,
                height: h,
                min: MIN_SIDE_PX,
            });
        }
        let mut pitch = 0;
        if layout.format == PixelFormat::Yuyv {
            if w % 2 == 1 {
                return Err(FrameError::OddWidth(w));
            }
            let row = u64::from(w) * 2;
            let stride = if layout.stride == 0 {
                row
            } else {
                u64::from(layout.stride)
            };
            if stride < row {
                return Err(FrameError::BadStride {
                    stride: layout.stride,
                    min: row,
                    width: w,
                });
            }
            // u32 * 2 fits a u64; on a 32-bit target a stride past usize cannot be mapped.
            pitch = usize::try_from(stride).map_err(|_| FrameError::BadStride {
                stride: layout.stride,
                min: row,
                width: w,
            })?;
        }
        Ok(Self {
            layout,
            pitch,
            yuv: YuvToRgb::new(layout.range),
            scratch: Vec::new(),
        })
    }

    pub fn layout(&self) -> FrameLayout {
        self.layout
    }

    /// One buffer (its used bytes) to an RGB image.
    pub fn convert(&mut self, bytes: &[u8]) -> Result<RgbImage, FrameError> {
        match self.layout.format {
            PixelFormat::Yuyv => self.yuyv(bytes),
            PixelFormat::Mjpg => self.mjpg(bytes),
        }
    }

    fn yuyv(&self, bytes: &[u8]) -> Result<RgbImage, FrameError> {
        let (w, h) = (self.layout.width as usize, self.layout.height as usize);
        let row = w * 2;
        // The last row needs no padding after it: drivers size buffers as stride * height,
        // but a frame that ends at its last pixel is complete.
        let short = || FrameError::Short {
            format: "YUYV",
            width: self.layout.width,
            height: self.layout.height,
            stride: self.pitch,
            expected: self.pitch.saturating_mul(h - 1).saturating_add(row),
            actual: bytes.len(),
        };
        let expected = self
            .pitch
            .checked_mul(h - 1)
            .and_then(|v| v.checked_add(row))
            .ok_or_else(short)?;
        if bytes.len() < expected {
            return Err(short());
        }
        let mut rgb = vec![0u8; w * h * 3];
        for (y, out) in rgb.chunks_exact_mut(w * 3).enumerate() {
            let start = y * self.pitch;
            let src = &bytes[start..start + row];
            for (pair, o) in src.chunks_exact(4).zip(out.chunks_exact_mut(6)) {
                let (y0, cb, y1, cr) = (pair[0], pair[1], pair[2], pair[3]);
                o[..3].copy_from_slice(&self.yuv.pixel(y0, cb, cr));
                o[3..].copy_from_slice(&self.yuv.pixel(y1, cb, cr));
            }
        }
        Ok(RgbImage::new(w, h, rgb)?)
    }

    fn mjpg(&mut self, bytes: &[u8]) -> Result<RgbImage, FrameError> {
        // Drivers may leave padding after EOI (and, rarely, before SOI); the splitter finds
        // the image and whether it lacks Huffman tables.
        let mut splitter = JpegSplitter::new();
        let mut at = 0;
        let span = loop {
            let rest = bytes.get(at..).unwrap_or_default();
            match splitter.split(rest, true) {
                Split::Skip(n) => at += n,
                Split::Frame(span) => break span,
                Split::Broken { reason, .. } => return Err(FrameError::BrokenJpeg(reason)),
                Split::NeedMore | Split::End => {
                    return Err(FrameError::NoJpeg { len: bytes.len() })
                }
            }
        };
        let frame = bytes
            .get(at..at + span.len)
            .ok_or(FrameError::NoJpeg { len: bytes.len() })?;
        let (want_w, want_h) = (self.layout.width, self.layout.height);
        // The negotiated size is the cap: a frame declaring more is refused before decoding.
        let cap = crate::video::SizeCap {
            width_px: want_w,
            height_px: want_h,
        };
        let image = mjpeg::decode_frame(frame, span.dht_insert_at, &mut self.scratch, cap)
            .map_err(|problem| match problem {
                crate::video::FrameProblem::Decode(reason) => FrameError::Decode(reason),
                other => FrameError::Decode(other.to_string()),
            })?;
        if image.width() != want_w as usize || image.height() != want_h as usize {
            return Err(FrameError::SizeMismatch {
                width: image.width(),
                height: image.height(),
                want_width: want_w,
                want_height: want_h,
            });
        }
        Ok(image)
    }
}

/// Why the camera could not be opened or could not deliver a frame. Each message starts
/// with the device path.
#[derive(Debug, Error)]
pub enum CameraError {
    #[error(
        "{}: this odbot was built without the V4L2 camera backend; rebuild with \
         `cargo build --release --features v4l2` (needs libclang-dev), or configure the \
         file or simulator camera",
        .device.display()
    )]
    NotBuilt { device: PathBuf },
    #[error("{}: cannot open: {source}{hint}", .device.display())]
    Open {
        device: PathBuf,
        source: std::io::Error,
        hint: &'static str,
    },
    #[error(
        "{}: not a streaming video capture node ({card}, driver {driver}); UVC cameras also \
         create a metadata node, try the camera's other /dev/video*",
        .device.display()
    )]
    NotCapture {
        device: PathBuf,
        card: String,
        driver: String,
    },
    #[error("{}: {what} failed: {source}", .device.display())]
    Ioctl {
        device: PathBuf,
        what: &'static str,
        source: std::io::Error,
    },
    #[error("{}: {source}", .device.display())]
    Negotiation {
        device: PathBuf,
        source: NegotiationError,
    },
    #[error("{}: the driver changed the format to {got} when asked for {requested}", .device.display())]
    Rejected {
        device: PathBuf,
        requested: String,
        got: String,
    },
    #[error("{}: the driver's frame layout is unusable: {source}", .device.display())]
    Layout { device: PathBuf, source: FrameError },
    #[error("{}: no frame within {timeout_ms} ms (the stream restarts at the next capture)", .device.display())]
    Timeout { device: PathBuf, timeout_ms: u64 },
    #[error("{}: the driver marked frame {sequence} as corrupt", .device.display())]
    Corrupt { device: PathBuf, sequence: u32 },
    #[error("{}: frame {sequence}: {source}", .device.display())]
    Frame {
        device: PathBuf,
        sequence: u32,
        source: FrameError,
    },
}

/// An open, streaming V4L2 camera.
pub struct V4l2Camera {
    #[cfg(feature = "v4l2")]
    inner: device::Device,
    /// Without the backend no camera can exist; `open` always fails.
    #[cfg(not(feature = "v4l2"))]
    never: std::convert::Infallible,
}

impl V4l2Camera {
    /// Opens the device, negotiates the format (see [`negotiate`]), sets it and starts
    /// streaming.
    pub fn open(settings: &V4l2Settings) -> Result<V4l2Camera, CameraError> {
        #[cfg(feature = "v4l2")]
        {
            device::Device::open(settings).map(|inner| V4l2Camera { inner })
        }
        #[cfg(not(feature = "v4l2"))]
        {
            Err(CameraError::NotBuilt {
                device: settings.device.clone(),
            })
        }
    }

    /// Waits for the next frame (up to [`CAPTURE_TIMEOUT_MS`]) and converts it. After a
    /// [`CameraError::Timeout`] or a failed dequeue the stream is stopped and the next call
    /// restarts it; after a corrupt or unconvertible frame it keeps running, so the caller
    /// logs the error and calls again (a device that is gone keeps failing to restart).
    pub fn capture(&mut self) -> Result<CapturedFrame, CameraError> {
        #[cfg(feature = "v4l2")]
        {
            self.inner.capture()
        }
        #[cfg(not(feature = "v4l2"))]
        {
            match self.never {}
        }
    }

    /// What was negotiated with the device (for the startup log).
    pub fn negotiated(&self) -> Negotiated {
        #[cfg(feature = "v4l2")]
        {
            self.inner.negotiated
        }
        #[cfg(not(feature = "v4l2"))]
        {
            match self.never {}
        }
    }
}

#[cfg(feature = "v4l2")]
mod device {
    //! The `v4l` crate glue: enumerate the offer, set the negotiated format and rate, stream
    //! memory-mapped buffers.

    use super::*;
    use std::io;
    use std::path::Path;
    use std::time::Duration;
    use v4l::buffer::{Flags as BufFlags, Type};
    use v4l::capability::Flags as CapFlags;
    use v4l::format::Quantization;
    use v4l::frameinterval::FrameIntervalEnum;
    use v4l::framesize::FrameSizeEnum;
    use v4l::io::mmap::Stream;
    use v4l::io::traits::{CaptureStream, Stream as _};
    use v4l::video::capture::Parameters;
    use v4l::video::Capture;
    use v4l::{Format, FourCC, Fraction};

    /// Driver buffers in the capture queue. The camera thread holds one while it converts
    /// it; with two, the driver would have a single buffer to fill meanwhile and drop frames
    /// whenever a conversion is slow. More than three only queues older frames ahead of the
    /// newest (a slow consumer drops frames in the daemon's latest-frame slot, not here).
    const BUFFER_COUNT: u32 = 3;

    pub(super) struct Device {
        /// The running stream; `None` after a failed dequeue until the next capture
        /// restarts it (the v4l stream cannot resume after a timeout: it would queue the
        /// same buffer twice).
        stream: Option<Stream<'static>>,
        dev: v4l::Device,
        path: PathBuf,
        pub(super) negotiated: Negotiated,
        converter: FrameConverter,
    }

    impl Device {
        pub(super) fn open(settings: &V4l2Settings) -> Result<Self, CameraError> {
            let path = settings.device.clone();
            let ioctl = |what: &'static str| {
                let path = path.clone();
                move |source: io::Error| CameraError::Ioctl {
                    device: path,
                    what,
                    source,
                }
            };
            let dev = v4l::Device::with_path(&path).map_err(|source| CameraError::Open {
                hint: open_hint(&source),
                device: path.clone(),
                source,
            })?;
            let caps = dev.query_caps().map_err(ioctl("VIDIOC_QUERYCAP"))?;
            if !caps
                .capabilities
                .contains(CapFlags::VIDEO_CAPTURE | CapFlags::STREAMING)
            {
                return Err(CameraError::NotCapture {
                    device: path,
                    card: caps.card,
                    driver: caps.driver,
                });
            }
            let offers = enumerate(&dev, settings).map_err(ioctl("VIDIOC_ENUM_FMT"))?;
            tracing::debug!(device = %path.display(), offer = %describe_offers(&offers), "camera offer");
            let negotiated =
                negotiate(settings, &offers).map_err(|source| CameraError::Negotiation {
                    device: path.clone(),
                    source,
                })?;
            let want = Format::new(
                negotiated.width,
                negotiated.height,
                FourCC::new(&negotiated.fourcc),
            );
            let got = dev.set_format(&want).map_err(ioctl("VIDIOC_S_FMT"))?;
            if (got.width, got.height, got.fourcc.repr)
                != (want.width, want.height, want.fourcc.repr)
            {
                return Err(CameraError::Rejected {
                    device: path,
                    requested: format_text(want.width, want.height, want.fourcc.repr),
                    got: format_text(got.width, got.height, got.fourcc.repr),
                });
            }
            let wanted = Fraction::new(negotiated.interval.num, negotiated.interval.den);
            let params = dev
                .set_params(&Parameters::new(wanted))
                .map_err(ioctl("VIDIOC_S_PARM"))?;
            let set = Interval {
                num: params.interval.numerator,
                den: params.interval.denominator,
            };
            if set != negotiated.interval {
                // Drivers round to what the sensor can do; the daemon measures the real rate.
                tracing::warn!(device = %path.display(), asked_fps = %negotiated.interval, set_fps = %set, "camera frame rate differs from the request");
            }
            let range = match got.quantization {
                Quantization::FullRange => ColorRange::Full,
                Quantization::LimitedRange | Quantization::Default => ColorRange::Limited,
            };
            let converter = FrameConverter::new(FrameLayout {
                format: negotiated.format,
                width: got.width,
                height: got.height,
                stride: got.stride,
                range,
            })
            .map_err(|source| CameraError::Layout {
                device: path.clone(),
                source,
            })?;
            let stream = start_stream(&dev, &path)?;
            tracing::info!(
                device = %path.display(),
                card = %caps.card,
                format = negotiated.format.name(),
                width = negotiated.width,
                height = negotiated.height,
                fps = %set,
                stride = got.stride,
                "camera open"
            );
            Ok(Self {
                stream: Some(stream),
                dev,
                path,
                negotiated,
                converter,
            })
        }

        pub(super) fn capture(&mut self) -> Result<CapturedFrame, CameraError> {
            let path = &self.path;
            let stream = match &mut self.stream {
                Some(stream) => stream,
                empty => empty.insert(start_stream(&self.dev, path)?),
            };
            let (buf, meta) = match stream.next() {
                Ok(next) => next,
                Err(source) => {
                    if let Some(stream) = self.stream.take() {
                        shut_down(stream, path);
                    }
                    return Err(if source.kind() == io::ErrorKind::TimedOut {
                        CameraError::Timeout {
                            device: path.clone(),
                            timeout_ms: CAPTURE_TIMEOUT_MS,
                        }
                    } else {
                        CameraError::Ioctl {
                            device: path.clone(),
                            what: "VIDIOC_DQBUF",
                            source,
                        }
                    });
                }
            };
            let sequence = meta.sequence;
            if meta.flags.contains(BufFlags::ERROR) {
                return Err(CameraError::Corrupt {
                    device: path.clone(),
                    sequence,
                });
            }
            // bytesused 0 (some drivers for fixed-size formats) means the whole buffer.
            let used = match meta.bytesused as usize {
                0 => buf.len(),
                n => n.min(buf.len()),
            };
            let raw = &buf[..used];
            let image = self
                .converter
                .convert(raw)
                .map_err(|source| CameraError::Frame {
                    device: path.clone(),
                    sequence,
                    source,
                })?;
            Ok(CapturedFrame {
                image,
                raw: raw.to_vec(),
                fourcc: self.negotiated.fourcc,
                layout: self.converter.layout(),
            })
        }
    }

    impl Drop for Device {
        fn drop(&mut self) {
            if let Some(stream) = self.stream.take() {
                shut_down(stream, &self.path);
            }
        }
    }

    /// Maps the buffers and arms the dequeue timeout; streaming starts at the first
    /// dequeue.
    fn start_stream(dev: &v4l::Device, path: &Path) -> Result<Stream<'static>, CameraError> {
        let mut stream =
            Stream::with_buffers(dev, Type::VideoCapture, BUFFER_COUNT).map_err(|source| {
                CameraError::Ioctl {
                    device: path.to_owned(),
                    what: "VIDIOC_REQBUFS",
                    source,
                }
            })?;
        stream.set_timeout(Duration::from_millis(CAPTURE_TIMEOUT_MS));
        Ok(stream)
    }

    /// Stops a stream and releases its buffers. The v4l stream panics in its own Drop when
    /// VIDIOC_STREAMOFF fails (other than for an unplugged device), so it is stopped here
    /// first: on success the second STREAMOFF in its Drop is a no-op; on failure the stream
    /// is leaked (its mappings stay until exit) rather than taking the controller down.
    fn shut_down(mut stream: Stream<'static>, path: &Path) {
        match stream.stop() {
            Ok(()) => drop(stream),
            Err(e) if e.raw_os_error() == Some(ENODEV) => drop(stream),
            Err(e) => {
                tracing::warn!(device = %path.display(), error = %e, "camera stream did not stop; leaking its buffers");
                std::mem::forget(stream);
            }
        }
    }

    /// ENODEV, the errno of an unplugged device (the value the v4l crate tests for).
    const ENODEV: i32 = 19;

    fn open_hint(e: &io::Error) -> &'static str {
        match e.kind() {
            io::ErrorKind::NotFound => " (no such device: is the camera plugged in?)",
            io::ErrorKind::PermissionDenied => {
                " (permission denied: the user needs the `video` group, see systemd/README.md)"
            }
            _ => "",
        }
    }

    fn format_text(width: u32, height: u32, fourcc: [u8; 4]) -> String {
        format!("{} {width}x{height}", fourcc_text(fourcc))
    }

    /// The device's offer, in the shape [`negotiate`] takes. Sizes and intervals are
    /// enumerated only for the formats odbot converts; a failing size or interval
    /// enumeration leaves that list empty or unlisted rather than failing the open.
    fn enumerate(dev: &v4l::Device, settings: &V4l2Settings) -> io::Result<Vec<FormatOffer>> {
        let mut offers = Vec::new();
        for desc in dev.enum_formats()? {
            let fourcc = desc.fourcc.repr;
            let mut sizes = Vec::new();
            if PixelFormat::from_fourcc(fourcc).is_some() {
                for fs in dev.enum_framesizes(desc.fourcc).unwrap_or_default() {
                    let (size, w, h) = match fs.size {
                        FrameSizeEnum::Discrete(d) => (
                            SizeOffer::Discrete {
                                width: d.width,
                                height: d.height,
                            },
                            d.width,
                            d.height,
                        ),
                        FrameSizeEnum::Stepwise(s) => (
                            SizeOffer::Stepwise {
                                min_width: s.min_width,
                                max_width: s.max_width,
                                step_width: s.step_width,
                                min_height: s.min_height,
                                max_height: s.max_height,
                                step_height: s.step_height,
                            },
                            settings.width,
                            settings.height,
                        ),
                    };
                    let intervals = if size.contains(w, h) {
                        intervals(dev, desc.fourcc, w, h)
                    } else {
                        Some(Vec::new())
                    };
                    sizes.push(SizeEntry { size, intervals });
                }
            }
            offers.push(FormatOffer { fourcc, sizes });
        }
        Ok(offers)
    }

    fn intervals(
        dev: &v4l::Device,
        fourcc: FourCC,
        width: u32,
        height: u32,
    ) -> Option<Vec<IntervalOffer>> {
        let list = dev.enum_frameintervals(fourcc, width, height).ok()?;
        if list.is_empty() {
            return None;
        }
        let fract = |f: Fraction| Interval {
            num: f.numerator,
            den: f.denominator,
        };
        Some(
            list.into_iter()
                .map(|i| match i.interval {
                    FrameIntervalEnum::Discrete(f) => IntervalOffer::Discrete(fract(f)),
                    FrameIntervalEnum::Stepwise(s) => IntervalOffer::Stepwise {
                        min: fract(s.min),
                        max: fract(s.max),
                    },
                })
                .collect(),
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::video::y4m::Y4mReader;
    use std::io::Cursor;

    fn settings(width: u32, height: u32, fps: u32, format: FormatPreference) -> V4l2Settings {
        V4l2Settings {
            device: PathBuf::from("/dev/video0"),
            width,
            height,
            fps,
            format,
        }
    }

    fn discrete(width: u32, height: u32, fps: &[u32]) -> SizeEntry {
        SizeEntry {
            size: SizeOffer::Discrete { width, height },
            intervals: Some(
                fps.iter()
                    .map(|&f| IntervalOffer::Discrete(Interval::from_fps(f)))
                    .collect(),
            ),
        }
    }

    /// A typical UVC webcam: YUYV only up to 640x480 at full rate, MJPG for the big modes.
    fn webcam() -> Vec<FormatOffer> {
        vec![
            FormatOffer {
                fourcc: *b"MJPG",
                sizes: vec![
                    discrete(1280, 720, &[30]),
                    discrete(640, 480, &[30, 15]),
                    discrete(320, 240, &[30, 15]),
                ],
            },
            FormatOffer {
                fourcc: *b"YUYV",
                sizes: vec![
                    discrete(1280, 720, &[10]),
                    discrete(640, 480, &[30, 15]),
                    discrete(320, 240, &[30]),
                ],
            },
        ]
    }

    // ---- negotiation ----

    #[test]
    fn auto_prefers_yuyv_when_it_offers_the_mode() {
        let n = negotiate(&settings(320, 240, 30, FormatPreference::Auto), &webcam()).unwrap();
        assert_eq!(n.format, PixelFormat::Yuyv);
        assert_eq!(n.fourcc, *b"YUYV");
        assert_eq!((n.width, n.height), (320, 240));
        assert_eq!(n.interval, Interval { num: 1, den: 30 });
    }

    #[test]
    fn auto_falls_back_to_mjpg_for_modes_yuyv_cannot_deliver() {
        let n = negotiate(&settings(1280, 720, 30, FormatPreference::Auto), &webcam()).unwrap();
        assert_eq!(n.format, PixelFormat::Mjpg);
        assert_eq!(n.fourcc, *b"MJPG");
    }

    #[test]
    fn explicit_mjpg_is_honoured_even_when_yuyv_fits() {
        let n = negotiate(&settings(320, 240, 15, FormatPreference::Mjpg), &webcam()).unwrap();
        assert_eq!(n.format, PixelFormat::Mjpg);
        assert_eq!(n.interval, Interval::from_fps(15));
    }

    #[test]
    fn ntsc_rates_match_within_tolerance_and_the_nearest_wins() {
        let offer = vec![FormatOffer {
            fourcc: *b"YUYV",
            sizes: vec![SizeEntry {
                size: SizeOffer::Discrete {
                    width: 320,
                    height: 240,
                },
                intervals: Some(vec![
                    IntervalOffer::Discrete(Interval {
                        num: 1001,
                        den: 30000,
                    }),
                    IntervalOffer::Discrete(Interval { num: 1, den: 30 }),
                    IntervalOffer::Discrete(Interval { num: 1, den: 25 }),
                ]),
            }],
        }];
        let n = negotiate(&settings(320, 240, 30, FormatPreference::Yuyv), &offer).unwrap();
        assert_eq!(n.interval, Interval { num: 1, den: 30 });
        let only_ntsc = vec![FormatOffer {
            fourcc: *b"YUYV",
            sizes: vec![SizeEntry {
                size: SizeOffer::Discrete {
                    width: 320,
                    height: 240,
                },
                intervals: Some(vec![IntervalOffer::Discrete(Interval {
                    num: 1001,
                    den: 30000,
                })]),
            }],
        }];
        let n = negotiate(&settings(320, 240, 30, FormatPreference::Yuyv), &only_ntsc).unwrap();
        assert_eq!(
            n.interval,
            Interval {
                num: 1001,
                den: 30000
            }
        );
        // 25 fps is 17 % off 30: no match.
        let err = negotiate(&settings(320, 240, 29, FormatPreference::Yuyv), &offer).unwrap_err();
        assert!(
            matches!(err, NegotiationError::NoMatchingMode { .. }),
            "{err}"
        );
    }

    #[test]
    fn stepwise_sizes_and_intervals_are_matched_on_their_grid() {
        let offer = |intervals| {
            vec![FormatOffer {
                fourcc: *b"YUYV",
                sizes: vec![SizeEntry {
                    size: SizeOffer::Stepwise {
                        min_width: 160,
                        max_width: 1280,
                        step_width: 16,
                        min_height: 120,
                        max_height: 720,
                        step_height: 8,
                    },
                    intervals,
                }],
            }]
        };
        let range = Some(vec![IntervalOffer::Stepwise {
            min: Interval::from_fps(60),
            max: Interval::from_fps(5),
        }]);
        let n = negotiate(
            &settings(320, 240, 24, FormatPreference::Auto),
            &offer(range.clone()),
        )
        .unwrap();
        assert_eq!(n.interval, Interval::from_fps(24));
        // 328 = 160 + 10.5 steps of 16: off the grid.
        assert!(negotiate(
            &settings(328, 240, 24, FormatPreference::Auto),
            &offer(range.clone())
        )
        .is_err());
        // Faster than the range allows.
        assert!(negotiate(
            &settings(320, 240, 90, FormatPreference::Auto),
            &offer(range)
        )
        .is_err());
        // A driver that lists no intervals gets the requested rate.
        let n = negotiate(
            &settings(320, 240, 30, FormatPreference::Auto),
            &offer(None),
        )
        .unwrap();
        assert_eq!(n.interval, Interval::from_fps(30));
    }

    #[test]
    fn no_matching_mode_lists_what_the_device_offers() {
        let err =
            negotiate(&settings(800, 600, 30, FormatPreference::Auto), &webcam()).unwrap_err();
        let msg = err.to_string();
        assert!(matches!(err, NegotiationError::NoMatchingMode { .. }));
        assert!(msg.contains("800x600 at 30 fps"), "{msg}");
        assert!(
            msg.contains("MJPG: 1280x720 (30 fps), 640x480 (30, 15 fps), 320x240 (30, 15 fps)"),
            "{msg}"
        );
        assert!(msg.contains("YUYV: 1280x720 (10 fps)"), "{msg}");
    }

    #[test]
    fn a_device_without_convertible_formats_is_named_with_its_formats() {
        let offers = vec![
            FormatOffer {
                fourcc: *b"H264",
                sizes: vec![],
            },
            FormatOffer {
                fourcc: *b"GREY",
                sizes: vec![],
            },
        ];
        let err = negotiate(&settings(320, 240, 30, FormatPreference::Auto), &offers).unwrap_err();
        let msg = err.to_string();
        assert!(msg.contains("no YUYV or MJPG format"), "{msg}");
        assert!(msg.contains("H264 (not convertible by odbot)"), "{msg}");
        assert!(msg.contains("GREY"), "{msg}");
        // Asking for YUYV from an MJPG-only camera says so.
        let mjpg_only = vec![webcam().remove(0)];
        let err =
            negotiate(&settings(320, 240, 30, FormatPreference::Yuyv), &mjpg_only).unwrap_err();
        assert!(err.to_string().contains("no YUYV format"), "{err}");
        assert!(
            negotiate(&settings(320, 240, 30, FormatPreference::Auto), &[])
                .unwrap_err()
                .to_string()
                .contains("no capture formats at all")
        );
    }

    #[test]
    fn bad_requests_are_refused_before_looking_at_the_offer() {
        for s in [
            settings(16, 240, 30, FormatPreference::Auto),
            settings(320, 0, 30, FormatPreference::Auto),
            settings(320, 240, 0, FormatPreference::Auto),
        ] {
            let err = negotiate(&s, &webcam()).unwrap_err();
            assert!(
                matches!(err, NegotiationError::BadRequest(_)),
                "{s:?}: {err}"
            );
        }
    }

    #[test]
    fn degenerate_intervals_from_a_driver_do_not_panic_or_match() {
        let offer = vec![FormatOffer {
            fourcc: *b"YUYV",
            sizes: vec![SizeEntry {
                size: SizeOffer::Discrete {
                    width: 320,
                    height: 240,
                },
                intervals: Some(vec![
                    IntervalOffer::Discrete(Interval { num: 0, den: 30 }),
                    IntervalOffer::Discrete(Interval { num: 1, den: 0 }),
                    IntervalOffer::Stepwise {
                        min: Interval { num: 0, den: 0 },
                        max: Interval { num: 1, den: 0 },
                    },
                ]),
            }],
        }];
        let err = negotiate(&settings(320, 240, 30, FormatPreference::Auto), &offer).unwrap_err();
        assert!(matches!(err, NegotiationError::NoMatchingMode { .. }));
    }

    // ---- YUYV ----

    /// BT.601 limited-range forward transform, rounded (what a camera's ISP does).
    fn rgb_to_ycbcr([r, g, b]: [u8; 3]) -> [f64; 3] {
        let (r, g, b) = (f64::from(r), f64::from(g), f64::from(b));
        let y = 0.299 * r + 0.587 * g + 0.114 * b;
        let cb = (b - y) / 1.772;
        let cr = (r - y) / 1.402;
        [
            16.0 + y * 219.0 / 255.0,
            128.0 + cb * 224.0 / 255.0,
            128.0 + cr * 224.0 / 255.0,
        ]
    }

    /// Packs an RGB image as YUYV with `stride` bytes per row (padding filled with 0xAB),
    /// each pair's chroma the mean of its two pixels'.
    fn yuyv_from_rgb(img: &RgbImage, stride: usize) -> Vec<u8> {
        let (w, h) = (img.width(), img.height());
        let mut out = vec![0xABu8; stride * h];
        let q = |v: f64| v.round().clamp(0.0, 255.0) as u8;
        for y in 0..h {
            for x in (0..w).step_by(2) {
                let p0 = rgb_to_ycbcr(pixel(img, x, y));
                let p1 = rgb_to_ycbcr(pixel(img, x + 1, y));
                let o = y * stride + x * 2;
                out[o..o + 4].copy_from_slice(&[
                    q(p0[0]),
                    q((p0[1] + p1[1]) / 2.0),
                    q(p1[0]),
                    q((p0[2] + p1[2]) / 2.0),
                ]);
            }
        }
        out
    }

    fn pixel(img: &RgbImage, x: usize, y: usize) -> [u8; 3] {
        let i = (y * img.width() + x) * 3;
        let d = img.data();
        [d[i], d[i + 1], d[i + 2]]
    }

    fn yuyv_layout(width: u32, height: u32, stride: u32) -> FrameLayout {
        FrameLayout {
            format: PixelFormat::Yuyv,
            width,
            height,
            stride,
            range: ColorRange::Limited,
        }
    }

    /// Horizontal pairs share a colour, so chroma subsampling loses nothing and only the
    /// 8-bit rounding of the round trip remains.
    fn pair_image(w: usize, h: usize) -> RgbImage {
        let mut rng = crate::rng::Rng::new(7);
        let colours: Vec<[u8; 3]> = (0..w / 2 * h)
            .map(|_| {
                let mut c = [0u8; 3];
                for v in &mut c {
                    *v = rng.int_inclusive(0, 255) as u8;
                }
                c
            })
            .collect();
        RgbImage::from_fn(w, h, |x, y| colours[y * (w / 2) + x / 2])
    }

    #[test]
    fn yuyv_round_trip_of_a_known_image_is_within_rounding() {
        let img = pair_image(64, 48);
        let buf = yuyv_from_rgb(&img, 128);
        let mut conv = FrameConverter::new(yuyv_layout(64, 48, 0)).unwrap();
        let out = conv.convert(&buf).unwrap();
        assert_eq!((out.width(), out.height()), (64, 48));
        let worst = img
            .data()
            .iter()
            .zip(out.data())
            .map(|(&a, &b)| (i32::from(a) - i32::from(b)).abs())
            .max()
            .unwrap();
        // Quantising Y, Cb, Cr to 8 bits moves a channel by at most ~2 codes.
        assert!(worst <= 3, "worst channel error {worst}");
    }

    #[test]
    fn yuyv_reference_colours_convert_exactly() {
        let conv = FrameConverter::new(yuyv_layout(32, 32, 0)).unwrap();
        let cases = [
            ([16, 128, 128], [0, 0, 0]),
            ([235, 128, 128], [255, 255, 255]),
            ([126, 128, 128], [128, 128, 128]),
            // Codes above white clamp rather than wrap: Y' = 239 * 255 / 219 = 278.3.
            ([255, 128, 128], [255, 255, 255]),
            // G = 278.3 - (0.344136 + 0.714136) * 144.58 = 125.3; R and B clamp.
            ([255, 255, 255], [255, 125, 255]),
            // G = -18.63 + 0.344136 * 145.71 + 0.714136 * 145.71 = 135.58.
            ([0, 0, 0], [0, 136, 0]),
            // A 75 % red: Y' = 49 * 255 / 219 = 57.05, R = 57.05 + 1.402 * 95.63 = 191.12,
            // G = 57.05 + 10.97 - 68.29 = -0.27, B = 57.05 - 1.772 * 31.88 = 0.57.
            ([65, 100, 212], [191, 0, 1]),
        ];
        for ([y, cb, cr], want) in cases {
            let buf: Vec<u8> = [y, cb, y, cr].repeat(16 * 32);
            let img = conv.yuv.pixel(y, cb, cr);
            assert_eq!(img, want, "Y {y} Cb {cb} Cr {cr}");
            let frame = FrameConverter::new(yuyv_layout(32, 32, 0))
                .unwrap()
                .convert(&buf)
                .unwrap();
            assert_eq!(pixel(&frame, 17, 9), want);
        }
    }

    #[test]
    fn yuyv_matches_the_documented_formula_for_every_code() {
        let conv = FrameConverter::new(yuyv_layout(32, 32, 0)).unwrap();
        let formula = |y: u8, cb: u8, cr: u8| {
            let yy = (f64::from(y) - 16.0) * 255.0 / 219.0;
            let c = |v: u8| (f64::from(v) - 128.0) * 255.0 / 224.0;
            let (kr, kb) = (0.299, 0.114);
            let kg = 1.0 - kr - kb;
            let r = yy + 2.0 * (1.0 - kr) * c(cr);
            let g = yy - 2.0 * kb * (1.0 - kb) / kg * c(cb) - 2.0 * kr * (1.0 - kr) / kg * c(cr);
            let b = yy + 2.0 * (1.0 - kb) * c(cb);
            [r, g, b].map(|v| (v + 0.5).floor().clamp(0.0, 255.0))
        };
        let mut exact = 0usize;
        let mut total = 0usize;
        for y in (0..=255u8).step_by(3) {
            for cb in (0..=255u8).step_by(5) {
                for cr in (0..=255u8).step_by(5) {
                    let got = conv.yuv.pixel(y, cb, cr);
                    let want = formula(y, cb, cr);
                    for (g, w) in got.iter().zip(want) {
                        total += 1;
                        let diff = (f64::from(*g) - w).abs();
                        // Fixed point at 2^-16 can only flip a value sitting on a .5 boundary.
                        assert!(diff <= 1.0, "Y {y} Cb {cb} Cr {cr}: {got:?} vs {want:?}");
                        exact += usize::from(diff == 0.0);
                    }
                }
            }
        }
        assert!(exact * 1000 >= total * 999, "{exact} of {total} exact");
    }

    #[test]
    fn yuyv_gives_the_same_pixels_as_a_y4m_422_recording() {
        let (w, h) = (48usize, 36usize);
        let mut rng = crate::rng::Rng::new(42);
        let mut byte = || rng.int_inclusive(0, 255) as u8;
        let luma: Vec<u8> = (0..w * h).map(|_| byte()).collect();
        let cb: Vec<u8> = (0..w / 2 * h).map(|_| byte()).collect();
        let cr: Vec<u8> = (0..w / 2 * h).map(|_| byte()).collect();
        let mut yuyv = Vec::with_capacity(w * h * 2);
        for row in 0..h {
            for p in 0..w / 2 {
                let c = row * (w / 2) + p;
                let l = row * w + 2 * p;
                yuyv.extend_from_slice(&[luma[l], cb[c], luma[l + 1], cr[c]]);
            }
        }
        let mut y4m = format!("YUV4MPEG2 W{w} H{h} F30:1 C422\nFRAME\n").into_bytes();
        y4m.extend_from_slice(&luma);
        y4m.extend_from_slice(&cb);
        y4m.extend_from_slice(&cr);
        let recorded = Y4mReader::new(Cursor::new(y4m), "t.y4m")
            .unwrap()
            .next()
            .unwrap()
            .unwrap()
            .image;
        let live = FrameConverter::new(yuyv_layout(w as u32, h as u32, 0))
            .unwrap()
            .convert(&yuyv)
            .unwrap();
        assert_eq!(live.data(), recorded.data());
    }

    #[test]
    fn yuyv_padding_in_the_stride_is_skipped() {
        let img = pair_image(40, 32);
        let packed = yuyv_from_rgb(&img, 80);
        let padded = yuyv_from_rgb(&img, 96);
        let a = FrameConverter::new(yuyv_layout(40, 32, 0))
            .unwrap()
            .convert(&packed)
            .unwrap();
        let b = FrameConverter::new(yuyv_layout(40, 32, 96))
            .unwrap()
            .convert(&padded)
            .unwrap();
        assert_eq!(a, b);
        // The last row needs no padding after it.
        let trimmed = &padded[..96 * 31 + 80];
        let c = FrameConverter::new(yuyv_layout(40, 32, 96))
            .unwrap()
            .convert(trimmed)
            .unwrap();
        assert_eq!(a, c);
    }

    #[test]
    fn a_short_yuyv_buffer_names_expected_and_actual_lengths() {
        let mut conv = FrameConverter::new(yuyv_layout(320, 240, 640)).unwrap();
        let err = conv.convert(&vec![0u8; 640 * 240 - 1]).unwrap_err();
        let msg = err.to_string();
        assert!(
            matches!(
                err,
                FrameError::Short {
                    expected: 153600,
                    actual: 153599,
                    ..
                }
            ),
            "{msg}"
        );
        assert!(msg.contains("153600") && msg.contains("153599"), "{msg}");
        assert!(conv.convert(&[]).is_err());
    }

    #[test]
    fn impossible_yuyv_layouts_are_refused_up_front() {
        let err = FrameConverter::new(yuyv_layout(320, 240, 600))
            .err()
            .unwrap();
        assert!(
            matches!(err, FrameError::BadStride { min: 640, .. }),
            "{err}"
        );
        assert!(matches!(
            FrameConverter::new(yuyv_layout(321, 240, 0)).err().unwrap(),
            FrameError::OddWidth(321)
        ));
        assert!(matches!(
            FrameConverter::new(yuyv_layout(320, 16, 0)).err().unwrap(),
            FrameError::TooSmall { .. }
        ));
    }

    #[test]
    fn full_range_yuyv_uses_full_range_codes() {
        let mut layout = yuyv_layout(32, 32, 0);
        layout.range = ColorRange::Full;
        let buf: Vec<u8> = [0u8, 128, 0, 128].repeat(16 * 32);
        let black = FrameConverter::new(layout).unwrap().convert(&buf).unwrap();
        assert_eq!(pixel(&black, 5, 5), [0, 0, 0]);
        let buf: Vec<u8> = [255u8, 128, 255, 128].repeat(16 * 32);
        let white = FrameConverter::new(layout).unwrap().convert(&buf).unwrap();
        assert_eq!(pixel(&white, 5, 5), [255, 255, 255]);
        // The same codes at limited range are not black: 0 is below the black level.
        let limited = yuyv_layout(32, 32, 0);
        let buf: Vec<u8> = [20u8, 128, 20, 128].repeat(16 * 32);
        let grey = FrameConverter::new(limited).unwrap().convert(&buf).unwrap();
        assert_eq!(pixel(&grey, 5, 5), [5, 5, 5]);
    }

    // ---- MJPG ----

    fn mjpg_layout(width: u32, height: u32) -> FrameLayout {
        FrameLayout {
            format: PixelFormat::Mjpg,
            width,
            height,
            stride: 0,
            range: ColorRange::Limited,
        }
    }

    /// Removes every DHT segment before the first SOS, as webcams send MJPG.
    fn strip_dht(jpeg: &[u8]) -> Vec<u8> {
        let mut out = jpeg[..2].to_vec();
        let mut p = 2;
        while p + 4 <= jpeg.len() {
            let marker = jpeg[p + 1];
            if marker == 0xDA {
                out.extend_from_slice(&jpeg[p..]);
                break;
            }
            let len = usize::from(u16::from_be_bytes([jpeg[p + 2], jpeg[p + 3]]));
            if marker != 0xC4 {
                out.extend_from_slice(&jpeg[p..p + 2 + len]);
            }
            p += 2 + len;
        }
        out
    }

    fn smooth_image(w: usize, h: usize) -> RgbImage {
        RgbImage::from_fn(w, h, |x, y| {
            [
                (x * 255 / w) as u8,
                (y * 255 / h) as u8,
                (128 + (x + y) % 64) as u8,
            ]
        })
    }

    #[test]
    fn mjpg_frames_decode_close_to_the_encoded_image() {
        let img = smooth_image(64, 48);
        let jpeg = crate::video::mjpeg::tests::encode_jpeg(&img);
        let out = FrameConverter::new(mjpg_layout(64, 48))
            .unwrap()
            .convert(&jpeg)
            .unwrap();
        let sum: u64 = img
            .data()
            .iter()
            .zip(out.data())
            .map(|(&a, &b)| u64::from(a.abs_diff(b)))
            .sum();
        let mean = sum as f64 / img.data().len() as f64;
        assert!(mean < 3.0, "mean abs error {mean}");
    }

    #[test]
    fn mjpg_without_huffman_tables_and_with_driver_padding_decodes_the_same() {
        let img = smooth_image(64, 48);
        let jpeg = crate::video::mjpeg::tests::encode_jpeg(&img);
        let mut webcam = strip_dht(&jpeg);
        assert!(webcam.len() < jpeg.len(), "the fixture must lose its DHT");
        // Drivers hand out the whole buffer or pad bytesused; zeros follow the EOI.
        webcam.extend_from_slice(&[0u8; 512]);
        let mut conv = FrameConverter::new(mjpg_layout(64, 48)).unwrap();
        let reference = conv.convert(&jpeg).unwrap();
        let from_webcam = conv.convert(&webcam).unwrap();
        assert_eq!(reference, from_webcam);
    }

    #[test]
    fn mjpg_errors_say_what_is_wrong() {
        let img = smooth_image(64, 48);
        let jpeg = crate::video::mjpeg::tests::encode_jpeg(&img);
        let mut conv = FrameConverter::new(mjpg_layout(64, 48)).unwrap();
        // Truncated mid-scan (a USB transfer cut short): no EOI in the buffer.
        let half = jpeg.len() / 2;
        let err = conv.convert(&jpeg[..half]).unwrap_err();
        let msg = err.to_string();
        assert!(matches!(err, FrameError::BrokenJpeg(_)), "{msg}");
        assert!(
            msg.contains("no EOI") && msg.contains(&half.to_string()),
            "{msg}"
        );
        // Garbage only.
        assert!(matches!(
            conv.convert(&[0x55; 300]).unwrap_err(),
            FrameError::NoJpeg { len: 300 }
        ));
        // A frame of another size than negotiated.
        let mut wrong = FrameConverter::new(mjpg_layout(320, 240)).unwrap();
        let err = wrong.convert(&jpeg).unwrap_err();
        assert!(
            err.to_string().contains("64x48") && err.to_string().contains("320x240"),
            "{err}"
        );
        // Corrupt entropy data still yields an error or an image, never a panic.
        let mut corrupt = jpeg.clone();
        let mid = corrupt.len() - 40;
        for b in &mut corrupt[mid - 100..mid] {
            *b = b.wrapping_mul(31).wrapping_add(7);
        }
        let _ = conv.convert(&corrupt);
    }

    #[test]
    fn format_preference_reads_as_lowercase_words() {
        #[derive(Deserialize)]
        struct Cfg {
            format: FormatPreference,
        }
        for (text, want) in [
            ("auto", FormatPreference::Auto),
            ("yuyv", FormatPreference::Yuyv),
            ("mjpg", FormatPreference::Mjpg),
        ] {
            let cfg: Cfg = toml::from_str(&format!("format = \"{text}\"")).unwrap();
            assert_eq!(cfg.format, want);
            assert_eq!(want.to_string(), text);
        }
        assert!(toml::from_str::<Cfg>("format = \"rgb\"").is_err());
    }

    // ---- the device ----

    #[cfg(not(feature = "v4l2"))]
    #[test]
    fn without_the_feature_open_says_how_to_get_the_backend() {
        let err = V4l2Camera::open(&settings(320, 240, 30, FormatPreference::Auto))
            .err()
            .unwrap();
        let msg = err.to_string();
        assert!(matches!(err, CameraError::NotBuilt { .. }));
        assert!(msg.starts_with("/dev/video0: "), "{msg}");
        assert!(msg.contains("--features v4l2"), "{msg}");
    }

    #[cfg(feature = "v4l2")]
    #[test]
    fn a_missing_device_is_an_open_error_naming_it() {
        let mut s = settings(320, 240, 30, FormatPreference::Auto);
        s.device = PathBuf::from("/nonexistent/video9");
        let err = V4l2Camera::open(&s).err().unwrap();
        let msg = err.to_string();
        assert!(matches!(err, CameraError::Open { .. }), "{msg}");
        assert!(
            msg.contains("/nonexistent/video9") && msg.contains("plugged in"),
            "{msg}"
        );
    }

    #[cfg(feature = "v4l2")]
    #[test]
    fn a_non_video_node_is_refused() {
        let mut s = settings(320, 240, 30, FormatPreference::Auto);
        s.device = PathBuf::from("/dev/null");
        // /dev/null opens but answers VIDIOC_QUERYCAP with ENOTTY.
        let err = V4l2Camera::open(&s).err().unwrap();
        assert!(
            matches!(
                err,
                CameraError::Ioctl {
                    what: "VIDIOC_QUERYCAP",
                    ..
                }
            ),
            "{err}"
        );
    }

    /// Needs a camera: `cargo test --features v4l2 -- --ignored v4l2_device`.
    #[cfg(feature = "v4l2")]
    #[test]
    #[ignore = "needs a V4L2 camera at /dev/video0"]
    fn v4l2_device_delivers_frames_of_the_negotiated_size() {
        let s = settings(320, 240, 30, FormatPreference::Auto);
        let mut cam = V4l2Camera::open(&s).unwrap();
        let n = cam.negotiated();
        for _ in 0..10 {
            let frame = cam.capture().unwrap();
            assert_eq!((frame.image.width(), frame.image.height()), (320, 240));
            assert_eq!(frame.fourcc, n.fourcc);
            assert!(!frame.raw.is_empty());
        }
    }
}

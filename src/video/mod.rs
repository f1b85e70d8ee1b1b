//! Video input: every recorded or piped video the crate reads, turned into a stream of
//! [`Frame`]s of packed RGB8.
//!
//! This module owns the input formats of the "Video input" contract (`interfaces.md`): Y4M
//! from a file or stdin ([`y4m`]), concatenated JPEG ([`mjpeg`]) and directories of numbered
//! image files ([`frames_dir`]), plus the writers `odbot synth` uses (Y4M 4:4:4 / mono and
//! numbered PNG frames). [`open`] picks the decoder from the path; `odbot presence`, replay
//! and the file camera backend iterate the returned [`VideoSource`].
//!
//! Frame size rules are enforced here, once, for every format: a frame must be at least
//! 32x32 ([`crate::vision::image::MIN_SIDE_PX`]) and the same size as the first frame; grey
//! inputs come out as R = G = B. A frame may be at most 4096x4096 ([`SizeCap::FILE`]): the
//! size a JPEG, PNG or PNM header (or the Y4M stream header) declares is checked before
//! anything of that size is allocated, so a small file declaring a huge image is one frame
//! error, not gigabytes of memory. An input that ends without any frame, good or bad, is an
//! error too ([`VideoError::Empty`]).
//!
//! # Errors and what happens after them
//!
//! The iterator yields `Result<Frame, VideoError>`. A frame error names the input and the
//! frame index (its position in the stream, counting bad frames), e.g.
//! `video.y4m: frame 17: truncated (got 1000 of 115200 bytes)`. After an error the iterator
//! continues where the format allows it, so a caller can count the bad frame and go on:
//! - MJPEG: a frame that does not decode, or a broken marker structure, is one error; the
//!   stream resumes at the next SOI marker.
//! - Frame directory: an unreadable or undecodable file is one error; the next file follows.
//! - A frame whose size differs from the first one (or is under 32x32) is one error and is
//!   dropped; later frames of the first size are delivered.
//! - Y4M has no resynchronisation markers, so a truncated frame, a bad `FRAME` header or a
//!   read error ends the stream: the error is the last item.
//! - Opening errors (missing file, bad Y4M stream header, empty directory) come from
//!   [`open`] itself.
//! - An input that ends before a single frame (good or bad) came out yields one
//!   [`VideoError::Empty`], then ends.
//!
//! Callers choose their policy: `odbot presence` stops at the first error (it writes the
//! rows of the frames before it and exits 2 naming the frame), while the daemon and replay
//! count and log the bad frame and keep iterating (use [`VideoError::frame_index`] to tell
//! a frame error from a fatal one; the iterator ends by itself when nothing more can come).

pub mod ahead;
pub mod frames_dir;
pub mod mjpeg;
pub mod y4m;

use crate::vision::image::MIN_SIDE_PX;
use crate::vision::RgbImage;
use std::io::BufRead;
use std::path::Path;
use thiserror::Error;

/// The path that means "Y4M on standard input".
pub const STDIN_PATH: &str = "-";

/// One decoded frame.
#[derive(Clone, Debug, PartialEq)]
pub struct Frame {
    /// Position in the stream, from 0, counting frames that failed to decode.
    pub index: u64,
    pub image: RgbImage,
    /// Presentation time from the Y4M frame rate (`index / fps`), when the input has one.
    pub pts_ms: Option<f64>,
    /// The frame as the input stores it, when the source was asked to keep it
    /// ([`VideoSource::keep_stored`]): what a recorder copies unchanged.
    pub stored: Option<Stored>,
}

/// A frame's stored bytes, for recorders.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Stored {
    /// The JPEG bytes of an MJPEG input, exactly.
    Jpeg(Vec<u8>),
    /// A Y4M 4:2:2 frame repacked as YUYV (Y0 Cb Y1 Cr per pixel pair, packed rows): the
    /// same samples as a YUYV camera's buffer, losslessly.
    Yuyv {
        bytes: Vec<u8>,
        range: y4m::ColorRange,
    },
}

/// A nominal frame rate as a ratio (the Y4M `F` tag), e.g. 30000:1001.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct FrameRate {
    pub num: u32,
    pub den: u32,
}

impl FrameRate {
    /// `None` for a zero numerator or denominator (Y4M writes `F0:0` for "unknown").
    pub fn new(num: u32, den: u32) -> Option<Self> {
        (num > 0 && den > 0).then_some(Self { num, den })
    }

    pub fn fps(&self) -> f64 {
        f64::from(self.num) / f64::from(self.den)
    }

    /// Presentation time of frame `index`, in milliseconds from the first frame.
    pub fn pts_ms(&self, index: u64) -> f64 {
        index as f64 * 1000.0 * f64::from(self.den) / f64::from(self.num)
    }
}

/// What went wrong with one frame (the part of the message after `path: frame N: `).
#[derive(Clone, Debug, Error, PartialEq, Eq)]
pub enum FrameProblem {
    #[error("truncated (got {got} of {expected} bytes)")]
    Truncated { got: usize, expected: usize },
    #[error("bad frame header: {0}")]
    BadFrameHeader(String),
    #[error("read error: {0}")]
    Io(String),
    #[error("cannot decode: {0}")]
    Decode(String),
    #[error("broken JPEG stream: {0}")]
    BrokenJpeg(String),
    #[error("size {width}x{height} differs from the first frame's {first_width}x{first_height}")]
    SizeChanged {
        width: usize,
        height: usize,
        first_width: usize,
        first_height: usize,
    },
    #[error("size {width}x{height} is under the smallest accepted {MIN_SIDE_PX}x{MIN_SIDE_PX}")]
    TooSmall { width: usize, height: usize },
    /// The size an image's header declares, refused before decoding.
    #[error("size {width}x{height} exceeds the largest accepted {max_width}x{max_height}")]
    TooLarge {
        width: usize,
        height: usize,
        max_width: usize,
        max_height: usize,
    },
}

/// Why a video could not be opened or a frame could not be read.
#[derive(Debug, Error)]
pub enum VideoError {
    #[error("{path}: {source}")]
    Open {
        path: String,
        #[source]
        source: std::io::Error,
    },
    #[error(
        "{path}: not a video input (expected `-` for Y4M on stdin, a .y4m, .mjpeg or .mjpg \
         file, or a directory of frames)"
    )]
    UnknownKind { path: String },
    #[error("{path}: bad Y4M stream header: {reason}")]
    Header { path: String, reason: String },
    #[error("{path}: no frame files (PNG, JPEG, PGM, PPM) in the directory")]
    NoFrames { path: String },
    /// The input ended without a single frame, good or bad (an MJPEG file without any JPEG
    /// in it, a Y4M stream with only its header).
    #[error("{path}: no frame at all in this {kind} input")]
    Empty { path: String, kind: &'static str },
    #[error("{path}: frame {index}: {problem}")]
    Frame {
        path: String,
        index: u64,
        problem: FrameProblem,
    },
}

impl VideoError {
    /// The frame an error is about; `None` for errors about the input as a whole.
    pub fn frame_index(&self) -> Option<u64> {
        match self {
            VideoError::Frame { index, .. } => Some(*index),
            _ => None,
        }
    }

    pub(crate) fn frame(path: &str, index: u64, problem: FrameProblem) -> Self {
        VideoError::Frame {
            path: path.to_owned(),
            index,
            problem,
        }
    }
}

/// Why a video could not be written.
#[derive(Debug, Error)]
pub enum VideoWriteError {
    #[error("{path}: {source}")]
    Io {
        path: String,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: frame {index}: size {width}x{height} differs from the video's {expected_width}x{expected_height}")]
    SizeMismatch {
        path: String,
        index: u64,
        width: usize,
        height: usize,
        expected_width: usize,
        expected_height: usize,
    },
    #[error("{path}: {reason}")]
    Encode { path: String, reason: String },
}

/// Which decoder a [`VideoSource`] runs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum VideoKind {
    Y4m,
    Mjpeg,
    FrameDir,
}

impl VideoKind {
    /// The format's name in messages.
    pub fn label(&self) -> &'static str {
        match self {
            VideoKind::Y4m => "Y4M",
            VideoKind::Mjpeg => "MJPEG",
            VideoKind::FrameDir => "frame directory",
        }
    }

    /// The decoder [`open`] uses for a path: `-` and `*.y4m` are Y4M, `*.mjpeg`/`*.mjpg`
    /// MJPEG, an existing directory a frame directory (extensions are case-insensitive).
    pub fn for_path(path: &Path) -> Option<Self> {
        if path.as_os_str() == STDIN_PATH {
            return Some(VideoKind::Y4m);
        }
        if path.is_dir() {
            return Some(VideoKind::FrameDir);
        }
        let ext = path.extension()?.to_str()?.to_ascii_lowercase();
        match ext.as_str() {
            "y4m" => Some(VideoKind::Y4m),
            "mjpeg" | "mjpg" => Some(VideoKind::Mjpeg),
            _ => None,
        }
    }
}

type BoxedReader = Box<dyn BufRead + Send>;

enum Decoder {
    /// Boxed: its conversion tables make it much larger than the other variants.
    Y4m(Box<y4m::Y4mReader<BoxedReader>>),
    Mjpeg(mjpeg::MjpegReader<BoxedReader>),
    Dir(frames_dir::FrameDir),
}

/// An open video input: an iterator of frames whatever the format. See the module doc for
/// what happens after an error.
pub struct VideoSource {
    decoder: Decoder,
    name: String,
    /// Size of the first good frame; later frames must match it.
    first_size: Option<(usize, usize)>,
    /// Whether any item (frame or frame error) came out yet: an input that ends before one
    /// did is reported as [`VideoError::Empty`], once.
    any_item: bool,
}

/// Opens a video input by path: `-` = Y4M on stdin, `*.y4m`, `*.mjpeg`/`*.mjpg`, or a
/// directory of frame files. Reads the Y4M stream header (or lists the directory) now, so a
/// bad input fails here rather than at the first frame.
pub fn open(path: impl AsRef<Path>) -> Result<VideoSource, VideoError> {
    VideoSource::open(path.as_ref())
}

impl VideoSource {
    /// See [`open`].
    pub fn open(path: &Path) -> Result<Self, VideoError> {
        let name = path.display().to_string();
        let kind = VideoKind::for_path(path)
            .ok_or_else(|| VideoError::UnknownKind { path: name.clone() })?;
        if path.as_os_str() == STDIN_PATH {
            let stdin: BoxedReader = Box::new(std::io::BufReader::new(std::io::stdin()));
            return Self::y4m(stdin, "stdin");
        }
        match kind {
            VideoKind::FrameDir => {
                let dir = frames_dir::FrameDir::open(path)?;
                Ok(Self::from_decoder(Decoder::Dir(dir), name))
            }
            VideoKind::Y4m | VideoKind::Mjpeg => {
                let file = std::fs::File::open(path).map_err(|source| VideoError::Open {
                    path: name.clone(),
                    source,
                })?;
                let reader: BoxedReader =
                    Box::new(std::io::BufReader::with_capacity(1 << 16, file));
                if kind == VideoKind::Y4m {
                    Self::y4m(reader, &name)
                } else {
                    Ok(Self::mjpeg(reader, &name))
                }
            }
        }
    }

    /// A Y4M stream from any reader (stdin, a pipe, a buffer in a test); `name` is what
    /// error messages call it. Reads the stream header now.
    pub fn y4m(reader: impl BufRead + Send + 'static, name: &str) -> Result<Self, VideoError> {
        let boxed: BoxedReader = Box::new(reader);
        let decoder = y4m::Y4mReader::new(boxed, name)?;
        Ok(Self::from_decoder(
            Decoder::Y4m(Box::new(decoder)),
            name.to_owned(),
        ))
    }

    /// A concatenated-JPEG stream from any reader; `name` is what error messages call it.
    pub fn mjpeg(reader: impl BufRead + Send + 'static, name: &str) -> Self {
        let boxed: BoxedReader = Box::new(reader);
        Self::from_decoder(
            Decoder::Mjpeg(mjpeg::MjpegReader::new(boxed, name)),
            name.to_owned(),
        )
    }

    fn from_decoder(decoder: Decoder, name: String) -> Self {
        Self {
            decoder,
            name,
            first_size: None,
            any_item: false,
        }
    }

    /// Makes the source keep each frame's stored bytes in [`Frame::stored`] (a copy per
    /// frame, so only recorders ask): MJPEG's JPEG bytes and Y4M 4:2:2's samples (as YUYV).
    /// No effect on other inputs, whose decoded image holds all they store (lossless frames,
    /// 4:4:4 and grey Y4M) or which no camera delivers (4:2:0 Y4M).
    pub fn keep_stored(mut self) -> Self {
        match &mut self.decoder {
            Decoder::Mjpeg(r) => r.keep_jpeg = true,
            Decoder::Y4m(r) => r.keep_yuyv = true,
            Decoder::Dir(_) => {}
        }
        self
    }

    pub fn kind(&self) -> VideoKind {
        match self.decoder {
            Decoder::Y4m(_) => VideoKind::Y4m,
            Decoder::Mjpeg(_) => VideoKind::Mjpeg,
            Decoder::Dir(_) => VideoKind::FrameDir,
        }
    }

    /// The input's name as error messages give it (the path, or `stdin`).
    pub fn name(&self) -> &str {
        &self.name
    }

    /// The nominal frame rate: the Y4M `F` header when it is known, else `None` (MJPEG and
    /// frame directories carry none).
    pub fn frame_rate(&self) -> Option<FrameRate> {
        match &self.decoder {
            Decoder::Y4m(r) => r.header().frame_rate,
            Decoder::Mjpeg(_) | Decoder::Dir(_) => None,
        }
    }

    /// Applies the size rules shared by all formats.
    fn check_size(&mut self, frame: &Frame) -> Result<(), FrameProblem> {
        let (width, height) = (frame.image.width(), frame.image.height());
        if width < MIN_SIDE_PX || height < MIN_SIDE_PX {
            return Err(FrameProblem::TooSmall { width, height });
        }
        match self.first_size {
            None => self.first_size = Some((width, height)),
            Some((first_width, first_height)) if (first_width, first_height) != (width, height) => {
                return Err(FrameProblem::SizeChanged {
                    width,
                    height,
                    first_width,
                    first_height,
                })
            }
            Some(_) => {}
        }
        Ok(())
    }
}

impl Iterator for VideoSource {
    type Item = Result<Frame, VideoError>;

    fn next(&mut self) -> Option<Self::Item> {
        let next = match &mut self.decoder {
            Decoder::Y4m(r) => r.next(),
            Decoder::Mjpeg(r) => r.next(),
            Decoder::Dir(d) => d.next(),
        };
        let Some(item) = next else {
            if self.any_item {
                return None;
            }
            self.any_item = true;
            return Some(Err(VideoError::Empty {
                path: self.name.clone(),
                kind: self.kind().label(),
            }));
        };
        self.any_item = true;
        Some(item.and_then(|frame| match self.check_size(&frame) {
            Ok(()) => Ok(frame),
            Err(problem) => {
                // A frame directory names the file; the other formats name the stream.
                let path = match &self.decoder {
                    Decoder::Dir(d) => d.file_name(frame.index),
                    _ => self.name.clone(),
                };
                Err(VideoError::frame(&path, frame.index, problem))
            }
        }))
    }
}

impl std::fmt::Debug for VideoSource {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("VideoSource")
            .field("name", &self.name)
            .field("kind", &self.kind())
            .field("frame_rate", &self.frame_rate())
            .finish()
    }
}

/// The largest frame a decoder may produce, checked against the sizes an image's header
/// declares before any pixel is decoded.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct SizeCap {
    pub width_px: u32,
    pub height_px: u32,
}

impl SizeCap {
    /// The cap for every video file and frame-directory file: 4096x4096 (4K video fits). At
    /// that size an RGB8 frame takes 48 MiB, so a forged header cannot ask for gigabytes.
    pub const FILE: SizeCap = SizeCap {
        width_px: MAX_FILE_SIDE_PX,
        height_px: MAX_FILE_SIDE_PX,
    };

    /// Whether a `width` x `height` image fits.
    pub fn fits(&self, width: u64, height: u64) -> bool {
        width <= u64::from(self.width_px) && height <= u64::from(self.height_px)
    }

    /// The decoders' allocation budget for an image at the cap: 8 bytes per pixel (the
    /// widest layout the decoders produce, RGBA with 16-bit samples), at least 16 MiB.
    fn alloc_budget_bytes(&self) -> u64 {
        (u64::from(self.width_px) * u64::from(self.height_px) * 8).max(16 << 20)
    }
}

/// Largest frame side accepted from a file (frame directories, MJPEG, Y4M): see
/// [`SizeCap::FILE`]. The image loader of `vision` owns the number; every decoder uses it.
pub use crate::vision::image::MAX_FILE_SIDE_PX;

/// Decodes one still image (a frame-directory file or an MJPEG frame) held in memory.
///
/// The header is read first and its declared size checked against `cap`, so an oversize
/// image is refused before its pixels are decoded; the decoders also get the `image`
/// crate's allocation limit for an image at the cap.
fn decode_still(
    bytes: &[u8],
    hint: Option<image::ImageFormat>,
    cap: SizeCap,
) -> Result<RgbImage, FrameProblem> {
    use image::ImageDecoder;
    let decode_err = |e: image::ImageError| FrameProblem::Decode(e.to_string());
    let mut reader = image::ImageReader::new(std::io::Cursor::new(bytes));
    if let Some(format) = hint {
        reader.set_format(format);
    }
    let mut reader = reader
        .with_guessed_format()
        .map_err(|e| FrameProblem::Decode(e.to_string()))?;
    // First only the allocation budget, so the size check below can name both sizes; the
    // dimension limits follow once the declared size is known to fit.
    let mut limits = image::Limits::default();
    limits.max_alloc = Some(cap.alloc_budget_bytes());
    reader.limits(limits.clone());
    // A panic inside a third-party decoder on hostile bytes must not take the robot's
    // controller down: it becomes a decode error of this frame like any other.
    let decode = std::panic::AssertUnwindSafe(move || {
        let mut decoder = reader.into_decoder().map_err(decode_err)?;
        let (width, height) = decoder.dimensions();
        if !cap.fits(u64::from(width), u64::from(height)) {
            return Err(FrameProblem::TooLarge {
                width: width as usize,
                height: height as usize,
                max_width: cap.width_px as usize,
                max_height: cap.height_px as usize,
            });
        }
        let mut limits = limits;
        limits.max_image_width = Some(cap.width_px);
        limits.max_image_height = Some(cap.height_px);
        decoder.set_limits(limits).map_err(decode_err)?;
        let decoded = image::DynamicImage::from_decoder(decoder).map_err(decode_err)?;
        // `into_rgb8` expands grey to R = G = B and does not copy an image that already is
        // RGB8.
        let rgb = decoded.into_rgb8();
        let (w, h) = (rgb.width() as usize, rgb.height() as usize);
        RgbImage::new(w, h, rgb.into_raw()).map_err(|e| FrameProblem::Decode(e.to_string()))
    });
    std::panic::catch_unwind(decode)
        .unwrap_or_else(|_| Err(FrameProblem::Decode("decoder panicked on this data".into())))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A small grey PNG whose IHDR is patched to declare `w` x `h` (CRC fixed up).
    fn png_declaring(w: u32, h: u32) -> Vec<u8> {
        let mut png = Vec::new();
        let grey = vec![7u8; 32 * 32];
        image::codecs::png::PngEncoder::new(&mut png)
            .write_image(&grey, 32, 32, image::ExtendedColorType::L8)
            .unwrap();
        png[16..20].copy_from_slice(&w.to_be_bytes());
        png[20..24].copy_from_slice(&h.to_be_bytes());
        let crc = crc32fast::hash(&png[12..29]);
        png[29..33].copy_from_slice(&crc.to_be_bytes());
        png
    }

    /// A small grey JPEG whose SOF0 is patched to declare `w` x `h`.
    fn jpeg_declaring(w: u16, h: u16) -> Vec<u8> {
        let mut jpeg = Vec::new();
        let grey = vec![7u8; 32 * 32];
        image::codecs::jpeg::JpegEncoder::new_with_quality(&mut jpeg, 90)
            .encode(&grey, 32, 32, image::ExtendedColorType::L8)
            .unwrap();
        let sof = jpeg.windows(2).position(|m| m == [0xFF, 0xC0]).unwrap();
        jpeg[sof + 5..sof + 7].copy_from_slice(&h.to_be_bytes());
        jpeg[sof + 7..sof + 9].copy_from_slice(&w.to_be_bytes());
        jpeg
    }

    use image::ImageEncoder;

    #[test]
    fn an_image_declaring_more_than_the_cap_is_refused_before_decoding() {
        use image::ImageFormat::{Jpeg, Png};
        let too_large = |w, h| FrameProblem::TooLarge {
            width: w,
            height: h,
            max_width: 4096,
            max_height: 4096,
        };
        for (bytes, format) in [
            (png_declaring(16384, 16384), Png),
            (jpeg_declaring(16384, 16384), Jpeg),
        ] {
            let t0 = std::time::Instant::now();
            assert_eq!(
                decode_still(&bytes, Some(format), SizeCap::FILE),
                Err(too_large(16384, 16384))
            );
            assert!(
                t0.elapsed() < std::time::Duration::from_secs(1),
                "{:?}",
                t0.elapsed()
            );
        }
        // One side over is enough; the cap itself is accepted by the size check (the
        // patched data then fails to decode, which is a different problem).
        assert_eq!(
            decode_still(&png_declaring(32, 4097), Some(Png), SizeCap::FILE),
            Err(too_large(32, 4097))
        );
        assert!(matches!(
            decode_still(&png_declaring(4096, 32), Some(Png), SizeCap::FILE),
            Err(FrameProblem::Decode(_))
        ));
        // A camera's cap is its negotiated size.
        let cam = SizeCap {
            width_px: 320,
            height_px: 240,
        };
        let msg = decode_still(&jpeg_declaring(640, 480), Some(Jpeg), cam)
            .unwrap_err()
            .to_string();
        assert_eq!(msg, "size 640x480 exceeds the largest accepted 320x240");
        assert!(decode_still(&jpeg_declaring(32, 32), Some(Jpeg), cam).is_ok());
    }

    #[test]
    fn an_mjpeg_file_without_any_jpeg_is_one_empty_error_naming_it() {
        let dir = std::env::temp_dir().join(format!("odbot-video-empty-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        for (name, bytes) in [
            ("nothing.mjpeg", b"".to_vec()),
            ("text.mjpg", b"hello, no JPEG \xFF\xD8 here\n".to_vec()),
        ] {
            let path = dir.join(name);
            std::fs::write(&path, bytes).unwrap();
            let items: Vec<_> = open(&path).unwrap().collect();
            assert_eq!(items.len(), 1, "{items:?}");
            let err = items[0].as_ref().unwrap_err();
            assert!(matches!(err, VideoError::Empty { .. }));
            assert_eq!(err.frame_index(), None);
            assert_eq!(
                err.to_string(),
                format!("{}: no frame at all in this MJPEG input", path.display())
            );
        }
        // A Y4M stream with only its header.
        let y4m = b"YUV4MPEG2 W32 H32 F25:1 C444\n".to_vec();
        let items: Vec<_> = VideoSource::y4m(std::io::Cursor::new(y4m), "hdr.y4m")
            .unwrap()
            .collect();
        assert_eq!(items.len(), 1);
        assert_eq!(
            items[0].as_ref().unwrap_err().to_string(),
            "hdr.y4m: no frame at all in this Y4M input"
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn kind_follows_the_path() {
        assert_eq!(VideoKind::for_path(Path::new("-")), Some(VideoKind::Y4m));
        assert_eq!(
            VideoKind::for_path(Path::new("a/b.Y4M")),
            Some(VideoKind::Y4m)
        );
        assert_eq!(
            VideoKind::for_path(Path::new("cam.mjpg")),
            Some(VideoKind::Mjpeg)
        );
        assert_eq!(
            VideoKind::for_path(Path::new("cam.MJPEG")),
            Some(VideoKind::Mjpeg)
        );
        assert_eq!(VideoKind::for_path(Path::new("movie.mp4")), None);
        assert_eq!(
            VideoKind::for_path(Path::new(".")),
            Some(VideoKind::FrameDir)
        );
    }

    #[test]
    fn unknown_extension_is_a_clear_error() {
        let err = open("movie.mp4").unwrap_err();
        assert!(matches!(err, VideoError::UnknownKind { .. }));
        assert!(err.to_string().starts_with("movie.mp4: not a video input"));
    }

    #[test]
    fn missing_file_names_the_file() {
        let err = open("/nonexistent/odbot/x.y4m").unwrap_err();
        assert!(matches!(err, VideoError::Open { .. }));
        assert!(err.to_string().starts_with("/nonexistent/odbot/x.y4m: "));
    }

    #[test]
    fn pts_comes_from_the_frame_rate() {
        let rate = FrameRate::new(30000, 1001).unwrap();
        assert!((rate.fps() - 29.97).abs() < 0.01);
        assert!((rate.pts_ms(30) - 1001.0).abs() < 1e-9);
        assert_eq!(FrameRate::new(0, 0), None);
    }

    #[test]
    fn frame_error_message_names_file_and_frame() {
        let e = VideoError::frame(
            "video.y4m",
            17,
            FrameProblem::Truncated {
                got: 1000,
                expected: 115200,
            },
        );
        assert_eq!(
            e.to_string(),
            "video.y4m: frame 17: truncated (got 1000 of 115200 bytes)"
        );
        assert_eq!(e.frame_index(), Some(17));
    }
}

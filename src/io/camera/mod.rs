//! Camera backends: the V4L2 device, a recorded video file, and (in `io::sim`) the
//! simulator's renderer. Each is a [`FrameSource`] that the daemon's camera thread pulls
//! from; the thread stamps, paces and publishes the frames.

pub mod capture;
pub mod file;
pub mod v4l2;

use crate::vision::RgbImage;

/// One frame as a source delivered it.
#[derive(Clone, Debug)]
pub struct CapturedFrame {
    pub image: RgbImage,
    /// The bytes exactly as a device delivered them (V4L2 MJPG or YUYV, an MJPEG file's
    /// JPEG), for the recorder; `None` for sources whose decoded image is the original
    /// (lossless files, the simulator).
    pub raw: Option<RawFrame>,
}

/// A device buffer and its V4L2 fourcc.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct RawFrame {
    pub fourcc: [u8; 4],
    pub bytes: Vec<u8>,
    /// YUYV: bytes from one row's start to the next (0 = packed rows); unused for MJPG.
    pub stride: usize,
    /// YUYV: the YCbCr code range the driver reported.
    pub range: crate::video::y4m::ColorRange,
}

impl RawFrame {
    /// What the recorder keeps of it: MJPG bytes unchanged, YUYV samples, else nothing.
    pub fn delivered(&self) -> Delivered<'_> {
        match &self.fourcc {
            b"MJPG" | b"JPEG" => Delivered::Mjpeg(&self.bytes),
            b"YUYV" => Delivered::Yuyv {
                bytes: &self.bytes,
                stride: self.stride,
                range: self.range,
            },
            _ => Delivered::Decoded,
        }
    }
}

/// A frame as its source delivered it, as far as a recorder can keep it: MJPEG bytes, YUYV
/// samples, or only the decoded image (lossless sources: files, the simulator).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Delivered<'a> {
    Decoded,
    Mjpeg(&'a [u8]),
    Yuyv {
        bytes: &'a [u8],
        stride: usize,
        range: crate::video::y4m::ColorRange,
    },
}

impl<'a> Delivered<'a> {
    /// What a video input stored for a frame (`Frame::stored`).
    pub fn of_stored(stored: Option<&'a crate::video::Stored>) -> Self {
        match stored {
            None => Delivered::Decoded,
            Some(crate::video::Stored::Jpeg(b)) => Delivered::Mjpeg(b),
            Some(crate::video::Stored::Yuyv { bytes, range }) => Delivered::Yuyv {
                bytes,
                stride: 0,
                range: *range,
            },
        }
    }
}

/// Why a source produced no frame.
#[derive(Debug, thiserror::Error)]
pub enum CameraError {
    /// This frame is unusable (corrupt, truncated, wrong size); the next may be fine. The
    /// camera thread counts it, logs it and goes on.
    #[error("{source_name}: bad frame: {reason}")]
    BadFrame { source_name: String, reason: String },
    /// The source cannot deliver any more frames (device gone, file unreadable).
    #[error("{source_name}: {reason}")]
    Failed { source_name: String, reason: String },
}

/// A camera backend.
pub trait FrameSource: Send {
    /// For logs: backend and device or file.
    fn describe(&self) -> String;
    /// Blocks until the next frame; `Ok(None)` at the end of a recorded stream.
    fn next_frame(&mut self) -> Result<Option<CapturedFrame>, CameraError>;
    /// The rate the camera thread paces this source at, or `None` when the source paces
    /// itself (a device delivers frames at its own rate).
    fn pace_fps(&self) -> Option<f64>;
}

/// The V4L2 device as a [`FrameSource`] (the device paces itself).
pub struct V4l2Source {
    camera: v4l2::V4l2Camera,
    device: std::path::PathBuf,
}

impl V4l2Source {
    pub fn open(settings: &v4l2::V4l2Settings) -> Result<Self, v4l2::CameraError> {
        let camera = v4l2::V4l2Camera::open(settings)?;
        Ok(Self {
            camera,
            device: settings.device.clone(),
        })
    }
}

impl FrameSource for V4l2Source {
    fn describe(&self) -> String {
        format!("v4l2 {}", self.device.display())
    }

    fn next_frame(&mut self) -> Result<Option<CapturedFrame>, CameraError> {
        use v4l2::CameraError as E;
        match self.camera.capture() {
            Ok(f) => Ok(Some(CapturedFrame {
                image: f.image,
                raw: Some(RawFrame {
                    fourcc: f.fourcc,
                    bytes: f.raw,
                    stride: f.layout.stride as usize,
                    range: f.layout.range,
                }),
            })),
            Err(e @ (E::Corrupt { .. } | E::Frame { .. })) => Err(CameraError::BadFrame {
                source_name: self.describe(),
                reason: e.to_string(),
            }),
            Err(e) => {
                // A timeout or a failed dequeue restarts the stream at the next call; wait a
                // little so that a camera that is gone is retried, not spun on.
                std::thread::sleep(std::time::Duration::from_millis(100));
                Err(CameraError::BadFrame {
                    source_name: self.describe(),
                    reason: e.to_string(),
                })
            }
        }
    }

    fn pace_fps(&self) -> Option<f64> {
        None
    }
}

//! The recorded-file camera: a Y4M, MJPEG or frame-directory video (interfaces.md) played
//! at `camera.fps`, at the file's own rate, or as fast as it decodes. A corrupt frame is a
//! [`CameraError::BadFrame`] (counted, skipped), never the end of the run. An MJPEG file's
//! frames carry their stored JPEG bytes as a `MJPG` [`RawFrame`], and a 4:2:2 Y4M file's
//! their samples as `YUYV`, as a V4L2 camera's do, so `odbot record` keeps them unchanged.

use super::{CameraError, CapturedFrame, FrameSource, RawFrame};
use crate::config::Pace;
use crate::video::y4m::ColorRange;
use crate::video::{self, VideoError, VideoSource};
use std::path::{Path, PathBuf};

/// Frames of a recorded video.
pub struct FileCamera {
    path: PathBuf,
    video: VideoSource,
    fps: Option<f64>,
    loop_file: bool,
    /// Frames delivered since the last (re)start, to tell an empty file from an ended one.
    delivered: u64,
}

impl FileCamera {
    /// Opens `path`; `fps` 0 means the file's own rate (30 when it has none).
    pub fn open(path: &Path, fps: f64, pace: Pace, loop_file: bool) -> Result<Self, VideoError> {
        let video = video::open(path)?.keep_stored();
        let own = video.frame_rate().map(|r| r.fps()).filter(|f| *f > 0.0);
        let fps = match pace {
            Pace::Fast => None,
            Pace::Realtime if fps > 0.0 => Some(fps),
            Pace::Realtime => Some(own.unwrap_or(30.0)),
        };
        Ok(Self {
            path: path.to_path_buf(),
            video,
            fps,
            loop_file,
            delivered: 0,
        })
    }
}

impl FrameSource for FileCamera {
    fn describe(&self) -> String {
        format!("file {}", self.path.display())
    }

    fn next_frame(&mut self) -> Result<Option<CapturedFrame>, CameraError> {
        loop {
            match self.video.next() {
                Some(Ok(frame)) => {
                    self.delivered += 1;
                    return Ok(Some(CapturedFrame {
                        image: frame.image,
                        raw: frame.stored.map(|s| match s {
                            video::Stored::Jpeg(bytes) => RawFrame {
                                fourcc: *b"MJPG",
                                bytes,
                                stride: 0,
                                range: ColorRange::Limited,
                            },
                            video::Stored::Yuyv { bytes, range } => RawFrame {
                                fourcc: *b"YUYV",
                                bytes,
                                stride: 0,
                                range,
                            },
                        }),
                    }));
                }
                Some(Err(e)) if e.frame_index().is_some() => {
                    return Err(CameraError::BadFrame {
                        source_name: self.describe(),
                        reason: e.to_string(),
                    })
                }
                Some(Err(e)) => {
                    return Err(CameraError::Failed {
                        source_name: self.describe(),
                        reason: e.to_string(),
                    })
                }
                None if self.loop_file && self.delivered > 0 => {
                    self.video = video::open(&self.path)
                        .map(|v| v.keep_stored())
                        .map_err(|e| CameraError::Failed {
                            source_name: self.describe(),
                            reason: e.to_string(),
                        })?;
                    self.delivered = 0;
                }
                None => return Ok(None),
            }
        }
    }

    fn pace_fps(&self) -> Option<f64> {
        self.fps
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::vision::RgbImage;

    fn write_frames(dir: &Path, n: usize) {
        for i in 0..n {
            let img = RgbImage::from_fn(64, 48, |x, y| [(x * 3) as u8, (y * 5) as u8, i as u8]);
            img.save_png(&dir.join(format!("frame_{i}.png")))
                .expect("png");
        }
    }

    #[test]
    fn a_frame_directory_plays_in_order_then_ends_or_loops() {
        let dir = std::env::temp_dir().join(format!("odbot-filecam-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).expect("dir");
        write_frames(&dir, 3);
        let mut cam = FileCamera::open(&dir, 10.0, Pace::Realtime, false).expect("open");
        assert_eq!(cam.pace_fps(), Some(10.0));
        for i in 0..3u8 {
            let f = cam.next_frame().expect("frame").expect("not the end");
            assert_eq!(f.image.pixel(0, 0)[2], i);
        }
        assert!(cam.next_frame().expect("end").is_none());
        let mut cam = FileCamera::open(&dir, 0.0, Pace::Fast, true).expect("open");
        assert_eq!(cam.pace_fps(), None);
        let blues: Vec<u8> = (0..7)
            .map(|_| {
                cam.next_frame()
                    .expect("f")
                    .expect("loops")
                    .image
                    .pixel(0, 0)[2]
            })
            .collect();
        assert_eq!(blues, [0, 1, 2, 0, 1, 2, 0]);
        // A corrupt frame is a bad frame, and the next one still plays.
        std::fs::write(dir.join("frame_1.png"), b"not a png").expect("corrupt");
        let mut cam = FileCamera::open(&dir, 0.0, Pace::Fast, false).expect("open");
        assert!(cam.next_frame().expect("f0").is_some());
        assert!(matches!(
            cam.next_frame(),
            Err(CameraError::BadFrame { .. })
        ));
        assert!(cam.next_frame().expect("f2").is_some());
        let _ = std::fs::remove_dir_all(&dir);
    }
}

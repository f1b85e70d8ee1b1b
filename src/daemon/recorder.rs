//! Recording a hardware-in-the-loop fixture's video and configuration (the format and the
//! writer of its text files are [`super::fixture`]'s). One recorder for both: `odbot record`, which feeds it from the live
//! daemon's taps, and `odbot replay --record`, which feeds it what a replay consumed, so a
//! fixture recorded from a replay has exactly the layout and encoding of a live recording.
//!
//! - Video: a frame that comes with MJPEG bytes (a V4L2 MJPG buffer, an MJPEG file's JPEG)
//!   is appended to `video.mjpeg` unchanged; a YUYV frame (a V4L2 YUYV buffer, a 4:2:2 Y4M
//!   file's frame) goes to `video.y4m` as 4:2:2 with the driver's range: the same samples,
//!   repacked into planes, which the Y4M reader turns into the very pixels the camera
//!   thread's YUYV conversion gave (`io::camera::v4l2`). Any other frame is written
//!   losslessly as PNG in `frames/` (the simulator, lossless files: the decoded image is the
//!   original). `frames.csv` lists each written frame's sequence number and arrival time.
//! - `gps.log`: `<t_ms>\t<line>` for every NMEA line the control loop took.
//! - `commands.jsonl`: every operator input, re-encoded as the MQTT message that carries it.
//! - `fixture.toml` from the meta and the configuration as replay should run it.

use super::fixture::{err, RecordError};
use crate::config::{CameraBackend, Config, GpsBackend, MotorBackend, Waypoint};
use crate::control::LocalFrame;
use crate::io::camera::Delivered;
use crate::video::frames_dir::FrameDirWriter;
use crate::video::y4m::{yuyv_to_planes, Chroma, ColorRange, Y4mHeader};
use crate::vision::RgbImage;
use std::io::Write;
use std::path::{Path, PathBuf};

enum VideoOut {
    None,
    Pngs(FrameDirWriter),
    Mjpeg(std::io::BufWriter<std::fs::File>),
    /// 4:2:2 of the first frame's size and range.
    Y4m {
        file: std::io::BufWriter<std::fs::File>,
        width: usize,
        height: usize,
        range: ColorRange,
    },
}

impl VideoOut {
    fn name(&self) -> &'static str {
        match self {
            VideoOut::Mjpeg(_) => "video.mjpeg",
            VideoOut::Y4m { .. } => "video.y4m",
            VideoOut::Pngs(_) | VideoOut::None => "frames",
        }
    }
}

/// Writes a fixture's video as frames come; the first frame decides the format.
pub struct VideoRecorder {
    out: PathBuf,
    video: VideoOut,
    rows: Vec<(u64, u64)>,
}

/// What a [`VideoRecorder`] wrote.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct RecordedVideo {
    /// The video's name in the fixture (`frames` or `video.mjpeg`).
    pub name: String,
    /// `(sequence number, arrival ms)` of each frame written.
    pub rows: Vec<(u64, u64)>,
}

impl VideoRecorder {
    pub fn new(out: &Path) -> Self {
        Self {
            out: out.to_path_buf(),
            video: VideoOut::None,
            rows: Vec::new(),
        }
    }

    /// Appends one frame as its source delivered it (`image` is its decoded picture).
    pub fn push(
        &mut self,
        seq: u64,
        t_ms: u64,
        image: &RgbImage,
        delivered: Delivered,
    ) -> Result<(), RecordError> {
        if let VideoOut::None = self.video {
            self.video = self.open(image, delivered)?;
        }
        // Paths for messages are made only on an error (this runs for every frame).
        let name = self.video.name();
        let out = &self.out;
        let at = |why: String| err(&out.join(name), why);
        let switched = || {
            at(format!(
                "frame {seq}: the camera switched to another format or size"
            ))
        };
        match (&mut self.video, delivered) {
            (VideoOut::Mjpeg(file), Delivered::Mjpeg(bytes)) => {
                file.write_all(bytes).map_err(|e| at(e.to_string()))?
            }
            (
                VideoOut::Y4m {
                    file,
                    width,
                    height,
                    range,
                },
                Delivered::Yuyv {
                    bytes,
                    stride,
                    range: r,
                },
            ) => {
                if (image.width(), image.height(), r) != (*width, *height, *range) {
                    return Err(switched());
                }
                let planes = yuyv_to_planes(bytes, *width, *height, stride)
                    .ok_or_else(|| at(format!("frame {seq}: a short or odd-width YUYV buffer")))?;
                file.write_all(b"FRAME\n")
                    .and_then(|()| file.write_all(&planes))
                    .map_err(|e| at(e.to_string()))?
            }
            (VideoOut::Pngs(pngs), Delivered::Decoded) => {
                pngs.write_frame(image).map_err(|e| at(e.to_string()))?;
            }
            (VideoOut::None, _) => return Err(err(out, "no video writer")),
            _ => return Err(switched()),
        }
        self.rows.push((seq, t_ms));
        Ok(())
    }

    /// The video file (or directory) the first frame's format asks for.
    fn open(&self, image: &RgbImage, delivered: Delivered) -> Result<VideoOut, RecordError> {
        let create = |name: &str| {
            let path = self.out.join(name);
            std::fs::File::create(&path)
                .map(std::io::BufWriter::new)
                .map_err(|e| err(&path, e))
        };
        Ok(match delivered {
            Delivered::Mjpeg(_) => VideoOut::Mjpeg(create("video.mjpeg")?),
            Delivered::Yuyv { range, .. } => {
                let mut file = create("video.y4m")?;
                let header = Y4mHeader {
                    width: image.width(),
                    height: image.height(),
                    chroma: Chroma::C422,
                    range,
                    frame_rate: None,
                };
                file.write_all(header.to_line().as_bytes())
                    .map_err(|e| err(&self.out.join("video.y4m"), e))?;
                VideoOut::Y4m {
                    file,
                    width: image.width(),
                    height: image.height(),
                    range,
                }
            }
            Delivered::Decoded => {
                let dir = self.out.join("frames");
                VideoOut::Pngs(FrameDirWriter::create(&dir).map_err(|e| err(&dir, e))?)
            }
        })
    }

    /// The video's name in the fixture once the first frame has chosen it.
    pub fn name(&self) -> Option<&'static str> {
        (!matches!(self.video, VideoOut::None)).then(|| self.video.name())
    }

    /// Hands the buffered video to the kernel (PNG frames are written whole as they come).
    pub fn flush(&mut self) -> Result<(), RecordError> {
        let name = self.video.name();
        match &mut self.video {
            VideoOut::Mjpeg(file) | VideoOut::Y4m { file, .. } => {
                file.flush().map_err(|e| err(&self.out.join(name), e))
            }
            VideoOut::Pngs(_) | VideoOut::None => Ok(()),
        }
    }

    /// Flushes the video and syncs it to disk; the name and rows for `frames.csv` and
    /// `fixture.toml`.
    pub fn finish(mut self) -> Result<RecordedVideo, RecordError> {
        self.flush()?;
        let name = self.video.name();
        let path = self.out.join(name);
        match &self.video {
            VideoOut::Mjpeg(file) | VideoOut::Y4m { file, .. } => {
                file.get_ref().sync_all().map_err(|e| err(&path, e))?
            }
            VideoOut::Pngs(_) => super::journal::sync_dir(&path)?,
            VideoOut::None => {}
        }
        Ok(RecordedVideo {
            name: name.into(),
            rows: self.rows,
        })
    }
}

/// The configuration a fixture stores: the recording's, with the mission resolved (origin
/// and waypoints, so replay needs no simulator) and the sources replay stands for (the
/// recorded video and NMEA, the mock motor, no MQTT, no decision log).
pub fn fixture_config(
    cfg: &Config,
    frame: &LocalFrame,
    waypoints: Vec<Waypoint>,
    video_name: &str,
) -> Config {
    let mut c = cfg.clone();
    c.mission.origin_lat = frame.origin().lat_deg;
    c.mission.origin_lon = frame.origin().lon_deg;
    c.mission.waypoints = waypoints;
    c.camera.backend = CameraBackend::File;
    c.camera.path = PathBuf::from(video_name);
    c.gps.backend = GpsBackend::File;
    c.gps.path = PathBuf::from("gps.log");
    c.motor.backend = MotorBackend::Mock;
    c.motor.path = PathBuf::new();
    c.log.decision_log = PathBuf::new();
    c.mqtt.enabled = false;
    c
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::video::mjpeg::tests::{encode_jpeg, test_image};

    /// A different picture for each `i`, all of one size (a video's frames must match).
    fn picture(i: usize) -> RgbImage {
        RgbImage::from_fn(48, 40, |x, y| {
            [(x * 5) as u8, (y * 6) as u8, (i * 70) as u8]
        })
    }

    fn temp(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("odbot-rec-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).expect("temp dir");
        d
    }

    #[test]
    fn mjpeg_frames_are_appended_byte_for_byte_and_read_back() {
        let out = temp("mjpeg");
        let jpegs: Vec<Vec<u8>> = (0..3).map(|i| encode_jpeg(&picture(i))).collect();
        assert!(jpegs[0] != jpegs[1]);
        let mut rec = VideoRecorder::new(&out);
        for (i, j) in jpegs.iter().enumerate() {
            rec.push(i as u64, 100 * i as u64, &picture(i), Delivered::Mjpeg(j))
                .expect("push");
        }
        let v = rec.finish().expect("finish");
        assert_eq!(v.name, "video.mjpeg");
        assert_eq!(v.rows, vec![(0, 0), (1, 100), (2, 200)]);
        let bytes = std::fs::read(out.join("video.mjpeg")).expect("read");
        assert_eq!(bytes, jpegs.concat());
        // And the MJPEG reader hands back the very same bytes per frame.
        let back: Vec<Vec<u8>> = crate::video::open(out.join("video.mjpeg"))
            .expect("open")
            .keep_stored()
            .map(|f| match f.expect("frame").stored {
                Some(crate::video::Stored::Jpeg(b)) => b,
                other => panic!("not kept as JPEG: {other:?}"),
            })
            .collect();
        assert_eq!(back, jpegs);
        let _ = std::fs::remove_dir_all(&out);
    }

    /// YUYV rows of `img` (BT.601 limited range, chroma of each pixel pair's left pixel)
    /// with `pad` bytes after each row, as a driver with a larger `bytesperline` delivers.
    fn yuyv_of(img: &RgbImage, pad: usize) -> Vec<u8> {
        use crate::video::y4m::rgb_to_ycbcr_limited;
        let mut out = Vec::new();
        for y in 0..img.height() {
            for x in (0..img.width()).step_by(2) {
                let [y0, cb, cr] = rgb_to_ycbcr_limited(img.pixel(x, y));
                let [y1, _, _] = rgb_to_ycbcr_limited(img.pixel(x + 1, y));
                out.extend_from_slice(&[y0, cb, y1, cr]);
            }
            out.extend(std::iter::repeat_n(7u8, pad));
        }
        out
    }

    #[test]
    fn yuyv_frames_become_a_y4m_422_that_decodes_to_the_cameras_pixels() {
        use crate::io::camera::v4l2::{FrameConverter, FrameLayout, PixelFormat};
        let out = temp("yuyv");
        let (w, h, pad) = (48usize, 40usize, 16usize);
        let layout = FrameLayout {
            format: PixelFormat::Yuyv,
            width: w as u32,
            height: h as u32,
            stride: (2 * w + pad) as u32,
            range: ColorRange::Limited,
        };
        let mut camera = FrameConverter::new(layout).expect("layout");
        let mut rec = VideoRecorder::new(&out);
        let mut seen = Vec::new();
        for i in 0..3 {
            let bytes = yuyv_of(&picture(i), pad);
            let image = camera.convert(&bytes).expect("camera conversion");
            let delivered = Delivered::Yuyv {
                bytes: &bytes,
                stride: 2 * w + pad,
                range: ColorRange::Limited,
            };
            rec.push(i as u64, 40 * i as u64, &image, delivered)
                .expect("push");
            let packed: Vec<u8> = bytes
                .chunks(2 * w + pad)
                .flat_map(|r| r[..2 * w].to_vec())
                .collect();
            seen.push((image, packed));
        }
        assert_eq!(rec.finish().expect("finish").name, "video.y4m");
        let back: Vec<(RgbImage, Vec<u8>)> = crate::video::open(out.join("video.y4m"))
            .expect("open")
            .keep_stored()
            .map(|f| {
                let f = f.expect("frame");
                match f.stored {
                    Some(crate::video::Stored::Yuyv { bytes, range }) => {
                        assert_eq!(range, ColorRange::Limited);
                        (f.image, bytes)
                    }
                    other => panic!("not kept as YUYV: {other:?}"),
                }
            })
            .collect();
        assert!(
            back == seen,
            "the recording decodes to the camera's pixels and samples"
        );
        let _ = std::fs::remove_dir_all(&out);
    }

    #[test]
    fn a_camera_that_switches_format_is_an_error_not_a_mixed_video() {
        let out = temp("switch");
        let img = test_image(48, 40);
        let mut rec = VideoRecorder::new(&out);
        rec.push(0, 0, &img, Delivered::Decoded).expect("png");
        let e = rec
            .push(1, 10, &img, Delivered::Mjpeg(&encode_jpeg(&img)))
            .expect_err("switch");
        assert!(e.to_string().contains("frame 1"), "{e}");
        let v = rec.finish().expect("finish");
        assert_eq!((v.name.as_str(), v.rows.len()), ("frames", 1));
        let _ = std::fs::remove_dir_all(&out);
    }
}

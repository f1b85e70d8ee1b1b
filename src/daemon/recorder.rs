//! Writing a hardware-in-the-loop fixture (interfaces.md, "Fixtures"; the layout `replay`
//! reads). One writer for both recorders: `odbot record`, which feeds it from the live
//! daemon's taps, and `odbot replay --record`, which feeds it what a replay consumed, so a
//! fixture recorded from a replay has exactly the layout and encoding of a live recording.
//!
//! - Video: a frame that comes with MJPEG bytes (a V4L2 MJPG buffer, an MJPEG file's JPEG)
//!   is appended to `video.mjpeg` unchanged; any other frame is written losslessly as PNG in
//!   `frames/` (the simulator, lossless files, YUYV devices: the decoded image is the
//!   original). `frames.csv` lists each written frame's sequence number and arrival time.
//! - `gps.log`: `<t_ms>\t<line>` for every NMEA line the control loop took.
//! - `commands.jsonl`: every operator input, re-encoded as the MQTT message that carries it.
//! - `fixture.toml` from the meta and the configuration as replay should run it.

use super::replay::{self, FixtureMeta};
use super::RemoteInput;
use crate::config::{CameraBackend, Config, GpsBackend, MotorBackend, Waypoint};
use crate::control::{Command, LocalFrame};
use crate::video::frames_dir::FrameDirWriter;
use crate::vision::RgbImage;
use std::io::Write;
use std::path::{Path, PathBuf};

/// Why a fixture could not be written (the path and the reason).
#[derive(Debug, thiserror::Error)]
#[error("{}: {why}", .path.display())]
pub struct RecordError {
    pub path: PathBuf,
    pub why: String,
}

fn err(path: &Path, why: impl std::fmt::Display) -> RecordError {
    RecordError {
        path: path.to_path_buf(),
        why: why.to_string(),
    }
}

/// Removes what an earlier recording left in `out` (only the fixture's own files).
pub fn clear_fixture(out: &Path) -> Result<(), RecordError> {
    std::fs::create_dir_all(out).map_err(|e| err(out, e))?;
    for d in ["frames", "expected"] {
        let p = out.join(d);
        if p.exists() {
            std::fs::remove_dir_all(&p).map_err(|e| err(&p, e))?;
        }
    }
    for f in [
        "frames.csv",
        "gps.log",
        "commands.jsonl",
        "fixture.toml",
        "video.mjpeg",
        "video.y4m",
    ] {
        let p = out.join(f);
        if p.exists() {
            std::fs::remove_file(&p).map_err(|e| err(&p, e))?;
        }
    }
    Ok(())
}

enum VideoOut {
    None,
    Pngs(FrameDirWriter),
    Mjpeg(std::io::BufWriter<std::fs::File>),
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

    /// Appends one frame: `mjpeg` = its JPEG bytes as delivered, if it came as MJPEG.
    pub fn push(
        &mut self,
        seq: u64,
        t_ms: u64,
        image: &RgbImage,
        mjpeg: Option<&[u8]>,
    ) -> Result<(), RecordError> {
        if let VideoOut::None = self.video {
            self.video = match mjpeg {
                Some(_) => {
                    let path = self.out.join("video.mjpeg");
                    let file = std::fs::File::create(&path).map_err(|e| err(&path, e))?;
                    VideoOut::Mjpeg(std::io::BufWriter::new(file))
                }
                None => {
                    let dir = self.out.join("frames");
                    VideoOut::Pngs(FrameDirWriter::create(&dir).map_err(|e| err(&dir, e))?)
                }
            };
        }
        match (&mut self.video, mjpeg) {
            (VideoOut::Mjpeg(file), Some(bytes)) => file
                .write_all(bytes)
                .map_err(|e| err(&self.out.join("video.mjpeg"), e))?,
            (VideoOut::Pngs(pngs), None) => {
                pngs.write_frame(image)
                    .map_err(|e| err(&self.out.join("frames"), e))?;
            }
            (VideoOut::Mjpeg(_), None) | (VideoOut::Pngs(_), Some(_)) => {
                return Err(err(
                    &self.out,
                    format!("frame {seq}: the camera switched between MJPEG and another format"),
                ))
            }
            (VideoOut::None, _) => return Err(err(&self.out, "no video writer")),
        }
        self.rows.push((seq, t_ms));
        Ok(())
    }

    /// Flushes the video; the name and rows for `frames.csv` and `fixture.toml`.
    pub fn finish(self) -> Result<RecordedVideo, RecordError> {
        let name = match self.video {
            VideoOut::Mjpeg(mut file) => {
                file.flush()
                    .map_err(|e| err(&self.out.join("video.mjpeg"), e))?;
                "video.mjpeg"
            }
            VideoOut::Pngs(_) | VideoOut::None => "frames",
        };
        Ok(RecordedVideo {
            name: name.into(),
            rows: self.rows,
        })
    }
}

/// The MQTT message that carries an operator input (the inverse of the decoder).
pub fn encode_input(t_ms: u64, input: &RemoteInput, frame: &LocalFrame) -> serde_json::Value {
    use serde_json::json;
    let (topic, payload) = match input {
        RemoteInput::LinkUp => ("link", json!("up")),
        RemoteInput::LinkDown => ("link", json!("down")),
        RemoteInput::Command(c) => match c {
            Command::EstopEngage => ("cmd/estop", json!("engage")),
            Command::EstopRelease => ("cmd/estop", json!("release")),
            Command::SetMode(m) => ("cmd/mode", json!(m.name())),
            Command::Drive {
                speed_mps,
                steer_deg,
                ttl_ms,
            } => {
                let mut o = json!({"speed_mps": speed_mps, "steer_deg": steer_deg});
                if let (Some(t), Some(map)) = (ttl_ms, o.as_object_mut()) {
                    map.insert("ttl_ms".into(), json!(t));
                }
                ("cmd/drive", o)
            }
            Command::Waypoints(w) => (
                "cmd/waypoints",
                serde_json::Value::Array(
                    w.iter()
                        .map(|p| {
                            let ll = frame.to_latlon(*p);
                            json!({"lat": ll.lat_deg, "lon": ll.lon_deg})
                        })
                        .collect(),
                ),
            ),
        },
    };
    json!({"t_ms": t_ms, "topic": topic, "payload": payload})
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

/// Everything of a fixture but its video (already written) and its golden trace.
pub struct FixtureText<'a> {
    pub video: &'a RecordedVideo,
    /// `(arrival ms, line)` of each NMEA line.
    pub gps: &'a [(u64, String)],
    /// `(arrival ms, input)` of each operator input.
    pub inputs: &'a [(u64, RemoteInput)],
    pub frame: &'a LocalFrame,
    pub meta: &'a FixtureMeta,
    /// As [`fixture_config`] makes it.
    pub config: &'a Config,
}

/// Writes `frames.csv`, `gps.log`, `commands.jsonl` (when there are inputs) and
/// `fixture.toml` into `out`.
pub fn write_fixture(out: &Path, f: &FixtureText) -> Result<(), RecordError> {
    let mut csv = String::from("frame,t_ms\n");
    for (seq, t) in &f.video.rows {
        csv.push_str(&format!("{seq},{t}\n"));
    }
    let mut gps = String::new();
    for (t, line) in f.gps {
        gps.push_str(&format!("{t}\t{line}\n"));
    }
    let mut commands = String::new();
    for (t, input) in f.inputs {
        commands.push_str(&encode_input(*t, input, f.frame).to_string());
        commands.push('\n');
    }
    let toml =
        replay::fixture_toml(f.meta, f.config).map_err(|e| err(&out.join("fixture.toml"), e))?;
    let write = |name: &str, text: &str| {
        let p = out.join(name);
        std::fs::write(&p, text).map_err(|e| err(&p, e))
    };
    write("frames.csv", &csv)?;
    write("gps.log", &gps)?;
    if !commands.is_empty() {
        write("commands.jsonl", &commands)?;
    }
    write("fixture.toml", &toml)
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
            rec.push(i as u64, 100 * i as u64, &picture(i), Some(j))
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
            .keep_jpeg()
            .map(|f| f.expect("frame").jpeg.expect("kept"))
            .collect();
        assert_eq!(back, jpegs);
        let _ = std::fs::remove_dir_all(&out);
    }

    #[test]
    fn a_camera_that_switches_format_is_an_error_not_a_mixed_video() {
        let out = temp("switch");
        let img = test_image(48, 40);
        let mut rec = VideoRecorder::new(&out);
        rec.push(0, 0, &img, None).expect("png");
        let e = rec
            .push(1, 10, &img, Some(&encode_jpeg(&img)))
            .expect_err("switch");
        assert!(e.to_string().contains("frame 1"), "{e}");
        let v = rec.finish().expect("finish");
        assert_eq!((v.name.as_str(), v.rows.len()), ("frames", 1));
        let _ = std::fs::remove_dir_all(&out);
    }
}

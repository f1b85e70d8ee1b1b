//! Deterministic replay of a hardware-in-the-loop fixture (`odbot replay`, and the last step
//! of `odbot record`, which writes the golden trace by replaying what it recorded).
//!
//! A fixture ([`super::fixture`] owns the format and reads it) is fed through the same
//! [`Core`] and the same [`Perception`] stage `odbot run` uses, and the traces are compared. The CLI (`cli::replay`, `cli::record`) owns arguments and output.
//!
//! Equivalence with the live loop (`daemon::run`). Both hand every input to the same
//! [`Core::on_input`], whose [`Wake`](crate::control::core::Wake) says whether to tick now, so replay
//! is a merge of the fixture's timestamped inputs with the tick schedule. The live control
//! loop ticks the core (1) at `control.rate_hz` from its start and (2) at once after each
//! perception result and each operator input; NMEA lines update the fix without a tick.
//! Replay does the same on a virtual clock: periodic ticks at `start_ms + round(k * 1000 / rate_hz)`, a tick at the frame's
//! arrival time after its result (perception runs synchronously with latency 0, so the result
//! is "at" the frame's time and the perception deadline never trips; a live robot adds its
//! real latency), a tick at a command's time after it. Inputs at the same millisecond are
//! taken in the live loop's `biased` select order: commands, then perception results, then
//! NMEA lines, each in file order, and a periodic tick due at that millisecond comes after
//! them. Unlike the live perception thread, which skips frames when it falls behind the
//! camera, replay processes every recorded frame; a corrupt frame is counted and skipped as
//! the camera thread does (no result, no tick), and so is a command the MQTT decoder refuses
//! (the live link answers it and the loop never sees it). What differs on purpose: the live
//! loop passes the motor link's state and the motor controller's faults before every tick,
//! replay has no motor (its link counts as up, no fault ever stands); the live loop ticks on a
//! stale perception result too (an older frame arriving late), which replay, taking frames in
//! order, never produces. The live loop ends at mission completion when
//! `mission.exit_on_complete` is set: so does replay, otherwise at `end_ms`.
//!
//! Comparison: discrete fields (`t_ms`, `frame`, `mode`, `avoiding`, `waypoint_index`,
//! `stop_reason`, and whether a float is present) exactly; floats within one unit of the
//! rounding the trace applies (presence 1e-4, speed 1e-3 m/s, steer 0.01 deg, lat/lon 1e-8
//! deg, heading 0.01 deg), so that a last-digit flip from another CPU's floating point does
//! not fail a fixture while any real change of decision does.

use super::fixture::{CommandRow, Fixture, FrameRow, ReplayError};
use super::recorder::VideoRecorder;
use super::{core_settings, load_perception, DaemonError, RemoteInput};
use crate::config::Config;
use crate::control::core::{Core, Input, Taken};
use crate::control::position::LineOutcome;
use crate::control::trace::TraceRecord;
use crate::control::{Enu, LatLon, LocalFrame, Perceived};
use crate::io::camera::Delivered;
use crate::io::remote::command::{decode, DecodeContext};
use crate::perception::ahead::DescribeAhead;
use crate::perception::pipeline::Perception;
use crate::video::{Frame, FrameProblem, VideoError};
use std::path::Path;

/// Counts of one replay.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct ReplayCounts {
    pub ticks: u64,
    pub frames: u64,
    /// Corrupt frames, counted and skipped as the camera thread does.
    pub bad_frames: u64,
    pub perception_errors: u64,
    pub nmea_lines: u64,
    pub nmea_rejected: u64,
    pub commands: u64,
    /// Commands the MQTT decoder refused (the live link answers them with command_rejected;
    /// they never reach the core).
    pub commands_rejected: u64,
}

/// What a replay produced.
#[derive(Clone, Debug)]
pub struct Replayed {
    pub trace: Vec<TraceRecord>,
    pub counts: ReplayCounts,
    pub mission_complete: bool,
}

/// The mission frame of a fixture: its configured origin.
pub fn mission_frame(cfg: &Config) -> LocalFrame {
    LocalFrame::new(LatLon::new(cfg.mission.origin_lat, cfg.mission.origin_lon))
}

/// What the MQTT link would decode commands with, for this configuration.
pub fn decode_context(cfg: &Config, frame: LocalFrame) -> DecodeContext {
    let mut ctx = DecodeContext::new(frame, cfg.limits);
    ctx.default_ttl_ms = cfg.mqtt.manual_ttl_ms;
    ctx.release_on_own_topic = cfg.mqtt.release_on_own_topic;
    ctx
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
enum Kind {
    // The order of the live loop's biased select at one millisecond.
    Command,
    Frame,
    Nmea,
}

/// What a replay consumed, in the order and with the times it took them: the material of a
/// fixture recorded from the replay (`odbot replay --record`, written by `daemon::recorder`).
/// A corrupt frame is not recorded (the live recorder never sees one: the camera thread
/// drops it), so the re-recorded fixture replays to the same trace.
pub struct Consumed {
    pub video: VideoRecorder,
    /// `(arrival ms, line)` of every NMEA line.
    pub gps: Vec<(u64, String)>,
    /// `(arrival ms, input)` of every operator input the decoder accepted.
    pub inputs: Vec<(u64, RemoteInput)>,
}

impl Consumed {
    /// Writes the video into `out` (an empty or cleared fixture directory).
    pub fn new(out: &Path) -> Self {
        Self {
            video: VideoRecorder::new(out),
            gps: Vec::new(),
            inputs: Vec::new(),
        }
    }
}

/// Runs the fixture through the control core on the virtual clock.
pub fn replay(fx: &Fixture) -> Result<Replayed, ReplayError> {
    replay_recording(fx, None)
}

/// [`replay`], handing every input it takes to `record` as well.
pub fn replay_recording(
    fx: &Fixture,
    mut record: Option<&mut Consumed>,
) -> Result<Replayed, ReplayError> {
    let cfg = &fx.config;
    let setup = |e: DaemonError| ReplayError::Setup(e.to_string());
    let mut perception = load_perception(cfg).map_err(setup)?;
    if cfg.avoidance.policy.needs_sides() {
        // As the live perception thread does: the policy reads the left and right halves.
        perception.enable_sides();
    }
    let frame = mission_frame(cfg);
    let waypoints: Vec<Enu> = cfg
        .mission
        .waypoints
        .iter()
        .map(|w| frame.to_enu(w.latlon()))
        .collect();
    let ctx = decode_context(cfg, frame);
    let mut core = Core::new(core_settings(cfg, frame, waypoints));
    // No motor in the loop: its link counts as up, so arming depends on the recorded inputs.
    core.on_motor_link(crate::control::arming::MotorLink::UP);
    let video_path = fx.video_path();
    let mut video = crate::video::open(&video_path)
        .map_err(|e| ReplayError::at(&video_path, None, e.to_string()))?;
    if record.is_some() {
        video = video.keep_stored();
    }
    let frames_csv = fx.dir.join("frames.csv");

    let mut inputs: Vec<(u64, Kind, usize)> =
        Vec::with_capacity(fx.frames.len() + fx.gps.len() + fx.commands.len());
    inputs.extend(
        fx.commands
            .iter()
            .enumerate()
            .map(|(i, c)| (c.t_ms, Kind::Command, i)),
    );
    inputs.extend(
        fx.frames
            .iter()
            .enumerate()
            .map(|(i, f)| (f.t_ms, Kind::Frame, i)),
    );
    inputs.extend(
        fx.gps
            .iter()
            .enumerate()
            .map(|(i, g)| (g.t_ms, Kind::Nmea, i)),
    );
    inputs.sort(); // by time, then select order, then file order

    let mut schedule = TickSchedule::new(fx.meta.start_ms, cfg.control.rate_hz);
    let end_ms = fx.meta.end_ms;
    let exit_on_complete = cfg.mission.exit_on_complete;
    let mut out = Replayed {
        trace: Vec::new(),
        counts: ReplayCounts::default(),
        mission_complete: false,
    };
    // One tick; `true` when it ends the replay (mission complete with `exit_on_complete`).
    let tick = |core: &mut Core, at: u64, out: &mut Replayed| {
        out.counts.ticks += 1;
        let r = core.tick(at);
        out.trace.push(r.trace);
        out.mission_complete = r.mission_complete && exit_on_complete;
        out.mission_complete
    };
    let mut frames = Frames {
        video: DescribeAhead::new(
            crate::video::ahead::DecodeAhead::new(video, 2),
            |f: &Frame| &f.image,
            &perception,
            crate::perception::ahead::default_workers(),
        ),
        video_path: &video_path,
        frames_csv: &frames_csv,
        perception: &mut perception,
        taken: 0,
    };
    'inputs: for (t_ms, kind, i) in inputs {
        if t_ms > end_ms {
            break;
        }
        // Periodic ticks due strictly before this input (at the same ms the input goes first).
        while let Some(at) = schedule.next_before(t_ms) {
            if tick(&mut core, at, &mut out) {
                break 'inputs;
            }
        }
        // The shell's part (decoding, the video, perception, the recorder, the counts) turns
        // a row into the core's input; a row that yields none (a command the MQTT decoder
        // refuses, a corrupt frame, a failed perception) does not reach the core and does not
        // tick, as such an input never reaches the live loop.
        let input = match kind {
            Kind::Nmea => {
                let g = &fx.gps[i];
                out.counts.nmea_lines += 1;
                if let Some(r) = record.as_deref_mut() {
                    r.gps.push((g.t_ms, g.line.clone()));
                }
                Some(Input::Nmea(&g.line))
            }
            Kind::Command => {
                let c = &fx.commands[i];
                out.counts.commands += 1;
                match command_input(c, &ctx) {
                    Ok(input) => {
                        if let Some(r) = record.as_deref_mut() {
                            r.inputs.push((c.t_ms, input.clone()));
                        }
                        Some(Input::Remote(input))
                    }
                    Err(why) => {
                        // The live link answers it with command_rejected; the loop never sees it.
                        out.counts.commands_rejected += 1;
                        tracing::info!(line = c.line, topic = %c.topic, %why, "replay: command rejected");
                        None
                    }
                }
            }
            Kind::Frame => frames
                .perceive(fx.frames[i], &mut out.counts, record.as_deref_mut())?
                .map(Input::Perceived),
        };
        let Some(input) = input else { continue };
        let wake = core.on_input(t_ms, input);
        if let Taken::Nmea(LineOutcome::Rejected(_)) = wake.taken {
            out.counts.nmea_rejected += 1;
        }
        if wake.tick_now && tick(&mut core, t_ms, &mut out) {
            break;
        }
    }
    if !out.mission_complete {
        while let Some(at) = schedule.next_before(end_ms + 1) {
            if tick(&mut core, at, &mut out) {
                break;
            }
        }
    }
    Ok(out)
}

/// The live loop's periodic ticks on the virtual clock: `start_ms + round(k * 1000 / rate_hz)`.
struct TickSchedule {
    start_ms: u64,
    period_ms: f64,
    k: u64,
}

impl TickSchedule {
    fn new(start_ms: u64, rate_hz: f64) -> Self {
        Self {
            start_ms,
            period_ms: 1000.0 / rate_hz,
            k: 0,
        }
    }

    /// The next periodic tick if it is due strictly before `t_ms` (and consumes it).
    fn next_before(&mut self, t_ms: u64) -> Option<u64> {
        let at = self.start_ms + (self.k as f64 * self.period_ms).round() as u64;
        (at < t_ms).then(|| {
            self.k += 1;
            at
        })
    }
}

/// The fixture's video in step with `frames.csv`, and the perception stage that reads it (the
/// replay's stand-in for the camera and perception threads).
struct Frames<'a> {
    /// Decoded a frame ahead on a thread of its own (decoding a PNG overlaps with
    /// perceiving the previous one), and described ahead on the cores: the same descriptors
    /// in the same order, so the same trace.
    video: DescribeAhead<crate::video::ahead::DecodeAhead, Frame, VideoError>,
    video_path: &'a Path,
    frames_csv: &'a Path,
    perception: &'a mut Perception,
    /// Pictures taken from the video so far.
    taken: u64,
}

impl Frames<'_> {
    /// The next picture, perceived as `row`: `None` for a corrupt frame (skipped and counted,
    /// as the camera thread does) or a failed perception (as the perception thread does); an
    /// error when the video ends early or cannot be read.
    fn perceive(
        &mut self,
        row: FrameRow,
        counts: &mut ReplayCounts,
        record: Option<&mut Consumed>,
    ) -> Result<Option<Perceived>, ReplayError> {
        self.taken += 1;
        let f = match self.video.next() {
            None => {
                return Err(ReplayError::at(
                    self.frames_csv,
                    Some(row.line),
                    format!(
                        "frame {} has no picture: {} ends after {} frames (truncated video)",
                        row.frame,
                        self.video_path.display(),
                        self.taken - 1
                    ),
                ))
            }
            Some(Err(VideoError::Frame {
                problem: p @ FrameProblem::Truncated { .. },
                index,
                ..
            })) => {
                return Err(ReplayError::at(
                    self.video_path,
                    None,
                    format!(
                        "frame {index} (frames.csv line {}): {p} (truncated video)",
                        row.line
                    ),
                ))
            }
            Some(Err(e)) if e.frame_index().is_some() => {
                counts.bad_frames += 1;
                tracing::warn!(error = %e, "replay: bad frame skipped");
                return Ok(None);
            }
            Some(Err(e)) => return Err(ReplayError::at(self.video_path, None, e.to_string())),
            Some(Ok(f)) => f,
        };
        let (f, described) = f;
        if let Some(r) = record {
            let delivered = Delivered::of_stored(f.stored.as_ref());
            r.video.push(row.frame, row.t_ms, &f.image, delivered)?;
        }
        match super::perceive::reading_described(self.perception, described, &f.image, row.frame) {
            Ok(presence) => {
                counts.frames += 1;
                Ok(Some(Perceived {
                    presence,
                    frame: row.frame,
                    captured_ms: row.t_ms,
                    latency_ms: 0.0,
                }))
            }
            Err(e) => {
                counts.perception_errors += 1;
                tracing::warn!(frame = row.frame, error = %e, "replay: perception failed");
                Ok(None)
            }
        }
    }
}

/// Decodes one `commands.jsonl` row as the MQTT link would.
pub fn command_input(c: &CommandRow, ctx: &DecodeContext) -> Result<RemoteInput, String> {
    if c.topic == "link" {
        return Ok(if c.payload == "up" {
            RemoteInput::LinkUp
        } else {
            RemoteInput::LinkDown
        });
    }
    let suffix = c.topic.strip_prefix("cmd/").unwrap_or(&c.topic);
    decode(suffix, c.payload.as_bytes(), ctx)
        .map(RemoteInput::Command)
        .map_err(|e| e.to_string())
}

/// The first difference between two traces.
#[derive(Clone, Debug, PartialEq)]
pub struct Difference {
    /// Index of the tick (0-based line of the trace).
    pub tick: usize,
    pub t_ms: Option<u64>,
    pub field: &'static str,
    pub expected: String,
    pub actual: String,
}

impl std::fmt::Display for Difference {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "tick {} (line {}{}): {} expected {}, got {}",
            self.tick,
            self.tick + 1,
            self.t_ms.map(|t| format!(", t_ms {t}")).unwrap_or_default(),
            self.field,
            self.expected,
            self.actual
        )
    }
}

/// Float tolerances of the comparison (one unit of the trace's rounding).
pub const PRESENCE_TOL: f64 = 1e-4;
pub const SPEED_TOL_MPS: f64 = 1e-3;
pub const STEER_TOL_DEG: f64 = 0.01;
pub const LATLON_TOL_DEG: f64 = 1e-8;
pub const HEADING_TOL_DEG: f64 = 0.01;

fn show<T: std::fmt::Debug>(v: &T) -> String {
    format!("{v:?}")
}

/// Compares `actual` with `expected` (see the module doc for the rules).
pub fn compare(expected: &[TraceRecord], actual: &[TraceRecord]) -> Option<Difference> {
    // A little slack over the tolerance for the binary representation of decimals.
    let close = |a: f64, b: f64, tol: f64| (a - b).abs() <= tol * 1.000_001;
    let opt = |a: Option<f64>, b: Option<f64>, tol: f64| match (a, b) {
        (Some(a), Some(b)) => close(a, b, tol),
        (None, None) => true,
        _ => false,
    };
    for (i, (e, a)) in expected.iter().zip(actual).enumerate() {
        let diff = |field, ev: String, av: String| {
            Some(Difference {
                tick: i,
                t_ms: Some(e.t_ms),
                field,
                expected: ev,
                actual: av,
            })
        };
        if e.t_ms != a.t_ms {
            return diff("t_ms", show(&e.t_ms), show(&a.t_ms));
        }
        if e.frame != a.frame {
            return diff("frame", show(&e.frame), show(&a.frame));
        }
        if e.mode != a.mode {
            return diff("mode", show(&e.mode), show(&a.mode));
        }
        if e.avoiding != a.avoiding {
            return diff("avoiding", show(&e.avoiding), show(&a.avoiding));
        }
        if e.waypoint_index != a.waypoint_index {
            return diff(
                "waypoint_index",
                show(&e.waypoint_index),
                show(&a.waypoint_index),
            );
        }
        if e.stop_reason != a.stop_reason {
            return diff("stop_reason", show(&e.stop_reason), show(&a.stop_reason));
        }
        if !opt(e.presence, a.presence, PRESENCE_TOL) {
            return diff("presence", show(&e.presence), show(&a.presence));
        }
        if !close(e.speed_mps, a.speed_mps, SPEED_TOL_MPS) {
            return diff("speed_mps", show(&e.speed_mps), show(&a.speed_mps));
        }
        if !close(e.steer_deg, a.steer_deg, STEER_TOL_DEG) {
            return diff("steer_deg", show(&e.steer_deg), show(&a.steer_deg));
        }
        if !opt(e.lat, a.lat, LATLON_TOL_DEG) {
            return diff("lat", show(&e.lat), show(&a.lat));
        }
        if !opt(e.lon, a.lon, LATLON_TOL_DEG) {
            return diff("lon", show(&e.lon), show(&a.lon));
        }
        if !opt(e.heading_deg, a.heading_deg, HEADING_TOL_DEG) {
            return diff("heading_deg", show(&e.heading_deg), show(&a.heading_deg));
        }
    }
    if expected.len() != actual.len() {
        let i = expected.len().min(actual.len());
        return Some(Difference {
            tick: i,
            t_ms: expected.get(i).or(actual.get(i)).map(|r| r.t_ms),
            field: "length",
            expected: format!("{} ticks", expected.len()),
            actual: format!("{} ticks", actual.len()),
        });
    }
    None
}

#[cfg(test)]
mod tests {
    use super::*;

    fn record(t_ms: u64) -> TraceRecord {
        TraceRecord {
            t_ms,
            frame: Some(3),
            presence: Some(0.1234),
            mode: "auto".into(),
            avoiding: false,
            speed_mps: 1.0,
            steer_deg: 2.5,
            lat: Some(39.9),
            lon: Some(32.8),
            heading_deg: Some(66.73),
            waypoint_index: Some(0),
            stop_reason: None,
        }
    }

    #[test]
    fn floats_within_one_rounding_unit_are_equal_and_decisions_are_exact() {
        let e = vec![record(0), record(50)];
        let mut a = e.clone();
        a[1].presence = Some(0.1235);
        a[1].steer_deg = 2.51;
        assert_eq!(compare(&e, &a), None);
        a[1].presence = Some(0.1237);
        let d = compare(&e, &a).expect("presence differs");
        assert_eq!((d.tick, d.field), (1, "presence"));
        let mut a = e.clone();
        a[0].avoiding = true;
        assert_eq!(compare(&e, &a).map(|d| d.field), Some("avoiding"));
        let mut a = e.clone();
        a[0].presence = None;
        assert_eq!(compare(&e, &a).map(|d| d.field), Some("presence"));
        let d = compare(&e, &e[..1]).expect("shorter");
        assert_eq!((d.tick, d.field), (1, "length"));
    }
}

//! Hardware-in-the-loop fixtures (`hil-fixtures/`): every fixture replays to its golden trace,
//! the comparison catches a changed decision, replay is deterministic whatever the thread
//! counts, a broken fixture is exit status 2 naming the file and line, and replay speed.

use odbot::daemon::{fixture, replay};
use std::path::{Path, PathBuf};
use std::process::Command;

/// The fixtures the issue asks for.
const FIXTURES: [&str; 7] = [
    "table6",
    "two-obstacles",
    "gps-dropout",
    "camera-stall",
    "estop",
    "nmea-garbage",
    "corrupt-frame",
];

fn fixtures_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("hil-fixtures")
}

fn odbot() -> Command {
    Command::new(env!("CARGO_BIN_EXE_odbot"))
}

mod scratch;

/// A path for one test's output that does not exist yet.
fn temp_dir(name: &str) -> PathBuf {
    let d = scratch::path(name);
    let _ = std::fs::remove_dir_all(&d);
    d
}

/// Copies a fixture (flat files and one level of directories).
fn copy_fixture(name: &str, to: &Path) {
    let from = fixtures_dir().join(name);
    copy_tree(&from, to);
}

fn copy_tree(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).expect("mkdir");
    for e in std::fs::read_dir(from).expect("read fixture") {
        let e = e.expect("entry");
        let p = e.path();
        if p.is_dir() {
            copy_tree(&p, &to.join(e.file_name()));
        } else {
            std::fs::copy(&p, to.join(e.file_name())).expect("copy");
        }
    }
}

fn stderr_of(o: &std::process::Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

#[test]
fn every_fixture_replays_to_its_golden_trace_faster_than_real_time() {
    let mut total_ms = 0u64;
    let mut total_wall_s = 0.0;
    for name in FIXTURES {
        let dir = fixtures_dir().join(name);
        assert!(
            dir.join("README.md").exists(),
            "{name}: a one-line README says what it shows"
        );
        let expected = fixture::read_trace(&fixture::golden_path(&dir)).expect("golden trace");
        let run = odbot::cli::replay::replay_dir(&dir, &[]).expect("replay");
        assert_eq!(
            replay::compare(&expected, &run.replayed.trace),
            None,
            "{name}: the replay differs from expected/trace.jsonl"
        );
        assert!(!expected.is_empty(), "{name}");
        eprintln!(
            "{name}: {} ticks, {:.1} s replayed in {:.2} s ({:.0}x real time)",
            run.replayed.trace.len(),
            run.duration_ms as f64 / 1e3,
            run.wall_s,
            run.speed_x()
        );
        total_ms += run.duration_ms;
        total_wall_s += run.wall_s;
    }
    let speed = total_ms as f64 / 1e3 / total_wall_s;
    eprintln!(
        "all fixtures: {:.1} s in {total_wall_s:.2} s = {speed:.0}x real time",
        total_ms as f64 / 1e3
    );
    // The README states the release figure; in a test build on a shared machine ask for a
    // margin that still fails when replay is no faster than the recording.
    assert!(speed > 5.0, "replay at {speed:.1}x real time");
}

#[test]
fn the_fixtures_show_what_their_names_say() {
    let trace = |name: &str| {
        fixture::read_trace(&fixture::golden_path(&fixtures_dir().join(name))).expect("golden")
    };
    let t = trace("table6");
    assert!(
        t.iter().any(|r| r.avoiding && r.steer_deg > 0.0),
        "table6 avoids to the right"
    );
    let t = trace("two-obstacles");
    // One avoidance episode (to the right) on each leg, then the mission ends.
    let episodes_on_leg = |leg: usize| {
        t.windows(2)
            .filter(|w| !w[0].avoiding && w[1].avoiding && w[1].waypoint_index == Some(leg))
            .count()
    };
    assert_eq!(
        episodes_on_leg(0),
        1,
        "two-obstacles avoids the first barrel"
    );
    assert_eq!(
        episodes_on_leg(1),
        1,
        "two-obstacles avoids the second barrel"
    );
    assert!(
        t.iter().all(|r| !r.avoiding || r.steer_deg > 0.0),
        "always to the right"
    );
    assert_eq!(
        t.last().and_then(|r| r.waypoint_index),
        Some(2),
        "both waypoints reached"
    );
    let t = trace("gps-dropout");
    let held = t
        .iter()
        .position(|r| r.stop_reason.as_deref() == Some("fix_stale"));
    let held = held.expect("gps-dropout holds on a stale fix");
    assert!(
        t[held..].iter().any(|r| r.speed_mps > 0.0),
        "gps-dropout drives on after the fix returns"
    );
    let t = trace("camera-stall");
    let last = t.last().expect("ticks");
    assert_eq!(last.stop_reason.as_deref(), Some("frame_stale"));
    assert_eq!(last.speed_mps, 0.0);
    let t = trace("estop");
    let e = t
        .iter()
        .position(|r| r.mode == "estop")
        .expect("e-stop engaged");
    let auto = e + t[e..]
        .iter()
        .position(|r| r.mode == "auto")
        .expect("auto again after the release");
    assert!(
        t[e..auto].iter().all(|r| r.speed_mps == 0.0),
        "no motion from the e-stop until auto mode"
    );
    assert!(
        t[e..auto].iter().any(|r| r.mode == "hold"),
        "released into hold"
    );
    assert!(
        t[auto..].iter().any(|r| r.speed_mps > 0.0),
        "drives on in auto"
    );
    let t = trace("nmea-garbage");
    assert!(t
        .iter()
        .any(|r| r.stop_reason.as_deref() == Some("fix_stale")));
    assert!(
        t.iter().rev().take(5).any(|r| r.speed_mps > 0.0),
        "drives again after the restart"
    );
}

#[test]
fn a_higher_avoidance_threshold_makes_the_table6_trace_differ() {
    let o = odbot()
        .args([
            "replay",
            "hil-fixtures/table6",
            "--set",
            "avoidance.threshold=0.9",
        ])
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .env_remove("REGENERATE")
        .output()
        .expect("run odbot");
    let err = stderr_of(&o);
    assert_eq!(o.status.code(), Some(1), "{err}");
    assert!(err.contains("first difference at tick"), "{err}");
    let o = odbot()
        .args(["replay", "hil-fixtures/table6"])
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .env_remove("REGENERATE")
        .output()
        .expect("run odbot");
    assert_eq!(o.status.code(), Some(0), "{}", stderr_of(&o));
}

#[test]
fn replay_is_deterministic_across_runs_and_thread_counts() {
    let dir = fixtures_dir().join("table6");
    // In-process, in parallel threads.
    let traces: Vec<_> = std::thread::scope(|s| {
        let hs: Vec<_> = (0..3)
            .map(|_| s.spawn(|| odbot::cli::replay::replay_dir(&dir, &[]).expect("replay")))
            .collect();
        hs.into_iter()
            .map(|h| fixture::trace_text(&h.join().expect("thread").replayed.trace))
            .collect()
    });
    assert!(traces.windows(2).all(|w| w[0] == w[1]));
    // The binary with different rayon and tokio thread counts: the same bytes.
    let out = temp_dir("determinism");
    std::fs::create_dir_all(&out).expect("mkdir");
    let mut files = Vec::new();
    for (i, threads) in ["1", "2", "7"].iter().enumerate() {
        let f = out.join(format!("trace-{i}.jsonl"));
        let o = odbot()
            .arg("replay")
            .arg(&dir)
            .arg("--trace")
            .arg(&f)
            .env("RAYON_NUM_THREADS", threads)
            .env("TOKIO_WORKER_THREADS", threads)
            .env_remove("REGENERATE")
            .output()
            .expect("run odbot");
        assert_eq!(o.status.code(), Some(0), "{}", stderr_of(&o));
        files.push(std::fs::read_to_string(&f).expect("trace written"));
    }
    assert!(files.iter().all(|f| *f == traces[0]));
    let _ = std::fs::remove_dir_all(&out);
}

fn replay_exit(dir: &Path) -> (Option<i32>, String) {
    let o = odbot()
        .arg("replay")
        .arg(dir)
        .env_remove("REGENERATE")
        .output()
        .expect("run odbot");
    (o.status.code(), stderr_of(&o))
}

#[test]
fn a_broken_fixture_is_exit_2_naming_the_file_and_line() {
    // A missing file.
    let d = temp_dir("missing");
    copy_fixture("corrupt-frame", &d);
    std::fs::remove_file(d.join("gps.log")).expect("rm");
    let (code, err) = replay_exit(&d);
    assert_eq!(code, Some(2), "{err}");
    assert!(err.contains("gps.log"), "{err}");
    assert!(!err.contains("panicked"), "{err}");

    // A truncated video: the last second of pictures is gone, frames.csv still lists them.
    let d = temp_dir("truncated");
    copy_fixture("corrupt-frame", &d);
    let mut pics: Vec<_> = std::fs::read_dir(d.join("frames"))
        .expect("frames")
        .map(|e| e.expect("e").path())
        .collect();
    pics.sort();
    let kept = pics.len() - 5;
    for p in &pics[kept..] {
        std::fs::remove_file(p).expect("rm");
    }
    let (code, err) = replay_exit(&d);
    assert_eq!(code, Some(2), "{err}");
    // Row `kept` (from 0) is on line kept + 2, after the header.
    assert!(err.contains(&format!("frames.csv:{}", kept + 2)), "{err}");
    assert!(err.contains("truncated video"), "{err}");

    // A malformed line in gps.log and in commands.jsonl.
    let d = temp_dir("malformed");
    copy_fixture("corrupt-frame", &d);
    let mut gps = std::fs::read_to_string(d.join("gps.log")).expect("gps");
    let n = gps.lines().count() + 1;
    gps.push_str("not a stamped line\n");
    std::fs::write(d.join("gps.log"), gps).expect("w");
    let (code, err) = replay_exit(&d);
    assert_eq!(code, Some(2), "{err}");
    assert!(err.contains(&format!("gps.log:{n}")), "{err}");
    copy_fixture("corrupt-frame", &d);
    std::fs::write(
        d.join("commands.jsonl"),
        "{\"t_ms\":1,\"topic\":\"cmd/estop\",\"payload\":\"engage\"}\n{\"t_ms\":2,\"topic\":\n",
    )
    .expect("w");
    let (code, err) = replay_exit(&d);
    assert_eq!(code, Some(2), "{err}");
    assert!(err.contains("commands.jsonl:2"), "{err}");
    for n in ["missing", "truncated", "malformed"] {
        let _ = std::fs::remove_dir_all(temp_dir(n));
    }
}

#[test]
fn the_corrupt_frame_is_counted_and_skipped() {
    let run =
        odbot::cli::replay::replay_dir(&fixtures_dir().join("corrupt-frame"), &[]).expect("replay");
    assert_eq!(run.replayed.counts.bad_frames, 1);
    assert!(run.replayed.counts.frames > 5);
}

#[test]
fn record_writes_the_fixture_layout_and_a_golden_trace_replay_reproduces() {
    let d = temp_dir("record");
    let script = temp_dir("record-script");
    std::fs::create_dir_all(&script).expect("mkdir");
    let script = script.join("ops.jsonl");
    std::fs::write(
        &script,
        "{\"t_ms\":600,\"topic\":\"cmd/estop\",\"payload\":\"engage\"}\n",
    )
    .expect("script");
    let o = odbot()
        .arg("record")
        .arg("--out")
        .arg(&d)
        .args(["--duration-s", "1.5", "--set", "camera.fps=5"])
        .args(["--set", "log.summary_period_s=0"])
        .arg("--commands")
        .arg(&script)
        .output()
        .expect("run odbot");
    assert_eq!(o.status.code(), Some(0), "{}", stderr_of(&o));
    let csv = std::fs::read_to_string(d.join("frames.csv")).expect("frames.csv");
    let pictures = std::fs::read_dir(d.join("frames"))
        .expect("frames/")
        .count();
    assert!(pictures >= 3, "{pictures} frames in 1.5 s at 5 fps");
    assert_eq!(csv.lines().count(), pictures + 1, "one row per picture");
    let gps = std::fs::read_to_string(d.join("gps.log")).expect("gps.log");
    assert!(gps.lines().all(|l| l.split_once('\t').is_some()));
    let cmds = std::fs::read_to_string(d.join("commands.jsonl")).expect("commands.jsonl");
    assert!(
        cmds.contains("\"cmd/estop\"") && cmds.contains("\"engage\""),
        "{cmds}"
    );
    let golden = fixture::read_trace(&fixture::golden_path(&d)).expect("golden");
    assert!(
        golden.iter().any(|r| r.mode == "estop"),
        "the e-stop reached the core"
    );
    let (code, err) = replay_exit(&d);
    assert_eq!(code, Some(0), "{err}");

    // Recorded again from the replay: the same inputs at the same times, the same trace.
    let again = record_from_replay(&d, "record-again");
    let (code, err) = replay_exit(&again);
    assert_eq!(
        code,
        Some(0),
        "the re-recording replays to its trace: {err}"
    );
    let _ = std::fs::remove_dir_all(&d);
    let _ = std::fs::remove_dir_all(&again);
    let _ = std::fs::remove_file(&script);
}

/// `odbot replay first --record <temp>` (which also checks `first` against its golden trace);
/// checks the new fixture against `first` and returns its directory.
fn record_from_replay(first: &Path, name: &str) -> PathBuf {
    let again = temp_dir(name);
    let o = odbot()
        .arg("replay")
        .arg(first)
        .arg("--record")
        .arg(&again)
        .env_remove("REGENERATE")
        .output()
        .expect("run odbot");
    assert_eq!(o.status.code(), Some(0), "{}", stderr_of(&o));
    assert_same_recording(first, &again);
    again
}

/// `again` (recorded from a replay of `first`) holds the inputs `first` holds, at the same
/// times, up to the end of the replay, and the same golden trace.
fn assert_same_recording(first: &Path, again: &Path) {
    let read = |d: &Path, f: &str| std::fs::read_to_string(d.join(f)).unwrap_or_default();
    assert_eq!(
        read(first, "expected/trace.jsonl"),
        read(again, "expected/trace.jsonl"),
        "the golden traces"
    );
    assert!(!read(again, "expected/trace.jsonl").is_empty());
    let end_ms = fixture::load(again, &[]).expect("load").meta.end_ms;
    let upto = |text: String, t_of: fn(&str) -> Option<u64>| -> Vec<String> {
        text.lines()
            .filter(|l| t_of(l).is_some_and(|t| t <= end_ms))
            .map(str::to_string)
            .collect()
    };
    let csv_t = |l: &str| l.split_once(',').and_then(|(_, t)| t.parse().ok());
    let gps_t = |l: &str| l.split_once('\t').and_then(|(t, _)| t.parse().ok());
    let cmd_t = |l: &str| {
        serde_json::from_str::<serde_json::Value>(l)
            .ok()?
            .get("t_ms")?
            .as_u64()
    };
    let frames = upto(read(again, "frames.csv"), csv_t);
    assert!(frames.len() >= 3, "{} frames re-recorded", frames.len());
    assert_eq!(upto(read(first, "frames.csv"), csv_t), frames, "frames.csv");
    assert_eq!(
        upto(read(first, "gps.log"), gps_t),
        upto(read(again, "gps.log"), gps_t)
    );
    assert_eq!(
        upto(read(first, "commands.jsonl"), cmd_t),
        upto(read(again, "commands.jsonl"), cmd_t)
    );
    // The pictures: PNG frames are the same pixels, MJPEG the same bytes.
    let video_of = |d: &Path| fixture::load(d, &[]).expect("load").video_path();
    let (v1, v2) = (video_of(first), video_of(again));
    assert_eq!(v1.file_name(), v2.file_name(), "the same video format");
    let pictures = |p: &Path| -> Vec<(Vec<u8>, Option<odbot::video::Stored>)> {
        odbot::video::open(p)
            .expect("video")
            .keep_stored()
            .take(frames.len())
            .map(|f| {
                let f = f.expect("frame");
                (f.image.data().to_vec(), f.stored)
            })
            .collect()
    };
    assert!(pictures(&v1) == pictures(&v2), "the frames differ");
}

/// The Table 6 fixture's first 20 pictures, the camera's view for the camera-format tests.
fn camera_pictures() -> Vec<odbot::vision::RgbImage> {
    odbot::video::open(fixtures_dir().join("table6").join("frames"))
        .expect("table6 frames")
        .take(20)
        .map(|f| f.expect("frame").image)
        .collect()
}

/// Records 2 s with the file camera on `source` (simulated GPS and vehicle), checks that the
/// fixture's video is `video_name` and that each recorded frame is stored as the camera
/// delivered frame `seq` (`delivered[seq]`), replays it, records it again from the replay
/// and checks that the two recordings agree.
fn record_a_camera_file(
    source: &Path,
    tag: &str,
    video_name: &str,
    delivered: &[odbot::video::Stored],
) {
    let first = temp_dir(&format!("{tag}-rec"));
    let o = odbot()
        .arg("record")
        .arg("--out")
        .arg(&first)
        .args(["--duration-s", "2.0"])
        .args(["--set", "camera.backend=file", "--set", "camera.fps=5"])
        .arg("--set")
        .arg(format!("camera.path={}", source.display()))
        .args(["--set", "log.summary_period_s=0"])
        .output()
        .expect("run odbot");
    assert_eq!(o.status.code(), Some(0), "{}", stderr_of(&o));
    let csv = std::fs::read_to_string(first.join("frames.csv")).expect("frames.csv");
    let seqs: Vec<usize> = csv
        .lines()
        .skip(1)
        .filter_map(|l| l.split_once(',')?.0.parse().ok())
        .collect();
    assert!(seqs.len() >= 5, "{} frames in 2 s at 5 fps", seqs.len());
    assert!(!first.join("frames").exists(), "no PNG re-encoding");
    let stored: Vec<odbot::video::Stored> = odbot::video::open(first.join(video_name))
        .expect("the recorded video")
        .keep_stored()
        .map(|f| f.expect("frame").stored.expect("stored"))
        .collect();
    let expected: Vec<odbot::video::Stored> = seqs.iter().map(|&s| delivered[s].clone()).collect();
    assert!(
        stored == expected,
        "{video_name} holds the camera's frames as delivered"
    );
    let (code, err) = replay_exit(&first);
    assert_eq!(code, Some(0), "{err}");
    let again = record_from_replay(&first, &format!("{tag}-again"));
    let (code, err) = replay_exit(&again);
    assert_eq!(code, Some(0), "{err}");
    for p in [first, again] {
        let _ = std::fs::remove_dir_all(p);
    }
}

/// An MJPEG camera's frames (here an MJPEG file, which delivers its JPEG bytes as a V4L2
/// MJPEG camera does) are recorded byte for byte into `video.mjpeg`, replay from it, and
/// survive a re-recording from the replay unchanged.
#[test]
fn an_mjpeg_camera_is_recorded_byte_for_byte_and_re_recorded_unchanged() {
    let d = temp_dir("mjpeg-src");
    std::fs::create_dir_all(&d).expect("mkdir");
    let jpegs: Vec<Vec<u8>> = camera_pictures()
        .iter()
        .map(|img| {
            let mut out = Vec::new();
            image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, 85)
                .encode(
                    img.data(),
                    img.width() as u32,
                    img.height() as u32,
                    image::ExtendedColorType::Rgb8,
                )
                .expect("encode");
            out
        })
        .collect();
    let source = d.join("camera.mjpeg");
    std::fs::write(&source, jpegs.concat()).expect("write mjpeg");
    let delivered: Vec<_> = jpegs.into_iter().map(odbot::video::Stored::Jpeg).collect();
    record_a_camera_file(&source, "mjpeg", "video.mjpeg", &delivered);
    let _ = std::fs::remove_dir_all(d);
}

/// A YUYV camera's frames (here a 4:2:2 Y4M file, which delivers its samples as YUYV as a
/// V4L2 YUYV camera does) are recorded sample for sample into a 4:2:2 `video.y4m`.
#[test]
fn a_yuyv_camera_is_recorded_sample_for_sample_and_re_recorded_unchanged() {
    use odbot::video::y4m::{rgb_to_ycbcr_limited, ColorRange};
    let d = temp_dir("yuyv-src");
    std::fs::create_dir_all(&d).expect("mkdir");
    let pictures = camera_pictures();
    let (w, h) = (pictures[0].width(), pictures[0].height());
    let mut y4m = format!("YUV4MPEG2 W{w} H{h} F5:1 Ip A1:1 C422\n").into_bytes();
    let mut delivered = Vec::new();
    for img in &pictures {
        let (mut luma, mut cb, mut cr, mut yuyv) = (vec![], vec![], vec![], vec![]);
        for y in 0..h {
            for x in (0..w).step_by(2) {
                let [y0, b, r] = rgb_to_ycbcr_limited(img.pixel(x, y));
                let [y1, _, _] = rgb_to_ycbcr_limited(img.pixel(x + 1, y));
                luma.extend([y0, y1]);
                cb.push(b);
                cr.push(r);
                yuyv.extend([y0, b, y1, r]);
            }
        }
        y4m.extend_from_slice(b"FRAME\n");
        y4m.extend(luma.into_iter().chain(cb).chain(cr));
        delivered.push(odbot::video::Stored::Yuyv {
            bytes: yuyv,
            range: ColorRange::Limited,
        });
    }
    let source = d.join("camera.y4m");
    std::fs::write(&source, y4m).expect("write y4m");
    record_a_camera_file(&source, "yuyv", "video.y4m", &delivered);
    let _ = std::fs::remove_dir_all(d);
}

#[test]
fn recording_a_replay_over_its_own_fixture_is_refused() {
    let d = temp_dir("self-record");
    copy_fixture("estop", &d);
    let o = odbot()
        .arg("replay")
        .arg(&d)
        .arg("--record")
        .arg(d.join("."))
        .env_remove("REGENERATE")
        .output()
        .expect("run odbot");
    assert_eq!(o.status.code(), Some(2), "{}", stderr_of(&o));
    assert!(stderr_of(&o).contains("fixture being replayed"));
    assert!(
        d.join("expected/trace.jsonl").exists(),
        "nothing was cleared"
    );
    let _ = std::fs::remove_dir_all(&d);
}

/// Issue #18: `odbot record` killed with SIGKILL leaves `DIR.recording`, which replays up to
/// the cut (a partial last line dropped); the fixture `DIR` held before is untouched; a new
/// recording refuses to start over the interrupted one.
#[test]
fn a_recording_killed_mid_way_replays_up_to_the_cut_and_the_previous_fixture_survives() {
    let d = temp_dir("killed");
    let staging = d.with_file_name(format!(
        "{}.recording",
        d.file_name().expect("name").to_string_lossy()
    ));
    let _ = std::fs::remove_dir_all(&staging);
    let record = |extra: &[&str]| {
        let mut c = odbot();
        c.arg("record")
            .arg("--out")
            .arg(&d)
            .args(["--set", "camera.fps=5", "--set", "log.summary_period_s=0"])
            .args(extra);
        c
    };
    let o = record(&["--duration-s", "1.0"])
        .output()
        .expect("run odbot");
    assert_eq!(o.status.code(), Some(0), "{}", stderr_of(&o));
    let before = std::fs::read(d.join("expected").join("trace.jsonl")).expect("golden");
    let toml = std::fs::read_to_string(d.join("fixture.toml")).expect("fixture.toml");
    assert!(
        !toml.contains("interrupted"),
        "a finished recording: {toml}"
    );

    let mut child = record(&[])
        .stderr(std::process::Stdio::null())
        .spawn()
        .expect("start odbot record");
    let rows = |dir: &Path| {
        std::fs::read_to_string(dir.join("frames.csv"))
            .map_or(0, |t| t.lines().count().saturating_sub(1))
    };
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(30);
    while !(staging.join("fixture.toml").exists() && rows(&staging) >= 6) {
        assert!(
            std::time::Instant::now() < deadline,
            "the recording never got going"
        );
        std::thread::sleep(std::time::Duration::from_millis(50));
    }
    child.kill().expect("SIGKILL");
    let _ = child.wait();

    // The previous fixture: as it was, and it still replays equal to its golden trace.
    assert_eq!(
        std::fs::read(d.join("expected").join("trace.jsonl")).expect("golden"),
        before
    );
    let o = odbot().arg("replay").arg(&d).output().expect("replay");
    assert_eq!(o.status.code(), Some(0), "{}", stderr_of(&o));

    // A write cut mid-line (as a kill during a flush leaves it).
    let mut gps = std::fs::OpenOptions::new()
        .append(true)
        .open(staging.join("gps.log"))
        .expect("gps.log");
    std::io::Write::write_all(&mut gps, b"99999999\t$GPGGA,12").expect("append");
    drop(gps);
    let o = odbot()
        .arg("replay")
        .arg(&staging)
        .output()
        .expect("replay");
    let err = stderr_of(&o);
    assert_eq!(o.status.code(), Some(0), "{err}");
    assert!(err.contains("an interrupted recording"), "{err}");
    assert!(
        err.contains("gps.log"),
        "the dropped partial line is named: {err}"
    );
    let frames: u64 = err
        .split(" frames (")
        .next()
        .and_then(|h| h.rsplit(' ').next())
        .and_then(|n| n.parse().ok())
        .unwrap_or(0);
    assert!(frames >= 5, "replayed up to the cut: {err}");

    let o = record(&["--duration-s", "1.0"])
        .output()
        .expect("run odbot");
    assert_eq!(o.status.code(), Some(2), "{}", stderr_of(&o));
    assert!(
        stderr_of(&o).contains("interrupted recording"),
        "{}",
        stderr_of(&o)
    );
    let _ = std::fs::remove_dir_all(&staging);
}

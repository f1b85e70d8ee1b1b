//! End-to-end tests of video input through `odbot::video::open` / `VideoSource`: every
//! format from disk or a generic reader, the size rules shared by all formats, and
//! property tests that no input bytes make a decoder panic.

use odbot::video::mjpeg::{JpegSplitter, MjpegReader, Split};
use odbot::video::y4m::{WriteChroma, Y4mReader, Y4mWriter};
use odbot::video::{
    frames_dir::FrameDirWriter, open, FrameProblem, FrameRate, VideoError, VideoKind, VideoSource,
};
use odbot::vision::RgbImage;
use proptest::prelude::*;
use std::io::Cursor;

mod scratch;
/// A fresh, empty directory for one test.
use scratch::fresh_dir as temp_dir;

fn scene(w: usize, h: usize, k: usize) -> RgbImage {
    RgbImage::from_fn(w, h, |x, y| {
        [
            ((x + k) * 3 % 256) as u8,
            ((y + 2 * k) * 5 % 256) as u8,
            ((x ^ y) % 256) as u8,
        ]
    })
}

fn jpeg(img: &RgbImage) -> Vec<u8> {
    let mut out = Vec::new();
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, 85)
        .encode(
            img.data(),
            img.width() as u32,
            img.height() as u32,
            image::ExtendedColorType::Rgb8,
        )
        .unwrap();
    out
}

fn y4m_bytes(frames: &[RgbImage], chroma: WriteChroma) -> Vec<u8> {
    let (w, h) = (frames[0].width(), frames[0].height());
    let mut writer = Y4mWriter::new(
        Vec::new(),
        "mem",
        w,
        h,
        chroma,
        FrameRate::new(25, 1).unwrap(),
    )
    .unwrap();
    for f in frames {
        writer.write_frame(f).unwrap();
    }
    writer.finish().unwrap()
}

fn max_diff(a: &RgbImage, b: &RgbImage) -> i32 {
    a.data()
        .iter()
        .zip(b.data())
        .map(|(x, y)| (i32::from(*x) - i32::from(*y)).abs())
        .max()
        .unwrap_or(0)
}

#[test]
fn y4m_file_opens_by_path_with_frame_rate_and_pts() {
    let dir = temp_dir("y4m");
    let path = dir.join("video.y4m");
    let frames: Vec<_> = (0..3).map(|k| scene(320, 240, k)).collect();
    let mut w = Y4mWriter::create(
        &path,
        320,
        240,
        WriteChroma::C444,
        FrameRate::new(30000, 1001).unwrap(),
    )
    .unwrap();
    for f in &frames {
        w.write_frame(f).unwrap();
    }
    w.finish().unwrap();
    let source = open(&path).unwrap();
    assert_eq!(source.kind(), VideoKind::Y4m);
    assert_eq!(source.frame_rate(), FrameRate::new(30000, 1001));
    let read: Vec<_> = source.map(Result::unwrap).collect();
    assert_eq!(read.len(), 3);
    for (k, f) in read.iter().enumerate() {
        assert_eq!(f.index, k as u64);
        assert!(max_diff(&f.image, &frames[k]) <= 2);
    }
    assert!((read[2].pts_ms.unwrap() - 2.0 * 1001.0 / 30.0).abs() < 1e-9);
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn stdin_style_reader_gives_the_same_frames() {
    // `-` is stdin wrapped in a BufReader; any BufRead goes through the same path.
    let frames = vec![scene(64, 48, 0), scene(64, 48, 1)];
    let bytes = y4m_bytes(&frames, WriteChroma::C444);
    let source = VideoSource::y4m(Cursor::new(bytes), "stdin").unwrap();
    assert_eq!(source.name(), "stdin");
    let read: Vec<_> = source.map(Result::unwrap).collect();
    assert_eq!(read.len(), 2);
    let mut truncated = y4m_bytes(&frames, WriteChroma::C444);
    truncated.truncate(truncated.len() - 10);
    let items: Vec<_> = VideoSource::y4m(Cursor::new(truncated), "stdin")
        .unwrap()
        .collect();
    assert_eq!(items.len(), 2);
    assert_eq!(
        items[1].as_ref().unwrap_err().to_string(),
        format!(
            "stdin: frame 1: truncated (got {} of {} bytes)",
            64 * 48 * 3 - 10,
            64 * 48 * 3
        )
    );
}

#[test]
fn garbage_y4m_file_is_a_clear_error() {
    let dir = temp_dir("garbage");
    let path = dir.join("bad.y4m");
    std::fs::write(&path, b"RIFF....AVI LIST").unwrap();
    let err = open(&path).unwrap_err();
    let msg = err.to_string();
    assert!(
        msg.contains("bad.y4m: bad Y4M stream header: not a YUV4MPEG2 stream"),
        "{msg}"
    );
    assert_eq!(err.frame_index(), None);
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn mjpeg_file_opens_by_path_and_a_size_change_is_an_error_naming_the_frame() {
    let dir = temp_dir("mjpeg");
    let path = dir.join("cam.mjpg");
    let a = jpeg(&scene(64, 48, 0));
    let b = jpeg(&scene(48, 64, 1));
    std::fs::write(&path, [a.clone(), a.clone(), b, a].concat()).unwrap();
    let source = open(&path).unwrap();
    assert_eq!(
        (source.kind(), source.frame_rate()),
        (VideoKind::Mjpeg, None)
    );
    let items: Vec<_> = source.collect();
    assert_eq!(items.len(), 4);
    assert!(items[0].is_ok() && items[1].is_ok() && items[3].is_ok());
    let err = items[2].as_ref().unwrap_err();
    assert_eq!(
        err.to_string(),
        format!(
            "{}: frame 2: size 48x64 differs from the first frame's 64x48",
            path.display()
        )
    );
    assert_eq!(items[3].as_ref().unwrap().index, 3);
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn frames_under_32x32_are_errors_and_do_not_set_the_size() {
    let small = jpeg(&scene(16, 16, 0));
    let good = jpeg(&scene(32, 32, 0));
    let items: Vec<_> =
        VideoSource::mjpeg(Cursor::new([small, good].concat()), "m.mjpeg").collect();
    assert!(matches!(
        &items[0],
        Err(VideoError::Frame {
            index: 0,
            problem: FrameProblem::TooSmall {
                width: 16,
                height: 16
            },
            ..
        })
    ));
    assert!(items[1].is_ok());
}

#[test]
fn frame_directory_opens_in_natural_order_and_checks_sizes() {
    let dir = temp_dir("dir");
    let mut w = FrameDirWriter::create(&dir).unwrap();
    let frames: Vec<_> = (0..3).map(|k| scene(40, 36, k)).collect();
    for f in &frames {
        w.write_frame(f).unwrap();
    }
    // Unpadded numbers sort numerically after the writer's frames 0..2.
    scene(40, 36, 9)
        .save_png(&dir.join("extra_10.png"))
        .unwrap();
    scene(36, 40, 0).save_png(&dir.join("extra_3.png")).unwrap();
    std::fs::write(dir.join("truth.csv"), "frame,presence\n").unwrap();
    let source = open(&dir).unwrap();
    assert_eq!(source.kind(), VideoKind::FrameDir);
    let items: Vec<_> = source.collect();
    assert_eq!(items.len(), 5);
    for (k, f) in frames.iter().enumerate() {
        assert_eq!(&items[k].as_ref().unwrap().image, f);
    }
    let msg = items[3].as_ref().unwrap_err().to_string();
    assert!(
        msg.ends_with("extra_3.png: frame 3: size 36x40 differs from the first frame's 40x36"),
        "{msg}"
    );
    assert_eq!(items[4].as_ref().unwrap().image, scene(40, 36, 9));
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn grey_inputs_come_out_as_equal_channels() {
    let grey = RgbImage::from_fn(32, 32, |x, y| {
        let g = ((x * 8 + y) % 256) as u8;
        [g, g, g]
    });
    let bytes = y4m_bytes(std::slice::from_ref(&grey), WriteChroma::Mono);
    let frame = VideoSource::y4m(Cursor::new(bytes), "g")
        .unwrap()
        .next()
        .unwrap()
        .unwrap();
    assert!(frame
        .image
        .data()
        .chunks_exact(3)
        .all(|p| p[0] == p[1] && p[1] == p[2]));
    assert!(max_diff(&frame.image, &grey) <= 1);
}

/// CPU time of this thread in seconds (Linux), so the timing is not skewed by other
/// processes sharing the cores; wall time where that is not available.
fn thread_cpu_s(wall: std::time::Instant) -> f64 {
    std::fs::read_to_string("/proc/thread-self/schedstat")
        .ok()
        .and_then(|s| s.split_whitespace().next()?.parse::<f64>().ok())
        .map_or_else(|| wall.elapsed().as_secs_f64(), |ns| ns * 1e-9)
}

/// Runs `f` `n` times and returns the CPU milliseconds per run.
fn cpu_ms_per_run(n: usize, mut f: impl FnMut()) -> f64 {
    let wall = std::time::Instant::now();
    let start = thread_cpu_s(wall);
    for _ in 0..n {
        f();
    }
    (thread_cpu_s(wall) - start) * 1000.0 / n as f64
}

/// Decode speed of the Y4M path at the robot's frame size. Run with
/// `cargo test --release --test video -- --ignored --nocapture y4m_decode_speed`.
#[test]
#[ignore = "timing, not a check; run on demand"]
fn y4m_decode_speed() {
    let frames: Vec<_> = (0..4).map(|k| scene(320, 240, k)).collect();
    let planes_444 = y4m_bytes(&frames, WriteChroma::C444);
    // A 4:2:0 stream with the same luma and neutral chroma, as ffmpeg pipes usually are.
    let mut s420 = b"YUV4MPEG2 W320 H240 F30:1 C420jpeg\n".to_vec();
    for _ in 0..4 {
        s420.extend_from_slice(b"FRAME\n");
        s420.extend((0..320 * 240).map(|i| (i % 220 + 16) as u8));
        s420.extend((0..2 * 160 * 120).map(|i| (i % 200 + 20) as u8));
    }
    for (name, one_pass) in [("444", planes_444), ("420jpeg", s420)] {
        let reps = 500;
        let stream: Vec<u8> = {
            let header_end = one_pass.iter().position(|&b| b == b'\n').unwrap() + 1;
            let mut s = one_pass[..header_end].to_vec();
            for _ in 0..reps / 4 {
                s.extend_from_slice(&one_pass[header_end..]);
            }
            s
        };
        let mut n = 0;
        let mut input = Some(stream);
        let ms = cpu_ms_per_run(1, || {
            let stream = input.take().unwrap();
            n = Y4mReader::new(Cursor::new(stream), "bench")
                .unwrap()
                .map(Result::unwrap)
                .count();
        }) / n as f64;
        println!("y4m {name} 320x240 through the reader: {ms:.4} ms/frame (CPU) over {n} frames");
        let mut reader = Y4mReader::new(Cursor::new(one_pass.clone()), "bench").unwrap();
        let header = reader.header().clone();
        reader.next().unwrap().unwrap();
        let frame_start = one_pass.windows(6).position(|w| w == b"FRAME\n").unwrap() + 6;
        let planes = &one_pass[frame_start..frame_start + header.frame_len()];
        let convert = odbot::video::y4m::YuvToRgb::new(header.range);
        let ms = cpu_ms_per_run(reps, || {
            std::hint::black_box(
                convert
                    .decode(&header, std::hint::black_box(planes))
                    .unwrap(),
            );
        });
        println!("y4m {name} 320x240 conversion alone: {ms:.4} ms/frame (CPU)");
    }
    let one = jpeg(&scene(320, 240, 0));
    let stream: Vec<u8> = std::iter::repeat_n(one, 200).flatten().collect();
    let mut n = 0;
    let mut input = Some(stream);
    let ms = cpu_ms_per_run(1, || {
        n = MjpegReader::new(Cursor::new(input.take().unwrap()), "bench")
            .map(Result::unwrap)
            .count()
    }) / n as f64;
    println!("mjpeg 320x240: {ms:.4} ms/frame (CPU) over {n} frames");
}

fn valid_y4m_stream() -> Vec<u8> {
    let mut s = b"YUV4MPEG2 W33 H32 F25:1 C420jpeg\n".to_vec();
    for k in 0..3u8 {
        s.extend_from_slice(b"FRAME\n");
        s.extend(std::iter::repeat_n(
            k.wrapping_mul(40),
            33 * 32 + 2 * 17 * 16,
        ));
    }
    s
}

fn valid_mjpeg_stream() -> Vec<u8> {
    let a = jpeg(&scene(32, 32, 0));
    [a.clone(), b"xyz".to_vec(), a].concat()
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(200))]

    #[test]
    fn y4m_never_panics_on_random_bytes(bytes in proptest::collection::vec(any::<u8>(), 0..600), with_header in any::<bool>()) {
        let mut input = if with_header { b"YUV4MPEG2 W32 H32 Cmono\n".to_vec() } else { Vec::new() };
        input.extend(bytes);
        if let Ok(reader) = Y4mReader::new(Cursor::new(input), "p") {
            for _ in reader.take(100) {}
        }
    }

    #[test]
    fn y4m_header_parser_never_panics(line in proptest::collection::vec(any::<u8>(), 0..200)) {
        let mut input = b"YUV4MPEG2 ".to_vec();
        input.extend(line);
        let _ = odbot::video::y4m::Y4mHeader::parse(&input);
    }

    #[test]
    fn y4m_truncation_delivers_the_complete_frames_then_names_the_cut_one(cut in 0usize..4000) {
        let full = valid_y4m_stream();
        let header_len = full.iter().position(|&b| b == b'\n').unwrap() + 1;
        let frame_len = 6 + 33 * 32 + 2 * 17 * 16;
        let cut = cut.min(full.len());
        let input = full[..cut].to_vec();
        match Y4mReader::new(Cursor::new(input), "cut.y4m") {
            Err(e) => prop_assert!(cut < header_len, "{}", e),
            Ok(reader) => {
                let items: Vec<_> = reader.collect();
                let complete = (cut - header_len) / frame_len;
                let ok = items.iter().take_while(|r| r.is_ok()).count();
                prop_assert_eq!(ok, complete);
                if (cut - header_len) % frame_len != 0 {
                    prop_assert_eq!(items.len(), complete + 1);
                    let err = items[complete].as_ref().unwrap_err();
                    prop_assert_eq!(err.frame_index(), Some(complete as u64));
                    let prefix = format!("cut.y4m: frame {}: ", complete);
                    prop_assert!(err.to_string().starts_with(&prefix));
                } else {
                    prop_assert_eq!(items.len(), complete);
                }
            }
        }
    }

    #[test]
    fn mjpeg_never_panics_on_random_bytes(bytes in proptest::collection::vec(any::<u8>(), 0..2000)) {
        let n = bytes.len();
        let items = MjpegReader::new(Cursor::new(bytes), "p").take(n + 2).count();
        // Every item consumes at least one byte, so the stream ends.
        prop_assert!(items <= n + 1);
    }

    #[test]
    fn mjpeg_never_panics_on_mutated_or_truncated_frames(
        edits in proptest::collection::vec((any::<prop::sample::Index>(), any::<u8>()), 0..12),
        cut in any::<prop::sample::Index>(),
    ) {
        let mut bytes = valid_mjpeg_stream();
        for (at, value) in edits {
            let i = at.index(bytes.len());
            bytes[i] = value;
        }
        bytes.truncate(cut.index(bytes.len() + 1));
        let n = bytes.len();
        let items = MjpegReader::new(Cursor::new(bytes), "p").take(n + 2).count();
        prop_assert!(items <= n + 1);
    }

    #[test]
    fn splitter_finds_the_same_frames_whatever_the_read_sizes(chunk in 1usize..300) {
        let stream = valid_mjpeg_stream();
        let mut splitter = JpegSplitter::new();
        let mut buf = Vec::new();
        let mut fed = 0;
        let mut frames = Vec::new();
        loop {
            match splitter.split(&buf, fed == stream.len()) {
                Split::Skip(n) => { buf.drain(..n); }
                Split::NeedMore => {
                    let end = (fed + chunk).min(stream.len());
                    buf.extend_from_slice(&stream[fed..end]);
                    fed = end;
                }
                Split::Frame(span) => { frames.push(span.len); buf.drain(..span.len); }
                Split::Broken { reason, .. } => prop_assert!(false, "{}", reason),
                Split::End => break,
            }
        }
        let one = jpeg(&scene(32, 32, 0)).len();
        prop_assert_eq!(frames, vec![one, one]);
    }
}

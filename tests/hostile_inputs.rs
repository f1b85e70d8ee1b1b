//! Hostile inputs through the `odbot` binary (issue #18): frame directories with file names
//! of any Unicode, images whose headers declare 16384x16384 (decompression bombs), an MJPEG
//! file without any JPEG in it, and configurations with values that used to panic. Each
//! must end as interfaces.md says: exit 0, 1 or 2 with a message naming the file (and frame
//! or key), never a panic (101), never more than 256 MiB resident.

use odbot::vision::RgbImage;
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

mod scratch;
/// A fresh, empty directory for one test.
use scratch::fresh_dir as temp_dir;

/// How a run of the binary ended.
struct Run {
    /// The exit code; `None` when a signal ended it.
    code: Option<i32>,
    stderr: String,
    stdout: String,
    /// Peak resident set of the child, from `wait4`'s rusage (kernel accounting, KiB).
    max_rss_kib: i64,
    elapsed: Duration,
}

/// Runs `odbot args` as a child and reaps it with `wait4`, which reports that child's own
/// peak resident set (not the test process's or another test's).
fn run_measured(args: &[&std::ffi::OsStr], dir: &Path) -> Run {
    let out_path = dir.join("stdout.txt");
    let err_path = dir.join("stderr.txt");
    let t0 = Instant::now();
    let child = Command::new(env!("CARGO_BIN_EXE_odbot"))
        .args(args)
        .stdin(Stdio::null())
        .stdout(std::fs::File::create(&out_path).unwrap())
        .stderr(std::fs::File::create(&err_path).unwrap())
        .spawn()
        .expect("run odbot");
    let pid = child.id() as libc::pid_t;
    let mut status: libc::c_int = 0;
    // SAFETY: `rusage` is plain data the kernel fills; `status` and `usage` outlive the
    // call; `pid` is our own unreaped child (std's `Child` is dropped without waiting).
    let mut usage: libc::rusage = unsafe { std::mem::zeroed() };
    let reaped = unsafe { libc::wait4(pid, &mut status, 0, &mut usage) };
    let elapsed = t0.elapsed();
    assert_eq!(reaped, pid, "wait4: {}", std::io::Error::last_os_error());
    drop(child);
    let code = libc::WIFEXITED(status).then(|| libc::WEXITSTATUS(status));
    Run {
        code,
        stderr: std::fs::read_to_string(&err_path).unwrap(),
        stdout: std::fs::read_to_string(&out_path).unwrap(),
        max_rss_kib: usage.ru_maxrss,
        elapsed,
    }
}

fn presence(input: &Path, dir: &Path) -> Run {
    run_measured(&["presence".as_ref(), input.as_os_str()], dir)
}

/// A 320x240 test frame, different per `k`.
fn frame(k: u8) -> RgbImage {
    RgbImage::from_fn(320, 240, move |x, y| {
        [(x as u8).wrapping_add(k), (y as u8), k.wrapping_mul(40)]
    })
}

#[test]
fn presence_on_frame_files_named_in_any_unicode_reads_them_in_number_order() {
    let dir = temp_dir("unicode");
    let frames = dir.join("frames");
    std::fs::create_dir_all(&frames).unwrap();
    // Multibyte characters before, inside and after the digit runs.
    let names = ["é1.png", "ü2é.png", "日本3語.png", "🦀04.png"];
    for (k, name) in names.iter().enumerate() {
        frame(k as u8).save_png(&frames.join(name)).unwrap();
    }
    #[cfg(unix)]
    {
        use std::os::unix::ffi::OsStrExt;
        // Not UTF-8 at all: must not panic either; it is frame 5.
        let name = std::ffi::OsStr::from_bytes(b"\xFF\xFE5.png");
        frame(5).save_png(&frames.join(name)).unwrap();
    }
    let run = presence(&frames, &dir);
    assert_eq!(run.code, Some(0), "{}", run.stderr);
    let rows: Vec<&str> = run.stdout.lines().skip(1).collect();
    let expected = if cfg!(unix) { 5 } else { 4 };
    assert_eq!(rows.len(), expected, "{}", run.stdout);
    for (k, row) in rows.iter().enumerate() {
        assert!(row.starts_with(&format!("{k},")), "{row}");
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

/// A real PNG bomb: a grey 16384x16384 image of zeros, which compresses to a few hundred
/// KiB and decodes to 256 MiB of pixels (more in the decoder's working buffers).
fn png_bomb() -> Vec<u8> {
    use image::ImageEncoder;
    let side = 16384u32;
    // Zeroed pages: the encoder reads them without the test process committing 256 MiB.
    let pixels = vec![0u8; (side * side) as usize];
    let mut png = Vec::new();
    image::codecs::png::PngEncoder::new_with_quality(
        &mut png,
        image::codecs::png::CompressionType::Fast,
        image::codecs::png::FilterType::NoFilter,
    )
    .write_image(&pixels, side, side, image::ExtendedColorType::L8)
    .unwrap();
    png
}

/// A few-KiB PNG (a 64x64 grey image) whose IHDR is patched to declare 16384x16384, CRC
/// fixed up.
fn patched_png() -> Vec<u8> {
    use image::ImageEncoder;
    let mut png = Vec::new();
    let grey: Vec<u8> = (0..64 * 64).map(|i| (i * 7 % 251) as u8).collect();
    image::codecs::png::PngEncoder::new(&mut png)
        .write_image(&grey, 64, 64, image::ExtendedColorType::L8)
        .unwrap();
    // Signature (8), chunk length (4), "IHDR" (4), width (4), height (4), ..., CRC of
    // type + data (bytes 12..29) at 29..33.
    png[16..24].copy_from_slice(&[0, 0, 0x40, 0, 0, 0, 0x40, 0]);
    let crc = crc32fast::hash(&png[12..29]);
    png[29..33].copy_from_slice(&crc.to_be_bytes());
    png
}

/// A small grey JPEG whose frame header (SOF0) is patched to declare 16384x16384.
fn jpeg_bomb() -> Vec<u8> {
    let mut jpeg = Vec::new();
    let grey = vec![100u8; 64 * 64];
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut jpeg, 90)
        .encode(&grey, 64, 64, image::ExtendedColorType::L8)
        .unwrap();
    let sof = jpeg
        .windows(2)
        .position(|m| m == [0xFF, 0xC0])
        .expect("baseline SOF0");
    // SOF0: marker, length (2), precision (1), height (2), width (2).
    jpeg[sof + 5..sof + 9].copy_from_slice(&[0x40, 0x00, 0x40, 0x00]);
    jpeg
}

/// The bound the systemd unit sets (`MemoryMax=256M`).
const MAX_RSS_KIB: i64 = 256 * 1024;

fn assert_refused_quickly_in_bounded_memory(run: &Run, names: &str) {
    assert_eq!(run.code, Some(2), "exit code; stderr: {}", run.stderr);
    assert!(run.stderr.contains(names), "{}", run.stderr);
    assert!(
        run.stderr
            .contains("frame 0: size 16384x16384 exceeds the largest accepted 4096x4096"),
        "{}",
        run.stderr
    );
    assert!(
        run.max_rss_kib < MAX_RSS_KIB,
        "peak RSS {} KiB, bound {MAX_RSS_KIB} KiB",
        run.max_rss_kib
    );
    assert!(run.elapsed < Duration::from_secs(10), "{:?}", run.elapsed);
}

#[test]
fn images_declaring_16384x16384_are_refused_before_decoding_in_bounded_memory() {
    let dir = temp_dir("bombs");
    let png = png_bomb();
    assert!(png.len() < 2 << 20, "the PNG bomb is {} bytes", png.len());
    let jpeg = jpeg_bomb();
    assert!(
        jpeg.len() < 8 << 10,
        "the JPEG bomb is {} bytes",
        jpeg.len()
    );

    let png_dir = dir.join("png");
    std::fs::create_dir_all(&png_dir).unwrap();
    std::fs::write(png_dir.join("frame_0.png"), &png).unwrap();
    let run = presence(&png_dir, &dir);
    eprintln!(
        "PNG bomb ({} bytes): exit {:?}, peak RSS {} KiB, {:?}",
        png.len(),
        run.code,
        run.max_rss_kib,
        run.elapsed
    );
    assert_refused_quickly_in_bounded_memory(&run, "frame_0.png");

    let patched = patched_png();
    assert!(patched.len() < 8 << 10, "{} bytes", patched.len());
    let patched_dir = dir.join("patched");
    std::fs::create_dir_all(&patched_dir).unwrap();
    std::fs::write(patched_dir.join("f_1.png"), &patched).unwrap();
    let run = presence(&patched_dir, &dir);
    assert_refused_quickly_in_bounded_memory(&run, "f_1.png");

    let jpeg_dir = dir.join("jpeg");
    std::fs::create_dir_all(&jpeg_dir).unwrap();
    std::fs::write(jpeg_dir.join("frame_0.jpg"), &jpeg).unwrap();
    let run = presence(&jpeg_dir, &dir);
    eprintln!(
        "JPEG bomb ({} bytes) in a directory: exit {:?}, peak RSS {} KiB, {:?}",
        jpeg.len(),
        run.code,
        run.max_rss_kib,
        run.elapsed
    );
    assert_refused_quickly_in_bounded_memory(&run, "frame_0.jpg");

    let mjpeg = dir.join("bomb.mjpeg");
    std::fs::write(&mjpeg, &jpeg).unwrap();
    let run = presence(&mjpeg, &dir);
    eprintln!(
        "JPEG bomb in an MJPEG file: exit {:?}, peak RSS {} KiB, {:?}",
        run.code, run.max_rss_kib, run.elapsed
    );
    assert_refused_quickly_in_bounded_memory(&run, "bomb.mjpeg");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn a_y4m_header_declaring_16384x16384_is_refused_in_bounded_memory() {
    let dir = temp_dir("y4m");
    let path = dir.join("huge.y4m");
    let mut bytes = b"YUV4MPEG2 W16384 H16384 F25:1 C444\nFRAME\n".to_vec();
    bytes.extend_from_slice(&[0u8; 4096]);
    std::fs::write(&path, bytes).unwrap();
    let run = presence(&path, &dir);
    assert_eq!(run.code, Some(2), "{}", run.stderr);
    assert!(
        run.stderr.contains("huge.y4m: bad Y4M stream header")
            && run.stderr.contains("outside 1..4096"),
        "{}",
        run.stderr
    );
    assert!(run.max_rss_kib < MAX_RSS_KIB, "{} KiB", run.max_rss_kib);
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn presence_on_video_files_without_any_frame_exits_2_naming_the_file() {
    let dir = temp_dir("empty");
    let cases: [(&str, &[u8], &str); 3] = [
        (
            "text.mjpeg",
            b"no JPEG in here, only a lone \xFF\xD8 and text\n",
            "MJPEG",
        ),
        ("zero.mjpg", b"", "MJPEG"),
        (
            "header_only.y4m",
            b"YUV4MPEG2 W320 H240 F25:1 C444\n",
            "Y4M",
        ),
    ];
    for (name, bytes, kind) in cases {
        let path = dir.join(name);
        std::fs::write(&path, bytes).unwrap();
        let run = presence(&path, &dir);
        assert_eq!(run.code, Some(2), "{name}: {}", run.stderr);
        let want = format!("{}: no frame at all in this {kind} input", path.display());
        assert!(run.stderr.contains(&want), "{name}: {}", run.stderr);
        // Only the CSV header: nothing was made up.
        assert_eq!(run.stdout.lines().count(), 1, "{}", run.stdout);
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn configured_values_that_used_to_panic_exit_2_naming_the_key() {
    let dir = temp_dir("config");
    for (key, value) in [
        ("control.rate_hz", "1e300"),
        ("control.rate_hz", "1e-30"),
        ("log.summary_period_s", "1e300"),
        ("mqtt.route_period_s", "1e300"),
        ("camera.fps", "1e-30"),
        ("failsafe.perception_deadline_ms", "nan"),
    ] {
        let set = format!("{key}={value}");
        let run = run_measured(&["run".as_ref(), "--set".as_ref(), set.as_ref()], &dir);
        assert_eq!(run.code, Some(2), "{set}: {}", run.stderr);
        assert!(
            run.stderr.contains(&format!("  {key}: ")),
            "{set}: {}",
            run.stderr
        );
        assert!(!run.stderr.contains("panicked"), "{set}: {}", run.stderr);
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

//! Replays the fuzzing corpus (`fuzz/corpus/<target>/`, the minimised inputs AFL++ kept) and
//! every input that once crashed a target (`fuzz/regressions/<target>/`) through the same
//! target functions the harnesses run (fuzz/targets.rs): none may panic. Seconds, not the
//! fuzzing itself (fuzz/README.md has how to run a campaign).

use std::path::{Path, PathBuf};

#[allow(dead_code)]
#[path = "../fuzz/targets.rs"]
mod targets;

fn inputs(dir: &Path) -> Vec<PathBuf> {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return Vec::new();
    };
    let mut files: Vec<PathBuf> = entries
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.is_file())
        .collect();
    files.sort();
    files
}

#[test]
fn every_kept_fuzz_input_and_past_crash_runs_without_a_panic() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("fuzz");
    let mut failures = Vec::new();
    for (name, target) in targets::TARGETS {
        let corpus = inputs(&root.join("corpus").join(name));
        // An empty corpus would make this test pass on nothing.
        assert!(
            corpus.len() >= 5,
            "fuzz/corpus/{name} has {} inputs",
            corpus.len()
        );
        let regressions = inputs(&root.join("regressions").join(name));
        for path in corpus.iter().chain(&regressions) {
            let data = std::fs::read(path).expect("readable corpus file");
            if std::panic::catch_unwind(|| target(&data)).is_err() {
                failures.push(path.display().to_string());
            }
        }
    }
    assert!(failures.is_empty(), "inputs that panic: {failures:#?}");
}

/// AFL++'s first find (fuzz/README.md): JPEGs on which the JPEG decoder (zune-jpeg 0.5.15)
/// panics in its IDCT. Each costs its own frame, named in the error, and the stream goes on.
#[test]
fn a_jpeg_that_panics_the_decoder_is_one_corrupt_frame_and_the_next_one_decodes() {
    use odbot::video::mjpeg::MjpegReader;

    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("fuzz");
    let good = std::fs::read(root.join("corpus/mjpeg/grey.mjpeg")).expect("seed JPEG");
    let hostile = inputs(&root.join("regressions/mjpeg"));
    assert!(!hostile.is_empty());
    for path in hostile {
        let mut stream = std::fs::read(&path).expect("regression input");
        stream.extend_from_slice(&good);
        let frames: Vec<_> = MjpegReader::new(std::io::Cursor::new(stream), "hostile.mjpeg")
            .take(16)
            .collect();
        let first = frames.first().expect("a frame result");
        let err = first.as_ref().expect_err("the hostile JPEG is refused");
        assert_eq!(err.frame_index(), Some(0), "{err}");
        assert!(err.to_string().contains("hostile.mjpeg: frame 0"), "{err}");
        let last = frames.last().expect("a frame result");
        let image = &last.as_ref().expect("the good JPEG after it decodes").image;
        assert_eq!(
            (image.width(), image.height()),
            (8, 8),
            "{}",
            path.display()
        );
    }
}

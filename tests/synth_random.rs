//! `odbot synth random` through the binary: the layout it writes (frames, labels.txt,
//! truth.csv, spec.json, index.csv) is what the library renders in-process and what
//! `odbot presence --truth` reads; bad arguments exit 2, an unwritable output 1.

use odbot::synth::random::{self, SequenceKind, SequenceRenderer, SequenceSpec};
use odbot::vision::RgbImage;
use std::path::Path;
use std::process::{Command, Output};

fn odbot(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_odbot"))
        .args(args)
        .output()
        .expect("run odbot")
}

mod scratch;
use scratch::path as tmp;

fn lines(path: &Path) -> Vec<String> {
    std::fs::read_to_string(path)
        .unwrap_or_else(|e| panic!("{}: {e}", path.display()))
        .lines()
        .map(str::to_owned)
        .collect()
}

#[test]
fn writes_labelled_sequences_that_match_the_library_and_presence_reads() {
    let out = tmp("set");
    let dir = out.to_str().unwrap();
    let run = odbot(&[
        "synth", "random", "--seed", "11", "--count", "2", "--out", dir, "--jobs", "2",
    ]);
    let stderr = String::from_utf8_lossy(&run.stderr);
    assert!(run.status.success(), "{stderr}");
    assert!(stderr.contains("[2/2]"), "progress: {stderr}");

    let index = lines(&out.join("index.csv"));
    assert_eq!(index[0], "name,kind,primary_nuisance,frames");
    assert_eq!(index[1], "seq_0000,approach,none,91");
    assert_eq!(index[2], "seq_0001,pass_by,none,91");
    assert_eq!(index.len(), 3);

    for (i, kind) in [(0, SequenceKind::Approach), (1, SequenceKind::PassBy)] {
        let seq = out.join(format!("seq_{i:04}"));
        let spec: SequenceSpec =
            serde_json::from_str(&std::fs::read_to_string(seq.join("spec.json")).unwrap()).unwrap();
        assert_eq!(spec, random::spec(11, i), "spec.json is the spec");
        assert_eq!(spec.kind, kind);
        let pngs = std::fs::read_dir(&seq)
            .unwrap()
            .filter(|e| {
                e.as_ref()
                    .unwrap()
                    .path()
                    .extension()
                    .is_some_and(|x| x == "png")
            })
            .count();
        assert_eq!(pngs, 91);
        let labels = lines(&seq.join("labels.txt"));
        assert_eq!(labels.len(), 91, "one label per frame");
        let truth = lines(&seq.join("truth.csv"));
        assert_eq!(
            truth[0],
            "frame,presence,distance_m,collision,left_presence,right_presence"
        );
        assert_eq!(truth.len(), 92);
        for (label, row) in labels.iter().zip(&truth[1..]) {
            let cols: Vec<&str> = row.split(',').collect();
            assert_eq!(cols.len(), 6, "{row}");
            assert_eq!(label, cols[3], "labels.txt is the collision column");
        }
        match kind {
            // Collides over the last 1.75 m: frames 73..=90.
            SequenceKind::Approach => {
                assert_eq!(labels.iter().filter(|l| *l == "1").count(), 18);
                assert_eq!(labels[72], "0");
                assert_eq!(labels[73], "1");
            }
            _ => {
                assert!(labels.iter().all(|l| l == "0"));
                assert!(truth[1..].iter().all(|r| r.split(',').nth(2) == Some("")));
            }
        }
        // The frames on disk are the library's, rendered on another thread.
        let r = SequenceRenderer::new(&spec).unwrap();
        let disk = RgbImage::open(&seq.join("frame_000040.png")).unwrap();
        assert_eq!(disk, r.frame(40).unwrap(), "seq {i} frame 40");
    }

    // The existing reader takes the directory and its truth.csv.
    let seq = out.join("seq_0000");
    let presence = odbot(&[
        "presence",
        seq.to_str().unwrap(),
        "--truth",
        seq.join("truth.csv").to_str().unwrap(),
        "--csv",
        tmp("presence.csv").to_str().unwrap(),
    ]);
    let stdout = String::from_utf8_lossy(&presence.stdout);
    assert!(
        presence.status.success(),
        "{}",
        String::from_utf8_lossy(&presence.stderr)
    );
    assert!(stdout.contains("frames 91"), "{stdout}");
}

#[test]
fn bad_arguments_exit_2_and_an_unwritable_output_exits_1() {
    let dir = tmp("unused");
    let dir = dir.to_str().unwrap();
    for (args, names) in [
        (
            vec!["synth", "random", "--count", "2", "--out", dir],
            "--seed",
        ),
        (
            vec![
                "synth", "random", "--seed", "1", "--count", "0", "--out", dir,
            ],
            "--count",
        ),
        (
            vec![
                "synth", "random", "--seed", "1", "--count", "2", "--jobs", "0", "--out", dir,
            ],
            "--jobs",
        ),
        (
            vec![
                "synth", "random", "--seed", "1", "--count", "2", "--out", dir, "--truth", "t.csv",
            ],
            "--truth",
        ),
        (vec!["synth", "c", "--out", dir], "--truth"),
        (
            vec![
                "synth", "c", "--out", dir, "--truth", "t.csv", "--count", "3",
            ],
            "--count",
        ),
    ] {
        let out = odbot(&args);
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{args:?}: {err}");
        assert!(err.contains(names), "{args:?}: {err}");
    }
    assert!(!Path::new(dir).exists(), "nothing written on bad arguments");
    let out = odbot(&[
        "synth",
        "random",
        "--seed",
        "1",
        "--count",
        "1",
        "--out",
        "/proc/odbot-synth-random",
    ]);
    assert_eq!(out.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&out.stderr).contains("/proc/odbot-synth-random"));
}

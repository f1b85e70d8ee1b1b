//! The thesis' offline method end to end through the `odbot` binary: synthetic videos C, D and
//! E are written, their presence estimated with the shipped model and compared with the
//! desired presence (thesis chapter 10: MSE at most 0.005 on C and 0.01 on D; on E the
//! estimate follows the growing trend), and a corrupt frame is handled as interfaces.md says.

use std::path::{Path, PathBuf};
use std::process::Command;

fn odbot(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_odbot"))
        .args(args)
        .output()
        .expect("run odbot")
}

mod scratch;
use scratch::path as tmp;

/// Writes video `kind` as PNG frames, runs presence on it, returns (MSE, correlation).
fn presence_of(kind: &str) -> (f64, f64, PathBuf) {
    let frames = tmp(&format!("video-{kind}"));
    let truth = tmp(&format!("truth-{kind}.csv"));
    let csv = tmp(&format!("presence-{kind}.csv"));
    let out = odbot(&[
        "synth",
        kind,
        "--out",
        frames.to_str().unwrap(),
        "--truth",
        truth.to_str().unwrap(),
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let out = odbot(&[
        "presence",
        frames.to_str().unwrap(),
        "--truth",
        truth.to_str().unwrap(),
        "--csv",
        csv.to_str().unwrap(),
        "--model",
        "thesis",
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let stdout = String::from_utf8_lossy(&out.stdout);
    let grab = |key: &str| -> f64 {
        let i = stdout
            .find(key)
            .unwrap_or_else(|| panic!("{key} in {stdout}"))
            + key.len();
        stdout[i..]
            .split_whitespace()
            .next()
            .unwrap()
            .trim_end_matches(',')
            .parse()
            .unwrap()
    };
    (grab("MSE "), grab("correlation "), csv)
}

fn rows(csv: &Path) -> Vec<Vec<f64>> {
    let text = std::fs::read_to_string(csv).unwrap();
    let mut lines = text.lines();
    assert_eq!(
        lines.next(),
        Some("frame,presence,dcd_ref,dcd_whole,htd_ref,ehd_ref,ehd_amount")
    );
    lines
        .map(|l| l.split(',').map(|v| v.parse().unwrap()).collect())
        .collect()
}

#[test]
fn training_video_c_and_test_video_d_meet_the_thesis_mse() {
    let (mse_c, corr_c, csv_c) = presence_of("c");
    assert!(mse_c <= 0.005, "MSE on C {mse_c}");
    assert!(corr_c > 0.99, "correlation on C {corr_c}");
    let (mse_d, _, _) = presence_of("d");
    assert!(mse_d <= 0.01, "MSE on D {mse_d}");
    let rows = rows(&csv_c);
    assert_eq!(rows.len(), 153);
    for (i, r) in rows.iter().enumerate() {
        assert_eq!(r[0], i as f64);
        assert!((0.0..=1.0).contains(&r[1]), "presence {}", r[1]);
        assert!(r.iter().all(|v| v.is_finite()));
    }
    // The first frame is the reference: its reference distances are 0.
    assert_eq!((rows[0][2], rows[0][4], rows[0][5]), (0.0, 0.0, 0.0));
}

#[test]
fn untextured_video_e_follows_the_growing_trend() {
    let (mse_e, corr_e, _) = presence_of("e");
    // Thesis figure 66: the obstacle is detected with an error in its size.
    assert!(corr_e > 0.9, "correlation on E {corr_e}");
    assert!(mse_e < 0.05, "MSE on E {mse_e}");
}

#[test]
fn a_truncated_frame_keeps_the_rows_before_it_and_exits_2_naming_it() {
    let y4m = tmp("truncated.y4m");
    let truth = tmp("truncated-truth.csv");
    let out = odbot(&[
        "synth",
        "c",
        "--out",
        y4m.to_str().unwrap(),
        "--truth",
        truth.to_str().unwrap(),
    ]);
    assert!(out.status.success());
    // Keep the header and 5 frames, then half of the 6th.
    let bytes = std::fs::read(&y4m).unwrap();
    let header_len = bytes.iter().position(|&b| b == b'\n').unwrap() + 1;
    let frame_len = 6 + 320 * 240 * 3;
    std::fs::write(&y4m, &bytes[..header_len + 5 * frame_len + frame_len / 2]).unwrap();
    let csv = tmp("truncated.csv");
    let out = odbot(&[
        "presence",
        y4m.to_str().unwrap(),
        "--csv",
        csv.to_str().unwrap(),
    ]);
    assert_eq!(out.status.code(), Some(2));
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("frame 5"), "{stderr}");
    assert_eq!(rows(&csv).len(), 5);
}

#[test]
fn unreadable_input_and_bad_options_are_usage_errors() {
    let out = odbot(&["presence", "/nonexistent/video.y4m"]);
    assert_eq!(out.status.code(), Some(2));
    let out = odbot(&["presence", "-", "--zero", "shape"]);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("shape"));
}

#[test]
fn refreshing_the_reference_compares_with_recent_obstacle_free_frames() {
    let frames = tmp("refresh-video");
    let truth = tmp("refresh-truth.csv");
    let out = odbot(&[
        "synth",
        "d",
        "--out",
        frames.to_str().unwrap(),
        "--truth",
        truth.to_str().unwrap(),
    ]);
    assert!(out.status.success());
    let run = |extra: &[&str], name: &str| {
        let csv = tmp(name);
        let mut args = vec![
            "presence",
            frames.to_str().unwrap(),
            "--csv",
            csv.to_str().unwrap(),
        ];
        args.extend_from_slice(extra);
        let out = odbot(&args);
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        rows(&csv)
    };
    let fixed = run(&[], "fixed.csv");
    // Every frame counts as obstacle-free and becomes the next frame's reference: the
    // reference distances then measure frame-to-frame change only, far below the growth
    // against the first frame.
    let refreshed = run(&["--refresh-reference", "1.0:1"], "refreshed.csv");
    let last = |r: &[Vec<f64>]| r[r.len() - 1][5];
    assert!(
        last(&refreshed) < 0.5 * last(&fixed),
        "{} vs {}",
        last(&refreshed),
        last(&fixed)
    );
    let out = odbot(&[
        "presence",
        frames.to_str().unwrap(),
        "--refresh-reference",
        "2:0",
    ]);
    assert_eq!(out.status.code(), Some(2));
}

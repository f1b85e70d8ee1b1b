//! `odbot report --quick`: the page a researcher opens. It must have every section of issue
//! 20, link only figures that exist and open (SVG documents, PNG images), and carry no
//! number that is not finite; an output directory that cannot be made is a failure at run
//! time (exit 1). Runs the real binary once; a quick run takes about 10 s in the test profile.

use std::path::Path;
use std::process::Command;

mod scratch;

/// The headings the page must have: the sections, each with its thesis reference.
const SECTIONS: [&str; 9] = [
    "## Thesis vs odbot",
    "## Training (thesis chapter 8, section 8.1.6)",
    "### Best network per hidden size (figures 33-40)",
    "## Presence on the videos (thesis chapter 10)",
    "## Descriptor contributions (thesis sections 10.3.6 and 10.3.8)",
    "## SCD in place of DCD (thesis section 5.4.1.6, future work item 1)",
    "## Table 6: obstacle avoidance (thesis sections 9.4-9.5)",
    "### Predicted obstacle positions and the prediction error (figures 41, 45, 49, 50)",
    "## The thesis model and the robust default side by side",
];

/// Figure files a Markdown page links with `![...](file)`.
fn markdown_figures(md: &str) -> Vec<String> {
    md.match_indices("](")
        .filter_map(|(i, _)| {
            let rest = &md[i + 2..];
            rest.find(')').map(|end| rest[..end].to_string())
        })
        .collect()
}

/// Figure files an HTML page links with `<img src="file"`.
fn html_figures(html: &str) -> Vec<String> {
    html.match_indices("<img src=\"")
        .filter_map(|(i, m)| {
            let rest = &html[i + m.len()..];
            rest.find('"').map(|end| rest[..end].to_string())
        })
        .collect()
}

/// Checks a figure file: an SVG document whose tags balance, or a PNG with its signature and
/// its IHDR chunk first.
fn check_figure(path: &Path) {
    let bytes = std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    assert!(!bytes.is_empty(), "{} is empty", path.display());
    match path.extension().and_then(|e| e.to_str()) {
        Some("svg") => {
            let text = String::from_utf8(bytes).expect("an SVG is UTF-8 text");
            let start = text.find("<svg").expect("an <svg> element");
            assert!(text.trim_end().ends_with("</svg>"), "{}", path.display());
            // Every element opened is closed: count opening tags against closing and
            // self-closing ones (after the XML prolog).
            let body = &text[start..];
            let opens = body.matches('<').count() - body.matches("</").count();
            let closes = body.matches("</").count() + body.matches("/>").count();
            assert_eq!(opens, closes, "{}: unbalanced tags", path.display());
        }
        Some("png") => {
            assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n", "{}", path.display());
            assert_eq!(&bytes[12..16], b"IHDR", "{}", path.display());
        }
        other => panic!("{}: unexpected figure type {other:?}", path.display()),
    }
}

/// Every number in `text`: runs of digits with an optional point, exponent and sign (section
/// references like 10.3.6 left out).
fn numbers(text: &str) -> Vec<String> {
    let mut out = Vec::new();
    let b = text.as_bytes();
    let mut i = 0;
    while i < b.len() {
        if b[i].is_ascii_digit() {
            let start = if i > 0 && b[i - 1] == b'-' { i - 1 } else { i };
            let mut j = i;
            while j < b.len() && (b[j].is_ascii_digit() || b[j] == b'.') {
                j += 1;
            }
            if j + 1 < b.len() && b[j] == b'e' && (b[j + 1] == b'-' || b[j + 1].is_ascii_digit()) {
                j += 2;
                while j < b.len() && b[j].is_ascii_digit() {
                    j += 1;
                }
            }
            let token = text[start..j].trim_end_matches('.');
            // "8.1.6" is a thesis section, not a number.
            if token.matches('.').count() <= 1 {
                out.push(token.to_string());
            }
            i = j;
        } else {
            i += 1;
        }
    }
    out
}

#[test]
fn a_quick_report_has_every_section_every_figure_and_only_finite_numbers() {
    let dir = scratch::fresh_dir("quick");
    let out = Command::new(env!("CARGO_BIN_EXE_odbot"))
        .args(["report", "--quick", "--out"])
        .arg(&dir)
        .output()
        .expect("run odbot report");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "odbot report failed: {err}");
    assert!(
        err.contains("[6/6]"),
        "progress reaches the last stage: {err}"
    );

    let md = std::fs::read_to_string(dir.join("report.md")).expect("report.md");
    let html = std::fs::read_to_string(dir.join("index.html")).expect("index.html");
    for s in SECTIONS {
        assert!(md.contains(&format!("\n{s}\n")), "report.md lacks {s:?}");
        let (level, text) = s.split_once(' ').expect("a heading");
        let tag = format!("<h{n}>{text}</h{n}>", n = level.len());
        assert!(html.contains(&tag), "index.html lacks {tag:?}");
    }

    let figures = markdown_figures(&md);
    assert_eq!(
        figures,
        html_figures(&html),
        "both pages show the same figures"
    );
    // Training, presence on six videos, the ablation, SCD, Table 6 with its camera frames,
    // the comparison.
    assert!(
        figures.len() >= 15,
        "{} figures: {figures:?}",
        figures.len()
    );
    assert!(
        figures
            .iter()
            .any(|f| f.starts_with("table6_frame_") && f.ends_with(".png")),
        "a camera frame at a turning point: {figures:?}"
    );
    for f in &figures {
        assert!(!f.contains('/'), "figures live beside the page: {f}");
        check_figure(&dir.join(f));
    }

    for (name, text) in [("report.md", &md), ("index.html", &html)] {
        for word in ["NaN", "inf"] {
            assert!(
                !text
                    .split(|c: char| !c.is_ascii_alphanumeric())
                    .any(|w| w == word),
                "{name} has a non-finite number ({word})"
            );
        }
    }
    let nums = numbers(&md);
    assert!(nums.len() > 200, "the report is made of numbers");
    for n in &nums {
        let v: f64 = n
            .parse()
            .unwrap_or_else(|_| panic!("{n:?} in report.md is not a number"));
        assert!(v.is_finite(), "{n} is not finite");
    }
    // The headline the README quotes: Table 6's prediction error next to the thesis' 30 cm.
    let headline = md
        .lines()
        .find(|l| l.contains("error of the predicted obstacle position"))
        .expect("the Table 6 headline row");
    assert!(headline.contains("0.30 m"), "{headline}");
}

#[test]
fn an_output_directory_that_cannot_be_made_is_a_runtime_failure() {
    // /proc refuses new directories even to root (CI runs as root).
    let out = Command::new(env!("CARGO_BIN_EXE_odbot"))
        .args(["report", "--quick", "--out", "/proc/odbot-report"])
        .output()
        .expect("run odbot report");
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(
        err.contains("/proc/odbot-report"),
        "names the directory: {err}"
    );
}

#[test]
fn the_number_scanner_reads_the_report_formats() {
    assert_eq!(
        numbers("MSE 1.00e-4, (2.67, -1.13) 0.30 m; 5-4-4-1, section 10.3.6."),
        vec!["1.00e-4", "2.67", "-1.13", "0.30", "5", "-4", "-4", "-1"]
    );
}

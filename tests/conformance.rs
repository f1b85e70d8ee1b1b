//! MPEG-7 conformance: `odbot descriptors IMG --json --htd-mode xm` must reproduce the golden
//! reference descriptors of every region of every image in `tests/fixtures/mpeg7-golden/` and
//! its `sizes/` folder, and
//! the library's matching functions every XM distance of `distances.csv`.

use odbot::vision::{dcd, ehd, htd, scd, Region, RgbImage};
use serde_json::Value;
use std::path::PathBuf;
use std::process::Command;

fn golden_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/mpeg7-golden")
}

/// The five 320 x 240 images, then the `sizes/` set: a 324 x 244 frame (sides that are not
/// multiples of 4, 61 px high top and bottom regions that the EHD upsamples) and a noisy frame
/// (DCD percentages next to a quantisation step).
const IMAGES: [&str; 7] = [
    "corridor_320x240",
    "flat_green_320x240",
    "pinknoise_320x240",
    "texture_320x240",
    "two_colors_320x240",
    "sizes/gravel_cardboard_box_216_324x244",
    "sizes/cmos_noise_green_notebook_162",
];

/// The fields the golden README marks as compared, per region.
const COMPARED: [&str; 9] = ["region", "x", "y", "w", "h", "dcd", "htd", "ehd", "scd"];

#[test]
fn descriptors_command_reproduces_every_golden_region() {
    let mut mismatches = Vec::new();
    for name in IMAGES {
        let png = golden_dir().join(format!("{name}.png"));
        let out = Command::new(env!("CARGO_BIN_EXE_odbot"))
            .args(["descriptors", "--json", "--htd-mode", "xm"])
            .arg(&png)
            .output()
            .expect("run odbot");
        assert!(
            out.status.success(),
            "{name}: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        let ours: Value = serde_json::from_slice(&out.stdout).expect("odbot prints JSON");
        let golden: Value = serde_json::from_str(
            &std::fs::read_to_string(golden_dir().join(format!("{name}.json"))).unwrap(),
        )
        .unwrap();
        let (ours, golden) = (&ours["regions"], &golden["regions"]);
        assert_eq!(
            ours.as_array().map(Vec::len),
            Some(6),
            "{name}: six regions"
        );
        for i in 0..6 {
            for field in COMPARED {
                let (o, g) = (&ours[i][field], &golden[i][field]);
                if o != g {
                    mismatches.push(format!(
                        "{name} {} {field}:\n  ours   {o}\n  golden {g}",
                        golden[i]["region"]
                    ));
                }
            }
        }
    }
    assert!(
        mismatches.is_empty(),
        "{} mismatches:\n{}",
        mismatches.len(),
        mismatches.join("\n")
    );
}

struct Described {
    dcd: dcd::DominantColor,
    ehd: ehd::EdgeHistogram,
    scd: scd::ScalableColor,
    htd: Option<htd::HomogeneousTexture>,
}

fn describe(image: &str, region: &str) -> Described {
    let img = RgbImage::open(&golden_dir().join(format!("{image}.png"))).unwrap();
    let region = Region::ALL
        .into_iter()
        .find(|r| r.name() == region)
        .unwrap();
    let view = img.crop(region.rect(img.width(), img.height()));
    Described {
        dcd: dcd::extract(&view, &dcd::DcdParams::default()),
        ehd: ehd::extract(&view),
        scd: scd::extract(&view),
        htd: htd::extract(&view, htd::HtdMode::Xm).ok(),
    }
}

fn close(ours: f64, golden: f64) -> bool {
    if golden == 0.0 {
        ours.abs() <= 1e-9
    } else {
        ((ours - golden) / golden).abs() <= 1e-6
    }
}

#[test]
fn matching_functions_reproduce_every_xm_distance() {
    let csv = std::fs::read_to_string(golden_dir().join("distances.csv")).unwrap();
    let mut lines = csv.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    let col = |n: &str| header.iter().position(|h| *h == n).unwrap();
    let mut checked = 0;
    let mut failures = Vec::new();
    for line in lines.filter(|l| !l.trim().is_empty()) {
        let f: Vec<&str> = line.split(',').collect();
        let a = describe(f[0], f[1]);
        let b = describe(f[2], f[3]);
        let mut check = |column: &str, ours: Option<f64>| {
            let cell = f[col(column)].trim();
            match (cell.is_empty(), ours) {
                (true, None) => {}
                (false, Some(o)) => {
                    let g: f64 = cell.parse().unwrap();
                    checked += 1;
                    if !close(o, g) {
                        failures.push(format!("{line}: {column} ours {o} golden {g}"));
                    }
                }
                (empty, o) => {
                    failures.push(format!("{line}: {column} golden empty={empty} ours {o:?}"))
                }
            }
        };
        let plain = dcd::DcdMatch {
            variance: false,
            spatial_coherency: false,
        };
        let var = dcd::DcdMatch {
            variance: true,
            spatial_coherency: false,
        };
        let sc = dcd::DcdMatch {
            variance: false,
            spatial_coherency: true,
        };
        check("dcd", Some(dcd::distance(&a.dcd, &b.dcd, plain)));
        check("dcd_variance", Some(dcd::distance(&a.dcd, &b.dcd, var)));
        check("dcd_sc", Some(dcd::distance(&a.dcd, &b.dcd, sc)));
        check("ehd", Some(ehd::distance(&a.ehd, &b.ehd)));
        check(
            "scd256",
            Some(scd::distance(&a.scd, &b.scd, scd::NumCoeffs::C256)),
        );
        let h = match (&a.htd, &b.htd) {
            (Some(x), Some(y)) => Some(htd::distance(x, y, htd::HtdMatch::default())),
            _ => None,
        };
        check("htd", h);
    }
    assert!(checked > 100, "only {checked} distances checked");
    assert!(
        failures.is_empty(),
        "{} failures:\n{}",
        failures.len(),
        failures.join("\n")
    );
}

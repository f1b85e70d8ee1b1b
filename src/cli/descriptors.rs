//! `odbot descriptors IMAGE [--json] [--htd-mode xm|resample]`: the four MPEG-7 descriptors of
//! the six regions of one image, as a table for a person or as the JSON layout of the golden
//! reference files (`tests/fixtures/mpeg7-golden/README.md`).

use crate::vision::{dcd, ehd, htd, scd, Region, RgbImage};
use serde::Serialize;
use std::path::Path;

/// Descriptors of one region, in the golden JSON layout.
#[derive(Debug, Serialize)]
pub struct RegionReport {
    pub region: &'static str,
    pub x: usize,
    pub y: usize,
    pub w: usize,
    pub h: usize,
    pub dcd: DcdReport,
    /// `null` where the chosen HTD mode refuses the region.
    pub htd: Option<Vec<u8>>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub htd_note: Option<String>,
    pub htd_mode: &'static str,
    pub ehd: Vec<u8>,
    pub scd: Vec<i16>,
}

#[derive(Debug, Serialize)]
pub struct DcdReport {
    pub n: usize,
    pub spatial_coherency: u8,
    pub colors: Vec<DcdColorReport>,
}

#[derive(Debug, Serialize)]
pub struct DcdColorReport {
    pub p: u8,
    pub c: [u8; 3],
    pub v: [u8; 3],
}

/// The whole report of one image.
#[derive(Debug, Serialize)]
pub struct ImageReport {
    pub image: String,
    pub width: usize,
    pub height: usize,
    pub library: &'static str,
    pub regions: Vec<RegionReport>,
}

/// Describes every region of `img`.
pub fn describe(name: &str, img: &RgbImage, htd_mode: htd::HtdMode) -> ImageReport {
    // The strict DCD (the XM's own f32 sums): this command is the conformance surface.
    let dcd_params = dcd::DcdParams::default();
    let mut htd_x = htd::HtdExtractor::new(htd_mode);
    let mut ehd_x = ehd::EhdExtractor::new();
    let mut scd_x = scd::ScdExtractor::new();
    let regions = Region::ALL
        .iter()
        .map(|&region| {
            let rect = region.rect(img.width(), img.height());
            let view = img.crop(rect);
            let d = dcd::xm_f32::extract(&view, &dcd_params);
            let (htd, htd_note) = match htd_x.extract(&view) {
                Ok(t) => (Some(t.values.to_vec()), None),
                Err(e) => (None, Some(e.to_string())),
            };
            RegionReport {
                region: region.name(),
                x: rect.x,
                y: rect.y,
                w: rect.w,
                h: rect.h,
                dcd: DcdReport {
                    n: d.colors.len(),
                    spatial_coherency: d.spatial_coherency,
                    colors: d
                        .colors
                        .iter()
                        .map(|c| DcdColorReport {
                            p: c.percentage,
                            c: c.color,
                            v: c.variance,
                        })
                        .collect(),
                },
                htd,
                htd_note,
                htd_mode: match htd_mode {
                    htd::HtdMode::Xm => "xm",
                    htd::HtdMode::Resample => "resample",
                },
                ehd: ehd_x.extract(&view).bins.to_vec(),
                scd: scd_x.extract(&view).coeffs.to_vec(),
            }
        })
        .collect();
    ImageReport {
        image: name.to_string(),
        width: img.width(),
        height: img.height(),
        library: concat!("odbot ", env!("CARGO_PKG_VERSION")),
        regions,
    }
}

/// Reads the image and prints its report; errors name the file. An image that cannot be read
/// is bad input (exit 2).
pub fn run(path: &Path, json: bool, htd_mode: htd::HtdMode) -> Result<(), super::CliError> {
    use super::Classify;
    let img = RgbImage::open(path).bad_input()?;
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let report = describe(&name, &img, htd_mode);
    if json {
        println!("{}", serde_json::to_string_pretty(&report).failed()?);
    } else {
        print!("{}", render_text(&report));
    }
    Ok(())
}

/// A compact table for a person: one block per region.
pub fn render_text(report: &ImageReport) -> String {
    use std::fmt::Write;
    let mut out = String::new();
    let _ = writeln!(
        out,
        "{} ({}x{}), HTD mode {}",
        report.image,
        report.width,
        report.height,
        report.regions.first().map_or("-", |r| r.htd_mode)
    );
    for r in &report.regions {
        let _ = writeln!(
            out,
            "\n[{}] x={} y={} w={} h={}",
            r.region, r.x, r.y, r.w, r.h
        );
        let colors: Vec<String> = r
            .dcd
            .colors
            .iter()
            .map(|c| {
                format!(
                    "rgb~({},{},{}) {}/31 var{:?}",
                    c.c[0] * 8,
                    c.c[1] * 8,
                    c.c[2] * 8,
                    c.p,
                    c.v
                )
            })
            .collect();
        let _ = writeln!(
            out,
            "  DCD  {} colours, coherency {}: {}",
            r.dcd.n,
            r.dcd.spatial_coherency,
            colors.join("; ")
        );
        match &r.htd {
            Some(v) => {
                let _ = writeln!(
                    out,
                    "  HTD  dc {} std {} energies {:?}",
                    v[0],
                    v[1],
                    &v[2..32]
                );
            }
            None => {
                let _ = writeln!(out, "  HTD  none ({})", r.htd_note.as_deref().unwrap_or(""));
            }
        }
        let _ = writeln!(out, "  EHD  {:?}", r.ehd);
        let _ = writeln!(out, "  SCD  first 16 of 256: {:?}", &r.scd[..16]);
    }
    out
}

//! Criterion benchmarks of the MPEG-7 descriptors on the robot's real frame size (320x240):
//! each descriptor on the whole frame and on the centre region, and the per-frame set that the
//! thesis' feature vector needs (DCD centre and whole, HTD centre, EHD centre).
//!
//! Frames: a rendered outdoor scene from the simulator with sensor noise (what the robot sees)
//! and the golden pink-noise image (the worst case for the colour clustering).

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion};
use odbot::vision::{dcd, ehd, htd, scd, Region, RgbImage};
use std::hint::black_box;

fn frames() -> Vec<(&'static str, RgbImage)> {
    let scene = odbot::sim::render::reference_camera_frame();
    let pink = RgbImage::open(std::path::Path::new(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/fixtures/mpeg7-golden/pinknoise_320x240.png"
    )))
    .expect("golden image");
    vec![("scene", scene), ("pinknoise", pink)]
}

fn per_descriptor(c: &mut Criterion) {
    let mut dcd_x = dcd::DcdExtractor::new(dcd::DcdParams::default());
    let mut htd_x = htd::HtdExtractor::new(htd::HtdMode::Resample);
    let mut ehd_x = ehd::EhdExtractor::new();
    let mut scd_x = scd::ScdExtractor::new();
    for (name, img) in frames() {
        let mut g = c.benchmark_group(format!("descriptor/{name}"));
        for region in [Region::Whole, Region::Center] {
            let view = img.crop(region.rect(320, 240));
            g.bench_function(BenchmarkId::new("dcd", region), |b| {
                b.iter(|| black_box(dcd_x.extract(black_box(&view))))
            });
            g.bench_function(BenchmarkId::new("htd_resample", region), |b| {
                b.iter(|| black_box(htd_x.extract(black_box(&view))))
            });
            g.bench_function(BenchmarkId::new("ehd", region), |b| {
                b.iter(|| black_box(ehd_x.extract(black_box(&view))))
            });
            g.bench_function(BenchmarkId::new("scd", region), |b| {
                b.iter(|| black_box(scd_x.extract(black_box(&view))))
            });
        }
        g.finish();
    }
}

fn per_frame_set(c: &mut Criterion) {
    let mut dcd_x = dcd::DcdExtractor::new(dcd::DcdParams::default());
    let mut htd_x = htd::HtdExtractor::new(htd::HtdMode::Resample);
    let mut ehd_x = ehd::EhdExtractor::new();
    let mut g = c.benchmark_group("feature_set");
    for (name, img) in frames() {
        let whole = img.crop(Region::Whole.rect(320, 240));
        let center = img.crop(Region::Center.rect(320, 240));
        g.bench_function(name, |b| {
            b.iter(|| {
                black_box((
                    dcd_x.extract(&center),
                    dcd_x.extract(&whole),
                    htd_x.extract(&center),
                    ehd_x.extract(&center),
                ))
            })
        });
    }
    g.finish();
}

/// The per-frame set exactly as the robot computes it: `FeatureExtractor::describe`, i.e. DCD
/// of centre and whole through the shared `extract_frame` path without spatial coherency,
/// HTD (resample) and EHD of the centre.
fn robot_describe(c: &mut Criterion) {
    let mut fx = odbot::perception::features::FeatureExtractor::new(Default::default());
    let mut g = c.benchmark_group("robot_describe");
    for (name, img) in frames() {
        g.bench_function(name, |b| {
            b.iter(|| black_box(fx.describe(black_box(&img)).is_ok()))
        });
    }
    g.finish();
}

/// The per-frame set on both DCD paths in one group, so their ratio comes from one run on
/// this noisy machine: `exact` (the conformance extractor, the default) and `fast` (the
/// colour-histogram clustering of `dcd::fast`), plus the parts that do not depend on the
/// path (HTD resample and EHD of the centre) to show what is left once the DCD is fast.
///
/// Run: `cargo bench --bench descriptors -- robot_describe_path`
fn robot_describe_path(c: &mut Criterion) {
    use odbot::perception::features::{FeatureExtractor, FeatureSettings};
    use odbot::vision::dcd::fast::{DcdPath, FastDcd};
    let mut g = c.benchmark_group("robot_describe_path");
    for (name, img) in frames() {
        for path in [DcdPath::Exact, DcdPath::Fast] {
            let mut fx = FeatureExtractor::new(FeatureSettings {
                dcd_path: path,
                ..Default::default()
            });
            g.bench_function(BenchmarkId::new(path.name(), name), |b| {
                b.iter(|| black_box(fx.describe(black_box(&img)).is_ok()))
            });
        }
        let rect = Region::Center.rect(320, 240);
        let centre = img.crop(rect);
        let mut exact = dcd::DcdExtractor::new(dcd::DcdParams {
            spatial_coherency: false,
            ..Default::default()
        });
        g.bench_function(BenchmarkId::new("dcd_exact", name), |b| {
            b.iter(|| black_box(exact.extract_frame(black_box(&img.view()), rect)))
        });
        let mut fast = FastDcd::default();
        g.bench_function(BenchmarkId::new("dcd_fast", name), |b| {
            b.iter(|| black_box(fast.extract_frame(black_box(&img.view()), rect)))
        });
        let mut htd_x = htd::HtdExtractor::new(htd::HtdMode::Resample);
        g.bench_function(BenchmarkId::new("htd_centre", name), |b| {
            b.iter(|| black_box(htd_x.extract(black_box(&centre)).is_ok()))
        });
        let mut ehd_x = ehd::EhdExtractor::new();
        g.bench_function(BenchmarkId::new("ehd_centre", name), |b| {
            b.iter(|| black_box(ehd_x.extract(black_box(&centre))))
        });
    }
    g.finish();
}

criterion_group!(
    benches,
    per_descriptor,
    per_frame_set,
    robot_describe,
    robot_describe_path
);
criterion_main!(benches);

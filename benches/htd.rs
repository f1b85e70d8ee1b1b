//! HTD extraction on the robot's real frames: `cargo bench --bench htd`.
//!
//! The per-frame case is `resample/center_160x120` (the perception stage's HTD); the others
//! show the XM mode and the whole-frame resample.

use criterion::{criterion_group, criterion_main, Criterion};
use odbot::vision::htd::{HtdExtractor, HtdMode};
use odbot::vision::{Region, RgbImage};
use std::hint::black_box;

fn frame() -> RgbImage {
    let path = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/fixtures/mpeg7-golden/texture_320x240.png"
    );
    match RgbImage::open(std::path::Path::new(path)) {
        Ok(img) => img,
        Err(e) => panic!("bench fixture: {e}"),
    }
}

fn bench_htd(c: &mut Criterion) {
    let img = frame();
    let (w, h) = (img.width(), img.height());
    let centre = img.crop(Region::Center.rect(w, h));
    let whole = img.view();

    let mut resample = HtdExtractor::new(HtdMode::Resample);
    c.bench_function("htd/resample/center_160x120", |b| {
        b.iter(|| resample.extract(black_box(&centre)))
    });
    c.bench_function("htd/resample/whole_320x240", |b| {
        b.iter(|| resample.extract(black_box(&whole)))
    });
    let mut xm = HtdExtractor::new(HtdMode::Xm);
    c.bench_function("htd/xm/whole_320x240", |b| {
        b.iter(|| xm.extract(black_box(&whole)))
    });
    c.bench_function("htd/new", |b| {
        b.iter(|| HtdExtractor::new(black_box(HtdMode::Resample)))
    });
}

criterion_group!(benches, bench_htd);
criterion_main!(benches);

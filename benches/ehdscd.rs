//! EHD and SCD extraction speed on the robot's real frames: EHD of the 160x120 centre (every
//! frame), SCD of the whole 320x240 frame, plus the other region shapes (the upsampled 320x60
//! strips for EHD). Run with `cargo bench --bench ehdscd`.

use criterion::{criterion_group, criterion_main, Criterion};
use odbot::vision::{ehd, scd, Region, RgbImage};
use std::hint::black_box;
use std::path::Path;

fn frame(name: &str) -> RgbImage {
    let path = format!(
        "{}/tests/fixtures/mpeg7-golden/{name}_320x240.png",
        env!("CARGO_MANIFEST_DIR")
    );
    RgbImage::open(Path::new(&path)).expect("golden fixture PNG")
}

fn benches(c: &mut Criterion) {
    for name in ["corridor", "pinknoise"] {
        let img = frame(name);
        let (w, h) = (img.width(), img.height());
        let mut ehd_ex = ehd::EhdExtractor::new();
        let mut scd_ex = scd::ScdExtractor::new();
        for reg in [Region::Center, Region::Whole, Region::Top] {
            let view = img.crop(reg.rect(w, h));
            c.bench_function(&format!("ehd/{name}/{reg}"), |b| {
                b.iter(|| ehd_ex.extract(black_box(&view)))
            });
        }
        for reg in [Region::Whole, Region::Center] {
            let view = img.crop(reg.rect(w, h));
            c.bench_function(&format!("scd/{name}/{reg}"), |b| {
                b.iter(|| scd_ex.extract(black_box(&view)))
            });
        }
    }
}

criterion_group!(group, benches);
criterion_main!(group);
